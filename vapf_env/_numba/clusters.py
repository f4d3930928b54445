"""The cluster sense of :mod:`vapf_env.clusters` as one numba kernel per call: the clusters of a
lane's obstacles, each agent's strip of every cluster along its line to the goal, the decision, the
memory with its leave rule, the stall escape on the clusters it is in and, for followers, the
leader's shared side. Same formulas, comparisons and tie-breaks as the numpy reference, lane by
lane."""

from __future__ import annotations

import math

import numpy as np

from . import CLEARANCE_FLOOR, PARALLEL, chunk, jit, nmax, nmin, pjit, prange, span
from .laws import _far_bounds
from .laws import _surely_outside as _outside

_NONE, _HP, _HN, _VP, _VN, _CODE, _ESC = 0, 1, 2, 3, 4, 7, 8  # vapf_env.laws' latch codes


@jit
def _surely_outside(dx, dy, dz, aa, bb, delta0):
    """True only where the offset d lies outside the influence region δ < δ0 of an envelope with
    semi-axes ``aa``, ``bb`` by at least a relative 1e-9 (ρ² > (1 + δ0)²(1 + 1e-9), tested without
    a division or a root), so that the exact ρ − 1 >= δ0; False (compute it) anywhere else."""
    a2 = aa * aa
    b2 = bb * bb
    ab = a2 * b2
    if not (ab >= 1e-280 and ab <= 1e280):
        return False
    ell = (dx * dx + dy * dy) * b2 + dz * dz * a2
    return ell > (1.0 + delta0) * (1.0 + delta0) * (1.0 + 1e-9) * ab and ell <= 1e300 * ab


@jit
def _labels(center, ax, bx, active, bi, delta0, width, labels, stack):
    """clusters.cluster_labels of lane ``bi`` into ``labels`` ``(M,)``: the smallest index of each
    active obstacle's connected component (−1 inactive), by a depth-first search from each
    unlabelled obstacle in index order (its start is the component's smallest index)."""
    nm = labels.shape[0]
    for j in range(nm):
        labels[j] = -1
    for s in range(nm):
        if not active[bi, s] or labels[s] >= 0:
            continue
        labels[s] = s
        top = 0
        stack[0] = s
        top = 1
        while top > 0:
            top -= 1
            i = stack[top]
            for j in range(nm):
                if labels[j] >= 0 or not active[bi, j]:
                    continue
                dx = center[bi, i, 0] - center[bi, j, 0]
                dy = center[bi, i, 1] - center[bi, j, 1]
                dz = abs(center[bi, i, 2] - center[bi, j, 2])
                sa = ax[bi, i] + ax[bi, j]
                sb = bx[bi, i] + bx[bi, j]
                if (math.sqrt(dx * dx + dy * dy) - sa < nmax(delta0 * sa, width)
                        and dz - sb < nmax(delta0 * sb, width)):
                    labels[j] = s
                    stack[top] = j
                    top += 1


@jit
def cluster_labels(field, delta0, width, out, lanes):
    """clusters.cluster_labels into ``out`` ``(B, M)`` int64 on the lanes ``lanes``."""
    center, ax, bx, active, _ = field  # an ObstacleField
    nm = center.shape[1]
    labels = np.empty(nm, dtype=np.int64)
    stack = np.empty(nm, dtype=np.int64)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        _labels(center, ax, bx, active, bi, delta0, width, labels, stack)
        for j in range(nm):
            out[bi, j] = labels[j]


@jit
def cluster_spacing(field, labels_all, inflate, spacing_out, lanes):
    """The goal-free part of clusters.cluster_field's growth on the lanes ``lanes``: half the gap
    from each obstacle's envelope to its nearest cluster member's, clamped to [0, ``inflate``] [m]
    (0 without another member), into ``spacing_out`` ``(B, M)``. It depends on the envelopes and the
    clusters ``labels_all`` ``(B, M)`` only, so static obstacles need it once an episode."""
    center, ax, _, _, _ = field  # an ObstacleField
    nm = center.shape[1]
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for i in range(nm):
            li = labels_all[bi, i]
            nearest = np.inf
            for j in range(nm):
                if j == i or li < 0 or labels_all[bi, j] != li:
                    continue
                dx = center[bi, i, 0] - center[bi, j, 0]
                dy = center[bi, i, 1] - center[bi, j, 1]
                nearest = min(nearest, math.sqrt(dx * dx + dy * dy) - (ax[bi, i] + ax[bi, j]))
            g = 0.0
            if nearest < np.inf:
                g = min(max(0.5 * nearest, 0.0), inflate)
            spacing_out[bi, i] = g


