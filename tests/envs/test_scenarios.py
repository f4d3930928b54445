"""Scenarios: registry, files and target trajectories; config round trips."""

import json

import numpy as np
import pytest

from vapf_env.config import EnvConfig
from vapf_env.core import FormationCore
from vapf_env.geometry import cylinder_distance
from vapf_env.scenarios import (REGISTRY, Obstacle, Scenario, TargetFields, TargetSpec, check_feasible_start,
                                get_scenario, target_path_arrays, target_state)

TRAPS = ["pocket", "wall", "corridor", "squat", "stop"]
BUILT_IN = ["paper", "collinear", "gap", "forest", "moving", "hexagon9", "forest6", "random"] + TRAPS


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


def test_target_fields_pack_as_their_specs():
    """The lane builders' unvalidated TargetFields give the arrays (and the spec) their TargetSpec gives."""
    rows = [TargetFields(kind="static", start=(1.0, 2.0, 3.0)),
            TargetFields(kind="sinusoid", start=(0.0, 0.1, 1.0), velocity=(0.7, 0.2, 0.0), amplitude=(0.0, 0.9, 0.0),
                         period=7.3, duration=11.0),
            TargetFields(kind="circle", start=(1.0, 0.0, 1.2), radius=6.5, phase=2.0, period=-40.0, duration=20.0),
            TargetFields(kind="waypoints", start=(2.0, 0.0, 1.5), points=((6.0, 2.5, 1.5), (12.0, 0.3, 1.5)),
                         speed=0.8)]
    specs = [r.spec() for r in rows]
    assert all(isinstance(s, TargetSpec) for s in specs)
    for x, y in zip(target_path_arrays(rows), target_path_arrays(specs)):
        assert np.array_equal(x, y)
    assert target_path_arrays(rows).motion_time[3] == specs[3].motion_time() > 0
    with pytest.raises(ValueError, match="target kind must be one of"):
        target_path_arrays([TargetFields(kind="spiral")])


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


# ----------------------------------------------------------------------------- feasible starts
# the paper's literal obstacle at (2.2, 1.5, 0.8) (r 0.5, h 2) and its start positions: the second
# follower (2, 1, 1.5) is 0.039 m from the cylinder, inside it inflated by r_drone = 0.1 m
PAPER_LITERAL = {"followers": [[1.0, 1.0, 1.2], [2.0, 1.0, 1.5], [1.5, 1.87, 1.35]],
                 "target": {"kind": "static", "start": [10.0, 1.0, 1.35]},
                 "obstacles": [{"center": [6.0, -3.0, 1.5], "radius": 0.5, "height": 3.0},
                               {"center": [2.2, 1.5, 0.8], "radius": 0.5, "height": 2.0}]}


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_infeasible_start_in_a_file_is_refused_naming_drone_and_obstacle(tmp_path, suffix):
    import yaml

    path = tmp_path / f"literal{suffix}"
    path.write_text(json.dumps(PAPER_LITERAL) if suffix == ".json" else yaml.safe_dump(PAPER_LITERAL))
    with pytest.raises(ValueError, match=r"followers\[1\].*inside obstacles\[1\]") as info:
        Scenario.from_file(path)
    assert str(path) in str(info.value)
    with pytest.raises(ValueError, match=r"followers\[1\].*obstacles\[1\]"):
        FormationCore(str(path))
    # 0.05 m further out in y the same follower is 0.089 m from the cylinder: still refused (< r_drone) ...
    data = json.loads(json.dumps(PAPER_LITERAL))
    data["followers"][1] = [2.0, 0.95, 1.5]
    with pytest.raises(ValueError, match=r"followers\[1\]"):
        Scenario.from_dict(data)
    # ... and at 0.2 m it is accepted
    data["followers"][1] = [2.0, 0.839, 1.5]
    assert Scenario.from_dict(data).followers[1] == (2.0, 0.839, 1.5)


def test_infeasible_leader_start_is_refused():
    target = TargetSpec(kind="static", start=(10.0, 0.0, 1.5))
    followers = ((-1.0, 0.0, 1.5), (0.5, 0.9, 1.5), (0.5, -0.9, 1.5))
    with pytest.raises(ValueError, match=r"leader.*obstacles\[0\]"):
        Scenario(followers=followers, leader=(0.0, 0.0, 1.5), target=target,
                 obstacles=(Obstacle(center=(0.05, 0.0, 1.0), radius=0.2, height=2.0),))
    # above the top (inflated by r_drone) it is feasible: a floating start over a squat cylinder
    ok = Scenario(followers=followers, leader=(0.0, 0.0, 1.5), target=target,
                  obstacles=(Obstacle(center=(0.0, 0.0, 0.6), radius=0.3, height=1.2),))
    check_feasible_start(ok)


