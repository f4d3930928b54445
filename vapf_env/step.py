"""One step of the batched core, after the actions are in: the numpy reference.

:class:`vapf_env.core.FormationCore` runs every step as two backend calls (see
:mod:`vapf_env.backend`); the numpy backend calls the two functions here, the numba backend
their fused twins in :mod:`vapf_env._numba.step`, which equal them:

- :func:`advance`: the virtual leader's law (unless the leader is an agent), semi-implicit
  Euler of the followers and the leader, the clock, the obstacles and the target;
- :func:`finish`: the measurements of the new state (formation error, collisions, the
  influence-region test, flight angles and aircraft mapping), the metric accumulator's update,
  the outcome (success, termination, truncation) and the shaped reward.

Shapes: ``B`` lanes, ``N`` followers, ``M`` obstacles; SI units (see docs/design.md for the
laws and docs/metrics.md for the metrics).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import laws
from .dynamics import flight_and_aircraft, integrate
from .geometry import collisions
from .metrics import MetricsAccumulator, StepMeasures, formation_error
from .scenarios import target_state

__all__ = ["Advanced", "StepResult", "advance", "finish", "shaped_reward", "leader_inflate", "leader_law",
           "escape_time", "leader_escape", "formation_stall_timer", "hold_timer", "escape_timer"]


class Advanced(NamedTuple):
    """The arrays of a state after :func:`advance` (the rest of the state is carried)."""

    pos: np.ndarray              # (B, N, 3) [m]
    vel: np.ndarray              # (B, N, 3) [m/s]
    leader_pos: np.ndarray       # (B, 3) [m]
    leader_vel: np.ndarray       # (B, 3) [m/s]
    target_pos: np.ndarray       # (B, 3) [m], at the new time
    target_vel: np.ndarray       # (B, 3) [m/s]
    obstacle_center: np.ndarray  # (B, M, 3) [m]
    time: np.ndarray             # (B,) [s]
    step: np.ndarray             # (B,) int64
    leader_latch: np.ndarray     # (B, M) int8, the leader law's latch
    mu: np.ndarray               # (B, N, 3) follower μ applied (norm-clipped to a_max) [m/s²]
    leader_mu: np.ndarray        # (B, 3) leader μ applied [m/s²]


@dataclass
class StepResult:
    """What one core step reports, all batched over lanes.

    reward ``(B, N)``, terminated / truncated / collided / success ``(B,)`` bool,
    formation_error ``(B,)`` [m], aircraft: dict of ``(B, N)`` arrays (alpha, beta, bank [rad],
    lift, thrust [N]), mu ``(B, N, 3)`` and leader_mu ``(B, 3)`` applied [m/s²].
    """

    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    collided: np.ndarray
    success: np.ndarray
    formation_error: np.ndarray
    aircraft: dict
    mu: np.ndarray
    leader_mu: np.ndarray
    #: where the backend wrote them as one block: ``(6, B, N)`` = reward, alpha, beta, bank, lift,
    #: thrust (the arrays above are its rows), else None. For the B = 1 adapters, which read a lane
    #: of it with one call.
    per_drone: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)
    #: likewise ``(4, B)`` bool = collided, success, terminated, truncated, or None
    flags: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)


class _BlockRow:
    """A field of a :class:`BlockStepResult`: row ``index`` of its block ``block``, made where it is
    read (a view: writing into it writes the block); assigning the field replaces it."""

    def __init__(self, block: str, index: int):
        self.block, self.index = block, index

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        hit = obj.__dict__.get(self.name)
        return getattr(obj, self.block)[self.index] if hit is None else hit

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.name] = value


class BlockStepResult(StepResult):
    """A :class:`StepResult` of the blocks a kernel wrote, ``per_drone`` ``(6, B, N)`` and ``flags``
    ``(4, B)``: its per-drone and flag arrays are their rows, made where they are read (at B = 1
    making all ten for every step costs more than the step's arithmetic). It reads, compares and
    is assigned like a StepResult."""

    def __init__(self, per_drone: np.ndarray, flags: np.ndarray, formation_error: np.ndarray, mu: np.ndarray,
                 leader_mu: np.ndarray, **fields):
        d = self.__dict__
        d["per_drone"], d["flags"], d["formation_error"], d["mu"], d["leader_mu"] = (
            per_drone, flags, formation_error, mu, leader_mu)
        for name, value in fields.items():  # StepResult's other fields given (dataclasses.replace): as assigned
            if name not in _ROW_FIELDS:
                raise TypeError(f"BlockStepResult got an unexpected keyword argument {name!r}")
            setattr(self, name, value)

    reward = _BlockRow("per_drone", 0)
    collided = _BlockRow("flags", 0)
    success = _BlockRow("flags", 1)
    terminated = _BlockRow("flags", 2)
    truncated = _BlockRow("flags", 3)

    @property
    def aircraft(self) -> dict:
        hit = self.__dict__.get("aircraft")
        if hit is None:  # made once (a caller may change the dict)
            d = self.per_drone
            hit = self.__dict__["aircraft"] = {"alpha": d[1], "beta": d[2], "bank": d[3], "lift": d[4], "thrust": d[5]}
        return hit

    @aircraft.setter
    def aircraft(self, value: dict) -> None:
        self.__dict__["aircraft"] = value


_ROW_FIELDS = frozenset({"reward", "collided", "success", "terminated", "truncated", "aircraft"})


def leader_law(config) -> bool:
    """Whether the core's leader law drives the virtual leader (every mode but ``"agent"``)."""
    return config.leader != "agent"


def leader_inflate(config) -> float:
    """How much the leader law inflates the envelopes [m]: r_a for ``"rigid"``, else 0."""
    return float(config.gains.r_a) if config.leader == "rigid" else 0.0


def escape_time(config) -> float:
    """The stall-escape period [s]: half the stall time of the local-minima metric, so that the
    composite law switches sides before a stall is counted (docs/design.md, "Stall escape")."""
    return 0.5 * float(config.stall_time)


def hold_grace(config) -> float:
    """The time [s] the composite leader may stay within ``goal_radius`` of one point, far from the
    target, before that time also runs its stall escape: 1.5 stall times (3 s at the defaults), so
    the first such escape comes at 2 stall times, as long as a stalled formation has waited."""
    return 1.5 * float(config.stall_time)


def leader_escape(config, stall_timer):
    """The virtual leader's stall-escape trigger ``(B,)`` bool from the metric accumulator's leader
    stall timer ``stall_timer`` ``(B,)`` [s] (None: never)."""
    if stall_timer is None:
        return None
    return laws.escape_trigger(stall_timer, config.dt, escape_time(config))


def formation_stall_timer(timer: np.ndarray) -> np.ndarray:
    """The timer ``(B,)`` [s] the composite leader's stall escape runs on, from the metric
    accumulator's stall timers ``(B, N + 1)`` (the followers', then the leader's): the leader's own,
    or, where longer, the time every follower has been slow (the formation is held while the virtual
    leader creeps: measured on `random` seed 244, where the leader oscillated just above the stall
    speed in a cluster's gap and never triggered its escape while its followers stalled)."""
    return np.maximum(timer[:, -1], timer[:, :-1].min(axis=1, initial=np.inf))


def hold_timer(timer: np.ndarray, hold_time: np.ndarray, hold_escapes: np.ndarray, *, grace: float, dt: float,
               escape_time: float) -> np.ndarray:
    """The composite leader's escape timer ``(B,)`` [s]: the formation's stall timer ``timer``
    (:func:`formation_stall_timer`) or, where longer, the leader's hold time ``hold_time`` ``(B,)``
    beyond the hold grace ``grace`` (:func:`hold_grace`). The hold time is the accumulator's
    (:meth:`vapf_env.metrics.MetricsAccumulator.update`): how long the leader has stayed within
    ``goal_radius`` of one anchor point while further than ``goal_radius`` from the target.
    Counts the escapes this step triggers because of the hold timer in ``hold_escapes`` ``(B,)``
    int64 (the accumulator's, in place: the ``hold_escapes`` metric)."""
    hold = hold_time - grace
    held = hold > timer
    if held.any():
        timer = np.where(held, hold, timer)
        hold_escapes[...] += held & laws.escape_trigger(timer, dt, escape_time)
    return timer


def escape_timer(stall_timer: np.ndarray, hold_time: np.ndarray, hold_escapes: np.ndarray, c: tuple) -> np.ndarray:
    """The timer ``(B,)`` [s] the leader law's stall escape runs on, from the accumulator's
    ``stall_timer`` ``(B, N + 1)``, ``hold_time`` ``(B,)`` and ``hold_escapes`` ``(B,)`` (counted in
    place): :func:`formation_stall_timer`, then, where ``c`` = (hold, grace, dt, escape time) has
    ``hold`` (the composite leader), :func:`hold_timer`."""
    hold, grace, dt, esc = c
    timer = formation_stall_timer(stall_timer)
    return hold_timer(timer, hold_time, hold_escapes, grace=grace, dt=dt, escape_time=esc) if hold else timer


def advance(config, state, leader_field, follower_accel, leader_accel, obstacles_move: bool,
            stall_timer=None, error=None) -> Advanced:
    """Advance every lane of ``state`` by one env step of ``dt``.

    Args:
        config: the state's :class:`vapf_env.config.EnvConfig`.
        leader_field: ``state.obstacle_field(leader_inflate(config))``, the envelopes the leader
            law avoids (unused where the leader is an agent).
        follower_accel: ``(B, N, 3)`` commanded μ [m/s²] (norm-clipped to a_max here).
        leader_accel: ``(B, 3)`` commanded leader μ where the leader is an agent, else None
            (the leader law computes it).
        obstacles_move: False where no obstacle has a velocity (the centre array is carried).
        stall_timer: ``(B,)`` [s] the metric accumulator's leader stall timer, for the composite
            leader's stall escape (:func:`leader_escape`); None: no escape.
        error: ``(B,)`` [m] the formation error of ``state``, for the composite leader's formation
            feedback (:func:`vapf_env.laws.formation_feedback`); None: none.
    """
    c = config
    if leader_law(c):
        leader_accel, latch, _ = laws.leader_control(
            c.leader, state.leader_pos, state.leader_vel, state.target_pos, state.target_vel, leader_field,
            state.leader_latch, c.gains, floor=c.floor, r_drone=c.r_drone, floor_length=c.floor_length,
            min_speed=c.stall_speed, escape=leader_escape(c, stall_timer), error=error)
    else:
        latch = state.leader_latch
    pos, vel, mu = integrate(state.pos, state.vel, follower_accel, dt=c.dt, a_max=c.a_max, v_max=c.v_max,
                             substeps=c.substeps)
    lpos, lvel, lmu = integrate(state.leader_pos, state.leader_vel, leader_accel, dt=c.dt, a_max=c.a_max,
                                v_max=c.v_max, substeps=c.substeps)
    time = state.time + c.dt
    tpos, tvel = target_state(state.target, time)
    center = state.obstacle_center + state.obstacle_vel * c.dt if obstacles_move else state.obstacle_center
    return Advanced(pos, vel, lpos, lvel, tpos, tvel, center, time, state.step + 1, latch, mu, lmu)


def finish(config, template, horizon_steps: int, prev, new, moved: Advanced, metrics: MetricsAccumulator, goal_pos,
           goal_time, fe_state: dict | None = None) -> StepResult:
    """Measure the state ``new`` reached from ``prev``, add the step to ``metrics`` and score it.

    Args:
        config, template: the core's config and formation template ``(N, 3)`` [m].
        horizon_steps: the episode length in steps.
        moved: what :func:`advance` returned (``new`` holds its arrays; μ applied is read here).
        goal_pos, goal_time: ``(B, 3)`` the target's final position [m] and the time it gets
            there [s] (capped at the horizon).
        fe_state: the formation error's warm-start memory (N > 6), kept by the core.

    Success: no collision in the episode, the leader within ``goal_radius`` of the target's final
    position after the target stopped, and the formation re-formed (E <= formation_tol held for
    hold_time; at the horizon, the final E <= formation_tol).
    """
    c = config
    mu = moved.mu
    error = formation_error(new.pos - new.leader_pos[:, None, :], template, state=fe_state)
    hit, clear, pairs = collisions(new.pos, new.obstacle_center, new.obstacle_radius, new.obstacle_height,
                                   new.obstacle_active, r_drone=c.r_drone, floor=c.floor)
    agents = np.concatenate([new.pos, new.leader_pos[:, None, :]], axis=1)
    inside_any = laws.any_inside(agents, new.obstacle_field(), c.gains.delta0)
    alpha, beta, speed, air = flight_and_aircraft(new.vel, mu, mass=c.mass, gravity=c.gravity,
                                                  drag_coeff=c.drag_coeff)
    d_goal = laws.norm(new.leader_pos - new.target_pos)
    metrics.update(c.dt, StepMeasures(
        time=new.time, pos_prev=prev.pos, pos=new.pos, leader_prev=prev.leader_pos, leader=new.leader_pos,
        speed_all=np.concatenate([speed, laws.norm(new.leader_vel)[:, None]], axis=1),
        leader_far=d_goal > c.goal_radius, error=error, inside_any=inside_any, collided=hit, clearance=clear,
        pairs=pairs, alpha=alpha, beta=beta, moving=speed >= c.stall_speed, mu=mu, bank=air["bank"]))
    near_goal = laws.norm(new.leader_pos - goal_pos) < c.goal_radius
    clean = ~hit & (metrics.collisions == 0) & near_goal & (new.time >= goal_time - 1e-9)
    at_horizon = new.step >= horizon_steps
    held = metrics.formed_for(new.time) >= c.hold_time - 1e-9
    success = clean & (held | (at_horizon & (error <= c.formation_tol)))
    metrics.mark_success(success, new.time)
    terminated = hit | success
    truncated = at_horizon & ~terminated
    progress = (laws.norm(prev.leader_pos - prev.target_pos) - d_goal) / (c.v_max * c.dt)
    reward = shaped_reward(c.reward, error=error, collided=hit.astype(float), progress=progress,
                           action=mu / c.a_max)
    return StepResult(reward=reward, terminated=terminated, truncated=truncated, collided=hit, success=success,
                      formation_error=error, aircraft=air, mu=mu, leader_mu=moved.leader_mu)


def shaped_reward(weights, *, error, collided, progress, action):
    """Shaped reward per follower ``(B, N)`` (weights in :class:`vapf_env.config.RewardWeights`).

    Args: error ``(B,)`` formation error [m]; collided ``(B,)``; progress ``(B,)`` normalised
    leader progress in [-1, 1]; action ``(B, N, 3)`` normalised. (The residual
    penalty is the residual adapters' own: :func:`vapf_env.residual.residual_penalty`.)
    """
    shared = -weights.formation * error - weights.collision * collided + weights.progress * progress
    own = -weights.effort * (action * action).sum(axis=2)
    return shared[:, None] + own
