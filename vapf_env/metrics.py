"""The paper's metrics (docs/metrics.md), as pure functions and as a batched accumulator that
the core updates every step: the numpy reference (the numba backend's kernels equal it).

Every field of :data:`METRIC_NAMES` is in the episode statistics when an episode ends.
"""

from __future__ import annotations

import functools
import itertools
import math

from typing import NamedTuple

import numpy as np

__all__ = [
    "METRIC_NAMES", "thomson_template", "equilibrium_radius", "formation_radius", "formation_template", "formation_error", "formation_fit", "best_fit", "error_from_fit", "assignment_classes",
    "planar_basis", "path_length", "reconfiguration_time", "count_stalls", "separation_variation",
    "MetricsAccumulator", "MetricArrays", "StepMeasures", "info_metrics", "FIT_MAX_FOLLOWERS", "RESTART_ROTATIONS",
]

METRIC_NAMES = (
    "path_length", "leader_path_length", "formation_error_mean", "formation_error_max",
    "reconfiguration_time", "local_minima", "collisions", "min_clearance", "min_separation",
    "separation_variation", "success", "time_to_goal", "heading_rate_rms", "pitch_rate_rms",
    "control_effort", "max_bank_angle", "episode_length", "episode_time", "stall_escapes",
    "hold_escapes",
)


# ----------------------------------------------------------------------------- template
@functools.lru_cache(maxsize=None)
def _unit_thomson(n: int) -> np.ndarray:
    """N points on the unit sphere with minimal Coulomb energy (Thomson problem), by projected
    gradient descent from a Fibonacci-sphere start. Deterministic; cached per N."""
    if n == 2:
        return np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    if n == 3:
        ang = 2 * np.pi * np.arange(3) / 3
        return np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    x = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    step = 0.5
    for _ in range(4000):
        diff = x[:, None, :] - x[None, :, :]
        r = np.linalg.norm(diff, axis=2) + np.eye(n)
        force = (diff / r[..., None] ** 3).sum(axis=1)
        force -= (force * x).sum(axis=1, keepdims=True) * x  # tangential part
        x = x + step * force / n
        x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def thomson_template(n: int, r_a: float = 1.0) -> np.ndarray:
    """Ideal formation offsets ``(N, 3)`` [m]: the Thomson configuration at radius ``r_a``.
    N = 3 is an equilateral triangle in the horizontal plane."""
    if n < 2:
        raise ValueError(f"thomson_template: need N >= 2, got {n}")
    return r_a * _unit_thomson(n)


_RADIUS_CACHE: dict = {}


