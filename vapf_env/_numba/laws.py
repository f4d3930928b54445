"""The force laws of :mod:`vapf_env.laws` as numba kernels: the followers' desired force, the
leader law, the envelopes, the clearance, the obstacle avoidance (barrier, approach damping,
vortex tangents, plane/sense choice and latch, floor) and the norm clip."""

from __future__ import annotations

import math

import numpy as np

from ..laws import UNIT_HEADING_RANGE
from . import CLEARANCE_FLOOR, EPS, PARALLEL, chunk, jit, jit_inline, nmax, nmin, pjit, prange, span


UNIT_LO, UNIT_HI = UNIT_HEADING_RANGE  # (laws.travel_direction's unit heading)


@jit
def _heading(vx, vy, vz, fx, fy, min_speed):
    """laws.travel_direction's heading vector (before atan2): the velocity, or F_des where the
    speed is below ``min_speed``."""
    if math.sqrt(vx * vx + vy * vy + vz * vz) < min_speed:
        return fx, fy
    return vx, vy


@jit
def _far_bounds(aa, bb, delta0):
    """(thr, lmax) of one envelope for the outside test of :func:`_surely_outside`: with a² = aa²,
    b² = bb², thr = (1 + δ0)²·(1 + 1e-9)·a²b² and lmax = min(1e300·a²b², 1e307); where a²b² is not
    in [1e-280, 1e280] (or not a number) thr = inf and lmax = −1, so no pair is ever skipped."""
    a2 = aa * aa
    b2 = bb * bb
    ab = a2 * b2
    if not (ab >= 1e-280 and ab <= 1e280):
        return np.inf, -1.0
    thr = (1.0 + delta0) * (1.0 + delta0) * (1.0 + 1e-9) * ab  # NaN (never far) for a NaN δ0
    return thr, nmin(1e300 * ab, 1e307)


@jit
def _surely_outside(dx, dy, dz, a2, b2, thr, lmax, act):
    """True only where the pair is outside the influence region δ < δ0 (or ``act`` is False) and
    ρ = √((dx² + dy²)/a² + dz²/b²) is finite, by L = (dx² + dy²)·b² + dz²·a² without a division:
    L > thr puts ρ² above (1 + δ0)²(1 + 1e-9)(1 − 1e-15), so fl(ρ) − 1 >= δ0 (a ρ² of a few ulps'
    error cannot close that margin); L <= lmax keeps ρ² below ~1e300. False (the exact test runs)
    anywhere else, NaN included."""
    ell = (dx * dx + dy * dy) * b2 + dz * dz * a2
    return (ell > thr or not act) and ell <= lmax


@jit
def _normal(dx, dy, dz, a2, b2):
    """The outward unit normal ∇ρ/|∇ρ| at the offset d from an envelope's centre, its squared
    semi-axes a², b² (laws.clearance; +z at the exact centre, where it is undefined)."""
    gx = dx / a2
    gy = dy / a2
    gz = dz / b2
    gn = math.sqrt(gx * gx + gy * gy + gz * gz)
    if not gn > EPS:
        gn = 1.0
    if gx == 0 and gy == 0 and gz == 0:
        gz = 1.0
    return gx / gn, gy / gn, gz / gn


@jit_inline
def _with_floor(oz, pz, floor, r_drone, floor_length, delta0, k_o, inv_d0):
    """μ_z ``oz`` [m/s²] of a drone at height ``pz`` [m] with the floor's barrier (laws.avoidance)."""
    if floor:
        df = nmax((pz - r_drone) / floor_length, CLEARANCE_FLOOR)
        if df < delta0:
            oz += k_o * (1.0 / df - inv_d0) / (df * df)
    return oz


