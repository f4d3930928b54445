"""Obstacle clusters and the side the formation passes them on (docs/design.md, "Cluster sense"):
the numpy reference, batched over lanes.

The composite law chooses its vortex sense once per *cluster*, not per cylinder: cylinders whose
influence regions overlap, or whose envelopes leave a gap narrower than the formation, are one
obstacle, re-clustered at every step as they move. For each agent and cluster the side (around it
to the left or right, or over or under it) is decided from the geometry of the line from the agent
to its goal, kept while the agent is in any region of the cluster or the way to its goal is still
blocked by it, and shared by the formation: a follower takes the leader's side for a cluster unless
its own way past the cluster on the other side is already free.

The decision is written as a latch code (:mod:`vapf_env.laws`) on every member of the cluster, and
the avoidance law (:func:`vapf_env.laws.avoidance`, or its numba kernel) then applies it unchanged:
the same sense around every member's axis, so that neighbouring vortices add along the cluster's
boundary instead of cancelling.

Shapes: ``B`` lanes, ``A`` agents evaluated together (the leader as ``A = 1``, or the followers),
``M`` obstacles; lengths in m.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import laws

__all__ = ["CLUSTER_WIDTH", "LOOKAHEAD", "CLUSTER_INFLATE", "cluster_field", "leader_field", "Strip", "cluster_labels", "same_cluster", "strip", "decide",
           "remember", "leader_goal", "follower_goal", "leader_cluster_latch", "follower_cluster_latch",
           "SWITCH_MARGIN", "pseudo_angle", "leader_aim"]

#: the formation's width in units of r_a: envelopes closer than this (or whose influence regions
#: overlap) form one cluster; the leader keeps half of it clear of a cluster on its side
CLUSTER_WIDTH = 2.4
#: the leader's goal is the target this far ahead along the target's velocity [s]
LOOKAHEAD = 2.0
#: the virtual leader avoids the members of a cluster of two or more with their envelopes inflated
#: by this many r_a (:func:`leader_field`)
CLUSTER_INFLATE = 0.8
#: the composite leader switches the side it keeps for a single obstacle still ahead of it when the other
#: side needs less sideways shift by more than this many r_a (:func:`leader_cluster_latch`)
SWITCH_MARGIN = 0.05


def cluster_labels(field: laws.ObstacleField, delta0: float, width: float) -> np.ndarray:
    """The cluster of every obstacle ``(B, M)`` int64: the smallest index among the obstacles it is
    connected to (−1 for inactive ones). Two active obstacles are adjacent when, horizontally and
    vertically, the gap between their envelopes is below the larger of ``width`` [m] and the
    overlap of their influence regions (δ0 times the sum of their semi-axes). Connected components
    by label propagation (at most M − 1 rounds)."""
    c, a, b, act = field.center, field.a, field.b, np.asarray(field.active, dtype=bool)
    m = a.shape[1]
    dx = c[:, :, None, 0] - c[:, None, :, 0]
    dy = c[:, :, None, 1] - c[:, None, :, 1]
    dz = np.abs(c[:, :, None, 2] - c[:, None, :, 2])
    sa = a[:, :, None] + a[:, None, :]
    sb = b[:, :, None] + b[:, None, :]
    horizontal = np.sqrt(dx * dx + dy * dy) - sa < np.maximum(delta0 * sa, width)
    vertical = dz - sb < np.maximum(delta0 * sb, width)
    adj = horizontal & vertical & act[:, :, None] & act[:, None, :]
    adj |= np.eye(m, dtype=bool)[None]
    labels = np.where(act, np.arange(m)[None, :], m)
    for _ in range(max(m - 1, 0)):
        new = np.where(adj, labels[:, None, :], m).min(axis=2)
        if np.array_equal(new, labels):
            break
        labels = new
    return np.where(act, labels, -1)


def same_cluster(labels: np.ndarray) -> np.ndarray:
    """``(B, M, M)`` bool: obstacles i and j are active members of one cluster."""
    return (labels[:, :, None] == labels[:, None, :]) & (labels[:, :, None] >= 0)


class Strip(NamedTuple):
    """A cluster as seen along the line from an agent to its goal, per agent and obstacle (the
    values of the obstacle's cluster), all ``(B, A, M)``:

    left, right: how far [m] the agent must shift sideways to pass every member that lies along
    the line with the cluster on its right (going left) or on its left (going right); over, under:
    how far it must climb over the highest member or descend below the lowest (inf where a member
    may not be passed below); blocked: a member's envelope, widened by the margin, crosses the line
    between the agent and its goal; front: how far ahead along the line the nearest member's
    widened envelope begins (x_j − R_j; −inf where no member lies along the line); gated: the
    cluster blocks the line by the same test, but for a single cylinder with its own envelope
    (no margin): where it does not, the rotational term is off (:func:`gate`); ahead: every member
    of the cluster has its centre ahead of the agent along the line (x_j > 0)."""

    left: np.ndarray
    right: np.ndarray
    over: np.ndarray
    under: np.ndarray
    blocked: np.ndarray
    front: np.ndarray
    gated: np.ndarray
    ahead: np.ndarray


def strip(p, goal, field: laws.ObstacleField, same: np.ndarray, margin: float) -> Strip:
    """:class:`Strip` of agents ``p`` going to ``goal`` (both ``(B, A, 3)``), with ``same`` the
    :func:`same_cluster` matrix and ``margin`` [m] (a number or ``(B, M)``) added to every envelope's
    semi-axes.

    In the horizontal frame of the line (x along it, y to its left), member j lies along the line
    when −R_j < x_j < |goal − p| + R_j, R_j = a_j + margin; it needs a shift y_j + R_j to go left of
    it and R_j − y_j to go right. A cluster with no member along the line is measured over all its
    members (the agent is beside or behind it)."""
    gx = goal[..., 0] - p[..., 0]
    gy = goal[..., 1] - p[..., 1]
    dist = np.sqrt(gx * gx + gy * gy)
    ok = dist > 1e-9
    ux = np.where(ok, gx / np.where(ok, dist, 1.0), 1.0)[:, :, None]
    uy = np.where(ok, gy / np.where(ok, dist, 1.0), 0.0)[:, :, None]
    rx = field.center[:, None, :, 0] - p[:, :, None, 0]
    ry = field.center[:, None, :, 1] - p[:, :, None, 1]
    x = rx * ux + ry * uy
    y = ux * ry - uy * rx
    r = (field.a + margin)[:, None, :]
    act = np.asarray(field.active, dtype=bool)[:, None, :]
    along = act & (x > -r) & (x < dist[:, :, None] + r)
    left_j, right_j = y + r, r - y
    over_j = (field.center[:, None, :, 2] + (field.b + margin)[:, None, :]) - p[:, :, None, 2]
    under_j = p[:, :, None, 2] - (field.center[:, None, :, 2] - (field.b + margin)[:, None, :])
    s = same[:, None, :, :]  # (B, 1, M_i, M_j)
    members_along = s & along[:, :, None, :]
    any_along = members_along.any(axis=3)
    use = np.where(any_along[..., None], members_along, s & act[:, :, None, :])

    def most(v):
        return np.where(use, v[:, :, None, :], -np.inf).max(axis=3)

    under_ok = ~(use & ~np.asarray(field.under_allowed, dtype=bool)[:, None, None, :]).any(axis=3)
    blocked = (members_along & (np.abs(y) < r)[:, :, None, :]).any(axis=3)
    front = np.where(any_along, np.where(members_along, (x - r)[:, :, None, :], np.inf).min(axis=3), -np.inf)
    r0 = field.a[:, None, :]
    own = act & (x > -r0) & (x < dist[:, :, None] + r0) & (np.abs(y) < r0)
    single = (same.sum(axis=2) == 1)[:, None, :]
    gated = np.where(single, (s & own[:, :, None, :]).any(axis=3), blocked)
    ahead = (~s | (x > 0)[:, :, None, :]).all(axis=3)
    return Strip(most(left_j), most(right_j), most(over_j), np.where(under_ok, most(under_j), np.inf), blocked,
                 front, gated, ahead)


def decide(st: Strip) -> np.ndarray:
    """The side of the shorter way round ``(B, A, M)`` int8: the plane where the clearance still
    needed is smaller (horizontal on ties, as the paper's plane choice), then going left (clockwise
    seen from above, H−) if that needs less shift than going right (H+, also on ties), over unless
    under needs less."""
    side = np.minimum(st.left, st.right)
    up = np.minimum(st.over, st.under)
    vertical = up < side
    code_h = np.where(st.left < st.right, laws.LATCH_H_NEG, laws.LATCH_H_POS)
    code_v = np.where(st.under < st.over, laws.LATCH_V_NEG, laws.LATCH_V_POS)
    return np.where(vertical, code_v, code_h).astype(np.int8)


def remember(memory, inside, delta, same, decision, blocked):
    """The cluster memory ``(B, A, M)`` int8 after one step: the code an agent remembers for a
    cluster (that of the member with a code nearest to it, smallest δ, then lowest index) is kept on
    every member while the agent is inside any member's influence region or its way to the goal is
    blocked by the cluster (the leave rule); a cluster it is inside with nothing remembered takes
    ``decision``; anything else is cleared. Returns (memory, in_cluster ``(B, A, M)`` bool)."""
    s = same[:, None, :, :]
    in_cluster = (s & inside[:, :, None, :]).any(axis=3)
    key = np.where(memory != laws.LATCH_NONE, delta, np.inf)
    keyed = np.where(s, key[:, :, None, :], np.inf)
    best = keyed.argmin(axis=3)
    has = np.take_along_axis(keyed, best[..., None], axis=3)[..., 0] < np.inf
    remembered = np.where(has, np.take_along_axis(memory, best, axis=2), laws.LATCH_NONE)
    keep = (remembered != laws.LATCH_NONE) & (in_cluster | blocked)
    out = np.where(keep, remembered, np.where(in_cluster, decision, laws.LATCH_NONE))
    return out.astype(np.int8), in_cluster


def switch_side(memory, decision, st: Strip, single, margin: float):
    """The leader's memory after it re-decides the horizontal side of a single obstacle still ahead of
    it (``st.ahead``; ``single`` ``(B, 1, M)`` bool: the obstacle is a cluster of one): a kept side
    round it (not one an escape set) becomes the other side where :func:`decide` now takes that side
    and it needs less sideways shift by more than ``margin`` [m]. A moving target turns the line to
    the goal while the leader approaches: the side decided on entry may then be the long way round
    (measured on ``paper``). Clusters of two or more keep their side (switching inside one was
    measured to lead the leader into its gaps: `random` seed 244). All arrays ``(B, A, M)``."""
    code = memory & laws.LATCH_CODE
    kept_h = (code == laws.LATCH_H_POS) | (code == laws.LATCH_H_NEG)
    new_h = (decision == laws.LATCH_H_POS) | (decision == laws.LATCH_H_NEG)
    need_kept = np.where(code == laws.LATCH_H_NEG, st.left, st.right)
    need_new = np.where(decision == laws.LATCH_H_NEG, st.left, st.right)
    flip = (kept_h & new_h & (decision != memory) & ((memory & laws.LATCH_ESCAPED) == 0) & st.ahead
            & single & (need_new + margin < need_kept))
    return np.where(flip, decision, memory).astype(np.int8)


def pseudo_angle(cx, cy):
    """A monotone stand-in for ``atan2(cy, cx)`` on (−π, π] (−2 < value ≤ 2; 2 is π), from one
    division: it orders directions as their angles do, with the same arithmetic in the numba twin."""
    p = 1.0 - cx / (np.abs(cx) + np.abs(cy))
    return np.where(cy < 0, -p, p)


def leader_aim(p_l, p_t, v_t, field: laws.ObstacleField, labels, latch, margin):
    """(the point ``(B, 3)`` the composite leader's attraction pulls it to, the latch ``(B, M)`` int8
    its avoidance law applies). The point: the target ``p_t``, turned
    horizontally about the leader onto the tangent of the nearest cluster it is latched to go round
    (docs/design.md, "Cluster sense"), so that it heads for the cluster's edge instead of into a pocket.

    For each obstacle ``j`` with a horizontal code in ``latch`` (the gated latch, ``(B, M)``: a
    cluster whose way is clear carries LATCH_PASS and is not steered for) that lies along the line to
    the goal (−R_j < x_j < |goal − p_l| + R_j, R_j = a_j + margin_j for a cluster of two or more, a_j
    for a single obstacle), the tangent direction from the leader to the circle of radius R_j on the
    latched side (left of it for H−, right for H+; straight across where the leader is within R_j).
    The cluster of the nearest such circle (smallest |c_j − p_l| − R_j) is steered for: the direction
    that turns furthest to its side (at most straight back), where it turns away from the goal's
    direction at all. A cluster with the goal inside one of its circles is not steered for (the goal
    lies among its members: the vortex alone takes the leader there). The turned point keeps the
    target's horizontal distance and height. The latch: ``latch`` with LATCH_PASS (no rotational
    term: the aim already goes round it, the barrier keeps it off) on a single cylinder steered for
    (measured: `paper` path 24.78 → 24.39 m, `collinear` E 0.459 → 0.397 m, `moving` 17.51 → 16.81 m).
    ``p_l``, ``p_t``, ``v_t`` ``(B, 3)``; ``field`` the
    envelopes the leader avoids, ``labels`` ``(B, M)`` their clusters, ``margin`` ``(B, M)`` [m]."""
    goal = leader_goal(p_t, v_t)
    gx = goal[:, 0] - p_l[:, 0]
    gy = goal[:, 1] - p_l[:, 1]
    dist = np.sqrt(gx * gx + gy * gy)
    ok = dist > 1e-9
    ux = np.where(ok, gx / np.where(ok, dist, 1.0), 1.0)
    uy = np.where(ok, gy / np.where(ok, dist, 1.0), 0.0)
    rx = field.center[..., 0] - p_l[:, None, 0]
    ry = field.center[..., 1] - p_l[:, None, 1]
    x = rx * ux[:, None] + ry * uy[:, None]
    y = ux[:, None] * ry - uy[:, None] * rx
    d = np.sqrt(x * x + y * y)
    same = same_cluster(labels)
    single = same.sum(axis=2) == 1
    r = np.where(single, field.a, field.a + margin)
    act = np.asarray(field.active, dtype=bool)
    code = np.asarray(latch) & laws.LATCH_CODE
    along = act & (x > -r) & (x < dist[:, None] + r) & (d > 0)
    hx = goal[:, None, 0] - field.center[..., 0]
    hy = goal[:, None, 1] - field.center[..., 1]
    goal_in = act & ~single & (np.sqrt(hx * hx + hy * hy) < r)
    enclosed = (same & goal_in[:, None, :]).any(axis=2)
    left = along & (code == laws.LATCH_H_NEG) & ~enclosed
    right = along & (code == laws.LATCH_H_POS) & ~enclosed
    steer = left | right
    # the tangent directions in the line's frame: the unit vector to the centre turned by ±α,
    # sin α = R/d (α = 90° within R)
    dd = np.where(d > 0, d, 1.0)
    ex, ey = x / dd, y / dd
    wide = d > r
    sa = np.where(wide, r / dd, 1.0)
    ca = np.where(wide, np.sqrt(np.maximum(d * d - r * r, 0.0)) / dd, 0.0)
    lx, ly = ex * ca - ey * sa, ex * sa + ey * ca  # turned left (+α)
    qx, qy = ex * ca + ey * sa, ey * ca - ex * sa  # turned right (−α)
    # past straight back: clamp to straight back
    back_l = (ey >= 0) & (ly < 0)
    back_r = (ey <= 0) & (qy > 0)
    cx = np.where(left, np.where(back_l, -1.0, lx), np.where(back_r, -1.0, qx))
    cy = np.where(left, np.where(back_l, 0.0, ly), np.where(back_r, 0.0, qy))
    cx = np.where(steer, cx, 1.0)  # (entries not steered for: any unit vector)
    cy = np.where(steer, cy, 0.0)
    ang = pseudo_angle(cx, np.where(left, cy, -cy))  # the turn towards the side, larger is further
    front = np.where(steer, d - r, np.inf)
    near = front.argmin(axis=1)
    has = np.take_along_axis(front, near[:, None], axis=1)[:, 0] < np.inf
    mine = steer & (labels == np.take_along_axis(labels, near[:, None], axis=1))
    key = np.where(mine, ang, -np.inf)
    pick = key.argmax(axis=1)
    best = np.take_along_axis(key, pick[:, None], axis=1)[:, 0]
    apply = has & ok & (best > 0)
    bx = np.take_along_axis(cx, pick[:, None], axis=1)[:, 0]
    by = np.take_along_axis(cy, pick[:, None], axis=1)[:, 0]
    tx = p_t[:, 0] - p_l[:, 0]
    ty = p_t[:, 1] - p_l[:, 1]
    length = np.sqrt(tx * tx + ty * ty)
    wx = bx * ux - by * uy
    wy = bx * uy + by * ux
    aim = p_t.copy()
    aim[:, 0] = np.where(apply, p_l[:, 0] + length * wx, p_t[:, 0])
    aim[:, 1] = np.where(apply, p_l[:, 1] + length * wy, p_t[:, 1])
    # a single cylinder steered for: the aim goes round it, the rotational term is off
    passed = mine & (apply & np.take_along_axis(single, near[:, None], axis=1)[:, 0])[:, None]
    return aim, np.where(passed, laws.LATCH_PASS, latch).astype(np.int8)


def _escape(memory, in_cluster, trigger):
    """:func:`vapf_env.laws.escape_latch` on the entries of the clusters the agent is in. Returns
    (memory, switched ``(B, A)`` bool)."""
    if trigger is None:
        return memory, np.zeros(memory.shape[:2], dtype=bool)
    switched, escaped = laws.escape_latch(np.where(in_cluster, memory, laws.LATCH_NONE).astype(np.int8), trigger)
    return np.where(in_cluster, switched, memory).astype(np.int8), escaped


def gate(memory, in_cluster, blocked, keep_escaped: bool = False):
    """The latch the avoidance law applies ``(B, A, M)`` int8: the memory, but
    :data:`vapf_env.laws.LATCH_PASS` (no rotational term) on the entries of a cluster the agent is in
    whose way to the goal it no longer blocks; with ``keep_escaped`` (the followers) not on an entry
    a stall escape switched (:data:`vapf_env.laws.LATCH_ESCAPED`): a follower stalled where its way
    looks clear (held in a gap too narrow for it by the members' overlapping repulsion) goes round
    on the escape's side."""
    clear = in_cluster & ~blocked & (memory != laws.LATCH_NONE)
    if keep_escaped:
        clear = clear & ((memory & laws.LATCH_ESCAPED) == 0)
    return np.where(clear, laws.LATCH_PASS, memory).astype(np.int8)


def cluster_field(field: laws.ObstacleField, labels, inflate: float, goal=None, delta0: float = 0.0):
    """``field`` with the gaps inside each cluster closed: every member's horizontal semi-axis grows by
    half the gap between its envelope and the nearest other member's (not below 0, at most
    ``inflate`` [m]), so that two members' envelopes touch where they had a gap narrower than the
    formation and a row whose envelopes overlap is left as it is; a single obstacle does not grow,
    and none grows so far that its influence region (δ < ``delta0``) would reach horizontally over
    ``goal`` ``(B, 3)`` (where given), so that a goal beside a cluster stays reachable. The vertical semi-axes and the under-pass
    flags stay. These are the envelopes the virtual leader avoids: the gaps inside a cluster are
    closed to it, and it goes round the cluster's outside. Returns (the field, the growth of each
    obstacle's horizontal semi-axis ``(B, M)`` [m])."""
    same = same_cluster(labels)
    m = labels.shape[1]
    dx = field.center[:, :, None, 0] - field.center[:, None, :, 0]
    dy = field.center[:, :, None, 1] - field.center[:, None, :, 1]
    gap = np.sqrt(dx * dx + dy * dy) - (field.a[:, :, None] + field.a[:, None, :])
    gap = np.where(same & ~np.eye(m, dtype=bool)[None], gap, np.inf)
    nearest = gap.min(axis=2, initial=np.inf)  # inf for a single obstacle: not grown
    grow = np.where(np.isfinite(nearest), np.minimum(np.maximum(0.5 * nearest, 0.0), inflate), 0.0)
    if goal is not None:  # at most what keeps the goal horizontally outside the grown region
        gx = goal[:, None, 0] - field.center[..., 0]
        gy = goal[:, None, 1] - field.center[..., 1]
        room = np.sqrt(gx * gx + gy * gy) / (1.0 + delta0) - field.a
        grow = np.minimum(grow, np.maximum(room, 0.0))
    return laws.ObstacleField(field.center, field.a + grow, field.b, field.active, field.under_allowed), grow


def leader_field(field: laws.ObstacleField, gains, goal, labels=None):
    """The envelopes the composite leader going to ``goal`` ``(B, 3)`` avoids, their growth
    ``(B, M)`` [m] and the clusters ``(B, M)``: :func:`cluster_field` of ``field`` with its clusters
    (``labels``, computed where None) and :data:`CLUSTER_INFLATE` · r_a."""
    if labels is None:
        labels = cluster_labels(field, gains.delta0, CLUSTER_WIDTH * gains.r_a)
    grown, grow = cluster_field(field, labels, CLUSTER_INFLATE * gains.r_a, goal, gains.delta0)
    return grown, grow, labels


def leader_goal(p_t, v_t) -> np.ndarray:
    """The leader's goal ``(B, 3)``: the target ``p_t`` [m] moved :data:`LOOKAHEAD` s along its
    velocity ``v_t`` [m/s] (a static target is its own goal)."""
    return p_t + LOOKAHEAD * v_t


def follower_goal(p, p_l, p_t, v_t) -> np.ndarray:
    """Each follower's goal ``(B, N, 3)``: the leader's (:func:`leader_goal`) shifted by the
    follower's offset from the leader (the formation goes to the goal as one body)."""
    return leader_goal(p_t, v_t)[:, None, :] + (p - p_l[:, None, :])


def leader_cluster_latch(p_l, p_t, v_t, field: laws.ObstacleField, memory, gains, *, trigger=None, grow=None,
                         labels=None):
    """The virtual leader's latch and cluster memory for this step, from its last memory ``memory``
    ``(B, M)``. ``p_l``, ``p_t``, ``v_t`` ``(B, 3)``; ``field`` the envelopes the leader avoids;
    ``trigger`` ``(B,)`` bool the leader's stall-escape trigger (switches the side of the clusters it
    is in) or None; ``grow`` ``(B, M)`` [m] how much ``field``'s envelopes are inflated
    (:func:`leader_field`; None: not at all) and ``labels`` ``(B, M)`` the clusters (those of the
    envelopes before they grew; None: ``field``'s own). The leader keeps half the formation's width
    clear of every obstacle's own envelope (the strip's margin: that half width less the growth). Returns (latch ``(B, M)`` int8, the one :func:`vapf_env.laws.avoidance` applies, with
    :func:`gate`; memory ``(B, M)`` int8, the one to keep)."""
    width = CLUSTER_WIDTH * gains.r_a
    if labels is None:
        labels = cluster_labels(field, gains.delta0, width)
    same = same_cluster(labels)
    p = p_l[:, None, :]
    _, delta, _ = laws.clearance(p, field)
    inside = np.asarray(field.active, dtype=bool)[:, None, :] & (delta < gains.delta0)
    margin = 0.5 * width if grow is None else 0.5 * width - grow
    st = strip(p, leader_goal(p_t, v_t)[:, None, :], field, same, margin)
    decision = decide(st)
    out, in_cluster = remember(memory[:, None, :], inside, delta, same, decision, st.blocked)
    out = switch_side(out, decision, st, (same.sum(axis=2) == 1)[:, None, :], SWITCH_MARGIN * gains.r_a)
    out, _ = _escape(out, in_cluster, None if trigger is None else np.asarray(trigger, dtype=bool)[:, None])
    return gate(out, in_cluster, st.gated)[:, 0], out[:, 0]


def follower_cluster_latch(p, p_l, p_t, v_t, field: laws.ObstacleField, memory, leader_memory, gains, *,
                           trigger=None):
    """The followers' cluster memory ``(B, N, M)`` int8 for this step, from their last one
    ``memory`` and the leader's ``leader_memory`` ``(B, M)`` (the env's, shared by the formation).

    Each follower goes to the leader's goal shifted by its own offset from the leader. It takes the
    leader's side for a cluster the leader has one for (flags dropped), except where that side is
    infeasible for it: the side is around the cluster horizontally, the follower's own way past the
    cluster on the other side needs no shift at all (left or right ≤ 0), and the cluster begins
    nearer ahead of it than the sideways shift the shared side needs (it cannot cross in front of
    the cluster any more at 45° or less; beside or behind the cluster, always), or its own stall
    escape switched its side. There, and for clusters the leader has no side for, it keeps its own
    memory (:func:`remember`). ``trigger`` ``(B, N)`` bool: the followers' stall escapes.
    Returns (latch ``(B, N, M)`` int8 for :func:`vapf_env.laws.avoidance`, with :func:`gate`; memory
    ``(B, N, M)`` int8 to keep; switched ``(B, N)`` bool: the followers an escape switched)."""
    labels = cluster_labels(field, gains.delta0, CLUSTER_WIDTH * gains.r_a)
    same = same_cluster(labels)
    _, delta, _ = laws.clearance(p, field)
    inside = np.asarray(field.active, dtype=bool)[:, None, :] & (delta < gains.delta0)
    st = strip(p, follower_goal(p, p_l, p_t, v_t), field, same, 0.0)
    own, in_cluster = remember(memory, inside, delta, same, decide(st), st.blocked)
    own, switched = _escape(own, in_cluster, trigger)
    shared = np.broadcast_to((leader_memory & laws.LATCH_CODE)[:, None, :], own.shape)
    crosses = (((shared == laws.LATCH_H_NEG) & (st.right <= 0) & (st.front < st.left))
               | ((shared == laws.LATCH_H_POS) & (st.left <= 0) & (st.front < st.right)))
    escaped = (own & laws.LATCH_ESCAPED) != 0
    follow = (shared != laws.LATCH_NONE) & ~crosses & ~escaped
    out = np.where(follow, shared, own).astype(np.int8)
    return gate(out, in_cluster, st.gated, keep_escaped=True), out, switched
