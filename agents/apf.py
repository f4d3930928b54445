"""The APF family of scripted experts (docs/design.md), composed from :mod:`vapf_env.laws`.

Three experts share one interface:

=========================  ===================  ===============================================
class                      ``leader_mode``      follower law
=========================  ===================  ===============================================
:class:`CompositeVAPF`     ``composite``        F_des + Σ_j (F_rep,j + F_rot,j), side shared per cluster
:class:`CompositePaperVAPF` ``composite-paper`` the same with the paper's per-cylinder latch
:class:`ConventionalAPF`   ``conventional``     F_des + Σ_j F_rep,j (Khatib barrier)
:class:`LeaderFollower`    ``rigid``            k_p (p_l + s_n − p) + k_pv (v_l − v), fixed slots
=========================  ===================  ===============================================

Interface (all batched over ``B`` lanes and ``N`` followers):

- ``expert(state) -> (B, N, 3)`` float64 follower actions in the env's normalised units:
  μ norm-clipped to ``a_max`` and divided by it (so every row has norm ≤ 1).
- ``expert.act(state) -> (followers (B, N, 3), leader (B, 3))``, the leader computed with the
  same laws (for envs built with ``leader="agent"``).
- ``expert.actions(env) -> {agent: float32 (3,)}`` for a :class:`vapf_env.FormationParallelEnv`.
- ``expert.reset()`` forgets all per-lane memory (latches, slots).

Per-lane memory (the composite latch, the leader-follower slots) is keyed on
``state.episode_id``: a lane whose id changed since the last call (a lane the env reset, also
mid-batch) starts fresh, and the memory is re-allocated when B, N or M change. Calling an
expert twice on the same state gives the same result (the latch update is idempotent).

Gains have one source of truth, the env: an expert built without gains (``CompositeVAPF()``)
acts with ``state.config.gains`` of the state it is called on, so an env override
(``parallel_env("paper", k_o=20.0)``) reaches the virtual leader (in the core) and every follower
alike. Explicit gains (``CompositeVAPF(Gains(...))``) must equal the env's: a difference raises
``ValueError`` naming the fields (:func:`vapf_env.config.check_gains`). Env-side settings (a_max,
floor, r_drone, ℓ_f, stall speed, envelope shape) are read from ``state.config`` too.
"""

from __future__ import annotations

import itertools

import numpy as np

from vapf_env import laws
from vapf_env.backend import get_backend
from vapf_env.config import Gains, check_gains
from vapf_env.core import State, feedback_error
from vapf_env.metrics import formation_template
from vapf_env.step import escape_time

__all__ = ["APFExpert", "CompositeVAPF", "CompositePaperVAPF", "ConventionalAPF", "LeaderFollower", "regular_slots", "assign_slots"]


