"""The one boundary between the simulator and its two implementations.

Every law, measurement and step of the core exists twice: as the plain numpy reference
(:mod:`vapf_env.laws`, :mod:`~vapf_env.dynamics`, :mod:`~vapf_env.geometry`,
:mod:`~vapf_env.metrics`, :mod:`~vapf_env.observation`, :func:`vapf_env.scenarios.target_state`
and :mod:`vapf_env.step`) and compiled with numba (:mod:`vapf_env._numba`). A :class:`Backend`
is one of them behind one interface: :class:`NumpyBackend` calls the references,
:class:`NumbaBackend` the kernels. The two agree bit for bit, or to 1e-10 where libm and numpy's
SIMD loops round transcendental functions differently (``tests/envs/test_kernels.py``; see
docs/performance.md).

The process-wide backend is chosen once, at import: ``VAPF_BACKEND=numba|numpy`` (default:
numba where it is installed; ``VAPF_NO_NUMBA=1`` means numpy). :func:`get_backend` returns it,
:func:`set_backend` changes it and :func:`use_backend` changes it for a ``with`` block (tests).
A :class:`vapf_env.core.FormationCore` takes its backend when it is built (``backend=``, default
the process-wide one) and keeps it; the experts in ``agents`` call :func:`get_backend`.

Shapes: ``B`` lanes, ``A`` agents evaluated together, ``N`` followers, ``M`` obstacles, vectors
with a trailing axis of 3; SI units. Each method documents its own.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
from typing import Iterator

import numpy as np

from . import clusters, dynamics, geometry, laws, metrics, observation, scenarios, step
from .laws import ObstacleField

__all__ = ["Backend", "NumpyBackend", "NumbaBackend", "BACKENDS", "DEFAULT", "available_backends", "get_backend",
           "set_backend", "use_backend", "resolve"]

#: the backend names, in order of preference
BACKENDS = ("numba", "numpy")


class Backend:
    """The interface both backends implement. Arguments and results are numpy arrays of the
    shapes below (float64 unless said otherwise); results are new arrays unless said otherwise."""

    #: ``"numpy"`` or ``"numba"``
    name: str = ""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    # a backend is the process's shared instance of its name (:func:`resolve`; its memos are caches):
    # a copy or an unpickled core gets that process's instance, never a copy of the kernels' modules
    def __reduce__(self):
        return resolve, (self.name,)

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    # ------------------------------------------------------------------ laws (vapf_env.laws)
    def clip_norm(self, x, limit: float):
        """Vectors ``(..., 3)`` whose norm exceeds ``limit`` scaled back onto the ball."""
        raise NotImplementedError

    def normalised(self, x, limit: float):
        """``clip_norm(x, limit) / limit``: accelerations ``(..., 3)`` [m/s²] as actions of norm <= 1;
        ``ValueError`` unless ``limit`` is a finite number > 0."""
        raise NotImplementedError

    def follower_force(self, p, v, p_l, v_l, gains, *, with_lean: bool = False):
        """F_des ``(B, N, 3)`` [m/s²] of followers at ``p``, ``v`` ``(B, N, 3)`` around the leader
        ``p_l``, ``v_l`` ``(B, 3)``; with ``with_lean`` (F_des, F_na + F_rn)."""
        raise NotImplementedError

    def obstacle_field(self, center, radius, height, active, *, r_drone: float, floor: bool,
                       envelope: str = "ellipsoid", inflate: float = 0.0) -> ObstacleField:
        """The envelopes of cylinders ``center`` ``(B, M, 3)``, ``radius``, ``height``, ``active``
        ``(B, M)`` [m], semi-axes + ``inflate`` [m]."""
        raise NotImplementedError

    def clearance(self, p, field: ObstacleField):
        """(d, δ, n̂) of points ``(B, A, 3)``: d = p − c and the unit normal as three ``(B, A, M)``
        arrays each, δ ``(B, A, M)`` the normalised clearance clipped below at 1e-3."""
        raise NotImplementedError

    def avoidance(self, p, v, f_des, field: ObstacleField, latch, gains, *, floor: bool, r_drone: float,
                  floor_length: float, vortex: bool = True, min_speed: float = 0.05, lean=None,
                  keep_vertical: bool = False, unit_heading: bool = False, mu_only: bool = False, free=None):
        """(μ ``(B, A, 3)`` [m/s²], latch ``(B, A, M)`` int8, inside ``(B, A, M)`` bool): F_des plus the
        obstacle and floor terms (composite with ``vortex``, else conventional; ``keep_vertical``,
        ``unit_heading``: see :func:`vapf_env.laws.avoidance`). ``mu_only``: (μ, None, None), for a
        caller that keeps neither the latch nor the masks (the numba kernel then writes only μ).
        ``free``: as in :meth:`follower_cluster_latch`."""
        raise NotImplementedError

    def leader_control(self, mode: str, p_l, v_l, p_t, v_t, field: ObstacleField, latch, gains, *, floor: bool,
                       r_drone: float, floor_length: float, min_speed: float = 0.05, escape=None, error=None):
        """(μ_l ``(B, 3)`` [m/s²], latch ``(B, M)`` int8, inside ``(B, M)`` bool) of the leader law in
        ``mode`` (one of :data:`vapf_env.laws.LAW_MODES`) for leader and target ``(B, 3)``; ``escape``
        ``(B,)`` bool: the leader's stall-escape trigger; ``error`` ``(B,)`` [m]: the formation error,
        for the composite leader's formation feedback (:func:`vapf_env.laws.leader_control`)."""
        raise NotImplementedError

    def any_inside(self, points, field: ObstacleField, delta0: float):
        """``(B,)`` bool: any of ``points`` ``(B, A, 3)`` inside an active influence region (δ < δ0)."""
        raise NotImplementedError

    def stall_step(self, timer, last, fresh, step, vel, leader_pos, target_pos, *, dt: float, stall_speed: float,
                   goal_radius: float, escape_time: float, pos=None, straggle: float = math.inf):
        """:func:`vapf_env.laws.stall_step`: (the followers' stall timers ``(B, N)`` [s], their
        stall-escape triggers ``(B, N)`` bool; ``pos`` and ``straggle`` [m]: the straggler test)."""
        raise NotImplementedError

    def cluster_leader_field(self, field: ObstacleField, gains, goal):
        """:func:`vapf_env.clusters.leader_field`: (the envelopes the composite leader going to
        ``goal`` ``(B, 3)`` avoids, their growth ``(B, M)`` [m], the clusters ``(B, M)``)."""
        raise NotImplementedError

    def leader_cluster_latch(self, p_l, p_t, v_t, field: ObstacleField, memory, gains, *, trigger=None, grow=None,
                             labels=None):
        """:func:`vapf_env.clusters.leader_cluster_latch`: (the leader's latch, its cluster memory), ``(B, M)``
        int8 each."""
        raise NotImplementedError

    def leader_aim(self, p_l, p_t, v_t, field: ObstacleField, labels, latch, margin):
        """:func:`vapf_env.clusters.leader_aim`: (the point ``(B, 3)`` the composite leader's attraction
        pulls it to, the latch ``(B, M)`` its avoidance law applies)."""
        raise NotImplementedError

    def follower_cluster_latch(self, p, p_l, p_t, v_t, field: ObstacleField, memory, leader_memory, gains, *,
                               trigger=None, free=None):
        """:func:`vapf_env.clusters.follower_cluster_latch`: (the followers' latch and cluster memory
        ``(B, N, M)`` int8 each, switched ``(B, N)`` bool). ``free``: :meth:`vapf_env.state.State.region_free`
        of ``p`` and ``field`` at ``gains.delta0`` (None: not known), which a backend may use to skip
        the region tests it answers; the result is the same."""
        raise NotImplementedError

    # ------------------------------------------------------------------ dynamics, geometry, targets
    def integrate(self, p, v, mu, *, dt: float, a_max: float, v_max: float, substeps: int = 1):
        """(p [m], v [m/s], μ applied [m/s²]) ``(..., 3)`` after one semi-implicit Euler step of ``dt``
        [s] in ``substeps`` substeps, μ clipped to ``a_max``, the speed to ``v_max``."""
        raise NotImplementedError

    def flight_and_aircraft(self, v, mu, *, mass: float = 1.0, gravity: float = 9.81, drag_coeff: float = 0.05):
        """(α, β [rad], speed [m/s], {alpha, beta, bank [rad], lift, thrust [N]}) of velocities and
        μ ``(..., 3)``, each ``(...)``."""
        raise NotImplementedError

    def collisions(self, p, center, radius, height, active, *, r_drone: float, floor: bool):
        """(hit ``(B,)`` bool, clearance ``(B, N, M)`` [m] (inf at inactive obstacles), pair distances
        ``(B, N(N-1)/2)`` [m]) of sphere drones at ``p`` ``(B, N, 3)``."""
        raise NotImplementedError

    def target_state(self, path, t):
        """Target position [m] and velocity [m/s] ``(B, 3)`` on ``path`` (a TargetPath) at ``t`` ``(B,)``."""
        raise NotImplementedError

    def scaled_actions(self, rows: tuple, a_max: float, limit: float):
        """μ = a · a_max ``(1, N, 3)`` float64 [m/s²] (a new array) of one lane's actions ``rows``:
        a tuple of N one-dimensional float32/float64 arrays (the caller checks that much), one per
        follower. None where a row's length is not 3 or an entry is not finite or beyond ±``limit``
        (the caller's checked path then names the agent)."""
        if any(x.shape != (3,) for x in rows):
            return None
        x = np.array(rows, dtype=np.float64)  # (float32 -> float64 is exact)
        if not np.all(np.abs(x) <= limit):  # (NaN fails it)
            return None
        return np.multiply(x, a_max)[None]

    def formation_error(self, rel, template, *, state: dict | None = None):
        """E ``(B,)`` [m] of followers ``rel`` ``(B, N, 3)`` relative to the leader against ``template``
        ``(N, 3)``; ``state`` is the N > 6 warm-start memory (updated)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ observations
    def observe_followers(self, state):
        """Follower observations ``(B, N, dim)`` float32 (:func:`vapf_env.observation.follower_layout`)."""
        raise NotImplementedError

    def observe_leader(self, state):
        """Leader observations ``(B, dim)`` float32 (:func:`vapf_env.observation.leader_layout`)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ the core step (vapf_env.step)
    def step_context(self, config, template, horizon_steps: int, num_envs: int, num_followers: int,
                     num_obstacles: int):
        """What :meth:`advance` and :meth:`finish` need for a core of this config and size: its
        constants and work arrays (owned by the core that asks, reused at every step)."""
        raise NotImplementedError

    def escape_timer(self, stall_timer, hold_time, hold_escapes, c: tuple):
        """:func:`vapf_env.step.escape_timer`: the leader's stall-escape timer ``(B,)`` [s] from the
        accumulator's ``stall_timer`` ``(B, N + 1)`` and ``hold_time`` ``(B,)``, counting the hold
        timer's triggers in ``hold_escapes`` ``(B,)`` int64 in place; ``c`` = (hold, grace, dt,
        escape time)."""
        raise NotImplementedError

    def advance(self, ctx, state, leader_field: ObstacleField, follower_accel, leader_accel,
                obstacles_move: bool, stall_timer=None, error=None) -> step.Advanced:
        """:func:`vapf_env.step.advance` of ``state`` with ``follower_accel`` ``(B, N, 3)`` [m/s²] and
        (leader agents only) ``leader_accel`` ``(B, 3)``; ``stall_timer`` ``(B,)`` [s] the leader's
        stall timer for its stall escape (None: none); ``error`` ``(B,)`` [m] the formation error of
        ``state`` for the composite leader's formation feedback (None: none)."""
        raise NotImplementedError

    def finish(self, ctx, prev, new, moved: step.Advanced, metrics_acc: metrics.MetricsAccumulator, goal_pos,
               goal_time, fe_state: dict | None = None) -> step.StepResult:
        """:func:`vapf_env.step.finish`: measure ``new``, update ``metrics_acc`` in place, score the step."""
        raise NotImplementedError

    def fused_step(self, ctx):
        """The callable that runs one step fused, for the step context ``ctx``, or None where this
        backend never fuses (the core asks once and keeps it). Called as ``fused(prev, leader_field,
        follower_accel, leader_accel, obstacles_move, escape, metrics_acc, goal_pos, goal_time,
        error)``, it does :meth:`escape_timer` ``(*escape)`` (where ``escape`` is not None) as
        :meth:`advance`'s stall timer, :meth:`advance`, :meth:`finish` of the state it reaches and
        :meth:`observe_followers` of that state: (the new State, made by
        :meth:`vapf_env.state.State.stepped` and sharing ``prev``'s envelope memo where
        ``obstacles_move`` is false (the caller records the new envelopes where it is true); the
        StepResult; the observations ``(B, N, dim)`` float32); or None where it does not fuse this
        step (nothing is computed: the caller then runs the four). Only where no obstacle moves
        vertically (the new state's envelopes are ``prev``'s with the new centres). ``error``: as in
        :meth:`advance`."""
        return None


