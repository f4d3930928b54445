"""The VecEnv adapter's kernels: the residual composition (:func:`vapf_env.residual.apply_residual`
and :func:`vapf_env.residual.residual_penalty` in one pass) and the residual observation with the
fade's clearances (:func:`vapf_env._numba.observation.observe_residual`), into preallocated
buffers. The same formulas in the same order as the numpy functions, so the results are equal
bit for bit (tests/envs/test_vec_env.py)."""

from __future__ import annotations

import numpy as np

from . import jit, launch
from .arrays import bodies
from .observation import observe_followers_rows, observe_residual

__all__ = ["compose", "observe_residual_into", "observe_rows_into", "selection_cache"]


@jit
def compose(a, expert, nearest, gate, formation, scale, a_max, weight, applied, accel, penalty):
    """The applied actions of the residuals ``a`` ``(B, N, 3)`` (finite) on the expert's ``expert``
    ``(B, N, 3)``: ``applied = clip(e + scale · clip(w · clip(a, -1, 1), -1, 1), -1, 1)`` with the
    fade ``w = clip(δ / gate, 0, 1)`` of the smallest active clearance ``nearest`` ``(B, N)`` (of the
    follower, or the formation's minimum with ``formation``; no fade with ``gate`` <= 0), into
    ``applied``; ``accel`` = applied · a_max [m/s²]; ``penalty`` ``(B, N)`` = weight · |applied − e|²."""
    nb, nn = expert.shape[0], expert.shape[1]
    for bi in range(nb):
        lane_min = np.inf
        if formation:
            for n in range(nn):
                if nearest[bi, n] < lane_min:
                    lane_min = nearest[bi, n]
        for n in range(nn):
            w = 1.0
            if gate > 0:
                d = lane_min if formation else nearest[bi, n]
                w = min(max(d / gate, 0.0), 1.0)
            sq = 0.0
            for k in range(3):
                r = min(max(a[bi, n, k], -1.0), 1.0)
                if gate > 0:
                    r = r * w
                r = min(max(r, -1.0), 1.0)
                e = expert[bi, n, k]
                v = min(max(e + scale * r, -1.0), 1.0)
                applied[bi, n, k] = v
                accel[bi, n, k] = v * a_max
                corr = v - e
                if k == 0:
                    sq = corr * corr
                else:
                    sq = sq + corr * corr
            penalty[bi, n] = weight * sq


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
