"""Obstacle clusters and the formation's shared side (vapf_env.clusters; docs/design.md, "Cluster
sense"): clustering and re-clustering, the side of the shorter way round, the leave rule, the gate,
the followers' shared side, and the numba kernel against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from vapf_env import clusters, laws
from vapf_env.backend import available_backends, resolve
from vapf_env.config import Gains
from vapf_env.core import FormationCore
from vapf_env.scenarios import Obstacle, Scenario, TargetSpec, get_scenario

G = Gains()
WIDTH = clusters.CLUSTER_WIDTH * G.r_a


def _field(centers, radius=0.4, height=3.0, active=None):
    c = np.array(centers, float)[None]
    m = c.shape[1]
    act = np.ones((1, m), bool) if active is None else np.array([active], bool)
    return laws.obstacle_field(c, np.full((1, m), radius), np.full((1, m), height), act, r_drone=0.1, floor=True)


def _labels(field):
    return clusters.cluster_labels(field, G.delta0, WIDTH)[0].tolist()


def test_clusters_are_connected_components_of_near_envelopes():
    # a = √1.5·0.5 = 0.61: 1 m apart (envelopes overlap), a chain 0-1-2 whose ends are 2 m apart,
    # one 2.5 m beyond (gap 1.3 m < the formation's 2.4 m: still one cluster), one 10 m away, one inactive
    f = _field([(0, 0, 1.5), (1, 0, 1.5), (2, 0, 1.5), (4.5, 0, 1.5), (14.5, 0, 1.5), (1, 0.5, 1.5)],
               active=[True, True, True, True, True, False])
    assert _labels(f) == [0, 0, 0, 0, 4, -1]
    # a floating cylinder high above another is not in its cluster
    f = laws.obstacle_field(np.array([[(0, 0, 1.0), (0.5, 0, 9.0)]]), np.full((1, 2), 0.4), np.array([[2.0, 1.0]]),
                            np.ones((1, 2), bool), r_drone=0.1, floor=True)
    assert _labels(f) == [0, 1]


def test_built_in_layouts_cluster_as_designed():
    for name, seeds in (("forest", range(50)), ("paper", [0])):
        for seed in seeds:
            s = get_scenario(name).build(np.random.default_rng(seed))
            f = _field([o.center for o in s.obstacles])
            assert _labels(f) == list(range(len(s.obstacles)))  # ≥ 5 m between surfaces: all single
    for seed in range(20):
        s = get_scenario("pocket").build(np.random.default_rng(seed))
        f = laws.obstacle_field(np.array([[o.center for o in s.obstacles]]), np.array([[o.radius for o in s.obstacles]]),
                                np.array([[o.height for o in s.obstacles]]), np.ones((1, len(s.obstacles)), bool),
                                r_drone=0.1, floor=True)
        assert set(_labels(f)) == {0}  # the whole U is one obstacle


def test_moving_cylinders_are_reclustered_every_step():
    """Two cylinders 1 m apart, one moving away at 1 m/s: one cluster at the start, two once the gap
    between their envelopes exceeds the formation's width."""
    s = Scenario(followers=((-1.0, 0.0, 1.5), (0.5, 0.9, 1.5), (0.5, -0.9, 1.5)), leader=(0.0, 0.0, 1.5),
                 target=TargetSpec(kind="static", start=(-10.0, 0.0, 1.5)),
                 obstacles=(Obstacle(center=(8.0, 0.0, 1.5), radius=0.4, height=3.0),
                            Obstacle(center=(9.0, 0.0, 1.5), radius=0.4, height=3.0, velocity=(1.0, 0.0, 0.0))),
                 horizon=6.0)
    core = FormationCore(s, leader="conventional")
    core.reset(seed=0)
    seen = []
    for _ in range(250):
        core.step(np.zeros((1, 3, 3)))
        seen.append(tuple(clusters.cluster_labels(core.state.obstacle_field(), G.delta0, WIDTH)[0]))
    assert seen[0] == (0, 0) and seen[-1] == (0, 1)
    gap = 9.0 + 5.0 - 8.0 - 2 * np.sqrt(1.5) * 0.5  # the envelopes' gap at the end [m]
    assert gap > WIDTH


