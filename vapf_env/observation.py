"""The one observation layout: named slices, bounds and the batched ``observe`` functions
(with their numpy reference).

Nothing in the project indexes observations by magic numbers: use
``layout.slice("obstacles")`` or ``layout.split(obs)["own_velocity"]``.

Follower observation (float32), for N followers and K nearest obstacles:

=====================  ==========  =========================================================
name                   size        content (normalisation)
=====================  ==========  =========================================================
own_velocity           3           v_n / v_max
leader_rel_position    3           (p_n − p_l) / pos_scale
leader_rel_velocity    3           (v_n − v_l) / (2 v_max)
target_rel_leader      3           (p_t − p_l) / pos_scale
others                 6 (N − 1)   per other follower, nearest first: Δp / pos_scale, Δv / (2 v_max)
obstacles              7 K         per obstacle, smallest clearance first: (c − p_n) / pos_scale,
                                   r / pos_scale, h / pos_scale, δ, mask; zero-padded
expert_action          3           (residual wrappers only) the expert's normalised action
slot_error             3           (residual wrappers with ``slot_error_obs=True`` only) the
                                   follower's best-fit slot minus its position, world frame [m]
                                   (:func:`slot_errors`; zero at the ideal formation)
leader_accel           3           (residual wrappers with ``leader_accel_obs=True`` only) the
                                   virtual leader's acceleration μ_l of this state as the core's
                                   leader law gives it, norm-clipped to a_max, / a_max, world
                                   frame (:func:`leader_accels`; the same for every follower)
=====================  ==========  =========================================================

Leader observation (``leader="agent"``): own_velocity, target_rel_leader, target_velocity
(v_t / v_max), followers (6 N, nearest first, relative to the leader) and obstacles (7 K).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import laws

__all__ = ["ObservationLayout", "follower_layout", "leader_layout", "observe_followers", "observe_leader",
           "observe_followers_numpy", "observe_leader_numpy", "OBSTACLE_FEATURES", "slot_errors", "SLOT_ERROR_FIELD", "check_slot_error_obs", "leader_accels",
           "LEADER_ACCEL_FIELD", "check_leader_accel_obs", "check_obs_flag", "residual_observation"]

#: (name, size, low, high) of the optional residual observation field of :func:`slot_errors`
SLOT_ERROR_FIELD = ("slot_error", 3, -np.inf, np.inf)
#: (name, size, low, high) of the optional residual observation field of :func:`leader_accels`
LEADER_ACCEL_FIELD = ("leader_accel", 3, -1.0, 1.0)

OBSTACLE_FEATURES = ("dx", "dy", "dz", "radius", "height", "clearance", "mask")


@dataclass(frozen=True)
class ObservationLayout:
    """Ordered named fields ``(name, size, low, high)`` of a flat observation vector."""

    fields: tuple[tuple[str, int, float, float], ...]

    @property
    def dim(self) -> int:
        return sum(f[1] for f in self.fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f[0] for f in self.fields)

    def slice(self, name: str) -> slice:
        start = 0
        for fname, size, _, _ in self.fields:
            if fname == name:
                return slice(start, start + size)
            start += size
        raise KeyError(f"observation has no field {name!r}; fields are {self.names}")

    def indices(self, names) -> list[int]:
        """Flat indices of the named parts, in the order given: a field name (all its entries)
        or ``obstacles.K.FEATURE`` (feature FEATURE of the K-th nearest obstacle, FEATURE one of
        :data:`OBSTACLE_FEATURES`). Raises ``KeyError`` naming an unknown part."""
        out: list[int] = []
        for name in names:
            parts = str(name).split(".")
            if len(parts) == 3 and parts[0] == "obstacles":
                block = self.slice("obstacles")
                k_obs = (block.stop - block.start) // len(OBSTACLE_FEATURES)
                if not parts[1].isdigit() or int(parts[1]) >= k_obs:
                    raise KeyError(f"observation part {name!r}: obstacle index must be 0..{k_obs - 1}")
                if parts[2] not in OBSTACLE_FEATURES:
                    raise KeyError(f"observation part {name!r}: feature must be one of {OBSTACLE_FEATURES}")
                out.append(block.start + int(parts[1]) * len(OBSTACLE_FEATURES) + OBSTACLE_FEATURES.index(parts[2]))
            elif len(parts) == 1:
                sl = self.slice(name)
                out.extend(range(sl.start, sl.stop))
            else:
                raise KeyError(f"observation part {name!r}: use a field name or obstacles.K.FEATURE; "
                               f"fields are {self.names}")
        if len(set(out)) != len(out):
            raise KeyError(f"observation parts {list(names)} select an entry twice")
        return out

    def split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Views of ``obs[..., dim]`` per field."""
        return {name: obs[..., self.slice(name)] for name in self.names}

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        low = np.concatenate([np.full(size, lo, np.float32) for _, size, lo, _ in self.fields])
        high = np.concatenate([np.full(size, hi, np.float32) for _, size, _, hi in self.fields])
        return low, high

    def extend(self, name: str, size: int, low: float, high: float) -> "ObservationLayout":
        if name in self.names:
            raise ValueError(f"observation already has a field {name!r}")
        return ObservationLayout(self.fields + ((name, size, low, high),))


