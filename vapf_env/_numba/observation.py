"""The observations (:func:`vapf_env.observation.observe_followers_numpy`, ``observe_leader_numpy``)
as numba kernels."""

from __future__ import annotations

import math

import numpy as np

from . import PARALLEL, chunk, jit, pjit, prange, span
from .arrays import Bodies
from .laws import _delta


@jit
def _sort_less(x, y):
    """numpy's sort order: NaN after everything (inf included)."""
    return x < y or (y != y and x == x)


@jit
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
def _neighbours_block(me, q, w, bi, self_idx, scale, dest, work):
    """observation._sorted_neighbours for one agent ``me`` = (px, py, pz, vx, vy, vz) of lane ``bi``
    among the points ``q``, ``w`` ``(B, Q, 3)`` (without ``q[bi, self_idx]`` where self_idx >= 0),
    scaled by ``scale`` = (s, vs), written at ``dest`` = (out, row0, row1, off): out[row0, row1, off:]."""
    px, py, pz, vx, vy, vz = me
    s, vs = scale
    out, row0, row1, off = dest
    key, _, idx = work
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


@jit
def _obstacles_block(me, field, cyl, bi, s, kobs, dest, work):
    """observation._nearest_obstacles for one agent at ``me`` = (px, py, pz) of lane ``bi``: the
    ``kobs`` nearest envelopes of ``field`` (an ObstacleField) of the cylinders ``cyl`` = (radius,
    height) ``(B, M)``, scaled by ``s``, written at ``dest`` = (out, row0, row1, off)."""
    px, py, pz = me
    center, ax, bx, active, _ = field  # an ObstacleField
    radius, height = cyl
    out, row0, row1, off = dest
    key, dl, idx = work
    nm = center.shape[1]
    for j in range(nm):
        d = _delta(px, py, pz, center[bi, j, 0], center[bi, j, 1], center[bi, j, 2], ax[bi, j], bx[bi, j])
        dl[j] = d
        key[j] = d if active[bi, j] else np.inf
    _stable_argsort(key, idx, nm)
    kk = min(kobs, nm)
    o = off
    for r in range(kobs):
        if r < kk and active[bi, idx[r]]:
            j = idx[r]
            out[row0, row1, o] = (center[bi, j, 0] - px) / s
            out[row0, row1, o + 1] = (center[bi, j, 1] - py) / s
            out[row0, row1, o + 2] = (center[bi, j, 2] - pz) / s
            out[row0, row1, o + 3] = radius[bi, j] / s
            out[row0, row1, o + 4] = height[bi, j] / s
            out[row0, row1, o + 5] = dl[j]
            out[row0, row1, o + 6] = 1.0
        else:
            for c in range(7):
                out[row0, row1, o + c] = 0.0
        o += 7


@jit
def observe_followers(b, field, c, out, lanes):
    """observation.observe_followers_numpy of the state arrays ``b`` (a Bodies) and envelopes
    ``field`` (an ObstacleField) with ``c`` (an Observe), on the lanes ``lanes``, into ``out``
    ``(B, N, dim)`` float32."""
    b = Bodies(*b)
    pos, vel, lpos, lvel, tpos = b.pos, b.vel, b.leader_pos, b.leader_vel, b.target_pos
    s, vm, kobs = c  # an Observe
    nn = pos.shape[1]
    work = _work(nn, field[0].shape[1])
    cyl = (b.obstacle_radius, b.obstacle_height)
    vs = 2 * vm
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for n in range(nn):
            me = (pos[bi, n, 0], pos[bi, n, 1], pos[bi, n, 2], vel[bi, n, 0], vel[bi, n, 1], vel[bi, n, 2])
            for k in range(3):
                out[bi, n, k] = vel[bi, n, k] / vm
                out[bi, n, 3 + k] = (pos[bi, n, k] - lpos[bi, k]) / s
                out[bi, n, 6 + k] = (vel[bi, n, k] - lvel[bi, k]) / vs
                out[bi, n, 9 + k] = (tpos[bi, k] - lpos[bi, k]) / s
            _neighbours_block(me, pos, vel, bi, n, (s, vs), (out, bi, n, 12), work)
            if kobs > 0:
                _obstacles_block(me[:3], field, cyl, bi, s, kobs, (out, bi, n, 12 + 6 * (nn - 1)), work)


@jit
def observe_leader(b, field, c, out):
    """observation.observe_leader_numpy of ``b``, ``field`` and ``c`` as :func:`observe_followers`,
    into ``out`` ``(B, 1, dim)`` float32."""
    b = Bodies(*b)
    pos, vel, lpos, lvel, tpos, tvel = b.pos, b.vel, b.leader_pos, b.leader_vel, b.target_pos, b.target_vel
    s, vm, kobs = c  # an Observe
    nn = pos.shape[1]
    work = _work(nn, field[0].shape[1])
    cyl = (b.obstacle_radius, b.obstacle_height)
    vs = 2 * vm
    for bi in range(pos.shape[0]):
        me = (lpos[bi, 0], lpos[bi, 1], lpos[bi, 2], lvel[bi, 0], lvel[bi, 1], lvel[bi, 2])
        for k in range(3):
            out[bi, 0, k] = lvel[bi, k] / vm
            out[bi, 0, 3 + k] = (tpos[bi, k] - lpos[bi, k]) / s
            out[bi, 0, 6 + k] = tvel[bi, k] / vm
        _neighbours_block(me, pos, vel, bi, -1, (s, vs), (out, bi, 0, 9), work)
        if kobs > 0:
            _obstacles_block(me[:3], field, cyl, bi, s, kobs, (out, bi, 0, 9 + 6 * nn), work)


# ----------------------------------------------------------------------------- parallel forms
@pjit
def observe_followers_par(b, field, c, out, nt):
    """:func:`observe_followers` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        observe_followers(b, field, c, out, chunk(i, nt, out.shape[0]))


PARALLEL[observe_followers] = observe_followers_par
