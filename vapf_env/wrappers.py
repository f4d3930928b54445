"""Residual wrappers: the agent's action is a correction on top of an expert.

Both wrappers take ANY expert as an argument (``vapf_env`` never imports ``agents``):

- :class:`ResidualParallelEnv` (PettingZoo) needs ``expert.actions(env) -> {agent: (3,)}``;
- :class:`ResidualActionEnv` (Gymnasium, the centralised ``Formation-v0``) needs
  ``expert(state) -> (B, N, 3)``.

The applied action is ``clip(expert + scale · clip(a, -1, 1), -1, 1)`` per component
(:func:`vapf_env.vec_env.residual_action`), so it stays in the action Box; a zero action
reproduces the expert bit for bit. Each wrapper appends the expert's action to the
observation (field ``expert_action`` of :attr:`layout`) and subtracts the reward's residual penalty ``reward.residual · |applied − expert|²`` per
follower, as the batched VecEnv does.

The expert is evaluated once per state (at reset and after every step); the value is cached
and used both in the observation and for the next action. These wrappers are stateful (the
cached expert action), in the sense of Gymnasium's ``stateful_*`` wrappers.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from .validation import as_action, as_batched_actions, check_action_dict
from .vec_env import ResidualShape, check_expert_leader, expert_actions, residual_action

__all__ = ["ResidualParallelEnv", "ResidualActionEnv", "residual_action"]


def _check_scale(scale) -> float:
    s = float(scale)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"residual scale must be a finite number > 0, got {scale!r}")
    return s


class ResidualParallelEnv(BaseParallelWrapper):
    """PettingZoo residual wrapper: ``action = clip(expert + scale · a, -1, 1)`` per follower.

    Args:
        env: a :class:`vapf_env.FormationParallelEnv` (``leader`` not ``"agent"``).
        expert: object with ``actions(env) -> {follower: (3,)}`` normalised actions (and
            optionally ``leader_mode``, checked against the env's ``leader``).
        scale: residual scale (> 0).
        gate, fade: the :class:`vapf_env.vec_env.ResidualShape` of the residuals (default off).

    Observation per follower: the env's follower observation + ``expert_action`` (3).
    ``infos[agent]["expert_action"]`` and ``["applied_action"]`` report both actions.
    """

    def __init__(self, env, expert, scale: float = 0.3, gate: float = 0.0, fade: str | None = None):
        super().__init__(env)
        base = env.unwrapped
        self.residual_shape = ResidualShape(gate, fade)
        if getattr(base, "has_leader_agent", False):
            raise ValueError("ResidualParallelEnv does not support leader='agent'")
        if not hasattr(expert, "actions"):
            raise ValueError(f"expert must have actions(env) -> dict, got {type(expert).__name__}")
        check_expert_leader(expert, base.config)
        self.expert = expert
        self.scale = _check_scale(scale)
        self.config = base.config
        self.follower_names = list(base.follower_names)
        self.layout = base.layout.extend("expert_action", 3, -1.0, 1.0)
        low, high = self.layout.bounds()
        space = spaces.Box(low, high, dtype=np.float32)
        self.observation_spaces = {a: space for a in self.follower_names}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (3,), np.float32) for a in self.follower_names}
        self._expert: dict[str, np.ndarray] | None = None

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

    def _expert_now(self) -> dict[str, np.ndarray]:
        ex = self.expert.actions(self.env.unwrapped)
        out = {}
        for a in self.follower_names:
            if a not in ex:
                raise ValueError(f"expert {type(self.expert).__name__} gave no action for {a!r}")
            out[a] = as_action(ex[a], f"expert action of {a}")
        self._expert = out
        return out

    def _extend(self, obs: dict) -> dict:
        ex = self._expert_now()
        return {a: np.concatenate([obs[a], ex[a].astype(np.float32)]) for a in obs}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._extend(obs), infos

    def step(self, actions: dict):
        if self._expert is None:
            raise RuntimeError("step() called before reset()")
        check_action_dict(actions, self.env.agents, self.follower_names)
        residuals = {a: as_action(actions[a], a) for a in self.env.agents}
        if self.residual_shape.active:
            # the agents of a formation act together (all end together), in follower order
            stacked = np.stack([residuals.get(a, np.zeros(3)) for a in self.follower_names])[None]
            shaped = self.residual_shape.apply(stacked, self.core.state)[0]
            residuals = {a: shaped[i] for i, a in enumerate(self.follower_names) if a in residuals}
        applied, corr = {}, {}
        for a in self.env.agents:
            e = self._expert[a]
            act = residual_action(e, residuals[a], self.scale)
            applied[a] = act
            corr[a] = act - e
        obs, rewards, terms, truncs, infos = self.env.step(applied)
        w = self.config.reward.residual
        for a in rewards:
            rewards[a] = float(rewards[a] - w * float(np.dot(corr[a], corr[a])))
            infos[a]["expert_action"] = self._expert[a].astype(np.float32)
            infos[a]["applied_action"] = applied[a].astype(np.float32)
        return self._extend(obs), rewards, terms, truncs, infos


class ResidualActionEnv(gym.Wrapper):
    """Gymnasium residual wrapper for ``vapf_env/Formation-v0`` (centralised, ``Box(-1, 1, (3N,))``).

    ``action = clip(expert + scale · a, -1, 1)`` with the expert's ``(1, N, 3)`` batched output
    flattened follower-major. The observation is the env's ``(N·D,)`` followed by the expert's
    flattened action ``(3N,)``.
    ``info["expert_action"]`` / ``["applied_action"]`` report both.

    Args:
        env: a Gymnasium env whose ``unwrapped`` is :class:`vapf_env.gym_env.FormationEnv`.
        expert: callable ``expert(state) -> (1, N, 3)`` normalised actions.
        scale: residual scale (> 0).
        gate, fade: the :class:`vapf_env.vec_env.ResidualShape` of the residuals (default off).
    """

    def __init__(self, env: gym.Env, expert, scale: float = 0.3, gate: float = 0.0, fade: str | None = None):
        super().__init__(env)
        base = env.unwrapped
        self.residual_shape = ResidualShape(gate, fade)
        if not hasattr(base, "core"):
            raise ValueError(f"ResidualActionEnv needs a vapf_env FormationEnv, got {type(base).__name__}")
        if not callable(expert):
            raise ValueError(f"expert must be callable as expert(state) -> (B, N, 3), got {expert!r}")
        check_expert_leader(expert, base.config)
        self.expert = expert
        self.scale = _check_scale(scale)
        self.n = len(base.names)
        inner = env.observation_space
        low = [inner.low, -np.ones(3 * self.n, np.float32)]
        high = [inner.high, np.ones(3 * self.n, np.float32)]
        self.observation_space = spaces.Box(np.concatenate(low), np.concatenate(high), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (3 * self.n,), np.float32)
        self._expert: np.ndarray | None = None

    def _extend(self, obs: np.ndarray) -> np.ndarray:
        state = self.env.unwrapped.core.state
        self._expert = expert_actions(self.expert, state)[0].reshape(-1)
        return np.concatenate([obs, self._expert.astype(np.float32)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._extend(obs), info

    def step(self, action):
        if self._expert is None:
            raise RuntimeError("step() called before reset()")
        a = as_batched_actions(action, (3 * self.n,), "residual action")
        if self.residual_shape.active:
            a = self.residual_shape.apply(a.reshape(1, self.n, 3), self.env.unwrapped.core.state).reshape(-1)
        e = self._expert
        applied = residual_action(e, a, self.scale)
        corr = (applied - e).reshape(self.n, 3)
        obs, reward, term, trunc, info = self.env.step(applied)
        w = self.env.unwrapped.config.reward.residual
        reward = float(reward - w * float(np.mean((corr * corr).sum(axis=1))))
        info["expert_action"] = e.astype(np.float32)
        info["applied_action"] = applied.astype(np.float32)
        return self._extend(obs), reward, term, trunc, info
