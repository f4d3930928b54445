"""numba kernels of the hot paths (issue 5).

Each kernel is the compiled form of one numpy function elsewhere in the package (the numpy
code stays as the fallback, used when numba is not installed or ``VAPF_NO_NUMBA=1``):

=====================  ===================================================================
kernel                 numpy definition (the fallback)
=====================  ===================================================================
``avoidance``          :func:`vapf_env.laws.avoidance` (clearance, barrier, approach damping,
                       tangents, plane/sense choice, latch, rotational term, floor)
``leader_control``     :func:`vapf_env.laws.leader_control` (``leader_force`` + ``avoidance``)
``follower_force``     :func:`vapf_env.laws.follower_force`
``clip_norm``          :func:`vapf_env.laws.clip_norm`
``obstacle_field``     :func:`vapf_env.laws.obstacle_field` (semi-axes, under-allowed flags)
``clearance``          :func:`vapf_env.laws.clearance`
``inside_any``         the core's "any agent inside an influence region" test
``collisions``         :func:`vapf_env.geometry.collisions`
``collisions_min``     the same, the clearance reduced to its lane minimum (step_measure)
``integrate``          :func:`vapf_env.dynamics.integrate`
``flight3``            :func:`vapf_env.dynamics.flight_angles` + ``aircraft_mapping`` on
                       ``(B, N, 3)`` (its atan2 as vectorised block passes of Cephes' atan)
``target_state``       :func:`vapf_env.scenarios.target_state`
``planar_best``,       the planar (N <= 3) branch of :func:`vapf_env.metrics.formation_error`
``planar_error``
``icp_best``           :func:`vapf_env.metrics._icp_best_reference` (the N > 6 branch of
                       ``formation_error``: ICP with an exact Hungarian assignment and a
                       Jacobi 3×3 SVD; equal to rounding, not bit for bit)
``metrics_update``     :meth:`vapf_env.metrics.MetricsAccumulator.update`
``observe_followers``, :func:`vapf_env.observation.observe_followers` / ``observe_leader``
``observe_leader``
``advance``,           :class:`vapf_env.core.FormationCore` step, fused from the kernels above
``step_measure``,      (transition after the leader's controller; collisions, influence test,
``step_tail``          flight, formation error; success, termination and shaped reward)
=====================  ===================================================================

The kernels use the same formulas in the same order, the same branch conditions and
tie-breaks, and the same clipping as the numpy code; every lane is computed by its own loop
iteration (no reductions across lanes), so a batch equals its lanes run one at a time, bit for
bit. ``tests/test_kernels.py`` holds each kernel equal to its numpy definition (to 1e-10; the
kernels call libm for sqrt/pow/sin/cos/atan2, and a polynomial atan for the reported flight
angles, where numpy may use its SIMD loops, so the two paths can differ in the last bits, never in
a branch taken on the test states). The kernels compile with ``error_model="numpy"``: a float
division by zero gives inf/NaN, as in the numpy code, and does not raise (so loops can vectorise).

Threads (opt-in: :func:`set_num_threads` or ``VAPF_NUM_THREADS``). Each top-level batched kernel
``K`` has a ``K_par(..., nt)`` (``parallel=True``) that calls ``K`` itself on ``nt`` chunks of
lanes at once, on views ``x[lo:hi]`` of its batched arguments (the physics stays in ``K``).
Callers pick with :func:`batched`, which gives ``K`` below :data:`PARALLEL_MIN_LANES` lanes or with
one thread. No lane reads another's data, so every thread count gives the same bits (tested).

Some kernels skip work whose result is known exactly, so they stay bit for bit equal to their
unskipped form: a pair that :func:`_surely_outside` places outside an influence region (a
division-free bound with a 1e-9 margin) skips the exact ρ in ``avoidance`` and ``inside_any``;
``_integrate_one`` skips the root of a norm certainly under its clip limit (the scale is then
exactly 1); ``follower_force`` evaluates the pair weight once per unordered pair (r² is the same
bit for bit both ways); ``collisions_min`` skips a pair whose clearance is certainly above the
running minimum (a radial lower bound with a 1e-6 margin), and ``advance`` leaves the obstacle
centres as they are where none moves (``core._static_centres``). ``tests/test_kernels.py`` places
points within ulps of each boundary.
Per-lane helpers take scalars: an array view per lane, or an out-of-line call taking arrays,
cost more than the lane's arithmetic here.
"""

from __future__ import annotations

import contextlib
import math
import os

import numpy as np

ENABLED = False
try:
    import numba as _numba

    ENABLED = True
except ImportError:  # pragma: no cover - numba is a base dependency
    ENABLED = False

if ENABLED:
    def _jit(fn):
        return _numba.njit(cache=True, nogil=True, error_model="numpy")(fn)

    def _pjit(fn):
        return _numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy")(fn)

    _prange = _numba.prange
else:
    def _jit(fn):
        return fn

    _pjit = _jit
    _prange = range


# ----------------------------------------------------------------------------- threads
#: Batches of fewer lanes than this run on one thread (a parallel launch costs more than it saves).
PARALLEL_MIN_LANES = 256
#: GNU OpenMP spin count set for numba's threads where the user has set none (see _usable_layer).
GOMP_SPINCOUNT = 10_000
# serial kernel -> its ``*_par`` form (the kernel on chunks of lanes)
_PARALLEL: dict = {}
_threads = {"n": None, "forked": False, "explicit": False}


def _env_threads() -> int | None:
    raw = os.environ.get("VAPF_NUM_THREADS", "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"VAPF_NUM_THREADS must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"VAPF_NUM_THREADS must be a positive integer, got {raw!r}")
    return n


def _usable_layer() -> bool:
    """Launch numba's threading layer once (on two lanes) and report whether it is one that is
    cheap to enter and safe to call from several Python threads (omp or tbb; numba's fallback
    ``workqueue`` layer is neither: ~150 µs a launch here, and concurrent calls abort)."""
    out = np.empty(2, dtype=np.int64)
    # GNU OpenMP reads its settings when numba's first parallel call loads it. A waiting thread spins
    # 300,000 times by default: where another process holds a core, a spinning thread keeps its
    # partner off the core it needs (2 threads were 15x slower than 1 here). 10,000 spins were as fast
    # as the default on idle cores and bounded the loss on busy ones (0.6x of one thread, measured);
    # set only for that load, and only where the user has not chosen (GOMP_SPINCOUNT, OMP_WAIT_POLICY)
    chosen = "GOMP_SPINCOUNT" in os.environ or "OMP_WAIT_POLICY" in os.environ
    if not chosen:
        os.environ["GOMP_SPINCOUNT"] = str(GOMP_SPINCOUNT)
    try:
        _probe_par(out, 2)
    finally:
        if not chosen:
            os.environ.pop("GOMP_SPINCOUNT", None)
    layer = _numba.threading_layer()
    if layer in ("omp", "tbb"):
        return True
    import warnings

    warnings.warn(f"vapf_env.kernels: numba's threading layer is {layer!r} (not thread-safe, slow to launch); "
                  "the kernels run on one thread. Install tbb or a GNU/Intel OpenMP runtime for threads.",
                  RuntimeWarning, stacklevel=3)
    return False


def set_num_threads(n: int | None) -> None:
    """Threads the batched kernels use for a batch of at least :data:`PARALLEL_MIN_LANES` lanes.

    ``None`` restores the default: ``VAPF_NUM_THREADS`` if set, else 1. The result is bit for bit
    the same for every count (each lane is computed by one thread, from its own data only); only
    the speed changes. Threads are opt-in because they pay only where the cores are free. Measured
    at B = 4096 on this 2-core machine, 2 threads against 1: 1.65-1.8x on idle cores; 0.6x with one
    other busy process (0.06x with GNU OpenMP's default spin count, hence :data:`GOMP_SPINCOUNT`;
    ``OMP_WAIT_POLICY=PASSIVE`` gives 0.9x busy and 1.1-1.2x idle)."""
    if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1):
        raise ValueError(f"set_num_threads: n must be a positive integer or None, got {n!r}")
    if n is not None and n > 1 and not _layer_ok():
        n = 1
    _threads["n"] = None if n is None else int(n)
    _threads["explicit"] = n is not None
    _threads["forked"] = False


def _layer_ok() -> bool:
    """Whether numba's threading layer is usable (:func:`_usable_layer`, checked once)."""
    ok = _threads.get("layer_ok")
    if ok is None:
        ok = _threads["layer_ok"] = ENABLED and _usable_layer()
    return ok


def get_num_threads() -> int:
    """The thread count :func:`threads_for` gives a large batch (1 without numba, and in a forked
    child that has not called :func:`set_num_threads`)."""
    if _threads["forked"] and not _threads["explicit"]:
        return 1
    n = _threads["n"]
    if n is None:
        env = _env_threads() if ENABLED else None
        n = env if env is not None and (env == 1 or _layer_ok()) else 1
        _threads["n"] = n
    return n


def threads_for(num_lanes: int) -> int:
    """Threads for a kernel call over ``num_lanes`` lanes: 1 below :data:`PARALLEL_MIN_LANES`."""
    if num_lanes < PARALLEL_MIN_LANES or not ENABLED:
        return 1
    return get_num_threads()


def batched(kernel, num_lanes: int):
    """``kernel``, or its parallel form bound to :func:`threads_for` ``(num_lanes)`` threads: call
    the result with ``kernel``'s arguments."""
    if num_lanes < PARALLEL_MIN_LANES:
        return kernel
    nt = threads_for(num_lanes)
    if nt <= 1:
        return kernel
    par = _PARALLEL.get(kernel)
    if par is None:  # a kernel without a parallel form
        return kernel
    return lambda *args: par(*args, nt)