@jit
def avoidance(p, v, f, lean, field, latch, free, c, mu, latch_out, inside, lanes):
    """laws.avoidance on the lanes ``lanes`` = (lo, hi): writes μ ``(B, A, 3)``, the new latch and
    inside ``(B, A, M)`` (neither where ``inside`` has no columns but M > 0: μ only, for a caller
    that keeps neither). ``p``, ``v``, ``f`` (F_des) ``(B, A, 3)``; ``lean`` ``(B, A, 3)`` is the force
    that picks the sense on entry (laws.avoidance); ``field`` an ObstacleField; ``latch`` ``(B, A, M)``
    int8; ``c`` an :class:`~vapf_env._numba.arrays.Avoid`. Where ``c.vortex`` is False ``latch_out`` is not written.
    ``free`` ``(B, A)`` bool (``(B, 0)``: not known): the agents whose every pair is one
    :func:`_surely_outside` places outside (vapf_env.state.State.region_free), which skip them.

    Outside every influence region an obstacle's term is an exact zero in laws.avoidance
    (barrier, damping and rotational magnitude are all masked to 0 and multiply finite unit
    vectors), so the normal and the tangents are only evaluated inside; a non-finite ρ still
    propagates NaN as the numpy code does.

    Most pairs are far outside: a pair that :func:`_surely_outside` places outside (or at an
    inactive obstacle) with a finite ρ has that exact zero term and is skipped without the
    divisions and the root. Every other pair computes ρ as written. The heading (atan2, cos, sin)
    is evaluated at the first pair that needs the vertical tangent or the plane choice (a pair latched horizontally needs neither), |F_des| at the first
    rotational term.
    """
    center, ax, bx, active, under = field  # an ObstacleField
    delta0, k_o, k_n, vortex, floor, r_drone, floor_length, min_speed, d0sq, keep_vertical, unit_heading = c  # an Avoid
    na = p.shape[1]
    nm = center.shape[1]
    inv_d0 = 1.0 / delta0
    use_kn = k_n > 0
    keep = inside.shape[2] == nm  # the inside masks and the latch are written (else μ only)
    has_free = free.shape[1] == na
    a2s = np.empty(nm)
    b2s = np.empty(nm)
    thrs = np.empty(nm)
    lmaxs = np.empty(nm)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        have_bounds = False  # the pair tests' bounds, at the lane's first agent not known free
        for ai in range(na):
            px = p[bi, ai, 0]
            py = p[bi, ai, 1]
            pz = p[bi, ai, 2]
            vx = v[bi, ai, 0]
            vy = v[bi, ai, 1]
            vz = v[bi, ai, 2]
            fx = f[bi, ai, 0]
            fy = f[bi, ai, 1]
            fz = f[bi, ai, 2]
            lx = lean[bi, ai, 0]
            ly = lean[bi, ai, 1]
            lz = lean[bi, ai, 2]
            ux = 0.0
            uy = 0.0
            nf = 0.0
            hx = 0.0
            hy = 0.0
            poison = False
            have_u = False  # the heading and |F_des| are evaluated at the first pair that needs them
            have_nf = False
            have_h = True
            if vortex:
                # a NaN heading (NaN in hx or hy: atan2 of anything else is a number) makes every
                # tangent NaN in laws.avoidance; with vx, vy, fx, fy all numbers either choice is one
                have_h = False
                if not (vx == vx and vy == vy and fx == fx and fy == fy):
                    hx, hy = _heading(vx, vy, vz, fx, fy, min_speed)
                    have_h = True
                    poison = hx != hx or hy != hy
            accx = 0.0
            accy = 0.0
            accz = 0.0
            if has_free and free[bi, ai] and not poison:  # every pair skipped below: an exact zero term each
                if keep:
                    for j in range(nm):
                        inside[bi, ai, j] = False
                        if vortex:
                            latch_out[bi, ai, j] = 0
                mu[bi, ai, 0] = fx + accx
                mu[bi, ai, 1] = fy + accy
                mu[bi, ai, 2] = _with_floor(fz + accz, pz, floor, r_drone, floor_length, delta0, k_o, inv_d0)
                continue
            if not have_bounds:
                for j in range(nm):
                    aa = ax[bi, j]
                    bb = bx[bi, j]
                    a2s[j] = aa * aa
                    b2s[j] = bb * bb
                    thrs[j], lmaxs[j] = _far_bounds(aa, bb, delta0)
                have_bounds = True
            for j in range(nm):
                dx = px - center[bi, j, 0]
                dy = py - center[bi, j, 1]
                dz = pz - center[bi, j, 2]
                if not poison and _surely_outside(dx, dy, dz, a2s[j], b2s[j], thrs[j], lmaxs[j], active[bi, j]):
                    if keep:
                        inside[bi, ai, j] = False
                        if vortex:
                            latch_out[bi, ai, j] = 0
                    continue
                a2 = a2s[j]
                b2 = b2s[j]
                rho = math.sqrt((dx * dx + dy * dy) / a2 + dz * dz / b2)
                delta = nmax(rho - 1.0, CLEARANCE_FLOOR)
                ins = active[bi, j] and (delta < delta0)
                if keep:
                    inside[bi, ai, j] = ins
                if not ins and not poison and math.isfinite(rho):
                    # exact zero term (see the docstring)
                    if vortex and keep:
                        latch_out[bi, ai, j] = 0
                    continue
                nx, ny, nz = _normal(dx, dy, dz, a2, b2)
                rep = 0.0
                if ins:
                    rep = k_o * (1.0 / delta - inv_d0) / (delta * delta)
                if use_kn:
                    vn = vx * nx + vy * ny + vz * nz
                    damp = 0.0
                    if ins and vn < 0:
                        damp = vn
                    rep = rep - k_n * damp
                cx = rep * nx
                cy = rep * ny
                cz = rep * nz
                if vortex:
                    entry = 0  # the latch entry: the code and its flags (laws.LATCH_CODE, LATCH_ESCAPED)
                    if ins:
                        entry = latch[bi, ai, j]
                    code = entry & 7
                    horiz = False
                    vert = False
                    if code == 0:
                        horiz = ins
                        vert = True
                    elif code == 1 or code == 2:
                        horiz = True
                    else:
                        vert = True
                    thx = 0.0
                    thy = 0.0
                    thz = 0.0
                    tvx = 0.0
                    tvy = 0.0
                    tvz = 0.0
                    if horiz:  # horizontal tangent
                        hn = math.sqrt(dx * dx + dy * dy)
                        if hn <= EPS:
                            thx = 0.0
                            thy = 1.0
                        else:
                            thx = -dy / hn
                            thy = dx / hn
                    if vert:  # vertical tangent
                        if not have_u:  # (the entry choice below comes here first too)
                            if not have_h:
                                hx, hy = _heading(vx, vy, vz, fx, fy, min_speed)
                                have_h = True
                            unit = False
                            if unit_heading:  # laws.travel_direction's unit heading
                                hn2 = math.sqrt(hx * hx + hy * hy)
                                unit = hn2 > UNIT_LO and hn2 < UNIT_HI
                            if unit:
                                ux = hx / hn2
                                uy = hy / hn2
                            else:
                                phi = math.atan2(hy, hx)
                                ux = math.cos(phi)
                                uy = math.sin(phi)
                            have_u = True
                        sigma = dx * ux + dy * uy
                        hh = (ax[bi, j] / bx[bi, j]) * dz
                        vv = -(bx[bi, j] / ax[bi, j]) * sigma
                        vnrm = math.sqrt(hh * hh + vv * vv)
                        if vnrm <= EPS:
                            tvz = 1.0
                        else:
                            tvx = hh * ux / vnrm
                            tvy = hh * uy / vnrm
                            tvz = vv / vnrm
                    if ins and code == 0:  # entry: plane and sense choice
                        entry = 0
                        und = under[bi, j]
                        offset = abs(dx * uy - dy * ux)
                        c_h = ax[bi, j] - offset
                        if und:
                            c_v = bx[bi, j] - abs(dz)
                        else:
                            c_v = bx[bi, j] - dz
                        if c_h <= c_v:
                            dot_h = thx * lx + thy * ly + thz * lz
                            code = 2 if dot_h < 0 else 1
                        else:
                            dot_v = tvx * lx + tvy * ly + tvz * lz
                            code = 4 if (dot_v < 0 and und) else 3
                        entry = code
                    if keep:
                        latch_out[bi, ai, j] = entry
                    sign = -1.0 if (code == 2 or code == 4) else 1.0
                    if keep_vertical and (code == 3 or code == 4):  # laws._kept_vertical_sign
                        sign = -1.0 if (code == 4 and under[bi, j]) else 1.0
                        if (dx * ux + dy * uy) > 0 and (dx * fx + dy * fy) < 0:
                            sign = -sign
                    if code == 1 or code == 2:
                        tx = sign * thx
                        ty = sign * thy
                        tz = sign * thz
                    else:
                        tx = sign * tvx
                        ty = sign * tvy
                        tz = sign * tvz
                    mag = 0.0
                    if ins and code != 5 and (dx * fx + dy * fy + dz * fz) < 0:  # (5: laws.LATCH_PASS)
                        if not have_nf:
                            nf = math.sqrt(fx * fx + fy * fy + fz * fz)
                            have_nf = True
                        mag = nf * d0sq * (1.0 / delta - inv_d0)
                    cx = cx + mag * tx
                    cy = cy + mag * ty
                    cz = cz + mag * tz
                accx = accx + cx
                accy = accy + cy
                accz = accz + cz
            mu[bi, ai, 0] = fx + accx
            mu[bi, ai, 1] = fy + accy
            mu[bi, ai, 2] = _with_floor(fz + accz, pz, floor, r_drone, floor_length, delta0, k_o, inv_d0)


