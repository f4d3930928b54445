"""The residual machinery shared by the residual adapters (no SB3, no torch).

A residual policy outputs ``a`` ``(B, N, 3)``; the action applied to the env is

    applied = clip(e + scale · w · clip(a, -1, 1), -1, 1)   per component,

with e the expert's normalised action and w the clearance fade of a
:class:`vapf_env.config.ResidualConfig` (``scale``, ``gate``, ``fade``). The reward of each
follower then loses ``reward.residual · |applied − e|²`` (:func:`residual_penalty`). Every
residual adapter (:class:`vapf_env.vec_env.VecFormationEnv`, the wrappers in
:mod:`vapf_env.wrappers`), :class:`vapf_env.agents.residual.ResidualPolicy` and the teacher use these
functions, so the three agree bit for bit (docs/residual-learning.md).
"""

from __future__ import annotations

import numpy as np

from . import laws
from .config import EnvConfig, ResidualConfig, check_gains
from .observation import ObservationLayout
from .validation import all_finite

__all__ = ["resolve_residual", "expert_actions", "check_expert", "fade_weights", "shape_residual",
           "residual_action", "apply_residual", "residual_penalty", "residual_layout", "residual_observation"]


def resolve_residual(residual: ResidualConfig | None = None, scale: float | None = None) -> ResidualConfig:
    """``residual`` (default :class:`ResidualConfig`, the shipped recipe) with ``scale`` replacing
    its field when given (the shorthand ``ResidualParallelEnv(env, expert, scale=0.3)``)."""
    if residual is None:
        residual = ResidualConfig()
    if not isinstance(residual, ResidualConfig):
        raise TypeError(f"residual must be a vapf_env.config.ResidualConfig, got {type(residual).__name__}")
    return residual if scale is None else residual.replace(scale=scale)


def expert_actions(expert, state) -> np.ndarray:
    """The expert's normalised follower actions ``(B, N, 3)`` float64 for ``state``, checked."""
    out = np.asarray(expert(state), dtype=np.float64)
    want = (state.num_envs, state.num_followers, 3)
    if out.shape != want:
        raise ValueError(f"expert {type(expert).__name__} returned shape {out.shape}, expected {want}")
    if not all_finite(out):
        raise ValueError(f"expert {type(expert).__name__} returned NaN or inf actions")
    return out


def check_expert(expert, config: EnvConfig) -> None:
    """Raise ``ValueError`` if the expert belongs with another env ``leader`` mode than ``config``'s,
    or if its explicit ``gains`` differ from ``config.gains`` (:func:`vapf_env.config.check_gains`)."""
    mode = getattr(expert, "leader_mode", None)
    if mode is not None and mode != config.leader:
        raise ValueError(f"expert {type(expert).__name__} belongs with leader={mode!r} but the env has "
                         f"leader={config.leader!r}; build the env with leader={mode!r}")
    check_gains(getattr(expert, "gains", None), config.gains, f"expert {type(expert).__name__}")


def fade_weights(residual: ResidualConfig, state) -> np.ndarray:
    """The fade w ``(B, N)`` in [0, 1]: clip(δ / gate, 0, 1) by the smallest normalised clearance δ
    to an active obstacle (of the follower, or of the formation with ``fade="formation"``); ones
    with ``gate`` = 0 or no obstacle."""
    w = np.ones((state.num_envs, state.num_followers))
    if residual.gate <= 0 or state.num_obstacles == 0:
        return w
    field = state.obstacle_field()
    _, delta, _ = laws.clearance(state.pos, field)  # (B, N, M)
    nearest = np.min(np.where(field.active[:, None, :], delta, np.inf), axis=2)  # (B, N)
    if residual.fade == "formation":
        nearest = np.broadcast_to(nearest.min(axis=1, keepdims=True), nearest.shape)
    return np.clip(nearest / residual.gate, 0.0, 1.0)


def shape_residual(residual: ResidualConfig, a: np.ndarray, state) -> np.ndarray:
    """The residual ``a`` ``(B, N, 3)`` clipped to [-1, 1] and faded: ``clip(a, -1, 1) · w`` float64.
    Raises ``ValueError`` on a wrong shape or NaN/inf."""
    r = np.asarray(a, dtype=np.float64)
    want = (state.num_envs, state.num_followers, 3)
    if r.shape != want:
        raise ValueError(f"residual must have shape {want}, got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("residual contains NaN or inf")
    r = np.clip(r, -1.0, 1.0)
    return r * fade_weights(residual, state)[..., None] if residual.gate > 0 else r


def residual_action(expert_action: np.ndarray, residual: np.ndarray, scale: float) -> np.ndarray:
    """``clip(expert + scale · clip(residual, -1, 1), -1, 1)`` per component (the action Box).

    The clip is per component so that the result lies in ``Box(-1, 1, (3,))`` (μ is then
    norm-clipped to a_max by the dynamics). With a zero residual and an expert of norm ≤ 1 the
    result is the expert action, bit for bit.
    """
    return np.clip(expert_action + scale * np.clip(residual, -1.0, 1.0), -1.0, 1.0)


def apply_residual(residual: ResidualConfig, expert_action: np.ndarray, a: np.ndarray, state) -> np.ndarray:
    """The applied normalised actions ``(B, N, 3)``: the expert's ``(B, N, 3)`` plus the shaped,
    scaled residual ``a`` ``(B, N, 3)`` (module docstring)."""
    return residual_action(expert_action, shape_residual(residual, a, state), residual.scale)


def residual_penalty(weight: float, applied: np.ndarray, expert_action: np.ndarray) -> np.ndarray:
    """``weight · |applied − expert|²`` over the last axis ``(..., 3) -> (...)``: the reward's
    residual term (normalised action units; ``weight`` is ``config.reward.residual``)."""
    corr = np.asarray(applied, dtype=np.float64) - expert_action
    return weight * (corr * corr).sum(axis=-1)


def residual_layout(layout: ObservationLayout) -> ObservationLayout:
    """``layout`` followed by the field ``expert_action`` (3, in [-1, 1])."""
    return layout.extend("expert_action", 3, -1.0, 1.0)


def residual_observation(obs: np.ndarray, state, expert_action: np.ndarray) -> np.ndarray:
    """The residual adapters' lane observation ``(B, N, D + 3)`` float32: the follower observation
    ``obs`` ``(B, N, D)`` (:func:`vapf_env.observation.observe_followers`), then ``expert_action``
    ``(B, N, 3)`` (:func:`residual_layout`)."""
    obs = np.asarray(obs)
    expert_action = np.asarray(expert_action)
    want = (state.num_envs, state.num_followers)
    if obs.ndim != 3 or obs.shape[:2] != want:
        raise ValueError(f"residual_observation: obs must be (B, N, D) with (B, N) = {want}, got {obs.shape}")
    if expert_action.shape != want + (3,):
        raise ValueError(f"residual_observation: expert_action must be {want + (3,)}, got {expert_action.shape}")
    return np.concatenate([obs, expert_action.astype(np.float32)], axis=2)