@_pjit
def _probe_par(out, nt):
    for c in _prange(nt):
        out[c] = c


@contextlib.contextmanager
def thread_count(n: int | None):
    """``with thread_count(n):`` runs the block as :func:`set_num_threads` ``(n)`` and then
    restores the setting before it (explicit, from ``VAPF_NUM_THREADS`` or default); yields
    :func:`get_num_threads` inside."""
    saved = {k: _threads[k] for k in ("n", "forked", "explicit")}
    set_num_threads(n)
    try:
        yield get_num_threads()
    finally:
        _threads.update(saved)


def _after_fork_in_child() -> None:
    # numba's GNU OpenMP layer aborts in a forked child of a process that launched it: a child
    # runs the kernels on one thread unless it calls set_num_threads itself
    _threads["forked"] = True
    _threads["explicit"] = False


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


CLEARANCE_FLOOR = 1e-3
_EPS = 1e-12


@_jit
def _heading(vx, vy, vz, fx, fy, min_speed):
    """laws.travel_direction's heading vector (before atan2): the velocity, or F_des where the
    speed is below ``min_speed``."""
    if math.sqrt(vx * vx + vy * vy + vz * vz) < min_speed:
        return fx, fy
    return vx, vy


@_jit
def _nmax(x, y):
    """np.maximum for scalars (NaN propagates)."""
    if x != x:
        return x
    if y != y:
        return y
    return x if x >= y else y


@_jit
def _nmin(x, y):
    """np.minimum for scalars (NaN propagates)."""
    if x != x:
        return x
    if y != y:
        return y
    return x if x <= y else y


# ----------------------------------------------------------------------------- laws
@_jit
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
    return thr, _nmin(1e300 * ab, 1e307)


@_jit
def _surely_outside(dx, dy, dz, a2, b2, thr, lmax, act):
    """True only where the pair is outside the influence region δ < δ0 (or ``act`` is False) and
    ρ = √((dx² + dy²)/a² + dz²/b²) is finite, by L = (dx² + dy²)·b² + dz²·a² without a division:
    L > thr puts ρ² above (1 + δ0)²(1 + 1e-9)(1 − 1e-15), so fl(ρ) − 1 >= δ0 (a ρ² of a few ulps'
    error cannot close that margin); L <= lmax keeps ρ² below ~1e300. False (the exact test runs)
    anywhere else, NaN included."""
    ell = (dx * dx + dy * dy) * b2 + dz * dz * a2
    return (ell > thr or not act) and ell <= lmax


@_jit
def avoidance(p, v, f, lean, center, ax, bx, active, under, latch, delta0, k_o, k_n, vortex, floor,
              r_drone, floor_length, min_speed, d0sq, mu, latch_out, inside):
    """laws.avoidance: writes μ ``(B, A, 3)``, the new latch and inside ``(B, A, M)``.
    ``lean`` ``(B, A, 3)`` is the force that picks the sense on entry (laws.avoidance).

    Outside every influence region an obstacle's term is an exact zero in laws.avoidance
    (barrier, damping and rotational magnitude are all masked to 0 and multiply finite unit
    vectors), so the normal and the tangents are only evaluated inside; a non-finite ρ still
    propagates NaN as the numpy code does.

    Most pairs are far outside: a pair that :func:`_surely_outside` places outside (or at an
    inactive obstacle) with a finite ρ has that exact zero term and is skipped without the
    divisions and the root. Every other pair computes ρ as written. The heading (atan2, cos, sin) is evaluated at the first pair that needs the vertical
    tangent or the plane choice (a pair latched horizontally needs neither), |F_des| at the first
    rotational term.
    """
    nb = p.shape[0]
    na = p.shape[1]
    nm = center.shape[1]
    inv_d0 = 1.0 / delta0
    use_kn = k_n > 0
    a2s = np.empty(nm)
    b2s = np.empty(nm)
    thrs = np.empty(nm)
    lmaxs = np.empty(nm)
    for bi in range(nb):
        for j in range(nm):
            aa = ax[bi, j]
            bb = bx[bi, j]
            a2s[j] = aa * aa
            b2s[j] = bb * bb
            thrs[j], lmaxs[j] = _far_bounds(aa, bb, delta0)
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
            for j in range(nm):
                dx = px - center[bi, j, 0]
                dy = py - center[bi, j, 1]
                dz = pz - center[bi, j, 2]
                if not poison and _surely_outside(dx, dy, dz, a2s[j], b2s[j], thrs[j], lmaxs[j], active[bi, j]):
                    inside[bi, ai, j] = False
                    if vortex:
                        latch_out[bi, ai, j] = 0
                    continue
                a2 = a2s[j]
                b2 = b2s[j]
                rho = math.sqrt((dx * dx + dy * dy) / a2 + dz * dz / b2)
                delta = _nmax(rho - 1.0, CLEARANCE_FLOOR)
                ins = active[bi, j] and (delta < delta0)
                inside[bi, ai, j] = ins
                if not ins and not poison and math.isfinite(rho):
                    # exact zero term (see the docstring)
                    if vortex:
                        latch_out[bi, ai, j] = 0
                    continue
                gx = dx / a2
                gy = dy / a2
                gz = dz / b2
                gn = math.sqrt(gx * gx + gy * gy + gz * gz)
                if not gn > _EPS:
                    gn = 1.0
                if gx == 0 and gy == 0 and gz == 0:
                    gz = 1.0
                nx = gx / gn
                ny = gy / gn
                nz = gz / gn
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
                    code = 0
                    if ins:
                        code = latch[bi, ai, j]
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
                        if hn <= _EPS:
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
                            phi = math.atan2(hy, hx)
                            ux = math.cos(phi)
                            uy = math.sin(phi)
                            have_u = True
                        sigma = dx * ux + dy * uy
                        hh = (ax[bi, j] / bx[bi, j]) * dz
                        vv = -(bx[bi, j] / ax[bi, j]) * sigma
                        vnrm = math.sqrt(hh * hh + vv * vv)
                        if vnrm <= _EPS:
                            tvz = 1.0
                        else:
                            tvx = hh * ux / vnrm
                            tvy = hh * uy / vnrm
                            tvz = vv / vnrm
                    if ins and code == 0:  # entry: plane and sense choice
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
                    latch_out[bi, ai, j] = code
                    sign = -1.0 if (code == 2 or code == 4) else 1.0
                    if code == 1 or code == 2:
                        tx = sign * thx
                        ty = sign * thy
                        tz = sign * thz
                    else:
                        tx = sign * tvx
                        ty = sign * tvy
                        tz = sign * tvz
                    mag = 0.0
                    if ins and (dx * fx + dy * fy + dz * fz) < 0:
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
            oz = fz + accz
            if floor:
                df = _nmax((pz - r_drone) / floor_length, CLEARANCE_FLOOR)
                if df < delta0:
                    oz += k_o * (1.0 / df - inv_d0) / (df * df)
            mu[bi, ai, 2] = oz


@_jit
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


@_jit
def follower_force(p, v, pl, vl, k_s, ra2, att_max, k_r, k_v, out, lean):
    """laws.follower_force into ``out`` ``(B, N, 3)``; its undamped part F_na + F_rn into ``lean``.

    The pair weight 1/(m·√m), m = max(r², ε) (= 1/m^1.5, written as laws.follower_force writes it;
    ~4x cheaper than pow) is evaluated once per unordered pair: p_i − p_n is the exact negation of
    p_n − p_i in IEEE arithmetic, so both orders have the same r² bit for bit."""
    nb = p.shape[0]
    nn = p.shape[1]
    mks = -k_s
    mkv = -k_v
    w3 = np.empty((nn, nn))
    for bi in range(nb):
        for n in range(nn):
            w3[n, n] = 0.0
            for i in range(n + 1, nn):
                ddx = p[bi, n, 0] - p[bi, i, 0]
                ddy = p[bi, n, 1] - p[bi, i, 1]
                ddz = p[bi, n, 2] - p[bi, i, 2]
                r2 = ddx * ddx + ddy * ddy + ddz * ddz
                rc = _nmax(r2, _EPS)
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
                scale = att_max / _nmax(an, _EPS)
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


@_jit
def _delta(px, py, pz, cx, cy, cz, aa, bb):
    dx = px - cx
    dy = py - cy
    dz = pz - cz
    rho = math.sqrt((dx * dx + dy * dy) / (aa * aa) + dz * dz / (bb * bb))
    return _nmax(rho - 1.0, CLEARANCE_FLOOR)


@_jit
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
                delta[bi, ai, j] = _nmax(rho - 1.0, CLEARANCE_FLOOR)
                gx = dx / a2
                gy = dy / a2
                gz = dz / b2
                gn = math.sqrt(gx * gx + gy * gy + gz * gz)
                if not gn > _EPS:
                    gn = 1.0
                if gx == 0 and gy == 0 and gz == 0:
                    gz = 1.0
                dxo[bi, ai, j] = dx
                dyo[bi, ai, j] = dy
                dzo[bi, ai, j] = dz
                nxo[bi, ai, j] = gx / gn
                nyo[bi, ai, j] = gy / gn
                nzo[bi, ai, j] = gz / gn


