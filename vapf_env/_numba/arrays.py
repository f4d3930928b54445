"""The named tuples the kernels take: groups of arrays (``B`` lanes first) and of scalars.

A kernel called from Python takes each group as a *plain* tuple in the field order below and
names it on its first line (``s = Bodies(*s)``). numba types a plain tuple's elements in C, as
fast as separate arguments; it types a named tuple in Python, at about twice the cost per element
(measured: 30 arrays, 2.3 µs as a plain tuple, 3.9 µs as a named tuple, 1.9 µs as 30 arguments),
which at B = 1 is a tenth of a step. Kernels called from kernels pass the named tuples as they are.
:func:`vapf_env._numba.plain` turns a named tuple into the plain one.

The scenario's :class:`vapf_env.scenarios.TargetPath`, the envelopes' :class:`vapf_env.laws.ObstacleField`
and the accumulator's :class:`vapf_env.metrics.MetricArrays` and :class:`vapf_env.metrics.StepMeasures`
are used as they are defined there.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Bodies(NamedTuple):
    """The arrays of a :class:`vapf_env.state.State` the kernels read."""

    pos: np.ndarray              # (B, N, 3) follower position [m]
    vel: np.ndarray              # (B, N, 3) [m/s]
    leader_pos: np.ndarray       # (B, 3) [m]
    leader_vel: np.ndarray       # (B, 3) [m/s]
    target_pos: np.ndarray       # (B, 3) [m]
    target_vel: np.ndarray       # (B, 3) [m/s]
    obstacle_center: np.ndarray  # (B, M, 3) [m]
    obstacle_vel: np.ndarray     # (B, M, 3) [m/s]
    obstacle_radius: np.ndarray  # (B, M) [m]
    obstacle_height: np.ndarray  # (B, M) [m]
    time: np.ndarray             # (B,) [s]
    step: np.ndarray             # (B,) int64
    leader_latch: np.ndarray     # (B, M) int8


def bodies(state) -> tuple:
    """The plain :class:`Bodies` tuple of ``state``."""
    s = state
    return (s.pos, s.vel, s.leader_pos, s.leader_vel, s.target_pos, s.target_vel, s.obstacle_center,
            s.obstacle_vel, s.obstacle_radius, s.obstacle_height, s.time, s.step, s.leader_latch)


class Previous(NamedTuple):
    """The arrays of the state before a step that the step's score reads."""

    pos: np.ndarray         # (B, N, 3) [m]
    leader_pos: np.ndarray  # (B, 3) [m]
    target_pos: np.ndarray  # (B, 3) [m]


class Avoid(NamedTuple):
    """The scalars of an avoidance law (:func:`vapf_env.laws.avoidance`)."""

    delta0: float        # influence region δ < δ0
    k_o: float           # barrier gain [m/s²]
    k_n: float           # approach damping [1/s]
    vortex: bool         # composite (True) or conventional (False)
    floor: bool          # the floor barrier is on
    r_drone: float       # [m]
    floor_length: float  # ℓ_f [m]
    min_speed: float     # below it the heading comes from F_des [m/s]
    d0sq: float          # δ0²
    keep_vertical: bool  # latched vertical senses are kept (laws.avoidance's keep_vertical)
    unit_heading: bool   # the heading as h/|h| (laws.avoidance's unit_heading)


def avoid(gains, *, vortex: bool, floor: bool, r_drone: float, floor_length: float, min_speed: float,
          keep_vertical: bool = False, unit_heading: bool = False) -> tuple:
    """The plain :class:`Avoid` tuple of ``gains`` (a :class:`vapf_env.config.Gains`) and the env's settings."""
    return (float(gains.delta0), float(gains.k_o), float(gains.k_n), bool(vortex), bool(floor), float(r_drone),
            float(floor_length), float(min_speed), float(gains.delta0**2), bool(keep_vertical), bool(unit_heading))


class LeaderGains(NamedTuple):
    """The leader law's own scalars (:func:`vapf_env.laws.leader_force`) and its formation
    feedback (:func:`vapf_env.laws.formation_feedback`: off where ``k_f`` is 0)."""

    k_t: float            # leader-target attraction [1/s²]
    k_m: float            # leader damping [1/s]
    d: float              # switching distance [m]
    undamped_sense: bool  # the vortex sense from F_a (True) or F_l (False)
    k_f: float            # formation feedback gain [1/m] (0: off)
    e_f: float            # the formation error it ignores [m]
    f_min: float          # the least factor on F_a
    error: np.ndarray     # (B,) the formation error of the state [m] ((0,) where off)


_NO_ERROR = np.zeros(0)


def leader_gains(gains, mode: str, error, b: int) -> tuple:
    """The plain :class:`LeaderGains` of ``gains`` for the leader law in ``mode`` on B = ``b`` lanes
    whose formation error is ``error`` ``(B,)`` [m]: the feedback is on for ``"composite"`` with an
    error and ``gains.k_f`` > 0 (as :func:`vapf_env.laws.leader_control` has it), else off."""
    on = mode == "composite" and error is not None and gains.k_f != 0.0
    err = _NO_ERROR
    if on:
        err = np.ascontiguousarray(error, dtype=np.float64)
        if err.shape != (b,):
            raise ValueError(f"leader_control: error must have shape ({b},), got {err.shape}")
    return (float(gains.k_t), float(gains.k_m), float(gains.d), bool(gains.undamped_sense),
            float(gains.k_f) if on else 0.0, float(gains.e_f), float(gains.f_min), err)