class APFExpert:
    """Base class of the APF experts. Subclasses set :attr:`leader_mode` and implement
    :meth:`follower_accel` (μ in m/s², before the a_max clip)."""

    #: the env ``leader`` mode this expert belongs with
    leader_mode: str = "composite"
    #: human-readable name used by ``vapf-eval``
    name: str = "apf"

    def __init__(self, gains: Gains | None = None):
        if gains is not None and not isinstance(gains, Gains):
            raise TypeError(f"{type(self).__name__}: gains must be a vapf_env.config.Gains or None, got "
                            f"{type(gains).__name__}")
        #: explicit gains, or None: act with the env's (``state.config.gains``)
        self.gains = gains
        self._leader_latch: np.ndarray | None = None
        self._leader_episode: np.ndarray | None = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}()" if self.gains is None else f"{type(self).__name__}(gains={self.gains!r})"

    def gains_for(self, state: State) -> Gains:
        """The gains this expert acts with on ``state``: the env's ``state.config.gains``
        (``ValueError`` naming the fields where explicit gains differ from them)."""
        return check_gains(self.gains, state.config.gains, type(self).__name__)

    # ------------------------------------------------------------------ memory
    def reset(self) -> None:
        """Forget all per-lane memory."""
        self._leader_latch = None
        self._leader_episode = None

    @staticmethod
    def _fresh_lanes(memory: np.ndarray | None, shape: tuple, episode: np.ndarray | None,
                     state: State) -> np.ndarray:
        """Lanes ``(B,)`` whose memory must be cleared: all when it is missing or has another
        shape, else those whose ``episode_id`` changed."""
        if memory is None or memory.shape != shape or episode is None or episode.shape != state.episode_id.shape:
            return np.ones(state.num_envs, dtype=bool)
        return episode != state.episode_id

    # ------------------------------------------------------------------ laws
    def follower_accel(self, state: State) -> np.ndarray:
        """Follower μ ``(B, N, 3)`` [m/s²] before the a_max clip."""
        raise NotImplementedError

    def _leader_field(self, state: State) -> laws.ObstacleField:
        return state.obstacle_field()

    def leader_accel(self, state: State) -> np.ndarray:
        """Leader μ ``(B, 3)`` [m/s²] from :func:`vapf_env.laws.leader_control` in
        :attr:`leader_mode`, with this expert's own leader latch."""
        b, m = state.num_envs, state.num_obstacles
        fresh = self._fresh_lanes(self._leader_latch, (b, m), self._leader_episode, state)
        if self._leader_latch is None or self._leader_latch.shape != (b, m):
            self._leader_latch = np.zeros((b, m), dtype=np.int8)
        latch = self._leader_latch  # read only: the kernels and numpy code return a new latch
        if fresh.any():
            latch = np.where(fresh[:, None], np.int8(laws.LATCH_NONE), latch).astype(np.int8)
        c = state.config
        backend = get_backend()
        mu, latch, _ = backend.leader_control(
            self.leader_mode, state.leader_pos, state.leader_vel, state.target_pos, state.target_vel,
            self._leader_field(state), latch, self.gains_for(state), floor=c.floor, r_drone=c.r_drone,
            floor_length=c.floor_length, min_speed=c.stall_speed,
            error=feedback_error(state, self.leader_mode, backend=backend))
        self._leader_latch = latch
        self._leader_episode = state.episode_id.copy()
        return mu

    # ------------------------------------------------------------------ API
    @staticmethod
    def normalise(mu: np.ndarray, a_max: float) -> np.ndarray:
        """μ [m/s²] → action: norm-clip to ``a_max`` and divide by it (norm ≤ 1)."""
        return get_backend().normalised(np.asarray(mu, dtype=np.float64), a_max)  # a new array

    def __call__(self, state: State) -> np.ndarray:
        """Normalised follower actions ``(B, N, 3)`` float64 for ``state``."""
        return self.normalise(self.follower_accel(state), state.config.a_max)

    def act(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Normalised (followers ``(B, N, 3)``, leader ``(B, 3)``) actions."""
        a_max = state.config.a_max
        return self(state), self.normalise(self.leader_accel(state), a_max)

    def actions(self, env) -> dict[str, np.ndarray]:
        """``{agent: float32 (3,)}`` for a :class:`vapf_env.FormationParallelEnv` (B = 1);
        includes ``"leader"`` when the env has a leader agent."""
        state = env.core.state
        names = list(getattr(env, "follower_names", [a for a in env.possible_agents if a != "leader"]))
        has_leader = bool(getattr(env, "has_leader_agent", "leader" in env.possible_agents))
        if has_leader:
            fol, lead = self.act(state)
        else:
            fol, lead = self(state), None
        out = {a: fol[0, i].astype(np.float32) for i, a in enumerate(names)}
        if lead is not None:
            out["leader"] = lead[0].astype(np.float32)
        return out


class CompositeVAPF(APFExpert):
    """The composite vector APF (docs/design.md): μ = F_des + Σ_j (F_rep,j + F_rot,j), with the
    vortex sense chosen once per obstacle cluster and shared by the formation (docs/design.md,
    "Cluster sense"; :mod:`vapf_env.clusters`), its vertical senses kept and a stall escape.

    Its latch ``(B, N, M)`` int8 (codes :data:`vapf_env.laws.LATCH_NONE` ...) is the followers'
    cluster memory: they take the env leader's side for a cluster (``state.leader_latch``, the
    composite leader's cluster memory) unless it is infeasible for them.
    """

    leader_mode = "composite"
    name = "composite"
    vortex = True

    def __init__(self, gains: Gains | None = None):
        super().__init__(gains)
        self._latch: np.ndarray | None = None
        self._episode: np.ndarray | None = None
        self._stall: np.ndarray | None = None  # (B, N) the followers' stall timers [s]
        self._stall_step: np.ndarray | None = None  # (B,) the step they were computed at
        self._escapes: np.ndarray | None = None

    @property
    def escapes(self) -> np.ndarray | None:
        """``(B,)`` int64: how often a follower's latch was switched by the stall escape in each lane's
        current episode (docs/design.md, "Stall escape"); None before the first call."""
        return self._escapes

    @property
    def latch(self) -> np.ndarray | None:
        """The follower latch ``(B, N, M)`` after the last call (None before the first)."""
        return self._latch

    def reset(self) -> None:
        super().reset()
        self._latch = None
        self._episode = None
        self._stall = None
        self._stall_step = None
        self._escapes = None

    def _stall_trigger(self, state: State, fresh: np.ndarray) -> np.ndarray:
        """The followers' stall-escape triggers ``(B, N)`` bool at ``state``: their stall timers, kept
        here by the local-minima metric's definition (slower than the stall speed while the leader is
        further than the goal radius from the target; the start state is no sample) and, beyond it,
        while a follower is further than :data:`vapf_env.laws.STRAGGLER_RADIUS` r_a from the leader
        (a straggler left behind a cluster after the leader has arrived), reach a multiple of
        :func:`vapf_env.step.escape_time`. Idempotent: a timer advances once per env step."""
        c = state.config
        b, n = state.num_envs, state.num_followers
        if self._stall is None or self._stall.shape != (b, n):
            self._stall, self._stall_step = np.zeros((b, n)), np.full(b, -1, dtype=np.int64)
            self._escapes = np.zeros(b, dtype=np.int64)
        if fresh.any():
            self._escapes = np.where(fresh, 0, self._escapes)
        self._stall, trigger = get_backend().stall_step(
            self._stall, self._stall_step, fresh, state.step, state.vel, state.leader_pos, state.target_pos,
            dt=c.dt, stall_speed=c.stall_speed, goal_radius=c.goal_radius, escape_time=escape_time(c),
            pos=state.pos, straggle=laws.STRAGGLER_RADIUS * self.gains_for(state).r_a)
        self._stall_step = state.step.copy()
        return trigger

    def follower_accel(self, state: State) -> np.ndarray:
        c = state.config
        g = self.gains_for(state)
        shape = (state.num_envs, state.num_followers, state.num_obstacles)
        keep_vertical, escapes, unit_heading = laws.law_options(self.leader_mode)
        free = state.region_free(g.delta0)  # (the followers clear of every region, where the step recorded it)
        f_des, lean = get_backend().follower_force(state.pos, state.vel, state.leader_pos, state.leader_vel, g,
                                                   with_lean=True)
        if self.vortex:
            fresh = self._fresh_lanes(self._latch, shape, self._episode, state)
            if self._latch is None or self._latch.shape != shape:
                self._latch = np.zeros(shape, dtype=np.int8)
            latch = self._latch  # read only: laws.avoidance returns a new latch
            if fresh.any():
                latch = np.where(fresh[:, None, None], np.int8(laws.LATCH_NONE), latch).astype(np.int8)
            latch, memory = self._latch_in(state, latch, self._stall_trigger(state, fresh) if escapes else None, g, free)
        else:
            latch, memory = np.zeros(shape, dtype=np.int8), None
        mu, latch, _ = get_backend().avoidance(state.pos, state.vel, f_des, state.obstacle_field(), latch, g,
                                               floor=c.floor, r_drone=c.r_drone, floor_length=c.floor_length,
                                               vortex=self.vortex, min_speed=c.stall_speed,
                                               lean=lean if g.undamped_sense else None, keep_vertical=keep_vertical,
                                               unit_heading=unit_heading,
                                               mu_only=memory is not None or not self.vortex, free=free)
        if self.vortex:
            self._latch = latch if memory is None else memory
            self._episode = state.episode_id.copy()
        return mu

    def _latch_in(self, state: State, latch: np.ndarray, trigger, gains: Gains, free=None):
        """The latch ``(B, N, M)`` the avoidance law applies at ``state`` and the memory to keep, from
        the kept one ``latch`` and the stall-escape ``trigger`` ``(B, N)`` (None: no escapes); ``free``:
        ``state.region_free(gains.delta0)``."""
        latch, memory, switched = get_backend().follower_cluster_latch(
            state.pos, state.leader_pos, state.target_pos, state.target_vel, state.obstacle_field(), latch,
            state.leader_latch, gains, trigger=trigger, free=free)
        if trigger is not None and switched.any():  # (a (B, N) sum along its short axis: ~90 µs at B = 4096)
            self._escapes = self._escapes + switched.sum(axis=1)
        return latch, memory


class CompositePaperVAPF(CompositeVAPF):
    """The composite VAPF as the paper publishes it (docs/design.md, "Composite VAPF"): the
    per-cylinder plane/sense latch chosen on entry by the lean and held until the drone leaves the
    region, for the followers and (env ``leader="composite-paper"``) the virtual leader; no cluster
    sense, no kept vertical senses, no stall escape. It is kept unchanged beside
    :class:`CompositeVAPF` so that tables can show the paper's method as published."""

    leader_mode = "composite-paper"
    name = "composite-paper"

    def _latch_in(self, state, latch, trigger, gains, free=None):
        return latch, None