@jit
def obstacle_field(center, radius, height, r_drone, floor, sphere, inflate, a, b, under):
    """laws.obstacle_field's semi-axes and under-allowed flags ``(B, M)``."""
    s15 = math.sqrt(1.5)
    s3 = math.sqrt(3.0)
    two_r = 2.0 * r_drone
    for bi in range(radius.shape[0]):
        for j in range(radius.shape[1]):
            ri = radius[bi, j] + r_drone
            hi = height[bi, j] / 2.0 + r_drone
            if sphere:
                aa = math.sqrt(ri * ri + hi * hi)
                bb = aa
            else:
                aa = s15 * ri
                bb = s3 * hi
            aa = aa + inflate
            bb = bb + inflate
            a[bi, j] = aa
            b[bi, j] = bb
            under[bi, j] = (center[bi, j, 2] - bb) > two_r if floor else True


@jit
def follower_force(p, v, pl, vl, k_s, ra2, att_max, k_r, k_v, out, lean, lanes):
    """laws.follower_force of followers ``p``, ``v`` ``(B, N, 3)`` around the leader ``pl``, ``vl``
    ``(B, 3)`` (gains k_s, r_a², attraction_max, k_r, k_v) on the lanes ``lanes``, into ``out``
    ``(B, N, 3)``; its undamped part F_na + F_rn into ``lean``.

    The pair weight 1/(m·√m), m = max(r², ε) (= 1/m^1.5, written as laws.follower_force writes it;
    ~4x cheaper than pow) is evaluated once per unordered pair: p_i − p_n is the exact negation of
    p_n − p_i in IEEE arithmetic, so both orders have the same r² bit for bit."""
    nn = p.shape[1]
    mks = -k_s
    mkv = -k_v
    w3 = np.empty((nn, nn))
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for n in range(nn):
            w3[n, n] = 0.0
            for i in range(n + 1, nn):
                ddx = p[bi, n, 0] - p[bi, i, 0]
                ddy = p[bi, n, 1] - p[bi, i, 1]
                ddz = p[bi, n, 2] - p[bi, i, 2]
                r2 = ddx * ddx + ddy * ddy + ddz * ddz
                rc = nmax(r2, EPS)
                inv3 = 1.0 / (rc * math.sqrt(rc))
                w3[n, i] = inv3
                w3[i, n] = inv3
        for n in range(nn):
            rx = p[bi, n, 0] - pl[bi, 0]
            ry = p[bi, n, 1] - pl[bi, 1]
            rz = p[bi, n, 2] - pl[bi, 2]
            s = (rx * rx + ry * ry + rz * rz) - ra2
            ax = mks * rx * s
            ay = mks * ry * s
            az = mks * rz * s
            an = math.sqrt(ax * ax + ay * ay + az * az)
            scale = 1.0
            if an > att_max:
                scale = att_max / nmax(an, EPS)
            ax = ax * scale
            ay = ay * scale
            az = az * scale
            sx = 0.0
            sy = 0.0
            sz = 0.0
            for i in range(nn):
                ddx = p[bi, n, 0] - p[bi, i, 0]
                ddy = p[bi, n, 1] - p[bi, i, 1]
                ddz = p[bi, n, 2] - p[bi, i, 2]
                inv3 = w3[n, i]
                wx = ddx * inv3
                wy = ddy * inv3
                wz = ddz * inv3
                if i == 0:
                    sx = wx
                    sy = wy
                    sz = wz
                else:
                    sx = sx + wx
                    sy = sy + wy
                    sz = sz + wz
            lx = ax + k_r * sx
            ly = ay + k_r * sy
            lz = az + k_r * sz
            lean[bi, n, 0] = lx
            lean[bi, n, 1] = ly
            lean[bi, n, 2] = lz
            out[bi, n, 0] = lx + mkv * (v[bi, n, 0] - vl[bi, 0])
            out[bi, n, 1] = ly + mkv * (v[bi, n, 1] - vl[bi, 1])
            out[bi, n, 2] = lz + mkv * (v[bi, n, 2] - vl[bi, 2])