def _obstacle_block_bounds(k: int):
    inf = np.inf
    return ("obstacles", 7 * k, -inf, inf)


def follower_layout(num_followers: int, num_obstacles_obs: int) -> ObservationLayout:
    inf = np.inf
    return ObservationLayout((
        ("own_velocity", 3, -1.0, 1.0),
        ("leader_rel_position", 3, -inf, inf),
        ("leader_rel_velocity", 3, -1.0, 1.0),
        ("target_rel_leader", 3, -inf, inf),
        ("others", 6 * (num_followers - 1), -inf, inf),
        _obstacle_block_bounds(num_obstacles_obs),
    ))


def leader_layout(num_followers: int, num_obstacles_obs: int) -> ObservationLayout:
    inf = np.inf
    return ObservationLayout((
        ("own_velocity", 3, -1.0, 1.0),
        ("target_rel_leader", 3, -inf, inf),
        ("target_velocity", 3, -inf, inf),
        ("followers", 6 * num_followers, -inf, inf),
        _obstacle_block_bounds(num_obstacles_obs),
    ))


def _nearest_obstacles(p, state, k: int):
    """Obstacle features ``(B, A, 7K)`` for agents at ``p`` ``(B, A, 3)``."""
    c = state.config
    b, a = p.shape[:2]
    if k == 0:
        return np.zeros((b, a, 0))
    m = state.num_obstacles
    feats = np.zeros((b, a, k, 7))
    if m == 0:
        return feats.reshape(b, a, 7 * k)
    field = state.obstacle_field()
    _, delta, _ = laws.clearance(p, field)
    active = np.broadcast_to(field.active[:, None, :], delta.shape)
    key = np.where(active, delta, np.inf)
    order = np.argsort(key, axis=2, kind="stable")[:, :, : min(k, m)]
    kk = order.shape[2]
    rel = state.obstacle_center[:, None, :, :] - p[:, :, None, :]  # (B, A, M, 3)
    rel = np.take_along_axis(rel, order[..., None], axis=2)
    rad = np.take_along_axis(np.broadcast_to(state.obstacle_radius[:, None, :], delta.shape), order, axis=2)
    hei = np.take_along_axis(np.broadcast_to(state.obstacle_height[:, None, :], delta.shape), order, axis=2)
    dl = np.take_along_axis(delta, order, axis=2)
    act = np.take_along_axis(active, order, axis=2)
    s = c.pos_scale
    block = np.concatenate([rel / s, (rad / s)[..., None], (hei / s)[..., None], dl[..., None],
                            np.ones_like(dl)[..., None]], axis=3)
    feats[:, :, :kk] = np.where(act[..., None], block, 0.0)
    return feats.reshape(b, a, 7 * k)


def _sorted_neighbours(p, v, q, w, exclude_self: bool, s: float, vs: float):
    """Relative (Δp/s, Δv/vs) of points q, w ``(B, Q, 3)`` seen from p, v ``(B, A, 3)``, nearest
    first; with ``exclude_self`` (A == Q) the diagonal is dropped. Returns ``(B, A, 6 Q')``."""
    dp = q[:, None, :, :] - p[:, :, None, :]
    dv = w[:, None, :, :] - v[:, :, None, :]
    dist = laws.norm(dp)
    if exclude_self:
        n = p.shape[1]
        dist = np.where(np.eye(n, dtype=bool)[None], np.inf, dist)
    order = np.argsort(dist, axis=2, kind="stable")
    if exclude_self:
        order = order[:, :, :-1]
    dp = np.take_along_axis(dp, order[..., None], axis=2) / s
    dv = np.take_along_axis(dv, order[..., None], axis=2) / vs
    out = np.concatenate([dp, dv], axis=3)
    return out.reshape(p.shape[0], p.shape[1], -1)


def observe_followers(state) -> np.ndarray:
    """Follower observations ``(B, N, dim)`` float32 in :func:`follower_layout` order, computed by
    the process-wide backend (:func:`vapf_env.backend.get_backend`; the numpy backend runs
    :func:`observe_followers_numpy`)."""
    from .backend import get_backend  # here: the backend module imports this one

    return get_backend().observe_followers(state)


def observe_leader(state) -> np.ndarray:
    """Leader observations ``(B, dim)`` float32 in :func:`leader_layout` order, computed by the
    process-wide backend (the numpy backend runs :func:`observe_leader_numpy`)."""
    from .backend import get_backend

    return get_backend().observe_leader(state)