class NumpyBackend(Backend):
    """The numpy references, called as they are."""

    name = "numpy"
    clip_norm = staticmethod(laws.clip_norm)
    normalised = staticmethod(laws.normalised)
    follower_force = staticmethod(laws.follower_force)
    obstacle_field = staticmethod(laws.obstacle_field)
    clearance = staticmethod(laws.clearance)

    @staticmethod
    def avoidance(*args, mu_only=False, free=None, **kwargs):
        mu, latch, inside = laws.avoidance(*args, **kwargs)
        return (mu, None, None) if mu_only else (mu, latch, inside)

    leader_control = staticmethod(laws.leader_control)
    any_inside = staticmethod(laws.any_inside)
    leader_cluster_latch = staticmethod(clusters.leader_cluster_latch)
    leader_aim = staticmethod(clusters.leader_aim)
    stall_step = staticmethod(laws.stall_step)
    cluster_leader_field = staticmethod(clusters.leader_field)

    @staticmethod
    def follower_cluster_latch(*args, free=None, **kwargs):
        return clusters.follower_cluster_latch(*args, **kwargs)

    integrate = staticmethod(dynamics.integrate)
    flight_and_aircraft = staticmethod(dynamics.flight_and_aircraft)
    collisions = staticmethod(geometry.collisions)
    target_state = staticmethod(scenarios.target_state)
    formation_error = staticmethod(metrics.formation_error)
    observe_followers = staticmethod(observation.observe_followers_numpy)
    observe_leader = staticmethod(observation.observe_leader_numpy)
    escape_timer = staticmethod(step.escape_timer)

    def step_context(self, config, template, horizon_steps, num_envs, num_followers, num_obstacles):
        return (config, template, int(horizon_steps))

    def advance(self, ctx, state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer=None,
                error=None):
        return step.advance(ctx[0], state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer,
                            error)

    def finish(self, ctx, prev, new, moved, metrics_acc, goal_pos, goal_time, fe_state=None):
        config, template, horizon_steps = ctx
        return step.finish(config, template, horizon_steps, prev, new, moved, metrics_acc, goal_pos, goal_time,
                           fe_state=fe_state)