def _one(p, goal, field, memory=None):
    """The leader's (latch, memory) at ``p`` going to ``goal`` (a static target)."""
    m = field.center.shape[1]
    memory = np.zeros((1, m), np.int8) if memory is None else np.array([memory], np.int8)
    return clusters.leader_cluster_latch(np.array([p], float), np.array([goal], float), np.zeros((1, 3)), field,
                                         memory, G)


def test_the_side_is_the_shorter_way_round_for_the_whole_cluster():
    """A closed wall across the route from y = −1 to y = 4 (plus the leader's margin): entering it
    at y = 0, going right (y < 0, counter-clockwise seen from above) is the shorter way; every member
    gets the same code, also those the leader is far from."""
    wall = _field([(5.0, y, 1.5) for y in np.arange(-1.0, 4.01, 0.9)])
    latch, memory = _one((3.7, 0.0, 1.5), (12.0, 0.0, 1.5), wall)
    assert set(memory[0].tolist()) == {laws.LATCH_H_POS}
    mirrored = _field([(5.0, -y, 1.5) for y in np.arange(-1.0, 4.01, 0.9)])
    _, memory = _one((3.7, 0.0, 1.5), (12.0, 0.0, 1.5), mirrored)
    assert set(memory[0].tolist()) == {laws.LATCH_H_NEG}
    # a low wide block: over the top is shorter than around it
    low = laws.obstacle_field(np.array([[(5.0, 0.0, 0.3)]]), np.array([[2.5]]), np.array([[0.6]]),
                              np.ones((1, 1), bool), r_drone=0.1, floor=True)
    _, memory = _one((2.0, 0.0, 1.5), (12.0, 0.0, 1.5), low)
    assert memory[0].tolist() == [laws.LATCH_V_POS]


def test_the_side_is_kept_until_the_way_is_clear():
    """The leave rule: a side is kept outside every region of the cluster while the cluster still
    blocks the way, and cleared once it does not; the rotational term is off (the gate) inside a
    region whose cluster no longer blocks the way."""
    wall = _field([(5.0, y, 1.5) for y in np.arange(-1.0, 4.01, 0.9)])
    _, memory = _one((3.7, 0.0, 1.5), (12.0, 0.0, 1.5), wall)
    far_behind = (-3.0, 0.0, 1.5)  # outside every region, the wall still across the way
    _, kept = _one(far_behind, (12.0, 0.0, 1.5), wall, memory[0])
    assert np.array_equal(kept, memory)
    _, cleared = _one((-3.0, -6.0, 1.5), (12.0, -6.0, 1.5), wall, memory[0])  # the way is clear
    assert not cleared.any()
    # a single cylinder: once the leader's own line passes beside its envelope the vortex is off
    one = _field([(5.0, 0.0, 1.5)])
    latch, memory = _one((4.0, -0.1, 1.5), (12.0, -0.1, 1.5), one)  # the axis 0.1 m to its left: go right
    assert latch.tolist() == memory.tolist() == [[laws.LATCH_H_POS]]
    latch, memory = _one((5.0, -1.0, 1.5), (12.0, -1.0, 1.5), one, memory[0])
    assert latch.tolist() == [[laws.LATCH_PASS]] and memory.tolist() == [[laws.LATCH_H_POS]]


def _shared_differs(policy, scenario):
    from agents import EXPERTS

    expert = EXPERTS[policy]()
    core = FormationCore(scenario, leader=expert.leader_mode)
    core.reset(seed=0)
    both = differ = 0
    for _ in range(core.horizon_steps):
        res = core.step(expert(core.state) * core.config.a_max)
        s = core.state
        f = s.obstacle_field()
        _, dl, _ = laws.clearance(s.leader_pos[:, None], f)
        _, df, _ = laws.clearance(s.pos, f)
        fl, ll = expert.latch[0] & laws.LATCH_CODE, s.leader_latch[0] & laws.LATCH_CODE
        m = (df[0] < G.delta0) & (dl[0] < G.delta0) & (fl != 0) & (ll[None] != 0) & (fl != laws.LATCH_PASS)
        m &= ll[None] != laws.LATCH_PASS
        both += int(m.sum())
        differ += int((m & (fl != ll[None])).sum())
        if res.terminated[0] or res.truncated[0]:
            break
    return both, differ