def observe_followers_numpy(state) -> np.ndarray:
    """The reference of :func:`observe_followers`: ``(B, N, dim)`` float32."""
    c = state.config
    s, vm = c.pos_scale, c.v_max
    p, v = state.pos, state.vel
    pl, vl = state.leader_pos[:, None, :], state.leader_vel[:, None, :]
    b, n = p.shape[:2]
    parts = [
        v / vm,
        (p - pl) / s,
        (v - vl) / (2 * vm),
        np.broadcast_to(((state.target_pos - state.leader_pos) / s)[:, None, :], (b, n, 3)),
        _sorted_neighbours(p, v, p, v, True, s, 2 * vm),
        _nearest_obstacles(p, state, c.num_obstacle_obs),
    ]
    return np.concatenate(parts, axis=2).astype(np.float32)


def observe_leader_numpy(state) -> np.ndarray:
    """The reference of :func:`observe_leader`: ``(B, dim)`` float32."""
    c = state.config
    s, vm = c.pos_scale, c.v_max
    pl, vl = state.leader_pos[:, None, :], state.leader_vel[:, None, :]
    parts = [
        vl / vm,
        ((state.target_pos - state.leader_pos) / s)[:, None, :],
        (state.target_vel / vm)[:, None, :],
        _sorted_neighbours(pl, vl, state.pos, state.vel, False, s, 2 * vm),
        _nearest_obstacles(pl, state, c.num_obstacle_obs),
    ]
    return np.concatenate(parts, axis=2)[:, 0].astype(np.float32)


def check_slot_error_obs(num_followers: int) -> None:
    """Raise ``ValueError`` where :func:`slot_errors` cannot be computed (N > 6 followers)."""
    from .metrics import FIT_MAX_FOLLOWERS

    if num_followers > FIT_MAX_FOLLOWERS:
        raise ValueError(f"slot_error_obs needs N <= {FIT_MAX_FOLLOWERS} followers (the exact best fit of "
                         f"formation_error), the env has N={num_followers}")


def slot_errors(state) -> np.ndarray:
    """Each follower's slot error ``(B, N, 3)`` float64 [m, world frame]: its best-fit slot
    ``p_l + R s_π(n)`` (:func:`vapf_env.metrics.formation_fit`, the fit that attains the formation
    error) minus its position. ``sqrt(mean_n |slot_error_n|²)`` is the formation error E."""
    from .metrics import formation_fit, thomson_template

    rel = state.pos - state.leader_pos[:, None, :]
    template = thomson_template(state.num_followers, state.config.gains.r_a)
    return formation_fit(rel, template) - rel


def check_obs_flag(name: str, value) -> bool:
    """``value`` as a bool; ``ValueError`` naming ``name`` unless it is a bool (or numpy bool)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def check_leader_accel_obs(config) -> None:
    """Raise ``ValueError`` where :func:`leader_accels` is undefined (``leader="agent"``: the leader's
    acceleration is then an action, not the core's law)."""
    if config.leader == "agent":
        raise ValueError("leader_accel_obs needs a virtual leader driven by the core's law "
                         "(config.leader != 'agent')")


def leader_accels(state) -> np.ndarray:
    """The virtual leader's acceleration ``(B, 3)`` float64 as a normalised action: μ_l of
    ``state`` from the core's leader law (:func:`vapf_env.core.leader_acceleration`, the value the
    next transition applies), norm-clipped to a_max and divided by a_max (norm ≤ 1, world frame).
    One batched call on the whole state; it does not change the state (the latch it returns is
    discarded)."""
    from .core import leader_acceleration

    check_leader_accel_obs(state.config)
    mu, _ = leader_acceleration(state)
    return laws.normalised(np.asarray(mu, dtype=np.float64), float(state.config.a_max))


def residual_observation(obs: np.ndarray, state, expert_action: np.ndarray, *, slot_error_obs: bool = False,
                         leader_accel_obs: bool = False) -> np.ndarray:
    """The residual adapters' lane observation ``(B, N, D')`` float32: the follower observation
    ``obs`` ``(B, N, D)`` (:func:`observe_followers`), then ``expert_action`` ``(B, N, 3)``, then
    the optional fields in layout order (:func:`slot_errors`, then :func:`leader_accels`, the same
    for every follower of an environment)."""
    obs = np.asarray(obs)
    expert_action = np.asarray(expert_action)
    want = (state.num_envs, state.num_followers)
    if obs.ndim != 3 or obs.shape[:2] != want:
        raise ValueError(f"residual_observation: obs must be (B, N, D) with (B, N) = {want}, got {obs.shape}")
    if expert_action.shape != want + (3,):
        raise ValueError(f"residual_observation: expert_action must be {want + (3,)}, got {expert_action.shape}")
    parts = [obs, expert_action.astype(np.float32)]
    if slot_error_obs:
        parts.append(slot_errors(state).astype(np.float32))
    if leader_accel_obs:
        la = leader_accels(state).astype(np.float32)
        parts.append(np.broadcast_to(la[:, None, :], (la.shape[0], state.num_followers, 3)))
    return np.concatenate(parts, axis=2)
