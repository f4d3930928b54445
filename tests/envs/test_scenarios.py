"""Scenarios: registry, files and target trajectories; config round trips."""

import json

import numpy as np
import pytest

from vapf_env.config import EnvConfig
from vapf_env.core import FormationCore
from vapf_env.geometry import cylinder_distance
from vapf_env.scenarios import (REGISTRY, Scenario, TargetSpec, get_scenario, target_path_arrays,
                                target_state)

BUILT_IN = ["paper", "collinear", "gap", "forest", "moving", "hexagon9", "random"]


def test_registry_has_every_built_in():
    assert set(BUILT_IN) <= set(REGISTRY)


@pytest.mark.parametrize("name", BUILT_IN)
def test_built_in_scenarios_start_collision_free(name):
    src = get_scenario(name)
    for seed in range(10 if src.randomised else 1):
        s = src.build(np.random.default_rng(seed))
        assert s.num_followers == src.num_followers
        assert len(s.obstacles) <= src.max_obstacles
        p = np.array(s.followers)[None]
        if s.obstacles:
            c = np.array([o.center for o in s.obstacles])[None]
            r = np.array([o.radius for o in s.obstacles])[None]
            h = np.array([o.height for o in s.obstacles])[None]
            assert cylinder_distance(p, c, r, h).min() > 1.0
        assert p[0, :, 2].min() > s.r_drone


def test_paper_scenario_matches_spec():
    s = REGISTRY["paper"].build(np.random.default_rng(0))
    assert s.followers == ((1.0, 1.0, 1.2), (2.0, 1.0, 1.5), (1.5, 1.87, 1.35))
    np.testing.assert_allclose(s.leader, np.mean(s.followers, axis=0))
    assert s.target.kind == "sinusoid"
    assert all(o.radius == 0.5 and o.height == 2.0 and o.center[2] == 0.8 for o in s.obstacles)
    travel = s.target.velocity[0] * s.target.duration
    assert 15 <= travel <= 20


def test_random_scenario_draws_from_the_rng():
    src = get_scenario("random")
    a = [src.build(np.random.default_rng(i)) for i in range(20)]
    kinds = {s.target.kind for s in a}
    counts = {len(s.obstacles) for s in a}
    assert len(kinds) >= 3 and len(counts) >= 3
    assert src.build(np.random.default_rng(3)) == src.build(np.random.default_rng(3))


def test_target_trajectories():
    specs = [
        TargetSpec(kind="static", start=(1, 2, 3)),
        TargetSpec(kind="line", start=(0, 0, 1), velocity=(1, 0, 0), duration=5),
        TargetSpec(kind="sinusoid", start=(0, 0, 1), velocity=(1, 0, 0), amplitude=(0, 2, 0), period=4, duration=8),
        TargetSpec(kind="circle", start=(0, 0, 1), radius=2, period=8, duration=4),
        TargetSpec(kind="waypoints", start=(0, 0, 1), points=((3, 0, 1), (3, 4, 1)), speed=1.0),
    ]
    path = target_path_arrays(specs)
    p, v = target_state(path, np.full(5, 1.0))
    np.testing.assert_allclose(p[0], (1, 2, 3))
    np.testing.assert_allclose(p[1], (1, 0, 1))
    np.testing.assert_allclose(v[1], (1, 0, 0))
    np.testing.assert_allclose(p[2], (1, 2, 1))  # sin(2π/4 · 1) = 1
    np.testing.assert_allclose(p[3], (2 * np.cos(np.pi / 4), 2 * np.sin(np.pi / 4), 1), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(v[3]), 2 * 2 * np.pi / 8)
    np.testing.assert_allclose(p[4], (1, 0, 1))
    p, v = target_state(path, np.full(5, 5.0))
    np.testing.assert_allclose(p[4], (3, 2, 1))
    np.testing.assert_allclose(v[4], (0, 1, 0))
    # after their motion time every target stands still at its final point
    p, v = target_state(path, np.full(5, 100.0))
    assert np.all(v == 0)
    np.testing.assert_allclose(p[1], (5, 0, 1))
    np.testing.assert_allclose(p[4], (3, 4, 1))
    # velocities are the time derivative of positions
    t = np.full(5, 0.7)
    p0, v0 = target_state(path, t)
    p1, _ = target_state(path, t + 1e-6)
    np.testing.assert_allclose((p1 - p0) / 1e-6, v0, atol=1e-4)


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_scenario_file_round_trip(tmp_path, suffix):
    s = REGISTRY["moving"].build(np.random.default_rng(0))
    path = tmp_path / f"moving{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(s.to_dict()))
    else:
        import yaml

        path.write_text(yaml.safe_dump(s.to_dict()))
    loaded = Scenario.from_file(path)
    assert loaded == s
    core = FormationCore(str(path))
    core.reset(seed=0)
    assert core.state.obstacle_active.sum() == len(s.obstacles)


def test_config_round_trips_json_and_yaml(tmp_path):
    cfg = EnvConfig.from_overrides(k_o=0.7, a_max=5.0, reward_collision=3.0, envelope="sphere")
    assert EnvConfig.from_dict(json.loads(cfg.to_json())) == cfg
    p = tmp_path / "cfg.yaml"
    import yaml

    p.write_text(yaml.safe_dump(cfg.to_dict()))
    assert EnvConfig.from_file(p) == cfg
    cfg.to_json(tmp_path / "cfg.json")
    assert EnvConfig.from_file(tmp_path / "cfg.json") == cfg
    assert cfg.gains.k_o == 0.7 and cfg.reward.collision == 3.0


def test_core_resolves_scenario_values():
    core = FormationCore("paper", horizon=3.0)
    assert core.config.dt == 0.02 and core.config.horizon == 3.0 and core.horizon_steps == 150
    assert core.config.floor is True and core.config.r_drone == 0.1
    assert core.num_obstacles == 3