def test_the_formation_passes_each_cluster_on_one_side():
    """On `paper` and at a `wall`: where a follower and the leader are both in the region of one
    obstacle, the paper's law latches opposite senses for many of those follower-steps (the triangle
    splits: `paper` 101 of 585, 17 %; the wall 3763 of 6495); the cluster sense for few (`paper` 39
    of 538, 7 %, the wall 1 of 57: where the leader switches the side of a cylinder its target
    turned away from, followers already in its region deviate; 0.5, whose leader did not wait for
    its formation: 10 of 479 on `paper`)."""
    for scenario in ("paper", "wall"):
        both_p, differ_p = _shared_differs("composite-paper", scenario)
        both_c, differ_c = _shared_differs("composite", scenario)
        assert differ_p > 0.1 * both_p
        assert both_c > 50 and differ_c <= 0.08 * both_c and differ_c / both_c < 0.5 * differ_p / both_p


@pytest.mark.skipif("numba" not in available_backends(), reason="numba not installed")
@pytest.mark.parametrize("seed", range(4))
def test_cluster_kernel_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    b, n, m = 48, 3, 7
    c = rng.uniform(-3, 3, (b, m, 3))
    c[..., 2] = rng.uniform(0.3, 3.0, (b, m))
    field = laws.obstacle_field(c, rng.uniform(0.2, 1.0, (b, m)), rng.uniform(0.3, 3.0, (b, m)), rng.random((b, m)) < 0.85,
                                r_drone=0.1, floor=True)
    nb = resolve("numba")
    labels = clusters.cluster_labels(field, G.delta0, WIDTH)
    assert np.array_equal(nb._labels(nb.kernel_field(field, b), G.delta0, WIDTH), labels)
    assert len(np.unique(labels)) > 3
    p = rng.uniform(-4, 4, (b, n, 3))
    p[..., 2] = rng.uniform(0.2, 3.5, (b, n))
    pl, pt, vt = rng.uniform(-4, 4, (b, 3)), rng.uniform(-6, 6, (b, 3)), rng.normal(size=(b, 3))
    codes = np.array([0, 1, 2, 3, 4, 9, 10, 11, 12], np.int8)
    seen = set()
    own = codes[rng.integers(0, len(codes), (b, m))]  # one code per cluster (at its label), as the kernels keep it
    per_cluster = np.where(labels >= 0, np.take_along_axis(own, np.maximum(labels, 0), axis=1), 0)
    for trigger, kept in ((None, False), (rng.random((b, n)) < 0.5, False), (None, True)):
        # memories with mixed codes within a cluster, and with one code per cluster (the usual case)
        memory = np.repeat(per_cluster[:, None], n, axis=1) if kept else codes[rng.integers(0, len(codes), (b, n, m))]
        leader_memory = codes[rng.integers(0, len(codes), (b, m))]
        want = clusters.follower_cluster_latch(p, pl, pt, vt, field, memory, leader_memory, G, trigger=trigger)
        got = nb.follower_cluster_latch(p, pl, pt, vt, field, memory, leader_memory, G, trigger=trigger)
        for w, g in zip(want, got):
            assert np.array_equal(w, g)
        seen |= set(np.unique(want[0]).tolist())
        lt = None if trigger is None else trigger[:, 0]
        want = clusters.leader_cluster_latch(pl, pt, vt, field, leader_memory, G, trigger=lt)
        got = nb.leader_cluster_latch(pl, pt, vt, field, leader_memory, G, trigger=lt)
        for w, g in zip(want, got):
            assert np.array_equal(w, g)
    assert {laws.LATCH_PASS, laws.LATCH_NONE} <= seen and len(seen) >= 4