@jit
def cluster_grow(field, spacing, goal, delta0, a_out, grow_out, lanes):
    """clusters.cluster_field's growth on the lanes ``lanes``: the grown horizontal semi-axes into
    ``a_out`` and the growth into ``grow_out`` ``(B, M)`` [m], from :func:`cluster_spacing`'s
    ``spacing`` ``(B, M)``, never over ``goal`` ``(B, 3)``.

    The room to the goal is computed (a root and a division) only where it can be below the
    spacing: where dx² + dy² > t²(1 + 1e-9), t = (spacing + a)(1 + δ0) in [0, 1e150] and
    dx² + dy² <= 1e300, the room exceeds the spacing by far more than its roundings, so the growth
    is the spacing (NaN anywhere fails the test)."""
    center, ax, _, _, _ = field  # an ObstacleField
    nm = center.shape[1]
    scale = 1.0 + delta0
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for i in range(nm):
            gx = goal[bi, 0] - center[bi, i, 0]
            gy = goal[bi, 1] - center[bi, i, 1]
            sq = gx * gx + gy * gy
            sp = spacing[bi, i]
            t = (sp + ax[bi, i]) * scale
            if scale > 0.0 and t >= 0.0 and t <= 1e150 and sq > t * t * (1.0 + 1e-9) and sq <= 1e300:
                g = sp
            else:
                room = math.sqrt(sq) / (1.0 + delta0) - ax[bi, i]
                g = nmin(sp, nmax(room, 0.0))  # np.minimum, np.maximum: NaN propagates
            grow_out[bi, i] = g
            a_out[bi, i] = ax[bi, i] + g


