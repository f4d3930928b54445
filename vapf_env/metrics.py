"""The paper's metrics (SPEC.md §6), as pure functions and as a batched accumulator that the
core updates every step.

Every field of :data:`METRIC_NAMES` ends up in ``info["episode"]`` when an episode ends.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

from . import kernels as _k

__all__ = [
    "METRIC_NAMES", "thomson_template", "formation_error", "formation_fit", "path_length",
    "reconfiguration_time", "count_stalls", "separation_variation", "MetricsAccumulator", "info_metrics",
]

METRIC_NAMES = (
    "path_length", "leader_path_length", "formation_error_mean", "formation_error_max",
    "reconfiguration_time", "local_minima", "collisions", "min_clearance", "min_separation",
    "separation_variation", "success", "time_to_goal", "heading_rate_rms", "pitch_rate_rms",
    "control_effort", "max_bank_angle", "episode_length", "episode_time",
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


_PLANAR_CACHE: dict = {}


def _planar_basis(t: np.ndarray):
    """Return (T2 (N, 2), True) if the template lies in a plane through the origin.
    Cached per template value (the core calls it every step with the same template)."""
    key = (t.shape, t.dtype.str, t.tobytes())
    hit = _PLANAR_CACHE.get(key)
    if hit is None:
        hit = _PLANAR_CACHE[key] = _planar_basis_uncached(t)
        if hit[0] is not None:
            hit[0].setflags(write=False)
    return hit


def _planar_basis_uncached(t: np.ndarray):
    _, s, vt = np.linalg.svd(t)
    if s[-1] < 1e-9 * max(s[0], 1.0):
        return t @ vt[:2].T, True
    return None, False


def formation_error(rel: np.ndarray, template: np.ndarray, *, state=None):
    """Formation error E = sqrt(1/N Σ_n |x_n − R s_π(n)|²) minimised over rotations R about
    the leader and assignments π (SPEC §6).

    Args:
        rel: ``(B, N, 3)`` follower positions relative to the leader [m].
        template: ``(N, 3)`` ideal offsets (:func:`thomson_template`).
        state: optional dict reused between calls for the N > 6 warm start.
    Returns: ``(B,)`` E [m].

    A planar template (N ≤ 3) uses the closed form max_R tr(RᵀH) = σ1 + σ2 of the 3×2
    correlation matrix (every assignment is a rotation of the regular polygon, so none is
    searched); N ≤ 6 takes Kabsch over all permutations; N > 6 alternates Hungarian matching
    and Kabsch (warm-started from the previous call, restarted from 32 fixed rotations).
    """
    b, n, _ = rel.shape
    xx = (rel * rel).sum(axis=(1, 2))
    ss = float((template * template).sum())
    t2, planar = _planar_basis(template)
    if planar and _k.ENABLED:
        best = np.empty(b)
        _k.planar_best(np.asarray(rel, dtype=float), t2, best)
    elif planar:
        # G = Σ_n x_n t2_nᵀ (B, 3, 2), by explicit adds so rounding is batch-size independent
        g = np.zeros((b, 3, 2))
        for k in range(n):
            g += rel[:, k, :, None] * t2[k][None, None, :]
        gtg00 = (g[:, :, 0] ** 2).sum(axis=1)
        gtg11 = (g[:, :, 1] ** 2).sum(axis=1)
        gtg01 = (g[:, :, 0] * g[:, :, 1]).sum(axis=1)
        det = np.maximum(gtg00 * gtg11 - gtg01 * gtg01, 0.0)
        best = np.sqrt(np.maximum(gtg00 + gtg11 + 2 * np.sqrt(det), 0.0))
    elif n <= 6:
        perms = np.array(list(itertools.permutations(range(n))))
        tp = template[perms]  # (P, N, 3)
        h = np.einsum("bni,pnj->bpij", rel, tp)
        sv = np.linalg.svd(h, compute_uv=False)
        sign = np.sign(np.linalg.det(h))
        sign = np.where(sign == 0, 1.0, sign)
        best = (sv[..., 0] + sv[..., 1] + sign * sv[..., 2]).max(axis=1)
    else:
        state = state if state is not None else {}
        best = _icp_best_kernel(rel, template, state) if _k.ENABLED else None
        if best is None:
            best = _icp_best(rel, template, state)
    return np.sqrt(np.maximum(xx + ss - 2 * best, 0.0) / n)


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
    regular polygon every assignment is a rotation). Other templates with N ≤ 6 take Kabsch over all
    permutations (the first best one where several tie). N > 6 (the ICP of :func:`formation_error`,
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
    t2, planar = _planar_basis(template)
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
    perms = np.array(list(itertools.permutations(range(n))))
    tp = template[perms]  # (P, N, 3)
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
_RESTARTS_ARRAY = np.ascontiguousarray(np.array(_RESTARTS, dtype=float))
_RESTARTS_ARRAY.setflags(write=False)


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
    This is the numpy fallback; with numba :func:`formation_error` calls :func:`_icp_best_kernel`.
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


def _icp_best_kernel(rel, template, state):
    """:func:`_icp_best` by :func:`vapf_env.kernels.icp_best` (numba): the same per-lane ICP with
    its own exact assignment and 3×3 SVD, equal to :func:`_icp_best_reference` to rounding (where
    two assignments or symmetric copies of the template tie, it may keep another of the equal
    optima). Same ``state`` ("rot", "calls"). None, with ``state`` untouched, where the kernel
    declines (a non-finite or huge offset): :func:`_icp_best` then runs as it always did."""
    b = rel.shape[0]
    prev = state.get("rot")
    if prev is None or prev.shape[0] != b:
        prev = np.repeat(np.eye(3)[None], b, axis=0)
    calls = state.get("calls", 0)
    best = np.empty(b)
    rot = np.empty((b, 3, 3))
    kern = _k.batched(_k.icp_best, b)
    ok = kern(np.ascontiguousarray(rel, dtype=float), np.ascontiguousarray(template, dtype=float),
              np.ascontiguousarray(prev, dtype=float), _RESTARTS_ARRAY, calls % 50 == 0, best, rot)
    if not ok:
        return None
    state["rot"] = rot
    state["calls"] = calls + 1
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
    """``metrics`` (an episode's §6 metrics, as :meth:`MetricsAccumulator.episode` gives them) for
    an ``info`` dict: a metric that is undefined (NaN: ``reconfiguration_time`` where no obstacle
    was met or the formation never re-formed, ``time_to_goal`` without success) becomes None.

    The env checkers compare infos with ``==`` (PettingZoo's ``parallel_seed_test`` from 1.28 on
    compares them at every step, the last included), and NaN != NaN, so two identical episodes
    would read as different. The metrics themselves (``episode_metrics``, ``vapf-eval``) keep NaN.
    """
    return {k: (None if isinstance(v, float) and v != v else v) for k, v in metrics.items()}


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
class MetricsAccumulator:
    """Batched running sums of every §6 metric for B lanes with N followers and P pairs.

    ``reset(mask)`` clears lanes; ``update(...)`` adds one step; ``result()`` returns a dict of
    ``(B,)`` arrays named as in :data:`METRIC_NAMES`.
    """

    def __init__(self, num_envs: int, num_followers: int, *, tol: float, hold: float,
                 stall_speed: float, stall_time: float):
        self.b, self.n = num_envs, num_followers
        self.p = num_followers * (num_followers - 1) // 2
        self.tol, self.hold = tol, hold
        self.stall_speed, self.stall_time = stall_speed, stall_time
        b, n, p = self.b, self.n, self.p
        self.path = np.zeros((b, n))
        self.leader_path = np.zeros(b)
        self.err_sum = np.zeros(b)
        self.err_max = np.zeros(b)
        self.err_last = np.zeros(b)
        self.steps = np.zeros(b, dtype=np.int64)
        self.time = np.zeros(b)
        self.t_exit = np.full(b, np.nan)
        self.run_start = np.full(b, np.nan)
        self.formed_start = np.full(b, np.nan)
        self.reconf = np.full(b, np.nan)
        self.stall_timer = np.zeros((b, n + 1))
        self.stall_counted = np.zeros((b, n + 1), dtype=bool)
        self.stalls = np.zeros(b, dtype=np.int64)
        self.collisions = np.zeros(b, dtype=np.int64)
        self.min_clear = np.full(b, np.inf)
        self.min_sep = np.full(b, np.inf)
        self.pair_sum = np.zeros((b, p))
        self.pair_min = np.full((b, p), np.inf)
        self.pair_max = np.full((b, p), -np.inf)
        self.time_to_goal = np.full(b, np.nan)
        self.success = np.zeros(b, dtype=bool)
        self.heading_sq = np.zeros(b)
        self.pitch_sq = np.zeros(b)
        self.rate_count = np.zeros(b)
        self.prev_alpha = np.zeros((b, n))
        self.prev_beta = np.zeros((b, n))
        self.prev_moving = np.zeros((b, n), dtype=bool)
        self.effort = np.zeros(b)
        self.max_bank = np.zeros(b)

    def reset(self, mask: np.ndarray) -> None:
        fresh = MetricsAccumulator(int(mask.sum()), self.n, tol=self.tol, hold=self.hold,
                                   stall_speed=self.stall_speed, stall_time=self.stall_time)
        for name, value in vars(fresh).items():
            if isinstance(value, np.ndarray):
                getattr(self, name)[mask] = value

    def update(self, *, dt, time, pos_prev, pos, leader_prev, leader, speed_all, leader_far,
               error, inside_any, collided, clearance, pairs, alpha, beta, moving, mu, bank) -> None:
        """Add one step. ``time`` (B,) after the step; ``speed_all`` (B, N+1) speeds of the
        followers and the leader; ``clearance`` (B, N, M) to the physical cylinders; ``pairs``
        (B, P); ``alpha``, ``beta``, ``bank`` (B, N) [rad]; ``moving`` (B, N) heading defined;
        ``mu`` (B, N, 3) applied accelerations."""
        if _k.ENABLED and self.b and self.n:
            _k.batched(_k.metrics_update, self.b)(
                float(dt), time, pos_prev, pos, leader_prev, leader, speed_all, leader_far, error, inside_any,
                collided, clearance, pairs, alpha, beta, moving, mu, bank, float(self.tol), float(self.hold),
                float(self.stall_speed), float(self.stall_time), self.path, self.leader_path, self.err_sum,
                self.err_max, self.err_last, self.steps, self.time, self.t_exit, self.run_start, self.formed_start,
                self.reconf, self.stall_timer, self.stall_counted, self.stalls, self.collisions, self.min_clear,
                self.min_sep, self.pair_sum, self.pair_min, self.pair_max, self.heading_sq, self.pitch_sq,
                self.rate_count, self.prev_alpha, self.prev_beta, self.prev_moving, self.effort, self.max_bank)
            return
        self._update_numpy(dt=dt, time=time, pos_prev=pos_prev, pos=pos, leader_prev=leader_prev, leader=leader,
                           speed_all=speed_all, leader_far=leader_far, error=error, inside_any=inside_any,
                           collided=collided, clearance=clearance, pairs=pairs, alpha=alpha, beta=beta,
                           moving=moving, mu=mu, bank=bank)

    def _update_numpy(self, *, dt, time, pos_prev, pos, leader_prev, leader, speed_all, leader_far,
                      error, inside_any, collided, clearance, pairs, alpha, beta, moving, mu, bank) -> None:
        """numpy definition of :meth:`update` (the fallback; kernels.metrics_update equals it)."""
        d = pos - pos_prev
        self.path += np.sqrt((d * d).sum(axis=2))
        dl = leader - leader_prev
        self.leader_path += np.sqrt((dl * dl).sum(axis=1))
        self.err_sum += error
        self.err_max = np.maximum(self.err_max, error)
        self.err_last = error.copy()
        self.steps += 1
        self.time = time.copy()
        # reconfiguration time
        self.t_exit = np.where(inside_any, time, self.t_exit)
        self.reconf = np.where(inside_any, np.nan, self.reconf)
        ok = ~inside_any & (error <= self.tol)
        self.run_start = np.where(ok, np.where(np.isnan(self.run_start), time, self.run_start), np.nan)
        done = ok & ~np.isnan(self.t_exit) & np.isnan(self.reconf) & (time - self.run_start >= self.hold - 1e-9)
        self.reconf = np.where(done, self.run_start - self.t_exit, self.reconf)
        formed = error <= self.tol
        self.formed_start = np.where(formed, np.where(np.isnan(self.formed_start), time, self.formed_start), np.nan)
        # stalls
        slow = (speed_all < self.stall_speed) & leader_far[:, None]
        self.stall_timer = np.where(slow, self.stall_timer + dt, 0.0)
        self.stall_counted &= slow
        new = slow & (self.stall_timer >= self.stall_time - 1e-9) & ~self.stall_counted
        self.stalls += new.sum(axis=1)
        self.stall_counted |= new
        # safety
        self.collisions += collided
        if clearance.shape[2]:
            self.min_clear = np.minimum(self.min_clear, clearance.min(axis=(1, 2)))
        if pairs.shape[1]:
            self.min_sep = np.minimum(self.min_sep, pairs.min(axis=1))
            self.pair_sum += pairs
            self.pair_min = np.minimum(self.pair_min, pairs)
            self.pair_max = np.maximum(self.pair_max, pairs)
        # smoothness: angle rates where the heading is defined at both ends of the step
        both = moving & self.prev_moving
        # the heading change wrapped to (-pi, pi]; a change already in it is taken as it is (the
        # round trip through exp/angle would only add rounding)
        dbeta = beta - self.prev_beta
        dbeta = np.where((dbeta > -np.pi) & (dbeta <= np.pi), dbeta, np.angle(np.exp(1j * dbeta)))
        dalpha = alpha - self.prev_alpha
        self.heading_sq += np.where(both, (dbeta / dt) ** 2, 0.0).sum(axis=1)
        self.pitch_sq += np.where(both, (dalpha / dt) ** 2, 0.0).sum(axis=1)
        self.rate_count += both.sum(axis=1)
        self.prev_alpha, self.prev_beta, self.prev_moving = alpha.copy(), beta.copy(), moving.copy()
        self.effort += (mu * mu).sum(axis=2).mean(axis=1) * dt
        self.max_bank = np.maximum(self.max_bank, np.abs(bank).max(axis=1))

    def formed_for(self, time: np.ndarray) -> np.ndarray:
        """How long E ≤ tol has held without a break up to ``time`` (B,), 0 where it does not."""
        return np.where(np.isnan(self.formed_start), 0.0, time - self.formed_start)

    def mark_success(self, success: np.ndarray, time: np.ndarray) -> None:
        first = success & ~self.success
        self.time_to_goal = np.where(first, time, self.time_to_goal)
        self.success |= success

    def result(self) -> dict[str, np.ndarray]:
        steps = np.maximum(self.steps, 1)
        count = np.maximum(self.rate_count, 1)
        mean_pair = self.pair_sum / steps[:, None]
        if self.p:
            dev = np.maximum(self.pair_max - mean_pair, mean_pair - self.pair_min) / mean_pair
            sep_var = dev.max(axis=1)
        else:
            sep_var = np.full(self.b, np.nan)
        with np.errstate(invalid="ignore"):
            return {
                "path_length": self.path.mean(axis=1),
                "leader_path_length": self.leader_path.copy(),
                "formation_error_mean": self.err_sum / steps,
                "formation_error_max": self.err_max.copy(),
                "reconfiguration_time": self.reconf.copy(),
                "local_minima": self.stalls.copy(),
                "collisions": self.collisions.copy(),
                "min_clearance": np.where(np.isinf(self.min_clear), np.nan, self.min_clear),
                "min_separation": np.where(np.isinf(self.min_sep), np.nan, self.min_sep),
                "separation_variation": sep_var,
                "success": self.success.copy(),
                "time_to_goal": self.time_to_goal.copy(),
                "heading_rate_rms": np.sqrt(self.heading_sq / count),
                "pitch_rate_rms": np.sqrt(self.pitch_sq / count),
                "control_effort": self.effort / np.maximum(self.time, 1e-12),
                "max_bank_angle": self.max_bank.copy(),
                "episode_length": self.steps.copy(),
                "episode_time": self.time.copy(),
            }

    def episode(self, lane: int) -> dict:
        """The finished metrics of one lane as a JSON-ready dict of Python scalars."""
        res = self.result()
        out = {}
        for k, v in res.items():
            x = v[lane]
            out[k] = bool(x) if v.dtype == bool else (int(x) if np.issubdtype(v.dtype, np.integer) else float(x))
        return out
