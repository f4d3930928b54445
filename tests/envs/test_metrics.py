"""Metrics on hand-built trajectories, and the online accumulator against the pure helpers."""

import itertools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vapf_env.metrics import (MetricsAccumulator, StepMeasures, count_stalls, formation_error, path_length,
                              reconfiguration_time, separation_variation, thomson_template)


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 9])
def test_formation_error_zero_for_rotated_permuted_template(n):
    t = thomson_template(n, 1.0)
    rots = Rotation.random(6, random_state=n).as_matrix()
    rng = np.random.default_rng(n)
    rel = []
    for r in rots:
        perm = rng.permutation(n)
        rel.append((t @ r.T)[perm])
    e = formation_error(np.array(rel), t)
    assert np.all(e < 1e-6), e


def test_formation_error_known_value():
    t = thomson_template(3, 1.0)
    # radial scaling by 1.13 (the expert's equilibrium) gives E = 0.13 exactly
    e = formation_error((1.13 * t)[None], t)
    assert e[0] == pytest.approx(0.13, abs=1e-12)
    # one drone displaced by 0.3 along z: E = 0.3/sqrt(3) is an upper bound, rotation can only help
    rel = t.copy()
    rel[0, 2] += 0.3
    e = formation_error(rel[None], t)[0]
    assert 0 < e <= 0.3 / math.sqrt(3) + 1e-12


def test_formation_error_against_brute_force_kabsch():
    rng = np.random.default_rng(3)
    for n in (3, 4):
        t = thomson_template(n)
        rel = rng.normal(size=(20, n, 3))
        got = formation_error(rel, t)
        for b in range(20):
            best = np.inf
            for perm in itertools.permutations(range(n)):
                h = rel[b].T @ t[list(perm)]
                u, s, vt = np.linalg.svd(h)
                d = np.sign(np.linalg.det(u @ vt))
                rot = u @ np.diag([1, 1, d]) @ vt
                best = min(best, np.sqrt(((rel[b] - t[list(perm)] @ rot.T) ** 2).sum() / n))
            assert got[b] == pytest.approx(best, abs=1e-9)


def test_thomson_template_properties():
    t3 = thomson_template(3, 2.0)
    np.testing.assert_allclose(np.linalg.norm(t3, axis=1), 2.0)
    d = np.linalg.norm(t3[:, None] - t3[None], axis=2)
    np.testing.assert_allclose(d[np.triu_indices(3, 1)], 2.0 * math.sqrt(3))
    t4 = thomson_template(4)
    d4 = np.linalg.norm(t4[:, None] - t4[None], axis=2)[np.triu_indices(4, 1)]
    np.testing.assert_allclose(d4, math.sqrt(8 / 3), atol=1e-4)  # regular tetrahedron
    assert thomson_template(9) is not None and thomson_template(9).shape == (9, 3)


def test_path_length_of_known_polyline():
    poly = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12], [3, 4, 12]], float)
    assert path_length(poly) == pytest.approx(5 + 12)


def test_reconfiguration_time_of_constructed_error():
    dt = 0.1
    t = np.arange(0, 10, dt)
    inside = (t >= 1.0) & (t < 3.0)  # last inside sample at t = 2.9
    err = np.where(t < 4.0, 0.5, 0.1)
    err[(t >= 4.5) & (t < 4.7)] = 0.3  # a blip restarts the 1 s window at 4.7
    got = reconfiguration_time(t, err, inside, tol=0.2, hold=1.0)
    assert got == pytest.approx(4.7 - 2.9)
    assert math.isnan(reconfiguration_time(t, err, np.zeros_like(inside)))
    assert math.isnan(reconfiguration_time(t, np.full_like(t, 0.5), inside))


def test_stall_detection_on_constructed_stop():
    dt = 0.05
    k = 200
    speed = np.ones((k, 2))
    speed[40:100, 0] = 0.0  # 3 s stop of agent 0: one event
    speed[120:150, 1] = 0.0  # 1.5 s stop of agent 1: no event
    far = np.ones(k, bool)
    assert count_stalls(speed, far, dt) == 1
    far[:] = False  # leader at the target: stopping is not a stall
    assert count_stalls(speed, far, dt) == 0