def _points(p) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must have shape (B, A, 3), got {p.shape}")
    return p


def _free(free, b: int, a: int) -> np.ndarray:
    """A kernel's ``free`` argument: State.region_free ``(B, A)`` bool, or ``(B, 0)`` where None."""
    if free is None:
        return np.zeros((b, 0), dtype=bool)
    free = np.asarray(free)
    if free.shape != (b, a) or free.dtype != np.bool_:
        raise ValueError(f"free must be a bool array of shape ({b}, {a}), got {free.dtype} {free.shape}")
    return free


def _rows(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {x.shape}")
    return x


class NumbaBackend(Backend):
    """The numba kernels of :mod:`vapf_env._numba` (imported when the backend is built, so
    ImportError without numba). Each method checks its arguments' shapes, broadcasts those that
    broadcast to them, and calls the kernel on its lanes (on threads where
    :func:`vapf_env._numba.set_num_threads` asks for them and the batch is large)."""

    name = "numba"

    def __init__(self):
        from . import _numba
        from ._numba import arrays, flight, formation_fit, geometry, integration, observation, step, targets, timers
        from ._numba import clusters as nclusters
        from ._numba import laws as nlaws

        self._nb, self._arrays, self._flight, self._fit = _numba, arrays, flight, formation_fit
        self._clusters = nclusters
        # (key, field arrays, labels) of the last two cluster labels (they are asked for the
        # followers' envelopes and the leader's grown ones in turn)
        self._labels_memo = None
        self._labels_memo2 = None
        self._geometry, self._integration, self._laws = geometry, integration, nlaws
        self._obs, self._step, self._targets, self._timers = observation, step, targets, timers
        self._observe_memo = (None, None)  # (config, its Observe scalars) of the last observation
        self._escape_memo = (None, None)  # (the scalars given to escape_timer, as the kernel takes them)

    def kernel_field(self, field: ObstacleField, b: int) -> tuple:
        """``field`` as the plain ObstacleField tuple of ``(b, M, 3)`` / ``(b, M)`` arrays the kernels take."""
        exact = self._nb.exact
        m = np.shape(field.center)[1]
        return (exact(field.center, (b, m, 3)), exact(field.a, (b, m)), exact(field.b, (b, m)),
                exact(field.active, (b, m), bool), exact(field.under_allowed, (b, m), bool))

    def clip_norm(self, x, limit):
        x = np.asarray(x, dtype=np.float64)
        if x.ndim < 1 or x.shape[-1] != 3:
            return laws.clip_norm(x, limit)  # a shape the kernel has no rows for: the same numbers
        out = np.empty(x.shape)
        self._laws.clip_norm(x.reshape(-1, 3), float(limit), out.reshape(-1, 3))
        return out

    def normalised(self, x, limit):
        laws.check_limit(limit)
        rows = _rows(x, "normalised: x")
        out = np.empty(rows.shape)
        self._nb.launch(self._laws.clip_norm_over, rows.size // 3, rows.reshape(-1, 3), float(limit),
                        out.reshape(-1, 3))
        return out

    def follower_force(self, p, v, p_l, v_l, gains, *, with_lean=False):
        p = _points(p)
        b = p.shape[0]
        exact = self._nb.exact
        out, lean = np.empty(p.shape), np.empty(p.shape)
        self._nb.launch(self._laws.follower_force, b, p, exact(v, p.shape), exact(p_l, (b, 3)), exact(v_l, (b, 3)),
                        float(gains.k_s), float(gains.r_a**2), float(gains.attraction_max), float(gains.k_r),
                        float(gains.k_v), out, lean)
        return (out, lean) if with_lean else out

    def obstacle_field(self, center, radius, height, active, *, r_drone, floor, envelope="ellipsoid", inflate=0.0):
        if envelope not in ("ellipsoid", "sphere"):
            raise ValueError(f"envelope must be 'ellipsoid' or 'sphere', got {envelope!r}")
        radius = np.asarray(radius, dtype=np.float64)
        if radius.ndim != 2:
            raise ValueError(f"radius must have shape (B, M), got {radius.shape}")
        shape = radius.shape
        center, height = self._nb.exact(center, shape + (3,)), self._nb.exact(height, shape)
        a, b, under = np.empty(shape), np.empty(shape), np.empty(shape, dtype=bool)
        self._laws.obstacle_field(center, radius, height, float(r_drone), bool(floor), envelope == "sphere",
                                  float(inflate), a, b, under)
        return ObstacleField(center, a, b, np.asarray(active, dtype=bool), under)

    def clearance(self, p, field):
        p = _points(p)
        center, a, b, _, _ = self.kernel_field(field, p.shape[0])
        out = [np.empty((p.shape[0], p.shape[1], center.shape[1])) for _ in range(7)]
        self._laws.clearance(p, center, a, b, *out)
        return (out[0], out[1], out[2]), out[3], (out[4], out[5], out[6])

    def avoidance(self, p, v, f_des, field, latch, gains, *, floor, r_drone, floor_length, vortex=True,
                  min_speed=0.05, lean=None, keep_vertical=False, unit_heading=False, mu_only=False, free=None):
        if lean is not None and np.shape(lean) != np.shape(f_des):
            raise ValueError(f"avoidance: lean must have F_des's shape {np.shape(f_des)}, got {np.shape(lean)}")
        p = _points(p)
        b, a = p.shape[:2]
        exact = self._nb.exact
        f = self.kernel_field(field, b)
        m = f[0].shape[1]
        f_des = exact(f_des, p.shape)
        mu = np.empty((b, a, 3))
        if mu_only:  # (the kernel writes neither into arrays of M = 0)
            inside, new_latch = np.empty((b, a, 0), dtype=bool), np.empty((b, a, 0), dtype=np.int8)
        else:
            inside = np.empty((b, a, m), dtype=bool)
            new_latch = np.empty((b, a, m), dtype=np.int8) if vortex else latch  # (not written without the vortex)
        c = self._arrays.avoid(gains, vortex=vortex, floor=floor, r_drone=r_drone, floor_length=floor_length,
                               min_speed=min_speed, keep_vertical=keep_vertical, unit_heading=unit_heading)
        self._nb.launch(self._laws.avoidance, b, p, exact(v, p.shape), f_des,
                        f_des if lean is None else exact(lean, p.shape), f, exact(latch, (b, a, m), np.int8),
                        _free(free, b, a), c, mu, new_latch if vortex or mu_only else inside.view(np.int8), inside)
        if mu_only:
            return mu, None, None
        return mu, new_latch, inside

    def leader_control(self, mode, p_l, v_l, p_t, v_t, field, latch, gains, *, floor, r_drone, floor_length,
                       min_speed=0.05, escape=None, error=None):
        if mode not in laws.LAW_MODES:
            raise ValueError(f"leader_control: mode must be one of {laws.LAW_MODES}, got {mode!r}")
        p_l = self._nb.kernel_array(p_l)  # (its [:, None] view goes to the kernels: one layout, one compilation)
        if p_l.ndim != 2 or p_l.shape[1] != 3:
            raise ValueError(f"leader_control: p_l must have shape (B, 3), got {p_l.shape}")
        b = p_l.shape[0]
        exact, arrays = self._nb.exact, self._arrays
        f = self.kernel_field(field, b)
        m = f[0].shape[1]
        latch = exact(latch, (b, m), np.int8)
        keep_vertical, escapes, unit_heading = laws.law_options(mode)
        memory = None
        if mode == "composite":  # its envelopes and its cluster memory (vapf_env.clusters)
            field, grow, labels = self.cluster_leader_field(field, gains, clusters.leader_goal(exact(p_t, (b, 3)),
                                                                                            exact(v_t, (b, 3))))
            f = self.kernel_field(field, b)
            latch, memory = self.leader_cluster_latch(p_l, p_t, v_t, field, latch, gains,
                                                      trigger=escape if escapes else None, grow=grow, labels=labels)
            p_t, latch = self.leader_aim(p_l, p_t, v_t, field, labels, latch,
                                         0.5 * (clusters.CLUSTER_WIDTH * gains.r_a) - grow)
        vortex = mode != "conventional"
        work = arrays.LeaderArrays(np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, 3)),
                                   np.empty((b, 1, m), dtype=bool))
        new_latch = np.empty((b, m), dtype=np.int8) if vortex else latch  # (not written without the vortex)
        gl = self._arrays.leader_gains(gains, mode, error, b)  # a LeaderGains
        c = arrays.avoid(gains, vortex=vortex, floor=floor, r_drone=r_drone, floor_length=floor_length,
                         min_speed=min_speed, keep_vertical=keep_vertical, unit_heading=unit_heading)
        self._nb.launch(self._laws.leader_control, b, p_l[:, None], exact(v_l, (b, 3))[:, None], exact(p_t, (b, 3)),
                        exact(v_t, (b, 3)), f, latch[:, None], np.zeros((b, 0), dtype=bool), gl, c, tuple(work),
                        new_latch[:, None])
        return work.mu[:, 0], new_latch if memory is None else memory, work.inside[:, 0]

    def any_inside(self, points, field, delta0):
        p = _points(points)
        out = np.empty(p.shape[0], dtype=bool)
        self._geometry.inside_any(p[:, :-1], p[:, -1], self.kernel_field(field, p.shape[0]), float(delta0), out,
                                  np.empty((p.shape[0], 0), dtype=bool), self._geometry.no_carry(p.shape[0]),
                                  (0, p.shape[0]))
        return out

    def _labels(self, f: tuple, delta0: float, width: float) -> np.ndarray:
        """The cluster labels ``(B, M)`` of the envelopes ``f`` (a plain ObstacleField tuple), from the
        last call's where the same arrays come again (a State's arrays are never written in place, and
        a core carries static obstacles' arrays from step to step, so their clusters are computed once
        an episode; moving ones are re-clustered at every step)."""
        return self._labels_entry(f, delta0, width)[2]

    def _labels_entry(self, f: tuple, delta0: float, width: float) -> list:
        """The memo entry [key, arrays, labels, {inflate: spacing}] of :meth:`_labels`."""
        key = (float(delta0), float(width))
        for hit in (self._labels_memo, self._labels_memo2):
            if hit is not None and hit[0] == key and all(x is y for x, y in zip(hit[1], f[:4])):
                return hit
        base, lanes = self._labels_base(key, f)
        if base is None:
            out = np.empty(f[1].shape, dtype=np.int64)
            self._nb.launch(self._clusters.cluster_labels, out.shape[0], f, float(delta0), float(width), out)
            entry = [key, f[:4], out, {}]
        else:  # a partial reset: only the lanes whose envelopes changed are clustered again
            sub = tuple(x[lanes] for x in f)
            out, spacings = base[2].copy(), {}
            part = np.empty(sub[1].shape, dtype=np.int64)
            self._nb.launch(self._clusters.cluster_labels, len(lanes), sub, float(delta0), float(width), part)
            out[lanes] = part
            for inflate, old in base[3].items():  # and their spacing (clusters.cluster_spacing)
                spacing, part_s = old.copy(), np.empty(sub[1].shape)
                self._nb.launch(self._clusters.cluster_spacing, len(lanes), sub, part, inflate, part_s)
                spacing[lanes] = part_s
                spacings[inflate] = spacing
            entry = [key, f[:4], out, spacings]
        self._labels_memo2, self._labels_memo = self._labels_memo, entry
        return entry

    def _labels_base(self, key: tuple, f: tuple):
        """(a memo entry of :meth:`_labels_entry`, the lanes ``(k,)`` where the envelopes ``f`` differ
        from its bit for bit) where that is at most a quarter of at least 1024 lanes (an autoreset of
        some lanes: clusters and spacing are lane by lane, so the others' are that entry's), else
        (None, None). One lane reset in a `forest` core, best of 50 (2026-12-18): 0.09–0.14 ms this
        way against 0.10–0.20 ms clustering all 1024 lanes, 0.16–0.41 against 0.38–0.85 ms at 4096,
        but 0.12–0.14 against 0.03–0.07 ms at 64–256 lanes (the comparison's numpy calls). Where the
        obstacles move (every lane's centres differ) the comparison stops at the centres: ~0.09 ms a
        step at 4096 lanes for nothing."""
        b = f[1].shape[0]
        if b < 1024:
            return None, None
        for hit in (self._labels_memo, self._labels_memo2):
            if hit is None or hit[0] != key or any(x.shape != y.shape or x.dtype != y.dtype
                                                   for x, y in zip(hit[1], f[:4])):
                continue
            changed = np.zeros(b, dtype=bool)
            for x, y in zip(hit[1], f[:4]):
                if x is y:
                    continue
                x = np.ascontiguousarray(x).reshape(b, -1)
                y = np.ascontiguousarray(y).reshape(b, -1)
                if x.dtype.kind == "f":  # bits: NaN and the sign of zero count as changes
                    bits = np.uint64 if x.itemsize == 8 else np.uint32
                    x, y = x.view(bits), y.view(bits)
                diff = x != y
                count = np.count_nonzero(diff)
                if 4 * -(-count // max(x.shape[1], 1)) > b:  # certainly more than a quarter of the lanes
                    break  # (moving obstacles: every lane, seen in the centres)
                if count:
                    changed[np.flatnonzero(diff) // x.shape[1]] = True
            else:
                lanes = np.flatnonzero(changed)
                if 4 * len(lanes) <= b:
                    return hit, lanes
        return None, None

    def stall_step(self, timer, last, fresh, step, vel, leader_pos, target_pos, *, dt, stall_speed, goal_radius,
                   escape_time, pos=None, straggle=math.inf):
        exact = self._nb.exact
        v = _points(vel)
        b, n = v.shape[:2]
        pos = laws.straggler_args(pos, straggle, (b, n, 3))
        p = np.empty((b, 0, 3)) if pos is None else exact(pos, (b, n, 3))
        timer_out, trigger = np.empty((b, n)), np.empty((b, n), dtype=bool)
        self._nb.launch(self._laws.stall_step, b, exact(timer, (b, n)), exact(last, (b,), np.int64),
                        exact(fresh, (b,), bool), exact(step, (b,), np.int64), v, p, exact(leader_pos, (b, 3)),
                        exact(target_pos, (b, 3)),
                        (float(dt), float(stall_speed), float(goal_radius), float(escape_time), float(straggle)),
                        timer_out, trigger)
        return timer_out, trigger

    def cluster_spacing(self, f: tuple, gains) -> tuple[np.ndarray, np.ndarray]:
        """(the clusters ``(B, M)``, :func:`vapf_env._numba.clusters.cluster_spacing` ``(B, M)`` [m]) of
        the plain ObstacleField tuple ``f``, memoised with the clusters (:meth:`_labels`)."""
        entry = self._labels_entry(f, gains.delta0, clusters.CLUSTER_WIDTH * gains.r_a)
        labels, inflate = entry[2], float(clusters.CLUSTER_INFLATE * gains.r_a)
        spacing = entry[3].get(inflate)
        if spacing is None:  # the goal-free part of the growth
            spacing = entry[3][inflate] = np.empty(f[1].shape)
            self._nb.launch(self._clusters.cluster_spacing, labels.shape[0], f, labels, inflate, spacing)
        return labels, spacing

    def cluster_leader_field(self, field, gains, goal):
        b = np.shape(field.a)[0]
        f = self.kernel_field(field, b)
        labels, spacing = self.cluster_spacing(f, gains)
        a, grow = np.empty(f[1].shape), np.empty(f[1].shape)
        self._nb.launch(self._clusters.cluster_grow, b, f, spacing, self._nb.exact(goal, (b, 3)),
                        float(gains.delta0), a, grow)
        return ObstacleField(f[0], a, f[2], f[3], f[4]), grow, labels

    def _cluster_latch(self, p, goal, origin, field, memory, shared, trigger, gains, margin, labels=None,
                       switch=-1.0, free=None):
        """The cluster kernel on agents ``p`` going to ``goal`` ``(B, 3)`` shifted by their offsets from
        ``origin`` ``(B, 3)`` (None: not shifted); ``margin`` a number or ``(B, M)`` [m]; ``labels`` the
        clusters (None: ``field``'s); ``switch`` [m] the leader's clusters.switch_side margin (negative:
        none, the followers'); ``free`` ``(B, A)`` bool: State.region_free of ``p`` and ``field`` (None:
        not known)."""
        p = _points(p)
        b, a = p.shape[:2]
        exact = self._nb.exact
        f = self.kernel_field(field, b)
        m = f[0].shape[1]
        out, latch = np.empty((b, a, m), dtype=np.int8), np.empty((b, a, m), dtype=np.int8)
        switched = np.zeros((b, a), dtype=bool)
        trig = np.zeros((b, 0), dtype=bool) if trigger is None else exact(trigger, (b, a), bool)
        width = clusters.CLUSTER_WIDTH * gains.r_a
        if labels is None:
            labels = self._labels(f, gains.delta0, width)
        origin = np.empty((b, 0)) if origin is None else exact(origin, (b, 3))
        self._nb.launch(self._clusters.cluster_latch, b, p, exact(goal, (b, 3)), origin, f, labels,
                        exact(memory, (b, a, m), np.int8), shared, trig,
                        _free(free, b, a), (float(gains.delta0), float(width), float(switch)),
                        exact(margin, (b, m)), out, latch, switched)
        return latch, out, switched

    def leader_cluster_latch(self, p_l, p_t, v_t, field, memory, gains, *, trigger=None, grow=None, labels=None):
        p_l = self._nb.kernel_array(p_l)  # (its [:, None] view goes to the kernels: one layout, one compilation)
        b = p_l.shape[0]
        goal = clusters.leader_goal(self._nb.exact(p_t, (b, 3)), self._nb.exact(v_t, (b, 3)))
        memory = np.asarray(memory, dtype=np.int8)
        half = 0.5 * (clusters.CLUSTER_WIDTH * gains.r_a)
        latch, out, _ = self._cluster_latch(p_l[:, None], goal, None, field, memory[:, None],
                                            np.zeros((b, 0), np.int8),
                                            None if trigger is None else np.asarray(trigger, dtype=bool)[:, None],
                                            gains, half if grow is None else half - grow,
                                            None if labels is None else self._nb.exact(labels, (b, np.shape(field.a)[1]),
                                                                                        np.int64),
                                            switch=clusters.SWITCH_MARGIN * gains.r_a)
        return latch[:, 0], out[:, 0]

    def leader_aim(self, p_l, p_t, v_t, field, labels, latch, margin):
        p_l = self._nb.kernel_array(p_l)  # (its [:, None] view goes to the kernels: one layout, one compilation)
        b = p_l.shape[0]
        exact = self._nb.exact
        f = self.kernel_field(field, b)
        m = f[0].shape[1]
        p_t = exact(p_t, (b, 3))
        goal = clusters.leader_goal(p_t, exact(v_t, (b, 3)))
        aim = np.empty((b, 3))
        latch = np.array(latch, dtype=np.int8).reshape(b, m)  # a copy: the kernel writes its passes
        self._nb.launch(self._clusters.leader_aim, b, exact(p_l, (b, 3))[:, None], p_t, goal, f,
                        exact(labels, (b, m), np.int64), latch[:, None], exact(margin, (b, m)), aim)
        return aim, latch

    def follower_cluster_latch(self, p, p_l, p_t, v_t, field, memory, leader_memory, gains, *, trigger=None,
                               free=None):
        p = _points(p)
        b = p.shape[0]
        exact = self._nb.exact
        goal = clusters.leader_goal(exact(p_t, (b, 3)), exact(v_t, (b, 3)))  # shifted: clusters.follower_goal
        m = np.shape(field.center)[1]
        return self._cluster_latch(p, goal, p_l, field, memory, exact(leader_memory, (b, m), np.int8), trigger, gains, 0.0,
                                   free=free)

    def integrate(self, p, v, mu, *, dt, a_max, v_max, substeps=1):
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise ValueError(f"integrate: substeps must be a positive int, got {substeps!r}")
        p = _rows(p, "integrate: p")
        v, mu = self._nb.exact(v, p.shape), self._nb.exact(mu, p.shape)
        out = (np.empty(p.shape), np.empty(p.shape), np.empty(p.shape))
        rows = p.size // 3
        self._integration.integrate(p.reshape(-1, 3), v.reshape(-1, 3), mu.reshape(-1, 3),
                                    (float(dt), float(a_max), float(v_max), int(substeps)),
                                    tuple(x.reshape(-1, 3) for x in out), (0, rows))
        return out

    def flight_and_aircraft(self, v, mu, *, mass=1.0, gravity=9.81, drag_coeff=0.05):
        v = _rows(v, "flight_and_aircraft: v")
        mu = self._nb.exact(mu, v.shape)
        out = [np.empty(v.shape[:-1]) for _ in range(6)]
        self._flight.flight3(v.reshape(1, -1, 3), mu.reshape(1, -1, 3),
                             (float(mass), float(gravity), float(drag_coeff)), tuple(o.reshape(1, -1) for o in out),
                             (0, 1))
        alpha, beta, speed, bank, lift, thrust = out
        return alpha, beta, speed, {"alpha": alpha, "beta": beta, "bank": bank, "lift": lift, "thrust": thrust}

    def collisions(self, p, center, radius, height, active, *, r_drone, floor):
        p = _points(p)
        b, n, _ = p.shape
        m = np.shape(center)[1]
        exact = self._nb.exact
        dist, pairs, hit = np.empty((b, n, m)), np.empty((b, n * (n - 1) // 2)), np.empty(b, dtype=bool)
        self._geometry.collisions(p, exact(center, (b, m, 3)), exact(radius, (b, m)), exact(height, (b, m)),
                                  exact(active, (b, m), bool), float(r_drone), bool(floor), dist, pairs, hit)
        return hit, dist, pairs

    def scaled_actions(self, rows, a_max, limit):
        out = np.empty((1, len(rows), 3))
        return out if self._integration.scaled_actions(rows, float(a_max), float(limit), out) else None

    def target_state(self, path, t):
        t = np.asarray(t, dtype=np.float64)
        b = t.shape[0]
        pos, vel = np.empty((b, 3)), np.empty((b, 3))
        arrays = (np.asarray(path.kind, dtype=np.int64),) + tuple(np.asarray(x, dtype=np.float64) for x in path[1:])
        self._targets.target_state(arrays, t, pos, vel, (0, b))
        return pos, vel

    def formation_error(self, rel, template, *, state=None):
        rel = np.asarray(rel, dtype=np.float64)
        template = np.asarray(template, dtype=np.float64)
        b, n, _ = rel.shape
        t2, planar = metrics.planar_basis(template)
        if planar:
            best = np.empty(b)
            self._fit.planar_best(rel, t2, best)
        elif n <= 6:  # Kabsch over the assignment classes: batched LAPACK in numpy already
            best = metrics.best_fit(rel, template)
        else:
            state = state if state is not None else {}
            best = self._fit.icp_fit(rel, template, state)
            if best is None:  # the kernel declined (non-finite or huge offsets): the reference
                best = metrics.best_fit(rel, template, state=state)
        return metrics.error_from_fit(rel, template, best)

    def _observe_scalars(self, c) -> tuple:
        """The Observe of the config ``c`` (its scalars, converted once per config)."""
        if c is not self._observe_memo[0]:
            self._observe_memo = (c, self._arrays.observe(c))
        return self._observe_memo[1]

    def _observe(self, state):
        """The kernels' arguments (but the output) of an observation of ``state``."""
        return self._arrays.bodies(state), tuple(state.obstacle_field()), self._observe_scalars(state.config)

    @staticmethod
    def _follower_obs(b: int, n: int, k: int) -> np.ndarray:
        """The followers' observations' array ``(b, n, dim)`` float32 for ``k`` observed obstacles (unset)."""
        return np.empty((b, n, 12 + 6 * (n - 1) + 7 * k), dtype=np.float32)

    def observe_followers(self, state):
        b, n = state.pos.shape[:2]
        args = self._observe(state)
        out = self._follower_obs(b, n, args[2][2])
        if b < self._nb.PARALLEL_MIN_LANES:  # launch's one-thread case, without its call
            self._obs.observe_followers(*args, out, (0, b))
        else:
            self._nb.launch(self._obs.observe_followers, b, *args, out)
        return out

    def observe_leader(self, state):
        b, n = state.pos.shape[:2]
        args = self._observe(state)
        out = np.empty((b, 1, 9 + 6 * n + 7 * args[2][2]), dtype=np.float32)
        self._obs.observe_leader(*args, out)
        return out[:, 0]

    # ------------------------------------------------------------------ the core step
    def _escape_args(self, stall_timer, hold_time, hold_escapes, c) -> tuple:
        """The escape_timer kernel's arguments, its output ``(B,)`` (unset) last."""
        stall_timer = np.asarray(stall_timer, dtype=np.float64)
        b = len(stall_timer)
        if stall_timer.ndim != 2:
            raise ValueError(f"escape_timer: stall_timer must have shape (B, N + 1), got {stall_timer.shape}")
        if hold_escapes.shape != (b,) or hold_escapes.dtype != np.int64:  # the kernel writes it
            raise ValueError(f"escape_timer: hold_escapes must be a ({b},) int64 array, got "
                             f"{hold_escapes.dtype} {hold_escapes.shape}")
        if c is not self._escape_memo[0]:  # the scalars as the kernel takes them, converted once per tuple
            hold, grace, dt, esc = c
            self._escape_memo = (c, (bool(hold), float(grace), float(dt), float(esc)))
        return stall_timer, self._nb.exact(hold_time, (b,)), hold_escapes, self._escape_memo[1], np.empty(b)

    def escape_timer(self, stall_timer, hold_time, hold_escapes, c):
        args = self._escape_args(stall_timer, hold_time, hold_escapes, c)
        self._timers.escape_timer(*args)
        return args[-1]

    def step_context(self, config, template, horizon_steps, num_envs, num_followers, num_obstacles):
        return self._step.StepContext(config, template, horizon_steps, num_envs, num_followers, num_obstacles)

    def advance(self, ctx, state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer=None,
                error=None):
        return ctx.advance(state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer, error)

    def fused_step(self, ctx):
        return ctx.step_observe

    def finish(self, ctx, prev, new, moved, metrics_acc, goal_pos, goal_time, fe_state=None):
        error = None if ctx.planar else self.formation_error(new.pos - new.leader_pos[:, None, :], ctx.template,
                                                             state=fe_state)
        return ctx.finish(prev, new, moved, metrics_acc, goal_pos, goal_time, error)


# ----------------------------------------------------------------------------- process-wide choice
def available_backends() -> tuple[str, ...]:
    """The backends this installation can run: numba where it is installed, and numpy."""
    return tuple(n for n in BACKENDS if n != "numba" or importlib.util.find_spec("numba") is not None)


_INSTANCES: dict[str, Backend] = {}


def _make(name: str) -> Backend:
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {BACKENDS}")
    hit = _INSTANCES.get(name)
    if hit is None:
        if name == "numba" and "numba" not in available_backends():
            raise ImportError("backend 'numba' needs the numba package (pip install numba), or choose 'numpy'")
        hit = _INSTANCES[name] = NumpyBackend() if name == "numpy" else NumbaBackend()
    return hit


def _from_environment() -> str:
    """The backend ``VAPF_BACKEND`` / ``VAPF_NO_NUMBA`` name, else the first available one."""
    raw = os.environ.get("VAPF_BACKEND", "").strip().lower()
    no_numba = os.environ.get("VAPF_NO_NUMBA", "").strip().lower() in ("1", "true", "yes")
    if raw and raw not in BACKENDS:
        raise ValueError(f"VAPF_BACKEND must be one of {BACKENDS}, got {raw!r}")
    if raw == "numba" and no_numba:
        raise ValueError("VAPF_BACKEND=numba contradicts VAPF_NO_NUMBA=1; unset one of them")
    if raw:
        return raw
    return "numpy" if no_numba else available_backends()[0]


#: the process-wide backend's name, chosen at import (its instance is built on first use)
DEFAULT = _from_environment()
_current: dict[str, Backend | None] = {"backend": None}


def kernels_compile_first() -> bool:
    """Whether this process will compile the numba kernels before its first steps: the
    process-wide backend is numba and numba's cache holds no kernels of the installed sources (the
    first run after an install or an update: about a minute on 2 cores; later runs load them)."""
    if get_backend().name != "numba":
        return False
    from . import _numba

    return _numba.CACHE_WARM is False


def get_backend() -> Backend:
    """The process-wide backend (:data:`DEFAULT` unless :func:`set_backend` changed it)."""
    b = _current["backend"]
    if b is None:
        b = _current["backend"] = _make(DEFAULT)
    return b


def resolve(backend: "str | Backend | None") -> Backend:
    """``backend`` as a :class:`Backend`: an instance as it is, a name's shared instance, None the
    process-wide one."""
    if backend is None:
        return get_backend()
    if isinstance(backend, Backend):
        return backend
    if isinstance(backend, str):
        return _make(backend)
    raise TypeError(f"backend must be a name in {BACKENDS}, a Backend or None, got {type(backend).__name__}")


def set_backend(backend: "str | Backend") -> Backend:
    """Make ``backend`` (a name or an instance) the process-wide backend; returns it. Cores built
    before keep the backend they were built with."""
    b = resolve(backend)
    _current["backend"] = b
    return b


@contextlib.contextmanager
def use_backend(backend: "str | Backend") -> Iterator[Backend]:
    """``with use_backend("numpy"):`` runs the block with that process-wide backend, then restores
    the one before."""
    saved = _current["backend"]
    try:
        yield set_backend(backend)
    finally:
        _current["backend"] = saved
