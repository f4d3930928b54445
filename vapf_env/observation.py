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
expert_action          3           (residual adapters only, :mod:`vapf_env.residual`) the
                                   expert's normalised action
=====================  ==========  =========================================================

Leader observation (``leader="agent"``): own_velocity, target_rel_leader, target_velocity
(v_t / v_max), followers (6 N, nearest first, relative to the leader) and obstacles (7 K).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import laws

__all__ = ["ObservationLayout", "follower_layout", "leader_layout", "observe_followers", "observe_leader",
           "observe_followers_numpy", "observe_leader_numpy", "OBSTACLE_FEATURES"]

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


_GET_BACKEND: list = []


def _get_backend():
    """:func:`vapf_env.backend.get_backend`, imported on first use (the backend module imports this
    one; an import statement per call costs ~1 µs, a tenth of a B = 1 observation)."""
    if not _GET_BACKEND:
        from .backend import get_backend

        _GET_BACKEND.append(get_backend)
    return _GET_BACKEND[0]


def observe_followers(state) -> np.ndarray:
    """Follower observations ``(B, N, dim)`` float32 in :func:`follower_layout` order, computed by
    the process-wide backend (:func:`vapf_env.backend.get_backend`; the numpy backend runs
    :func:`observe_followers_numpy`)."""
    return _get_backend()().observe_followers(state)


def observe_leader(state) -> np.ndarray:
    """Leader observations ``(B, dim)`` float32 in :func:`leader_layout` order, computed by the
    process-wide backend (the numpy backend runs :func:`observe_leader_numpy`)."""
    return _get_backend()().observe_leader(state)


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