def equilibrium_radius(n: int, gains) -> float:
    """The follower law's equilibrium radius [m] for ``n`` followers with ``gains`` (a
    :class:`vapf_env.config.Gains`): the radius R at which followers at rest on the Thomson
    configuration of radius R around a leader at rest feel no mean radial force, i.e. where the
    attraction −k_s x (|x|² − r_a²) (capped at attraction_max) balances the Coulomb repulsion
    k_r Σ (x_n − x_i)/|x_n − x_i|³ (docs/metrics.md). Found by bisection on the law itself
    (:func:`vapf_env.laws.follower_force`) to 1e-13 r_a; the Coulomb term always pushes it above
    r_a (N = 3 with the paper's gains: 1.1443 r_a). For N ≤ 6 the Thomson configurations are
    symmetric, so every follower is at rest there; for larger N the radial forces differ between
    followers and the rest shape deviates from the scaled template by a few cm (N = 9: 0.035 m)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"equilibrium_radius: need an int N >= 2, got {n!r}")
    key = (int(n), float(gains.k_s), float(gains.r_a), float(gains.attraction_max), float(gains.k_r))
    hit = _RADIUS_CACHE.get(key)
    if hit is not None:
        return hit
    from . import laws

    unit = _unit_thomson(int(n))
    zero = np.zeros((1, 3))

    def radial(r: float) -> float:
        p = (r * unit)[None]
        f = laws.follower_force(p, np.zeros_like(p), zero, zero, gains)
        return float((f[0] * unit).sum(axis=1).mean())

    lo, hi = float(gains.r_a), float(gains.r_a)
    while radial(hi) > 0.0:  # repulsion wins: further out
        hi *= 1.5
    while radial(lo) < 0.0:  # (an attraction-dominated start: closer in)
        lo /= 1.5
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if radial(mid) > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * gains.r_a:
            break
    out = _RADIUS_CACHE[key] = 0.5 * (lo + hi)
    return out


def formation_radius(n: int, config) -> float:
    """The radius [m] of the formation template of an env with ``n`` followers and
    :class:`vapf_env.config.EnvConfig` ``config``: :func:`equilibrium_radius` of its gains, or r_a
    where ``config.formation_radius == "r_a"``."""
    if config.formation_radius == "r_a":
        return float(config.gains.r_a)
    return equilibrium_radius(n, config.gains)


def formation_template(n: int, config) -> np.ndarray:
    """The ideal formation offsets ``(N, 3)`` [m] the formation error is scored against:
    :func:`thomson_template` at :func:`formation_radius`."""
    return thomson_template(n, formation_radius(n, config))


_PLANAR_CACHE: dict = {}


def planar_basis(t: np.ndarray):
    """(T2 ``(N, 2)`` read-only, True) if the template ``(N, 3)`` lies in a plane through the
    origin (T2: its coordinates in that plane), else (None, False). Cached per template value."""
    key = (t.shape, t.dtype.str, t.tobytes())
    hit = _PLANAR_CACHE.get(key)
    if hit is None:
        hit = _PLANAR_CACHE[key] = _planar_basis_svd(t)
        if hit[0] is not None:
            hit[0].setflags(write=False)
    return hit


def _planar_basis_svd(t: np.ndarray):
    _, s, vt = np.linalg.svd(t)
    if s[-1] < 1e-9 * max(s[0], 1.0):
        return t @ vt[:2].T, True
    return None, False


def formation_error(rel: np.ndarray, template: np.ndarray, *, state=None):
    """Formation error E = sqrt(1/N Σ_n |x_n − R s_π(n)|²) minimised over rotations R about
    the leader and assignments π.

    Args:
        rel: ``(B, N, 3)`` follower positions relative to the leader [m].
        template: ``(N, 3)`` ideal offsets (:func:`thomson_template`).
        state: optional dict reused between calls for the N > 6 warm start.
    Returns: ``(B,)`` E [m].

    E² = (Σ|x|² + Σ|s|² − 2 F)/N with the fit F of :func:`best_fit`.
    """
    return error_from_fit(rel, template, best_fit(rel, template, state=state))


def error_from_fit(rel: np.ndarray, template: np.ndarray, best: np.ndarray) -> np.ndarray:
    """E ``(B,)`` [m] from the fit ``best`` ``(B,)`` of :func:`best_fit`."""
    n = rel.shape[1]
    xx = (rel * rel).sum(axis=(1, 2))
    ss = float((template * template).sum())
    return np.sqrt(np.maximum(xx + ss - 2 * best, 0.0) / n)


def best_fit(rel: np.ndarray, template: np.ndarray, *, state=None) -> np.ndarray:
    """F = max over rotations R and assignments π of Σ_n x_n·(R s_π(n)), ``(B,)`` [m²].

    A planar template (N ≤ 3) uses the closed form max_R tr(RᵀH) = σ1 + σ2 of the 3×2
    correlation matrix (every assignment is a rotation of the regular polygon, so none is
    searched); N ≤ 6 takes Kabsch over one assignment of each class that the template's rotation
    symmetries relate (:func:`assignment_classes`: exact, 30 of the 720 for the octahedron);
    N > 6 alternates Hungarian matching
    and Kabsch (warm-started from the previous call through ``state``, restarted from 32 fixed
    rotations).
    """
    b, n, _ = rel.shape
    t2, planar = planar_basis(template)
    if planar:
        # G = Σ_n x_n t2_nᵀ (B, 3, 2), by explicit adds so rounding is batch-size independent
        g = np.zeros((b, 3, 2))
        for k in range(n):
            g += rel[:, k, :, None] * t2[k][None, None, :]
        gtg00 = (g[:, :, 0] ** 2).sum(axis=1)
        gtg11 = (g[:, :, 1] ** 2).sum(axis=1)
        gtg01 = (g[:, :, 0] * g[:, :, 1]).sum(axis=1)
        det = np.maximum(gtg00 * gtg11 - gtg01 * gtg01, 0.0)
        return np.sqrt(np.maximum(gtg00 + gtg11 + 2 * np.sqrt(det), 0.0))
    if n <= 6:
        tp = template[assignment_classes(template)]  # (P, N, 3)
        h = np.einsum("bni,pnj->bpij", rel, tp)
        sv = np.linalg.svd(h, compute_uv=False)
        sign = np.sign(np.linalg.det(h))
        sign = np.where(sign == 0, 1.0, sign)
        return (sv[..., 0] + sv[..., 1] + sign * sv[..., 2]).max(axis=1)
    return _icp_best(rel, template, state if state is not None else {})


def assignment_classes(template: np.ndarray) -> np.ndarray:
    """One assignment π ``(K, N)`` int of each class of assignments of ``template`` ``(N, 3)``
    that differ by a proper rotation symmetry g of the template (s_g(m) = Q s_m with Q a rotation):
    Σ_n x_n·R s_g(π(n)) = Σ_n x_n·(RQ) s_π(n), so the best fit over the rotations R is the same for
    every member of a class and searching one of each is exact. The first of each class in
    lexicographic order; computed once per template (K = N!/|G|: 2 of 24 for the tetrahedron,
    20 of 120 for N = 5, 30 of 720 for the octahedron). Read-only."""
    t = np.ascontiguousarray(template, dtype=float)
    if t.ndim != 2 or t.shape[1] != 3 or not 1 <= t.shape[0] <= FIT_MAX_FOLLOWERS:
        raise ValueError(f"assignment_classes: template must have shape (N, 3) with 1 <= N <= {FIT_MAX_FOLLOWERS}, "
                         f"got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("assignment_classes: template contains NaN or inf")
    return _assignment_classes(t.shape[0], t.tobytes())


@functools.lru_cache(maxsize=32)
def _assignment_classes(n: int, raw: bytes) -> np.ndarray:
    t = np.frombuffer(raw).reshape(n, 3)
    perms = list(itertools.permutations(range(n)))
    tol = 1e-9 * max(float(np.abs(t).max()), 1e-300)
    group = []
    for p in perms:  # the template's rotation symmetries, as permutations
        tp = t[list(p)]
        u, _, vt = np.linalg.svd(t.T @ tp)
        d = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
        if np.abs(t @ (u @ np.diag([1.0, 1.0, d]) @ vt) - tp).max() <= tol:
            group.append(p)
    index = {p: i for i, p in enumerate(perms)}
    covered = np.zeros(len(perms), dtype=bool)
    classes = []
    for i, p in enumerate(perms):
        if not covered[i]:
            classes.append(p)
            for g in group:  # the class of p: g∘p for every symmetry g
                covered[index[tuple(g[k] for k in p)]] = True
    out = np.array(classes, dtype=np.intp)
    out.setflags(write=False)
    return out


#: the largest N :func:`formation_fit` supports (the exact minimisation of :func:`formation_error`)
FIT_MAX_FOLLOWERS = 6


def formation_fit(rel: np.ndarray, template: np.ndarray) -> np.ndarray:
    """The best-fit slots ``R s_π(n)`` ``(B, N, 3)`` [m, relative to the leader]: the rotated (and
    permuted) template that attains :func:`formation_error`, by the same minimisation.

    ``sqrt(mean_n |rel_n − slots_n|²)`` equals ``formation_error(rel, template)`` (to rounding), and
    ``slots − rel`` is each follower's own slot error: it vanishes exactly at the ideal formation.

    A planar template uses the closed form of :func:`formation_error`: with the thin SVD
    G = U Σ Vᵀ of the 3×2 correlation matrix, Q = U Vᵀ (two orthonormal columns, the first two
    columns of a rotation) attains σ1 + σ2 and slot n is Q t2_n (no assignment is searched: for the
    regular polygon every assignment is a rotation). Other templates with N ≤ 6 take Kabsch over
    one assignment per symmetry class (:func:`assignment_classes`; the first best one where several
    tie). N > 6 (the ICP of :func:`formation_error`,
    warm-started and not exact) raises ``NotImplementedError``.
    Where the optimum is not unique (a degenerate G) any optimal slot set may be returned.
    """
    rel = np.asarray(rel, dtype=float)
    template = np.asarray(template, dtype=float)
    if rel.ndim != 3 or rel.shape[2] != 3:
        raise ValueError(f"formation_fit: rel must have shape (B, N, 3), got {rel.shape}")
    b, n, _ = rel.shape
    if template.shape != (n, 3):
        raise ValueError(f"formation_fit: template must have shape ({n}, 3) for N={n}, got {template.shape}")
    if not np.all(np.isfinite(rel)):
        raise ValueError("formation_fit: rel contains NaN or inf")
    t2, planar = planar_basis(template)
    if planar:
        g = np.zeros((b, 3, 2))
        for k in range(n):
            g += rel[:, k, :, None] * t2[k][None, None, :]
        u, _, vt = np.linalg.svd(g, full_matrices=False)  # (B, 3, 2), (B, 2, 2)
        q = np.matmul(u, vt)  # (B, 3, 2), orthonormal columns
        return np.einsum("nj,bij->bni", t2, q)
    if n > FIT_MAX_FOLLOWERS:
        raise NotImplementedError(f"formation_fit: N={n} > {FIT_MAX_FOLLOWERS} followers with a non-planar "
                                  f"template (formation_error uses a warm-started ICP there)")
    tp = template[assignment_classes(template)]  # (P, N, 3)
    h = np.einsum("bni,pnj->bpij", rel, tp)
    u, sv, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(h))
    d = np.where(d == 0, 1.0, d)
    score = sv[..., 0] + sv[..., 1] + d * sv[..., 2]
    k = score.argmax(axis=1)
    idx = np.arange(b)
    diag = np.ones((b, 3))
    diag[:, 2] = d[idx, k]
    rot = np.matmul(u[idx, k] * diag[:, None, :], vt[idx, k])  # U diag(1, 1, d) Vᵀ
    return np.matmul(tp[k], rot.transpose(0, 2, 1))


def _kabsch_score(x: np.ndarray, s: np.ndarray):
    h = x.T @ s
    u, sv, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
    rot = u @ np.diag([1.0, 1.0, d]) @ vt
    return sv[0] + sv[1] + d * sv[2], rot


def _restart_rotations():
    rng = np.random.default_rng(12345)
    rots = [np.eye(3)]
    for _ in range(31):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        rots.append(np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                              [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                              [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]))
    return rots


_RESTARTS = _restart_rotations()
#: the same rotations as one read-only ``(32, 3, 3)`` array (the numba backend's ICP takes it)
RESTART_ROTATIONS = np.ascontiguousarray(np.array(_RESTARTS, dtype=float))
RESTART_ROTATIONS.setflags(write=False)


def _assignments(cost: np.ndarray, solver) -> np.ndarray:
    """Optimal assignments ``(K, N)`` for cost matrices ``(K, N, N)``.

    Where every row's minimum lies in a different column, giving each row its minimum is
    optimal (it attains the lower bound Σ_n min_m c_nm), so the Hungarian ``solver`` runs only
    for the other lanes — in a settled formation that is almost none of them."""
    greedy = cost.argmin(axis=2)
    srt = np.sort(greedy, axis=1)
    distinct = np.all(srt[:, 1:] != srt[:, :-1], axis=1)
    for k in np.nonzero(~distinct)[0]:
        greedy[k] = solver(cost[k])[1]
    return greedy


def _icp_best(rel, template, state):
    """max over rotations R and assignments π of Σ_n x_n·(R s_π(n)) for N > 6, per lane.

    ICP: alternate Hungarian matching and Kabsch, from the previous call's rotation (and, every
    50th call, also from the 32 fixed :data:`_RESTARTS`), at most 6 rounds per start, stopping
    when the score stops improving. The matrix work is batched over the lanes that are still
    iterating (stacked ``matmul``/``svd``/``det`` run the same per-matrix LAPACK/BLAS call as a
    single matrix, so the result of a lane does not depend on the batch); only the Hungarian
    matching is a per-lane call. Identical, bit for bit, to :func:`_icp_best_reference`.
    """
    from scipy.optimize import linear_sum_assignment

    b = rel.shape[0]
    prev = state.get("rot")
    if prev is None or prev.shape[0] != b:
        prev = np.repeat(np.eye(3)[None], b, axis=0)
    starts = [prev] + ([np.broadcast_to(r, (b, 3, 3)) for r in _RESTARTS]
                       if state.get("calls", 0) % 50 == 0 else [])
    best = np.full(b, -np.inf)
    best_rot = prev.copy()
    for r0 in starts:
        rot = np.array(r0, dtype=float)
        score = np.full(b, -np.inf)
        live = np.arange(b)
        for _ in range(6):
            if live.size == 0:
                break
            x = rel[live]
            moved = np.matmul(template[None], rot[live].transpose(0, 2, 1))  # (K, N, 3)
            cost = ((x[:, :, None, :] - moved[:, None, :, :]) ** 2).sum(axis=3)
            cols = _assignments(cost, linear_sum_assignment)
            h = np.matmul(x.transpose(0, 2, 1), template[cols])  # (K, 3, 3) = xᵀ s
            u, sv, vt = np.linalg.svd(h)
            d = np.where(np.linalg.det(np.matmul(u, vt)) >= 0, 1.0, -1.0)
            diag = np.zeros((live.size, 3, 3))
            diag[:, 0, 0] = 1.0
            diag[:, 1, 1] = 1.0
            diag[:, 2, 2] = d
            new_rot = np.matmul(np.matmul(u, diag), vt)
            new_score = sv[:, 0] + sv[:, 1] + d * sv[:, 2]
            rot[live] = new_rot
            old = score[live]
            stop = new_score <= old + 1e-12
            score[live] = np.where(stop, np.maximum(old, new_score), new_score)
            live = live[~stop]
        better = score > best
        best = np.where(better, score, best)
        best_rot[better] = rot[better]
    state["rot"] = best_rot
    state["calls"] = state.get("calls", 0) + 1
    return best


def _icp_best_reference(rel, template, state):
    """Plain per-lane ICP (the definition :func:`_icp_best` is tested against)."""
    from scipy.optimize import linear_sum_assignment

    b = rel.shape[0]
    prev = state.get("rot")
    if prev is None or prev.shape[0] != b:
        prev = np.repeat(np.eye(3)[None], b, axis=0)
    out = np.empty(b)
    new_rot = np.empty_like(prev)
    for i in range(b):
        best, best_rot = -np.inf, prev[i]
        for r0 in [prev[i]] + (_RESTARTS if state.get("calls", 0) % 50 == 0 else []):
            rot = r0
            score = -np.inf
            for _ in range(6):
                moved = template @ rot.T
                cost = ((rel[i][:, None, :] - moved[None, :, :]) ** 2).sum(axis=2)
                col = _assignments(cost[None], linear_sum_assignment)[0]
                new_score, rot = _kabsch_score(rel[i], template[col])
                if new_score <= score + 1e-12:
                    score = max(score, new_score)
                    break
                score = new_score
            if score > best:
                best, best_rot = score, rot
        out[i] = best
        new_rot[i] = best_rot
    state["rot"] = new_rot
    state["calls"] = state.get("calls", 0) + 1
    return out


def info_metrics(metrics: dict) -> dict:
    """``metrics`` (an episode's metrics, as :meth:`MetricsAccumulator.episode` gives them) for
    an ``info`` dict: a metric that is undefined (NaN: ``reconfiguration_time`` where no obstacle
    was met or the formation never re-formed, ``time_to_goal`` without success) becomes None.

    The env checkers compare infos with ``==`` (PettingZoo's ``parallel_seed_test`` from 1.28 on
    compares them at every step, the last included), and NaN != NaN, so two identical episodes
    would read as different. The metrics themselves (``episode_metrics``, ``vapf-eval``) keep NaN.
    """
    return {k: (None if v != v else v) for k, v in metrics.items()}  # (only a float NaN differs from itself)


# ----------------------------------------------------------------------------- pure helpers
def path_length(traj: np.ndarray) -> np.ndarray:
    """Σ|Δp| of trajectories ``(T, ..., 3)`` → ``(...)`` [m]."""
    d = np.diff(traj, axis=0)
    return np.sqrt((d * d).sum(axis=-1)).sum(axis=0)


def reconfiguration_time(t, error, inside, *, tol: float = 0.2, hold: float = 1.0) -> float:
    """Time from the last instant any drone was inside an influence region until E ≤ tol
    holds for ``hold`` seconds (measured to the start of that window).

    Args: t, error, inside: ``(T,)`` sample times [s], E(t) [m] and "any drone inside".
    Returns: seconds, NaN if no region was ever entered or the formation never re-forms.
    """
    t = np.asarray(t, float)
    error = np.asarray(error, float)
    inside = np.asarray(inside, bool)
    if not inside.any():
        return math.nan
    k_exit = int(np.nonzero(inside)[0][-1])
    t_exit = t[k_exit]
    run_start = None
    for k in range(k_exit + 1, len(t)):
        if error[k] <= tol:
            if run_start is None:
                run_start = t[k]
            if t[k] - run_start >= hold - 1e-9:
                return float(run_start - t_exit)
        else:
            run_start = None
    return math.nan


def count_stalls(speed, leader_far, dt: float, *, min_speed: float = 0.05, min_time: float = 2.0) -> int:
    """Stall events in sampled speeds ``(T, A)``: an agent slower than ``min_speed`` for at
    least ``min_time`` while ``leader_far`` ``(T,)`` holds counts once per continuous stall."""
    speed = np.asarray(speed, float)
    leader_far = np.asarray(leader_far, bool)
    timer = np.zeros(speed.shape[1])
    counted = np.zeros(speed.shape[1], bool)
    events = 0
    for k in range(speed.shape[0]):
        slow = (speed[k] < min_speed) & leader_far[k]
        timer = np.where(slow, timer + dt, 0.0)
        counted &= slow
        new = slow & (timer >= min_time - 1e-9) & ~counted
        events += int(new.sum())
        counted |= new
    return events


def separation_variation(pairs: np.ndarray) -> float:
    """Max relative deviation of each pair distance from its time mean. ``(T, P) -> float``."""
    mean = pairs.mean(axis=0)
    dev = np.maximum(pairs.max(axis=0) - mean, mean - pairs.min(axis=0)) / mean
    return float(dev.max())


# ----------------------------------------------------------------------------- accumulator
class MetricArrays(NamedTuple):
    """The running arrays of a :class:`MetricsAccumulator` of B lanes, N followers and P pairs.
    They are updated in place (never rebound), so the numba backend writes them directly."""

    path: np.ndarray           # (B, N) follower path length [m]
    leader_path: np.ndarray    # (B,) leader path length [m]
    err_sum: np.ndarray        # (B,) Σ E over the steps [m]
    err_max: np.ndarray        # (B,) max E [m]
    err_last: np.ndarray       # (B,) E of the last step [m]
    steps: np.ndarray          # (B,) int64 steps of the episode
    time: np.ndarray           # (B,) time of the last step [s]
    t_exit: np.ndarray         # (B,) last time any agent was inside an influence region [s] (NaN: never)
    run_start: np.ndarray      # (B,) start of the current run of E <= tol outside every region [s] (NaN: none)
    formed_start: np.ndarray   # (B,) start of the current run of E <= tol [s] (NaN: none)
    reconf: np.ndarray         # (B,) reconfiguration time [s] (NaN: not yet)
    stall_timer: np.ndarray    # (B, N + 1) how long each follower and the leader has been slow [s]
    stall_counted: np.ndarray  # (B, N + 1) bool: the current stall is counted
    stalls: np.ndarray         # (B,) int64 stall events
    escapes: np.ndarray        # (B,) int64 stall-escape triggers (a stall timer reached a multiple of stall_time / 2)
    hold_escapes: np.ndarray   # (B,) int64 the composite leader's escape triggers from its hold timer (FormationCore)
    hold_anchor: np.ndarray    # (B, 3) the leader's hold anchor [m] (NaN: the episode's first step anchors at its start)
    hold_time: np.ndarray      # (B,) how long the leader has stayed within goal_radius of the anchor, far from the target [s]
    collisions: np.ndarray     # (B,) int64 steps with a collision
    min_clear: np.ndarray      # (B,) min clearance to the cylinders [m] (inf: none)
    min_sep: np.ndarray        # (B,) min pair distance [m] (inf: none)
    pair_sum: np.ndarray       # (B, P) Σ pair distance [m]
    pair_min: np.ndarray       # (B, P) min pair distance [m]
    pair_max: np.ndarray       # (B, P) max pair distance [m]
    heading_sq: np.ndarray     # (B,) Σ (dβ/dt)² [rad²/s²]
    pitch_sq: np.ndarray       # (B,) Σ (dα/dt)² [rad²/s²]
    rate_count: np.ndarray     # (B,) float, samples of the two sums above
    prev_alpha: np.ndarray     # (B, N) α of the last step [rad]
    prev_beta: np.ndarray      # (B, N) β of the last step [rad]
    prev_moving: np.ndarray    # (B, N) bool: the heading was defined at the last step
    effort: np.ndarray         # (B,) ∫ mean_n |μ_n|² dt [m²/s³]
    max_bank: np.ndarray       # (B,) max |bank angle| [rad]
    success: np.ndarray        # (B,) bool: the episode has succeeded
    time_to_goal: np.ndarray   # (B,) time of the first success [s] (NaN: none)


#: where each :class:`MetricArrays` field is stored: (field, block, initial value). The fields
#: live as rows of nine blocks, one per dtype and trailing shape (:data:`ACC_BLOCKS`), in the
#: order they appear here; the fused B = 1 step passes the nine blocks instead of the 34 arrays
#: (:func:`vapf_env._numba.metrics.metric_arrays` rebuilds the fields).
ACC_FIELDS = (
    ("path", "fn", 0.0), ("leader_path", "f", 0.0), ("err_sum", "f", 0.0), ("err_max", "f", 0.0),
    ("err_last", "f", 0.0), ("steps", "i", 0), ("time", "f", 0.0), ("t_exit", "f", np.nan),
    ("run_start", "f", np.nan), ("formed_start", "f", np.nan), ("reconf", "f", np.nan), ("stall_timer", "fn1", 0.0),
    ("stall_counted", "bn1", False), ("stalls", "i", 0), ("escapes", "i", 0), ("hold_escapes", "i", 0),
    ("hold_anchor", "f3", np.nan), ("hold_time", "f", 0.0), ("collisions", "i", 0), ("min_clear", "f", np.inf),
    ("min_sep", "f", np.inf), ("pair_sum", "fp", 0.0), ("pair_min", "fp", np.inf), ("pair_max", "fp", -np.inf),
    ("heading_sq", "f", 0.0), ("pitch_sq", "f", 0.0), ("rate_count", "f", 0.0), ("prev_alpha", "fn", 0.0),
    ("prev_beta", "fn", 0.0), ("prev_moving", "bn", False), ("effort", "f", 0.0), ("max_bank", "f", 0.0),
    ("success", "b", False), ("time_to_goal", "f", np.nan))
#: the blocks of :data:`ACC_FIELDS`, in order: name -> (dtype, trailing shape as "n" = N, "n1" = N + 1,
#: "p" = P or an int); each block is ``(rows, B, *trailing)``
ACC_BLOCKS = {"f": (np.float64, ()), "fn": (np.float64, ("n",)), "fn1": (np.float64, ("n1",)),
              "fp": (np.float64, ("p",)), "f3": (np.float64, (3,)), "i": (np.int64, ()),
              "bn1": (np.bool_, ("n1",)), "bn": (np.bool_, ("n",)), "b": (np.bool_, ())}
assert tuple(f for f, _, _ in ACC_FIELDS) == MetricArrays._fields
#: each block's fields, in row order, and each row's initial value
_BLOCK_FIELDS = {k: [f for f, blk, _ in ACC_FIELDS if blk == k] for k in ACC_BLOCKS}
_BLOCK_INIT = {k: np.array([init for _, blk, init in ACC_FIELDS if blk == k], dtype=dtype)
               for k, (dtype, _) in ACC_BLOCKS.items()}
_FIELD_ROW = {f: (list(ACC_BLOCKS).index(blk), _BLOCK_FIELDS[blk].index(f)) for f, blk, _ in ACC_FIELDS}


def _initial_blocks(b: int, n: int) -> tuple:
    """The nine blocks (:data:`ACC_BLOCKS`) of B fresh episodes with N followers."""
    dims = {"n": n, "n1": n + 1, "p": n * (n - 1) // 2}
    blocks = []
    for k, (dtype, trailing) in ACC_BLOCKS.items():
        shape = (len(_BLOCK_FIELDS[k]), b) + tuple(dims.get(d, d) for d in trailing)
        blk = np.empty(shape, dtype=dtype)
        blk[...] = _BLOCK_INIT[k].reshape((-1,) + (1,) * (len(shape) - 1))  # each row its initial value
        blocks.append(blk)
    return tuple(blocks)


def _block_rows(blocks: tuple) -> MetricArrays:
    """The :class:`MetricArrays` of the rows of ``blocks`` (views: writing them writes the blocks)."""
    return MetricArrays(*[blocks[i][row] for i, row in _FIELD_ROW.values()])


def _initial_arrays(b: int, n: int) -> tuple[tuple, MetricArrays]:
    """(the blocks, the :class:`MetricArrays` of their rows) of B fresh episodes with N followers."""
    blocks = _initial_blocks(b, n)
    return blocks, _block_rows(blocks)


class StepMeasures(NamedTuple):
    """One step's measurements, as :meth:`MetricsAccumulator.update` takes them."""

    time: np.ndarray         # (B,) after the step [s]
    pos_prev: np.ndarray     # (B, N, 3) follower positions before the step [m]
    pos: np.ndarray          # (B, N, 3) after [m]
    leader_prev: np.ndarray  # (B, 3) [m]
    leader: np.ndarray       # (B, 3) [m]
    speed_all: np.ndarray    # (B, N + 1) speeds of the followers and the leader [m/s]
    leader_far: np.ndarray   # (B,) bool: the leader is further than goal_radius from the target
    error: np.ndarray        # (B,) formation error [m]
    inside_any: np.ndarray   # (B,) bool: an agent is inside an influence region
    collided: np.ndarray     # (B,) bool
    clearance: np.ndarray    # (B, C, M) clearance to the physical cylinders [m] (C = N, or 1 for lane minima)
    pairs: np.ndarray        # (B, P) pair distances [m]
    alpha: np.ndarray        # (B, N) flight-path angles [rad]
    beta: np.ndarray         # (B, N) headings [rad]
    moving: np.ndarray       # (B, N) bool: the heading is defined
    mu: np.ndarray           # (B, N, 3) applied accelerations [m/s²]
    bank: np.ndarray         # (B, N) bank angles [rad]


class MetricsAccumulator:
    """Batched running sums of every metric for B lanes with N followers and P pairs.

    ``reset(mask)`` clears lanes; ``update(...)`` adds one step; ``result()`` returns a dict of
    ``(B,)`` arrays named as in :data:`METRIC_NAMES`. The running arrays are :attr:`arrays`
    (a :class:`MetricArrays`), each also an attribute of the same name (``acc.collisions``).
    """

    def __init__(self, num_envs: int, num_followers: int, *, tol: float, hold: float,
                 stall_speed: float, stall_time: float, goal_radius: float):
        self.b, self.n = num_envs, num_followers
        self.p = num_followers * (num_followers - 1) // 2
        self.tol, self.hold, self.goal_radius = tol, hold, goal_radius
        self.stall_speed, self.stall_time = stall_speed, stall_time
        #: the storage of :attr:`arrays`: nine blocks of rows (:data:`ACC_FIELDS`)
        self.blocks, self.arrays = _initial_arrays(self.b, self.n)
        self.__dict__.update(self.arrays._asdict())
        self._fresh_memo = None  # (lane count, the fresh blocks of that many lanes) of the last reset

    def __getstate__(self) -> dict:
        # the running arrays are views of the blocks, which copy.deepcopy and pickle would copy
        # apart (the kernels write the blocks): the blocks travel, their views are rebuilt
        return {k: v for k, v in self.__dict__.items() if k != "arrays" and k not in MetricArrays._fields}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.arrays = _block_rows(self.blocks)
        self.__dict__.update(self.arrays._asdict())

    def reset(self, mask: np.ndarray) -> None:
        count = int(mask.sum())
        memo = self._fresh_memo
        if memo is None or memo[0] != count:  # the fresh blocks are only read: kept for the next reset
            memo = self._fresh_memo = (count, _initial_blocks(count, self.n))
        if count == self.b:  # every lane (a slice assignment is cheaper than a mask's)
            for blk, fresh in zip(self.blocks, memo[1]):
                blk[...] = fresh
        else:
            for blk, fresh in zip(self.blocks, memo[1]):
                blk[:, mask] = fresh

    def update(self, dt: float, m: "StepMeasures | None" = None, **measures) -> None:
        """Add one step of ``dt`` [s] with the measurements ``m`` (or the same as keywords:
        ``update(dt=..., time=..., pos_prev=..., ...)``)."""
        if m is None:
            m = StepMeasures(**measures)
        time, pos_prev, pos, leader_prev, leader = m.time, m.pos_prev, m.pos, m.leader_prev, m.leader
        speed_all, leader_far, error, inside_any, collided = m.speed_all, m.leader_far, m.error, m.inside_any, m.collided
        clearance, pairs, alpha, beta, moving, mu, bank = m.clearance, m.pairs, m.alpha, m.beta, m.moving, m.mu, m.bank
        a = self.arrays
        d = pos - pos_prev
        a.path[...] += np.sqrt((d * d).sum(axis=2))
        dl = leader - leader_prev
        a.leader_path[...] += np.sqrt((dl * dl).sum(axis=1))
        a.err_sum[...] += error
        a.err_max[...] = np.maximum(a.err_max, error)
        a.err_last[...] = error
        a.steps[...] += 1
        a.time[...] = time
        # reconfiguration time
        a.t_exit[...] = np.where(inside_any, time, a.t_exit)
        a.reconf[...] = np.where(inside_any, np.nan, a.reconf)
        ok = ~inside_any & (error <= self.tol)
        a.run_start[...] = np.where(ok, np.where(np.isnan(a.run_start), time, a.run_start), np.nan)
        done = ok & ~np.isnan(a.t_exit) & np.isnan(a.reconf) & (time - a.run_start >= self.hold - 1e-9)
        a.reconf[...] = np.where(done, a.run_start - a.t_exit, a.reconf)
        formed = error <= self.tol
        a.formed_start[...] = np.where(formed, np.where(np.isnan(a.formed_start), time, a.formed_start), np.nan)
        # stalls
        slow = (speed_all < self.stall_speed) & leader_far[:, None]
        a.stall_timer[...] = np.where(slow, a.stall_timer + dt, 0.0)
        a.stall_counted[...] &= slow
        new = slow & (a.stall_timer >= self.stall_time - 1e-9) & ~a.stall_counted
        a.stalls[...] += new.sum(axis=1)
        a.stall_counted[...] |= new
        # stall-escape triggers: the moments the composite law switches sides (laws.escape_trigger)
        now = np.floor(a.stall_timer / (0.5 * self.stall_time) + 1e-9)
        before = np.floor((a.stall_timer - dt) / (0.5 * self.stall_time) + 1e-9)
        a.escapes[...] += ((now >= 1) & (now > before)).sum(axis=1)
        # the leader's hold timer (the composite leader's escape reads it, vapf_env.step.escape_timer):
        # the time within goal_radius of an anchor while far from the target; the anchor moves to the
        # leader where it leaves that ball or comes near the target, and the timer restarts
        anchor = a.hold_anchor
        first = np.isnan(anchor[:, 0])
        anchor[first] = m.leader_prev[first]
        d = m.leader - anchor
        again = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] > self.goal_radius * self.goal_radius) | ~leader_far
        anchor[again] = m.leader[again]
        a.hold_time[...] = np.where(again, 0.0, a.hold_time + dt)
        # safety
        a.collisions[...] += collided
        if clearance.shape[2]:
            a.min_clear[...] = np.minimum(a.min_clear, clearance.min(axis=(1, 2)))
        if pairs.shape[1]:
            a.min_sep[...] = np.minimum(a.min_sep, pairs.min(axis=1))
            a.pair_sum[...] += pairs
            a.pair_min[...] = np.minimum(a.pair_min, pairs)
            a.pair_max[...] = np.maximum(a.pair_max, pairs)
        # smoothness: angle rates where the heading is defined at both ends of the step
        both = moving & a.prev_moving
        # the heading change wrapped to (-pi, pi]; a change already in it is taken as it is (the
        # round trip through exp/angle would only add rounding)
        dbeta = beta - a.prev_beta
        dbeta = np.where((dbeta > -np.pi) & (dbeta <= np.pi), dbeta, np.angle(np.exp(1j * dbeta)))
        dalpha = alpha - a.prev_alpha
        a.heading_sq[...] += np.where(both, (dbeta / dt) ** 2, 0.0).sum(axis=1)
        a.pitch_sq[...] += np.where(both, (dalpha / dt) ** 2, 0.0).sum(axis=1)
        a.rate_count[...] += both.sum(axis=1)
        a.prev_alpha[...] = alpha
        a.prev_beta[...] = beta
        a.prev_moving[...] = moving
        a.effort[...] += (mu * mu).sum(axis=2).mean(axis=1) * dt
        a.max_bank[...] = np.maximum(a.max_bank, np.abs(bank).max(axis=1))

    def formed_for(self, time: np.ndarray) -> np.ndarray:
        """How long E ≤ tol has held without a break up to ``time`` (B,), 0 where it does not."""
        return np.where(np.isnan(self.formed_start), 0.0, time - self.formed_start)

    def mark_success(self, success: np.ndarray, time: np.ndarray) -> None:
        """Record ``success`` ``(B,)`` at ``time`` ``(B,)`` [s]: the first success sets the time to goal."""
        first = success & ~self.success
        self.time_to_goal[...] = np.where(first, time, self.time_to_goal)
        self.success |= success

    def result(self, lanes: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The metrics (:data:`METRIC_NAMES`) of every lane, ``(B,)`` arrays, or of the lanes
        ``lanes`` (an index array: those rows, in that order; each lane's values are the same bits
        either way, every metric being computed row by row)."""
        a = self.arrays if lanes is None else MetricArrays(*[x[lanes] for x in self.arrays])
        steps = np.maximum(a.steps, 1)
        count = np.maximum(a.rate_count, 1)
        mean_pair = a.pair_sum / steps[:, None]
        if self.p:
            dev = np.maximum(a.pair_max - mean_pair, mean_pair - a.pair_min) / mean_pair
            sep_var = dev.max(axis=1)
        else:
            sep_var = np.full(len(steps), np.nan)
        with np.errstate(invalid="ignore"):
            return {
                "path_length": a.path.mean(axis=1),
                "leader_path_length": a.leader_path.copy(),
                "formation_error_mean": a.err_sum / steps,
                "formation_error_max": a.err_max.copy(),
                "reconfiguration_time": a.reconf.copy(),
                "local_minima": a.stalls.copy(),
                "stall_escapes": a.escapes.copy(),
                "hold_escapes": a.hold_escapes.copy(),
                "collisions": a.collisions.copy(),
                "min_clearance": np.where(np.isinf(a.min_clear), np.nan, a.min_clear),
                "min_separation": np.where(np.isinf(a.min_sep), np.nan, a.min_sep),
                "separation_variation": sep_var,
                "success": a.success.copy(),
                "time_to_goal": a.time_to_goal.copy(),
                "heading_rate_rms": np.sqrt(a.heading_sq / count),
                "pitch_rate_rms": np.sqrt(a.pitch_sq / count),
                "control_effort": a.effort / np.maximum(a.time, 1e-12),
                "max_bank_angle": a.max_bank.copy(),
                "episode_length": a.steps.copy(),
                "episode_time": a.time.copy(),
            }

    def episodes(self, lanes, info: bool = False) -> list[dict]:
        """The finished metrics of the lanes ``lanes`` (a sequence of lane indices) as JSON-ready
        dicts of Python scalars, in that order: computed for those lanes only (an autoreset of k
        lanes costs O(k), not O(B)). ``info``: as :func:`info_metrics` gives them (an undefined
        metric, NaN, as None)."""
        raw = np.asarray(lanes)
        if raw.ndim > 1 or (raw.size and raw.dtype.kind not in "iu"):
            raise ValueError(f"lanes must be lane indices (ints), got {lanes!r}")
        idx = raw.astype(np.intp).reshape(-1)
        bad = idx[(idx < 0) | (idx >= self.b)]
        if bad.size:
            raise ValueError(f"lane(s) {bad.tolist()} out of range: there are {self.b} lanes (0 .. {self.b - 1})")
        res = self.result(idx)
        # one tolist per metric (numpy's bool / int / float to Python's, as bool(), int(), float()
        # of each item), then a dict per lane: 3-4x faster than an item() per value at 4096 lanes
        keys = list(res)
        columns = [v.tolist() for v in res.values()]
        if info:
            columns = [[None if x != x else x for x in c] if v.dtype.kind == "f" else c
                       for c, v in zip(columns, res.values())]
        return [dict(zip(keys, values)) for values in zip(*columns)]

    def episode(self, lane: int) -> dict:
        """The finished metrics of one lane as a JSON-ready dict of Python scalars."""
        return self.episodes((lane,))[0]
