"""Gymnasium single-agent (centralised) view: one agent controls all N followers."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import EnvConfig
from .parallel import FormationParallelEnv

__all__ = ["FormationEnv"]


class FormationEnv(gym.Env):
    """Centralised drone-formation env, id ``vapf_env/Formation-v0``.

    ## Description
    The PettingZoo env (:class:`FormationParallelEnv`) seen as one agent.

    ## Action Space
    ``Box(-1, 1, (3N,), float32)``: the followers' normalised μ, follower 0 first.

    ## Observation Space
    ``Box(float32, (N·D,))``: the N follower observations concatenated (layout
    :attr:`layout` per follower).

    ## Rewards
    The mean of the followers' shaped rewards.

    ## Starting State / Episode End / Arguments
    As :class:`FormationParallelEnv`; ``leader="agent"`` is not supported here.

    ## Version History
    v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    def __init__(self, scenario: Any = "paper", render_mode: str | None = None, config: EnvConfig | None = None,
                 **overrides: Any):
        self.penv = FormationParallelEnv(scenario, render_mode=render_mode, config=config, **overrides)
        if self.penv.has_leader_agent:
            raise ValueError("FormationEnv (centralised) does not support leader='agent'; use parallel_env")
        self.render_mode = render_mode
        self.config = self.penv.config
        self.layout = self.penv.layout
        self.names = self.penv.follower_names
        n = len(self.names)
        sp = self.penv.observation_spaces[self.names[0]]
        self.observation_space = spaces.Box(np.tile(sp.low, n), np.tile(sp.high, n), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (3 * n,), np.float32)

    @property
    def core(self):
        return self.penv.core

    def _flat(self, obs: dict) -> np.ndarray:
        return np.concatenate([obs[a] for a in self.names]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self.penv.reset(seed=seed, options=options)
        return self._flat(obs), {}

    def step(self, action):
        from .validation import as_batched_actions

        arr = as_batched_actions(action, (3 * len(self.names),), "action")
        acts = {a: arr[3 * i: 3 * i + 3] for i, a in enumerate(self.names)}
        obs, rew, term, trunc, infos = self.penv.step(acts)
        info = dict(infos[self.names[0]])
        info.pop("bank", None)
        info["followers"] = {a: infos[a] for a in self.names}
        reward = float(np.mean([rew[a] for a in self.names]))
        return self._flat(obs), reward, bool(term[self.names[0]]), bool(trunc[self.names[0]]), info

    def render(self):
        return self.penv.render()

    def close(self) -> None:
        self.penv.close()
