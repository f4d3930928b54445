"""The formation error's fit (:func:`vapf_env.metrics.best_fit`) as numba kernels: the planar
closed form, and for N > 6 the ICP with an exact Hungarian assignment and a Jacobi 3×3 SVD
(Kabsch)."""

from __future__ import annotations

import math

import numpy as np

from ..metrics import RESTART_ROTATIONS
from . import PARALLEL, chunk, jit, jit_inline, launch, nmax, pjit, prange, span


@jit_inline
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
    det = nmax(a00 * a11 - a01 * a01, 0.0)
    return math.sqrt(nmax(a00 + a11 + 2 * math.sqrt(det), 0.0))


@jit
def planar_best(rel, t2, out):
    """max_R tr(RᵀG) = σ1 + σ2 of G = Σ_n x_n t2_nᵀ for a planar template."""
    for bi in range(rel.shape[0]):
        out[bi] = _planar_best_lane(rel, bi, t2)


@jit_inline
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


@jit
def planar_error(pos, lpos, t2, ss, out, lanes):
    """metrics.formation_error for a planar template (t2 ``(N, 2)``, ss = Σ template²) of the
    followers ``pos`` ``(B, N, 3)`` relative to the leader ``lpos`` ``(B, 3)``, on the lanes ``lanes``,
    into out ``(B,)``."""
    nn = pos.shape[1]
    rel = np.empty((1, nn, 3))
    sq = np.empty(3 * nn)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for k in range(nn):
            for c in range(3):
                x = pos[bi, k, c] - lpos[bi, c]
                rel[0, k, c] = x
                sq[3 * k + c] = x * x
        xx = _np_sum(sq, 3 * nn)
        best = _planar_best_lane(rel, 0, t2)
        out[bi] = math.sqrt(nmax(xx + ss - 2 * best, 0.0) / nn)


@jit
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


@jit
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


@jit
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


@jit
def icp_best(rel, template, prev_rot, restarts, do_restart, best_out, rot_out, lanes):
    """metrics._icp_best_reference per lane: max over rotations R and assignments π of
    Σ_n x_n·(R s_π(n)) for ``rel`` ``(B, N, 3)`` and ``template`` ``(N, 3)``, by ICP from
    ``prev_rot[b]`` (and, with ``do_restart``, from each of ``restarts`` ``(K, 3, 3)``): at most 6
    rounds per start of {optimal assignment (:func:`_assign`) of the rotated template slots to
    the drones by squared distance, then :func:`_kabsch`}, a start stopping when its score stops
    improving by more than 1e-12; the best score and its rotation go to ``best_out`` ``(B,)``
    and ``rot_out`` ``(B, 3, 3)``, for the lanes ``lanes``.

    Returns False (outputs then incomplete) where a lane has a non-finite or huge (> 1e100)
    offset or the assignment fails; the caller then runs the numpy/scipy code."""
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
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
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
@pjit
def icp_best_par(rel, template, prev_rot, restarts, do_restart, best_out, rot_out, nt):
    """:func:`icp_best` on ``nt`` chunks of lanes at once."""
    ok = np.ones(nt, dtype=np.bool_)
    for c in prange(nt):
        ok[c] = icp_best(rel, template, prev_rot, restarts, do_restart, best_out, rot_out, chunk(c, nt, rel.shape[0]))
    return ok.all()


PARALLEL[icp_best] = icp_best_par


# ----------------------------------------------------------------------------- callers
def icp_fit(rel, template, state):
    """The ICP fit F ``(B,)`` of :func:`vapf_env.metrics.best_fit` (N > 6) by :func:`icp_best`: the
    same per-lane ICP with its own exact assignment and 3×3 SVD, equal to the reference to rounding
    (where assignments or symmetric copies of the template tie, it may keep another of the equal
    optima). Same ``state`` ("rot", "calls"). None, ``state`` untouched, where it declines."""
    b = rel.shape[0]
    prev = state.get("rot")
    if prev is None or prev.shape[0] != b:
        prev = np.repeat(np.eye(3)[None], b, axis=0)
    calls = state.get("calls", 0)
    best, rot = np.empty(b), np.empty((b, 3, 3))
    ok = launch(
        icp_best, b, np.ascontiguousarray(rel), np.ascontiguousarray(template),
        np.ascontiguousarray(prev, dtype=np.float64), RESTART_ROTATIONS, calls % 50 == 0, best, rot)
    if not ok:
        return None
    state["rot"] = rot
    state["calls"] = calls + 1
    return best