@jit
def _delta(px, py, pz, cx, cy, cz, aa, bb):
    dx = px - cx
    dy = py - cy
    dz = pz - cz
    rho = math.sqrt((dx * dx + dy * dy) / (aa * aa) + dz * dz / (bb * bb))
    return nmax(rho - 1.0, CLEARANCE_FLOOR)


@jit
def clearance(p, center, ax, bx, dxo, dyo, dzo, delta, nxo, nyo, nzo):
    """laws.clearance into seven ``(B, A, M)`` arrays."""
    nb = p.shape[0]
    na = p.shape[1]
    nm = center.shape[1]
    for bi in range(nb):
        for ai in range(na):
            for j in range(nm):
                dx = p[bi, ai, 0] - center[bi, j, 0]
                dy = p[bi, ai, 1] - center[bi, j, 1]
                dz = p[bi, ai, 2] - center[bi, j, 2]
                a2 = ax[bi, j] * ax[bi, j]
                b2 = bx[bi, j] * bx[bi, j]
                rho = math.sqrt((dx * dx + dy * dy) / a2 + dz * dz / b2)
                delta[bi, ai, j] = nmax(rho - 1.0, CLEARANCE_FLOOR)
                dxo[bi, ai, j] = dx
                dyo[bi, ai, j] = dy
                dzo[bi, ai, j] = dz
                nxo[bi, ai, j], nyo[bi, ai, j], nzo[bi, ai, j] = _normal(dx, dy, dz, a2, b2)


