"""The batched simulation core: :class:`FormationCore` owns a :class:`State` of B lanes, the
per-lane RNGs, the metric accumulator and the backend that computes its steps; the pure
functions :func:`transition` and :func:`leader_acceleration` step or drive any state.

The PettingZoo env (B = 1), the Gymnasium envs and the SB3 VecEnv are thin adapters over
:class:`FormationCore`. No step contains a Python loop over lanes or drones: a step is two
backend calls, ``advance`` and ``finish`` (:mod:`vapf_env.step` is their numpy reference), after
the leader's escape timer; :meth:`FormationCore.step_observe` (the PettingZoo env's step) adds
the followers' observations, all in one call where the backend fuses them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from . import layouts, laws
from .backend import Backend, resolve
from .config import EnvConfig
from .metrics import MetricsAccumulator, formation_template
from .scenarios import Scenario, ScenarioSource, TargetPath, get_scenario, target_path_arrays  # noqa: F401
from .state import State
from .step import (Advanced, StepResult, escape_time, formation_stall_timer, hold_grace,  # noqa: F401
                   leader_inflate, leader_law, shaped_reward)

__all__ = ["State", "StepResult", "FormationCore", "resolve_config", "leader_acceleration", "transition",
           "shaped_reward", "static_centres", "formation_stall_timer"]

_PAD_CENTER = np.array([0.0, 0.0, -1.0e3])


def resolve_config(source: ScenarioSource, config: EnvConfig) -> EnvConfig:
    """Fill ``dt``, ``horizon``, ``floor``, ``r_drone`` and ``max_obstacles`` from the scenario
    where the config leaves them ``None``."""
    sample = source.build(np.random.default_rng(0))
    return dataclasses.replace(
        config,
        dt=config.dt if config.dt is not None else sample.dt,
        horizon=config.horizon if config.horizon is not None else sample.horizon,
        floor=config.floor if config.floor is not None else sample.floor,
        r_drone=config.r_drone if config.r_drone is not None else sample.r_drone,
        max_obstacles=config.max_obstacles if config.max_obstacles is not None else source.max_obstacles,
    )


def static_centres(center: np.ndarray, obstacle_vel: np.ndarray, dt: float) -> bool:
    """Whether ``center + obstacle_vel * dt == center`` bit for bit, so that a step may carry the
    centre array: every velocity is ±0 and dt finite (the product is ±0), and no centre is −0.0
    (−0.0 + 0.0 is +0.0) or NaN. ``center``, ``obstacle_vel``: ``(B, M, 3)``."""
    return bool(math.isfinite(dt) and not obstacle_vel.any() and not np.isnan(center).any()
                and not ((center == 0.0) & np.signbit(center)).any())


# ----------------------------------------------------------------------------- pure functions
def leader_acceleration(state: State, *, backend: "str | Backend | None" = None):
    """The env's virtual-leader law (``config.leader``, not ``"agent"``) on ``state``, before the
    a_max clip. Returns (μ_l ``(B, 3)`` [m/s²], latch ``(B, M)``); ``backend``: default the
    process-wide one."""
    c = state.config
    b = resolve(backend)
    mu, latch, _ = b.leader_control(
        c.leader, state.leader_pos, state.leader_vel, state.target_pos, state.target_vel,
        state.obstacle_field(leader_inflate(c)), state.leader_latch, c.gains, floor=c.floor, r_drone=c.r_drone,
        floor_length=c.floor_length, min_speed=c.stall_speed, error=feedback_error(state, c.leader, backend=b))
    return mu, latch


def feedback_error(state: State, mode: str, *, backend: "str | Backend | None" = None):
    """The formation error ``(B,)`` [m] of ``state`` (against its config's template) where the
    leader law in ``mode`` takes it (the ``composite`` leader's formation feedback, on where
    ``gains.k_f`` > 0), else None. :class:`FormationCore` passes the error it keeps instead."""
    c = state.config
    if mode not in laws.LAW_MODES + ("agent",):
        raise ValueError(f"feedback_error: mode must be one of {laws.LAW_MODES + ('agent',)}, got {mode!r}")
    if mode != "composite" or c.gains.k_f == 0.0:
        return None
    return resolve(backend).formation_error(state.pos - state.leader_pos[:, None, :],
                                            formation_template(state.num_followers, c))


def transition(state: State, follower_accel: np.ndarray, leader_accel: np.ndarray | None = None, *,
               backend: "str | Backend | None" = None):
    """Advance every lane by one env step of ``dt`` (no metrics, no reward).

    Args:
        follower_accel: ``(B, N, 3)`` commanded μ [m/s²] (norm-clipped to a_max here).
        leader_accel: ``(B, 3)`` commanded leader μ when ``config.leader == "agent"`` (else the
            leader law drives the leader and it is ignored).
        backend: default the process-wide one.
    Returns: (new state, follower μ applied ``(B, N, 3)``, leader μ applied ``(B, 3)``).
    """
    c = state.config
    b = resolve(backend)
    law = _check_leader_accel(c, leader_accel)
    n = state.num_followers
    ctx = b.step_context(c, formation_template(n, c), 1, state.num_envs, n, state.num_obstacles)
    field = state.obstacle_field(leader_inflate(c)) if law else None
    moved = b.advance(ctx, state, field, follower_accel, None if law else leader_accel, True,
                      error=feedback_error(state, c.leader, backend=b) if law else None)
    return _next_state(state, moved), moved.mu, moved.leader_mu


def _check_leader_accel(config: EnvConfig, leader_accel) -> bool:
    """Whether the leader law drives the leader; ValueError where an agent leader has no action."""
    law = leader_law(config)
    if not law and leader_accel is None:
        raise ValueError("config.leader == 'agent' needs a leader acceleration")
    return law


def _next_state(state: State, moved: Advanced) -> State:
    """``state`` with the arrays :meth:`Backend.advance` returned."""
    return state.replace(pos=moved.pos, vel=moved.vel, leader_pos=moved.leader_pos, leader_vel=moved.leader_vel,
                         target_pos=moved.target_pos, target_vel=moved.target_vel,
                         obstacle_center=moved.obstacle_center, time=moved.time, step=moved.step,
                         leader_latch=moved.leader_latch)


# ----------------------------------------------------------------------------- the core
class FormationCore:
    """Batched formation simulator of ``num_envs`` lanes over one scenario source.

    Each lane has its own ``numpy.random.Generator``: seeding with ``s`` gives lane i the seed
    ``s + i`` (SB3's convention), so a batch of B equals B single-lane cores seeded s..s+B−1.

    Args:
        scenario: a registry name, a scenario file, a :class:`Scenario` or a :class:`ScenarioSource`.
        num_envs: B.
        config: the base :class:`EnvConfig` (default ``EnvConfig()``); ``overrides`` change its
            fields, gains (``k_o=...``) and reward weights (``reward_collision=...``).
        backend: ``"numba"``, ``"numpy"``, a :class:`vapf_env.backend.Backend`, or None for the
            process-wide one (:func:`vapf_env.backend.get_backend`); kept as :attr:`backend`.

    Attributes: ``state`` (the current :class:`State`), ``config``, ``metrics`` (the
    :class:`MetricsAccumulator`), ``error`` ``(B,)`` the formation error of the state [m],
    ``goal_pos`` ``(B, 3)`` / ``goal_time`` ``(B,)`` the target's final position and the time it
    gets there, ``horizon_steps``, ``template`` ``(N, 3)``.
    """

    def __init__(self, scenario: "str | Scenario | ScenarioSource" = "paper", num_envs: int = 1,
                 config: EnvConfig | None = None, *, backend: "str | Backend | None" = None, **overrides: Any):
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.backend = resolve(backend)
        self.source = get_scenario(scenario)
        base = EnvConfig.from_overrides(config, **overrides)
        self.config = resolve_config(self.source, base)
        self.num_envs = int(num_envs)
        self.num_followers = self.source.num_followers
        self.num_obstacles = int(self.config.max_obstacles)
        self.horizon_steps = max(1, int(round(self.config.horizon / self.config.dt)))
        self.template = formation_template(self.num_followers, self.config)
        self._leader_law = leader_law(self.config)
        # the composite leader's escape also runs on its hold timer beyond a grace (docs/design.md,
        # "Stall escape"): a leader that creeps or jitters in place while its followers do not stall
        self._hold_escape = self.config.leader == "composite"
        self._hold_grace = hold_grace(self.config)
        # the escape timer's scalars (Backend.escape_timer): (hold, grace, dt, escape time)
        self._escape_c = (self._hold_escape, float(self._hold_grace), float(self.config.dt),
                          float(escape_time(self.config)))
        self._leader_inflate = leader_inflate(self.config)
        # the envelopes the core computes for every state it builds: the followers' and the leader law's
        self._inflates = tuple(sorted({0.0, self._leader_inflate}))
        self._ctx = self.backend.step_context(self.config, self.template, self.horizon_steps, self.num_envs,
                                              self.num_followers, self.num_obstacles)
        self._fused = self.backend.fused_step(self._ctx)  # the backend's fused step for this context, or None
        self._fe_state: dict = {}  # the formation error's warm start (N > 6), cleared at every reset
        self._target_memo = None  # (path, target pos, vel, goal time, goal pos) of the last full reset
        self._fixed_layout: layouts.Layouts | None = None  # a fixed scenario's one-lane layout, at its first reset
        self._fixed_error: np.ndarray | None = None  # a fixed scenario's start formation error (1,), at its first reset
        self._start_memo: dict | None = None  # a fixed scenario's start arrays (but episode_id), at its first full reset
        self._start_motion = (True, True)  # (obstacles move, rise) of the start in _start_memo
        self._obstacles_move = True  # set at reset: some obstacle has a velocity
        self._obstacles_rise = True  # set at reset: some obstacle has a vertical velocity
        self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]
        self._state: State | None = None
        self.goal_time = np.zeros(self.num_envs)
        self.goal_pos = np.zeros((self.num_envs, 3))
        self.error = np.zeros(self.num_envs)
        self.metrics = MetricsAccumulator(
            self.num_envs, self.num_followers, tol=self.config.formation_tol, hold=self.config.hold_time,
            stall_speed=self.config.stall_speed, stall_time=self.config.stall_time, goal_radius=self.config.goal_radius)
        m = self.metrics  # the escape timer's arguments (Backend.escape_timer): the accumulator's own arrays
        self._escape = (m.stall_timer, m.hold_time, m.hold_escapes, self._escape_c)
        self._empty_state()

    @property
    def state(self) -> State:
        """The batched :class:`State` of the B lanes. A State assigned here (one built or changed
        outside the core) must have this core's B, N and M and finite floats (else ValueError
        naming the field), and is taken as :meth:`State.contiguous`: its arrays as the kernels
        are compiled for them, copied where they are not."""
        return self._state

    @state.setter
    def state(self, value: State) -> None:
        if not isinstance(value, State):
            raise TypeError(f"FormationCore.state must be a vapf_env.State, got {type(value).__name__}")
        value.check_fits(self.num_envs, self.num_followers, self.num_obstacles, "FormationCore.state")
        self._state = value.contiguous()

    # ------------------------------------------------------------------ reset
    def _empty_state(self) -> None:
        b, n, m = self.num_envs, self.num_followers, self.num_obstacles
        spec = self.source.build(np.random.default_rng(0)).target
        self._state = State(
            pos=np.zeros((b, n, 3)), vel=np.zeros((b, n, 3)), leader_pos=np.zeros((b, 3)),
            leader_vel=np.zeros((b, 3)), target_pos=np.zeros((b, 3)), target_vel=np.zeros((b, 3)),
            obstacle_center=np.tile(_PAD_CENTER, (b, m, 1)), obstacle_vel=np.zeros((b, m, 3)),
            obstacle_radius=np.full((b, m), 0.1), obstacle_height=np.full((b, m), 0.1),
            obstacle_active=np.zeros((b, m), dtype=bool), time=np.zeros(b),
            step=np.zeros(b, dtype=np.int64), episode_id=np.zeros(b, dtype=np.int64),
            leader_latch=np.zeros((b, m), dtype=np.int8), target=target_path_arrays([spec] * b),
            config=self.config)
        self._started = False

    @property
    def started(self) -> bool:
        return self._started

    def seed(self, seed: int | None) -> None:
        """Reseed every lane: lane i gets ``seed + i`` (fresh entropy when ``seed`` is None)."""
        if seed is None:
            self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]
        else:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a non-negative int or None, got {seed!r}")
            self._rngs = [np.random.default_rng(int(seed) + i) for i in range(self.num_envs)]

    def seed_lanes(self, seeds) -> None:
        """Seed lane i with ``seeds[i]`` (one non-negative int per lane), for arbitrary seed lists."""
        seeds = list(seeds)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seed_lanes: need {self.num_envs} seeds, got {len(seeds)}")
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
                raise ValueError(f"seed_lanes: seeds must be non-negative ints, got {s!r}")
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]

    def rng(self, lane: int) -> np.random.Generator:
        return self._rngs[lane]

    def reset(self, seed: int | None = None, mask: np.ndarray | None = None) -> State:
        """Reset the lanes in ``mask`` (all when None); ``seed`` reseeds all lanes first."""
        if seed is not None:
            self.seed(seed)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"reset mask must have shape ({self.num_envs},), got {mask.shape}")
        idx = np.nonzero(mask)[0]
        if len(idx) == 0:
            return self.state
        before = self.state
        # a fixed scenario's full reset writes the same start arrays every time (but the episode ids)
        remembered = (self._start_memo is not None and self._target_memo is not None and len(idx) == self.num_envs
                      and self.source.fixed is not None)
        self._write_lanes(idx, None if remembered else self._layouts(idx))
        lanes_reset = getattr(self._ctx, "lanes_reset", None)  # (the numba step context's carried margins)
        if lanes_reset is not None:
            lanes_reset(before, self.state)
        self.metrics.reset(mask)
        self._fe_state.clear()
        self.error = self.error.copy()
        if self.source.fixed is not None:  # one start for every lane and episode: its error once
            if self._fixed_error is None:
                self._fixed_error = _start_errors(self.backend, self.state.pos[idx[:1]] -
                                                  self.state.leader_pos[idx[:1], None], self.template)
            self.error[idx] = self._fixed_error[0]
        else:
            self.error[idx] = _start_errors(self.backend, self.state.pos[idx] - self.state.leader_pos[idx, None],
                                            self.template)
        self._started = True
        return self.state

    def _layouts(self, idx: np.ndarray) -> layouts.Layouts:
        """The start layouts of lanes ``idx``, drawn from their generators: tiled for a fixed
        scenario, by the source's batched ``lanes`` where it has one, else lane by lane (``build``)."""
        src, n, m = self.source, self.num_followers, self.num_obstacles
        if src.fixed is not None:
            if self._fixed_layout is None:
                self._fixed_layout = layouts.from_scenarios([src.fixed], n, m)
            return layouts.tile(self._fixed_layout, len(idx))
        rngs = [self._rngs[i] for i in idx]
        if src.lanes is None:
            return layouts.from_scenarios([src.build(rng) for rng in rngs], n, m)  # reset-time only
        lay = src.lanes(rngs)
        if lay.followers.shape[1] != n:
            raise ValueError(f"scenario {src.name!r} has {lay.followers.shape[1]} followers, the env has {n}")
        count = lay.active.sum(axis=1)
        if count.size and count.max() > m:
            raise ValueError(f"scenario {src.name!r} has {int(count.max())} obstacles, more than max_obstacles={m}")
        return lay

    def _write_lanes(self, idx: np.ndarray, lay: layouts.Layouts | None) -> None:
        """Write the start layouts ``lay`` into lanes ``idx`` (a new State); ``lay`` None: a fixed
        scenario's full reset, from the arrays its first full reset wrote (:attr:`_start_memo`)."""
        c = self.config
        s = self.state
        if lay is None:
            arrays = {k: v.copy() for k, v in self._start_memo.items()}
            arrays["episode_id"] = s.episode_id + 1
        else:
            arrays = self._start_arrays(s, idx, lay)
            if self.source.fixed is not None and len(idx) == self.num_envs:  # every row written: s's only in the ids
                self._start_memo = {k: v.copy() for k, v in arrays.items() if k != "episode_id"}
        every = len(idx) == self.num_envs  # all lanes (idx is sorted and unique), so every time is 0
        memo = self._target_memo
        if every and memo is not None and self.source.fixed is not None:
            # a fixed scenario's full reset: the same pure results as the last one
            path, tpos, tvel, goal_t, goal_pos = memo
        else:
            new_path = lay.target
            if every and all(o.dtype == w.dtype and o.shape == w.shape for o, w in zip(s.target, new_path)):
                path = new_path  # what _set_rows would give: every row of each array replaced, same dtype
            else:
                path = TargetPath(*[_set_rows(old, idx, new) for old, new in zip(s.target, new_path)])
            tpos, tvel = self.backend.target_state(path, arrays["time"])
            goal_t = np.minimum(path.motion_time, c.horizon)
            goal_pos, _ = self.backend.target_state(path, goal_t)
            self._target_memo = (path, tpos, tvel, goal_t, goal_pos) if every else None
        self._state = s.replace(target=path, target_pos=tpos, target_vel=tvel, **arrays)
        self._remember_fields(self.state)
        if not every:  # the other lanes' State.region_free holds for the new state (their arrays are s's)
            for delta0, free in s._region_free.items():
                kept = free.copy()
                kept[idx] = False
                self.state.remember_region_free(delta0, kept)
        self.goal_time = goal_t
        self.goal_pos = goal_pos
        center, vel = arrays["obstacle_center"], arrays["obstacle_vel"]
        if lay is None:  # the remembered start of a fixed scenario: its obstacles' motion as found then
            self._obstacles_move, self._obstacles_rise = self._start_motion
        elif not every and not self._obstacles_move:
            # the other lanes' centres stood still since they were checked: only the new ones count
            self._obstacles_move = not static_centres(center[idx], vel[idx], c.dt)
            self._obstacles_rise = bool(vel[idx, :, 2].any())
        else:
            self._obstacles_move = not static_centres(center, vel, c.dt)
            self._obstacles_rise = bool(vel[..., 2].any())
            self._start_motion = (self._obstacles_move, self._obstacles_rise)  # (read only with _start_memo)

    def _start_arrays(self, s: State, idx: np.ndarray, lay: layouts.Layouts) -> dict:
        """The arrays of ``s`` with lanes ``idx`` set to the start layouts ``lay`` (new arrays)."""
        m = self.num_obstacles
        arrays = {k: getattr(s, k).copy() for k in (
            "pos", "vel", "leader_pos", "leader_vel", "obstacle_center", "obstacle_vel", "obstacle_radius",
            "obstacle_height", "obstacle_active", "time", "step", "episode_id", "leader_latch")}
        arrays["pos"][idx] = lay.followers
        arrays["leader_pos"][idx] = lay.leader
        take = min(m, lay.center.shape[1])  # slots beyond the layout's are padding; beyond m, inactive
        for key, new, pad in (("obstacle_center", lay.center, _PAD_CENTER), ("obstacle_vel", lay.velocity, 0.0),
                              ("obstacle_radius", lay.radius, 0.1), ("obstacle_height", lay.height, 0.1),
                              ("obstacle_active", lay.active, False)):
            out = arrays[key]
            if take < m:
                out[idx, take:] = pad
            out[idx, :take] = new[:, :take]
        arrays["vel"][idx] = 0.0
        arrays["leader_vel"][idx] = 0.0
        arrays["time"][idx] = 0.0
        arrays["step"][idx] = 0
        arrays["episode_id"][idx] += 1
        arrays["leader_latch"][idx] = laws.LATCH_NONE
        return arrays

    def _remember_fields(self, state: State, prev: State | None = None) -> None:
        """Compute ``state``'s envelopes for :attr:`_inflates` with the backend and record them in its
        memo. After a step from ``prev`` (the same cylinders, centres moved) the semi-axes are
        ``prev``'s and, where no obstacle moves vertically, the under-pass flags too."""
        c = self.config
        for key in self._inflates:
            if prev is not None and not self._obstacles_rise:
                _, a, b, active, under = prev.obstacle_field(key)
                field = laws.ObstacleField(state.obstacle_center, a, b, active, under)
            else:
                field = self.backend.obstacle_field(
                    state.obstacle_center, state.obstacle_radius, state.obstacle_height, state.obstacle_active,
                    r_drone=c.r_drone, floor=c.floor, envelope=c.envelope, inflate=key)
            state.remember_obstacle_field(key, field)

    # ------------------------------------------------------------------ step
    def step(self, follower_accel: np.ndarray, leader_accel: np.ndarray | None = None) -> StepResult:
        """Advance all lanes by one env step.

        Args:
            follower_accel: ``(B, N, 3)`` commanded μ [m/s²], finite (the adapters validate).
            leader_accel: ``(B, 3)`` for ``leader="agent"``.

        The reward is the env's own; the residual adapters subtract their penalty
        (:func:`vapf_env.residual.residual_penalty`, the one place it is computed).
        """
        return self.step_observe(follower_accel, leader_accel, False)[0]

    def step_observe(self, follower_accel: np.ndarray, leader_accel: np.ndarray | None = None, observe: bool = True):
        """:meth:`step`, then :meth:`observe_followers` of the new state: (the StepResult, the
        observations ``(B, N, dim)`` float32), as one backend call where the backend fuses them
        (:meth:`vapf_env.backend.Backend.fused_step`). ``observe`` False: the observations are
        None (:meth:`step`)."""
        if not self._started:
            raise RuntimeError("step() called before reset()")
        prev = self.state
        if self._leader_law:  # its stall escape's timer (Backend.escape_timer's arguments)
            escape = self._escape
            field = prev.obstacle_field(self._leader_inflate)
            leader_accel = None  # (the law drives the leader)
        else:
            _check_leader_accel(self.config, leader_accel)
            escape = field = None
        fused = None
        if observe and not self._obstacles_rise:  # the new envelopes are prev's with the new centres
            fused = self._fused
            if fused is not None:
                fused = fused(prev, field, follower_accel, leader_accel, self._obstacles_move, escape, self.metrics,
                              self.goal_pos, self.goal_time, self.error)
        if fused is not None:
            new, res, obs = fused
            self._state = new
            if self._obstacles_move:  # (else the same obstacle arrays: the new State shares prev's envelopes)
                self._remember_fields(new, prev)
            self.error = res.formation_error
            return res, obs
        timer = None if escape is None else self.backend.escape_timer(*escape)
        moved = self.backend.advance(self._ctx, prev, field, follower_accel, leader_accel, self._obstacles_move,
                                     timer, self.error)
        new = self._state = _next_state(prev, moved)
        self._remember_fields(new, prev)
        res = self.backend.finish(self._ctx, prev, new, moved, self.metrics, self.goal_pos, self.goal_time,
                                  self._fe_state)
        obs = self.observe_followers() if observe else None
        self.error = res.formation_error
        return res, obs

    # ------------------------------------------------------------------ observations and metrics
    def observe_followers(self) -> np.ndarray:
        """The followers' observations of :attr:`state` ``(B, N, dim)`` float32, by this core's backend."""
        return self.backend.observe_followers(self.state)

    def observe_leader(self) -> np.ndarray:
        """The leader's observation of :attr:`state` ``(B, dim)`` float32, by this core's backend."""
        return self.backend.observe_leader(self.state)

    def episode_metrics(self, lane: int) -> dict:
        """The metrics of ``lane``'s current (just finished) episode (docs/metrics.md)."""
        return self.metrics.episode(lane)

    def lanes_metrics(self, lanes, info: bool = False) -> list[dict]:
        """:meth:`episode_metrics` of each lane of ``lanes`` (lane indices), in that order, in one
        call over those lanes only; ``info``: as :func:`vapf_env.metrics.info_metrics` gives them
        (NaN as None)."""
        return self.metrics.episodes(lanes, info)


def _start_errors(backend: Backend, rel: np.ndarray, template: np.ndarray) -> np.ndarray:
    """The formation error ``(k,)`` [m] of the start positions ``rel`` ``(k, N, 3)`` (followers
    relative to the leader), computed once per distinct start (their bytes: a lane's error depends
    on its own row only, so this is the per-lane result bit for bit; fixed scenarios have one)."""
    k = len(rel)
    if k < 2:
        return backend.formation_error(rel, template)
    rows = np.ascontiguousarray(rel).reshape(k, -1)
    keys = rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).reshape(k)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    if len(first) == k:
        return backend.formation_error(rel, template)
    return backend.formation_error(rel[first], template)[inverse.reshape(k)]


def _set_rows(old: np.ndarray, idx: np.ndarray, new: np.ndarray) -> np.ndarray:
    out = old.copy()
    out[idx] = new
    return out