class ConventionalAPF(CompositeVAPF):
    """Conventional APF baseline (docs/design.md): μ = F_des + Σ_j F_rep,j (+ floor); no vortex, no latch."""

    leader_mode = "conventional"
    name = "conventional"
    vortex = False


# ----------------------------------------------------------------------------- leader-follower
def regular_slots(n: int, r_a: float, theta0: float = 0.0) -> np.ndarray:
    """Regular N-gon ``(N, 3)`` of radius ``r_a`` in the horizontal plane, first vertex at
    angle ``theta0`` [rad]."""
    ang = theta0 + 2.0 * np.pi * np.arange(n) / n
    return np.stack([r_a * np.cos(ang), r_a * np.sin(ang), np.zeros(n)], axis=1)


_ROTATIONS = 360


def _turned(template: np.ndarray, theta: float) -> np.ndarray:
    """``template`` ``(N, 3)`` turned by ``theta`` [rad] about the vertical axis."""
    c, s = np.cos(theta), np.sin(theta)
    x, y = template[:, 0], template[:, 1]
    return np.stack([c * x - s * y, s * x + c * y, template[:, 2]], axis=1)


def assign_slots(rel: np.ndarray, template) -> np.ndarray:
    """Nearest matching of followers to the formation template turned about the vertical axis: the
    turn (a grid of 360 over the template's period: 2π/N for a horizontal template, which is a
    regular N-gon, else 2π) and the follower-to-slot assignment that minimise the summed squared
    distance. ``rel`` ``(B, N, 3)`` positions relative to the leader, ``template`` ``(N, 3)`` [m] (a
    number: the regular N-gon of that radius) → slots ``(B, N, 3)`` where ``slots[b, n]`` is
    follower n's offset."""
    from scipy.optimize import linear_sum_assignment

    b, n, _ = rel.shape
    out = np.empty_like(rel, dtype=np.float64)
    if np.ndim(template) == 0:
        template = regular_slots(n, float(template))
    template = np.asarray(template, dtype=np.float64)
    if template.shape != (n, 3):
        raise ValueError(f"assign_slots: template must have shape ({n}, 3), got {template.shape}")
    period = 2.0 * np.pi / n if np.allclose(template[:, 2], 0.0) else 2.0 * np.pi
    thetas = period * np.arange(_ROTATIONS) / _ROTATIONS
    polys = np.stack([_turned(template, t) for t in thetas])  # (R, N, 3)
    small = n <= 6
    perms = np.array(list(itertools.permutations(range(n)))) if small else None
    for i in range(b):  # reset time only
        cost = ((rel[i][None, :, None, :] - polys[:, None, :, :]) ** 2).sum(axis=-1)  # (R, N, N)
        if small:
            total = cost[:, np.arange(n), perms].sum(axis=-1)  # (R, P)
            r, p = np.unravel_index(np.argmin(total), total.shape)
            out[i] = polys[r, perms[p]]
        else:
            best, best_slots = np.inf, None
            for r in range(len(thetas)):
                row, col = linear_sum_assignment(cost[r])
                tot = cost[r, row, col].sum()
                if tot < best - 1e-12:
                    best, best_slots = tot, polys[r, col]
            out[i] = best_slots
    return out


