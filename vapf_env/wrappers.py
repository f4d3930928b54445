"""Residual and safety wrappers (no SB3 needed).

Residual wrappers: the agent's action is a correction on top of an expert.

Both wrappers take ANY expert as an argument (``vapf_env`` never imports ``agents``):

- :class:`ResidualParallelEnv` (PettingZoo) needs ``expert.actions(env) -> {agent: (3,)}``;
- :class:`ResidualActionEnv` (Gymnasium, the centralised ``Formation-v0``) needs
  ``expert(state) -> (B, N, 3)``.

The applied action is ``clip(expert + scale · w · clip(a, -1, 1), -1, 1)`` per component, w the
clearance fade of the :class:`vapf_env.config.ResidualConfig` (:func:`vapf_env.residual.apply_residual`),
so it stays in the action Box; a zero action reproduces the expert bit for bit. Each wrapper appends
the expert's action to the observation (field ``expert_action``) and subtracts the reward's residual
penalty ``reward.residual · |applied − expert|²`` per follower (:func:`vapf_env.residual.residual_penalty`),
as :class:`vapf_env.vec_env.VecFormationEnv` does.

The expert is evaluated once per state (at reset and after every step) and cached for the next
action: these wrappers are stateful, in the sense of Gymnasium's ``stateful_*`` wrappers.

Safety wrappers (:class:`SafetyParallelEnv`, :class:`SafetyActionEnv`; the SB3 VecEnv takes
``VecFormationEnv(..., safety=SafetyConfig())``): the action that reaches the env is filtered by
:func:`vapf_env.safety.filter_state` (docs/design.md, "Safety filter"). They wrap the base env
directly, so that a residual wrapper goes outside and the filter acts on the composed, applied
action: ``ResidualParallelEnv(SafetyParallelEnv(env), expert)`` (the residual penalty stays that of
the composed action; ``applied_action`` and ``safe_action`` in the info show both). Nothing is
filtered unless an env is wrapped (and ``SafetyConfig(enabled=False)`` passes the actions through
unchanged).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from .config import ResidualConfig, SafetyConfig
from .residual import (apply_residual, check_expert, expert_actions, residual_action, residual_layout,
                       residual_penalty, resolve_residual)
from .safety import InterventionMonitor, filter_state
from .validation import as_action, as_batched_actions, check_action_dict, to_accel

__all__ = ["ResidualParallelEnv", "ResidualActionEnv", "SafetyParallelEnv", "SafetyActionEnv", "residual_action",
           "safe_actions"]


class ResidualParallelEnv(BaseParallelWrapper):
    """PettingZoo residual wrapper: ``action = clip(expert + scale · w · a, -1, 1)`` per follower.

    Args:
        env: a :class:`vapf_env.FormationParallelEnv` (``leader`` not ``"agent"``).
        expert: object with ``actions(env) -> {follower: (3,)}`` normalised actions (and
            optionally ``leader_mode`` and ``gains``, checked against the env's).
        residual: the :class:`vapf_env.config.ResidualConfig` (default: the shipped recipe).
        scale: shorthand that replaces ``residual.scale``.

    Observation per follower: the env's follower observation + ``expert_action`` (3).
    ``infos[agent]["expert_action"]`` and ``["applied_action"]`` report both actions.
    """

    def __init__(self, env, expert, residual: ResidualConfig | None = None, *, scale: float | None = None):
        super().__init__(env)
        base = env.unwrapped
        if getattr(base, "has_leader_agent", False):
            raise ValueError("ResidualParallelEnv does not support leader='agent'")
        if not hasattr(expert, "actions"):
            raise ValueError(f"expert must have actions(env) -> dict, got {type(expert).__name__}")
        check_expert(expert, base.config)
        self.expert = expert
        self.residual = resolve_residual(residual, scale)
        self.config = base.config
        self.follower_names = list(base.follower_names)
        self.layout = residual_layout(base.layout)
        low, high = self.layout.bounds()
        space = spaces.Box(low, high, dtype=np.float32)
        self.observation_spaces = {a: space for a in self.follower_names}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (3,), np.float32) for a in self.follower_names}
        self._expert: np.ndarray | None = None  # (N, 3) float64, follower order

    def observation_space(self, agent: str):
        if agent not in self.observation_spaces:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.follower_names}")
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        if agent not in self.action_spaces:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.follower_names}")
        return self.action_spaces[agent]

    @property
    def core(self):
        return self.env.unwrapped.core

    def _extend(self, obs: dict) -> dict:
        ex = self.expert.actions(self.env.unwrapped)
        missing = [a for a in self.follower_names if a not in ex]
        if missing:
            raise ValueError(f"expert {type(self.expert).__name__} gave no action for {missing}")
        self._expert = np.stack([as_action(ex[a], f"expert action of {a}") for a in self.follower_names])
        idx = {a: i for i, a in enumerate(self.follower_names)}
        return {a: np.concatenate([obs[a], self._expert[idx[a]].astype(np.float32)]) for a in obs}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._extend(obs), infos

    def step(self, actions: dict):
        if self._expert is None:
            raise RuntimeError("step() called before reset()")
        check_action_dict(actions, self.env.agents, self.follower_names)
        # the followers of a formation act together (all end together), in follower order
        a = np.stack([as_action(actions[n], n) for n in self.follower_names])[None]
        applied = apply_residual(self.residual, self._expert[None], a, self.core.state)[0]
        penalty = residual_penalty(self.config.reward.residual, applied, self._expert)
        obs, rewards, terms, truncs, infos = self.env.step(dict(zip(self.follower_names, applied)))
        for i, n in enumerate(self.follower_names):
            rewards[n] = float(rewards[n] - penalty[i])
            infos[n]["expert_action"] = self._expert[i].astype(np.float32)
            infos[n]["applied_action"] = applied[i].astype(np.float32)
        return self._extend(obs), rewards, terms, truncs, infos


class ResidualActionEnv(gym.Wrapper):
    """Gymnasium residual wrapper for ``vapf_env/Formation-v0`` (centralised, ``Box(-1, 1, (3N,))``).

    ``action = clip(expert + scale · w · a, -1, 1)`` with the expert's ``(1, N, 3)`` batched output
    flattened follower-major. The observation is the env's ``(N·D,)`` followed by the expert's
    flattened action ``(3N,)``; the reward loses the followers' mean residual penalty.
    ``info["expert_action"]`` / ``["applied_action"]`` report both ``(3N,)``.

    Args:
        env: a Gymnasium env whose ``unwrapped`` is :class:`vapf_env.gym_env.FormationEnv`.
        expert: callable ``expert(state) -> (1, N, 3)`` normalised actions.
        residual: the :class:`vapf_env.config.ResidualConfig` (default: the shipped recipe).
        scale: shorthand that replaces ``residual.scale``.
    """

    def __init__(self, env: gym.Env, expert, residual: ResidualConfig | None = None, *,
                 scale: float | None = None):
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "core"):
            raise ValueError(f"ResidualActionEnv needs a vapf_env FormationEnv, got {type(base).__name__}")
        if not callable(expert):
            raise ValueError(f"expert must be callable as expert(state) -> (B, N, 3), got {expert!r}")
        check_expert(expert, base.config)
        self.expert = expert
        self.residual = resolve_residual(residual, scale)
        self.n = base.core.num_followers
        inner = env.observation_space
        self.observation_space = spaces.Box(np.concatenate([inner.low, -np.ones(3 * self.n, np.float32)]),
                                            np.concatenate([inner.high, np.ones(3 * self.n, np.float32)]),
                                            dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (3 * self.n,), np.float32)
        self._expert: np.ndarray | None = None  # (1, N, 3) float64

    def _extend(self, obs: np.ndarray) -> np.ndarray:
        self._expert = expert_actions(self.expert, self.env.unwrapped.core.state)
        return np.concatenate([obs, self._expert.reshape(-1).astype(np.float32)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._extend(obs), info

    def step(self, action):
        if self._expert is None:
            raise RuntimeError("step() called before reset()")
        a = as_batched_actions(action, (3 * self.n,), "residual action").reshape(1, self.n, 3)
        base = self.env.unwrapped
        applied = apply_residual(self.residual, self._expert, a, base.core.state)
        penalty = residual_penalty(base.config.reward.residual, applied, self._expert)
        e, applied = self._expert.reshape(-1), applied.reshape(-1)
        obs, reward, term, trunc, info = self.env.step(applied)
        reward = float(reward - penalty.mean())
        info["expert_action"] = e.astype(np.float32)
        info["applied_action"] = applied.astype(np.float32)
        return self._extend(obs), reward, term, trunc, info


# ----------------------------------------------------------------------------- safety
def _safety_config(safety) -> SafetyConfig:
    safety = SafetyConfig() if safety is None else safety
    if not isinstance(safety, SafetyConfig):
        raise TypeError(f"safety must be a vapf_env.config.SafetyConfig, got {type(safety).__name__}")
    return safety


def safe_actions(state, actions: np.ndarray, safety: SafetyConfig, a_max: float):
    """(normalised actions ``(B, N, 3)``, intervened ``(B, N)``): ``actions`` (finite, normalised)
    through :func:`vapf_env.safety.filter_state` as μ = action · a_max. The rows it did not filter
    are ``actions``' own (bit for bit); a filtered row is its μ / a_max (norm ≤ 1, in the Box)."""
    mu, hit = filter_state(state, to_accel(actions, a_max), safety)
    out = np.array(actions, dtype=np.float64, copy=True)
    out[hit] = mu[hit] / a_max
    return out, hit


class SafetyParallelEnv(BaseParallelWrapper):
    """PettingZoo safety wrapper: the followers' actions are filtered before the env integrates them.

    Args:
        env: a :class:`vapf_env.FormationParallelEnv` itself (wrap a residual wrapper around this
            one, not this one around it: the filter must see the applied action).
        safety: the :class:`vapf_env.config.SafetyConfig` (default: margin 0.05 m, brake 0.7).

    The spaces, observations and rewards are the env's. A filtered follower's action is replaced
    by μ_safe / a_max; the others (and a ``leader`` agent's) reach the env unchanged.
    ``infos[follower]["safety_intervention"]`` (bool: filtered this step),
    ``["safety_intervention_rate"]`` (its fraction of filtered steps in this episode) and
    ``["safe_action"]`` (float32 (3,), what the env received); :attr:`intervention_rate` is the
    fraction of all follower-steps since construction.
    """

    def __init__(self, env, safety: SafetyConfig | None = None):
        from .parallel import FormationParallelEnv

        if not isinstance(env, FormationParallelEnv):
            raise ValueError("SafetyParallelEnv wraps a FormationParallelEnv itself, got "
                             f"{type(env).__name__}; put residual wrappers outside it: "
                             "ResidualParallelEnv(SafetyParallelEnv(env), expert)")
        super().__init__(env)
        self.safety = _safety_config(safety)
        self.follower_names = list(env.follower_names)
        self.monitor = InterventionMonitor(1, len(self.follower_names))

    @property
    def intervention_rate(self) -> float:
        return self.monitor.rate

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.monitor.reset()
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict):
        base = self.env
        if not base.core.started:
            raise RuntimeError("step() called before reset()")
        check_action_dict(actions, base.agents, base.possible_agents)
        names = self.follower_names
        a = np.stack([as_action(actions[n], n) for n in names])[None]
        safe, hit = safe_actions(base.core.state, a, self.safety, base.config.a_max)
        passed = dict(actions)
        for i in np.nonzero(hit[0])[0].tolist():
            passed[names[i]] = safe[0, i]
        obs, rewards, terms, truncs, infos = base.step(passed)
        self.monitor.record(hit)
        rate = self.monitor.episode_rate()[0]
        for i, n in enumerate(names):
            infos[n]["safety_intervention"] = bool(hit[0, i])
            infos[n]["safety_intervention_rate"] = float(rate[i])
            infos[n]["safe_action"] = safe[0, i].astype(np.float32)
        return obs, rewards, terms, truncs, infos


