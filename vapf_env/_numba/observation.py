"""The observations (:func:`vapf_env.observation.observe_followers_numpy`, ``observe_leader_numpy``)
as numba kernels."""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import types as nbtypes
from numba.extending import intrinsic

from . import CLEARANCE_FLOOR, PARALLEL, chunk, jit, jit_inline, pjit, prange, span
from .arrays import Bodies
from .laws import _delta


@jit_inline
def _sort_less(x, y):
    """numpy's sort order: NaN after everything (inf included)."""
    return x < y or (y != y and x == x)


@jit_inline
def _stable_argsort(key, idx, n):
    """Stable argsort of key[:n] into idx[:n] (= np.argsort(kind="stable"))."""
    for i in range(n):
        idx[i] = i
    for i in range(1, n):
        cur = idx[i]
        kc = key[cur]
        j = i - 1
        while j >= 0 and _sort_less(kc, key[idx[j]]):
            idx[j + 1] = idx[j]
            j -= 1
        idx[j + 1] = cur


@jit
def _work(nn, nm):
    """The sort's work arrays (key, δ, idx) for N agents and M obstacles."""
    return np.empty(max(nn, nm)), np.empty(max(nm, 1)), np.empty(max(nn, nm), dtype=np.int64)


@jit
def _lane_work(nm):
    """A lane's obstacles as contiguous rows (cx, cy, cz, a, b, active, radius, height) ``(8, M)``,
    loaded once for the lane's agents."""
    return np.empty((8, max(nm, 1)))


@jit_inline
def _load_lane(field, cyl, bi, lane):
    """Fill ``lane`` (:func:`_lane_work`) with lane ``bi`` of ``field`` (an ObstacleField) and
    ``cyl`` = (radius, height) ``(B, M)``."""
    center, ax, bx, active, _ = field
    radius, height = cyl
    for j in range(center.shape[1]):
        lane[0, j] = center[bi, j, 0]
        lane[1, j] = center[bi, j, 1]
        lane[2, j] = center[bi, j, 2]
        lane[3, j] = ax[bi, j]
        lane[4, j] = bx[bi, j]
        lane[5, j] = 1.0 if active[bi, j] else 0.0
        lane[6, j] = radius[bi, j]
        lane[7, j] = height[bi, j]


@jit_inline
def _neighbours_block(me, q, w, bi, self_idx, scale, dest, work):
    """observation._sorted_neighbours for one agent ``me`` = (px, py, pz, vx, vy, vz) of lane ``bi``
    among the points ``q``, ``w`` ``(B, Q, 3)`` (without ``q[bi, self_idx]`` where self_idx >= 0),
    scaled by ``scale`` = (s, vs), written at ``dest`` = (out, row0, row1, off): out[row0, row1, off:]."""
    px, py, pz, vx, vy, vz = me
    s, vs = scale
    out, row0, row1, off = dest
    key, idx = work[0], work[2]
    nq = q.shape[1]
    for k in range(nq):
        dx = q[bi, k, 0] - px
        dy = q[bi, k, 1] - py
        dz = q[bi, k, 2] - pz
        key[k] = math.sqrt(dx * dx + dy * dy + dz * dz)
        if k == self_idx:
            key[k] = np.inf
    _stable_argsort(key, idx, nq)
    cnt = nq - 1 if self_idx >= 0 else nq
    o = off
    for r in range(cnt):
        k = idx[r]
        out[row0, row1, o] = (q[bi, k, 0] - px) / s
        out[row0, row1, o + 1] = (q[bi, k, 1] - py) / s
        out[row0, row1, o + 2] = (q[bi, k, 2] - pz) / s
        out[row0, row1, o + 3] = (w[bi, k, 0] - vx) / vs
        out[row0, row1, o + 4] = (w[bi, k, 1] - vy) / vs
        out[row0, row1, o + 5] = (w[bi, k, 2] - vz) / vs
        o += 6


