"""Native batched Stable-Baselines3 ``VecEnv``: B environments × N followers = B·N lanes.

The whole batch is stepped by one :class:`vapf_env.core.FormationCore` call; the only Python
loop in :meth:`VecFormationEnv.step_wait` builds the ``infos`` list that SB3 requires.
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from .config import EnvConfig
from .core import FormationCore
from .metrics import info_metrics
from .observation import follower_layout, observe_followers, residual_observation
from .validation import as_batched_actions

__all__ = ["VecFormationEnv", "residual_action", "expert_actions", "ResidualShape"]


def expert_actions(expert, state) -> np.ndarray:
    """The expert's normalised follower actions ``(B, N, 3)`` float64 for ``state``, checked."""
    out = np.asarray(expert(state), dtype=np.float64)
    want = (state.num_envs, state.num_followers, 3)
    if out.shape != want:
        raise ValueError(f"expert {type(expert).__name__} returned shape {out.shape}, expected {want}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"expert {type(expert).__name__} returned NaN or inf actions")
    return out


def residual_action(expert_action: np.ndarray, residual: np.ndarray, scale: float) -> np.ndarray:
    """``clip(expert + scale · clip(residual, -1, 1), -1, 1)`` per component (the action Box).

    The clip is per component so that the result lies in the action space
    ``Box(-1, 1, (3,))`` (μ is then norm-clipped to a_max by the dynamics). With a zero
    residual and an expert of norm ≤ 1 the result is the expert action, bit for bit.
    """
    return np.clip(expert_action + scale * np.clip(residual, -1.0, 1.0), -1.0, 1.0)


class ResidualShape:
    """The fade imposed on a residual before it is added to the expert (off by default).

    ``apply(residual, state)`` takes the policy's residual ``(B, N, 3)``, clips it to [-1, 1],
    then, with ``gate`` > 0, multiplies it by w = clip(δ / gate, 0, 1), δ the smallest normalised
    clearance to an active obstacle: of the follower itself (``fade="own"``, the default) or of
    any follower of the environment (``fade="formation"``: one weight for the whole formation), so
    that the residual fades out near cylinders and is 0 on an envelope, by construction.

    A zero residual stays exactly zero, so a zero policy is still the expert bit for bit.
    """

    FADES = ("own", "formation")

    def __init__(self, gate: float = 0.0, fade: str | None = None):
        g = float(gate)
        if not (np.isfinite(g) and g >= 0):
            raise ValueError(f"residual gate must be a finite number >= 0, got {gate!r}")
        if fade is None:
            fade = "own"
        if fade not in self.FADES:
            raise ValueError(f"residual fade must be one of {self.FADES}, got {fade!r}")
        self.gate, self.fade = g, fade

    @property
    def active(self) -> bool:
        return self.gate > 0

    def __eq__(self, other) -> bool:
        return isinstance(other, ResidualShape) and self._key() == other._key()

    def _key(self):
        # the fade scope only matters with a gate
        return (self.gate, self.fade if self.gate > 0 else None)

    def __repr__(self) -> str:
        return f"ResidualShape(gate={self.gate}, fade={self.fade!r})"

    def weights(self, state) -> np.ndarray:
        """The fade w ``(B, N)`` in [0, 1] (ones with ``gate`` = 0 or no obstacle)."""
        from . import laws

        w = np.ones((state.num_envs, state.num_followers))
        if self.gate <= 0 or state.num_obstacles == 0:
            return w
        field = state.obstacle_field()
        _, delta, _ = laws.clearance(state.pos, field)  # (B, N, M)
        nearest = np.min(np.where(field.active[:, None, :], delta, np.inf), axis=2)  # (B, N)
        if self.fade == "formation":
            nearest = np.broadcast_to(nearest.min(axis=1, keepdims=True), nearest.shape)
        return np.clip(nearest / self.gate, 0.0, 1.0)

    def apply(self, residual: np.ndarray, state) -> np.ndarray:
        """The shaped residual ``(B, N, 3)`` float64 in [-1, 1]."""
        r = np.asarray(residual, dtype=np.float64)
        want = (state.num_envs, state.num_followers, 3)
        if r.shape != want:
            raise ValueError(f"ResidualShape.apply: residual must have shape {want}, got {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError("ResidualShape.apply: residual contains NaN or inf")
        r = np.clip(r, -1.0, 1.0)
        if not self.active:
            return r
        return r * self.weights(state)[..., None]


def check_expert_leader(expert, config: EnvConfig) -> None:
    """Raise if the expert belongs with another env leader mode than ``config.leader``."""
    mode = getattr(expert, "leader_mode", None)
    if mode is not None and mode != config.leader:
        raise ValueError(f"expert {type(expert).__name__} belongs with leader={mode!r} but the env has "
                         f"leader={config.leader!r}; build the env with leader={mode!r}")


class VecFormationEnv(VecEnv):
    """The formation env as a native SB3 ``VecEnv`` with parameter sharing.

    ## Description
    ``num_envs`` independent formation environments, each with N followers, stepped together by
    the batched core. Every follower is one SB3 lane, so SB3 sees ``num_envs · N`` lanes; lane
    ``l`` is follower ``l % N`` of environment ``l // N``.

    ## Action Space
    ``Box(-1, 1, (3,), float32)`` per lane. Without an expert the action is μ / a_max (μ is
    norm-clipped to a_max). With an expert (residual mode) the lane's action ``a`` is a residual:
    the applied action is ``clip(expert + residual_scale · clip(a, -1, 1), -1, 1)`` per component
    (see :func:`residual_action`). NaN/inf or a wrong shape raise ``ValueError``.

    ## Observation Space
    ``Box(float32)`` per lane: :func:`vapf_env.observation.follower_layout`, plus (residual mode)
    the field ``expert_action`` (3, the expert's normalised action). :attr:`layout` names the
    slices.

    ## Rewards
    The core's shaped reward per follower; in residual mode with the penalty on the correction
    actually applied, ``applied − expert`` (normalised units).

    ## Episode End and autoreset
    All N lanes of an environment end together (collision, success or horizon) and are reset in
    the same step, as SB3's ``DummyVecEnv`` does: the returned observation is the first one of
    the new episode, ``infos[l]["terminal_observation"]`` holds the last one,
    ``infos[l]["TimeLimit.truncated"]`` is True on a horizon timeout (it is set every step), and
    ``infos[l]["episode"]`` holds the SPEC §6 metrics (an undefined one as None, see
    :func:`vapf_env.metrics.info_metrics`) plus ``r`` (that lane's return), ``l`` (length in
    steps) and ``t`` (wall time since the env was created, s).

    ## Seeding
    ``seed`` (constructor or :meth:`seed`) applies at the next :meth:`reset`: environment i gets
    ``seed + i`` (the core's convention), shared by its N lanes. Autoresets continue the lanes'
    RNG streams.

    ## Arguments
    ``num_envs`` (B), ``scenario`` (name, file or Scenario), ``seed``, ``expert`` (any object with
    ``expert(state) -> (B, N, 3)``; residual mode when given), ``residual_scale``,
    ``residual_gate`` / ``residual_fade`` (residual mode only; default off: the fade of
    :class:`ResidualShape`, applied to the lanes' residuals before they are added),
    ``render_mode`` (None or "rgb_array": draws environment 0), ``terminate_on_success`` (default
    True; False keeps an episode running after success until a collision or the horizon, a training
    option that shows the policy at-rest states) and any :class:`vapf_env.config.EnvConfig` option
    as keyword.

    The expert is called once per step on the new state, and a second time after an autoreset
    (experts must tolerate a repeated call on an unchanged lane; the APF experts' latches do).
    """

    def __init__(self, num_envs: int = 64, scenario: Any = "random", seed: int | None = 0, expert=None,
                 residual_scale: float = 0.3, render_mode: str | None = None, config: EnvConfig | None = None,
                 terminate_on_success: bool = True, residual_gate: float = 0.0, residual_fade: str | None = None,
                 **overrides: Any):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        scale = float(residual_scale)
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"residual_scale must be a finite number > 0, got {residual_scale!r}")
        if expert is not None and not callable(expert):
            raise ValueError(f"expert must be callable as expert(state) -> (B, N, 3), got {expert!r}")
        self.residual_shape = ResidualShape(residual_gate, residual_fade)
        if self.residual_shape.active and expert is None:
            raise ValueError("residual_gate needs residual mode (an expert)")
        self.core = FormationCore(scenario, num_envs=num_envs, config=config, **overrides)
        self.config = self.core.config
        self.scenario = scenario
        self.expert = expert
        self.residual_scale = scale
        self.render_mode = render_mode
        self.terminate_on_success = bool(terminate_on_success)
        if expert is not None:
            check_expert_leader(expert, self.config)
        if self.config.leader == "agent":
            raise ValueError("VecFormationEnv does not support leader='agent' (the lanes are followers)")
        self.num_envs_core = self.core.num_envs
        self.num_followers = self.core.num_followers
        layout = follower_layout(self.num_followers, self.config.num_obstacle_obs)
        if expert is not None:
            layout = layout.extend("expert_action", 3, -1.0, 1.0)
        self.layout = layout
        low, high = layout.bounds()
        super().__init__(self.num_envs_core * self.num_followers, spaces.Box(low, high, dtype=np.float32),
                         spaces.Box(-1.0, 1.0, (3,), np.float32))
        self._seed = seed
        self._actions: np.ndarray | None = None
        self._expert_now: np.ndarray | None = None
        self._returns = np.zeros((self.num_envs_core, self.num_followers))
        self._t0 = time.time()
        self._trail: list[np.ndarray] = []
        self._figure = None

    # ------------------------------------------------------------------ helpers
    @property
    def residual(self) -> bool:
        return self.expert is not None

    def _obs(self) -> np.ndarray:
        """Lane observations ``(B·N, D)`` float32 of the current state (computes the expert)."""
        state = self.core.state
        obs = observe_followers(state)
        if self.expert is not None:
            self._expert_now = expert_actions(self.expert, state)
            obs = residual_observation(obs, state, self._expert_now)
        return obs.reshape(self.num_envs, -1)

    def _positions(self) -> np.ndarray:
        s = self.core.state
        return np.concatenate([s.pos[0], s.leader_pos[0][None], s.target_pos[0][None]], axis=0)

    # ------------------------------------------------------------------ VecEnv API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed for the next :meth:`reset`: environment i gets ``seed + i``. Returns the per-lane
        seeds (the N lanes of an environment share its seed)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, 2**31 - 1))
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
        self._seed = int(seed)
        return [self._seed + lane // self.num_followers for lane in range(self.num_envs)]

    def reset(self) -> np.ndarray:
        self.core.reset(seed=self._seed)
        self._seed = None  # used once, as in DummyVecEnv
        self._returns[:] = 0.0
        self._actions = None
        self.reset_infos = [{} for _ in range(self.num_envs)]
        if self.render_mode is not None:
            self._trail = [self._positions()]
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = as_batched_actions(actions, (self.num_envs, 3), "VecFormationEnv actions")

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(actions)")
        if not self.core.started:
            raise RuntimeError("step() called before reset()")
        b, n = self.num_envs_core, self.num_followers
        a = self._actions.reshape(b, n, 3)
        self._actions = None
        residual = None
        if self.expert is not None:
            if self.residual_shape.active:
                a = self.residual_shape.apply(a, self.core.state)
            applied = residual_action(self._expert_now, a, self.residual_scale)
            residual = applied - self._expert_now
        else:
            applied = a
        res = self.core.step(applied * self.config.a_max, residual=residual)
        self._returns += res.reward
        if not self.terminate_on_success:
            # training option: success does not end the episode, so at-rest states are visited;
            # only collisions terminate and the horizon truncates
            terminated = res.collided
            truncated = (self.core.state.step >= self.core.horizon_steps) & ~terminated
            res.terminated, res.truncated = terminated, truncated
        done = res.terminated | res.truncated
        obs = self._obs()
        trunc_lanes = np.repeat(res.truncated & ~res.terminated, n)
        infos = [{"TimeLimit.truncated": bool(t)} for t in trunc_lanes]
        if done.any():
            t_now = round(time.time() - self._t0, 6)
            steps = self.core.state.step.copy()
            for i in np.nonzero(done)[0]:
                ep = info_metrics(self.core.episode_metrics(int(i)))
                for k in range(n):
                    lane = i * n + k
                    info = infos[lane]
                    info["terminal_observation"] = obs[lane].copy()
                    info["episode"] = dict(ep, r=float(self._returns[i, k]), l=int(steps[i]), t=t_now)
            self._returns[done] = 0.0
            self.core.reset(mask=done)
            new_obs = self._obs()
            lanes = np.repeat(done, n)
            obs[lanes] = new_obs[lanes]
        if self.render_mode is not None:
            if done[0]:
                self._trail = []
            self._trail.append(self._positions())
        rewards = res.reward.reshape(-1).astype(np.float32)
        dones = np.repeat(done, n)
        return obs, rewards, dones, infos

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame of environment 0 (the lanes share it), when ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array" or not self.core.started:
            return [None]
        from .render import render_frame

        frame, self._figure = render_frame(self.core.state, np.array(self._trail), lane=0, figure=self._figure)
        return [frame]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """(H, W, 3) uint8 frame of environment 0 when ``render_mode="rgb_array"``, else None."""
        if mode is not None and mode != self.render_mode:
            raise ValueError(f"render mode {mode!r} differs from the env's render_mode={self.render_mode!r}")
        return self.get_images()[0]

    # The lanes are views of one batched object: attributes and methods are those of this
    # VecEnv, and per-lane queries return the same value for every index.
    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            indices = [int(indices)]
        out = [int(i) for i in indices]
        bad = [i for i in out if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"lane indices {bad} out of range [0, {self.num_envs})")
        return out

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """``getattr(self, attr_name)`` once per requested lane index."""
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute of the (shared) env; it applies to every lane."""
        self._indices(indices)
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call the shared env's method once; the result is repeated for each requested lane."""
        idx = self._indices(indices)
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """The lanes are not Gymnasium envs, so no Gymnasium wrapper applies."""
        return [False for _ in self._indices(indices)]