class SafetyActionEnv(gym.Wrapper):
    """Gymnasium safety wrapper for ``vapf_env/Formation-v0`` (centralised ``Box(-1, 1, (3N,))``).

    Args: env: a Gymnasium env whose ``unwrapped`` is :class:`vapf_env.gym_env.FormationEnv`, with
    no action-changing wrapper in between (put :class:`ResidualActionEnv` outside this one);
    safety: the :class:`vapf_env.config.SafetyConfig`.

    ``info["safety_intervention"]`` (bool ``(N,)``), ``["safety_intervention_rate"]`` (float
    ``(N,)``, this episode) and ``["safe_action"]`` (float32 ``(3N,)``, what the env received);
    :attr:`intervention_rate` over all follower-steps since construction.
    """

    def __init__(self, env: gym.Env, safety: SafetyConfig | None = None):
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "core"):
            raise ValueError(f"SafetyActionEnv needs a vapf_env FormationEnv, got {type(base).__name__}")
        if isinstance(env, ResidualActionEnv):
            raise ValueError("SafetyActionEnv must be inside ResidualActionEnv: "
                             "ResidualActionEnv(SafetyActionEnv(env), expert)")
        self.safety = _safety_config(safety)
        self.n = base.core.num_followers
        self.monitor = InterventionMonitor(1, self.n)

    @property
    def intervention_rate(self) -> float:
        return self.monitor.rate

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.monitor.reset()
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        base = self.env.unwrapped
        if not base.core.started:
            raise RuntimeError("step() called before reset()")
        a = as_batched_actions(action, (3 * self.n,), "action").reshape(1, self.n, 3)
        safe, hit = safe_actions(base.core.state, a, self.safety, base.config.a_max)
        obs, reward, term, trunc, info = self.env.step(action if not hit.any() else safe.reshape(-1))
        self.monitor.record(hit)
        info["safety_intervention"] = hit[0].copy()
        info["safety_intervention_rate"] = self.monitor.episode_rate()[0]
        info["safe_action"] = safe.reshape(-1).astype(np.float32)
        return obs, reward, term, trunc, info