@jit_inline
def _obstacles_block(px, py, pz, lane, nm, s, kobs, out, row0, row1, off, key, dl, idx):
    """observation._nearest_obstacles for one agent at (px, py, pz): the ``kobs`` nearest of the
    ``nm`` envelopes of its lane ``lane`` (:func:`_load_lane`), scaled by ``s``, written at
    ``out[row0, row1, off:]``; ``key``, ``dl``, ``idx`` the sort's work arrays. Returns the
    smallest δ of an active envelope (inf where none is active)."""
    for j in range(nm):
        dl[j] = _delta(px, py, pz, lane[0, j], lane[1, j], lane[2, j], lane[3, j], lane[4, j])
    nearest = np.inf
    for j in range(nm):
        d = dl[j]
        on = lane[5, j] != 0.0
        key[j] = d if on else np.inf
        if on and d < nearest:
            nearest = d
    _stable_argsort(key, idx, nm)
    kk = min(kobs, nm)
    o = off
    for r in range(kobs):
        j = idx[r] if r < kk else 0
        if r < kk and lane[5, j] != 0.0:
            out[row0, row1, o] = (lane[0, j] - px) / s
            out[row0, row1, o + 1] = (lane[1, j] - py) / s
            out[row0, row1, o + 2] = (lane[2, j] - pz) / s
            out[row0, row1, o + 3] = lane[6, j] / s
            out[row0, row1, o + 4] = lane[7, j] / s
            out[row0, row1, o + 5] = dl[j]
            out[row0, row1, o + 6] = 1.0
        else:
            for c in range(7):
                out[row0, row1, o + c] = 0.0
        o += 7
    return nearest


@jit_inline
def _nearest_delta(me, field, bi):
    """The smallest δ of an active envelope of ``field`` seen from ``me`` = (px, py, pz) of lane
    ``bi`` (inf where none is active), as :func:`_obstacles_block` returns it."""
    px, py, pz = me
    center, ax, bx, active, _ = field
    nearest = np.inf
    for j in range(center.shape[1]):
        if active[bi, j]:
            d = _delta(px, py, pz, center[bi, j, 0], center[bi, j, 1], center[bi, j, 2], ax[bi, j], bx[bi, j])
            if d < nearest:
                nearest = d
    return nearest


