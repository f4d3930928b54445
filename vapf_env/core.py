"""The one simulation core: pure functions over a batched :class:`State` and the
:class:`FormationCore` that owns the state, the per-lane RNGs and the metric accumulators.

The PettingZoo env (B = 1), the Gymnasium env and the SB3 VecEnv are thin adapters over
:class:`FormationCore`. No step contains a Python loop over lanes or drones.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import kernels as _k
from . import laws
from .config import EnvConfig
from .dynamics import flight_and_aircraft, integrate
from .geometry import collisions
from .metrics import MetricsAccumulator, _planar_basis, formation_error, thomson_template
from .scenarios import Scenario, ScenarioSource, TargetPath, get_scenario, target_path_arrays, target_state

__all__ = ["State", "StepResult", "FormationCore", "resolve_config", "leader_acceleration", "transition",
           "shaped_reward"]

_PAD_CENTER = np.array([0.0, 0.0, -1.0e3])


@dataclass(frozen=True)
class State:
    """Batched simulation state of B lanes, N followers, M (padded) obstacles.

    Attributes:
        pos, vel: ``(B, N, 3)`` follower position [m] and velocity [m/s].
        leader_pos, leader_vel: ``(B, 3)`` virtual leader.
        target_pos, target_vel: ``(B, 3)`` target, from its trajectory at ``time``.
        obstacle_center, obstacle_vel: ``(B, M, 3)``; obstacle_radius, obstacle_height: ``(B, M)``;
        obstacle_active: ``(B, M)`` bool (padding is inactive).
        time: ``(B,)`` [s]; step: ``(B,)`` int; episode_id: ``(B,)`` int, bumped at every lane reset
        (experts use it to clear their latches).
        leader_latch: ``(B, M)`` int8, the env leader's plane/sense latch.
        target: the target trajectories; config: the resolved :class:`EnvConfig`.
    """

    pos: np.ndarray
    vel: np.ndarray
    leader_pos: np.ndarray
    leader_vel: np.ndarray
    target_pos: np.ndarray
    target_vel: np.ndarray
    obstacle_center: np.ndarray
    obstacle_vel: np.ndarray
    obstacle_radius: np.ndarray
    obstacle_height: np.ndarray
    obstacle_active: np.ndarray
    time: np.ndarray
    step: np.ndarray
    episode_id: np.ndarray
    leader_latch: np.ndarray
    target: TargetPath
    config: EnvConfig

    @property
    def num_envs(self) -> int:
        return self.pos.shape[0]

    @property
    def num_followers(self) -> int:
        return self.pos.shape[1]

    @property
    def num_obstacles(self) -> int:
        return self.obstacle_radius.shape[1]

    def obstacle_field(self, inflate: float = 0.0) -> laws.ObstacleField:
        """Envelopes of the obstacles under the env's envelope shape, semi-axes + ``inflate``.

        Memoised per state and ``inflate`` (a State and its arrays are not modified in place)."""
        cache = self.__dict__.get("_field_cache")
        if cache is None:
            cache = {}
            object.__setattr__(self, "_field_cache", cache)
        key = float(inflate)
        hit = cache.get(key)
        if hit is None:
            hit = cache[key] = self._build_obstacle_field(key)
        return hit

    def _build_obstacle_field(self, inflate: float) -> laws.ObstacleField:
        c = self.config
        k = self.__dict__.get(_CORE_BUILT)
        if k is not None and k.field_kernel and _k.ENABLED:
            # laws.obstacle_field's kernel branch, whose checks a core-built state passes
            shape = self.obstacle_radius.shape
            a, b, under = np.empty(shape), np.empty(shape), np.empty(shape, dtype=bool)
            _k.obstacle_field(self.obstacle_center, self.obstacle_radius, self.obstacle_height, *k.field_args,
                              float(inflate), a, b, under)
            return _new_field((self.obstacle_center, a, b, self.obstacle_active, under))
        return laws.obstacle_field(self.obstacle_center, self.obstacle_radius, self.obstacle_height,
                                   self.obstacle_active, r_drone=c.r_drone, floor=c.floor,
                                   envelope=c.envelope, inflate=inflate)

    def replace(self, **changes: Any) -> "State":
        """``dataclasses.replace`` (same result), without its per-call field introspection."""
        if not changes.keys() <= _STATE_FIELD_SET:
            return dataclasses.replace(self, **changes)  # raises the usual TypeError
        new = object.__new__(State)
        d = new.__dict__
        old = self.__dict__
        for name in _STATE_FIELD_NAMES:
            d[name] = old[name]
        d.update(changes)
        return new


_STATE_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(State))
_STATE_FIELD_SET = frozenset(_STATE_FIELD_NAMES)
#: whether State's fields are the ones _advance_kernel writes as one dict display (else it uses replace)
_FIELD_ORDER_OK = _STATE_FIELD_NAMES == (
    "pos", "vel", "leader_pos", "leader_vel", "target_pos", "target_vel", "obstacle_center", "obstacle_vel",
    "obstacle_radius", "obstacle_height", "obstacle_active", "time", "step", "episode_id", "leader_latch", "target",
    "config")

#: key in a State's ``__dict__`` marking a state the core built itself: every array has the exact
#: shape and dtype the kernels index (float64 ``(B, N, 3)`` / ``(B, 3)`` / ``(B, M, 3)`` / ``(B, M)``,
#: bool active, int8 latch), so the kernel wrappers may skip their generic shape checks. Its value is
#: the :class:`_Consts` of the state's config. It is not a field: ``State.replace`` and
#: ``dataclasses.replace`` drop it (a user-built state takes the checked path).
_CORE_BUILT = "_core_built"


def _mark_core_built(state: State, consts: "_Consts | None" = None) -> State:
    state.__dict__[_CORE_BUILT] = consts if consts is not None else _consts(state.config)
    return state


class _Consts:
    """The scalar kernel arguments of one :class:`EnvConfig`, converted once (the same ``float()``/
    ``bool()`` expressions the per-step code used)."""

    def __init__(self, c: EnvConfig):
        g, w = c.gains, c.reward
        self.config = c
        self.dt, self.a_max, self.v_max = float(c.dt), float(c.a_max), float(c.v_max)
        self.substeps_ok = isinstance(c.substeps, (int, np.integer)) and c.substeps >= 1
        self.substeps = int(c.substeps) if self.substeps_ok else None
        self.field_kernel = c.envelope in ("ellipsoid", "sphere")
        self.floor = bool(c.floor)
        self.field_args = (float(c.r_drone), bool(c.floor), c.envelope == "sphere")
        self.leader_inflate = g.r_a if c.leader == "rigid" else 0.0
        self.leader_kernel = c.leader in ("composite", "conventional", "rigid")
        self.vortex = c.leader != "conventional"
        self.leader_gains = (float(g.k_t), float(g.k_m), float(g.d))
        self.leader_tail = (float(g.delta0), float(g.k_o), float(g.k_n), self.vortex, bool(c.floor), float(c.r_drone),
                            float(c.floor_length), float(c.stall_speed), float(g.delta0**2), bool(g.undamped_sense))
        self.measure = (float(c.r_drone), bool(c.floor), float(g.delta0), float(c.mass), float(c.gravity),
                        float(c.drag_coeff), float(c.goal_radius), float(c.stall_speed))
        self.tail_a = (float(c.hold_time), float(c.formation_tol))
        self.tail_b = (float(c.goal_radius), float(c.v_max * c.dt), float(w.formation), float(w.collision),
                       float(w.progress), float(w.effort), float(w.residual))


_CONSTS: dict[int, _Consts] = {}
_ObstacleField = laws.ObstacleField
_tuple_new = tuple.__new__  # _tuple_new(_ObstacleField, (center, a, b, active, under)): the NamedTuple without its __new__
_new_field = functools.partial(_tuple_new, _ObstacleField)


def _consts(c: EnvConfig) -> _Consts:
    """:class:`_Consts` of ``c``, memoised by identity (an EnvConfig is frozen)."""
    hit = _CONSTS.get(id(c))
    if hit is None or hit.config is not c:
        if len(_CONSTS) > 256:
            _CONSTS.clear()
        hit = _CONSTS[id(c)] = _Consts(c)
    return hit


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


# ----------------------------------------------------------------------------- pure functions
def leader_acceleration(state: State):
    """The env's virtual-leader controller (``config.leader``), before the a_max clip.
    Returns (μ_l ``(B, 3)``, latch ``(B, M)``)."""
    c = state.config
    k = state.__dict__.get(_CORE_BUILT)
    if k is not None and k.leader_kernel and _k.ENABLED:
        return _leader_kernel(state, state.obstacle_field(k.leader_inflate), k)
    inflate = c.gains.r_a if c.leader == "rigid" else 0.0
    mu, latch, _ = laws.leader_control(
        c.leader, state.leader_pos, state.leader_vel, state.target_pos, state.target_vel,
        state.obstacle_field(inflate), state.leader_latch, c.gains, floor=c.floor, r_drone=c.r_drone,
        floor_length=c.floor_length, min_speed=c.stall_speed)
    return mu, latch


def _leader_kernel(state: State, field: laws.ObstacleField, k: _Consts, scratch: dict | None = None):
    """The kernel branch of :func:`laws.leader_control` for a core-built state (whose shapes and
    dtypes that branch's checks would accept): the same kernel call on the same arguments.

    With ``scratch`` (a dict owned by the caller) the kernel's temporaries (its two work arrays,
    μ and the inside flags) are kept there between calls; the returned μ is then one of them, valid
    until the next call with the same ``scratch``."""
    p_l = state.leader_pos
    b = p_l.shape[0]
    m = field.center.shape[1]
    vortex = k.vortex
    tmp = None if scratch is None else scratch.get(("leader", b, m))
    if tmp is None:
        tmp = (np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, m), dtype=bool))
        if scratch is not None:
            scratch[("leader", b, m)] = tmp
    w1, w2, mu, inside = tmp
    latch = state.leader_latch
    new_latch = np.empty((b, 1, m), dtype=np.int8) if vortex else latch[:, None]
    kern = _k.batched(_k.leader_control, b)
    kern(p_l[:, None], state.leader_vel[:, None], state.target_pos, state.target_vel, *k.leader_gains,
         field.center, field.a, field.b, field.active, field.under_allowed, latch[:, None],
         *k.leader_tail, w1, w2, mu, new_latch if vortex else inside.view(np.int8), inside)
    return mu[:, 0], (new_latch[:, 0] if vortex else latch)


def transition(state: State, follower_accel: np.ndarray, leader_accel: np.ndarray | None = None):
    """Advance every lane by one env step of ``dt``.

    Args:
        follower_accel: ``(B, N, 3)`` commanded μ [m/s²] (norm-clipped to a_max here).
        leader_accel: ``(B, 3)`` commanded leader μ when ``config.leader == "agent"``.
    Returns: (new state, follower μ applied ``(B, N, 3)``, leader μ applied ``(B, 3)``).
    """
    return _transition(state, follower_accel, leader_accel, None)


def _transition(state: State, follower_accel, leader_accel, scratch: dict | None):
    """:func:`transition`; ``scratch``: a dict the caller owns for the leader kernel's temporaries
    (:meth:`FormationCore.step` passes its own)."""
    c = state.config
    if c.leader == "agent":
        if leader_accel is None:
            raise ValueError("transition: config.leader == 'agent' needs a leader acceleration")
        latch = state.leader_latch
    else:
        k = state.__dict__.get(_CORE_BUILT)
        if k is not None and k.leader_kernel and _k.ENABLED:
            leader_accel, latch = _leader_kernel(state, state.obstacle_field(k.leader_inflate), k, scratch)
        else:
            leader_accel, latch = leader_acceleration(state)
    if _k.ENABLED:
        out = _advance_kernel(state, follower_accel, leader_accel, latch)
        if out is not None:
            return out
    pos, vel, mu = integrate(state.pos, state.vel, follower_accel, dt=c.dt, a_max=c.a_max,
                             v_max=c.v_max, substeps=c.substeps)
    lpos, lvel, lmu = integrate(state.leader_pos, state.leader_vel, leader_accel, dt=c.dt, a_max=c.a_max,
                                v_max=c.v_max, substeps=c.substeps)
    time = state.time + c.dt
    tpos, tvel = target_state(state.target, time)
    new = state.replace(
        pos=pos, vel=vel, leader_pos=lpos, leader_vel=lvel, target_pos=tpos, target_vel=tvel,
        obstacle_center=state.obstacle_center + state.obstacle_vel * c.dt,
        time=time, step=state.step + 1, leader_latch=latch)
    return new, mu, lmu


_ADVANCE_PATH_OK = None


def _advance_kernel(state: State, follower_accel, leader_accel, latch):
    """The rest of :func:`transition` as one kernel (kernels.advance); None where the inputs do
    not fit it (the numpy code then runs)."""
    trusted = state.__dict__.get(_CORE_BUILT)
    k = trusted if trusted is not None else _consts(state.config)
    facc = np.asarray(follower_accel, dtype=float)
    lacc = np.asarray(leader_accel, dtype=float)
    b, n = state.pos.shape[:2]
    path = state.target
    global _ADVANCE_PATH_OK
    if facc.shape != (b, n, 3) or lacc.shape != (b, 3) or not k.substeps_ok:
        return None
    if path is not _ADVANCE_PATH_OK:
        if not (path.kind.dtype == np.int64 and all(type(x) is np.ndarray and x.dtype == np.float64
                                                     for x in path[1:])):
            return None
        _ADVANCE_PATH_OK = path  # TargetPath is an immutable tuple of arrays: check each one once
    m = state.obstacle_center.shape[1]
    pos, vel, mu = np.empty((b, n, 3)), np.empty((b, n, 3)), np.empty((b, n, 3))
    lpos, lvel, lmu = np.empty((b, 3)), np.empty((b, 3)), np.empty((b, 3))
    time = np.empty(b)
    step = np.empty(b, dtype=np.int64)
    still = _static_centres(state.obstacle_center, state.obstacle_vel, k.dt)
    center = state.obstacle_center if still else np.empty((b, m, 3))  # arrays of a State are not written
    tpos, tvel = np.empty((b, 3)), np.empty((b, 3))
    kern = _k.batched(_k.advance, b)
    kern(state.pos, state.vel, facc, state.leader_pos, state.leader_vel, lacc, k.dt, k.a_max,
         k.v_max, k.substeps, state.time, state.step, state.obstacle_center, state.obstacle_vel,
         *path, pos, vel, mu, lpos, lvel, lmu, time, step, center, tpos, tvel, not still)
    if trusted is None or not _FIELD_ORDER_OK:
        new = state.replace(
            pos=pos, vel=vel, leader_pos=lpos, leader_vel=lvel, target_pos=tpos, target_vel=tvel,
            obstacle_center=center, time=time, step=step, leader_latch=latch)
        if trusted is not None:
            _mark_core_built(new, k)
        return new, mu, lmu
    # a core-built state (so latch, from its leader or the state itself, is int8 (B, M)): the same
    # State as state.replace(...) above, its __dict__ written in one display, marked core-built too
    # (every new array is float64/int64 of the kernel's shape; the rest is carried)
    old = state.__dict__
    new = object.__new__(State)
    d = {"pos": pos, "vel": vel, "leader_pos": lpos, "leader_vel": lvel, "target_pos": tpos, "target_vel": tvel,
         "obstacle_center": center, "obstacle_vel": old["obstacle_vel"], "obstacle_radius": old["obstacle_radius"],
         "obstacle_height": old["obstacle_height"], "obstacle_active": old["obstacle_active"], "time": time,
         "step": step, "episode_id": old["episode_id"], "leader_latch": latch, "target": old["target"],
         "config": old["config"], _CORE_BUILT: k}
    cache = old.get("_field_cache")
    if cache and (not k.floor or (_Z_STATIC[1] if _Z_STATIC[0] is old["obstacle_vel"] else _z_static(old["obstacle_vel"]))):
        # the envelopes' semi-axes depend on radius and height only (carried), under_allowed on the
        # centres' z only (unchanged where no obstacle moves vertically): the memoised fields of
        # state are new's with the moved centres, equal to what _build_obstacle_field would give
        carried = {}
        for key, f in cache.items():
            carried[key] = _tuple_new(_ObstacleField, (center, f[1], f[2], f[3], f[4]))
        d["_field_cache"] = carried
    object.__setattr__(new, "__dict__", d)
    return new, mu, lmu


_Z_STATIC = (None, False)  # (obstacle_vel array, no obstacle moves vertically): a one-entry identity memo
_STILL = (None, None, None, False)  # (obstacle_center, obstacle_vel, dt, _static_centres): a one-entry identity memo


def _static_centres(center: np.ndarray, obstacle_vel: np.ndarray, dt: float) -> bool:
    """Whether center + obstacle_vel·dt == center bit for bit, so that kernels.advance may carry the
    centre array: every velocity is ±0 and dt finite (the product is ±0), and no centre is −0.0
    (−0.0 + 0.0 is +0.0) or NaN. Memoised by the identity of the two arrays (a State's arrays are
    not modified in place)."""
    global _STILL
    memo = _STILL
    if memo[0] is not center or memo[1] is not obstacle_vel or memo[2] != dt:
        ok = bool(math.isfinite(dt) and not obstacle_vel.any() and not np.isnan(center).any()
                  and not ((center == 0.0) & np.signbit(center)).any())
        memo = _STILL = (center, obstacle_vel, dt, ok)  # one tuple: swapped atomically
    return memo[3]


def _z_static(obstacle_vel: np.ndarray) -> bool:
    global _Z_STATIC
    memo = _Z_STATIC
    if memo[0] is not obstacle_vel:
        memo = _Z_STATIC = (obstacle_vel, not obstacle_vel[..., 2].any())  # one tuple: swapped atomically
    return memo[1]


def shaped_reward(weights, *, error, collided, progress, action, residual=None):
    """Shaped reward per follower ``(B, N)`` (weights in :class:`RewardWeights`).

    Args: error ``(B,)`` formation error [m]; collided ``(B,)``; progress ``(B,)`` normalised
    leader progress in [-1, 1]; action ``(B, N, 3)`` normalised; residual ``(B, N, 3)`` or None.
    """
    shared = -weights.formation * error - weights.collision * collided + weights.progress * progress
    own = -weights.effort * (action * action).sum(axis=2)
    if residual is not None:
        own = own - weights.residual * (residual * residual).sum(axis=2)
    return shared[:, None] + own


@dataclass
class StepResult:
    """What one core step reports, all batched over lanes.

    reward ``(B, N)``, terminated / truncated / collided / success ``(B,)``, formation_error ``(B,)``,
    aircraft: dict of ``(B, N)`` arrays (alpha, beta, bank, lift, thrust), mu ``(B, N, 3)`` applied.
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