@jit
def cluster_latch(p, goal, origin, field, labels_all, memory, shared, trigger, free, c, margins, out, latch_out,
                  switched, lanes):
    """clusters.leader_cluster_latch (``shared`` of shape ``(B, 0)``) or
    clusters.follower_cluster_latch (``shared`` the leader's memory ``(B, M)``) on the lanes
    ``lanes``: agents ``p`` ``(B, A, 3)`` going to ``goal`` ``(B, 3)`` shifted by each agent's offset
    from ``origin`` ``(B, 3)`` (clusters.follower_goal; ``(B, 0)``: not shifted), the clusters ``labels_all`` ``(B, M)``
    (:func:`cluster_labels` of ``field``), their memory ``(B, A, M)`` int8 and
    stall-escape ``trigger`` ``(B, A)`` bool (``(B, 0)``: none), ``free`` ``(B, A)`` bool the agents
    clear of every region of ``field`` (vapf_env.state.State.region_free: their pairs are not
    tested again; ``(B, 0)``: not known), ``field`` an ObstacleField, ``c`` =
    (delta0, width [m], switch [m]: the leader's clusters.switch_side margin, negative for none),
    ``margins`` ``(B, M)`` [m] the strip's margin of each obstacle. Writes the
    new memory into ``out`` ``(B, A, M)``, the latch the avoidance law applies (clusters.gate) into
    ``latch_out`` and the agents an escape switched into ``switched`` ``(B, A)``. Each cluster's aggregates (the reference's maxima
    over its members along the line, or over all its members) are gathered in one pass over the
    obstacles, by label, in per-cluster work arrays that are reset only at the labels (the only
    entries read). The exact ρ of a remembered obstacle that :func:`_surely_outside` places outside
    the region is only needed to find the nearest remembered member (whose code is kept): it is
    computed only where that choice can matter (no member inside the region's bound, and members
    remembering different codes), else the members' common code is taken. The strip's aggregates
    are skipped where nothing reads them (the agent remembers every obstacle, no shared side is
    horizontal, the leader has no single-obstacle cluster: see the pass)."""
    center, ax, bx, active, under = field  # an ObstacleField
    delta0, width, switch = c
    na = p.shape[1]
    nm = center.shape[1]
    use_shared = shared.shape[1] == nm and nm > 0
    has_trigger = trigger.shape[1] == na
    has_free = free.shape[1] == na
    shifted = origin.shape[1] == 3
    # per cluster (indexed by its label): along-the-line maxima (0) and all-member maxima (1)
    agg = np.empty((2, 4, nm))  # left, right, over, under
    front = np.empty(nm)  # the nearest along-the-line member's x − R
    under_ok = np.empty((2, nm), dtype=np.bool_)
    any_along = np.empty(nm, dtype=np.bool_)
    blocked = np.empty(nm, dtype=np.bool_)
    blocked_own = np.empty(nm, dtype=np.bool_)  # by a member's own envelope (no margin)
    ahead = np.empty(nm, dtype=np.bool_)  # every member's centre ahead along the line
    size = np.empty(nm, dtype=np.int64)
    in_cl = np.empty(nm, dtype=np.bool_)
    best = np.empty(nm, dtype=np.int64)
    best_key = np.empty(nm)
    own = np.empty(nm, dtype=np.int8)  # per cluster: its code before the shared side
    rem_code = np.empty(nm, dtype=np.int8)
    rem_n = np.empty(nm, dtype=np.int64)
    rem_mixed = np.empty(nm, dtype=np.bool_)
    lf_c = np.empty(nm)  # per cluster: the left / right aggregates and the front the shared side is tested on
    rt_c = np.empty(nm)
    fr_c = np.empty(nm)
    gate_c = np.empty(nm, dtype=np.bool_)  # in the cluster's region and not gated (clusters.gate)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        labels = labels_all[bi]
        for ai in range(na):
            px = p[bi, ai, 0]
            py = p[bi, ai, 1]
            pz = p[bi, ai, 2]
            # the fast path: no memory, no shared side and surely outside every region -> all NONE
            # (what the full pass below gives there: nothing is in a cluster, remembered or shared)
            quiet = True
            clear = has_free and free[bi, ai]  # (its every pair placed outside by the region test already)
            for j in range(nm):
                if memory[bi, ai, j] != _NONE or (use_shared and shared[bi, j] != _NONE):
                    quiet = False
                    break
                if not clear and labels[j] >= 0 and not _surely_outside(
                        px - center[bi, j, 0], py - center[bi, j, 1], pz - center[bi, j, 2], ax[bi, j], bx[bi, j],
                        delta0):
                    quiet = False
                    break
            if quiet:
                for j in range(nm):
                    out[bi, ai, j] = _NONE
                    latch_out[bi, ai, j] = _NONE
                if has_trigger:
                    switched[bi, ai] = False
                continue
            # the line to the goal (the full pass's only: the fast path above needs none of it)
            if shifted:  # the same operations as clusters.follower_goal
                gx = (goal[bi, 0] + (px - origin[bi, 0])) - px
                gy = (goal[bi, 1] + (py - origin[bi, 1])) - py
            else:
                gx = goal[bi, 0] - px
                gy = goal[bi, 1] - py
            dist = math.sqrt(gx * gx + gy * gy)
            if dist > 1e-9:
                ux = gx / dist
                uy = gy / dist
            else:
                ux = 1.0
                uy = 0.0
            for k in range(nm):  # per cluster, at its label (its smallest index): only those are read
                if labels[k] != k:
                    continue
                for s in range(2):
                    for q in range(4):
                        agg[s, q, k] = -np.inf
                    under_ok[s, k] = True
                any_along[k] = False
                front[k] = np.inf
                blocked[k] = False
                blocked_own[k] = False
                ahead[k] = True
                size[k] = 0
                in_cl[k] = False
                best[k] = -1
                best_key[k] = np.inf
                rem_n[k] = 0
                rem_mixed[k] = False
            # The strip's aggregates (left, right, over, under, front) feed the decision, the
            # leader's switch_side and the shared side's crossing test only. A cluster with a
            # remembered member never takes the decision (clusters.remember keeps that member's
            # code), switch_side acts on single obstacles only, the crossing test on horizontal
            # shared sides only: where the agent remembers every obstacle, no obstacle's shared
            # side is horizontal and (for the leader) no cluster is a single obstacle, they are
            # never read, and the members' pass computes only what the gate and the memory need.
            strips = False
            for j in range(nm):  # (no early exit: a reduction LLVM can vectorise)
                if labels[j] >= 0:
                    sh = shared[bi, j] & _CODE if use_shared else _NONE
                    if memory[bi, ai, j] == _NONE or sh == _HN or sh == _HP:
                        strips = True
            if switch >= 0 and not strips:  # the leader: a single obstacle (members follow their label)
                for j in range(nm):
                    if labels[j] == j:
                        single = True
                        for i in range(j + 1, nm):
                            if labels[i] == j:
                                single = False
                                break
                        if single:
                            strips = True
                            break
            for j in range(nm):
                lj = labels[j]
                if lj < 0:
                    continue
                dx = px - center[bi, j, 0]
                dy = py - center[bi, j, 1]
                dz = pz - center[bi, j, 2]
                mj = memory[bi, ai, j]
                remembered = mj != _NONE
                if _surely_outside(dx, dy, dz, ax[bi, j], bx[bi, j], delta0):
                    if remembered:  # its exact d > δ0 is needed only to pick the nearest: deferred
                        if rem_n[lj] == 0:
                            rem_code[lj] = mj
                        elif mj != rem_code[lj]:
                            rem_mixed[lj] = True
                        rem_n[lj] += 1
                else:
                    a2 = ax[bi, j] * ax[bi, j]
                    b2 = bx[bi, j] * bx[bi, j]
                    rho = math.sqrt((dx * dx + dy * dy) / a2 + dz * dz / b2)
                    d = nmax(rho - 1.0, CLEARANCE_FLOOR)
                    if d < delta0:
                        in_cl[lj] = True
                    if remembered and d < best_key[lj]:
                        best_key[lj] = d
                        best[lj] = j
                rx = center[bi, j, 0] - px
                ry = center[bi, j, 1] - py
                x = rx * ux + ry * uy
                y = ux * ry - uy * rx
                margin = margins[bi, j]
                r = ax[bi, j] + margin
                r0 = ax[bi, j]
                size[lj] += 1
                if not x > 0:
                    ahead[lj] = False
                if x > -r0 and x < dist + r0 and abs(y) < r0:
                    blocked_own[lj] = True
                if not strips:
                    if x > -r and x < dist + r and abs(y) < r:
                        blocked[lj] = True
                    continue
                v0 = y + r
                v1 = r - y
                v2 = (center[bi, j, 2] + (bx[bi, j] + margin)) - pz
                v3 = pz - (center[bi, j, 2] - (bx[bi, j] + margin))
                ok = under[bi, j]
                if x > -r and x < dist + r:  # along the line: the first set
                    any_along[lj] = True
                    front[lj] = min(front[lj], x - r)
                    if abs(y) < r:
                        blocked[lj] = True
                    agg[0, 0, lj] = max(agg[0, 0, lj], v0)
                    agg[0, 1, lj] = max(agg[0, 1, lj], v1)
                    agg[0, 2, lj] = max(agg[0, 2, lj], v2)
                    agg[0, 3, lj] = max(agg[0, 3, lj], v3)
                    under_ok[0, lj] = under_ok[0, lj] and ok
                agg[1, 0, lj] = max(agg[1, 0, lj], v0)  # all members: the second
                agg[1, 1, lj] = max(agg[1, 1, lj], v1)
                agg[1, 2, lj] = max(agg[1, 2, lj], v2)
                agg[1, 3, lj] = max(agg[1, 3, lj], v3)
                under_ok[1, lj] = under_ok[1, lj] and ok
            # each cluster's decision, memory and escape once (at its label, its smallest index)
            any_escape = False
            for k in range(nm):
                if labels[k] != k:
                    continue
                s = 0 if any_along[k] else 1
                fr_c[k] = front[k] if any_along[k] else -np.inf
                lf = agg[s, 0, k]
                rt = agg[s, 1, k]
                ov = agg[s, 2, k]
                un = agg[s, 3, k] if under_ok[s, k] else np.inf
                lf_c[k] = lf
                rt_c[k] = rt
                in_cluster = in_cl[k]
                is_blocked = blocked[k]
                gate_c[k] = in_cluster and not (blocked_own[k] if size[k] == 1 else is_blocked)
                # clusters.decide
                side = min(lf, rt)
                up = min(ov, un)
                if up < side:
                    decision = _VN if un < ov else _VP
                else:
                    decision = _HN if lf < rt else _HP
                # clusters.remember
                bj = best[k]
                if rem_n[k] > 0 and not (bj >= 0 and best_key[k] <= delta0):
                    if bj < 0 and not rem_mixed[k]:
                        remembered = rem_code[k]  # every candidate has this code
                    else:  # the deferred members' exact d, merged in index order (rare)
                        key = best_key[k]
                        for j in range(nm):
                            if labels[j] != k or memory[bi, ai, j] == _NONE:
                                continue
                            dx = px - center[bi, j, 0]
                            dy = py - center[bi, j, 1]
                            dz = pz - center[bi, j, 2]
                            if not _surely_outside(dx, dy, dz, ax[bi, j], bx[bi, j], delta0):
                                continue
                            a2 = ax[bi, j] * ax[bi, j]
                            b2 = bx[bi, j] * bx[bi, j]
                            rho = math.sqrt((dx * dx + dy * dy) / a2 + dz * dz / b2)
                            d = nmax(rho - 1.0, CLEARANCE_FLOOR)
                            if d < key or (d == key and j < bj):
                                key = d
                                bj = j
                        remembered = memory[bi, ai, bj] if bj >= 0 else _NONE
                else:
                    remembered = memory[bi, ai, bj] if bj >= 0 else _NONE
                if remembered != _NONE and (in_cluster or is_blocked):
                    code = remembered
                elif in_cluster:
                    code = decision
                else:
                    code = _NONE
                # clusters.switch_side (the leader's, single obstacles only)
                if (switch >= 0 and (code == _HN or code == _HP) and (decision == _HN or decision == _HP)
                        and decision != code and ahead[k] and size[k] == 1):
                    need_kept = lf if code == _HN else rt
                    need_new = lf if decision == _HN else rt
                    if need_new + switch < need_kept:
                        code = decision
                # clusters._escape (laws.escape_latch) on the clusters the agent is in
                if has_trigger and trigger[bi, ai] and in_cluster and (code & _CODE) != _NONE:
                    base = code & _CODE
                    if base == _HP or base == _HN:
                        if (code & _ESC) != 0:
                            base = _VP
                        else:
                            base = _HN if base == _HP else _HP
                    elif base == _VP:
                        base = _HP
                    else:
                        base = _VP
                    code = base | _ESC
                    any_escape = True
                own[k] = code
            for i in range(nm):
                li = labels[i]
                if li < 0:  # inactive: nothing of its own (lf = rt = fr = −inf: the shared side never crosses)
                    code = _NONE
                    if use_shared:
                        code = shared[bi, i] & _CODE
                    out[bi, ai, i] = code
                    latch_out[bi, ai, i] = code
                    continue
                code = own[li]
                if use_shared:  # clusters.follower_cluster_latch: the leader's side unless it crosses
                    sh = shared[bi, i] & _CODE
                    lf = lf_c[li]
                    rt = rt_c[li]
                    fr = fr_c[li]
                    crosses = (sh == _HN and rt <= 0 and fr < lf) or (sh == _HP and lf <= 0 and fr < rt)
                    if sh != _NONE and not crosses and (code & _ESC) == 0:
                        code = sh
                out[bi, ai, i] = code
                # clusters.gate (keep_escaped for the followers: an escaped entry is not gated)
                gated = gate_c[li] and code != _NONE and not (use_shared and (code & _ESC) != 0)
                latch_out[bi, ai, i] = 5 if gated else code
            if has_trigger:
                switched[bi, ai] = any_escape