def _accumulate(pos, leader, err, inside, dt):
    k, n = pos.shape[:2]
    acc = MetricsAccumulator(1, n, tol=0.2, hold=1.0, stall_speed=0.05, stall_time=2.0, goal_radius=0.5)
    speeds = np.zeros(n + 1)
    for i in range(1, k):
        vel = (pos[i] - pos[i - 1]) / dt
        speeds = np.concatenate([np.linalg.norm(vel, axis=1), [np.linalg.norm(leader[i] - leader[i - 1]) / dt]])
        pairs = np.linalg.norm(pos[i][:, None] - pos[i][None], axis=2)[np.triu_indices(n, 1)]
        acc.update(dt, StepMeasures(
            time=np.array([i * dt]), pos_prev=pos[i - 1][None], pos=pos[i][None], leader_prev=leader[i - 1][None],
            leader=leader[i][None], speed_all=speeds[None], leader_far=np.array([True]), error=np.array([err[i]]),
            inside_any=np.array([inside[i]]), collided=np.array([False]), clearance=np.full((1, n, 1), 1.0),
            pairs=pairs[None], alpha=np.zeros((1, n)), beta=np.zeros((1, n)), moving=np.ones((1, n), bool),
            mu=np.zeros((1, n, 3)), bank=np.zeros((1, n))))
    return acc.episode(0)


def test_accumulator_matches_pure_helpers():
    rng = np.random.default_rng(4)
    dt, k, n = 0.05, 300, 3
    pos = np.cumsum(rng.normal(scale=0.01, size=(k, n, 3)), axis=0) + thomson_template(3)
    pos[100:160] = pos[99]  # everybody stops for 3 s
    leader = np.cumsum(rng.normal(scale=0.01, size=(k, 3)), axis=0)
    leader[100:160] = leader[99]
    t = np.arange(k) * dt
    inside = (t > 1) & (t < 2)
    err = np.where(t < 4, 0.5, 0.1)
    ep = _accumulate(pos, leader, err, inside, dt)
    assert ep["path_length"] == pytest.approx(path_length(pos).mean())
    assert ep["leader_path_length"] == pytest.approx(path_length(leader))
    assert ep["reconfiguration_time"] == pytest.approx(reconfiguration_time(t[1:], err[1:], inside[1:]))
    pairs = np.linalg.norm(pos[1:, :, None] - pos[1:, None], axis=3)[:, *np.triu_indices(n, 1)]
    assert ep["separation_variation"] == pytest.approx(separation_variation(pairs))
    assert ep["min_separation"] == pytest.approx(pairs.min())
    speeds = np.concatenate([np.linalg.norm(np.diff(pos, axis=0), axis=2),
                             np.linalg.norm(np.diff(leader, axis=0), axis=1)[:, None]], axis=1) / dt
    assert ep["local_minima"] == count_stalls(speeds, np.ones(k - 1, bool), dt) == 4
    assert ep["formation_error_mean"] == pytest.approx(err[1:].mean())
    assert ep["formation_error_max"] == pytest.approx(0.5)


# ----------------------------------------------------------------------------- formation_fit
@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_formation_fit_attains_formation_error(n):
    from vapf_env.metrics import formation_fit

    t = thomson_template(n, 1.3)
    rng = np.random.default_rng(10 + n)
    rel = np.concatenate([t[None] + rng.normal(scale=0.3, size=(40, n, 3)), rng.normal(size=(40, n, 3))])
    slots = formation_fit(rel, t)
    assert slots.shape == rel.shape
    e_fit = np.sqrt(((rel - slots) ** 2).sum(axis=(1, 2)) / n)
    np.testing.assert_allclose(e_fit, formation_error(rel, t), rtol=0, atol=1e-12)
    # every slot set is a rigid image of the template: same pair distances (a permutation of them)
    d_t = np.sort(np.linalg.norm(t[:, None] - t[None], axis=2).ravel())
    d_s = np.sort(np.linalg.norm(slots[:, :, None] - slots[:, None], axis=3).reshape(len(rel), -1), axis=1)
    np.testing.assert_allclose(d_s, np.broadcast_to(d_t, d_s.shape), atol=1e-12)


@pytest.mark.parametrize("n", [3, 4, 6])
def test_formation_fit_zero_at_template_and_equivariant(n):
    from vapf_env.metrics import formation_fit

    t = thomson_template(n, 1.0)
    rots = Rotation.random(5, random_state=n).as_matrix()
    rng = np.random.default_rng(n)
    perms = [rng.permutation(n) for _ in rots]
    ideal = np.array([(t @ r.T)[p] for r, p in zip(rots, perms)])
    np.testing.assert_allclose(formation_fit(ideal, t) - ideal, 0.0, atol=1e-12)
    # a perturbed formation: rotating it rotates the slots, permuting the followers permutes them
    rel = t[None] + rng.normal(scale=0.2, size=(1, n, 3))
    slots = formation_fit(rel, t)[0]
    for r, p in zip(rots, perms):
        np.testing.assert_allclose(formation_fit((rel[0] @ r.T)[None], t)[0], slots @ r.T, atol=1e-10)
        np.testing.assert_allclose(formation_fit(rel[:, p], t)[0], slots[p], atol=1e-10)


