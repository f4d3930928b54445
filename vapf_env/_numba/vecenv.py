"""The VecEnv adapter's kernels: the residual composition (:func:`vapf_env.residual.apply_residual` and
:func:`vapf_env.residual.residual_penalty` in one pass), the step's reward and done bookkeeping
(:func:`settle`) and the residual observation with the fade's clearances
(:func:`vapf_env._numba.observation.observe_residual`), into preallocated buffers. The same formulas
in the same order as the numpy functions, so the results are equal bit for bit
(tests/envs/test_vec_env.py)."""

from __future__ import annotations

import numpy as np

from . import jit, jit_inline, launch
from .arrays import bodies
from .observation import observe_followers_rows, observe_residual

__all__ = ["compose", "observe_residual_into", "observe_rows_into", "selection_cache", "settle"]


@jit_inline
def _clip1(x):
    """x clipped to [-1, 1] (NaN stays NaN, as np.clip)."""
    return min(max(x, -1.0), 1.0)


@jit
def compose(a, expert, nearest, gate, formation, scale, a_max, weight, applied, accel, penalty):
    """The applied actions of the residuals ``a`` ``(B, N, 3)`` (finite) on the expert's ``expert``
    ``(B, N, 3)``: ``applied = clip(e + scale · clip(w · clip(a, -1, 1), -1, 1), -1, 1)`` with the
    fade ``w = clip(δ / gate, 0, 1)`` of the smallest active clearance ``nearest`` ``(B, N)`` (of the
    follower, or the formation's minimum with ``formation``; no fade with ``gate`` <= 0), into
    ``applied``; ``accel`` = applied · a_max [m/s²]; ``penalty`` ``(B, N)`` = weight · |applied − e|².

    All arrays C-contiguous. Two flat passes: the fades into ``penalty``, then each follower's
    three components, whose penalty overwrites its fade."""
    nb, nn = expert.shape[0], expert.shape[1]
    fa = a.reshape(-1)
    fe = expert.reshape(-1)
    fo = applied.reshape(-1)
    fc = accel.reshape(-1)
    fp = penalty.reshape(-1)
    fade = gate > 0
    if fade:
        near = nearest.reshape(-1)
        for bi in range(nb):
            if formation:
                lane_min = np.inf
                for n in range(nn):
                    x = near[bi * nn + n]
                    if x < lane_min or x != x:  # NaN propagates, as np.min
                        lane_min = x
                for n in range(nn):
                    fp[bi * nn + n] = min(max(lane_min / gate, 0.0), 1.0)
            else:
                for n in range(nn):
                    fp[bi * nn + n] = min(max(near[bi * nn + n] / gate, 0.0), 1.0)
    for i in range(nb * nn):
        e0 = fe[3 * i]
        e1 = fe[3 * i + 1]
        e2 = fe[3 * i + 2]
        r0 = _clip1(fa[3 * i])
        r1 = _clip1(fa[3 * i + 1])
        r2 = _clip1(fa[3 * i + 2])
        if fade:  # w in [0, 1] or NaN: r · w needs no second clip
            w = fp[i]
            r0 = r0 * w
            r1 = r1 * w
            r2 = r2 * w
        v0 = _clip1(e0 + scale * r0)
        v1 = _clip1(e1 + scale * r1)
        v2 = _clip1(e2 + scale * r2)
        fo[3 * i] = v0
        fo[3 * i + 1] = v1
        fo[3 * i + 2] = v2
        fc[3 * i] = v0 * a_max
        fc[3 * i + 1] = v1 * a_max
        fc[3 * i + 2] = v2 * a_max
        c0 = v0 - e0
        c1 = v1 - e1
        c2 = v2 - e2
        fp[i] = weight * (c0 * c0 + c1 * c1 + c2 * c2)


