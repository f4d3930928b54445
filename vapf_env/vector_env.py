"""Gymnasium ``VectorEnv`` over the batched core: B centralised formation envs in one array step."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import EnvConfig
from .extras import warn_torch_threads
from .core import FormationCore
from .gym_env import centralised_spaces
from .observation import observe_followers
from .render import Trail
from .validation import as_batched_actions, check_num_envs, to_accel

__all__ = ["FormationVectorEnv"]


class FormationVectorEnv(VectorEnv):
    """B copies of ``vapf_env/Formation-v0`` stepped by one :class:`vapf_env.core.FormationCore` call.

    ``gymnasium.make_vec("vapf_env/Formation-v0", num_envs=B, vectorization_mode="vector_entry_point")``
    builds it. Env i is step for step the single env :class:`vapf_env.gym_env.FormationEnv` seeded
    ``seed + i`` (as ``SyncVectorEnv`` would run it with same-step autoreset).

    ## Spaces
    ``single_action_space`` ``Box(-1, 1, (3N,), float32)`` (μ / a_max, follower 0 first) and
    ``single_observation_space`` ``Box(float32, (N·D,))`` (:attr:`layout` per follower);
    ``action_space`` / ``observation_space`` batch them to ``(B, 3N)`` / ``(B, N·D)``.

    ## Rewards, Episode End
    Per env as :class:`~vapf_env.gym_env.FormationEnv`: rewards ``(B,)`` the followers' mean,
    terminations ``(B,)`` on collision or success, truncations ``(B,)`` at the horizon.

    ## Autoreset (``metadata["autoreset_mode"] = AutoresetMode.SAME_STEP``)
    An env that ends is reset in the same step: the returned observation is the first of its new
    episode, and, as Gymnasium 1.x documents it, ``infos["final_obs"]`` (object array ``(B,)``)
    holds its last observation and ``infos["final_info"]`` its last info (``formation_error``,
    ``collided``, ``metrics``: the episode metrics of docs/metrics.md), masked by
    ``infos["_final_obs"]`` / ``infos["_final_info"]``. Every step ``infos["formation_error"]``
    ``(B,)`` [m] and ``infos["collided"]`` ``(B,)`` hold the other envs' values (mask
    ``infos["_formation_error"]``, ...: the envs that did not end). ``infos["episode"]`` is left to
    ``gymnasium.wrappers.vector.RecordEpisodeStatistics``.

    ## Seeding
    ``reset(seed=s)``: env i gets ``s + i``; ``seed=[s_0, ..., s_B-1]``: env i gets ``s_i``;
    None continues the envs' streams. ``options={"reset_mask": mask}`` resets only those envs.

    ## Arguments
    ``num_envs`` (B), ``scenario`` (name, file or Scenario), ``render_mode`` (None or
    "rgb_array": draws env 0), ``config`` and any :class:`vapf_env.config.EnvConfig` option as
    keyword (``leader="agent"`` is not supported).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25, "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 8, scenario: Any = "paper", render_mode: str | None = None,
                 config: EnvConfig | None = None, **overrides: Any):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        warn_torch_threads("FormationVectorEnv")
        num_envs = check_num_envs(num_envs, "FormationVectorEnv num_envs")
        self.core = FormationCore(scenario, num_envs=num_envs, config=config, **overrides)
        self.config = self.core.config
        if self.config.leader == "agent":
            raise ValueError("FormationVectorEnv (centralised) does not support leader='agent'")
        self.num_envs = self.core.num_envs
        self.render_mode = render_mode
        self.layout, self.single_observation_space, self.single_action_space = centralised_spaces(self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._trail = Trail(render_mode)

    def _obs(self) -> np.ndarray:
        return observe_followers(self.core.state).reshape(self.num_envs, -1)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        mask = (options or {}).get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array ({self.num_envs},) with a True entry, "
                                 f"got {mask!r}")
            if seed is not None:
                raise ValueError("reset(seed=..., options={'reset_mask': ...}): a partial reset continues the "
                                 "envs' streams; seed the whole batch instead")
        if isinstance(seed, (list, tuple)):
            self.core.seed_lanes(seed)
            seed = None
        else:
            super().reset(seed=seed)  # the VectorEnv's own np_random
        self.core.reset(seed=seed, mask=mask)
        if mask is None or mask[0]:
            self._trail.reset(self.core.state)
        return self._obs(), {}

    def step(self, actions):
        if not self.core.started:
            raise RuntimeError("step() called before reset()")
        b, n = self.num_envs, self.core.num_followers
        a = as_batched_actions(actions, (b, 3 * n), "FormationVectorEnv actions")
        res = self.core.step(to_accel(a.reshape(b, n, 3), self.config.a_max))
        obs = self._obs()
        done = res.terminated | res.truncated
        error, collided = res.formation_error.astype(np.float64), res.collided.astype(bool)
        infos: dict[str, Any] = {"formation_error": np.where(done, 0.0, error), "_formation_error": ~done,
                                 "collided": collided & ~done, "_collided": ~done}
        if done.any():
            ended = np.nonzero(done)[0]
            for i, ep in zip(ended.tolist(), self.core.lanes_metrics(ended, info=True)):
                last = {"formation_error": float(error[i]), "collided": bool(collided[i]), "metrics": ep}
                infos = self._add_info(infos, {"final_obs": obs[i].copy(), "final_info": last}, int(i))
            self.core.reset(mask=done)
            obs[done] = self._obs()[done]
        if done[0]:
            self._trail.reset(self.core.state)
        else:
            self._trail.append(self.core.state)
        return obs, res.reward.mean(axis=1), res.terminated.copy(), res.truncated.copy(), infos

    def render(self):
        """``(H, W, 3)`` uint8 frame of env 0 when ``render_mode="rgb_array"``, else None."""
        return self._trail.frame(self.core.state) if self.core.started else None

    def close_extras(self, **kwargs: Any) -> None:
        self._trail.close()