def test_formation_fit_rejects_bad_input():
    from vapf_env.metrics import formation_fit

    t = thomson_template(3, 1.0)
    with pytest.raises(ValueError, match="shape"):
        formation_fit(np.zeros((2, 3)), t)
    with pytest.raises(ValueError, match="template"):
        formation_fit(np.zeros((1, 4, 3)), t)
    with pytest.raises(ValueError, match="NaN"):
        formation_fit(np.full((1, 3, 3), np.nan), t)
    with pytest.raises(NotImplementedError, match="N=9"):
        formation_fit(np.zeros((1, 9, 3)), thomson_template(9, 1.0))


def heading_wrap_check(update):
    """Check that ``update(acc, dt, measures)`` (a metric update of MetricsAccumulator ``acc``) takes a
    heading that turns through ±π (3.10 → −3.10 rad is a 0.083 rad turn, not 6.2) at the rate of
    the short turn, and a change inside (−π, π] exactly."""
    from vapf_env.metrics import MetricsAccumulator

    b, n, dt = 2, 2, 0.02
    acc = MetricsAccumulator(b, n, tol=0.2, hold=1.0, stall_speed=0.05, stall_time=2.0, goal_radius=0.5)
    turns = [np.array([[3.10, 0.10], [-1.0, 1.0]]), np.array([[-3.10, 0.13], [-1.0, 1.0]])]
    for k, beta in enumerate(turns):
        update(acc, dt, StepMeasures(
            time=np.full(b, dt * (k + 1)), pos_prev=np.zeros((b, n, 3)), pos=np.zeros((b, n, 3)),
            leader_prev=np.zeros((b, 3)), leader=np.zeros((b, 3)), speed_all=np.ones((b, n + 1)),
            leader_far=np.ones(b, bool), error=np.zeros(b), inside_any=np.zeros(b, bool),
            collided=np.zeros(b, bool), clearance=np.full((b, n, 1), 5.0), pairs=np.ones((b, 1)),
            alpha=np.zeros((b, n)), beta=beta, moving=np.ones((b, n), bool), mu=np.zeros((b, n, 3)),
            bank=np.zeros((b, n))))
    rms = acc.result()["heading_rate_rms"]
    short = 2 * np.pi - 6.20
    want0 = np.sqrt(((short / dt) ** 2 + ((0.13 - 0.10) / dt) ** 2) / 2)
    np.testing.assert_allclose(rms[0], want0, rtol=1e-9)
    assert rms[1] == 0.0


def test_heading_rate_wraps_across_pi():
    """The heading rate of a turn through ±π is the short turn's (the numba kernel's update is held
    to the same check in test_kernels.py)."""
    heading_wrap_check(lambda acc, dt, m: acc.update(dt, m))
    heading_wrap_check(lambda acc, dt, m: acc.update(dt=dt, **m._asdict()))  # the keyword form