@pytest.mark.skipif("numba" not in available_backends(), reason="numba not installed")
@pytest.mark.parametrize("seed", range(3))
def test_cluster_kernel_equals_numpy_for_a_committed_formation(seed):
    """The kernel skips the strip's aggregates where the agent remembers every obstacle, no shared
    side is horizontal and (the leader) no cluster is a single obstacle: what the formation does
    while it goes over a wall of columns. The same outputs as the numpy reference there, with and
    without escapes, beside lanes where a horizontal shared side or a missing memory needs them."""
    rng = np.random.default_rng(100 + seed)
    b, n, m = 64, 3, 8
    j = np.arange(m)
    pl = np.stack([rng.uniform(2.0, 7.0, b), rng.uniform(-1.0, 1.0, b), rng.uniform(1.0, 6.0, b)], -1)
    c = np.zeros((b, m, 3))
    c[..., 0] = 4.0 + 1.5 * (j // 4) + rng.uniform(-0.2, 0.2, (b, m))
    c[..., 1] = -3.0 + 2.0 * (j % 4) + rng.uniform(-0.2, 0.2, (b, m))
    c[..., 2] = 1.5
    h = b // 2  # lanes h..: the leader beyond the wall, a single column ahead of it (the leader's switch_side)
    pl[h:, 0] = rng.uniform(9.0, 11.0, b - h)
    pl[h:, 2] = rng.uniform(1.0, 2.5, b - h)
    c[h:, 7, 0] = pl[h:, 0] + rng.uniform(0.6, 1.6, b - h)
    c[h:, 7, 1] = pl[h:, 1] + rng.uniform(-0.5, 0.5, b - h)
    field = laws.obstacle_field(c, rng.uniform(0.25, 0.4, (b, m)), np.full((b, m), 3.0), rng.random((b, m)) < 0.95,
                                r_drone=0.1, floor=True)
    nb = resolve("numba")
    labels = clusters.cluster_labels(field, G.delta0, WIDTH)
    p = np.stack([rng.uniform(2.0, 7.0, (b, n)), rng.uniform(-3.0, 3.0, (b, n)), rng.uniform(1.0, 6.0, (b, n))], -1)
    pt, vt = pl + np.array([3.0, 0.0, 0.0]), np.tile([0.8, 0.0, 0.0], (b, 1))
    vertical = np.array([3, 4, 11, 12], np.int8)  # over / under, with and without the escaped flag
    memory = vertical[rng.integers(0, 4, (b, n, m))]
    leader_memory = vertical[rng.integers(0, 4, (b, m))]
    leader_memory[: b // 4, 0] = laws.LATCH_H_NEG  # a horizontal shared side: the aggregates are read
    memory[b // 4: b // 2, 0, 1] = laws.LATCH_NONE  # a follower that remembers nothing of an obstacle
    leader_memory[b // 2:] = np.array([1, 2, 9, 10], np.int8)[rng.integers(0, 4, (b - b // 2, m))]  # switch_side
    several = np.array([not any((labels[i] == labels[i, k]).sum() == 1 for k in range(m) if labels[i, k] >= 0)
                       for i in range(b)])
    assert 0 < several.sum() < b  # lanes of clusters of several columns only, and lanes with a single one
    for trigger in (None, rng.random((b, n)) < 0.5):
        want = clusters.follower_cluster_latch(p, pl, pt, vt, field, memory, leader_memory, G, trigger=trigger)
        got = nb.follower_cluster_latch(p, pl, pt, vt, field, memory, leader_memory, G, trigger=trigger)
        for w, g in zip(want, got):
            assert np.array_equal(w, g)
        assert (want[0] == laws.LATCH_PASS).any() and (want[0][b // 2:] != 0).any()
        lt = None if trigger is None else trigger[:, 0]
        want = clusters.leader_cluster_latch(pl, pt, vt, field, leader_memory, G, trigger=lt)
        got = nb.leader_cluster_latch(pl, pt, vt, field, leader_memory, G, trigger=lt)
        for w, g in zip(want, got):
            assert np.array_equal(w, g)


def _aim(p, target, field, latch):
    """The composite leader's aim at ``p`` for a static ``target`` with ``latch`` (no growth)."""
    labels = clusters.cluster_labels(field, G.delta0, WIDTH)
    m = field.center.shape[1]
    margin = np.full((1, m), 0.5 * WIDTH)
    return clusters.leader_aim(np.array([p], float), np.array([target], float), np.zeros((1, 3)), field, labels,
                               np.array([latch], np.int8), margin)[0][0]


def test_the_leader_is_pulled_to_the_edge_of_the_cluster_it_goes_round():
    """A wall across the route: latched to go right (H+) the aim turns right of the wall's lowest
    member's circle (radius envelope + half the formation's width), keeping the target's distance and
    height; mirrored for H−; nothing latched, or the way clear (LATCH_PASS), leaves the target; a
    cluster with the goal inside one of its circles is not steered for."""
    ys = np.arange(-1.0, 4.01, 0.9)
    wall = _field([(5.0, y, 1.5) for y in ys])
    p, target = np.array([2.0, 0.0, 1.5]), np.array([12.0, 0.0, 1.7])
    m = len(ys)
    aim = _aim(p, target, wall, [laws.LATCH_H_POS] * m)
    assert np.isclose(np.linalg.norm(aim[:2] - p[:2]), 10.0) and aim[2] == target[2]
    # the tangent to the circle round the member at y = −1 (right is −y): its side of the line
    # from the leader through the aim leaves that circle just outside, and every other member too
    r = wall.a[0, 0] + 0.5 * WIDTH
    u = (aim[:2] - p[:2]) / np.linalg.norm(aim[:2] - p[:2])
    for c in wall.center[0, :, :2]:
        rel = c - p[:2]
        cross = u[0] * rel[1] - u[1] * rel[0]  # > 0: the member is left of the leader's heading
        assert cross >= r - 1e-9
    assert np.isclose(min(u[0] * (c - p[:2])[1] - u[1] * (c - p[:2])[0] for c in wall.center[0, :, :2]), r)
    left = _aim(p, target, wall, [laws.LATCH_H_NEG] * m)
    assert left[1] > 0 > aim[1]
    assert np.array_equal(_aim(p, target, wall, [0] * m), target)
    # a single cylinder steered for: no rotational term (LATCH_PASS), the aim goes round it
    one = _field([(5.0, 0.2, 1.5)])
    labels = clusters.cluster_labels(one, G.delta0, WIDTH)
    aim1, latch1 = clusters.leader_aim(p[None], target[None], np.zeros((1, 3)), one, labels,
                                       np.array([[laws.LATCH_H_POS]], np.int8), np.full((1, 1), 0.5 * WIDTH))
    assert aim1[0, 1] < 0 and latch1.tolist() == [[laws.LATCH_PASS]]
    _, kept = clusters.leader_aim(p[None], target[None], np.zeros((1, 3)), wall,
                                  clusters.cluster_labels(wall, G.delta0, WIDTH),
                                  np.full((1, m), laws.LATCH_H_POS, np.int8), np.full((1, m), 0.5 * WIDTH))
    assert set(kept[0].tolist()) == {laws.LATCH_H_POS}  # a cluster keeps its vortex
    assert np.array_equal(_aim(p, target, wall, [laws.LATCH_PASS] * m), target)
    inside = np.array([5.0, 0.5, 1.5])  # the goal in the wall's circles: the vortex alone
    assert np.array_equal(_aim(p, inside, wall, [laws.LATCH_H_POS] * m), inside)


def test_the_leader_switches_the_side_of_a_single_cylinder_the_target_turned_away_from():
    """The side of a single cylinder still ahead is re-decided: kept "left" (H−) it becomes "right"
    (H+) once right is shorter by more than SWITCH_MARGIN · r_a; a cylinder beside the leader keeps
    its side, and so does a cluster of two or more."""
    one = _field([(5.0, 0.3, 1.5)])  # left of the line: right is shorter
    _, memory = _one((3.0, 0.0, 1.5), (12.0, 0.0, 1.5), one, [laws.LATCH_H_NEG])
    assert memory.tolist() == [[laws.LATCH_H_POS]]
    _, memory = _one((5.2, -1.2, 1.5), (12.0, -1.2, 1.5), one, [laws.LATCH_H_NEG])  # beside: kept
    assert memory.tolist() == [[laws.LATCH_H_NEG]]
    pair = _field([(5.0, 0.3, 1.5), (5.0, 1.0, 1.5)])
    _, memory = _one((3.0, 0.0, 1.5), (12.0, 0.0, 1.5), pair, [laws.LATCH_H_NEG] * 2)
    assert memory.tolist() == [[laws.LATCH_H_NEG] * 2]
    tie = _field([(5.0, 0.001, 1.5)])  # right shorter by less than the margin: kept
    _, memory = _one((3.0, 0.0, 1.5), (12.0, 0.0, 1.5), tie, [laws.LATCH_H_NEG])
    assert memory.tolist() == [[laws.LATCH_H_NEG]]


@pytest.mark.skipif("numba" not in available_backends(), reason="numba not installed")
@pytest.mark.parametrize("seed", range(4))
def test_aim_kernel_equals_numpy(seed):
    """clusters.leader_aim and its numba kernel bit for bit, over random fields, latches (with flags
    and LATCH_PASS) and margins, including leaders within a circle and goals among the members."""
    rng = np.random.default_rng(100 + seed)
    b, m = 64, 7
    c = rng.uniform(-3, 3, (b, m, 3))
    c[b // 2:, :, :2] *= 4  # sparse lanes: single cylinders
    field = laws.obstacle_field(c, rng.uniform(0.2, 1.0, (b, m)), rng.uniform(0.3, 3.0, (b, m)),
                                rng.random((b, m)) < 0.85, r_drone=0.1, floor=True)
    labels = clusters.cluster_labels(field, G.delta0, WIDTH)
    codes = np.array([0, 1, 2, 3, 5, 9, 10], np.int8)
    latch = codes[rng.integers(0, len(codes), (b, m))]
    pl, pt, vt = rng.uniform(-4, 4, (b, 3)), rng.uniform(-6, 6, (b, 3)), rng.normal(size=(b, 3))
    pl[b // 2:] *= 3
    pt[b // 2:] *= 3
    pt[:8] = c[:8, 0] + 0.1  # goals among the members
    margin = rng.uniform(0.0, 1.2, (b, m))
    want = clusters.leader_aim(pl, pt, vt, field, labels, latch, margin)
    got = resolve("numba").leader_aim(pl, pt, vt, field, labels, latch, margin)
    assert np.array_equal(want[0], got[0]) and np.array_equal(want[1], got[1])
    assert (want[0] != pt).any(axis=1).sum() > b // 4  # many lanes steered
    assert ((want[1] == laws.LATCH_PASS) & (latch != laws.LATCH_PASS)).any()  # single cylinders passed


@pytest.mark.skipif("numba" not in available_backends(), reason="numba not installed")
def test_cluster_growth_kernel_equals_numpy_near_and_far_from_the_goal():
    """The leader's grown envelopes (clusters.leader_field): the numba kernel, which computes the
    room to the goal only where it can be below a member's spacing, equals the numpy reference bit
    for bit, with goals inside, beside and far from clusters and at distances within ulps of that
    test's bound."""
    rng = np.random.default_rng(5)
    b, m = 96, 6
    c = np.zeros((b, m, 3))
    c[:, :, 0] = np.arange(m) * 1.4 + rng.uniform(-0.2, 0.2, (b, m))  # a row: one cluster
    c[:, :, 1] = rng.uniform(-0.3, 0.3, (b, m))
    c[:, :, 2] = 1.5
    field = laws.obstacle_field(c, rng.uniform(0.2, 0.6, (b, m)), np.full((b, m), 3.0), rng.random((b, m)) < 0.9,
                                r_drone=0.1, floor=True)
    labels = clusters.cluster_labels(field, G.delta0, WIDTH)
    _, spacing_grow, _ = clusters.leader_field(field, G, np.full((b, 3), 1e6))  # far: the growth is the spacing
    goal = c[:, 0] + rng.normal(size=(b, 3)) * rng.choice([0.3, 1.0, 3.0, 30.0], size=(b, 1))
    # goals at the bound: the room to member j equals its spacing (times 1 + tiny)
    for lane in range(0, b, 3):
        j = lane % m
        ang = rng.uniform(0, 2 * np.pi)
        dist = (spacing_grow[lane, j] + field.a[lane, j]) * (1.0 + G.delta0)
        dist *= 1.0 + rng.choice([0.0, 1e-16, -1e-16, 1e-10, 5e-10, 1e-9, 2e-9])
        goal[lane, :2] = c[lane, j, :2] + dist * np.array([np.cos(ang), np.sin(ang)])
    goal[1, 0] = np.nan
    goal[2] = np.inf
    want = clusters.leader_field(field, G, goal, labels)
    got = resolve("numba").cluster_leader_field(field, G, goal)
    for w, g in zip(want, got[:2]):
        w = w.a if isinstance(w, laws.ObstacleField) else w
        g = g.a if isinstance(g, laws.ObstacleField) else g
        assert np.array_equal(w, g, equal_nan=True)
    assert np.array_equal(got[2], labels)
    grow = want[1]
    assert (grow > 0).any() and ((grow > 0) & (grow < spacing_grow)).any()  # both cases met


@pytest.mark.skipif("numba" not in available_backends(), reason="the clusters' memo is the numba backend's")
def test_an_autoreset_reclusters_only_the_reset_lanes_and_equals_clustering_all():
    """After a partial reset of a core of 1024 lanes or more the numba backend clusters (and spaces)
    only the lanes whose envelopes changed, reusing the others' (clusters are lane by lane); the
    result equals clustering every lane, and a reset of more than a quarter of the lanes clusters
    them all."""
    from vapf_env.agents import CompositeVAPF
    from vapf_env.backend import use_backend

    nb = resolve("numba")
    with use_backend(nb):
        core = FormationCore("forest", num_envs=1024)
        core.seed_lanes(list(range(1024)))
        core.reset()
        expert = CompositeVAPF()
        for _ in range(3):
            core.step(expert(core.state) * core.config.a_max)
        g = core.config.gains
        key = (float(g.delta0), float(clusters.CLUSTER_WIDTH * g.r_a))
        inflate = float(clusters.CLUSTER_INFLATE * g.r_a)

        def fresh(f):  # every lane clustered and spaced by the kernels themselves
            labels = np.empty(f[1].shape, dtype=np.int64)
            nb._nb.launch(nb._clusters.cluster_labels, 1024, f, key[0], key[1], labels)
            spacing = np.empty(f[1].shape)
            nb._nb.launch(nb._clusters.cluster_spacing, 1024, f, labels, inflate, spacing)
            return labels, spacing

        for lanes, partial in (([3, 500, 1023], True), (list(range(0, 1024, 3)), False)):
            mask = np.zeros(1024, dtype=bool)
            mask[lanes] = True
            core.reset(mask=mask)
            f = nb.kernel_field(core.state.obstacle_field(), 1024)
            base, changed = nb._labels_base(key, f)
            assert (base is not None) == partial
            if partial:
                np.testing.assert_array_equal(changed, lanes)  # each forest lane draws its own layout
            labels, spacing = nb.cluster_spacing(f, g)
            want_labels, want_spacing = fresh(f)
            np.testing.assert_array_equal(labels, want_labels)
            assert spacing.tobytes() == want_spacing.tobytes()
            core.step(expert(core.state) * core.config.a_max)
        core = FormationCore("moving", num_envs=1024)  # every lane's centres move: all are clustered
        core.reset(seed=0)
        nb.cluster_spacing(nb.kernel_field(core.state.obstacle_field(), 1024), g)
        core.step(expert(core.state) * core.config.a_max)
        f = nb.kernel_field(core.state.obstacle_field(), 1024)
        assert nb._labels_base(key, f) == (None, None)
        labels, spacing = nb.cluster_spacing(f, g)
        want_labels, want_spacing = fresh(f)
        np.testing.assert_array_equal(labels, want_labels)
        assert spacing.tobytes() == want_spacing.tobytes()
