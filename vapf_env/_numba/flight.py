"""Flight angles and the aircraft mapping (:func:`vapf_env.dynamics.flight_and_aircraft`) as a
numba kernel, with Cephes' atan in vectorisable block passes."""

from __future__ import annotations

import math

import numpy as np

from . import jit, span

_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)


_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)


_T3P8 = 2.41421356237309504880  # tan(3π/8)


_MOREBITS = 6.123233995736765886130e-17  # π/2 − fl(π/2)


FLIGHT_BLOCK = 256


@jit
def _atan(x):
    """atan(x) (Cephes' algorithm) with selects instead of branches, so that a loop of it
    vectorises: within ~1 ulp of math.atan; ±0, ±inf and NaN as math.atan."""
    p0, p1, p2, p3, p4 = _ATAN_P
    q0, q1, q2, q3, q4 = _ATAN_Q
    ax = abs(x)
    big = ax > _T3P8
    mid = ax > 0.66
    xr = -1.0 / ax if big else ((ax - 1.0) / (ax + 1.0) if mid else ax)
    y0 = math.pi / 2 if big else (math.pi / 4 if mid else 0.0)
    mb = _MOREBITS if big else (0.5 * _MOREBITS if mid else 0.0)
    z = xr * xr
    p = (((p0 * z + p1) * z + p2) * z + p3) * z + p4
    q = ((((z + q0) * z + q1) * z + q2) * z + q3) * z + q4
    t = xr * (z * p / q) + xr
    return math.copysign(y0 + (t + mb), x)


@jit
def _atan2_direct(y, x):
    """atan2(y, x) as :func:`_atan` (y / x) with atan2's quadrant: valid where :func:`_atan2_ok`."""
    a = _atan(y / x)
    return a + math.copysign(math.pi, y) if x < 0.0 else a


@jit
def _atan2_ok(y, x):
    """Whether :func:`_atan2_direct` is atan2 here: both finite and x != 0."""
    return x != 0.0 and abs(x) < np.inf and abs(y) < np.inf


@jit
def _atan2(y, x):
    """atan2(y, x) through atan(y / x) where both are finite and x != 0 (within ~2 ulp of
    math.atan2, with its quadrants and signed zeros: ±π takes the sign of y); else math.atan2.
    For the flight angles, which are reported and never fed back into the dynamics. The block
    passes of :func:`flight3` give the same bits."""
    if _atan2_ok(y, x):
        return _atan2_direct(y, x)
    return math.atan2(y, x)


@jit
def _atan2_block(w, iy, ix, out, io, m):
    """out[io, :m] = _atan2(w[iy, :m], w[ix, :m]): a vectorised pass of :func:`_atan2_direct`, then
    math.atan2 on the rare rows where it does not apply."""
    y = w[iy]
    x = w[ix]
    res = out[io]
    fine = True
    for r in range(m):
        res[r] = _atan2_direct(y[r], x[r])
        fine = fine & _atan2_ok(y[r], x[r])
    if not fine:
        for r in range(m):
            if not _atan2_ok(y[r], x[r]):
                res[r] = math.atan2(y[r], x[r])


@jit
def flight3(vel, mu, c, out, lanes):
    """dynamics.flight_angles + aircraft_mapping on the lanes ``lanes`` of ``(B, N, 3)`` velocities
    and μ, with ``c`` = (mass, gravity, drag_coeff), into ``out``: six ``(B, N)`` arrays (alpha, beta,
    speed, bank, lift, thrust) of each drone.

    cos/sin of α = atan2(v_z, |v_h|) and β = atan2(v_y, v_x) are taken as ratios (no trig; equal
    to rounding); α = β = 0 below 1e-6 m/s, and β = 0 where the velocity is vertical. The three
    atan2 run as passes over blocks of FLIGHT_BLOCK rows (:func:`_atan2_block`), which vectorise."""
    mass, gravity, drag_coeff = c
    alpha, beta, speed, bank, lift, thrust = out
    nn = vel.shape[1]
    block = max(1, FLIGHT_BLOCK // max(nn, 1))  # lanes per block
    rows = block * max(nn, 1)
    w = np.empty((6, rows))
    o = np.empty((3, rows))
    q = np.empty((9, rows))  # the block's v and μ as rows (gathered first: the pass over them vectorises), speed, lift, thrust
    lo, count = span(lanes)
    for b0 in range(0, count, block):
        b1 = min(b0 + block, count)
        r = 0
        for lane in range(b0, b1):
            bi = lo + lane
            for n in range(nn):
                q[0, r] = vel[bi, n, 0]
                q[1, r] = vel[bi, n, 1]
                q[2, r] = vel[bi, n, 2]
                q[3, r] = mu[bi, n, 0]
                q[4, r] = mu[bi, n, 1]
                q[5, r] = mu[bi, n, 2]
                r += 1
        m = r
        for r in range(m):
            vx = q[0, r]
            vy = q[1, r]
            vz = q[2, r]
            mx = q[3, r]
            my = q[4, r]
            mz = q[5, r]
            s = math.sqrt(vx * vx + vy * vy + vz * vz)
            horiz = math.sqrt(vx * vx + vy * vy)
            slow = s < 1e-6
            level = horiz > 0.0
            ca = 1.0 if slow else horiz / s
            sa = 0.0 if slow else vz / s
            cb = vx / horiz if (level and not slow) else 1.0
            sb = vy / horiz if (level and not slow) else 0.0
            along_h = mx * cb + my * sb
            lateral = my * cb - mx * sb
            normal = (mz + gravity) * ca - along_h * sa
            # atan2(0, 1) = 0: the angles of a drone below 1e-6 m/s
            w[0, r] = 0.0 if slow else vz
            w[1, r] = 1.0 if slow else horiz
            w[2, r] = 0.0 if slow else vy
            w[3, r] = 1.0 if slow else vx
            w[4, r] = lateral
            w[5, r] = normal
            q[6, r] = s
            q[7, r] = mass * math.sqrt(lateral * lateral + normal * normal)
            q[8, r] = mass * ((mz + gravity) * sa + along_h * ca) + drag_coeff * (s * s)
        _atan2_block(w, 0, 1, o, 0, m)
        _atan2_block(w, 2, 3, o, 1, m)
        _atan2_block(w, 4, 5, o, 2, m)
        r = 0
        for lane in range(b0, b1):
            bi = lo + lane
            for n in range(nn):
                speed[bi, n] = q[6, r]
                lift[bi, n] = q[7, r]
                thrust[bi, n] = q[8, r]
                alpha[bi, n] = o[0, r]
                beta[bi, n] = o[1, r]
                bank[bi, n] = o[2, r]
                r += 1