@pytest.mark.parametrize("n, radius, at_scaled", [(3, 1.144, 1e-6), (6, 1.279, 1e-6), (9, 1.389, 0.04)])
def test_the_laws_equilibrium_radius_against_the_template(n, radius, at_scaled):
    """The unobstructed follower law (Coulomb repulsion against the attraction to the sphere of
    r_a, damped) settles N followers round a resting leader at its own equilibrium radius: the
    Thomson template scaled to that radius (for N = 9 up to a 0.035 m spread of the radii), which
    the formation error at r_a scores as the bias E ≈ (radius − r_a) (docs/metrics.md, "The equilibrium radius")."""
    from vapf_env import dynamics, laws
    from vapf_env.config import Gains
    from vapf_env.metrics import thomson_template

    g = Gains()
    t = thomson_template(n, g.r_a)
    p = (1.2 * t + np.random.default_rng(0).normal(scale=0.05, size=t.shape))[None]
    v, lead = np.zeros_like(p), np.zeros((1, 3))
    for _ in range(8000):
        p, v, _ = dynamics.integrate(p, v, laws.follower_force(p, v, lead, lead, g), dt=0.02, a_max=6.0, v_max=3.0)
    r = np.linalg.norm(p[0], axis=1)
    assert abs(r.mean() - radius) < 1e-3 and np.abs(v).max() < 1e-6
    assert formation_error(p, t)[0] == pytest.approx(radius - g.r_a, abs=0.01)
    assert formation_error(p, r.mean() * t)[0] < at_scaled
    # the scored template (EnvConfig.formation_radius "equilibrium"): metrics.equilibrium_radius
    # finds the radius from the law without a rollout (N <= 6: the rollout's, to 1e-6; N = 9: the
    # root of the mean radial force, 1.381 against the rollout's mean radius 1.389)
    from vapf_env.config import EnvConfig
    from vapf_env.metrics import equilibrium_radius, formation_template

    assert equilibrium_radius(n, g) == pytest.approx(r.mean(), abs=1e-6 if n <= 6 else 0.01)
    assert formation_error(p, formation_template(n, EnvConfig()))[0] < max(at_scaled, 1e-5)
    np.testing.assert_array_equal(formation_template(n, EnvConfig(formation_radius="r_a")), t)


def test_equilibrium_radius_solves_the_triangle_balance():
    """N = 3 on a triangle of radius R: the cubic attraction k_s R (R² − r_a²) balances the two
    neighbours' Coulomb push k_r / (√3 R²) (side R√3, each at 30° off the radial)."""
    from vapf_env.config import Gains
    from vapf_env.metrics import equilibrium_radius

    for g in (Gains(), Gains(r_a=2.0), Gains(k_r=1.0, k_s=8.0)):
        r = equilibrium_radius(3, g)
        assert g.k_s * r * (r * r - g.r_a**2) == pytest.approx(g.k_r / (np.sqrt(3.0) * r * r), rel=1e-9)
        assert r > g.r_a
    assert equilibrium_radius(3, Gains(k_r=1.0)) < equilibrium_radius(3, Gains()) < equilibrium_radius(9, Gains())
    for bad in (1, 0, 3.5, True, "3"):
        with pytest.raises(ValueError, match="N >= 2"):
            equilibrium_radius(bad, Gains())


def test_the_leader_hold_timer_anchors_at_the_start_and_restarts_on_leaving_or_arriving():
    """``hold_time``: the time the leader has stayed within goal_radius of one anchor, far from the
    target. The first step of an episode anchors at its start; leaving the ball re-anchors at the
    leader (0 s), so does being near the target; a reset starts again at the next start."""
    dt, r = 0.1, 0.5
    acc = MetricsAccumulator(1, 1, tol=0.2, hold=1.0, stall_speed=0.05, stall_time=2.0, goal_radius=r)

    def step(prev, now, far=True):
        acc.update(dt, StepMeasures(
            time=np.array([0.0]), pos_prev=np.zeros((1, 1, 3)), pos=np.zeros((1, 1, 3)),
            leader_prev=np.array([prev], float), leader=np.array([now], float), speed_all=np.ones((1, 2)),
            leader_far=np.array([far]), error=np.zeros(1), inside_any=np.array([False]), collided=np.array([False]),
            clearance=np.ones((1, 1, 1)), pairs=np.zeros((1, 0)), alpha=np.zeros((1, 1)), beta=np.zeros((1, 1)),
            moving=np.ones((1, 1), bool), mu=np.zeros((1, 1, 3)), bank=np.zeros((1, 1))))
        return acc.hold_time[0], acc.hold_anchor[0].tolist()

    assert step([0, 0, 0], [0.3, 0, 0]) == (dt, [0, 0, 0])          # anchored at the start
    assert step([0.3, 0, 0], [0.45, 0.2, 0])[0] == 2 * dt          # still within 0.5 m of it
    assert step([0.45, 0.2, 0], [0.6, 0, 0]) == (0.0, [0.6, 0, 0])  # left the ball: re-anchored
    assert step([0.6, 0, 0], [0.7, 0, 0])[0] == dt
    assert step([0.7, 0, 0], [0.7, 0, 0], far=False) == (0.0, [0.7, 0, 0])  # at the target
    acc.reset(np.array([True]))
    assert np.isnan(acc.hold_anchor).all() and acc.hold_time[0] == 0.0
    assert step([5, 5, 5], [5, 5, 5]) == (dt, [5, 5, 5])


