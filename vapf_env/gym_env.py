"""Gymnasium single-agent (centralised) env over the batched core with B = 1."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .backend import get_backend
from .config import EnvConfig
from .extras import warn_torch_threads
from .core import FormationCore
from .metrics import info_metrics
from .observation import follower_layout, observe_followers
from .parallel import lane_results
from .render import Trail
from .validation import ACTION_RESCALE_ABOVE, POLICY_DTYPES, as_batched_actions, to_accel

__all__ = ["FormationEnv", "centralised_spaces"]



def centralised_spaces(core: FormationCore):
    """(follower layout, observation ``Box((N·D,))``, action ``Box(-1, 1, (3N,))``) of one
    environment of ``core``: the N follower observations / actions concatenated, follower 0 first."""
    n = core.num_followers
    layout = follower_layout(n, core.config.num_obstacle_obs)
    low, high = layout.bounds()
    obs = spaces.Box(np.tile(low, n), np.tile(high, n), dtype=np.float32)
    return layout, obs, spaces.Box(-1.0, 1.0, (3 * n,), np.float32)


class FormationEnv(gym.Env):
    """Centralised drone-formation env, id ``vapf_env/Formation-v0``.

    ## Description
    One agent controls all N followers of the formation of :class:`vapf_env.FormationParallelEnv`
    (docs/design.md); the virtual leader follows the env's leader law.

    ## Action Space
    ``Box(-1, 1, (3N,), float32)``: the followers' normalised μ (μ / a_max), follower 0 first.
    NaN/inf or a wrong shape raise ``ValueError``.

    ## Observation Space
    ``Box(float32, (N·D,))``: the N follower observations concatenated, each with the named
    slices of :attr:`layout` (:func:`vapf_env.observation.follower_layout`).

    ## Rewards
    The mean of the followers' shaped rewards (:class:`vapf_env.config.RewardWeights`).

    ## Starting State / Episode End
    As :class:`vapf_env.FormationParallelEnv`: termination on a collision or success, truncation at
    the horizon. ``info`` holds follower 0's aircraft mapping (alpha, beta, lift, thrust),
    ``formation_error`` [m], ``collided``, ``followers`` (each follower's info) and, when the
    episode ends, ``metrics`` (the episode metrics, docs/metrics.md; ``info["episode"]`` is left
    to SB3's ``Monitor`` and Gymnasium's ``RecordEpisodeStatistics``, which write ``r``, ``l``, ``t``
    there).

    ## Arguments
    ``scenario`` (name, file or Scenario), ``render_mode`` (None, "rgb_array", "human"),
    ``config`` and any :class:`vapf_env.config.EnvConfig` option as keyword; ``leader="agent"``
    is not supported here (use ``parallel_env``).

    ## Version History
    v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    def __init__(self, scenario: Any = "paper", render_mode: str | None = None, config: EnvConfig | None = None,
                 **overrides: Any):
        if render_mode not in (None, "human", "rgb_array"):
            raise ValueError(f"render_mode must be None, 'human' or 'rgb_array', got {render_mode!r}")
        warn_torch_threads("vapf_env/Formation-v0")
        self.core = FormationCore(scenario, num_envs=1, config=config, **overrides)
        self.config = self.core.config
        self._a_max = float(self.config.a_max)
        if self.config.leader == "agent":
            raise ValueError("FormationEnv (centralised) does not support leader='agent'; use parallel_env")
        self.render_mode = render_mode
        self.names = [f"follower_{i}" for i in range(self.core.num_followers)]
        self.layout, self.observation_space, self.action_space = centralised_spaces(self.core)
        self._trail = Trail(render_mode)
        self._ended = False

    def _obs(self) -> np.ndarray:
        return observe_followers(self.core.state)[0].reshape(-1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset(seed=seed)
        self._ended = False
        self._trail.reset(self.core.state)
        return self._obs(), {}

    def step(self, action):
        if not self.core.started:
            raise RuntimeError("step() called before reset()")
        if self._ended:
            raise RuntimeError("step() called after the episode ended; call reset()")
        n = len(self.names)
        accel = None
        if type(action) is np.ndarray and action.dtype in POLICY_DTYPES and action.shape == (3 * n,):
            # (a policy's action) checked and scaled in one backend call: Backend.scaled_actions
            accel = self.core.backend.scaled_actions(tuple(action.reshape(n, 3)), self._a_max, ACTION_RESCALE_ABOVE)
        if accel is None:  # anything else, or out of range: checked (the errors name what is wrong)
            a = as_batched_actions(action, (3 * n,), "action")
            accel = to_accel(a.reshape(1, n, 3), self.config.a_max)
        if get_backend() is self.core.backend:  # the observations' backend: the step and them in one call
            res, fobs = self.core.step_observe(accel)
            obs = fobs[0].reshape(-1)
        else:
            res = self.core.step(accel)
            obs = None
        self._trail.append(self.core.state)
        _, followers, term, trunc = lane_results(res, self.names)
        if term or trunc:
            ep = info_metrics(self.core.episode_metrics(0))
            for a in self.names:
                followers[a]["metrics"] = dict(ep)
            self._ended = True
        info = dict(followers[self.names[0]])
        info.pop("bank", None)
        info["followers"] = followers
        if self.render_mode == "human":
            self.render()
        # (the mean as numpy's: its sum over the count; the sum alone is a cheaper call at B = 1)
        return self._obs() if obs is None else obs, float(res.reward[0].sum()) / n, term, trunc, info

    def render(self):
        return self._trail.frame(self.core.state)

    def close(self) -> None:
        self._trail.close()
