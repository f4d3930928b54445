"""The composite law's vertical senses and its stall escape (docs/design.md, "Vertical senses" and
"Stall escape"), against the paper's law as published (``composite-paper``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents import CompositePaperVAPF, CompositeVAPF
from train.eval import rollout
from vapf_env import dynamics, laws
from vapf_env.backend import available_backends, use_backend
from vapf_env.config import Gains
from vapf_env.scenarios import get_scenario

#: barrier and approach damping off: μ − F_des is the rotational term alone (no floor barrier either)
VORTEX_ONLY = Gains(k_o=0.0, k_n=0.0)
BACKENDS = available_backends()


def _field(center, radius, height, *, floor=True, inflate=0.0):
    return laws.obstacle_field(np.array([[center]], float), np.array([[radius]], float), np.array([[height]], float),
                               np.ones((1, 1), bool), r_drone=0.1, floor=floor, inflate=inflate)


def _states_around(field, count, rng):
    """``count`` drones inside the obstacle's influence region, with random velocities and F_des."""
    u = rng.normal(size=(count, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rho = rng.uniform(1.05, 2.3, (count, 1))
    axes = np.array([field.a[0, 0], field.a[0, 0], field.b[0, 0]])
    p = field.center[0, 0] + rho * u * axes
    v = rng.normal(size=(count, 3)) * rng.choice([0.0, 0.02, 1.5], size=(count, 1))
    f = rng.normal(size=(count, 3)) * 3
    return p[None], v[None], f[None]


def _rotational(backend, p, v, f, field, code, keep):
    latch = np.full(p.shape[:2] + (1,), code, np.int8)
    with use_backend(backend) as be:
        mu, out, inside = be.avoidance(p, v, f, field, latch, VORTEX_ONLY, floor=False, r_drone=0.1,
                                       floor_length=0.5, keep_vertical=keep)
    assert inside.all() and np.array_equal(out, latch)
    return (mu - f)[0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_latched_over_never_points_down_at_a_squat_cylinder(backend):
    """A squat cylinder (r 2.5, h 1.2, on the floor: going under is not allowed). Wherever the
    cylinder is still ahead along F_des, a latched "over" (and an "under", which is not allowed there)
    pushes up or level with the kept senses; the paper's tangent, recomputed from the heading, points
    down for many of the same states."""
    field = _field((8.0, 0.0, 0.6), 2.5, 1.2)
    assert not field.under_allowed[0, 0]
    p, v, f = _states_around(field, 4000, np.random.default_rng(0))
    d = p[0] - field.center[0, 0]
    ahead = (d[:, 0] * f[0, :, 0] + d[:, 1] * f[0, :, 1]) < 0
    approach = (d * f[0]).sum(axis=1) < 0
    for code in (laws.LATCH_V_POS, laws.LATCH_V_NEG, laws.LATCH_V_POS | laws.LATCH_ESCAPED):
        kept = _rotational(backend, p, v, f, field, code, True)
        assert (kept[ahead, 2] >= 0).all()
        assert (kept[ahead & approach, 2] > 0).mean() > 0.9
    literal = _rotational(backend, p, v, f, field, laws.LATCH_V_POS, False)
    assert (literal[ahead & approach, 2] < 0).sum() > 100


@pytest.mark.parametrize("backend", BACKENDS)
def test_under_only_where_it_is_allowed_at_a_floating_cylinder(backend):
    """A floating cylinder (bottom 2 m above the floor: going under is allowed): a latched "under"
    stays under (pushes down or level) and "over" stays over wherever the cylinder is ahead."""
    field = _field((8.0, 0.0, 3.0), 1.0, 1.2)
    assert field.under_allowed[0, 0]
    p, v, f = _states_around(field, 4000, np.random.default_rng(1))
    d = p[0] - field.center[0, 0]
    ahead = (d[:, 0] * f[0, :, 0] + d[:, 1] * f[0, :, 1]) < 0
    under = _rotational(backend, p, v, f, field, laws.LATCH_V_NEG, True)
    over = _rotational(backend, p, v, f, field, laws.LATCH_V_POS, True)
    assert (under[ahead, 2] <= 0).all() and (over[ahead, 2] >= 0).all()
    np.testing.assert_allclose(under, -over, rtol=1e-12, atol=1e-12)  # the two senses of one tangent


def _leader_over(mode, field, start, goal, steps=150):
    p, v = np.array([start], float), np.zeros((1, 3))
    latch, zmin = np.zeros((1, 1), np.int8), np.inf
    for _ in range(steps):
        mu, latch, _ = laws.leader_control(mode, p, v, np.array([goal], float), np.zeros((1, 3)), field, latch,
                                           Gains(), floor=True, r_drone=0.1, floor_length=0.5)
        p, v, _ = dynamics.integrate(p, v, mu, dt=0.02, a_max=6.0, v_max=3.0)
        zmin = min(zmin, float(p[0, 2]))
    return zmin, latch


def test_the_leader_does_not_dive_over_a_squat_envelope():
    """`squat` seed 28's first cylinder with its envelope inflated by r_a (as the rigid leader sees it):
    the paper's leader law latches "over" and dives from 1.5 m into the floor in 1.3 s; the composite
    law, with the same latch, does not descend."""
    s = get_scenario("squat").build(np.random.default_rng(28))
    o = s.obstacles[0]
    field = _field(o.center, o.radius, o.height, inflate=1.0)
    z_paper, latch_paper = _leader_over("composite-paper", field, s.leader, s.target.start)
    z_new, latch_new = _leader_over("composite", field, s.leader, s.target.start)
    assert latch_paper[0, 0] == latch_new[0, 0] == laws.LATCH_V_POS
    assert z_paper < 0.1
    assert z_new >= s.leader[2] - 1e-9


# ----------------------------------------------------------------------------- the stall escape
def test_escape_trigger_fires_once_per_period():
    timer = np.cumsum(np.full(200, 0.02))  # a continuous stall of 4 s, sampled every 0.02 s
    fired = laws.escape_trigger(timer, 0.02, 1.0)
    assert np.flatnonzero(fired).tolist() == [49, 99, 149, 199]  # at 1, 2, 3 and 4 s
    assert not laws.escape_trigger(np.zeros(3), 0.02, 1.0).any()


def test_escape_latch_switches_deterministically():
    E = laws.LATCH_ESCAPED
    before = np.array([[[laws.LATCH_NONE, laws.LATCH_H_POS, laws.LATCH_H_NEG, laws.LATCH_V_POS, laws.LATCH_V_NEG,
                         laws.LATCH_H_POS | E, laws.LATCH_H_NEG | E, laws.LATCH_V_POS | E]]], np.int8)
    after, escaped = laws.escape_latch(before, np.array([[True]]))
    assert after.tolist() == [[[0, laws.LATCH_H_NEG | E, laws.LATCH_H_POS | E, laws.LATCH_H_POS | E,
                                laws.LATCH_V_POS | E, laws.LATCH_V_POS | E, laws.LATCH_V_POS | E,
                                laws.LATCH_H_POS | E]]]
    assert escaped.tolist() == [[True]]
    same, escaped = laws.escape_latch(before, np.array([[False]]))
    assert np.array_equal(same, before) and not escaped.any()
    none, escaped = laws.escape_latch(np.zeros((1, 1, 3), np.int8), np.array([[True]]))
    assert not none.any() and not escaped.any()  # nothing latched: nothing to switch


def test_the_cluster_sense_frees_pockets_and_the_stall_escape_is_counted():
    """`pocket` seeds 0–9: the paper's law is trapped in every pocket (stalls, or collides); the
    composite law (the cluster sense, the leader pulled to the cluster's edge) never stalls there
    and always succeeds. `random` seeds 218, 244 and 295 (found by searching 0–499 on 0.6; on 0.5,
    without the formation feedback, 358, 482, 366 and 244): the composite's escape triggers (``stall_escapes`` counts the stall timers' triggers, ``hold_escapes`` the
    leader's hold timer's, the expert the follower latches it switched) and every episode still
    succeeds. Both deterministic."""
    seeds = list(range(10))
    paper, _ = rollout("pocket", CompositePaperVAPF(), seeds)
    new, _ = rollout("pocket", CompositeVAPF(), seeds)
    assert not any(r["success"] for r in paper) and sum(r["local_minima"] > 0 for r in paper) >= 8
    assert all(r["success"] and r["local_minima"] == 0 and r["collisions"] == 0 for r in new)
    expert = CompositeVAPF()
    escaped, _ = rollout("random", expert, [218, 244, 295])
    again, _ = rollout("random", CompositeVAPF(), [218, 244, 295])
    assert json.dumps(escaped) == json.dumps(again)  # (NaN-safe equality)
    assert all(r["stall_escapes"] + r["hold_escapes"] > 0 and r["success"] and r["collisions"] == 0 for r in escaped)
    assert escaped[0]["hold_escapes"] > 0 == escaped[0]["stall_escapes"]  # 218: the leader's hold timer first
    assert expert.escapes is not None and expert.escapes[1] > 0  # 244: a follower's latch switched


def test_no_escape_where_nothing_stalls():
    """On `paper` and 10 forest seeds no agent is ever slow for half the stall time: no trigger."""
    for scenario, seeds in (("paper", [0]), ("forest", list(range(10)))):
        res, _ = rollout(scenario, CompositeVAPF(), seeds)
        assert all(r["stall_escapes"] == 0 for r in res)


def test_stall_step_backends_agree_and_are_idempotent():
    """The followers' stall timers (laws.stall_step): both backends bit for bit, restarted on fresh
    lanes, advanced once per env step, never at step 0, and held at rest near the goal."""
    rng = np.random.default_rng(4)
    b, n, dt, esc = 64, 3, 0.02, 0.5
    timer = rng.choice([0.0, 0.47, 0.48, 0.49, 0.98, 1.2], size=(b, n))
    last = rng.integers(0, 5, b)
    fresh = rng.random(b) < 0.2
    step = np.where(rng.random(b) < 0.3, last, last + 1)
    step[:3] = 0
    vel = rng.normal(size=(b, n, 3)) * rng.choice([0.0, 0.01, 1.0], size=(b, n, 1))
    pl = rng.normal(size=(b, 3))
    pt = pl + rng.normal(size=(b, 3)) * rng.choice([0.1, 3.0], size=(b, 1))
    kw = dict(dt=dt, stall_speed=0.05, goal_radius=0.5, escape_time=esc)
    out = {}
    for name in BACKENDS:
        with use_backend(name) as be:
            out[name] = be.stall_step(timer, last, fresh, step, vel, pl, pt, **kw)
    ref_t, ref_trig = out["numpy"]
    for t, trig in out.values():
        np.testing.assert_array_equal(t, ref_t)
        np.testing.assert_array_equal(trig, ref_trig)
    slow = (np.linalg.norm(vel, axis=2) < 0.05) & (np.linalg.norm(pl - pt, axis=1) > 0.5)[:, None] & (step > 0)[:, None]
    new = step != np.where(fresh, -1, last)
    base = np.where(fresh[:, None], 0.0, timer)
    np.testing.assert_allclose(ref_t, np.where(new[:, None], np.where(slow, base + dt, 0.0), base))
    assert not ref_trig[~new].any() and not ref_t[:3].any()
    assert ref_trig.any()  # some timer crossed a multiple of the escape time
    # called again at the same step: the same timers, no trigger
    again_t, again_trig = laws.stall_step(ref_t, step, np.zeros(b, bool), step, vel, pl, pt, **kw)
    np.testing.assert_array_equal(again_t, ref_t)
    assert not again_trig.any()


def test_a_straggler_runs_its_stall_timer_while_the_leader_is_at_the_target():
    """laws.stall_step with the followers' positions: a slow follower further than ``straggle`` from
    the leader counts as stalled even where the leader is within the goal radius of the target (a
    follower left behind a cluster); one within it, or a moving one, does not; both backends bit for
    bit, and without positions the metric's definition alone."""
    b, n, dt = 4, 3, 0.02
    pl = np.zeros((b, 3))
    pt = np.zeros((b, 3))  # every leader at its target
    pt[3] = (5.0, 0.0, 0.0)  # ... but lane 3's
    pos = np.tile([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]], (b, 1, 1))
    pos[0, 0] = (5.0, 0.0, 0.0)  # lane 0: follower 0 is 5 m away
    pos[1, 1] = (0.0, 2.9, 0.0)  # lane 1: follower 1 within 3 m
    pos[2, 2] = (np.nan, 0.0, 0.0)  # lane 2: a NaN position is no straggler
    vel = np.zeros((b, n, 3))
    vel[0, 1] = (1.0, 0.0, 0.0)  # a moving follower
    timer, last, fresh, step = np.full((b, n), 0.49), np.full(b, 9), np.zeros(b, bool), np.full(b, 10)
    kw = dict(dt=dt, stall_speed=0.05, goal_radius=0.5, escape_time=0.5)
    want_t = np.zeros((b, n))
    want_t[0, 0] = 0.51
    want_t[3] = 0.51  # the leader far: the metric's definition
    for name in BACKENDS:
        with use_backend(name) as be:
            t, trig = be.stall_step(timer, last, fresh, step, vel, pl, pt, pos=pos, straggle=3.0, **kw)
            np.testing.assert_allclose(t, want_t)
            np.testing.assert_array_equal(trig, want_t > 0)
            t0, _ = be.stall_step(timer, last, fresh, step, vel, pl, pt, **kw)
            np.testing.assert_allclose(t0, np.where(np.arange(b)[:, None] == 3, 0.51, 0.0) * np.ones(n))


def test_the_straggler_arguments_are_checked_by_name():
    b, n = 2, 3
    args = (np.zeros((b, n)), np.zeros(b, np.int64), np.zeros(b, bool), np.ones(b, np.int64), np.zeros((b, n, 3)),
            np.zeros((b, 3)), np.zeros((b, 3)))
    kw = dict(dt=0.02, stall_speed=0.05, goal_radius=0.5, escape_time=0.5)
    for name in BACKENDS:
        with use_backend(name) as be:
            with pytest.raises(ValueError, match=r"pos must have the velocities' shape \(2, 3, 3\), got \(2, 3\)"):
                be.stall_step(*args, pos=np.zeros((b, n)), straggle=3.0, **kw)
            for bad in (float("nan"), -1.0, "3", True):
                with pytest.raises(ValueError, match="straggle must be a radius >= 0"):
                    be.stall_step(*args, pos=np.zeros((b, n, 3)), straggle=bad, **kw)
            t, _ = be.stall_step(*args, pos=np.zeros((b, n, 3)), straggle=float("inf"), **kw)
            assert not t.any()


def test_an_escaped_follower_is_not_gated_where_its_way_looks_clear():
    """clusters.gate: an entry the agent's way no longer crosses gets LATCH_PASS (no vortex), but for
    the followers (``keep_escaped``) not an entry a stall escape switched; the leader's still does."""
    from vapf_env import clusters

    E = laws.LATCH_ESCAPED
    memory = np.array([[[laws.LATCH_H_POS, laws.LATCH_H_NEG | E, laws.LATCH_V_POS | E, laws.LATCH_NONE]]], np.int8)
    in_cluster = np.ones((1, 1, 4), bool)
    blocked = np.zeros((1, 1, 4), bool)
    P = laws.LATCH_PASS
    assert clusters.gate(memory, in_cluster, blocked).tolist() == [[[P, P, P, 0]]]
    assert clusters.gate(memory, in_cluster, blocked, keep_escaped=True).tolist() == [[[P, memory[0, 0, 1],
                                                                                         memory[0, 0, 2], 0]]]


def test_a_follower_left_behind_after_the_leader_arrived_escapes():
    """``random`` seed 155: the leader reaches the target while follower 0 is held between two
    cylinders of a cluster whose gap its way to the leader seems to pass (5 m behind). Its stall
    timer runs as a straggler's, the escape switches its side, the switched entries are not gated,
    and it rejoins: the episode succeeds, with no stall event (before: E 1.76 m, no success)."""
    expert = CompositeVAPF()
    res, _ = rollout("random", expert, [155])
    r = res[0]
    assert r["success"] and r["local_minima"] == 0 and r["collisions"] == 0
    assert r["formation_error_mean"] < 1.2
    assert expert.escapes.sum() >= 1 and r["stall_escapes"] == 0  # the straggler's escapes, not the metric's


def test_the_leader_escapes_when_its_formation_is_held():
    """The composite leader's escape timer (core.formation_stall_timer): its own stall timer, or,
    where longer, the time every follower has been slow (the shortest follower timer)."""
    from vapf_env.core import formation_stall_timer

    timer = np.array([[1.2, 1.5, 0.9, 0.1],   # every follower slow for ≥ 0.9 s, the leader creeping
                      [1.2, 0.0, 0.9, 0.1],   # one follower moving: the leader's own
                      [0.0, 0.0, 0.0, 2.0]])  # the leader stalled
    assert formation_stall_timer(timer).tolist() == [0.9, 0.1, 2.0]


def test_the_leader_escapes_when_it_stays_in_place_while_its_followers_jitter():
    """random seed 218 (0.6; on 0.5, without the formation feedback, seed 244, where the leader
    halted in a cluster's gap 6.3 m from the target): the composite leader stays in place for
    longer than the hold grace. Its hold timer (MetricsAccumulator.update: the time within
    goal_radius of one point, far from the target) runs its escape after the hold grace, before any
    follower's stall timer counts a stall event, and the episode succeeds."""
    from vapf_env.core import FormationCore
    from vapf_env.step import hold_grace

    core = FormationCore("random", num_envs=2)
    core.reset(seed=218)  # lanes: seeds 218 and 219
    assert hold_grace(core.config) == 1.5 * core.config.stall_time
    expert = CompositeVAPF()
    seen = []
    while not core.state.step.max() >= core.horizon_steps:
        fol, lead = expert.act(core.state)
        res = core.step(fol * core.config.a_max, lead * core.config.a_max)
        seen.append(core.metrics.hold_time.copy())
        if res.terminated[0] or res.truncated[0]:
            break
    m = core.episode_metrics(0)
    assert m["success"] and m["local_minima"] == 0 and m["collisions"] == 0
    assert m["hold_escapes"] >= 1  # the escape came from the hold timer, and was counted
    peak = np.max(seen, axis=0)
    assert peak[0] > hold_grace(core.config)  # the leader did stay in place that long
    d = np.linalg.norm(core.state.leader_pos - core.state.target_pos, axis=-1)
    assert core.metrics.hold_time[d <= core.config.goal_radius].tolist() == [0.0] * int((d <= core.config.goal_radius).sum())



def test_hold_escapes_count_only_the_triggers_that_the_hold_timer_makes():
    """``vapf_env.step.hold_timer`` on a core's accumulator: the composite leader's escape timer is the formation's stall
    timer or, where longer, its hold time beyond the hold grace; ``hold_escapes`` counts the
    triggers (whole multiples of the escape time) that came from the hold timer, once each."""
    from vapf_env.core import FormationCore
    from vapf_env.step import escape_time, hold_grace, hold_timer

    core = FormationCore("forest", num_envs=3)
    core.reset(seed=3)
    c = core.config
    grace, esc = hold_grace(c), escape_time(c)
    # lane 0: held one escape time past the grace; lane 1: the same, but the formation's own stall
    # timer is longer (its trigger, not a hold escape); lane 2: held for less than the grace
    core.metrics.hold_time[:] = [grace + esc, grace + esc, grace - c.dt]

    def held(timer):
        m = core.metrics
        return hold_timer(timer, m.hold_time, m.hold_escapes, grace=grace, dt=c.dt, escape_time=esc)
    timer = held(np.array([0.0, 1.5 * esc, 0.0]))
    assert timer.tolist() == [esc, 1.5 * esc, 0.0]
    assert core.metrics.hold_escapes.tolist() == [1, 0, 0]
    core.metrics.hold_time += c.dt  # one step later: no new multiple reached
    held(np.zeros(3))
    assert core.metrics.hold_escapes.tolist() == [1, 0, 0]
    core.reset(mask=np.array([True, False, False]))  # a new episode starts at 0
    assert core.metrics.result()["hold_escapes"].tolist() == [0, 0, 0]
    assert core.metrics.hold_time[0] == 0.0
    # the paper's literal law has no hold timer
    paper = FormationCore("forest", num_envs=1, leader="composite-paper")
    assert not paper._hold_escape


def test_the_unit_heading_is_the_trig_heading_to_rounding():
    """laws.travel_direction's ``unit`` heading (the composite's, laws.law_options): h/|h| where |h| is
    in UNIT_HEADING_RANGE, within a few ulps of (cos Φ, sin Φ) and of norm 1; outside that range (no
    horizontal component, subnormal, huge, infinite, NaN) exactly the trig heading; the paper's law
    keeps the trig heading."""
    rng = np.random.default_rng(5)
    b = 20000
    v = rng.normal(size=(1, b, 3)) * 10.0 ** rng.uniform(-3, 3, (1, b, 1))
    f = rng.normal(size=(1, b, 3))
    ux, uy = laws.travel_direction(v, f, 0.05, unit=True)
    tx, ty = laws.travel_direction(v, f, 0.05)
    assert np.abs(ux - tx).max() <= 4e-16 and np.abs(uy - ty).max() <= 4e-16
    assert np.abs(np.hypot(ux, uy) - 1.0).max() <= 4e-16
    slow = laws.norm(v) < 0.05
    hx, hy = np.where(slow, f[..., 0], v[..., 0]), np.where(slow, f[..., 1], v[..., 1])
    n = np.sqrt(hx * hx + hy * hy)
    assert np.array_equal(ux, hx / n) and np.array_equal(uy, hy / n)  # (every |h| here is in range)
    edge = np.array([[[0.0, 0.0, 1.0], [-0.0, 0.0, 0.0], [1e-160, -1e-161, 0.0], [-1e200, 1e199, 0.0],
                      [np.inf, 1.0, 0.0], [np.nan, 1.0, 0.0], [3.0, -4.0, 0.0]]])
    with np.errstate(all="ignore"):
        eu = laws.travel_direction(edge, edge, 0.05, unit=True)
        et = laws.travel_direction(edge, edge, 0.05)
    for got, want in zip(eu, et):
        np.testing.assert_array_equal(got[:, :6], want[:, :6])  # the trig heading beyond the range
    assert (eu[0][0, 6], eu[1][0, 6]) == (3.0 / 5.0, -4.0 / 5.0)
    assert laws.law_options("composite")[2] and not any(laws.law_options(m)[2] for m in laws.LAW_MODES
                                                          if m != "composite")