def test_the_fit_searches_one_assignment_per_symmetry_class_and_equals_the_full_search():
    """best_fit for 3-D templates (N = 4, 5, 6) searches one assignment per class of assignments
    related by the template's rotation symmetries (2, 20 and 30 of N!); the fit equals Kabsch over
    all N! assignments to rounding."""
    from vapf_env.config import EnvConfig
    from vapf_env.metrics import assignment_classes, best_fit, formation_template

    rng = np.random.default_rng(11)
    for n, k in ((4, 2), (5, 20), (6, 30)):
        t = formation_template(n, EnvConfig())
        classes = assignment_classes(t)
        assert classes.shape == (k, n) and not classes.flags.writeable
        assert len({tuple(p) for p in classes}) == k and tuple(classes[0]) == tuple(range(n))
        rel = rng.normal(size=(50, n, 3))
        perms = np.array(list(itertools.permutations(range(n))))
        h = np.einsum("bni,pnj->bpij", rel, t[perms])
        sv = np.linalg.svd(h, compute_uv=False)
        sign = np.where(np.sign(np.linalg.det(h)) == 0, 1.0, np.sign(np.linalg.det(h)))
        full = (sv[..., 0] + sv[..., 1] + sign * sv[..., 2]).max(axis=1)
        np.testing.assert_allclose(best_fit(rel, t), full, rtol=0, atol=1e-12)
    # a template without symmetry keeps every assignment
    odd = rng.normal(size=(4, 3))
    assert assignment_classes(odd).shape == (24, 4)
    for bad, match in ((np.zeros((7, 3)), "shape"), (np.zeros((4, 2)), "shape"), (np.full((4, 3), np.nan), "NaN")):
        with pytest.raises(ValueError, match=match):
            assignment_classes(bad)


@pytest.mark.parametrize("scenario", ["random", "hexagon9"])
def test_the_metrics_of_some_lanes_are_the_full_results_rows(scenario):
    """FormationCore.lanes_metrics / episode_metrics compute the asked lanes only (an autoreset of k
    lanes costs O(k)), with each lane's values the bits of the all-lane result (path_length's mean
    over the followers included: N = 9 sums with numpy's pairwise blocks), and with ``info`` as
    info_metrics gives them."""
    from vapf_env.core import FormationCore
    from vapf_env.metrics import info_metrics

    core = FormationCore(scenario, num_envs=6, horizon=1.0)
    core.seed_lanes(list(range(6)))
    core.reset()
    rng = np.random.default_rng(0)
    n = core.num_followers
    for _ in range(40):
        core.step(rng.uniform(-1, 1, (6, n, 3)) * core.config.a_max)
    full = core.metrics.result()

    def row(i):
        return {k: v.item(i) for k, v in full.items()}

    def same(a, b):
        return a.keys() == b.keys() and all(
            (x != x and y != y) or (x == y and type(x) is type(y)) for x, y in ((a[k], b[k]) for k in a))

    for lanes in ([3], [0, 5, 2], [4, 4, 1], list(range(6))):
        got = core.lanes_metrics(np.array(lanes))
        assert len(got) == len(lanes)
        for i, ep in zip(lanes, got):
            expect = {k: bool(v) if isinstance(v, bool) else v for k, v in row(i).items()}
            assert same(ep, expect), (lanes, i)
            assert same(core.episode_metrics(i), ep)
        # info=True: info_metrics of each (NaN as None), the same types
        undefined = 0
        for ep, info in zip(got, core.lanes_metrics(np.array(lanes), info=True)):
            want = info_metrics(ep)
            assert info.keys() == want.keys()
            assert all(info[k] == want[k] and type(info[k]) is type(want[k]) for k in want)
            undefined += sum(v is None for v in info.values())
        assert undefined > 0  # (reconfiguration_time, time_to_goal: NaN within 1 s)


def test_the_metrics_of_lanes_that_do_not_exist_are_refused():
    from vapf_env.core import FormationCore

    core = FormationCore("paper", num_envs=3)
    core.reset(seed=0)
    assert core.lanes_metrics([]) == []
    for bad, msg in (([3], r"lane\(s\) \[3\] out of range: there are 3 lanes"), ([0, -1], r"\[-1\] out of range"),
                     ([0.5], "lane indices"), ([[0, 1]], "lane indices"), (True, "lane indices")):
        with pytest.raises(ValueError, match=msg):
            core.lanes_metrics(bad)
    with pytest.raises(ValueError, match=r"\[7\] out of range"):
        core.episode_metrics(7)