_STEP_RESULT_POSITIONAL = tuple(f.name for f in dataclasses.fields(StepResult)) == (
    "reward", "terminated", "truncated", "collided", "success", "formation_error", "aircraft", "mu", "leader_mu")


# ----------------------------------------------------------------------------- the core
class FormationCore:
    """Batched formation simulator of ``num_envs`` lanes over one scenario source.

    Each lane has its own ``numpy.random.Generator``: seeding with ``s`` gives lane i the seed
    ``s + i`` (SB3's convention), so a batch of B equals B single-lane cores seeded s..s+B−1.
    """

    def __init__(self, scenario: "str | Scenario | ScenarioSource" = "paper", num_envs: int = 1,
                 config: EnvConfig | None = None, **overrides: Any):
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.source = get_scenario(scenario)
        base = EnvConfig.from_overrides(config, **overrides)
        self.config = resolve_config(self.source, base)
        self.num_envs = int(num_envs)
        self.num_followers = self.source.num_followers
        self.num_obstacles = int(self.config.max_obstacles)
        self.horizon_steps = max(1, int(round(self.config.horizon / self.config.dt)))
        self.template = thomson_template(self.num_followers, self.config.gains.r_a)
        self._fe_state: dict = {}
        self._planar = None  # (planar?, T2, Σ template²) for the fused step, filled on first use
        self._scratch: dict = {}  # (B, N, M) -> the fused step's temporaries
        self._target_memo = None  # (TargetSpecs, (path, target pos, vel, goal time, goal pos)) of the last full reset
        self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]
        self.state: State | None = None
        self.goal_time = np.zeros(self.num_envs)
        self.goal_pos = np.zeros((self.num_envs, 3))
        self.error = np.zeros(self.num_envs)
        self.metrics = MetricsAccumulator(
            self.num_envs, self.num_followers, tol=self.config.formation_tol, hold=self.config.hold_time,
            stall_speed=self.config.stall_speed, stall_time=self.config.stall_time)
        self._empty_state()

    # ------------------------------------------------------------------ reset
    def _empty_state(self) -> None:
        b, n, m = self.num_envs, self.num_followers, self.num_obstacles
        spec = self.source.build(np.random.default_rng(0)).target
        self.state = State(
            pos=np.zeros((b, n, 3)), vel=np.zeros((b, n, 3)), leader_pos=np.zeros((b, 3)),
            leader_vel=np.zeros((b, 3)), target_pos=np.zeros((b, 3)), target_vel=np.zeros((b, 3)),
            obstacle_center=np.tile(_PAD_CENTER, (b, m, 1)), obstacle_vel=np.zeros((b, m, 3)),
            obstacle_radius=np.full((b, m), 0.1), obstacle_height=np.full((b, m), 0.1),
            obstacle_active=np.zeros((b, m), dtype=bool), time=np.zeros(b),
            step=np.zeros(b, dtype=np.int64), episode_id=np.zeros(b, dtype=np.int64),
            leader_latch=np.zeros((b, m), dtype=np.int8), target=target_path_arrays([spec] * b),
            config=self.config)
        _mark_core_built(self.state)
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
        scenarios = [self.source.build(self._rngs[i]) for i in idx]  # reset-time only, not per step
        self._write_lanes(idx, scenarios)
        self.metrics.reset(mask)
        self._fe_state.clear()
        self.error = self.error.copy()
        self.error[idx] = formation_error(self.state.pos[idx] - self.state.leader_pos[idx, None], self.template)
        self._started = True
        return self.state

    def _write_lanes(self, idx: np.ndarray, scenarios: list[Scenario]) -> None:
        c = self.config
        s = self.state
        m = self.num_obstacles
        arrays = {k: getattr(s, k).copy() for k in (
            "pos", "vel", "leader_pos", "leader_vel", "obstacle_center", "obstacle_vel", "obstacle_radius",
            "obstacle_height", "obstacle_active", "time", "step", "episode_id", "leader_latch")}
        for k, scn in zip(idx, scenarios):
            if scn.num_followers != self.num_followers:
                raise ValueError(f"scenario {scn.name!r} has {scn.num_followers} followers, the env has "
                                 f"{self.num_followers}")
            if len(scn.obstacles) > m:
                raise ValueError(f"scenario {scn.name!r} has {len(scn.obstacles)} obstacles, more than "
                                 f"max_obstacles={m}")
            arrays["pos"][k] = scn.followers
            arrays["leader_pos"][k] = scn.leader
            arrays["obstacle_center"][k] = _PAD_CENTER
            arrays["obstacle_vel"][k] = 0.0
            arrays["obstacle_radius"][k] = 0.1
            arrays["obstacle_height"][k] = 0.1
            arrays["obstacle_active"][k] = False
            for j, o in enumerate(scn.obstacles):
                arrays["obstacle_center"][k, j] = o.center
                arrays["obstacle_vel"][k, j] = o.velocity
                arrays["obstacle_radius"][k, j] = o.radius
                arrays["obstacle_height"][k, j] = o.height
                arrays["obstacle_active"][k, j] = True
        arrays["vel"][idx] = 0.0
        arrays["leader_vel"][idx] = 0.0
        arrays["time"][idx] = 0.0
        arrays["step"][idx] = 0
        arrays["episode_id"][idx] += 1
        arrays["leader_latch"][idx] = laws.LATCH_NONE
        specs = tuple(scn.target for scn in scenarios)
        every = len(idx) == self.num_envs  # all lanes (idx is sorted and unique), so every time is 0
        memo = self._target_memo
        if every and memo is not None and len(memo[0]) == len(specs) and all(a is b for a, b in zip(memo[0], specs)):
            # the same (frozen) TargetSpec objects as the last full reset: the same pure results
            path, tpos, tvel, goal_t, goal_pos = memo[1]
        else:
            new_path = target_path_arrays(list(specs))
            if every and all(o.dtype == w.dtype and o.shape == w.shape for o, w in zip(s.target, new_path)):
                path = new_path  # what _set_rows would give: every row of each array replaced, same dtype
            else:
                path = TargetPath(*[_set_rows(old, idx, new) for old, new in zip(s.target, new_path)])
            tpos, tvel = target_state(path, arrays["time"])
            goal_t = np.minimum(path.motion_time, c.horizon)
            goal_pos, _ = target_state(path, goal_t)
            self._target_memo = (specs, (path, tpos, tvel, goal_t, goal_pos)) if every else None
        self.state = s.replace(target=path, target_pos=tpos, target_vel=tvel, **arrays)
        trusted = s.__dict__.get(_CORE_BUILT)
        if trusted is not None:
            _mark_core_built(self.state, trusted)  # the arrays are copies of s's, written in place
        self.goal_time = goal_t
        self.goal_pos = goal_pos

    # ------------------------------------------------------------------ step
    def step(self, follower_accel: np.ndarray, leader_accel: np.ndarray | None = None,
             residual: np.ndarray | None = None) -> StepResult:
        """Advance all lanes by one env step.

        Args:
            follower_accel: ``(B, N, 3)`` commanded μ [m/s²], finite (the adapters validate).
            leader_accel: ``(B, 3)`` for ``leader="agent"``.
            residual: ``(B, N, 3)`` normalised residual for the reward's residual penalty.
        """
        if not self._started:
            raise RuntimeError("step() called before reset()")
        c = self.config
        prev = self.state
        new, mu, lmu = _transition(prev, follower_accel, leader_accel, self._scratch)
        self.state = new
        if _k.ENABLED:
            res = self._step_kernels(prev, new, mu, lmu, residual)
            if res is not None:
                return res
        rel = new.pos - new.leader_pos[:, None, :]
        error = formation_error(rel, self.template, state=self._fe_state)
        self.error = error
        hit, clear, pairs = collisions(new.pos, new.obstacle_center, new.obstacle_radius, new.obstacle_height,
                                       new.obstacle_active, r_drone=c.r_drone, floor=c.floor)
        inside_any = _inside_any(new, c.gains.delta0)
        alpha, beta, speed, air = flight_and_aircraft(new.vel, mu, mass=c.mass, gravity=c.gravity,
                                                      drag_coeff=c.drag_coeff)
        lspeed = laws.norm(new.leader_vel)
        d_goal_now = laws.norm(new.leader_pos - new.target_pos)
        leader_far = d_goal_now > c.goal_radius
        self.metrics.update(
            dt=c.dt, time=new.time, pos_prev=prev.pos, pos=new.pos, leader_prev=prev.leader_pos,
            leader=new.leader_pos, speed_all=np.concatenate([speed, lspeed[:, None]], axis=1),
            leader_far=leader_far, error=error, inside_any=inside_any, collided=hit, clearance=clear,
            pairs=pairs, alpha=alpha, beta=beta, moving=speed >= c.stall_speed, mu=mu, bank=air["bank"])
        # success: no collision, the leader at the target's final position after it stopped, and
        # the formation re-formed (E <= eps_f held for hold_time; at the horizon, final E <= eps_f)
        near_goal = laws.norm(new.leader_pos - self.goal_pos) < c.goal_radius
        clean = ~hit & (self.metrics.collisions == 0) & near_goal & (new.time >= self.goal_time - 1e-9)
        at_horizon = new.step >= self.horizon_steps
        held = self.metrics.formed_for(new.time) >= c.hold_time - 1e-9
        success = clean & (held | (at_horizon & (error <= c.formation_tol)))
        self.metrics.mark_success(success, new.time)
        terminated = hit | success
        truncated = at_horizon & ~terminated
        progress = (laws.norm(prev.leader_pos - prev.target_pos) - d_goal_now) / (c.v_max * c.dt)
        reward = shaped_reward(c.reward, error=error, collided=hit.astype(float), progress=progress,
                               action=mu / c.a_max, residual=residual)
        return StepResult(reward=reward, terminated=terminated, truncated=truncated, collided=hit,
                          success=success, formation_error=error, aircraft=air, mu=mu, leader_mu=lmu)

    def _step_kernels(self, prev: State, new: State, mu, lmu, residual) -> StepResult | None:
        """The rest of :meth:`step` as two fused kernels around the metrics update (kernels.step_measure,
        kernels.step_tail); None where the inputs do not fit them (the numpy code then runs)."""
        c = self.config
        b, n = new.pos.shape[:2]
        if residual is not None:
            residual = np.asarray(residual, dtype=float)
            if residual.shape != (b, n, 3):
                return None
        planar = self._planar
        if planar is None:
            t2, _ = _planar_basis(self.template)
            ss = float((self.template * self.template).sum())
            planar = self._planar = (t2 is not None, np.zeros((n, 2)) if t2 is None else np.ascontiguousarray(t2), ss)
        if planar[0]:
            error = np.empty(b)
        else:
            error = formation_error(new.pos - new.leader_pos[:, None, :], self.template, state=self._fe_state)
        self.error = error
        m = new.obstacle_center.shape[1]
        field = new.obstacle_field()
        k = new.__dict__.get(_CORE_BUILT) or _consts(c)
        hit = np.empty(b, dtype=bool)
        alpha, beta, bank, lift, thrust = np.empty((b, n)), np.empty((b, n)), np.empty((b, n)), np.empty((b, n)), np.empty((b, n))
        scratch = self._scratch.get((b, n, m))
        if scratch is None:
            # per-step temporaries that leave no trace in the result: the kernels overwrite every
            # element before reading it and MetricsAccumulator.update only reads them
            # the clearance is reduced to its lane minimum (kernels.collisions_min), all that
            # MetricsAccumulator.update reads of it: given to it as (B, 1, 1) (M = 0: empty (B, N, 0))
            dmin = np.empty(b)
            scratch = self._scratch[(b, n, m)] = (
                dmin, dmin.reshape(b, 1, 1) if m else np.empty((b, n, 0)), np.empty((b, n * (n - 1) // 2)),
                np.empty(b, dtype=bool), np.empty((b, n)), np.empty((b, n + 1)), np.empty(b, dtype=bool),
                np.empty((b, n), dtype=bool), np.empty(b))
        dmin, dist, pairs, inside_any, speed, speed_all, leader_far, moving, d_goal = scratch
        acc = self.metrics
        success = np.empty(b, dtype=bool)
        terminated = np.empty(b, dtype=bool)
        truncated = np.empty(b, dtype=bool)
        reward = np.empty((b, n))
        if type(acc) is MetricsAccumulator and acc.b and acc.n:
            # the three calls of the else branch as one kernel (kernels.step_finish: the same, in order)
            kern = _k.batched(_k.step_finish, b)
            kern(new.pos, new.vel, mu, new.leader_pos, new.leader_vel, new.target_pos, field.center,
                 new.obstacle_radius, new.obstacle_height, field.a, field.b, field.active, *k.measure,
                 *planar, error, dmin, pairs, hit, inside_any, alpha, beta, speed,
                 bank, lift, thrust, speed_all, leader_far, moving, d_goal,
                 k.dt, new.time, prev.pos, prev.leader_pos, dist, float(acc.tol), float(acc.hold),
                 float(acc.stall_speed), float(acc.stall_time), acc.path, acc.leader_path, acc.err_sum, acc.err_max,
                 acc.err_last, acc.steps, acc.time, acc.t_exit, acc.run_start, acc.formed_start, acc.reconf,
                 acc.stall_timer, acc.stall_counted, acc.stalls, acc.collisions, acc.min_clear, acc.min_sep,
                 acc.pair_sum, acc.pair_min, acc.pair_max, acc.heading_sq, acc.pitch_sq, acc.rate_count, acc.prev_alpha,
                 acc.prev_beta, acc.prev_moving, acc.effort, acc.max_bank,
                 self.goal_pos, prev.target_pos, self.goal_time, new.step, int(self.horizon_steps), *k.tail_a,
                 *k.tail_b, k.a_max, residual if residual is not None else mu, residual is not None,
                 acc.success, acc.time_to_goal, success, terminated, truncated, reward)
        else:  # another accumulator: its own update between the two kernels
            _k.step_measure(new.pos, new.vel, mu, new.leader_pos, new.leader_vel, new.target_pos, field.center,
                            new.obstacle_radius, new.obstacle_height, field.a, field.b, field.active, *k.measure,
                            *planar, error, dmin, pairs, hit, inside_any, alpha, beta, speed,
                            bank, lift, thrust, speed_all, leader_far, moving, d_goal)
            acc.update(
                dt=c.dt, time=new.time, pos_prev=prev.pos, pos=new.pos, leader_prev=prev.leader_pos,
                leader=new.leader_pos, speed_all=speed_all, leader_far=leader_far, error=error,
                inside_any=inside_any, collided=hit, clearance=dist, pairs=pairs, alpha=alpha, beta=beta,
                moving=moving, mu=mu, bank=bank)
            _k.step_tail(new.leader_pos, self.goal_pos, prev.leader_pos, prev.target_pos, d_goal, new.time,
                         self.goal_time, new.step, int(self.horizon_steps), hit, acc.collisions, acc.formed_start,
                         *k.tail_a, error, *k.tail_b, mu, k.a_max, residual if residual is not None else mu,
                         residual is not None, acc.success, acc.time_to_goal, success,
                         terminated, truncated, reward)
        air = {"alpha": alpha, "beta": beta, "bank": bank, "lift": lift, "thrust": thrust}
        if _STEP_RESULT_POSITIONAL:  # the same StepResult, without the keyword matching
            return StepResult(reward, terminated, truncated, hit, success, error, air, mu, lmu)
        return StepResult(reward=reward, terminated=terminated, truncated=truncated, collided=hit,
                          success=success, formation_error=error, aircraft=air, mu=mu, leader_mu=lmu)

    def episode_metrics(self, lane: int) -> dict:
        """The §6 metrics of ``lane``'s current (just finished) episode."""
        return self.metrics.episode(lane)


def _inside_any(state: State, delta0: float) -> np.ndarray:
    """``(B,)``: any follower or the leader inside an obstacle's influence region (δ < δ0)."""
    field = state.obstacle_field()
    if _k.ENABLED:
        out = np.empty(state.num_envs, dtype=bool)
        _k.inside_any(state.pos, state.leader_pos, field.center, field.a, field.b, field.active, float(delta0), out)
        return out
    agents = np.concatenate([state.pos, state.leader_pos[:, None, :]], axis=1)
    _, delta, _ = laws.clearance(agents, field)
    return (field.active[:, None, :] & (delta < delta0)).any(axis=(1, 2))


def _set_rows(old: np.ndarray, idx: np.ndarray, new: np.ndarray) -> np.ndarray:
    out = old.copy()
    out[idx] = new
    return out