@intrinsic
def _float_bits(typingctx, x):
    """The bits of a float64 as an int64 (a bitcast)."""
    sig = nbtypes.int64(nbtypes.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


#: the sort key of a NaN in :func:`_observe`'s obstacle selection: above every other float's (numpy sorts NaN last)
_NAN_KEY = 0x7FF8000000000000
#: a key above every float's, for an obstacle already selected
_TAKEN = 0x7FFFFFFFFFFFFFFF
#: an index type numba indexes without the negative-index wraparound
U = np.uint64


@jit
def _select(key, nm, kk, slot, ikey):
    """The stable order's first ``kk`` of ``key[:nm]`` into ``slot``: each key becomes an int64
    that orders as numpy sorts the float (−0 as +0, every NaN as one key above +inf) in ``ikey``,
    and ``kk`` passes each take the first smallest key (ties in index order) with selects. Out of
    line: it runs only where the cached selection no longer holds."""
    for j in range(nm):
        kj = key[j]
        x = _float_bits(kj + 0.0)  # -0.0 -> +0.0 (they compare equal)
        x = x ^ ((x >> 63) & _TAKEN)  # negative floats: reversed, below the positive ones
        ikey[j] = x if kj == kj else _NAN_KEY
    for r in range(kk):
        best = _TAKEN
        at = 0
        for j in range(nm):
            x = ikey[j]
            if x < best:
                best = x
                at = j
        slot[r] = at
        ikey[at] = _TAKEN


@jit_inline
def _observe(b, field, c, out, nearest, expert, rows, cache, lanes):
    """The follower observations of the lanes ``lanes`` (or of ``rows[lanes]`` where ``rows`` is
    not None) into ``out[..., :dim]``; where given, each follower's smallest active δ into
    ``nearest`` and ``expert`` into ``out[..., dim:]``.

    The same arithmetic as :func:`_neighbours_block` and :func:`_obstacles_block` (so the bits of
    observation.observe_followers_numpy), arranged for speed: the arrays are taken out of their
    tuples once; what a lane's followers share is computed once per lane (its obstacles as
    contiguous rows with a², b², r / s and h / s, the target's offset, the distances between
    followers: |a − b| is |b − a| bit for bit); δ to all obstacles is one branch-free loop (it
    vectorises); every index is unsigned (``U``: numba then emits no negative-index wraparound,
    which cost a compare and a select per access); with N = 3 and finite distances the two
    neighbours are ordered by one compare; and the K nearest are selected, not sorted
    (:func:`_select`).

    ``cache`` ``(B, N, ≥ K)`` int64, or None: each follower's K nearest obstacles (in order) where
    they were last selected, read and written. Between steps they rarely change, so the kernel
    first tests whether the cached K are still the stable order's first K, with (key, index)
    compared lexicographically: each below the next, and exactly K − 1 keys of all M below the
    last. The floats are compared as they are: −0 equals +0 as in the sort, and a NaN key (sorted
    last) is below none and compares below nothing, so a cached NaN fails the test. That holds
    only for the stable order's first K, so the selection is the same whatever the cache holds
    (indices out of [0, M) fail the test); :func:`_select` runs where it fails."""
    b = Bodies(*b)
    pos, vel, lpos, lvel, tpos = b.pos, b.vel, b.leader_pos, b.leader_vel, b.target_pos
    radius, height = b.obstacle_radius, b.obstacle_height
    center, ax, bx, active, _ = field
    s, vm, kobs = c  # an Observe
    vs = 2 * vm
    nn = pos.shape[1]
    dim = 12 + 6 * (nn - 1) + 7 * kobs
    off = 12 + 6 * (nn - 1)
    width = out.shape[2]
    flat = out.reshape(-1)
    nm = center.shape[1]
    mm = max(nm, 1)
    cx, cy, cz = np.empty(mm), np.empty(mm), np.empty(mm)
    a2, b2, rs, hs = np.empty(mm), np.empty(mm), np.empty(mm), np.empty(mm)
    on = np.empty(mm, dtype=np.bool_)
    dl = np.empty(mm)
    key = np.empty(max(nm, nn))
    idx = np.empty(max(nm, nn), dtype=np.int64)
    ikey = np.empty(mm, dtype=np.int64)
    slot = np.empty(kobs + 1, dtype=np.int64)
    dist = np.empty((nn, nn))
    rel = np.empty((nn, nn, 6))  # the followers' offsets (Δp / s, Δv / vs), row n seen from n
    kk = min(kobs, nm)
    lo, count = span(lanes)
    for lane in range(count):
        bi = U(lo + lane if rows is None else rows[lo + lane])
        for j in range(nm):
            cx[j] = center[bi, j, 0]
            cy[j] = center[bi, j, 1]
            cz[j] = center[bi, j, 2]
            a2[j] = ax[bi, j] * ax[bi, j]
            b2[j] = bx[bi, j] * bx[bi, j]
            on[j] = active[bi, j]
            rs[j] = radius[bi, j] / s
            hs[j] = height[bi, j] / s
        t0 = (tpos[bi, 0] - lpos[bi, 0]) / s
        t1 = (tpos[bi, 1] - lpos[bi, 1]) / s
        t2 = (tpos[bi, 2] - lpos[bi, 2]) / s
        finite = True
        for n in range(nn):
            dist[n, n] = np.inf  # itself: sorted last, dropped
            for k in range(n + 1, nn):
                dx = pos[bi, k, 0] - pos[bi, n, 0]
                dy = pos[bi, k, 1] - pos[bi, n, 1]
                dz = pos[bi, k, 2] - pos[bi, n, 2]
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                dist[n, k] = d
                dist[k, n] = d
                finite &= d < np.inf
                for q in range(3):
                    x = (pos[bi, k, q] - pos[bi, n, q]) / s
                    rel[n, k, q] = x
                    # (b − a) / s is −((a − b) / s) bit for bit, but where a − b is ±0 or NaN
                    rel[k, n, q] = -x if x != 0.0 and x == x else (pos[bi, n, q] - pos[bi, k, q]) / s
                    w = (vel[bi, k, q] - vel[bi, n, q]) / vs
                    rel[n, k, 3 + q] = w
                    rel[k, n, 3 + q] = -w if w != 0.0 and w == w else (vel[bi, n, q] - vel[bi, k, q]) / vs
        for n in range(nn):
            row = (bi * nn + n) * width  # out[bi, n, 0] in ``flat``
            px, py, pz = pos[bi, n, 0], pos[bi, n, 1], pos[bi, n, 2]
            for k in range(3):
                flat[U(row + k)] = vel[bi, n, k] / vm
                flat[U(row + 3 + k)] = (pos[bi, n, k] - lpos[bi, k]) / s
                flat[U(row + 6 + k)] = (vel[bi, n, k] - lvel[bi, k]) / vs
            flat[U(row + 9)] = t0
            flat[U(row + 10)] = t1
            flat[U(row + 11)] = t2
            if nn == 3 and finite:  # itself last; the other two by distance, ties in index order
                k1 = 1 if n == 0 else 0
                k2 = 1 if n == 2 else 2
                if dist[n, k2] < dist[n, k1]:
                    k1, k2 = k2, k1
                for q in range(6):
                    flat[U(row + 12 + q)] = rel[n, k1, q]
                for q in range(6):
                    flat[U(row + 18 + q)] = rel[n, k2, q]
            else:
                for k in range(nn):
                    key[k] = dist[n, k]
                _stable_argsort(key, idx, nn)
                o = row + 12
                for r in range(nn - 1):
                    k = idx[r]
                    if k == n:  # itself before a neighbour: only where a distance is NaN
                        for q in range(3):
                            flat[U(o + q)] = (pos[bi, n, q] - pos[bi, n, q]) / s
                            flat[U(o + 3 + q)] = (vel[bi, n, q] - vel[bi, n, q]) / vs
                    else:
                        for q in range(6):
                            flat[U(o + q)] = rel[n, k, q]
                    o += 6
            for j in range(nm):  # laws.clearance's δ, nmax(ρ − 1, floor)
                ex = px - cx[j]
                ey = py - cy[j]
                ez = pz - cz[j]
                d = math.sqrt((ex * ex + ey * ey) / a2[j] + ez * ez / b2[j]) - 1.0
                dl[j] = d if (d != d or d >= CLEARANCE_FLOOR) else CLEARANCE_FLOOR
            near = np.inf
            for j in range(nm):
                kj = dl[j] if on[j] else np.inf
                key[j] = kj
                near = kj if (kj < near or kj != kj) else near  # (a NaN propagates, as np.min)
            if kobs > 0:
                ok = cache is not None and kk > 0  # the cached selection, where it still holds
                if ok:
                    for r in range(kk):
                        j = cache[bi, n, r]
                        if j < 0 or j >= nm:
                            ok = False
                        slot[r] = j
                if ok:
                    for r in range(kk - 1):
                        u = U(slot[r])
                        w = U(slot[r + 1])
                        ku = key[u]
                        kw = key[w]
                        ok &= (ku < kw) | ((ku == kw) & (u < w))
                if ok:
                    u = slot[kk - 1]
                    xu = key[U(u)]
                    below = 0
                    for j in range(nm):
                        x = key[j]
                        below += 1 if ((x < xu) | ((x == xu) & (j < u))) else 0
                    ok = below == kk - 1
                if not ok:
                    _select(key, nm, kk, slot, ikey)
                    if cache is not None:
                        for r in range(kk):
                            cache[bi, n, r] = slot[r]
                o = row + off
                for r in range(kobs):
                    if r < kk and on[U(slot[r])]:
                        j = U(slot[r])
                        flat[U(o)] = (cx[j] - px) / s
                        flat[U(o + 1)] = (cy[j] - py) / s
                        flat[U(o + 2)] = (cz[j] - pz) / s
                        flat[U(o + 3)] = rs[j]
                        flat[U(o + 4)] = hs[j]
                        flat[U(o + 5)] = dl[j]
                        flat[U(o + 6)] = 1.0
                    else:
                        for q in range(7):
                            flat[U(o + q)] = 0.0
                    o += 7
            if nearest is not None:
                nearest[bi, n] = near
            if expert is not None:
                for k in range(3):
                    flat[U(row + dim + k)] = expert[bi, n, k]


@jit
def observe_followers(b, field, c, out, lanes):
    """observation.observe_followers_numpy of the state arrays ``b`` (a Bodies) and envelopes
    ``field`` (an ObstacleField) with ``c`` (an Observe), on the lanes ``lanes``, into ``out``
    ``(B, N, dim)`` float32."""
    _observe(b, field, c, out, None, None, None, None, lanes)


@jit
def observe_followers_rows(b, field, c, out, rows, cache, lanes):
    """:func:`observe_followers` on the lanes ``rows[lo:lo + count]`` for ``lanes`` = (lo, count),
    with the selection ``cache`` ``(B, N, ≥ K)`` int64 of :func:`_observe`."""
    _observe(b, field, c, out, None, None, rows, cache, lanes)


@jit
def observe_residual(b, field, c, expert, out, nearest, rows, cache, lanes):
    """:func:`observe_followers` into ``out[..., :dim]`` ``(B, N, dim + 3)`` float32, the expert's
    action ``expert`` ``(B, N, 3)`` into ``out[..., dim:]`` (the residual observation,
    :func:`vapf_env.residual.residual_observation`), and each follower's smallest active δ into
    ``nearest`` ``(B, N)`` (inf where none is active, NaN where a clearance is: what
    :func:`vapf_env.residual.fade_weights` takes the minimum of), on the lanes
    ``rows[lo:lo + count]`` for ``lanes`` = (lo, count), with the selection ``cache``
    ``(B, N, ≥ K)`` int64 of :func:`_observe`."""
    _observe(b, field, c, out, nearest, expert, rows, cache, lanes)


@jit
def observe_leader(b, field, c, out):
    """observation.observe_leader_numpy of ``b``, ``field`` and ``c`` as :func:`observe_followers`,
    into ``out`` ``(B, 1, dim)`` float32."""
    b = Bodies(*b)
    pos, vel, lpos, lvel, tpos, tvel = b.pos, b.vel, b.leader_pos, b.leader_vel, b.target_pos, b.target_vel
    s, vm, kobs = c  # an Observe
    nn = pos.shape[1]
    nm = field[0].shape[1]
    work = _work(nn, nm)
    key, dl, idx = work
    lane_rows = _lane_work(nm)
    cyl = (b.obstacle_radius, b.obstacle_height)
    vs = 2 * vm
    for bi in range(pos.shape[0]):
        _load_lane(field, cyl, bi, lane_rows)
        me = (lpos[bi, 0], lpos[bi, 1], lpos[bi, 2], lvel[bi, 0], lvel[bi, 1], lvel[bi, 2])
        for k in range(3):
            out[bi, 0, k] = lvel[bi, k] / vm
            out[bi, 0, 3 + k] = (tpos[bi, k] - lpos[bi, k]) / s
            out[bi, 0, 6 + k] = tvel[bi, k] / vm
        _neighbours_block(me, pos, vel, bi, -1, (s, vs), (out, bi, 0, 9), work)
        if kobs > 0:
            _obstacles_block(me[0], me[1], me[2], lane_rows, nm, s, kobs, out, bi, 0, 9 + 6 * nn, key, dl, idx)


# ----------------------------------------------------------------------------- parallel forms
@pjit
def observe_followers_par(b, field, c, out, nt):
    """:func:`observe_followers` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        observe_followers(b, field, c, out, chunk(i, nt, out.shape[0]))


PARALLEL[observe_followers] = observe_followers_par


@pjit
def observe_residual_par(b, field, c, expert, out, nearest, rows, cache, nt):
    """:func:`observe_residual` on ``nt`` chunks of ``rows`` at once."""
    for i in prange(nt):
        observe_residual(b, field, c, expert, out, nearest, rows, cache, chunk(i, nt, rows.shape[0]))


PARALLEL[observe_residual] = observe_residual_par


@pjit
def observe_followers_rows_par(b, field, c, out, rows, cache, nt):
    """:func:`observe_followers_rows` on ``nt`` chunks of ``rows`` at once."""
    for i in prange(nt):
        observe_followers_rows(b, field, c, out, rows, cache, chunk(i, nt, rows.shape[0]))


PARALLEL[observe_followers_rows] = observe_followers_rows_par