class LeaderFollower(APFExpert):
    """Leader-follower-only baseline (docs/design.md): followers track fixed slots,
    μ = k_p (p_l + s_n − p) + k_pv (v_l − v), with no repulsion and no individual avoidance.
    The slots (the env's formation template, :func:`vapf_env.metrics.formation_template`: the
    Thomson configuration at the law's equilibrium radius, a horizontal triangle for N = 3 and 3-D
    beyond) are assigned per lane at the episode's first call by nearest matching over turns about
    the vertical; the leader (``leader_mode="rigid"``) avoids
    envelopes inflated by r_a."""

    leader_mode = "rigid"
    name = "leader-follower"

    def __init__(self, gains: Gains | None = None):
        super().__init__(gains)
        self._slots: np.ndarray | None = None
        self._episode: np.ndarray | None = None

    @property
    def slots(self) -> np.ndarray | None:
        """Slot offsets ``(B, N, 3)`` [m] of the current episodes."""
        return self._slots

    def reset(self) -> None:
        super().reset()
        self._slots = None
        self._episode = None

    def _leader_field(self, state: State) -> laws.ObstacleField:
        return state.obstacle_field(self.gains_for(state).r_a)

    def follower_accel(self, state: State) -> np.ndarray:
        g = self.gains_for(state)
        shape = (state.num_envs, state.num_followers, 3)
        fresh = self._fresh_lanes(self._slots, shape, self._episode, state)
        if self._slots is None or self._slots.shape != shape:
            self._slots = np.zeros(shape)
        if fresh.any():
            slots = self._slots.copy()
            rel = state.pos[fresh] - state.leader_pos[fresh][:, None, :]
            slots[fresh] = assign_slots(rel, formation_template(state.num_followers, state.config))
            self._slots = slots
        self._episode = state.episode_id.copy()
        goal = state.leader_pos[:, None, :] + self._slots
        return g.k_p * (goal - state.pos) + g.k_pv * (state.leader_vel[:, None, :] - state.vel)