@jit
def leader_force(pl, vl, pt, vt, k_t, k_m, d, feedback, out, lean, lanes):
    """laws.leader_force for pl, vl ``(B, 1, 3)``, pt, vt ``(B, 3)`` into out ``(B, 1, 3)``; its
    attraction F_a into ``lean``. ``feedback`` = (k_f, e_f, f_min, error ``(B,)``): F_a scaled by
    laws.formation_feedback where k_f is not 0."""
    k_f, e_f, f_min, err = feedback
    mkt = -k_t
    mkm = -k_m
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        ex = pl[bi, 0, 0] - pt[bi, 0]
        ey = pl[bi, 0, 1] - pt[bi, 1]
        ez = pl[bi, 0, 2] - pt[bi, 2]
        dlt = math.sqrt(ex * ex + ey * ey + ez * ez)
        scale = 1.0
        if dlt >= d:
            scale = d / nmax(dlt, EPS)
        fax = mkt * ex * scale
        fay = mkt * ey * scale
        faz = mkt * ez * scale
        if k_f != 0.0:  # (the numpy reference's operations: F_a, then its factor)
            g = nmax(f_min, 1.0 / (1.0 + k_f * nmax(err[bi] - e_f, 0.0)))
            fax = fax * g
            fay = fay * g
            faz = faz * g
        lean[bi, 0, 0] = fax
        lean[bi, 0, 1] = fay
        lean[bi, 0, 2] = faz
        out[bi, 0, 0] = fax + mkm * (vl[bi, 0, 0] - vt[bi, 0])
        out[bi, 0, 1] = fay + mkm * (vl[bi, 0, 1] - vt[bi, 1])
        out[bi, 0, 2] = faz + mkm * (vl[bi, 0, 2] - vt[bi, 2])