@pytest.mark.parametrize("many", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["100-seeds", "1000-seeds"])
@pytest.mark.parametrize("name", ["random", "forest", "hexagon9", "forest6"] + TRAPS)
def test_generators_never_draw_an_infeasible_start(name, many):
    """Every draw is a Scenario, which refuses an infeasible start; checked here once more with the
    exact distance for many seeds (100 in the default run, 1000 under ``-m slow``; hexagon9 30/300)."""
    src = get_scenario(name)
    seeds = (300 if many else 30) if name in ("hexagon9", "forest6") else (1000 if many else 100)
    for seed in range(seeds):
        s = src.build(np.random.default_rng(seed))
        if not s.obstacles:
            continue
        p = np.array([q for _, q in s.start_positions()])[None]
        c = np.array([o.center for o in s.obstacles])[None]
        r = np.array([o.radius for o in s.obstacles])[None]
        h = np.array([o.height for o in s.obstacles])[None]
        assert cylinder_distance(p, c, r, h).min() > s.r_drone, (name, seed)


# ----------------------------------------------------------------------------- trap scenarios
def _draws(name, count=200):
    src = get_scenario(name)
    return [src.build(np.random.default_rng(seed)) for seed in range(count)]


@pytest.mark.parametrize("name", TRAPS)
def test_trap_families_are_seeded_and_fit_their_padding(name):
    src = get_scenario(name)
    assert src.randomised and src.num_followers == 3
    a = _draws(name)
    assert a[3] == src.build(np.random.default_rng(3))
    assert len({len(s.obstacles) for s in a}) >= 2 or name == "squat"
    assert max(len(s.obstacles) for s in a) <= src.max_obstacles
    assert len({s.obstacles[0].center for s in a}) == len(a)  # the layout varies with the seed


def _neighbour_gaps(s):
    """Surface distances of each column to its nearest other column [m]."""
    c = np.array([o.center[:2] for o in s.obstacles])
    r = np.array([o.radius for o in s.obstacles])
    d = np.linalg.norm(c[:, None] - c[None], axis=2) - r[:, None] - r[None]
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def test_pocket_is_closed_and_opens_towards_the_formation():
    for s in _draws("pocket"):
        assert _neighbour_gaps(s).max() < 2 * s.r_drone  # no drone fits between two columns
        xy = np.array([o.center[:2] for o in s.obstacles])
        bottom = xy[:, 0].max()
        assert xy[:, 1].min() < 0 < xy[:, 1].max()  # the straight route enters the U ...
        assert s.target.start[0] > bottom + 2.5  # ... and the target lies behind its bottom
        depth = bottom - xy[:, 0].min()
        assert 1.4 < depth < 3.6
        assert min(o.height for o in s.obstacles) > 2 * s.followers[0][2]  # tall: the top is no short cut


def test_wall_gaps_are_wider_than_the_formation_and_off_the_straight_line():
    counts = set()
    for s in _draws("wall"):
        xy = np.array([o.center[:2] for o in s.obstacles])
        r = s.obstacles[0].radius
        order = np.argsort(xy[:, 1])
        y = xy[order, 1]
        surface_gaps = np.diff(y) - 2 * r
        wide = surface_gaps > 2 * s.r_drone
        assert np.ptp(xy[:, 0]) == 0  # one straight row
        counts.add(int(wide.sum()))
        assert np.all(surface_gaps[wide] > 3.0 - 1e-9)  # wider than the formation (diameter ~2.3 m)
        lo, hi = y[:-1][wide] + r, y[1:][wide] - r
        assert np.all((lo > 1.0) | (hi < -1.0))  # the straight line y = 0 meets the wall, not a gap
        assert y.min() < 0 < y.max()
    assert counts == {1, 2}


def test_corridor_is_wider_than_the_formation():
    for s in _draws("corridor"):
        y = np.array([o.center[1] for o in s.obstacles])
        r = s.obstacles[0].radius
        rows = np.unique(np.round(y, 9))
        assert len(rows) == 2
        assert np.diff(rows)[0] - 2 * r > 3.0  # the free width between the rows' surfaces [m]
        assert rows[0] < s.target.start[1] < rows[1]


def test_squat_obstacles_are_lower_than_the_flight_height_plus_margin():
    from vapf_env.scenarios import SQUAT_TOP_MARGIN

    for s in _draws("squat"):
        z_f = s.followers[0][2]
        for o in s.obstacles:
            assert o.center[2] == pytest.approx(o.height / 2)  # standing on the floor
            assert o.height <= z_f + SQUAT_TOP_MARGIN
            assert o.radius >= 1.0


@pytest.mark.parametrize("name", TRAPS)
def test_trap_layouts_are_scenario_files(tmp_path, name):
    """A drawn trap layout written in the file schema loads back equal."""
    s = REGISTRY[name].build(np.random.default_rng(7))
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(s.to_dict()))
    assert Scenario.from_file(path) == s