@jit
def settle(reward, penalty, returns, collided, terminated_in, truncated_in, step, horizon, success_ends, terminated,
           truncated, done, rewards, dones):
    """The VecEnv's bookkeeping of one core step in one pass. ``reward`` ``(B, N)`` less the residual
    penalty ``penalty`` ``(B, N)`` (none where it has no rows), in place, and added to the episode
    returns ``returns`` ``(B, N)``. ``terminated`` / ``truncated`` ``(B,)``: the core's
    ``terminated_in`` / ``truncated_in`` where ``success_ends``, else ``collided`` and "at the
    horizon (``step`` ``(B,)`` ≥ ``horizon``) and not collided". ``done`` ``(B,)`` = terminated or
    truncated; ``rewards`` ``(B·N,)`` float32 and ``dones`` ``(B·N,)`` bool: each lane's for each
    of its followers. The VecEnv's numpy operations, with their results bit for bit."""
    nb, nn = reward.shape[0], reward.shape[1]
    has_penalty = penalty.shape[0] > 0
    for bi in range(nb):
        if success_ends:
            term = terminated_in[bi]
            trunc = truncated_in[bi]
        else:
            term = collided[bi]
            trunc = step[bi] >= horizon and not term
        terminated[bi] = term
        truncated[bi] = trunc
        d = term or trunc
        done[bi] = d
        for n in range(nn):
            r = reward[bi, n]
            if has_penalty:
                r = r - penalty[bi, n]
                reward[bi, n] = r
            returns[bi, n] += r
            rewards[bi * nn + n] = r
            dones[bi * nn + n] = d


def _observe_args(state) -> tuple:
    c = state.config
    return bodies(state), tuple(state.obstacle_field()), (float(c.pos_scale), float(c.v_max), int(c.num_obstacle_obs))


def selection_cache(state) -> np.ndarray:
    """A new selection cache for :func:`observe_residual_into` and :func:`observe_rows_into`:
    ``(B, N, K)`` int64 (K = ``num_obstacle_obs``), holding no selection yet (−1)."""
    c = state.config
    return np.full((state.num_envs, state.num_followers, int(c.num_obstacle_obs)), -1, dtype=np.int64)


def _cache(state, cache: np.ndarray) -> np.ndarray:
    """``cache`` where it is one :func:`selection_cache` of ``state``'s shape makes, else a ValueError."""
    want = (state.num_envs, state.num_followers, int(state.config.num_obstacle_obs))
    if not (isinstance(cache, np.ndarray) and cache.dtype == np.int64 and cache.shape == want
            and cache.flags.c_contiguous and cache.flags.writeable):
        raise ValueError(f"observation selection cache: need a writeable C-contiguous int64 array of shape {want}, "
                         f"got {type(cache).__name__} {getattr(cache, 'dtype', '')} {getattr(cache, 'shape', '')}")
    return cache


def observe_residual_into(state, expert: np.ndarray, out: np.ndarray, nearest: np.ndarray, rows: np.ndarray,
                          cache: np.ndarray) -> None:
    """The residual observation of ``state``'s lanes ``rows`` (int64) into ``out`` ``(B, N, dim + 3)``
    float32 and their followers' smallest active clearances into ``nearest`` ``(B, N)``
    (:func:`vapf_env._numba.observation.observe_residual`); ``expert`` ``(B, N, 3)`` float64;
    ``cache`` a :func:`selection_cache` (the observation is the same whatever it holds)."""
    launch(observe_residual, len(rows), *_observe_args(state), np.ascontiguousarray(expert, dtype=np.float64), out,
           nearest, rows, _cache(state, cache))


def observe_rows_into(state, out: np.ndarray, rows: np.ndarray, cache: np.ndarray) -> None:
    """The follower observation of ``state``'s lanes ``rows`` (int64) into ``out`` ``(B, N, dim)``
    float32 (:func:`vapf_env._numba.observation.observe_followers_rows`); ``cache`` a
    :func:`selection_cache`."""
    launch(observe_followers_rows, len(rows), *_observe_args(state), out, rows, _cache(state, cache))