@_jit
def inside_any(pos, lpos, center, ax, bx, active, delta0, out):
    """Any follower or the leader inside an influence region: ``out`` ``(B,)`` bool. A pair that
    :func:`_surely_outside` places outside skips the exact test (whose result, False, it knows)."""
    nb = pos.shape[0]
    nn = pos.shape[1]
    nm = center.shape[1]
    for bi in range(nb):
        hit = False
        for j in range(nm):
            if not active[bi, j]:
                continue
            aa = ax[bi, j]
            bb = bx[bi, j]
            a2 = aa * aa
            b2 = bb * bb
            thr, lmax = _far_bounds(aa, bb, delta0)
            cx = center[bi, j, 0]
            cy = center[bi, j, 1]
            cz = center[bi, j, 2]
            for ai in range(nn + 1):
                if ai < nn:
                    px = pos[bi, ai, 0]
                    py = pos[bi, ai, 1]
                    pz = pos[bi, ai, 2]
                else:
                    px = lpos[bi, 0]
                    py = lpos[bi, 1]
                    pz = lpos[bi, 2]
                if _surely_outside(px - cx, py - cy, pz - cz, a2, b2, thr, lmax, True):
                    continue
                if _delta(px, py, pz, cx, cy, cz, aa, bb) < delta0:
                    hit = True
                    break
            if hit:
                break
        out[bi] = hit


# ----------------------------------------------------------------------------- geometry
@_jit
def _cyl_clearance(dx, dy, dz, rad, hgt, r_drone):
    """One drone-cylinder term of :func:`collisions` (offset d from the centre): the distance of
    the drone's sphere to the solid cylinder (negative inside)."""
    radial = math.sqrt(dx * dx + dy * dy) - rad
    vertical = abs(dz) - 0.5 * hgt
    ins = _nmin(_nmax(radial, vertical), 0.0)
    ro = _nmax(radial, 0.0)
    vo = _nmax(vertical, 0.0)
    # sqrt(fl(x²)) == x for 0 <= x without underflow: skip the root when one part is 0
    if vo == 0.0 and (ro == 0.0 or ro > 1e-150) and ro < 1e150:
        d = ro + ins
    elif ro == 0.0 and vo > 1e-150 and vo < 1e150:
        d = vo + ins
    else:
        d = math.sqrt(ro * ro + vo * vo) + ins
    return d - r_drone


@_jit
def _pair_distances(p, bi, two_r, pairs):
    """Lane ``bi``'s follower pair distances into pairs[bi] (i < j order); True if any is below
    ``two_r``."""
    nn = p.shape[1]
    h = False
    k = 0
    for i in range(nn):
        for j in range(i + 1, nn):
            dx = p[bi, i, 0] - p[bi, j, 0]
            dy = p[bi, i, 1] - p[bi, j, 1]
            dz = p[bi, i, 2] - p[bi, j, 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            pairs[bi, k] = d
            if d < two_r:
                h = True
            k += 1
    return h


@_jit
def collisions(p, center, radius, height, active, r_drone, floor, dist, pairs, hit):
    """geometry.collisions into dist ``(B, N, M)``, pairs ``(B, P)``, hit ``(B,)``."""
    nb = p.shape[0]
    nn = p.shape[1]
    nm = center.shape[1]
    two_r = 2.0 * r_drone
    for bi in range(nb):
        h = False
        for ai in range(nn):
            for j in range(nm):
                dx = p[bi, ai, 0] - center[bi, j, 0]
                dy = p[bi, ai, 1] - center[bi, j, 1]
                dz = p[bi, ai, 2] - center[bi, j, 2]
                d = _cyl_clearance(dx, dy, dz, radius[bi, j], height[bi, j], r_drone)
                if not active[bi, j]:
                    d = np.inf
                dist[bi, ai, j] = d
                if d < 0:
                    h = True
            if floor and p[bi, ai, 2] < r_drone:
                h = True
        if _pair_distances(p, bi, two_r, pairs):
            h = True
        hit[bi] = h


@_jit
def collisions_min(p, center, radius, height, active, r_drone, floor, dmin, pairs, hit):
    """:func:`collisions` with the clearance reduced to its lane minimum: dmin ``(B,)`` is the
    sequential np.minimum (NaN first-wins, as metrics_update reduces it) of dist over (N, M), inf
    where there is none; pairs and hit as in :func:`collisions`.

    A pair is skipped only where its clearance is certainly strictly above the running minimum
    ``mn`` (so it can be neither the minimum nor a hit: a negative clearance above ``mn`` means
    ``mn`` < 0 is already a hit): at an inactive obstacle (clearance inf), or where the radial
    lower bound d >= √(dx² + dy²) − R − r_drone is above ``mn`` with a margin of
    1e-6·(|mn| + max_j |R_j| + |r_drone|), tested as dx² + dy² > q² with
    q = (mn + margin) + (R + r_drone) in [1e-150, 1e150] and dx² + dy² <= 1e300 (every rounding
    step of the clearance is monotone and off by ~1e-16 of those magnitudes, far below the
    margin). A NaN anywhere (q, dx² + dy², the vertical part) fails the test, so the exact
    clearance is computed."""
    nb = p.shape[0]
    nn = p.shape[1]
    nm = center.shape[1]
    two_r = 2.0 * r_drone
    rr = np.empty(nm)
    hs = np.empty((nn, nm))  # dx² + dy² of each pair of the lane
    for bi in range(nb):
        h = False
        mn = np.inf
        rmax = abs(r_drone)
        for j in range(nm):
            rad = radius[bi, j]
            rr[j] = rad + r_drone
            rmax = _nmax(rmax, abs(rad) + abs(r_drone))
        mnm = np.inf  # mn + its margin
        # seed mn with the exact clearance of the pair most likely to be the minimum (least
        # dx² + dy² − (R + r_drone)²): the loop below then skips more pairs. mn stays a value the
        # loop itself computes (the same pair, bit for bit), so the minimum is unchanged
        best = np.inf
        ba = -1
        bj = -1
        for ai in range(nn):
            px = p[bi, ai, 0]
            py = p[bi, ai, 1]
            for j in range(nm):
                dx = px - center[bi, j, 0]
                dy = py - center[bi, j, 1]
                sq = dx * dx + dy * dy
                hs[ai, j] = sq  # the main loop's dx² + dy², the same expression
                if active[bi, j]:
                    v = sq - rr[j] * rr[j]
                    if v < best:
                        best = v
                        ba = ai
                        bj = j
        if ba >= 0:
            d = _cyl_clearance(p[bi, ba, 0] - center[bi, bj, 0], p[bi, ba, 1] - center[bi, bj, 1],
                               p[bi, ba, 2] - center[bi, bj, 2], radius[bi, bj], height[bi, bj], r_drone)
            if d == d:  # a NaN seed is left to the loop (which meets it in its own order)
                mn = d
                mnm = mn + 1e-6 * (abs(mn) + rmax)
        for ai in range(nn):
            px = p[bi, ai, 0]
            py = p[bi, ai, 1]
            pz = p[bi, ai, 2]
            for j in range(nm):
                if not active[bi, j]:
                    continue
                s = hs[ai, j]
                q = mnm + rr[j]
                dz = pz - center[bi, j, 2]
                if q >= 1e-150 and q <= 1e150 and s > q * q and s <= 1e300:
                    if abs(dz) - 0.5 * height[bi, j] == abs(dz) - 0.5 * height[bi, j]:
                        continue
                d = _cyl_clearance(px - center[bi, j, 0], py - center[bi, j, 1], dz, radius[bi, j], height[bi, j],
                                   r_drone)
                if not d >= mn:  # a new minimum (or NaN): mn = np.minimum(mn, d) as metrics_update takes it
                    mn = _nmin(mn, d)
                    mnm = mn + 1e-6 * (abs(mn) + rmax)
                if d < 0:
                    h = True
            if floor and pz < r_drone:
                h = True
        if nm:
            dmin[bi] = mn
        if _pair_distances(p, bi, two_r, pairs):
            h = True
        hit[bi] = h


# ----------------------------------------------------------------------------- dynamics
@_jit
def _clip_lim2(limit):
    """A bound below which a squared norm is certainly not over ``limit`` after the root:
    fl(√s) <= limit wherever s < limit²·(1 − 1e-12) (sqrt is correctly rounded and monotone);
    −1 (no shortcut) for a limit that is not positive (or NaN)."""
    if limit > 0:
        return limit * limit * (1.0 - 1e-12)
    return -1.0


@_jit
def _integrate_one(px, py, pz, vx, vy, vz, mx, my, mz, h, a_max, v_max, substeps, a_lim2, v_lim2):
    """dynamics.integrate of one drone: (p, v, μ applied) as nine scalars. Where a squared norm
    is below its ``_clip_lim2`` bound the root is skipped: the scale is then 1.0 exactly, as the
    test n > limit would have given (a NaN fails the bound and takes the test)."""
    s = mx * mx + my * my + mz * mz
    if not s < a_lim2:
        n = math.sqrt(s)
        scale = 1.0
        if n > a_max:
            scale = a_max / _nmax(n, _EPS)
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
                scale = v_max / _nmax(n, _EPS)
            vx = vx * scale
            vy = vy * scale
            vz = vz * scale
        px = px + vx * h
        py = py + vy * h
        pz = pz + vz * h
    return px, py, pz, vx, vy, vz, mx, my, mz


@_jit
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


# Cephes atan (S. L. Moshier): |x| reduced to [0, tan(π/8)] about 0, π/4 or π/2, then
# x + x·z·P(z)/Q(z) with z = x²; peak relative error ~2e-16 on the whole line
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)
_T3P8 = 2.41421356237309504880  # tan(3π/8)
_MOREBITS = 6.123233995736765886130e-17  # π/2 − fl(π/2)
#: rows per block of :func:`flight3` (its vectorised atan2 passes run over a block's rows)
FLIGHT_BLOCK = 256