class Limits(NamedTuple):
    """The integration's scalars (:func:`vapf_env.dynamics.integrate`)."""

    dt: float       # env step [s]
    a_max: float    # [m/s²]
    v_max: float    # [m/s]
    substeps: int


class Motion(NamedTuple):
    """The scalars of :func:`vapf_env._numba.step.advance` (flat: a parallel form cannot take nested
    tuples)."""

    dt: float         # env step [s]
    a_max: float      # [m/s²]
    v_max: float      # [m/s]
    substeps: int
    leader_law: bool  # the leader law drives the leader (else its acceleration is given)
    move: bool        # some obstacle moves: the centres are advanced (else carried, not written)


class LeaderArrays(NamedTuple):
    """The leader law's outputs (mu, inside) and work arrays (f, lean); every element is written
    before it is read."""

    f: np.ndarray       # (B, 1, 3) F_l
    lean: np.ndarray    # (B, 1, 3) F_a
    mu: np.ndarray      # (B, 1, 3) μ_l before the clip
    inside: np.ndarray  # (B, 1, M) bool


class Finish(NamedTuple):
    """The scalars (and the template) of the step's measurements, metric update and score
    (:func:`vapf_env.step.finish`)."""

    dt: float
    r_drone: float
    floor: bool
    delta0: float
    mass: float
    gravity: float
    drag_coeff: float
    goal_radius: float
    stall_speed: float
    stall_time: float
    formation_tol: float
    hold_time: float
    planar: bool          # the template is planar: the kernel computes E (else it is given)
    t2: np.ndarray        # (N, 2) the planar template's coordinates in its plane (zeros where not planar)
    ss: float             # Σ |template|²
    horizon_steps: int
    v_dt: float           # v_max·dt, the progress scale [m]
    a_max: float
    w_formation: float
    w_collision: float
    w_progress: float
    w_effort: float


class Actions(NamedTuple):
    """What the step applied."""

    mu: np.ndarray        # (B, N, 3) follower μ applied [m/s²]


class Goal(NamedTuple):
    pos: np.ndarray   # (B, 3) the target's final position [m]
    time: np.ndarray  # (B,) the time it gets there [s]


class StepOut(NamedTuple):
    """The step's results, one new array each (they go into the StepResult)."""

    error: np.ndarray       # (B,) formation error [m] (given where the template is not planar)
    hit: np.ndarray         # (B,) bool collided
    success: np.ndarray     # (B,) bool
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray   # (B,) bool
    reward: np.ndarray      # (B, N)
    alpha: np.ndarray       # (B, N) flight-path angle [rad]
    beta: np.ndarray        # (B, N) heading [rad]
    bank: np.ndarray        # (B, N) [rad]
    lift: np.ndarray        # (B, N) [N]
    thrust: np.ndarray      # (B, N) [N]


class Work(NamedTuple):
    """The step's work arrays (owned by the core's step context, overwritten every step)."""

    dmin: np.ndarray        # (B,) lane minimum of the clearance to the cylinders [m]
    clearance: np.ndarray   # (B, 1, 1) view of dmin (M > 0), or (B, N, 0): what the accumulator reads
    pairs: np.ndarray       # (B, P) pair distances [m]
    inside: np.ndarray      # (B,) bool any agent in an influence region
    speed: np.ndarray       # (B, N) [m/s]
    speed_all: np.ndarray   # (B, N + 1) followers and leader [m/s]
    leader_far: np.ndarray  # (B,) bool
    moving: np.ndarray      # (B, N) bool the heading is defined
    d_goal: np.ndarray      # (B,) leader-target distance [m]
    static: np.ndarray      # (B, 2) geometry.collisions_min's carried bound parts, or (B, 0): none
    static_of: np.ndarray   # (B,) int64 the episode they are of, or (0,)
    margin: np.ndarray      # (B, N + 1) [m] geometry.inside_any's carried margins, or (B, 0): none
    anchor: np.ndarray      # (B, N + 1, 3) [m] where they were taken, or (B, 0, 3)
    carried: np.ndarray     # (B,) int64 the episode they are of, or (0,)
    episode: np.ndarray     # (B,) int64 the state's episode ids (−1 where the obstacles moved), or (0,)
    free: np.ndarray        # (B, N) bool the followers clear of every region (State.region_free), or (B, 0)


class Accumulate(NamedTuple):
    """The accumulator's scalars (:class:`vapf_env.metrics.MetricsAccumulator`)."""

    dt: float
    tol: float
    hold: float
    stall_speed: float
    stall_time: float
    goal_radius: float  # [m]


class Observe(NamedTuple):
    """The observations' scalars (:class:`vapf_env.config.EnvConfig`)."""

    pos_scale: float  # [m]
    v_max: float      # [m/s]
    k: int            # nearest obstacles observed


def observe(config) -> tuple:
    """The plain :class:`Observe` tuple of ``config`` (an :class:`vapf_env.config.EnvConfig`)."""
    return float(config.pos_scale), float(config.v_max), int(config.num_obstacle_obs)