@pjit
def cluster_latch_par(p, goal, origin, field, labels_all, memory, shared, trigger, free, c, margins, out, latch_out,
                      switched, nt):
    """:func:`cluster_latch` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        cluster_latch(p, goal, origin, field, labels_all, memory, shared, trigger, free, c, margins, out, latch_out,
                      switched, chunk(i, nt, p.shape[0]))


PARALLEL[cluster_latch] = cluster_latch_par


@jit
def leader_cluster(lc, p_l, p_t, v_t, field, labels_all, spacing, memory, stall, work, gated, memory_out, clear,
                   lanes):
    """The composite leader's cluster step on the lanes ``lanes`` in one call (what
    vapf_env.laws.leader_control does before its avoidance law, with the numpy reference's operations):
    its goal (clusters.leader_goal), its stall-escape trigger (step.leader_escape, from the leader's
    stall timer ``stall`` ``(B,)`` [s]), its grown envelopes (:func:`cluster_grow` from
    :func:`cluster_spacing`'s ``spacing``) and :func:`cluster_latch` on them with the strip's margin
    half the formation's width less the growth.

    ``lc`` = (delta0, width [m], lookahead [s], dt [s], escape_time [s]); ``p_l`` ``(B, 1, 3)``,
    ``p_t``, ``v_t`` ``(B, 3)``; ``field`` the leader's ungrown envelopes (an ObstacleField) with
    their clusters ``labels_all`` ``(B, M)``; ``memory`` ``(B, 1, M)`` int8 the leader's cluster
    memory. ``work`` = (goal ``(B, 3)``, grown semi-axes ``(B, M)``, growth ``(B, M)``, margins
    ``(B, M)``, trigger ``(B, 1)`` bool or ``(B, 0)`` (no escape), switched ``(B, 1)``, aim ``(B, 3)``),
    written here. Writes the latch the avoidance law applies into ``gated``, the new memory into
    ``memory_out`` (``(B, 1, M)`` int8 each) and the point the leader's attraction pulls it to
    (clusters.leader_aim) into ``aim``. ``clear`` ``(B, 1)`` bool, or ``(B, 0)`` (not written): where
    the leader's every pair with the grown envelopes is one ``laws._surely_outside`` places outside
    (what the leader law's avoidance would test; tested once here for it and the cluster kernel)."""
    delta0, width, lookahead, dt, escape_time, switch = lc
    goal, grown, grow, margins, trigger, switched, aim = work
    has_trigger = trigger.shape[1] == 1
    half = 0.5 * width
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for c in range(3):
            goal[bi, c] = p_t[bi, c] + lookahead * v_t[bi, c]
        if has_trigger:  # laws.escape_trigger
            t = stall[bi]
            now = math.floor(t / escape_time + 1e-9)
            before = math.floor((t - dt) / escape_time + 1e-9)
            trigger[bi, 0] = now >= 1 and now > before
    cluster_grow(field, spacing, goal, delta0, grown, grow, lanes)
    nm = grow.shape[1]
    for lane in range(count):
        bi = lo + lane
        for j in range(nm):
            margins[bi, j] = half - grow[bi, j]
    grown_field = (field[0], grown, field[2], field[3], field[4])
    if clear.shape[1] == 1:
        center, bx, active = field[0], field[2], field[3]
        for lane in range(count):
            bi = lo + lane
            px = p_l[bi, 0, 0]
            py = p_l[bi, 0, 1]
            pz = p_l[bi, 0, 2]
            ok = True
            for j in range(nm):
                aa = grown[bi, j]
                bb = bx[bi, j]
                thr, lmax = _far_bounds(aa, bb, delta0)
                if not _outside(px - center[bi, j, 0], py - center[bi, j, 1], pz - center[bi, j, 2], aa * aa, bb * bb,
                                thr, lmax, active[bi, j]):
                    ok = False
                    break
            clear[bi, 0] = ok
    cluster_latch(p_l, goal, np.empty((p_l.shape[0], 0)), grown_field, labels_all, memory,
                  np.empty((p_l.shape[0], 0), dtype=np.int8), trigger, clear, (delta0, width, switch), margins,
                  memory_out, gated, switched, lanes)
    leader_aim(p_l, p_t, goal, grown_field, labels_all, gated, margins, aim, lanes)


@jit
def _pseudo_angle(cx, cy):
    """clusters.pseudo_angle."""
    p = 1.0 - cx / (abs(cx) + abs(cy))
    return -p if cy < 0 else p


@jit
def _circle(cx, cy, a, margin, single, px, py, ux, uy):
    """An obstacle's centre (cx, cy) in the frame of the line from (px, py) along (ux, uy): (x along,
    y to its left, the distance d, the circle's radius r: ``a`` for a single obstacle, else
    ``a + margin``), as clusters.leader_aim computes them."""
    rx = cx - px
    ry = cy - py
    x = rx * ux + ry * uy
    y = ux * ry - uy * rx
    return x, y, math.sqrt(x * x + y * y), a if single else a + margin


@jit
def leader_aim(p_l, p_t, goal, field, labels_all, latch, margins, aim, lanes):
    """clusters.leader_aim on the lanes ``lanes``: ``p_l`` ``(B, 1, 3)``, ``p_t`` ``(B, 3)``, the
    leader's ``goal`` ``(B, 3)`` (clusters.leader_goal), the envelopes it avoids ``field`` with their
    clusters ``labels_all`` ``(B, M)``, the gated ``latch`` ``(B, 1, M)`` int8 and the margins
    ``(B, M)`` [m]; writes ``aim`` ``(B, 3)`` and LATCH_PASS into ``latch`` on a single cylinder
    steered for (the reference's returned latch)."""
    center, ax = field[0], field[1]
    nm = center.shape[1]
    size = np.empty(nm, dtype=np.int64)
    enclosed = np.empty(nm, dtype=np.bool_)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        labels = labels_all[bi]
        px = p_l[bi, 0, 0]
        py = p_l[bi, 0, 1]
        for c in range(3):
            aim[bi, c] = p_t[bi, c]
        gx = goal[bi, 0] - px
        gy = goal[bi, 1] - py
        dist = math.sqrt(gx * gx + gy * gy)
        if not dist > 1e-9:
            continue
        steered = False
        for j in range(nm):
            code = latch[bi, 0, j] & _CODE
            if labels[j] >= 0 and (code == _HN or code == _HP):
                steered = True
                break
        if not steered:  # the fast path: nothing latched round: the target itself
            continue
        ux = gx / dist
        uy = gy / dist
        for k in range(nm):
            size[k] = 0
            enclosed[k] = False
        for j in range(nm):
            if labels[j] >= 0:
                size[labels[j]] += 1
        for j in range(nm):
            lj = labels[j]
            if lj >= 0 and size[lj] > 1:
                r = ax[bi, j] + margins[bi, j]
                hx = goal[bi, 0] - center[bi, j, 0]
                hy = goal[bi, 1] - center[bi, j, 1]
                if math.sqrt(hx * hx + hy * hy) < r:
                    enclosed[lj] = True
        # the nearest steered circle's cluster, then its member that turns furthest
        near_front = np.inf
        near_label = -1
        for j in range(nm):
            lj = labels[j]
            if lj < 0 or enclosed[lj]:
                continue
            code = latch[bi, 0, j] & _CODE
            if code != _HN and code != _HP:
                continue
            x, y, d, r = _circle(center[bi, j, 0], center[bi, j, 1], ax[bi, j], margins[bi, j], size[lj] == 1,
                                 px, py, ux, uy)
            if x > -r and x < dist + r and d > 0:
                if d - r < near_front:
                    near_front = d - r
                    near_label = lj
        if near_label < 0:
            continue
        best = -np.inf
        bx = 0.0
        by = 0.0
        for j in range(nm):
            if labels[j] != near_label:
                continue
            code = latch[bi, 0, j] & _CODE
            if code != _HN and code != _HP:
                continue
            x, y, d, r = _circle(center[bi, j, 0], center[bi, j, 1], ax[bi, j], margins[bi, j],
                                 size[near_label] == 1, px, py, ux, uy)
            if not (x > -r and x < dist + r and d > 0):
                continue
            ex = x / d
            ey = y / d
            if d > r:
                sa = r / d
                ca = math.sqrt(max(d * d - r * r, 0.0)) / d
            else:
                sa = 1.0
                ca = 0.0
            if code == _HN:  # turned left (+α), past straight back: straight back
                cx = ex * ca - ey * sa
                cy = ex * sa + ey * ca
                if ey >= 0 and cy < 0:
                    cx = -1.0
                    cy = 0.0
                ang = _pseudo_angle(cx, cy)
            else:  # turned right (−α)
                cx = ex * ca + ey * sa
                cy = ey * ca - ex * sa
                if ey <= 0 and cy > 0:
                    cx = -1.0
                    cy = 0.0
                ang = _pseudo_angle(cx, -cy)
            if ang > best:
                best = ang
                bx = cx
                by = cy
        if best > 0:
            if size[near_label] == 1:  # a single cylinder: the aim goes round it, no rotational term
                for j in range(nm):
                    if labels[j] == near_label:
                        latch[bi, 0, j] = 5
            tx = p_t[bi, 0] - px
            ty = p_t[bi, 1] - py
            length = math.sqrt(tx * tx + ty * ty)
            wx = bx * ux - by * uy
            wy = bx * uy + by * ux
            aim[bi, 0] = px + length * wx
            aim[bi, 1] = py + length * wy


@pjit
def leader_cluster_par(lc, p_l, p_t, v_t, field, labels_all, spacing, memory, stall, work, gated, memory_out, clear,
                       nt):
    """:func:`leader_cluster` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        leader_cluster(lc, p_l, p_t, v_t, field, labels_all, spacing, memory, stall, work, gated, memory_out, clear,
                       chunk(i, nt, p_l.shape[0]))


PARALLEL[leader_cluster] = leader_cluster_par