@_jit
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


@_jit
def _atan2_direct(y, x):
    """atan2(y, x) as :func:`_atan` (y / x) with atan2's quadrant: valid where :func:`_atan2_ok`."""
    a = _atan(y / x)
    return a + math.copysign(math.pi, y) if x < 0.0 else a


@_jit
def _atan2_ok(y, x):
    """Whether :func:`_atan2_direct` is atan2 here: both finite and x != 0."""
    return x != 0.0 and abs(x) < np.inf and abs(y) < np.inf


@_jit
def _atan2(y, x):
    """atan2(y, x) through atan(y / x) where both are finite and x != 0 (within ~2 ulp of
    math.atan2, with its quadrants and signed zeros: ±π takes the sign of y); else math.atan2.
    For the flight angles, which are reported and never fed back into the dynamics. The block
    passes of :func:`flight3` give the same bits."""
    if _atan2_ok(y, x):
        return _atan2_direct(y, x)
    return math.atan2(y, x)


@_jit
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


@_jit
def flight3(vel, mu, mass, gravity, drag_coeff, alpha, beta, speed, bank, lift, thrust):
    """dynamics.flight_angles + aircraft_mapping on ``(B, N, 3)`` velocities and μ into six
    ``(B, N)`` arrays: (alpha, beta, speed, bank, lift, thrust) of each drone.

    cos/sin of α = atan2(v_z, |v_h|) and β = atan2(v_y, v_x) are taken as ratios (no trig; equal
    to rounding); α = β = 0 below 1e-6 m/s, and β = 0 where the velocity is vertical. The three
    atan2 run as passes over blocks of FLIGHT_BLOCK rows (:func:`_atan2_block`), which vectorise."""
    nb = vel.shape[0]
    nn = vel.shape[1]
    lanes = max(1, FLIGHT_BLOCK // max(nn, 1))
    w = np.empty((6, lanes * max(nn, 1)))
    o = np.empty((3, lanes * max(nn, 1)))
    for b0 in range(0, nb, lanes):
        b1 = min(b0 + lanes, nb)
        r = 0
        for bi in range(b0, b1):
            for n in range(nn):
                vx = vel[bi, n, 0]
                vy = vel[bi, n, 1]
                vz = vel[bi, n, 2]
                mx = mu[bi, n, 0]
                my = mu[bi, n, 1]
                mz = mu[bi, n, 2]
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
                speed[bi, n] = s
                lift[bi, n] = mass * math.sqrt(lateral * lateral + normal * normal)
                thrust[bi, n] = mass * ((mz + gravity) * sa + along_h * ca) + drag_coeff * (s * s)
                r += 1
        _atan2_block(w, 0, 1, o, 0, r)
        _atan2_block(w, 2, 3, o, 1, r)
        _atan2_block(w, 4, 5, o, 2, r)
        r = 0
        for bi in range(b0, b1):
            for n in range(nn):
                alpha[bi, n] = o[0, r]
                beta[bi, n] = o[1, r]
                bank[bi, n] = o[2, r]
                r += 1


# ----------------------------------------------------------------------------- metrics
@_jit
def _planar_best_lane(rel, bi, t2):
    """planar_best of lane ``bi`` of ``rel`` ``(B, N, 3)``."""
    nn = rel.shape[1]
    g00 = 0.0
    g01 = 0.0
    g10 = 0.0
    g11 = 0.0
    g20 = 0.0
    g21 = 0.0
    for k in range(nn):
        g00 = g00 + rel[bi, k, 0] * t2[k, 0]
        g01 = g01 + rel[bi, k, 0] * t2[k, 1]
        g10 = g10 + rel[bi, k, 1] * t2[k, 0]
        g11 = g11 + rel[bi, k, 1] * t2[k, 1]
        g20 = g20 + rel[bi, k, 2] * t2[k, 0]
        g21 = g21 + rel[bi, k, 2] * t2[k, 1]
    a00 = g00 * g00 + g10 * g10 + g20 * g20
    a11 = g01 * g01 + g11 * g11 + g21 * g21
    a01 = g00 * g01 + g10 * g11 + g20 * g21
    det = _nmax(a00 * a11 - a01 * a01, 0.0)
    return math.sqrt(_nmax(a00 + a11 + 2 * math.sqrt(det), 0.0))


@_jit
def planar_best(rel, t2, out):
    """max_R tr(RᵀG) = σ1 + σ2 of G = Σ_n x_n t2_nᵀ for a planar template."""
    for bi in range(rel.shape[0]):
        out[bi] = _planar_best_lane(rel, bi, t2)


# ----------------------------------------------------------------------------- scenarios
@_jit
def target_state(kind, start, velocity, amplitude, omega, radius, phase, motion_time, points, arclen,
                 speed, t, pos, vel):
    """scenarios.target_state into pos, vel ``(B, 3)``."""
    nw = arclen.shape[1]
    for bi in range(t.shape[0]):
        tt = t[bi]
        mt = motion_time[bi]
        moving = tt < mt
        te = _nmin(tt, mt)
        k = kind[bi]
        if k == 0:
            for c in range(3):
                pos[bi, c] = start[bi, c]
                vel[bi, c] = 0.0
        elif k == 1:
            for c in range(3):
                pos[bi, c] = start[bi, c] + velocity[bi, c] * te
                vel[bi, c] = velocity[bi, c]
        elif k == 2:
            ang = omega[bi] * te
            sn = math.sin(ang)
            wc = omega[bi] * math.cos(ang)
            for c in range(3):
                pos[bi, c] = (start[bi, c] + velocity[bi, c] * te) + amplitude[bi, c] * sn
                vel[bi, c] = velocity[bi, c] + amplitude[bi, c] * wc
        elif k == 3:
            ang = omega[bi] * te
            ca = math.cos(ang + phase[bi])
            sa = math.sin(ang + phase[bi])
            r = radius[bi]
            rw = r * omega[bi]
            pos[bi, 0] = start[bi, 0] + r * ca
            pos[bi, 1] = start[bi, 1] + r * sa
            pos[bi, 2] = start[bi, 2] + r * 0.0
            vel[bi, 0] = rw * -sa
            vel[bi, 1] = rw * ca
            vel[bi, 2] = rw * 0.0
        else:
            s = _nmin(speed[bi] * tt, arclen[bi, nw - 1])
            cnt = 0
            for w in range(1, nw):
                if arclen[bi, w] <= s:
                    cnt += 1
            seg = cnt
            if seg > nw - 2:
                seg = nw - 2
            if seg < 0:
                seg = 0
            seglen = arclen[bi, seg + 1] - arclen[bi, seg]
            if seglen > 0:
                frac = (s - arclen[bi, seg]) / seglen
                den = seglen
            else:
                frac = 0.0
                den = 1.0
            for c in range(3):
                p0 = points[bi, seg, c]
                p1 = points[bi, seg + 1, c]
                pos[bi, c] = p0 + (p1 - p0) * frac
                vel[bi, c] = (p1 - p0) / den * speed[bi]
        if not moving:
            for c in range(3):
                vel[bi, c] = 0.0


# ----------------------------------------------------------------------------- metrics accumulator
@_jit
def metrics_update(dt, time, pos_prev, pos, leader_prev, leader, speed_all, leader_far, error, inside_any,
                   collided, clearance, pairs, alpha, beta, moving, mu, bank, tol, hold, stall_speed, stall_time,
                   path, leader_path, err_sum, err_max, err_last, steps, time_acc, t_exit, run_start,
                   formed_start, reconf, stall_timer, stall_counted, stalls, collisions, min_clear, min_sep,
                   pair_sum, pair_min, pair_max, heading_sq, pitch_sq, rate_count, prev_alpha, prev_beta,
                   prev_moving, effort, max_bank):
    """MetricsAccumulator.update, in place on the accumulator arrays."""
    nb = pos.shape[0]
    nn = pos.shape[1]
    na = speed_all.shape[1]
    nm = clearance.shape[2]
    nc = clearance.shape[1]  # N, or 1 for the lane minima of kernels.collisions_min
    npairs = pairs.shape[1]
    for bi in range(nb):
        for n in range(nn):
            dx = pos[bi, n, 0] - pos_prev[bi, n, 0]
            dy = pos[bi, n, 1] - pos_prev[bi, n, 1]
            dz = pos[bi, n, 2] - pos_prev[bi, n, 2]
            path[bi, n] += math.sqrt(dx * dx + dy * dy + dz * dz)
        dx = leader[bi, 0] - leader_prev[bi, 0]
        dy = leader[bi, 1] - leader_prev[bi, 1]
        dz = leader[bi, 2] - leader_prev[bi, 2]
        leader_path[bi] += math.sqrt(dx * dx + dy * dy + dz * dz)
        e = error[bi]
        t = time[bi]
        err_sum[bi] += e
        err_max[bi] = _nmax(err_max[bi], e)
        err_last[bi] = e
        steps[bi] += 1
        time_acc[bi] = t
        # reconfiguration time
        ins = inside_any[bi]
        if ins:
            t_exit[bi] = t
            reconf[bi] = np.nan
        ok = (not ins) and (e <= tol)
        if ok:
            if run_start[bi] != run_start[bi]:
                run_start[bi] = t
        else:
            run_start[bi] = np.nan
        rs = run_start[bi]
        if ok and t_exit[bi] == t_exit[bi] and reconf[bi] != reconf[bi] and (t - rs >= hold - 1e-9):
            reconf[bi] = rs - t_exit[bi]
        if e <= tol:
            if formed_start[bi] != formed_start[bi]:
                formed_start[bi] = t
        else:
            formed_start[bi] = np.nan
        # stalls
        far = leader_far[bi]
        cnt = 0
        for k in range(na):
            slow = (speed_all[bi, k] < stall_speed) and far
            if slow:
                stall_timer[bi, k] = stall_timer[bi, k] + dt
            else:
                stall_timer[bi, k] = 0.0
            counted = stall_counted[bi, k] and slow
            new = slow and (stall_timer[bi, k] >= stall_time - 1e-9) and not counted
            if new:
                cnt += 1
            stall_counted[bi, k] = counted or new
        stalls[bi] += cnt
        # safety
        if collided[bi]:
            collisions[bi] += 1
        if nm:
            mn = clearance[bi, 0, 0]
            for n in range(nc):
                for j in range(nm):
                    mn = _nmin(mn, clearance[bi, n, j])
            min_clear[bi] = _nmin(min_clear[bi], mn)
        if npairs:
            mn = pairs[bi, 0]
            for k in range(npairs):
                q = pairs[bi, k]
                mn = _nmin(mn, q)
                pair_sum[bi, k] += q
                pair_min[bi, k] = _nmin(pair_min[bi, k], q)
                pair_max[bi, k] = _nmax(pair_max[bi, k], q)
            min_sep[bi] = _nmin(min_sep[bi], mn)
        # smoothness
        hs = 0.0
        ps = 0.0
        rc = 0
        ef = 0.0
        bk = 0.0
        for n in range(nn):
            both = moving[bi, n] and prev_moving[bi, n]
            if both:
                x = beta[bi, n] - prev_beta[bi, n]
                if not (x > -math.pi and x <= math.pi):  # wrapped to (-pi, pi] (NaN stays NaN)
                    x = math.atan2(math.sin(x), math.cos(x))
                db = x / dt
                da = (alpha[bi, n] - prev_alpha[bi, n]) / dt
                hs_n = db * db
                ps_n = da * da
                rc += 1
            else:
                hs_n = 0.0
                ps_n = 0.0
            if n == 0:
                hs = hs_n
                ps = ps_n
            else:
                hs = hs + hs_n
                ps = ps + ps_n
            prev_alpha[bi, n] = alpha[bi, n]
            prev_beta[bi, n] = beta[bi, n]
            prev_moving[bi, n] = moving[bi, n]
            m2 = mu[bi, n, 0] * mu[bi, n, 0] + mu[bi, n, 1] * mu[bi, n, 1] + mu[bi, n, 2] * mu[bi, n, 2]
            ab = abs(bank[bi, n])
            if n == 0:
                ef = m2
                bk = ab
            else:
                ef = ef + m2
                bk = _nmax(bk, ab)
        heading_sq[bi] += hs
        pitch_sq[bi] += ps
        rate_count[bi] += rc
        effort[bi] += ef / nn * dt
        max_bank[bi] = _nmax(max_bank[bi], bk)


# ----------------------------------------------------------------------------- observations
@_jit
def _sort_less(x, y):
    """numpy's sort order: NaN after everything (inf included)."""
    return x < y or (y != y and x == x)


@_jit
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


@_jit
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


@_jit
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


@_jit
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


@_jit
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


@_jit
def leader_force(pl, vl, pt, vt, k_t, k_m, d, out, lean):
    """laws.leader_force for pl, vl ``(B, 1, 3)``, pt, vt ``(B, 3)`` into out ``(B, 1, 3)``; its
    attraction F_a into ``lean``."""
    mkt = -k_t
    mkm = -k_m
    for bi in range(pl.shape[0]):
        ex = pl[bi, 0, 0] - pt[bi, 0]
        ey = pl[bi, 0, 1] - pt[bi, 1]
        ez = pl[bi, 0, 2] - pt[bi, 2]
        dlt = math.sqrt(ex * ex + ey * ey + ez * ez)
        scale = 1.0
        if dlt >= d:
            scale = d / _nmax(dlt, _EPS)
        fax = mkt * ex * scale
        fay = mkt * ey * scale
        faz = mkt * ez * scale
        lean[bi, 0, 0] = fax
        lean[bi, 0, 1] = fay
        lean[bi, 0, 2] = faz
        out[bi, 0, 0] = fax + mkm * (vl[bi, 0, 0] - vt[bi, 0])
        out[bi, 0, 1] = fay + mkm * (vl[bi, 0, 1] - vt[bi, 1])
        out[bi, 0, 2] = faz + mkm * (vl[bi, 0, 2] - vt[bi, 2])


@_jit
def leader_control(pl, vl, pt, vt, k_t, k_m, d, center, ax, bx, active, under, latch, delta0, k_o, k_n, vortex,
                   floor, r_drone, floor_length, min_speed, d0sq, undamped_sense, f_tmp, lean_tmp, mu, latch_out,
                   inside):
    """laws.leader_control: leader_force then avoidance (sense from F_a where ``undamped_sense``,
    else from F_l), on ``(B, 1, ·)`` views."""
    leader_force(pl, vl, pt, vt, k_t, k_m, d, f_tmp, lean_tmp)
    avoidance(pl, vl, f_tmp, lean_tmp if undamped_sense else f_tmp, center, ax, bx, active, under, latch, delta0, k_o, k_n, vortex, floor, r_drone,
              floor_length, min_speed, d0sq, mu, latch_out, inside)


# ----------------------------------------------------------------------------- core step (fused)
@_jit
def _np_sum(a, n):
    """numpy's add.reduce of a contiguous a[:n] (n <= 128): 8-way unrolled pairwise sum, then the
    remainder in order; below 8 elements a plain loop."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0 = a[0]
    r1 = a[1]
    r2 = a[2]
    r3 = a[3]
    r4 = a[4]
    r5 = a[5]
    r6 = a[6]
    r7 = a[7]
    i = 8
    while i < n - (n % 8):
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@_jit
def planar_error(pos, lpos, t2, ss, out):
    """metrics.formation_error for a planar template (t2 ``(N, 2)``, ss = Σ template²) of the
    followers relative to the leader, into out ``(B,)``."""
    nb = pos.shape[0]
    nn = pos.shape[1]
    rel = np.empty((1, nn, 3))
    sq = np.empty(3 * nn)
    for bi in range(nb):
        for k in range(nn):
            for c in range(3):
                x = pos[bi, k, c] - lpos[bi, c]
                rel[0, k, c] = x
                sq[3 * k + c] = x * x
        xx = _np_sum(sq, 3 * nn)
        best = _planar_best_lane(rel, 0, t2)
        out[bi] = math.sqrt(_nmax(xx + ss - 2 * best, 0.0) / nn)


@_jit
def step_measure(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                 mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit, inside,
                 alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal):
    """FormationCore.step's measurements after the transition, in one call: collisions (the
    clearance as its lane minimum ``dmin`` ``(B,)``, collisions_min), the influence-region test,
    flight angles and aircraft mapping of the followers, the speeds of all agents, the leader's
    distance to the target, leader_far and moving; with ``planar`` also the formation error
    (planar_error)."""
    if planar:
        planar_error(pos, lpos, t2, ss, error)
    collisions_min(pos, center, radius, height, active, r_drone, floor, dmin, pairs, hit)
    inside_any(pos, lpos, center, ax, bx, active, delta0, inside)
    nb = pos.shape[0]
    nn = pos.shape[1]
    flight3(vel, mu, mass, gravity, drag_coeff, alpha, beta, speed, bank, lift, thrust)
    for bi in range(nb):
        for n in range(nn):
            s = speed[bi, n]
            speed_all[bi, n] = s
            moving[bi, n] = s >= stall_speed
        vx = lvel[bi, 0]
        vy = lvel[bi, 1]
        vz = lvel[bi, 2]
        speed_all[bi, nn] = math.sqrt(vx * vx + vy * vy + vz * vz)
        ex = lpos[bi, 0] - tpos[bi, 0]
        ey = lpos[bi, 1] - tpos[bi, 1]
        ez = lpos[bi, 2] - tpos[bi, 2]
        dg = math.sqrt(ex * ex + ey * ey + ez * ez)
        d_goal[bi] = dg
        leader_far[bi] = dg > goal_radius

@_jit
def step_tail(lpos, goal_pos, prev_lpos, prev_tpos, d_goal, time, goal_time, step, horizon_steps, hit, n_collisions,
              formed_start, hold_time, tol, error, goal_radius, v_dt, w_formation, w_collision, w_progress, w_effort,
              w_residual, mu, a_max, residual, has_residual, acc_success, time_to_goal, success, terminated,
              truncated, reward):
    """FormationCore.step's success / termination logic, MetricsAccumulator.mark_success and
    core.shaped_reward, in one call."""
    nb = mu.shape[0]
    nn = mu.shape[1]
    mwf = -w_formation
    mwe = -w_effort
    for bi in range(nb):
        gx = lpos[bi, 0] - goal_pos[bi, 0]
        gy = lpos[bi, 1] - goal_pos[bi, 1]
        gz = lpos[bi, 2] - goal_pos[bi, 2]
        near_goal = math.sqrt(gx * gx + gy * gy + gz * gz) < goal_radius
        t = time[bi]
        h = hit[bi]
        clean = (not h) and n_collisions[bi] == 0 and near_goal and (t >= goal_time[bi] - 1e-9)
        at_horizon = step[bi] >= horizon_steps
        fs = formed_start[bi]
        formed_for = 0.0 if fs != fs else t - fs
        held = formed_for >= hold_time - 1e-9
        e = error[bi]
        ok = clean and (held or (at_horizon and (e <= tol)))
        success[bi] = ok
        if ok and not acc_success[bi]:
            time_to_goal[bi] = t
        acc_success[bi] = acc_success[bi] or ok
        term = h or ok
        terminated[bi] = term
        truncated[bi] = at_horizon and not term
        px = prev_lpos[bi, 0] - prev_tpos[bi, 0]
        py = prev_lpos[bi, 1] - prev_tpos[bi, 1]
        pz = prev_lpos[bi, 2] - prev_tpos[bi, 2]
        progress = (math.sqrt(px * px + py * py + pz * pz) - d_goal[bi]) / v_dt
        coll = 1.0 if h else 0.0
        shared = mwf * e - w_collision * coll + w_progress * progress
        for n in range(nn):
            a0 = mu[bi, n, 0] / a_max
            a1 = mu[bi, n, 1] / a_max
            a2 = mu[bi, n, 2] / a_max
            own = mwe * (a0 * a0 + a1 * a1 + a2 * a2)
            if has_residual:
                r0 = residual[bi, n, 0]
                r1 = residual[bi, n, 1]
                r2 = residual[bi, n, 2]
                own = own - w_residual * (r0 * r0 + r1 * r1 + r2 * r2)
            reward[bi, n] = shared + own


@_jit
def step_finish(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit, inside,
                alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal,
                dt, time, pos_prev, lpos_prev, clearance, m_tol, m_hold, m_stall_speed, stall_time, path, leader_path, err_sum,
                err_max, err_last, steps, time_acc, t_exit, run_start, formed_start, reconf, stall_timer,
                stall_counted, stalls, collisions, min_clear, min_sep, pair_sum, pair_min, pair_max, heading_sq,
                pitch_sq, rate_count, prev_alpha, prev_beta, prev_moving, effort, max_bank,
                goal_pos, tpos_prev, goal_time, step, horizon_steps, hold_time, tol, t_goal_radius, v_dt,
                w_formation,
                w_collision, w_progress, w_effort, w_residual, a_max, residual, has_residual, acc_success,
                time_to_goal, success, terminated, truncated, reward):
    """FormationCore.step after the transition in one call: :func:`step_measure`, then
    :func:`metrics_update` (the accumulator's arrays; ``clearance`` is the view of ``dmin`` that
    step_measure's caller gives it), then :func:`step_tail`, on the same arrays in the same order
    as the three separate calls (which cost more to enter at small B than they compute)."""
    step_measure(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                 mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit,
                 inside, alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal)
    metrics_update(dt, time, pos_prev, pos, lpos_prev, lpos, speed_all, leader_far, error, inside, hit, clearance,
                   pairs, alpha, beta, moving, mu, bank, m_tol, m_hold, m_stall_speed, stall_time, path, leader_path,
                   err_sum, err_max, err_last, steps, time_acc, t_exit, run_start, formed_start, reconf,
                   stall_timer, stall_counted, stalls, collisions, min_clear, min_sep, pair_sum, pair_min, pair_max,
                   heading_sq, pitch_sq, rate_count, prev_alpha, prev_beta, prev_moving, effort, max_bank)
    step_tail(lpos, goal_pos, lpos_prev, tpos_prev, d_goal, time, goal_time, step, horizon_steps, hit, collisions,
              formed_start, hold_time, tol, error, t_goal_radius, v_dt, w_formation, w_collision, w_progress,
              w_effort, w_residual, mu, a_max, residual, has_residual, acc_success, time_to_goal, success,
              terminated, truncated, reward)


@_jit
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


@_jit
def advance(pos, vel, facc, lpos, lvel, lacc, dt, a_max, v_max, substeps, time, step, center, ovel, kind, start,
            velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed, pos_o, vel_o, mu_o,
            lpos_o, lvel_o, lmu_o, time_o, step_o, center_o, tpos, tvel, move):
    """core.transition after the leader's controller, in one call: integrate followers and leader,
    advance time, step and obstacles, and evaluate the target at the new time. With ``move``
    False ``center_o`` is not written (the caller knows center + ovel·dt == center bit for bit:
    every ovel is ±0, dt finite, no centre is −0.0 or NaN)."""
    _integrate_rows(pos, vel, facc, dt, a_max, v_max, substeps, pos_o, vel_o, mu_o)
    integrate(lpos, lvel, lacc, dt, a_max, v_max, substeps, lpos_o, lvel_o, lmu_o)
    for bi in range(time.shape[0]):
        time_o[bi] = time[bi] + dt
        step_o[bi] = step[bi] + 1
        if move:
            for j in range(center.shape[1]):
                for c in range(3):
                    center_o[bi, j, c] = center[bi, j, c] + ovel[bi, j, c] * dt
    target_state(kind, start, velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed, time_o,
                 tpos, tvel)


@_jit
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
        q = limit / _nmax(n, _EPS)
        scale = q if q < 1.0 else 1.0
    else:
        scale = limit / _nmax(n, _EPS) if n > limit else 1.0
    return a * scale, b * scale, c * scale


@_jit
def clip_norm(x, limit, out):
    """laws.clip_norm on ``(K, 3)`` rows."""
    for k in range(x.shape[0]):
        out[k, 0], out[k, 1], out[k, 2] = _clip_row(x, k, limit)


@_jit
def clip_norm_over(x, limit, out):
    """laws.normalised on ``(K, 3)`` rows: :func:`clip_norm`, then each component divided by
    ``limit`` (the same two roundings as clip_norm followed by ``/= limit``)."""
    for k in range(x.shape[0]):
        a, b, c = _clip_row(x, k, limit)
        out[k, 0] = a / limit
        out[k, 1] = b / limit
        out[k, 2] = c / limit


# ----------------------------------------------------------------------------- formation error, N > 6 (ICP)
@_jit
def _assign(cost, n, u, v, p, way, minv, used, free, col):
    """An exact minimum-cost assignment of the square ``cost[:n, :n]`` (rows to columns) into
    ``col[row]``, as metrics._assignments: where every row's first minimum lies in a different
    column, that is optimal (it attains the lower bound Σ_n min_m c_nm) and is returned as is.
    Otherwise the Hungarian method (successive shortest augmenting paths with potentials, the
    Jonker–Volgenant form, O(n³)) starts from the row reduction u_i = min_m c_im, v = 0 and the
    rows that got their minimum's column first, and augments the others. The work arrays have
    length n + 1 (1-based, ``p[column]`` = row, 0 = free); ``free`` length n. False where no
    augmenting path is found (non-finite costs)."""
    inf = np.inf
    for j in range(n + 1):
        p[j] = 0
        v[j] = 0.0
    nfree = 0
    for i in range(n):
        m = 0
        best = cost[i, 0]
        for j in range(1, n):
            if cost[i, j] < best:
                best = cost[i, j]
                m = j
        col[i] = m
        u[i + 1] = best
        if p[m + 1] == 0:
            p[m + 1] = i + 1
            free[i] = False
        else:
            free[i] = True
            nfree += 1
    if nfree == 0:
        return True
    for i in range(1, n + 1):
        if not free[i - 1]:
            continue
        p[0] = i
        j0 = 0
        for j in range(n + 1):
            minv[j] = inf
            used[j] = False
        while True:
            used[j0] = True
            i0 = p[j0]
            delta = inf
            j1 = 0
            ui0 = u[i0]
            for j in range(1, n + 1):
                if not used[j]:
                    cur = cost[i0 - 1, j - 1] - ui0 - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            if j1 == 0:
                return False
            for j in range(n + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    for j in range(1, n + 1):
        col[p[j] - 1] = j - 1
    return True


@_jit
def _kabsch_lapack(h, rot):
    """metrics._kabsch_score with LAPACK's SVD (the degenerate cases of :func:`_kabsch`)."""
    uu, sv, vt = np.linalg.svd(h)
    det = (uu[0, 0] * (uu[1, 1] * uu[2, 2] - uu[1, 2] * uu[2, 1])
           - uu[0, 1] * (uu[1, 0] * uu[2, 2] - uu[1, 2] * uu[2, 0])
           + uu[0, 2] * (uu[1, 0] * uu[2, 1] - uu[1, 1] * uu[2, 0]))
    det *= (vt[0, 0] * (vt[1, 1] * vt[2, 2] - vt[1, 2] * vt[2, 1])
            - vt[0, 1] * (vt[1, 0] * vt[2, 2] - vt[1, 2] * vt[2, 0])
            + vt[0, 2] * (vt[1, 0] * vt[2, 1] - vt[1, 1] * vt[2, 0]))
    d = 1.0 if det >= 0 else -1.0
    for a in range(3):
        for c in range(3):
            rot[a, c] = uu[a, 0] * vt[0, c] + uu[a, 1] * vt[1, c] + d * uu[a, 2] * vt[2, c]
    return sv[0] + sv[1] + d * sv[2]


@_jit
def _kabsch(h, w, vv, rot):
    """max over proper rotations R of tr(RᵀH) = σ1 + σ2 + d σ3 (d = sign det H) and its R = U diag(1, 1, d) Vᵀ,
    for the 3×3 ``h``, into ``rot``; returns the score. One-sided (Hestenes) Jacobi SVD: plane
    rotations V orthogonalise the columns of W = H V to 1e-15, so σ_k = |w_k| to ~1e-16 |H|.
    The optimum is assembled from the two largest singular pairs, u3 = u1 × u2 and v3 = v1 × v2
    (the proper-rotation fix), with the third term u3·(H v3) = d σ3. Where σ2 <= 1e-8 σ1 (the
    normalised u2 would lose accuracy) LAPACK's SVD is used instead (:func:`_kabsch_lapack`).
    ``w`` and ``vv`` are 3×3 work arrays."""
    for a in range(3):
        for c in range(3):
            w[a, c] = h[a, c]
            vv[a, c] = 1.0 if a == c else 0.0
    for _sweep in range(40):
        rotated = False
        for pq in range(3):
            if pq == 0:
                ip, iq = 0, 1
            elif pq == 1:
                ip, iq = 0, 2
            else:
                ip, iq = 1, 2
            al = w[0, ip] * w[0, ip] + w[1, ip] * w[1, ip] + w[2, ip] * w[2, ip]
            be = w[0, iq] * w[0, iq] + w[1, iq] * w[1, iq] + w[2, iq] * w[2, iq]
            ga = w[0, ip] * w[0, iq] + w[1, ip] * w[1, iq] + w[2, ip] * w[2, iq]
            if ga == 0.0 or abs(ga) <= 1e-15 * math.sqrt(al * be):
                continue
            rotated = True
            zeta = (be - al) / (2.0 * ga)
            if abs(zeta) > 1e150:
                t = 0.5 / zeta
            else:
                t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
            cs = 1.0 / math.sqrt(1.0 + t * t)
            sn = cs * t
            for k in range(3):
                xp = w[k, ip]
                xq = w[k, iq]
                w[k, ip] = cs * xp - sn * xq
                w[k, iq] = sn * xp + cs * xq
                yp = vv[k, ip]
                yq = vv[k, iq]
                vv[k, ip] = cs * yp - sn * yq
                vv[k, iq] = sn * yp + cs * yq
        if not rotated:
            break
    s0 = math.sqrt(w[0, 0] * w[0, 0] + w[1, 0] * w[1, 0] + w[2, 0] * w[2, 0])
    s1 = math.sqrt(w[0, 1] * w[0, 1] + w[1, 1] * w[1, 1] + w[2, 1] * w[2, 1])
    s2 = math.sqrt(w[0, 2] * w[0, 2] + w[1, 2] * w[1, 2] + w[2, 2] * w[2, 2])
    # the two largest (first index on ties)
    if s0 >= s1 and s0 >= s2:
        i1 = 0
        i2 = 1 if s1 >= s2 else 2
    elif s1 >= s2:
        i1 = 1
        i2 = 0 if s0 >= s2 else 2
    else:
        i1 = 2
        i2 = 0 if s0 >= s1 else 1
    sa = s0 if i1 == 0 else (s1 if i1 == 1 else s2)
    sb = s0 if i2 == 0 else (s1 if i2 == 1 else s2)
    if not (sb > 1e-8 * sa):
        return _kabsch_lapack(h, rot)
    u1x = w[0, i1] / sa
    u1y = w[1, i1] / sa
    u1z = w[2, i1] / sa
    u2x = w[0, i2] / sb
    u2y = w[1, i2] / sb
    u2z = w[2, i2] / sb
    u3x = u1y * u2z - u1z * u2y
    u3y = u1z * u2x - u1x * u2z
    u3z = u1x * u2y - u1y * u2x
    v1x = vv[0, i1]
    v1y = vv[1, i1]
    v1z = vv[2, i1]
    v2x = vv[0, i2]
    v2y = vv[1, i2]
    v2z = vv[2, i2]
    v3x = v1y * v2z - v1z * v2y
    v3y = v1z * v2x - v1x * v2z
    v3z = v1x * v2y - v1y * v2x
    rot[0, 0] = u1x * v1x + u2x * v2x + u3x * v3x
    rot[0, 1] = u1x * v1y + u2x * v2y + u3x * v3y
    rot[0, 2] = u1x * v1z + u2x * v2z + u3x * v3z
    rot[1, 0] = u1y * v1x + u2y * v2x + u3y * v3x
    rot[1, 1] = u1y * v1y + u2y * v2y + u3y * v3y
    rot[1, 2] = u1y * v1z + u2y * v2z + u3y * v3z
    rot[2, 0] = u1z * v1x + u2z * v2x + u3z * v3x
    rot[2, 1] = u1z * v1y + u2z * v2y + u3z * v3y
    rot[2, 2] = u1z * v1z + u2z * v2z + u3z * v3z
    hv0 = h[0, 0] * v3x + h[0, 1] * v3y + h[0, 2] * v3z
    hv1 = h[1, 0] * v3x + h[1, 1] * v3y + h[1, 2] * v3z
    hv2 = h[2, 0] * v3x + h[2, 1] * v3y + h[2, 2] * v3z
    return sa + sb + (u3x * hv0 + u3y * hv1 + u3z * hv2)


@_jit
def icp_best(rel, template, prev_rot, restarts, do_restart, best_out, rot_out):
    """metrics._icp_best_reference per lane: max over rotations R and assignments π of
    Σ_n x_n·(R s_π(n)) for ``rel`` ``(B, N, 3)`` and ``template`` ``(N, 3)``, by ICP from
    ``prev_rot[b]`` (and, with ``do_restart``, from each of ``restarts`` ``(K, 3, 3)``): at most 6
    rounds per start of {optimal assignment (:func:`_assign`) of the rotated template slots to
    the drones by squared distance, then :func:`_kabsch`}, a start stopping when its score stops
    improving by more than 1e-12; the best score and its rotation go to ``best_out`` ``(B,)``
    and ``rot_out`` ``(B, 3, 3)``.

    Returns False (outputs then incomplete) where a lane has a non-finite or huge (> 1e100)
    offset or the assignment fails; the caller then runs the numpy/scipy code."""
    nb = rel.shape[0]
    n = rel.shape[1]
    nr = restarts.shape[0] if do_restart else 0
    half_sq = np.empty(n)
    for m in range(n):
        half_sq[m] = 0.5 * (template[m, 0] * template[m, 0] + template[m, 1] * template[m, 1]
                            + template[m, 2] * template[m, 2])
    cost = np.empty((n, n))
    col = np.empty(n, dtype=np.int64)
    pcol = np.empty(n, dtype=np.int64)
    u = np.empty(n + 1)
    v = np.empty(n + 1)
    p = np.empty(n + 1, dtype=np.int64)
    way = np.empty(n + 1, dtype=np.int64)
    minv = np.empty(n + 1)
    used = np.empty(n + 1, dtype=np.bool_)
    taken = np.empty(n, dtype=np.bool_)
    h = np.empty((3, 3))
    w = np.empty((3, 3))
    vv = np.empty((3, 3))
    rot = np.empty((3, 3))
    brot = np.empty((3, 3))
    for bi in range(nb):
        x = rel[bi]
        for k in range(n):
            for c in range(3):
                if not (abs(x[k, c]) <= 1e100):
                    return False
        best = -np.inf
        for a in range(3):
            for c in range(3):
                brot[a, c] = prev_rot[bi, a, c]
        for si in range(1 + nr):
            for a in range(3):
                for c in range(3):
                    rot[a, c] = prev_rot[bi, a, c] if si == 0 else restarts[si - 1, a, c]
            score = -np.inf
            for _round in range(6):
                # cost[n, m] = (|x_n - R s_m|² - |x_n|²) / 2 = |s_m|²/2 - (Rᵀx_n)·s_m: the squared
                # distance less a per-row constant, so the same row minima and optimal assignments
                for k in range(n):
                    x0 = x[k, 0]
                    x1 = x[k, 1]
                    x2 = x[k, 2]
                    y0 = rot[0, 0] * x0 + rot[1, 0] * x1 + rot[2, 0] * x2
                    y1 = rot[0, 1] * x0 + rot[1, 1] * x1 + rot[2, 1] * x2
                    y2 = rot[0, 2] * x0 + rot[1, 2] * x1 + rot[2, 2] * x2
                    for m in range(n):
                        cost[k, m] = half_sq[m] - (y0 * template[m, 0] + y1 * template[m, 1] + y2 * template[m, 2])
                if not _assign(cost, n, u, v, p, way, minv, used, taken, col):
                    return False
                if _round > 0:
                    same = True
                    for k in range(n):
                        if col[k] != pcol[k]:
                            same = False
                            break
                    if same:
                        # the same assignment gives the same H, hence (bit for bit) the same
                        # score and rotation: the round cannot improve, the start stops
                        break
                for k in range(n):
                    pcol[k] = col[k]
                # h = xᵀ template[col]
                for a in range(3):
                    for c in range(3):
                        acc = 0.0
                        for k in range(n):
                            acc += x[k, a] * template[col[k], c]
                        h[a, c] = acc
                new_score = _kabsch(h, w, vv, rot)
                if new_score <= score + 1e-12:
                    if new_score > score:
                        score = new_score
                    break
                score = new_score
            if score > best:
                best = score
                for a in range(3):
                    for c in range(3):
                        brot[a, c] = rot[a, c]
        best_out[bi] = best
        for a in range(3):
            for c in range(3):
                rot_out[bi, a, c] = brot[a, c]
    return True


# ----------------------------------------------------------------------------- parallel forms
@_pjit
def avoidance_par(p, v, f, lean, center, ax, bx, active, under, latch, delta0, k_o, k_n, vortex, floor, r_drone,
                  floor_length, min_speed, d0sq, mu, latch_out, inside, nt):
    """:func:`avoidance` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = p.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        avoidance(p[lo:hi], v[lo:hi], f[lo:hi], lean[lo:hi], center[lo:hi], ax[lo:hi], bx[lo:hi], active[lo:hi],
                  under[lo:hi], latch[lo:hi], delta0, k_o, k_n, vortex, floor, r_drone, floor_length, min_speed,
                  d0sq, mu[lo:hi], latch_out[lo:hi], inside[lo:hi])


_PARALLEL[avoidance] = avoidance_par


@_pjit
def follower_force_par(p, v, pl, vl, k_s, ra2, att_max, k_r, k_v, out, lean, nt):
    """:func:`follower_force` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = p.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        follower_force(p[lo:hi], v[lo:hi], pl[lo:hi], vl[lo:hi], k_s, ra2, att_max, k_r, k_v, out[lo:hi],
                       lean[lo:hi])


_PARALLEL[follower_force] = follower_force_par


@_pjit
def leader_control_par(pl, vl, pt, vt, k_t, k_m, d, center, ax, bx, active, under, latch, delta0, k_o, k_n, vortex,
                       floor, r_drone, floor_length, min_speed, d0sq, undamped_sense, f_tmp, lean_tmp, mu,
                       latch_out, inside, nt):
    """:func:`leader_control` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pl.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        leader_control(pl[lo:hi], vl[lo:hi], pt[lo:hi], vt[lo:hi], k_t, k_m, d, center[lo:hi], ax[lo:hi],
                       bx[lo:hi], active[lo:hi], under[lo:hi], latch[lo:hi], delta0, k_o, k_n, vortex, floor,
                       r_drone, floor_length, min_speed, d0sq, undamped_sense, f_tmp[lo:hi], lean_tmp[lo:hi],
                       mu[lo:hi], latch_out[lo:hi], inside[lo:hi])


_PARALLEL[leader_control] = leader_control_par


@_pjit
def advance_par(pos, vel, facc, lpos, lvel, lacc, dt, a_max, v_max, substeps, time, step, center, ovel, kind,
                start, velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed, pos_o, vel_o,
                mu_o, lpos_o, lvel_o, lmu_o, time_o, step_o, center_o, tpos, tvel, move, nt):
    """:func:`advance` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pos.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        advance(pos[lo:hi], vel[lo:hi], facc[lo:hi], lpos[lo:hi], lvel[lo:hi], lacc[lo:hi], dt, a_max, v_max,
                substeps, time[lo:hi], step[lo:hi], center[lo:hi], ovel[lo:hi], kind[lo:hi], start[lo:hi],
                velocity[lo:hi], amplitude[lo:hi], omega[lo:hi], radius[lo:hi], phase[lo:hi], motion_time[lo:hi],
                points[lo:hi], arclen[lo:hi], speed[lo:hi], pos_o[lo:hi], vel_o[lo:hi], mu_o[lo:hi], lpos_o[lo:hi],
                lvel_o[lo:hi], lmu_o[lo:hi], time_o[lo:hi], step_o[lo:hi], center_o[lo:hi], tpos[lo:hi],
                tvel[lo:hi], move)


_PARALLEL[advance] = advance_par


@_pjit
def metrics_update_par(dt, time, pos_prev, pos, leader_prev, leader, speed_all, leader_far, error, inside_any,
                       collided, clearance, pairs, alpha, beta, moving, mu, bank, tol, hold, stall_speed,
                       stall_time, path, leader_path, err_sum, err_max, err_last, steps, time_acc, t_exit,
                       run_start, formed_start, reconf, stall_timer, stall_counted, stalls, collisions, min_clear,
                       min_sep, pair_sum, pair_min, pair_max, heading_sq, pitch_sq, rate_count, prev_alpha,
                       prev_beta, prev_moving, effort, max_bank, nt):
    """:func:`metrics_update` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = time.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        metrics_update(dt, time[lo:hi], pos_prev[lo:hi], pos[lo:hi], leader_prev[lo:hi], leader[lo:hi],
                       speed_all[lo:hi], leader_far[lo:hi], error[lo:hi], inside_any[lo:hi], collided[lo:hi],
                       clearance[lo:hi], pairs[lo:hi], alpha[lo:hi], beta[lo:hi], moving[lo:hi], mu[lo:hi],
                       bank[lo:hi], tol, hold, stall_speed, stall_time, path[lo:hi], leader_path[lo:hi],
                       err_sum[lo:hi], err_max[lo:hi], err_last[lo:hi], steps[lo:hi], time_acc[lo:hi],
                       t_exit[lo:hi], run_start[lo:hi], formed_start[lo:hi], reconf[lo:hi], stall_timer[lo:hi],
                       stall_counted[lo:hi], stalls[lo:hi], collisions[lo:hi], min_clear[lo:hi], min_sep[lo:hi],
                       pair_sum[lo:hi], pair_min[lo:hi], pair_max[lo:hi], heading_sq[lo:hi], pitch_sq[lo:hi],
                       rate_count[lo:hi], prev_alpha[lo:hi], prev_beta[lo:hi], prev_moving[lo:hi], effort[lo:hi],
                       max_bank[lo:hi])


_PARALLEL[metrics_update] = metrics_update_par


@_pjit
def observe_followers_par(pos, vel, lpos, lvel, tpos, center, radius, height, ax, bx, active, s, vm, kobs, out, nt):
    """:func:`observe_followers` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pos.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        observe_followers(pos[lo:hi], vel[lo:hi], lpos[lo:hi], lvel[lo:hi], tpos[lo:hi], center[lo:hi],
                          radius[lo:hi], height[lo:hi], ax[lo:hi], bx[lo:hi], active[lo:hi], s, vm, kobs,
                          out[lo:hi])


_PARALLEL[observe_followers] = observe_followers_par


@_pjit
def icp_best_par(rel, template, prev_rot, restarts, do_restart, best_out, rot_out, nt):
    """:func:`icp_best` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = rel.shape[0]
    ok = np.ones(nt, dtype=np.bool_)
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        ok[c] = icp_best(rel[lo:hi], template, prev_rot[lo:hi], restarts, do_restart, best_out[lo:hi],
                         rot_out[lo:hi])
    return ok.all()


_PARALLEL[icp_best] = icp_best_par


@_pjit
def clip_norm_over_par(x, limit, out, nt):
    """:func:`clip_norm_over` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = x.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        clip_norm_over(x[lo:hi], limit, out[lo:hi])


_PARALLEL[clip_norm_over] = clip_norm_over_par


@_pjit
def step_finish_par(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                    mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit,
                    inside, alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal, dt,
                    time, pos_prev, lpos_prev, clearance, m_tol, m_hold, m_stall_speed, stall_time, path,
                    leader_path, err_sum, err_max, err_last, steps, time_acc, t_exit, run_start, formed_start,
                    reconf, stall_timer, stall_counted, stalls, collisions, min_clear, min_sep, pair_sum, pair_min,
                    pair_max, heading_sq, pitch_sq, rate_count, prev_alpha, prev_beta, prev_moving, effort,
                    max_bank, goal_pos, tpos_prev, goal_time, step, horizon_steps, hold_time, tol, t_goal_radius,
                    v_dt, w_formation, w_collision, w_progress, w_effort, w_residual, a_max, residual,
                    has_residual, acc_success, time_to_goal, success, terminated, truncated, reward, nt):
    """:func:`step_finish` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pos.shape[0]
    for c in _prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        step_finish(pos[lo:hi], vel[lo:hi], mu[lo:hi], lpos[lo:hi], lvel[lo:hi], tpos[lo:hi], center[lo:hi],
                    radius[lo:hi], height[lo:hi], ax[lo:hi], bx[lo:hi], active[lo:hi], r_drone, floor, delta0,
                    mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error[lo:hi], dmin[lo:hi],
                    pairs[lo:hi], hit[lo:hi], inside[lo:hi], alpha[lo:hi], beta[lo:hi], speed[lo:hi], bank[lo:hi],
                    lift[lo:hi], thrust[lo:hi], speed_all[lo:hi], leader_far[lo:hi], moving[lo:hi], d_goal[lo:hi],
                    dt, time[lo:hi], pos_prev[lo:hi], lpos_prev[lo:hi], clearance[lo:hi], m_tol, m_hold,
                    m_stall_speed, stall_time, path[lo:hi], leader_path[lo:hi], err_sum[lo:hi], err_max[lo:hi],
                    err_last[lo:hi], steps[lo:hi], time_acc[lo:hi], t_exit[lo:hi], run_start[lo:hi],
                    formed_start[lo:hi], reconf[lo:hi], stall_timer[lo:hi], stall_counted[lo:hi], stalls[lo:hi],
                    collisions[lo:hi], min_clear[lo:hi], min_sep[lo:hi], pair_sum[lo:hi], pair_min[lo:hi],
                    pair_max[lo:hi], heading_sq[lo:hi], pitch_sq[lo:hi], rate_count[lo:hi], prev_alpha[lo:hi],
                    prev_beta[lo:hi], prev_moving[lo:hi], effort[lo:hi], max_bank[lo:hi], goal_pos[lo:hi],
                    tpos_prev[lo:hi], goal_time[lo:hi], step[lo:hi], horizon_steps, hold_time, tol, t_goal_radius,
                    v_dt, w_formation, w_collision, w_progress, w_effort, w_residual, a_max, residual[lo:hi],
                    has_residual, acc_success[lo:hi], time_to_goal[lo:hi],
                    success[lo:hi], terminated[lo:hi], truncated[lo:hi], reward[lo:hi])


_PARALLEL[step_finish] = step_finish_par
