"""Input validation shared by the adapters: every bad input gets a clear error that names
what is wrong, before anything reaches numpy."""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

__all__ = ["as_action", "check_action_dict", "as_batched_actions", "bound_actions", "to_accel", "ACTION_RESCALE_ABOVE",
           "POLICY_DTYPES", "MAX_NUM_ENVS", "check_num_envs", "all_finite"]

#: a normalised action whose largest component exceeds this is first divided by that component
#: (the same direction, so the same μ after the dynamics' norm clip to a_max), so that scaling by
#: a_max and squaring cannot overflow; below it the action reaches the dynamics unchanged
ACTION_RESCALE_ABOVE = 1e6
#: the action dtypes the adapters' one-call path takes (Backend.scaled_actions; native byte order:
#: any other array takes the checked path)
POLICY_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
#: the most environments one adapter (or one vapf-eval batch) holds: each costs memory up front
MAX_NUM_ENVS = 100_000


def check_num_envs(value, who: str = "num_envs") -> int:
    """``value`` as an int in [1, :data:`MAX_NUM_ENVS`]; ``ValueError`` naming ``who`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{who} must be an int, got {value!r}")
    if not 1 <= value <= MAX_NUM_ENVS:
        raise ValueError(f"{who} must be in [1, {MAX_NUM_ENVS}] (MAX_NUM_ENVS), got {value}")
    return int(value)


def bound_actions(arr: np.ndarray) -> np.ndarray:
    """Normalised actions ``(..., 3)`` float64 (finite) with every row whose largest component
    exceeds :data:`ACTION_RESCALE_ABOVE` divided by that component (in place when possible)."""
    if np.abs(arr).max(initial=0.0) <= ACTION_RESCALE_ABOVE:  # the usual case, in one flat reduction (NaN
        return arr  # fails it); a max along the last axis of 3 costs ~40 ns a row: 0.5 ms at B·N = 12,288
    m = np.abs(arr).max(axis=-1)
    big = m > ACTION_RESCALE_ABOVE
    if big.any():
        arr = np.array(arr, dtype=np.float64, copy=True)
        arr[big] /= m[big][..., None]
    return arr


def to_accel(actions: np.ndarray, a_max: float) -> np.ndarray:
    """μ = a · a_max [m/s²] of finite normalised actions ``(..., 3)``, huge ones first brought
    into range by :func:`bound_actions`; the dynamics then norm-clip μ to a_max."""
    return bound_actions(actions) * a_max


def as_action(value, name: str, size: int = 3) -> np.ndarray:
    """Convert one agent's action to a finite float64 vector of ``size``; raise ValueError
    naming ``name`` otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action for {name!r} cannot be converted to float: {value!r}") from exc
    if arr.shape != (size,):
        raise ValueError(f"action for {name!r} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action for {name!r} contains NaN or inf: {arr.tolist()}")
    return arr


def check_action_dict(actions, agents: Iterable[str], possible: Iterable[str]) -> None:
    """Every live agent must have an action and no key may be unknown (KeyError otherwise)."""
    if not isinstance(actions, Mapping):
        raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
    agents = list(agents)
    possible = set(possible)
    unknown = sorted(set(actions) - possible)
    if unknown:
        raise KeyError(f"unknown agent name(s) {unknown}; agents are {sorted(possible)}")
    missing = [a for a in agents if a not in actions]
    if missing:
        raise KeyError(f"missing action(s) for agent(s) {missing}")


def as_batched_actions(actions, shape: tuple[int, ...], what: str = "actions") -> np.ndarray:
    """Validate a batched action array of exactly ``shape`` (finite floats)."""
    try:
        arr = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} cannot be converted to float") from exc
    if arr.shape != tuple(shape):
        raise ValueError(f"{what} must have shape {tuple(shape)}, got {arr.shape}")
    if not all_finite(arr):
        where = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ValueError(f"{what} contain NaN or inf (first at index {where})")
    return arr


def all_finite(arr: np.ndarray) -> bool:
    """Whether every entry of the float array ``arr`` is finite: its sum is (NaN and ±inf
    propagate through a sum) or, where the sum overflowed, the entry-wise test says so. One
    reduction instead of a boolean array and its reduction (what costs at large batches)."""
    return bool(np.isfinite(arr.sum())) or bool(np.isfinite(arr).all())
