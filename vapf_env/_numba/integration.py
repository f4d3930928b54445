"""Semi-implicit Euler with norm limits (:func:`vapf_env.dynamics.integrate`) as numba kernels."""

from __future__ import annotations

import math

from numba import literal_unroll

from . import EPS, jit, jit_inline, nmax, span


@jit
def _clip_lim2(limit):
    """A bound below which a squared norm is certainly not over ``limit`` after the root:
    fl(√s) <= limit wherever s < limit²·(1 − 1e-12) (sqrt is correctly rounded and monotone);
    −1 (no shortcut) for a limit that is not positive (or NaN)."""
    if limit > 0:
        return limit * limit * (1.0 - 1e-12)
    return -1.0


@jit
def _clip3(x, y, z, limit, lim2):
    """(x, y, z) norm-clipped to ``limit`` (laws.clip_norm). Where the squared norm is below its
    :func:`_clip_lim2` bound ``lim2`` the root is skipped: the scale is then 1.0 exactly, as the test
    n > limit would have given (a NaN fails the bound and takes the test)."""
    s = x * x + y * y + z * z
    if s < lim2:
        return x, y, z
    n = math.sqrt(s)
    scale = 1.0
    if n > limit:
        scale = limit / nmax(n, EPS)
    return x * scale, y * scale, z * scale


@jit
def _steps(lim):
    """(h, a_max, v_max, substeps, a_lim2, v_lim2) of the Limits ``lim``: what :func:`_integrate_one` takes."""
    dt, a_max, v_max, substeps = lim  # a Limits
    return dt / substeps, a_max, v_max, substeps, _clip_lim2(a_max), _clip_lim2(v_max)


@jit_inline
def _integrate_one(p, v, m, c):
    """dynamics.integrate of one drone: position ``p``, velocity ``v`` and commanded μ ``m`` (3-tuples)
    under ``c`` = :func:`_steps`; returns (p, v, μ applied), 3-tuples. Inlined: as a call (LLVM kept
    it out of line) it cost :func:`integrate_rows` 2.2x at B = 4096."""
    h, a_max, v_max, substeps, a_lim2, v_lim2 = c
    mx, my, mz = _clip3(m[0], m[1], m[2], a_max, a_lim2)
    px, py, pz = p
    vx, vy, vz = v
    for _ in range(substeps):
        vx, vy, vz = _clip3(vx + mx * h, vy + my * h, vz + mz * h, v_max, v_lim2)
        px = px + vx * h
        py = py + vy * h
        pz = pz + vz * h
    return (px, py, pz), (vx, vy, vz), (mx, my, mz)


@jit
def integrate(p, v, mu, lim, out, lanes):
    """dynamics.integrate on the rows ``lanes`` of ``(K, 3)`` arrays ``p``, ``v``, ``mu`` under the
    Limits ``lim``, into ``out`` = (p, v, μ applied) ``(K, 3)`` each."""
    po, vo, muo = out
    c = _steps(lim)
    lo, count = span(lanes)
    for lane in range(count):
        k = lo + lane
        (px, py, pz), (vx, vy, vz), (mx, my, mz) = _integrate_one(
            (p[k, 0], p[k, 1], p[k, 2]), (v[k, 0], v[k, 1], v[k, 2]), (mu[k, 0], mu[k, 1], mu[k, 2]), c)
        po[k, 0] = px
        po[k, 1] = py
        po[k, 2] = pz
        vo[k, 0] = vx
        vo[k, 1] = vy
        vo[k, 2] = vz
        muo[k, 0] = mx
        muo[k, 1] = my
        muo[k, 2] = mz


@jit
def integrate_rows(p, v, mu, lim, out, lanes):
    """:func:`integrate` on the lanes ``lanes`` of ``(B, A, 3)`` arrays of any layout (indexed in
    place: a per-lane view costs more than the lane's arithmetic)."""
    po, vo, muo = out
    c = _steps(lim)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for k in range(p.shape[1]):
            (px, py, pz), (vx, vy, vz), (mx, my, mz) = _integrate_one(
                (p[bi, k, 0], p[bi, k, 1], p[bi, k, 2]), (v[bi, k, 0], v[bi, k, 1], v[bi, k, 2]),
                (mu[bi, k, 0], mu[bi, k, 1], mu[bi, k, 2]), c)
            po[bi, k, 0] = px
            po[bi, k, 1] = py
            po[bi, k, 2] = pz
            vo[bi, k, 0] = vx
            vo[bi, k, 1] = vy
            vo[bi, k, 2] = vz
            muo[bi, k, 0] = mx
            muo[bi, k, 1] = my
            muo[bi, k, 2] = mz


@jit
def scaled_actions(rows, a_max, limit, out):
    """μ = a · a_max of one lane's actions ``rows`` (a tuple of N one-dimensional float arrays, one
    per follower, of any float dtypes) into ``out`` ``(1, N, 3)`` float64 (the same float64
    product as numpy's); False (``out`` partly written) where a row's length is not 3, an entry is
    not finite or beyond ±``limit``, or N differs. (A tuple: stacking the rows with ``np.array``
    first cost more than the whole check, measured in the B = 1 step.)"""
    ok = len(rows) == out.shape[1] and out.shape[2] == 3
    i = 0
    for x in literal_unroll(rows):
        if ok and x.shape[0] != 3:
            ok = False
        if ok:
            for c in range(3):
                v = float(x[c])
                if not abs(v) <= limit:  # (NaN fails it)
                    ok = False
                out[0, i, c] = v * a_max
        i += 1
    return ok
