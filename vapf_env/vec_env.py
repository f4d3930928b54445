"""Native batched Stable-Baselines3 ``VecEnv``: B environments × N followers = B·N lanes.

The whole batch is stepped by one :class:`vapf_env.core.FormationCore` call; the only Python
loop in :meth:`VecFormationEnv.step_wait` builds the ``infos`` of the lanes that ended. This is the
only module of ``vapf_env`` that imports stable-baselines3.
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces

from .extras import require_extra, warn_torch_threads

VecEnv = require_extra("stable_baselines3.common.vec_env.base_vec_env", "train", "vapf_env.VecFormationEnv").VecEnv

from .backend import get_backend  # noqa: E402
from .config import EnvConfig, ResidualConfig, SafetyConfig  # noqa: E402
from .core import FormationCore  # noqa: E402
from .observation import follower_layout, observe_followers  # noqa: E402
from .render import Trail  # noqa: E402
from .safety import InterventionMonitor, filter_state  # noqa: E402
from .residual import (apply_residual, check_expert, expert_actions, residual_action, residual_layout,  # noqa: E402
                       residual_observation, residual_penalty, resolve_residual)
from .validation import as_batched_actions, check_num_envs, to_accel  # noqa: E402

__all__ = ["VecFormationEnv", "RunningInfo", "residual_action", "expert_actions"]


class RunningInfo(dict):
    """The ``info`` of every lane that did not end this step, ``{"TimeLimit.truncated": False}``:
    one shared dict per step, read-only (mutating it raises ``TypeError``; ``dict(info)`` or
    ``info.copy()`` gives a plain, writable copy; copy/deepcopy/pickle give plain dicts)."""

    def _read_only(self, *args, **kwargs):
        raise TypeError("VecFormationEnv: the info of a lane that did not end this step is shared by those lanes "
                        "and read-only; use dict(info) for a writable copy")

    __setitem__ = __delitem__ = __ior__ = _read_only
    update = pop = popitem = clear = setdefault = _read_only

    def __reduce__(self):
        return (dict, (dict(self),))

    def __copy__(self):
        return dict(self)

    def __deepcopy__(self, memo):
        return dict(self)


_RUNNING = RunningInfo({"TimeLimit.truncated": False})


class VecFormationEnv(VecEnv):
    """The formation env as a native SB3 ``VecEnv`` with parameter sharing.

    ## Description
    ``num_envs`` independent formation environments, each with N followers, stepped together by
    the batched core. Every follower is one SB3 lane, so SB3 sees ``num_envs · N`` lanes; lane
    ``l`` is follower ``l % N`` of environment ``l // N``.

    ## Action Space
    ``Box(-1, 1, (3,), float32)`` per lane. Without an expert the action is μ / a_max (μ is
    norm-clipped to a_max). With an expert (residual mode) the lane's action ``a`` is a residual:
    the applied action is ``clip(expert + scale · w · clip(a, -1, 1), -1, 1)`` per component, with
    the scale and clearance fade w of :attr:`residual` (:func:`vapf_env.residual.apply_residual`).
    With an expert and ``expert_observation=True`` the action is μ / a_max again, as without an
    expert: the expert is only observed. NaN/inf or a wrong shape raise ``ValueError``.

    ## Observation Space
    ``Box(float32)`` per lane: :func:`vapf_env.observation.follower_layout`, plus (with an
    expert: residual mode or ``expert_observation``) the field ``expert_action`` (3, the expert's
    normalised action). :attr:`layout` names the slices.

    ## Rewards
    The core's shaped reward per follower; in residual mode minus the residual penalty on the
    correction actually applied, ``reward.residual · |applied − expert|²``
    (:func:`vapf_env.residual.residual_penalty`).

    ## Episode End and autoreset
    All N lanes of an environment end together (collision, success or horizon) and are reset in
    the same step, as SB3's ``DummyVecEnv`` does: the returned observation is the first one of
    the new episode, ``infos[l]["terminal_observation"]`` holds the last one,
    ``infos[l]["TimeLimit.truncated"]`` is True on a horizon timeout (it is set every step),
    ``infos[l]["metrics"]`` holds the episode metrics (docs/metrics.md; an undefined one as None,
    see :func:`vapf_env.metrics.info_metrics`) and ``infos[l]["episode"]`` is what SB3's
    ``VecMonitor`` would write: ``r`` (that lane's return), ``l`` (length in steps) and ``t``
    (wall time since the env was created, s), so SB3 logs ``rollout/ep_rew_mean`` without a
    monitor wrapper (wrapping it in ``VecMonitor`` anyway gives the same keys). The lanes that did
    not end share one read-only info, ``{"TimeLimit.truncated": False}`` (:class:`RunningInfo`:
    writing to it raises ``TypeError``; ``dict(info)`` is a writable copy), so a step builds dicts
    only for the lanes that ended.

    ## Cost
    In residual mode on the numba backend the observation, the expert's action in it and the
    fade's clearances are one kernel pass, and the residual composition and penalty another
    (:mod:`vapf_env._numba.vecenv`; bit for bit the numpy functions of :mod:`vapf_env.residual`);
    after an autoreset only the reset lanes are observed again.

    ## Seeding
    ``seed`` (constructor or :meth:`seed`) applies at the next :meth:`reset`: environment i gets
    ``seed + i`` (the core's convention), shared by its N lanes. Autoresets continue the lanes'
    RNG streams.

    ## Arguments
    ``num_envs`` (B), ``scenario`` (name, file or Scenario), ``seed``, ``expert`` (any object with
    ``expert(state) -> (B, N, 3)``; residual mode when given; its ``leader_mode`` and explicit
    ``gains`` must match the env's), ``residual`` (a :class:`vapf_env.config.ResidualConfig`,
    residual mode only; default: the shipped recipe) and its shorthand ``scale``,
    ``expert_observation`` (default False; True with an expert: the expert's action is observed but
    not added to the action, no residual penalty, :attr:`residual` None, a from-scratch policy
    that sees the expert), ``render_mode``
    (None or "rgb_array": draws environment 0), ``terminate_on_success`` (default True; False keeps
    an episode running after success until a collision or the horizon, a training option that
    shows the policy at-rest states), ``safety`` (None, the default: no filter; a
    :class:`vapf_env.config.SafetyConfig` filters the applied μ, after the residual composition,
    by :func:`vapf_env.safety.filter_state`: every lane's info then carries
    ``safety_intervention`` (bool, this step) and ``safety_intervention_rate`` (its fraction of
    filtered steps in this episode), and :attr:`safety_intervention_rate` is the fraction of all
    lane-steps; the residual penalty stays that of the composed, unfiltered action), ``config``
    and any :class:`vapf_env.config.EnvConfig` option as keyword.

    The expert is called once per step on the new state, and a second time after an autoreset
    (experts must tolerate a repeated call on an unchanged lane; the APF experts' latches do).
    """

    def __init__(self, num_envs: int = 64, scenario: Any = "random", seed: int | None = 0, expert=None,
                 residual: ResidualConfig | None = None, render_mode: str | None = None,
                 config: EnvConfig | None = None, terminate_on_success: bool = True, *, scale: float | None = None,
                 safety: SafetyConfig | None = None, expert_observation: bool = False, **overrides: Any):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not isinstance(terminate_on_success, (bool, np.bool_)):
            raise ValueError(f"terminate_on_success must be a bool, got {terminate_on_success!r}")
        if expert is None and (residual is not None or scale is not None):
            raise ValueError("residual / scale need residual mode (an expert)")
        if not isinstance(expert_observation, (bool, np.bool_)):
            raise ValueError(f"expert_observation must be a bool, got {expert_observation!r}")
        if expert_observation and expert is None:
            raise ValueError("expert_observation=True needs an expert (the action it observes)")
        if expert_observation and (residual is not None or scale is not None):
            raise ValueError("expert_observation=True is not residual mode: residual / scale do not apply")
        if expert is not None and not callable(expert):
            raise ValueError(f"expert must be callable as expert(state) -> (B, N, 3), got {expert!r}")
        if safety is not None and not isinstance(safety, SafetyConfig):
            raise ValueError(f"safety must be None or a vapf_env.config.SafetyConfig, got {safety!r}")
        warn_torch_threads("VecFormationEnv")
        num_envs = check_num_envs(num_envs, "VecFormationEnv num_envs")
        self.expert_observation = bool(expert_observation)
        self.residual = resolve_residual(residual, scale) if expert is not None and not expert_observation else None
        self.core = FormationCore(scenario, num_envs=num_envs, config=config, **overrides)
        self.config = self.core.config
        self.scenario = scenario
        self.expert = expert
        self.render_mode = render_mode
        self.terminate_on_success = bool(terminate_on_success)
        if expert is not None:
            check_expert(expert, self.config)
        if self.config.leader == "agent":
            raise ValueError("VecFormationEnv does not support leader='agent' (the lanes are followers)")
        self.num_envs_core = self.core.num_envs
        self.num_followers = self.core.num_followers
        layout = follower_layout(self.num_followers, self.config.num_obstacle_obs)
        self.layout = residual_layout(layout) if expert is not None else layout
        low, high = self.layout.bounds()
        super().__init__(self.num_envs_core * self.num_followers, spaces.Box(low, high, dtype=np.float32),
                         spaces.Box(-1.0, 1.0, (3,), np.float32))
        self._seed = seed
        self._actions: np.ndarray | None = None
        self._expert_now: np.ndarray | None = None
        self._returns = np.zeros((self.num_envs_core, self.num_followers))
        self._no_penalty = np.empty((0, self.num_followers))  # (plain mode's penalty for the settle kernel)
        self._nearest_buf: np.ndarray | None = None  # the fused residual observation's clearances (see _obs)
        self._all_rows: np.ndarray | None = None
        self._slots: np.ndarray | None = None  # the observation kernels' selection cache (see _selection)
        self._nearest = None  # (state, (B, N) smallest active clearance) of the last fused observation
        self._t0 = time.time()
        self._trail = Trail(render_mode)
        self.safety = safety
        self._safety = InterventionMonitor(self.num_envs_core, self.num_followers) if safety is not None else None

    @property
    def safety_intervention_rate(self) -> float | None:
        """Fraction of all lane-steps whose μ the safety filter changed (None without ``safety``)."""
        return None if self._safety is None else self._safety.rate

    def _obs(self, rows: np.ndarray | None = None, into: np.ndarray | None = None) -> np.ndarray:
        """Lane observations ``(B·N, D)`` float32 of the current state (computes the expert).

        On the numba backend (:meth:`_fused`) with ``rows`` and ``into`` ``(B·N, D)``, only the
        lanes ``rows`` are observed, into ``into`` (its other rows keep what they hold); without
        ``into``, every lane into a new array. In residual mode there the observation, the expert's
        action and the fade's clearances are written by one kernel. The kernels keep each
        follower's nearest obstacles between calls (:meth:`_selection`). Otherwise ``rows`` and
        ``into`` are not used."""
        state = self.core.state
        if self.expert is None:
            if self._fused():
                from ._numba.vecenv import observe_rows_into

                b, n = self.num_envs_core, self.num_followers
                out = np.empty((b, n, self.layout.dim), dtype=np.float32) if into is None else into.reshape(b, n, -1)
                observe_rows_into(state, out, self._rows(rows if into is not None else None), self._selection(state))
                return out.reshape(self.num_envs, -1)
            return observe_followers(state).reshape(self.num_envs, -1)
        self._expert_now = expert_actions(self.expert, state)
        if not self._fused():
            self._nearest = None
            return residual_observation(observe_followers(state), state, self._expert_now).reshape(self.num_envs, -1)
        b, n = self.num_envs_core, self.num_followers
        if self._nearest_buf is None:
            self._nearest_buf = np.empty((b, n))
        out = np.empty((b, n, self.layout.dim), dtype=np.float32) if into is None else into.reshape(b, n, -1)
        from ._numba.vecenv import observe_residual_into

        lanes = self._rows(rows if into is not None else None)
        observe_residual_into(state, self._expert_now, out, self._nearest_buf, lanes, self._selection(state))
        self._nearest = (state, self._nearest_buf)
        return out.reshape(self.num_envs, -1)

    def _rows(self, rows) -> np.ndarray:
        """``rows`` as int64 lane indices (None: every lane)."""
        if rows is None:
            if self._all_rows is None:
                self._all_rows = np.arange(self.num_envs_core, dtype=np.int64)
            return self._all_rows
        return np.asarray(rows, dtype=np.int64)

    def _selection(self, state) -> np.ndarray:
        """The observation kernels' cache of each follower's nearest obstacles (a speed-up only: the
        observation does not depend on what it holds; :func:`vapf_env._numba.vecenv.selection_cache`)."""
        if self._slots is None:
            from ._numba.vecenv import selection_cache

            self._slots = selection_cache(state)
        return self._slots

    def _fused(self) -> bool:
        """Whether the residual composition and observation run as the numba kernels (the
        process-wide backend is numba), with the numpy functions' results bit for bit."""
        return get_backend().name == "numba"

    def _apply(self, a: np.ndarray):
        """(applied ``(B, N, 3)``, μ ``(B, N, 3)`` [m/s²], residual penalty ``(B, N)``) of the
        residuals ``a`` ``(B, N, 3)`` on the current expert actions (residual mode)."""
        state, cfg = self.core.state, self.config
        near = self._nearest
        if near is not None and near[0] is state and self._fused():
            from ._numba.vecenv import compose

            b, n = self.num_envs_core, self.num_followers
            applied, accel, penalty = np.empty((b, n, 3)), np.empty((b, n, 3)), np.empty((b, n))
            res = self.residual
            gate = float(res.gate) if state.num_obstacles > 0 else 0.0
            compose(np.ascontiguousarray(a), np.ascontiguousarray(self._expert_now), near[1], gate,
                    res.fade == "formation", float(res.scale), float(cfg.a_max), float(cfg.reward.residual), applied,
                    accel, penalty)
            return applied, accel, penalty
        applied = apply_residual(self.residual, self._expert_now, a, state)
        return applied, applied * cfg.a_max, residual_penalty(cfg.reward.residual, applied, self._expert_now)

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
        if self._safety is not None:
            self._safety.reset()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._trail.reset(self.core.state)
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
        if self.residual is not None:
            _, accel, penalty = self._apply(a)
        else:
            accel, penalty = to_accel(a, self.config.a_max), None
        if self.safety is not None:
            accel, filtered = filter_state(self.core.state, accel, self.safety)
        res = self.core.step(accel)
        if self._fused():  # the numpy operations below as one kernel, into new arrays
            from ._numba.vecenv import settle

            term, trunc, done = np.empty(b, dtype=bool), np.empty(b, dtype=bool), np.empty(b, dtype=bool)
            rewards, dones = np.empty(b * n, dtype=np.float32), np.empty(b * n, dtype=bool)
            settle(res.reward, self._no_penalty if penalty is None else penalty, self._returns, res.collided,
                   res.terminated, res.truncated, self.core.state.step, self.core.horizon_steps,
                   self.terminate_on_success, term, trunc, done, rewards, dones)
            res.terminated, res.truncated = term, trunc
        else:
            if penalty is not None:
                np.subtract(res.reward, penalty, out=res.reward)  # a new array of this step's
            self._returns += res.reward
            if not self.terminate_on_success:
                # training option: success does not end the episode, so at-rest states are visited;
                # only collisions terminate and the horizon truncates
                terminated = res.collided
                truncated = (self.core.state.step >= self.core.horizon_steps) & ~terminated
                res.terminated, res.truncated = terminated, truncated
            done = res.terminated | res.truncated
            rewards, dones = res.reward.reshape(-1).astype(np.float32), np.repeat(done, n)
        obs = self._obs()
        # the lanes that did not finish share one read-only info; finished lanes get their own
        infos: list[dict] = [_RUNNING] * self.num_envs
        if done.any():
            t_now = round(time.time() - self._t0, 6)
            steps = self.core.state.step
            ended = np.nonzero(done)[0]
            ended_lanes = (ended[:, None] * n + np.arange(n)).reshape(-1)
            terminal = obs[ended_lanes]  # a copy: each row stays what the lane observed at its end
            truncs = (res.truncated[ended] & ~res.terminated[ended]).tolist()
            returns, lengths = self._returns[ended].tolist(), steps[ended].tolist()
            for j, (i, ep) in enumerate(zip(ended.tolist(), self.core.lanes_metrics(ended, info=True))):
                for k in range(n):
                    infos[i * n + k] = {"TimeLimit.truncated": truncs[j], "terminal_observation": terminal[j * n + k],
                                        "metrics": dict(ep),
                                        "episode": {"r": returns[j][k], "l": lengths[j], "t": t_now}}
            self._returns[done] = 0.0
            self.core.reset(mask=done)
            if (self.expert is None and self._fused()) or (self.expert is not None and self._nearest is not None):
                self._obs(ended, into=obs)  # the new episodes' first observations, in place
            else:
                new_obs = self._obs()
                lanes = np.repeat(done, n)
                obs[lanes] = new_obs[lanes]
        if self._safety is not None:
            self._safety.record(filtered)
            flags, rates = filtered.reshape(-1).tolist(), self._safety.episode_rate().reshape(-1).tolist()
            infos = [dict(info, safety_intervention=f, safety_intervention_rate=r)
                     for info, f, r in zip(infos, flags, rates)]
            self._safety.reset(done)
        if done[0]:
            self._trail.reset(self.core.state)
        else:
            self._trail.append(self.core.state)
        return obs, rewards, dones, infos

    def close(self) -> None:
        self._trail.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame of environment 0 (the lanes share it), when ``render_mode="rgb_array"``."""
        return [self._trail.frame(self.core.state) if self.core.started else None]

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

    #: what :meth:`set_attr` may change, each validated as the constructor validates it
    SETTABLE = ("residual", "scale", "residual_scale", "terminate_on_success", "expert")

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Change a setting of the (shared) env for every lane, validated as by the constructor:
        ``residual`` (a :class:`~vapf_env.config.ResidualConfig`), ``scale`` / ``residual_scale``
        (its scale alone), ``terminate_on_success`` (a bool) or ``expert`` (another expert for the
        same leader mode and gains; with an expert only). Anything else raises ``ValueError``: the
        other attributes are fixed at construction (build a new env instead)."""
        self._indices(indices)
        if attr_name not in self.SETTABLE:
            raise ValueError(f"VecFormationEnv.set_attr: {attr_name!r} cannot be set after construction; settable: "
                             f"{list(self.SETTABLE)}")
        if attr_name in ("residual", "scale", "residual_scale", "expert") and self.expert is None:
            raise ValueError(f"VecFormationEnv.set_attr({attr_name!r}): the env is not in residual mode (no expert)")
        if attr_name in ("residual", "scale", "residual_scale") and self.residual is None:
            raise ValueError(f"VecFormationEnv.set_attr({attr_name!r}): the env observes its expert but is not in "
                             "residual mode (expert_observation=True)")
        if attr_name == "residual":
            self.residual = resolve_residual(value)
        elif attr_name in ("scale", "residual_scale"):
            try:
                self.residual = resolve_residual(self.residual, value)
            except ValueError as exc:
                raise ValueError(f"VecFormationEnv.set_attr({attr_name!r}, {value!r}): {exc}") from None
        elif attr_name == "terminate_on_success":
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"VecFormationEnv.set_attr('terminate_on_success'): expected a bool, got {value!r}")
            self.terminate_on_success = bool(value)
        else:
            if not callable(value):
                raise ValueError(f"expert must be callable as expert(state) -> (B, N, 3), got {value!r}")
            check_expert(value, self.config)
            self.expert = value

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call the shared env's method once; the result is repeated for each requested lane."""
        idx = self._indices(indices)
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in idx]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """The lanes are not Gymnasium envs, so no Gymnasium wrapper applies."""
        return [False for _ in self._indices(indices)]
