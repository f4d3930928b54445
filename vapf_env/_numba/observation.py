"""The observations (:func:`vapf_env.observation.observe_followers_numpy`, ``observe_leader_numpy``)
as numba kernels."""

from __future__ import annotations

import math

import numpy as np

from . import PARALLEL, jit, pjit, prange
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
def _neighbours_block(px, py, pz, vx, vy, vz, q, w, bi, self_idx, s, vs, out, row0, row1, off, key, idx):
    """observation._sorted_neighbours for one agent, written at out[row0, row1, off:]."""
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
def _obstacles_block(px, py, pz, center, radius, height, ax, bx, active, bi, s, kobs, out, row0, row1, off,
                     key, dl, idx):
    """observation._nearest_obstacles for one agent, written at out[row0, row1, off:off + 7K]."""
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
def observe_followers(pos, vel, lpos, lvel, tpos, center, radius, height, ax, bx, active, s, vm, kobs, out):
    """observation.observe_followers into ``out`` ``(B, N, dim)`` float32."""
    nb = pos.shape[0]
    nn = pos.shape[1]
    nm = center.shape[1]
    key = np.empty(max(nn, nm))
    dl = np.empty(max(nm, 1))
    idx = np.empty(max(nn, nm), dtype=np.int64)
    vs = 2 * vm
    for bi in range(nb):
        for n in range(nn):
            px = pos[bi, n, 0]
            py = pos[bi, n, 1]
            pz = pos[bi, n, 2]
            vx = vel[bi, n, 0]
            vy = vel[bi, n, 1]
            vz = vel[bi, n, 2]
            for c in range(3):
                out[bi, n, c] = vel[bi, n, c] / vm
                out[bi, n, 3 + c] = (pos[bi, n, c] - lpos[bi, c]) / s
                out[bi, n, 6 + c] = (vel[bi, n, c] - lvel[bi, c]) / vs
                out[bi, n, 9 + c] = (tpos[bi, c] - lpos[bi, c]) / s
            _neighbours_block(px, py, pz, vx, vy, vz, pos, vel, bi, n, s, vs, out, bi, n, 12, key, idx)
            if kobs > 0:
                _obstacles_block(px, py, pz, center, radius, height, ax, bx, active, bi, s, kobs, out, bi, n,
                                 12 + 6 * (nn - 1), key, dl, idx)


@jit
def observe_leader(pos, vel, lpos, lvel, tpos, tvel, center, radius, height, ax, bx, active, s, vm, kobs, out):
    """observation.observe_leader into ``out`` ``(B, 1, dim)`` float32."""
    nb = pos.shape[0]
    nn = pos.shape[1]
    nm = center.shape[1]
    key = np.empty(max(nn, nm))
    dl = np.empty(max(nm, 1))
    idx = np.empty(max(nn, nm), dtype=np.int64)
    vs = 2 * vm
    for bi in range(nb):
        px = lpos[bi, 0]
        py = lpos[bi, 1]
        pz = lpos[bi, 2]
        for c in range(3):
            out[bi, 0, c] = lvel[bi, c] / vm
            out[bi, 0, 3 + c] = (tpos[bi, c] - lpos[bi, c]) / s
            out[bi, 0, 6 + c] = tvel[bi, c] / vm
        _neighbours_block(px, py, pz, lvel[bi, 0], lvel[bi, 1], lvel[bi, 2], pos, vel, bi, -1, s, vs, out, bi, 0, 9,
                          key, idx)
        if kobs > 0:
            _obstacles_block(px, py, pz, center, radius, height, ax, bx, active, bi, s, kobs, out, bi, 0,
                             9 + 6 * nn, key, dl, idx)


# ----------------------------------------------------------------------------- parallel forms
@pjit
def observe_followers_par(pos, vel, lpos, lvel, tpos, center, radius, height, ax, bx, active, s, vm, kobs, out, nt):
    """:func:`observe_followers` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pos.shape[0]
    for c in prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        observe_followers(pos[lo:hi], vel[lo:hi], lpos[lo:hi], lvel[lo:hi], tpos[lo:hi], center[lo:hi],
                          radius[lo:hi], height[lo:hi], ax[lo:hi], bx[lo:hi], active[lo:hi], s, vm, kobs,
                          out[lo:hi])


PARALLEL[observe_followers] = observe_followers_par
