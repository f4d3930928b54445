"""The braking-feasibility safety filter (vapf_env.safety) on its own and in its wrappers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.config import SafetyConfig
from vapf_env.dynamics import integrate
from vapf_env.geometry import collisions, cylinder_distance, cylinder_normal
from vapf_env.safety import InterventionMonitor, filter_state, safe_acceleration
from vapf_env.wrappers import ResidualParallelEnv, SafetyActionEnv, SafetyParallelEnv

DT, A_MAX, V_MAX, R = 0.02, 6.0, 3.0, 0.1


def _cyl(b=1, x=0.0, r=0.5, h=4.0):
    """One upright cylinder per lane at (x, 0), z from 0 to h."""
    return (np.tile([[[x, 0.0, h / 2]]], (b, 1, 1)), np.full((b, 1), r), np.full((b, 1), h), np.ones((b, 1), bool))


def _filter(pos, vel, mu, obst, **kw):
    kw = {"dt": DT, "a_max": A_MAX, "r_drone": R, "floor": True, **kw}
    return safe_acceleration(pos, vel, mu, *obst, **kw)


def _clearance(pos, obst):
    return cylinder_distance(pos, obst[0], obst[1], obst[2]) - R


@pytest.mark.parametrize("substeps", [1, 4])
def test_full_thrust_at_v_max_into_a_cylinder_stops_at_the_margin(substeps):
    obst = _cyl()
    pos, vel = np.array([[[-4.0, 0.0, 2.0]]]), np.array([[[V_MAX, 0.0, 0.0]]])
    margin, worst, hits = 0.05, np.inf, 0
    for _ in range(400):
        mu, hit = _filter(pos, vel, np.array([[[A_MAX, 0.0, 0.0]]]), obst, substeps=substeps, margin=margin)
        assert np.linalg.norm(mu) <= A_MAX * (1 + 1e-12)
        hits += int(hit.sum())
        pos, vel, _ = integrate(pos, vel, mu, dt=DT, a_max=A_MAX, v_max=V_MAX, substeps=substeps)
        worst = min(worst, float(_clearance(pos, obst).min()))
    assert worst >= margin - 1e-9 and worst < margin + 0.02  # it stops at the margin, not far before it
    assert np.linalg.norm(vel) < 1e-6 and hits > 0
    # without the filter the same command flies into it
    pos, vel, inside = np.array([[[-4.0, 0.0, 2.0]]]), np.array([[[V_MAX, 0.0, 0.0]]]), False
    for _ in range(100):
        pos, vel, _ = integrate(pos, vel, np.array([[[A_MAX, 0.0, 0.0]]]), dt=DT, a_max=A_MAX, v_max=V_MAX)
        inside |= bool(_clearance(pos, obst).min() < 0)
    assert inside


def test_diving_at_the_floor_and_at_another_drone_stop_before_contact():
    obst = _cyl(x=100.0)
    pos, vel = np.array([[[0.0, 0.0, 2.0]]]), np.array([[[0.0, 0.0, -V_MAX]]])
    low = np.inf
    for _ in range(300):
        mu, _ = _filter(pos, vel, np.array([[[0.0, 0.0, -A_MAX]]]), obst)
        pos, vel, _ = integrate(pos, vel, mu, dt=DT, a_max=A_MAX, v_max=V_MAX)
        low = min(low, pos[0, 0, 2])
    assert low >= R + 0.05 - 1e-9
    # two drones in a head-on collision course, both at full thrust: the reciprocal halves add up
    pos = np.array([[[-3.0, 0.0, 2.0], [3.0, 0.0, 2.0]]])
    vel = np.array([[[V_MAX, 0.0, 0.0], [-V_MAX, 0.0, 0.0]]])
    gap = np.inf
    for _ in range(300):
        mu, _ = _filter(pos, vel, np.array([[[A_MAX, 0, 0], [-A_MAX, 0, 0]]]), obst)
        pos, vel, _ = integrate(pos, vel, mu, dt=DT, a_max=A_MAX, v_max=V_MAX)
        gap = min(gap, np.linalg.norm(pos[0, 0] - pos[0, 1]) - 2 * R)
    assert gap >= 0.05 - 1e-9
    _, hit = _filter(pos, vel, np.array([[[A_MAX, 0, 0], [-A_MAX, 0, 0]]]), obst, pairs=False)
    assert not hit.any()  # pairs=False: the drones are not each other's obstacles


def test_a_cylinder_moving_at_a_hovering_drone_is_escaped():
    """The relative velocity counts: the obstacle comes at 1.5 m/s, the drone commanded to hover."""
    center, radius, height, active = _cyl(x=-3.0)
    ovel = np.array([[[1.5, 0.0, 0.0]]])
    pos, vel = np.array([[[0.0, 0.3, 2.0]]]), np.zeros((1, 1, 3))
    worst = np.inf
    for _ in range(300):
        mu, _ = _filter(pos, vel, np.zeros((1, 1, 3)), (center, radius, height, active), obstacle_vel=ovel)
        pos, vel, _ = integrate(pos, vel, mu, dt=DT, a_max=A_MAX, v_max=V_MAX)
        center = center + ovel * DT  # the core's obstacle motion
        worst = min(worst, float(_clearance(pos, (center, radius, height)).min()))
    assert worst >= 0.05 - 1e-3 and vel[0, 0, 0] > 1.0  # it flies ahead of the cylinder (or beside it)


def test_away_or_far_is_untouched_bit_for_bit_and_the_mask_is_right():
    obst = _cyl(b=1)
    # lane of 4 drones: flying at the cylinder near it, flying away next to it, far away at full
    # thrust towards it, hovering beside it
    pos = np.array([[[-1.0, 0.0, 2.0], [-0.7, 0.0, 2.0], [-30.0, 0.0, 2.0], [0.0, -1.5, 2.0]]])
    vel = np.array([[[V_MAX, 0, 0], [-V_MAX, 0, 0], [V_MAX, 0, 0], [0, 0, 0]]])
    mu = np.array([[[A_MAX, 0, 0], [0.3, -1.7, 0.2], [A_MAX * 0.999, 1e-3, 0], [100.0, 0.0, 0.0]]])
    out, hit = _filter(pos, vel, mu, obst, pairs=False)
    assert hit.tolist() == [[True, False, False, False]]
    for i in (1, 2, 3):
        assert out[0, i].tobytes() == mu[0, i].tobytes()  # bit for bit, even |μ| > a_max (the dynamics clip it)
    assert out[0, 0, 0] < 0  # braking
    assert np.linalg.norm(out[0, 0]) <= A_MAX * (1 + 1e-12)
    assert mu[0, 0, 0] == A_MAX  # the input is not modified


def test_projection_is_minimal_tangential_motion_is_kept():
    obst = _cyl()
    pos, vel = np.array([[[-1.0, 0.0, 2.0]]]), np.array([[[1.65, 0.0, 0.0]]])  # 0.4 m from it: a mild brake
    mu = np.array([[[0.0, 3.0, 0.0]]])
    out, hit = _filter(pos, vel, mu, obst)
    assert hit.all()
    assert out[0, 0, 0] > 0 or out[0, 0, 0] < 0  # the normal component changed...
    np.testing.assert_allclose(out[0, 0, 1:], [3.0, 0.0], atol=1e-9)  # ...the tangential one kept


def test_batched_equals_per_lane_and_deterministic():
    rng = np.random.default_rng(0)
    b, n, m = 16, 3, 4
    pos = rng.uniform(-2, 2, (b, n, 3)) + [0, 0, 2]
    vel = rng.uniform(-V_MAX, V_MAX, (b, n, 3)) / np.sqrt(3)
    mu = rng.uniform(-A_MAX, A_MAX, (b, n, 3))
    center = np.concatenate([rng.uniform(-3, 3, (b, m, 2)), np.full((b, m, 1), 2.0)], axis=2)
    radius, height = rng.uniform(0.2, 0.6, (b, m)), rng.uniform(2, 5, (b, m))
    active = rng.uniform(size=(b, m)) < 0.8
    ovel = rng.uniform(-0.5, 0.5, (b, m, 3))
    kw = dict(obstacle_vel=ovel, dt=DT, a_max=A_MAX, r_drone=R, floor=True)
    out, hit = safe_acceleration(pos, vel, mu, center, radius, height, active, **kw)
    assert hit.any() and not hit.all()
    again, hit2 = safe_acceleration(pos, vel, mu, center, radius, height, active, **kw)
    assert again.tobytes() == out.tobytes() and (hit == hit2).all()
    for i in range(b):
        s = slice(i, i + 1)
        o, h = safe_acceleration(pos[s], vel[s], mu[s], center[s], radius[s], height[s], active[s],
                                 obstacle_vel=ovel[s], dt=DT, a_max=A_MAX, r_drone=R, floor=True)
        np.testing.assert_array_equal(o[0], out[i])
        assert (h[0] == hit[i]).all()
    assert (np.linalg.norm(out[hit], axis=-1) <= A_MAX * (1 + 1e-12)).all()


def test_bad_input_raises():
    obst = _cyl()
    pos, vel, mu = np.array([[[-1.0, 0, 2]]]), np.zeros((1, 1, 3)), np.zeros((1, 1, 3))
    for name, arrs in (("pos", (pos * np.nan, vel, mu)), ("vel", (pos, vel + np.inf, mu)),
                       ("mu", (pos, vel, mu * np.nan))):
        with pytest.raises(ValueError, match=f"{name} contains NaN or inf"):
            _filter(*arrs, obst)
    with pytest.raises(ValueError, match="center contains NaN"):
        _filter(pos, vel, mu, (obst[0] * np.nan,) + obst[1:])
    huge, hit = _filter(np.array([[[-0.5, 0, 2]]]), np.array([[[V_MAX, 0, 0]]]), np.array([[[1e300, 0, 0]]]), obst)
    assert hit.all() and np.isfinite(huge).all() and huge[0, 0, 0] < 0  # no overflow: braking
    with pytest.raises(ValueError, match="mu must have shape"):
        _filter(pos, vel, np.zeros((1, 2, 3)), obst)
    with pytest.raises(ValueError, match="pos must have shape"):
        _filter(np.zeros((1, 3)), vel, mu, obst)


def test_safety_config_validation_and_round_trip():
    cfg = SafetyConfig()
    assert (cfg.margin, cfg.brake, cfg.pairs, cfg.iterations, cfg.enabled) == (0.05, 0.7, True, 50, True)
    assert SafetyConfig.from_dict(cfg.to_dict()) == cfg
    for bad, field in ((dict(margin=-0.1), "margin"), (dict(brake=0.0), "brake"), (dict(brake=1.5), "brake"),
                       (dict(brake=float("nan")), "brake"), (dict(iterations=0), "iterations"),
                       (dict(iterations=2.5), "iterations"), (dict(enabled=1), "enabled"), (dict(pairs="no"), "pairs")):
        with pytest.raises(ValueError, match=f"SafetyConfig.{field}"):
            SafetyConfig(**bad)
    with pytest.raises(Exception):
        cfg.margin = 1.0  # frozen


def test_cylinder_normal_is_the_distance_gradient():
    rng = np.random.default_rng(1)
    p = rng.uniform(-2, 2, (1, 50, 3))
    c, r, h = np.array([[[0.1, -0.2, 0.3]]]), np.array([[0.7]]), np.array([[1.6]])
    nrm = cylinder_normal(p, c, r, h)[0, :, 0]
    eps = 1e-6
    grad = np.stack([(cylinder_distance(p + eps * e, c, r, h) - cylinder_distance(p - eps * e, c, r, h))[0, :, 0]
                     / (2 * eps) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(nrm, grad, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)


def test_monitor_counts():
    mon = InterventionMonitor(2, 3)
    mon.record(np.array([[True, False, False], [True, True, True]]))
    mon.record(np.array([[True, False, False], [True, True, True]]), mask=np.array([True, False]))
    np.testing.assert_allclose(mon.episode_rate(), [[1, 0, 0], [1, 1, 1]])
    assert mon.rate == 5 / 9
    mon.reset(np.array([False, True]))
    assert mon.steps.tolist() == [2, 0] and mon.count[1].sum() == 0


# ----------------------------------------------------------------------------- wrappers
def _random_actions(rng, names):
    return {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in names}


def _collided_pz(env, seed, steps=150):
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        # an aggressive policy: full thrust towards the floor and a random horizontal push
        acts = {a: np.append(rng.uniform(-1, 1, 2), -1.0).astype(np.float32) for a in env.agents}
        _, _, terms, truncs, infos = env.step(acts)
        if any(terms.values()) or any(truncs.values()):
            return env.unwrapped.core.metrics.collisions[0] > 0
    return env.unwrapped.core.metrics.collisions[0] > 0


def test_parallel_wrapper_off_is_the_env_and_on_reports_and_avoids():
    seed = 4
    plain, off = vapf_env.parallel_env("random"), SafetyParallelEnv(vapf_env.parallel_env("random"),
                                                                     SafetyConfig(enabled=False))
    plain.reset(seed=seed)
    off.reset(seed=seed)
    rng1, rng2 = np.random.default_rng(0), np.random.default_rng(0)
    for _ in range(60):
        o1, r1, *_ = plain.step(_random_actions(rng1, plain.agents))
        o2, r2, _, _, infos = off.step(_random_actions(rng2, off.agents))
        assert all(o1[a].tobytes() == o2[a].tobytes() for a in o1) and r1 == r2
        assert all(infos[a]["safety_intervention"] is False for a in infos)
    assert off.intervention_rate == 0.0
    with pytest.raises(ValueError, match="ResidualParallelEnv\\(SafetyParallelEnv"):
        SafetyParallelEnv(ResidualParallelEnv(vapf_env.parallel_env("paper"), _expert()))
    # on: random scenario, an aggressive policy, a few seeds
    unsafe = sum(_collided_pz(vapf_env.parallel_env("random"), s) for s in range(3))
    env = SafetyParallelEnv(vapf_env.parallel_env("random"))
    safe = sum(_collided_pz(env, s) for s in range(3))
    assert unsafe == 3 and safe == 0
    assert 0.0 < env.intervention_rate < 1.0


def test_parallel_wrapper_passes_a_leader_agent_through():
    env = SafetyParallelEnv(vapf_env.parallel_env("random", leader="agent"))
    env.reset(seed=0)
    acts = {a: np.array([0.0, 0.0, -1.0], np.float32) for a in env.agents}
    for _ in range(100):
        _, _, terms, truncs, infos = env.step(acts)
        assert "safety_intervention" not in infos["leader"] and "safety_intervention" in infos["follower_0"]
        if any(terms.values()) or any(truncs.values()):
            break
    assert env.unwrapped.core.metrics.collisions[0] == 0


def _expert():
    from agents import CompositeVAPF

    return CompositeVAPF()


def test_residual_outside_safety_filters_the_composed_action():
    env = ResidualParallelEnv(SafetyParallelEnv(vapf_env.parallel_env("random")), _expert())
    env.reset(seed=2)
    seen = False
    for _ in range(300):
        obs, _, terms, truncs, infos = env.step({a: np.array([1.0, 0.0, -1.0], np.float32) for a in env.agents})
        for a in infos:
            assert {"safety_intervention", "safety_intervention_rate", "safe_action", "applied_action"} <= set(infos[a])
            if infos[a]["safety_intervention"]:
                seen = True
                assert not np.array_equal(infos[a]["safe_action"], infos[a]["applied_action"])
            else:
                np.testing.assert_array_equal(infos[a]["safe_action"], infos[a]["applied_action"])
        if any(terms.values()) or any(truncs.values()):
            break
    assert seen and env.unwrapped.core.metrics.collisions[0] == 0


def test_gym_wrapper_off_is_identical_and_on_reports():
    seed = 1
    plain = gym.make("vapf_env/Formation-v0", scenario="random").unwrapped
    off = SafetyActionEnv(gym.make("vapf_env/Formation-v0", scenario="random").unwrapped, SafetyConfig(enabled=False))
    on = SafetyActionEnv(gym.make("vapf_env/Formation-v0", scenario="random").unwrapped)
    for e in (plain, off, on):
        e.reset(seed=seed)
    a = np.tile([0.0, 0.0, -1.0], 3).astype(np.float32)  # full thrust at the floor
    for _ in range(300):
        o1, r1, t1, u1, _ = plain.step(a)
        o2, r2, t2, u2, i2 = off.step(a)
        assert o1.tobytes() == o2.tobytes() and r1 == r2 and (t1, u1) == (t2, u2)
        assert not i2["safety_intervention"].any()
        if t1 or u1:
            break
    assert plain.core.metrics.collisions[0] > 0
    for _ in range(300):
        _, _, t3, u3, i3 = on.step(a)
        assert i3["safety_intervention"].shape == (3,) and i3["safety_intervention_rate"].shape == (3,)
        if t3 or u3:
            break
    assert on.unwrapped.core.metrics.collisions[0] == 0
    assert on.intervention_rate > 0


def test_vec_env_flag_off_is_identical_and_on_reports_and_avoids():
    pytest.importorskip("stable_baselines3")
    from vapf_env.vec_env import VecFormationEnv

    kw = dict(num_envs=3, scenario="random", seed=5)
    plain, off, on = VecFormationEnv(**kw), VecFormationEnv(**kw, safety=SafetyConfig(enabled=False)), \
        VecFormationEnv(**kw, safety=SafetyConfig())
    assert VecFormationEnv(**kw).safety is None and plain.safety_intervention_rate is None
    for v in (plain, off, on):
        v.reset()
    rng = np.random.default_rng(0)
    collided = {"plain": 0, "on": 0}
    for _ in range(150):
        a = np.concatenate([rng.uniform(-1, 1, (9, 2)), -np.ones((9, 1))], axis=1).astype(np.float32)
        o1, r1, d1, i1 = plain.step(a)
        o2, r2, d2, i2 = off.step(a)
        o3, r3, d3, i3 = on.step(a)
        assert o1.tobytes() == o2.tobytes() and r1.tobytes() == r2.tobytes() and (d1 == d2).all()
        assert all(set(i) >= {"safety_intervention", "safety_intervention_rate"} for i in i3)
        assert not any(i["safety_intervention"] for i in i2)
        collided["plain"] += sum(bool(i.get("metrics", {}).get("collisions")) for i in i1[::3])
        collided["on"] += sum(bool(i.get("metrics", {}).get("collisions")) for i in i3[::3])
    assert collided["plain"] > 0 and collided["on"] == 0
    assert 0 < on.safety_intervention_rate < 1
    with pytest.raises(ValueError, match="SafetyConfig"):
        VecFormationEnv(**kw, safety={"margin": 0.1})


def test_vec_env_residual_mode_filters_after_composition():
    pytest.importorskip("stable_baselines3")
    from vapf_env.vec_env import VecFormationEnv

    v = VecFormationEnv(num_envs=2, scenario="random", seed=0, expert=_expert(), safety=SafetyConfig())
    v.reset()
    for _ in range(200):
        _, _, _, infos = v.step(np.tile([[0.0, 0.0, -1.0]], (6, 1)).astype(np.float32))
    assert v.core.metrics.collisions.sum() == 0 and v.safety_intervention_rate > 0


def test_filter_state_uses_the_state_config_and_disabled_is_identity():
    core = vapf_env.FormationCore("random", num_envs=4)
    core.reset(seed=0)
    s = core.state
    mu = np.tile([0.0, 0.0, -1e3], (4, 3, 1))
    off, hit = filter_state(s, mu, SafetyConfig(enabled=False))
    assert off.tobytes() == mu.tobytes() and not hit.any()
    # a follower just above the floor (the core's floor: r_drone of the scenario) diving at it
    low = s.replace(pos=s.pos.copy(), vel=s.vel.copy())
    low.pos[:, 0, 2] = s.config.r_drone + 0.06
    low.vel[:, 0] = [0.0, 0.0, -1.0]
    out, hit = filter_state(low, mu)
    assert hit[:, 0].all() and (out[:, 0, 2] > 0).all() and (np.linalg.norm(out[:, 0], axis=1) <= s.config.a_max + 1e-9).all()
    hit_floor, _, _ = collisions(low.pos, s.obstacle_center, s.obstacle_radius, s.obstacle_height,
                                 s.obstacle_active, r_drone=s.config.r_drone, floor=s.config.floor)
    assert s.config.floor and not hit_floor.any()


def test_vapf_eval_safety_flag_is_opt_in(tmp_path, capsys):
    import json

    from train.eval import main

    plain, safe = tmp_path / "plain.json", tmp_path / "safe.json"
    assert main(["--scenario", "collinear", "--policy", "composite", "--seeds", "0", "--no-progress",
                 "--json", str(plain)]) == 0
    assert "interv." not in capsys.readouterr().out
    assert main(["--scenario", "collinear", "--policy", "composite", "--seeds", "0", "--no-progress",
                 "--json", str(safe), "--safety", "--safety-margin", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "interv." in out and "safety filter" in out
    (p,), (s,) = json.loads(plain.read_text()), json.loads(safe.read_text())
    assert "safety_intervention_rate" not in p and "safety" not in p
    assert 0.0 <= s["safety_intervention_rate"] <= 1.0 and s["safety"]["margin"] == 0.1
    for bad, word in ((["--safety-brake", "0.5"], "needs --safety"), (["--safety", "--safety-brake", "2"], "brake")):
        with pytest.raises(SystemExit):
            main(["--seeds", "0", "--no-progress"] + bad)
        assert word in capsys.readouterr().err
