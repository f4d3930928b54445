"""Semi-implicit Euler with norm limits (:func:`vapf_env.dynamics.integrate`) as numba kernels."""

from __future__ import annotations

import math

from . import EPS, jit, nmax


@jit
def _clip_lim2(limit):
    """A bound below which a squared norm is certainly not over ``limit`` after the root:
    fl(√s) <= limit wherever s < limit²·(1 − 1e-12) (sqrt is correctly rounded and monotone);
    −1 (no shortcut) for a limit that is not positive (or NaN)."""
    if limit > 0:
        return limit * limit * (1.0 - 1e-12)
    return -1.0


@jit
def _integrate_one(px, py, pz, vx, vy, vz, mx, my, mz, h, a_max, v_max, substeps, a_lim2, v_lim2):
    """dynamics.integrate of one drone: (p, v, μ applied) as nine scalars. Where a squared norm
    is below its ``_clip_lim2`` bound the root is skipped: the scale is then 1.0 exactly, as the
    test n > limit would have given (a NaN fails the bound and takes the test)."""
    s = mx * mx + my * my + mz * mz
    if not s < a_lim2:
        n = math.sqrt(s)
        scale = 1.0
        if n > a_max:
            scale = a_max / nmax(n, EPS)
        mx = mx * scale
        my = my * scale
        mz = mz * scale
    for _ in range(substeps):
        vx = vx + mx * h
        vy = vy + my * h
        vz = vz + mz * h
        s = vx * vx + vy * vy + vz * vz
        if not s < v_lim2:
            n = math.sqrt(s)
            scale = 1.0
            if n > v_max:
                scale = v_max / nmax(n, EPS)
            vx = vx * scale
            vy = vy * scale
            vz = vz * scale
        px = px + vx * h
        py = py + vy * h
        pz = pz + vz * h
    return px, py, pz, vx, vy, vz, mx, my, mz


@jit
def integrate(p, v, mu, dt, a_max, v_max, substeps, po, vo, muo):
    """dynamics.integrate on ``(K, 3)`` rows into po, vo, muo."""
    h = dt / substeps
    a_lim2 = _clip_lim2(a_max)
    v_lim2 = _clip_lim2(v_max)
    for k in range(p.shape[0]):
        r = _integrate_one(p[k, 0], p[k, 1], p[k, 2], v[k, 0], v[k, 1], v[k, 2], mu[k, 0], mu[k, 1], mu[k, 2],
                           h, a_max, v_max, substeps, a_lim2, v_lim2)
        po[k, 0] = r[0]
        po[k, 1] = r[1]
        po[k, 2] = r[2]
        vo[k, 0] = r[3]
        vo[k, 1] = r[4]
        vo[k, 2] = r[5]
        muo[k, 0] = r[6]
        muo[k, 1] = r[7]
        muo[k, 2] = r[8]


@jit
def _integrate_rows(p, v, mu, dt, a_max, v_max, substeps, po, vo, muo):
    """integrate on ``(B, A, 3)`` arrays of any layout (indexed in place: a per-lane view costs more
    than the lane's arithmetic)."""
    h = dt / substeps
    a_lim2 = _clip_lim2(a_max)
    v_lim2 = _clip_lim2(v_max)
    for bi in range(p.shape[0]):
        for k in range(p.shape[1]):
            r = _integrate_one(p[bi, k, 0], p[bi, k, 1], p[bi, k, 2], v[bi, k, 0], v[bi, k, 1], v[bi, k, 2],
                               mu[bi, k, 0], mu[bi, k, 1], mu[bi, k, 2], h, a_max, v_max, substeps, a_lim2, v_lim2)
            po[bi, k, 0] = r[0]
            po[bi, k, 1] = r[1]
            po[bi, k, 2] = r[2]
            vo[bi, k, 0] = r[3]
            vo[bi, k, 1] = r[4]
            vo[bi, k, 2] = r[5]
            muo[bi, k, 0] = r[6]
            muo[bi, k, 1] = r[7]
            muo[bi, k, 2] = r[8]