@jit
def leader_control(pl, vl, pt, vt, field, latch, free, gains, c, out, latch_out, lanes):
    """laws.leader_control on the lanes ``lanes``: leader_force then avoidance (sense from F_a where
    ``gains.undamped_sense``, else from F_l), on ``(B, 1, ·)`` views ``pl``, ``vl``, ``latch`` and
    ``pt``, ``vt`` ``(B, 3)``. ``gains``: a :class:`~vapf_env._numba.arrays.LeaderGains`; ``c``: an Avoid; ``out``: a
    :class:`~vapf_env._numba.arrays.LeaderArrays` (μ_l and the inside flags in its ``mu`` and ``inside``);
    ``free`` ``(B, 1)`` bool, or ``(B, 0)``: the avoidance's (the leader clear of every region of ``field``)."""
    k_t, k_m, d, undamped_sense, k_f, e_f, f_min, err = gains  # a LeaderGains
    f, lean, mu, inside = out  # a LeaderArrays
    leader_force(pl, vl, pt, vt, k_t, k_m, d, (k_f, e_f, f_min, err), f, lean, lanes)
    avoidance(pl, vl, f, lean if undamped_sense else f, field, latch, free, c, mu, latch_out, inside, lanes)


@jit
def stall_step(timer, last, fresh, step, vel, pos, pl, pt, c, timer_out, trigger_out, lanes):
    """vapf_env.laws.stall_step on the lanes ``lanes`` (the same operations), ``c`` = (dt,
    stall_speed, goal_radius, escape_time, straggle); ``pos`` ``(B, N, 3)`` the followers'
    positions, or ``(B, 0, 3)`` for none (no straggler test); writes ``timer_out`` ``(B, N)`` [s] and
    ``trigger_out`` ``(B, N)`` bool."""
    dt, stall_speed, goal_radius, escape_time, straggle = c
    nn = vel.shape[1]
    has_pos = pos.shape[1] == nn
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        fr = fresh[bi]
        st = step[bi]
        new_step = st != (-1 if fr else last[bi])
        ex = pl[bi, 0] - pt[bi, 0]
        ey = pl[bi, 1] - pt[bi, 1]
        ez = pl[bi, 2] - pt[bi, 2]
        far = math.sqrt(ex * ex + ey * ey + ez * ez) > goal_radius
        for n in range(nn):
            old = 0.0 if fr else timer[bi, n]
            vx = vel[bi, n, 0]
            vy = vel[bi, n, 1]
            vz = vel[bi, n, 2]
            far_n = far
            if has_pos and not far:
                dx = pos[bi, n, 0] - pl[bi, 0]
                dy = pos[bi, n, 1] - pl[bi, 1]
                dz = pos[bi, n, 2] - pl[bi, 2]
                far_n = math.sqrt(dx * dx + dy * dy + dz * dz) > straggle
            slow = math.sqrt(vx * vx + vy * vy + vz * vz) < stall_speed and far_n and st > 0
            t = old + dt if slow else 0.0
            if new_step:
                timer_out[bi, n] = t
                if t == 0.0:  # floor(0 / escape_time + 1e-9) < 1 for every escape_time (NaN too): no trigger
                    trigger_out[bi, n] = False
                else:
                    now = math.floor(t / escape_time + 1e-9)
                    before = math.floor((t - dt) / escape_time + 1e-9)
                    trigger_out[bi, n] = now >= 1 and now > before
            else:
                timer_out[bi, n] = old
                trigger_out[bi, n] = False


@jit
def _clip_row(x, k, limit):
    """Row ``k`` of ``x`` ``(K, 3)`` norm-clipped to ``limit`` (laws.clip_norm's scale
    limit / max(n, ε) where n > limit, else 1; for limit > 0 taken without the branch, which
    mispredicts on data half of which clips: limit / n >= 1 exactly where n <= limit, and a NaN n
    keeps the scale 1 either way)."""
    a = x[k, 0]
    b = x[k, 1]
    c = x[k, 2]
    n = math.sqrt(a * a + b * b + c * c)
    if limit > 0:
        q = limit / nmax(n, EPS)
        scale = q if q < 1.0 else 1.0
    else:
        scale = limit / nmax(n, EPS) if n > limit else 1.0
    return a * scale, b * scale, c * scale


@jit
def clip_norm(x, limit, out):
    """laws.clip_norm on ``(K, 3)`` rows."""
    for k in range(x.shape[0]):
        out[k, 0], out[k, 1], out[k, 2] = _clip_row(x, k, limit)


@jit
def clip_norm_over(x, limit, out, lanes):
    """laws.normalised on the rows ``lanes`` of ``(K, 3)``: :func:`clip_norm`, then each component
    divided by ``limit`` (the same two roundings as clip_norm followed by ``/= limit``)."""
    lo, count = span(lanes)
    for lane in range(count):
        k = lo + lane
        a, b, c = _clip_row(x, k, limit)
        out[k, 0] = a / limit
        out[k, 1] = b / limit
        out[k, 2] = c / limit


# ----------------------------------------------------------------------------- parallel forms
@pjit
def avoidance_par(p, v, f, lean, field, latch, free, c, mu, latch_out, inside, nt):
    """:func:`avoidance` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        avoidance(p, v, f, lean, field, latch, free, c, mu, latch_out, inside, chunk(i, nt, p.shape[0]))


PARALLEL[avoidance] = avoidance_par


@pjit
def follower_force_par(p, v, pl, vl, k_s, ra2, att_max, k_r, k_v, out, lean, nt):
    """:func:`follower_force` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        follower_force(p, v, pl, vl, k_s, ra2, att_max, k_r, k_v, out, lean, chunk(i, nt, p.shape[0]))


PARALLEL[follower_force] = follower_force_par


@pjit
def leader_control_par(pl, vl, pt, vt, field, latch, free, gains, c, out, latch_out, nt):
    """:func:`leader_control` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        leader_control(pl, vl, pt, vt, field, latch, free, gains, c, out, latch_out, chunk(i, nt, pl.shape[0]))


PARALLEL[leader_control] = leader_control_par


@pjit
def clip_norm_over_par(x, limit, out, nt):
    """:func:`clip_norm_over` on ``nt`` chunks of rows at once."""
    for i in prange(nt):
        clip_norm_over(x, limit, out, chunk(i, nt, x.shape[0]))


PARALLEL[clip_norm_over] = clip_norm_over_par
