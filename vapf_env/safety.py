"""The braking-feasibility safety filter: any policy's μ, projected onto a set from which every
drone can still stop before it touches a cylinder, the floor or another drone (numpy, batched).

Model (docs/design.md, "Safety filter"). Each drone is the env's double integrator ẍ = μ, |μ| ≤
a_max, integrated by semi-implicit Euler over one env step dt in S substeps
(:func:`vapf_env.dynamics.integrate`). For one obstacle surface with clearance d [m] (the
distance of the drone's sphere to it, as :func:`vapf_env.geometry.collisions` measures it),
outward unit normal n and relative velocity w = v − v_obstacle [m/s], let u = −n·w be the
approach speed now and x = n·μ the normal component of the command. After one step (linearised
along n; exact for a plane, conservative for a convex body, whose distance is convex):

    approach speed    y  = u − dt·x
    clearance         d' = d − dt·u + c₂·x,   c₂ = dt²·(S + 1)/(2S)  (the Euler sum over substeps)

The drone can still stop before the margin m, decelerating at a_b = brake·a_max ≤ a_max along
n, when y ≤ √(2 a_b max(d' − m, 0)). With κ = c₂/dt and D = d − m − (dt − κ)·u this is
y² + 2 a_b κ y − 2 a_b D ≤ 0 for y > 0, i.e. y ≤ y* with

    y* = √(a_b² κ² + 2 a_b D) − a_b κ   (D > 0; then d' − m = y*²/2a_b ≥ 0),

and where D ≤ 0 (inside the margin, or so close that one step would cross it) y* = max(D/κ,
−a_b·dt): d' ≥ m again after the step where that is a small correction, else a retreat at
a_b·dt per step (a drone deep inside the margin is pushed out gently, not at a_max). This is
the half-space n·μ ≥ c, c = (u − y*)/dt, linear in μ. For one constraint the set is forward
invariant: braking at a_b from a state that satisfies it satisfies it again after the step
(semi-implicit Euler stops shorter than the continuous v²/2a_b), and a_max − a_b is slack for
curvature and several constraints at once. A pair of drones i, j is one constraint on the
relative motion (d = |p_i − p_j| − 2 r_drone, relative braking 2 a_b), split reciprocally: each
drone takes n_ij·μ_i ≥ c_ij/2, so that the two together give n_ij·(μ_i − μ_j) ≥ c_ij.

The filtered command is the Euclidean projection of the norm-clipped μ (what the dynamics
integrate) onto the intersection of its half-spaces and the ball |μ| ≤ a_max (Dykstra's
alternating projections, at most ``iterations`` sweeps per drone, converged drones frozen): the
closest admissible command, so a drone is only slowed along the normals that need it. Where that
set is empty (or the sweeps did not reach it within 1e-3·a_max) the drone brakes with a_max along
Σ_k max(c_k, 0)·n_k, its normals weighted by how much each demands (along the one normal where one
constraint demands: "brake maximally along the worst normal"; braking along the single worst
normal of two was measured to alternate between a wall and the floor and hit the floor).
Half-spaces that contain the whole ball (c ≤ −a_max: far away or moving away) are never active,
and a drone whose norm-clipped μ already satisfies every half-space is returned untouched, bit
for bit.

Neglected: the speed clip to v_max (it scales v' down, which only lowers an approach, so y ≤ y*
still holds where y* ≥ 0; where it shortens a step away from the surface the predicted d' is high
by at most a_max·dt², 2.4 mm at the defaults) and the obstacles' acceleration (they move at
constant velocity in every scenario). Not covered: the virtual leader (a point that collides
with nothing).
"""

from __future__ import annotations

import numpy as np

from .config import SafetyConfig
from .geometry import cylinder_distance, cylinder_normal
from .laws import clip_norm, norm
from .validation import bound_actions

__all__ = ["braking_halfspace", "braking_constraints", "project", "safe_acceleration", "filter_state",
           "InterventionMonitor"]

#: after the sweeps, a violation above this fraction of a_max counts as an empty admissible set
INFEASIBLE_TOL = 1e-3


def braking_halfspace(d, u, *, dt: float, kappa: float, a_brake: float, margin: float):
    """The bound c = (u − y*)/dt of the half-space n·μ ≥ c (module docstring) [m/s²].

    Args: d: clearance [m], u: approach speed −n·w [m/s] (arrays of one shape); dt [s]; kappa =
    c₂/dt [s]; a_brake [m/s²]; margin [m]. Returns: c, the shape of ``d``.
    """
    big_d = d - margin - (dt - kappa) * u
    ak = a_brake * kappa
    y_star = np.sqrt(ak * ak + 2.0 * a_brake * np.maximum(big_d, 0.0)) - ak
    y_star = np.where(big_d > 0.0, y_star, np.maximum(big_d / kappa, -a_brake * dt))
    return (u - y_star) / dt


def braking_constraints(pos, vel, center, radius, height, active, *, obstacle_vel=None, dt: float, a_max: float,
                        substeps: int = 1, r_drone: float, floor: bool, margin: float, brake: float,
                        pairs: bool = True):
    """Every drone's braking half-spaces n·μ ≥ c: the active cylinders, the floor (when
    ``floor``) and, with ``pairs``, the other drones.

    Args:
        pos, vel: ``(B, N, 3)`` [m], [m/s]; center ``(B, M, 3)`` [m] (mid-height), radius, height
            ``(B, M)`` [m], active ``(B, M)`` bool; obstacle_vel ``(B, M, 3)`` [m/s] (None: static).
        dt [s], a_max [m/s²], substeps, r_drone [m], floor, margin [m], brake (a_b / a_max).
    Returns: (normals ``(B, N, K, 3)`` unit, c ``(B, N, K)`` [m/s²]), K = M + floor + N·pairs;
    a constraint that cannot bind (inactive, the drone itself, c ≤ −a_max) has c = −inf.
    """
    b, n, _ = pos.shape
    a_b = brake * a_max
    kappa = dt * (substeps + 1) / (2.0 * substeps)
    parts_n, parts_c = [], []
    if radius.shape[1]:
        m = radius.shape[1]
        d = cylinder_distance(pos, center, radius, height)
        d -= r_drone
        w = vel[:, :, None, :] if obstacle_vel is None else vel[:, :, None, :] - obstacle_vel[:, None, :, :]
        w = np.broadcast_to(w, (b, n, m, 3))
        # c grows with the approach speed u = −n·w ≤ |w|: a cylinder that cannot bind at u = |w|
        # never binds, and only the others need their normals
        near = active[:, None, :] & (braking_halfspace(d, norm(w), dt=dt, kappa=kappa, a_brake=a_b,
                                                       margin=margin) > -a_max)
        nrm, c = np.zeros((b, n, m, 3)), np.full((b, n, m), -np.inf)
        if near.any():
            bi, ni, mi = np.nonzero(near)
            sel = cylinder_normal(pos[bi, ni][:, None], center[bi, mi][:, None], radius[bi, mi][:, None],
                                  height[bi, mi][:, None])[:, 0, 0]  # (K, 3)
            nrm[bi, ni, mi] = sel
            c[bi, ni, mi] = braking_halfspace(d[bi, ni, mi], -(sel * w[bi, ni, mi]).sum(axis=-1), dt=dt,
                                              kappa=kappa, a_brake=a_b, margin=margin)
        parts_n.append(nrm)
        parts_c.append(c)
    if floor:
        up = np.zeros((b, n, 1, 3))
        up[..., 2] = 1.0
        c = braking_halfspace(pos[..., 2] - r_drone, -vel[..., 2], dt=dt, kappa=kappa, a_brake=a_b, margin=margin)
        parts_n.append(up)
        parts_c.append(c[..., None])
    if pairs and n > 1:
        diff = pos[:, :, None, :] - pos[:, None, :, :]  # (B, N, N, 3): from j to i
        dist = norm(diff)
        upper = np.triu(np.ones((n, n), dtype=bool), k=1)
        # coincident centres: ±z, antisymmetric so that the pair's two halves still add up
        fallback = np.where(upper, 1.0, -1.0)[None, :, :, None] * np.array([0.0, 0.0, 1.0])
        nrm = np.where((dist > 0.0)[..., None], diff / np.where(dist > 0.0, dist, 1.0)[..., None], fallback)
        u = -(nrm * (vel[:, :, None, :] - vel[:, None, :, :])).sum(axis=-1)
        c = 0.5 * braking_halfspace(dist - 2.0 * r_drone, u, dt=dt, kappa=kappa, a_brake=2.0 * a_b, margin=margin)
        c[:, np.arange(n), np.arange(n)] = -np.inf
        parts_n.append(nrm)
        parts_c.append(c)
    if not parts_c:
        return np.zeros((b, n, 0, 3)), np.zeros((b, n, 0))
    normals = np.concatenate(parts_n, axis=2)
    c = np.concatenate(parts_c, axis=2)
    c[c <= -a_max] = -np.inf  # contains the whole ball |μ| ≤ a_max
    return normals, c


def project(mu, normals, c, a_max: float, iterations: int):
    """Euclidean projection of each row of ``mu`` ``(R, 3)`` onto {x : n_k·x ≥ c_k for all k} ∩
    {|x| ≤ a_max} by Dykstra's alternating projections (``normals`` ``(R, K, 3)``, ``c`` ``(R, K)``,
    −inf for none). A row stops once a sweep moves it by less than 1e-12·a_max, so each row's
    result does not depend on the other rows. Returns ``(R, 3)`` (approximate where the set is
    empty: the caller checks)."""
    r, k = c.shape
    x = clip_norm(mu, a_max)
    inc = np.zeros((r, k + 1, 3))
    live = np.ones(r, dtype=bool)
    tol = 1e-12 * a_max
    for _ in range(iterations):
        start = x
        for j in range(k):
            y = x + inc[:, j]
            gap = c[:, j] - (normals[:, j] * y).sum(axis=-1)
            x = y + np.maximum(gap, 0.0)[:, None] * normals[:, j]
            inc[:, j] = y - x
        y = x + inc[:, k]
        x = clip_norm(y, a_max)
        inc[:, k] = y - x
        x = np.where(live[:, None], x, start)
        live &= norm(x - start) >= tol
        if not live.any():
            break
    return x


def _brake_hard(normals, c, a_max: float):
    """The command where no admissible one exists: a_max along Σ_k max(c_k, 0)·n_k, the normals
    weighted by their demand (with one demanding constraint: a_max along its normal). ``normals``
    ``(R, K, 3)``, ``c`` ``(R, K)`` with some c_k > 0 per row. Returns ``(R, 3)``."""
    weights = np.where(np.isfinite(c), np.maximum(c, 0.0), 0.0)
    direction = (weights[..., None] * normals).sum(axis=1)
    length = norm(direction)
    worst = normals[np.arange(c.shape[0]), np.argmax(c, axis=1)]  # the opposed normals cancelled
    direction = np.where((length > 1e-9 * a_max)[:, None], direction / np.maximum(length, 1e-300)[:, None], worst)
    return a_max * direction


def _check(name: str, arr, shape) -> np.ndarray:
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"safety filter: {name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"safety filter: {name} contains NaN or inf")
    return arr


def safe_acceleration(pos, vel, mu, center, radius, height, active, *, obstacle_vel=None, dt: float, a_max: float,
                      substeps: int = 1, r_drone: float, floor: bool, margin: float = 0.05, brake: float = 0.7,
                      pairs: bool = True, iterations: int = 50):
    """Filter the commanded virtual accelerations so that every drone stays braking-feasible.

    Args:
        pos, vel: ``(B, N, 3)`` follower positions [m] and velocities [m/s].
        mu: ``(B, N, 3)`` proposed virtual accelerations [m/s²] (any norm: the dynamics clip it).
        center: ``(B, M, 3)`` cylinder centres at mid-height [m]; radius, height: ``(B, M)`` [m];
            active: ``(B, M)`` bool (padding inactive); obstacle_vel: ``(B, M, 3)`` [m/s] or None.
        dt: env step [s]; a_max [m/s²]; substeps: Euler substeps per step; r_drone [m]; floor: the
            floor z = 0 is a body; margin [m]; brake: a_b / a_max in (0, 1]; pairs: drone-drone
            constraints; iterations: Dykstra sweeps (:class:`vapf_env.config.SafetyConfig`).
    Returns: (filtered μ ``(B, N, 3)`` [m/s²], intervened ``(B, N)`` bool). Where ``intervened``
    is False the row is ``mu``'s, bit for bit; elsewhere |μ| ≤ a_max.
    Raises ``ValueError`` on a wrong shape or NaN/inf in any array (the inactive obstacles' too).
    Deterministic; no RNG.
    """
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise ValueError(f"safety filter: pos must have shape (B, N, 3), got {pos.shape}")
    b, n, _ = pos.shape
    pos = _check("pos", pos, (b, n, 3))
    vel = _check("vel", vel, (b, n, 3))
    mu = _check("mu", mu, (b, n, 3))
    center = np.asarray(center, dtype=np.float64)
    m = center.shape[1] if center.ndim == 3 else -1
    center = _check("center", center, (b, m, 3))
    radius = _check("radius", radius, (b, m))
    height = _check("height", height, (b, m))
    active = np.asarray(active, dtype=bool)
    if active.shape != (b, m):
        raise ValueError(f"safety filter: active must have shape {(b, m)}, got {active.shape}")
    if obstacle_vel is not None:
        obstacle_vel = _check("obstacle_vel", obstacle_vel, (b, m, 3))
    for name, v in (("dt", dt), ("a_max", a_max), ("brake", brake)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"safety filter: {name} must be a finite number > 0, got {v!r}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"safety filter: margin must be a finite number >= 0, got {margin!r}")
    normals, c = braking_constraints(pos, vel, center, radius, height, active, obstacle_vel=obstacle_vel, dt=dt,
                                     a_max=a_max, substeps=substeps, r_drone=r_drone, floor=floor, margin=margin,
                                     brake=brake, pairs=pairs)
    out = mu.copy()
    if c.shape[2] == 0:
        return out, np.zeros((b, n), dtype=bool)
    work = bound_actions(mu / a_max) * a_max  # a huge but finite μ keeps its direction, no overflow
    applied = clip_norm(work, a_max)  # what the dynamics integrate
    violation = (c - (normals * applied[:, :, None, :]).sum(axis=-1)).max(axis=2)  # -inf: no constraint
    hit = violation > 0.0
    if not hit.any():
        return out, hit
    rows_n, rows_c = normals[hit], c[hit]  # (R, K, 3), (R, K)
    keep = np.isfinite(rows_c).any(axis=0)  # constraints that bind somewhere in these rows
    rows_n, rows_c = rows_n[:, keep], rows_c[:, keep]
    x = project(work[hit], rows_n, rows_c, a_max, iterations)
    left = (rows_c - (rows_n * x[:, None, :]).sum(axis=-1)).max(axis=1)
    stuck = left > INFEASIBLE_TOL * a_max
    if stuck.any():
        x[stuck] = _brake_hard(rows_n[stuck], rows_c[stuck], a_max)
    out[hit] = x
    return out, hit


def filter_state(state, mu, safety: SafetyConfig | None = None):
    """:func:`safe_acceleration` of the followers of a :class:`vapf_env.core.State` with the
    dynamics and bodies of its config (dt, a_max, substeps, r_drone, floor) and ``safety``'s
    margin, brake, pairs and iterations (default :class:`SafetyConfig`). ``mu``: ``(B, N, 3)``
    [m/s²]. With ``safety.enabled`` False: (``mu`` as float64, no intervention)."""
    safety = SafetyConfig() if safety is None else safety
    if not isinstance(safety, SafetyConfig):
        raise TypeError(f"safety must be a vapf_env.config.SafetyConfig, got {type(safety).__name__}")
    if not safety.enabled:
        mu = _check("mu", mu, (state.num_envs, state.num_followers, 3))
        return mu, np.zeros((state.num_envs, state.num_followers), dtype=bool)
    c = state.config
    return safe_acceleration(state.pos, state.vel, mu, state.obstacle_center, state.obstacle_radius,
                             state.obstacle_height, state.obstacle_active, obstacle_vel=state.obstacle_vel, dt=c.dt,
                             a_max=c.a_max, substeps=c.substeps, r_drone=c.r_drone, floor=bool(c.floor),
                             margin=safety.margin, brake=safety.brake, pairs=safety.pairs,
                             iterations=safety.iterations)


class InterventionMonitor:
    """Intervention counts of a safety filter over B environments × N followers.

    ``record(intervened (B, N))`` once per step; :meth:`episode_rate` ``(B, N)`` is each
    follower's fraction of filtered steps in its current episode (0 before its first step),
    :attr:`rate` the fraction of all follower-steps recorded since construction;
    ``reset(mask (B,) or None)`` starts new episodes."""

    def __init__(self, num_envs: int, num_followers: int):
        self.count = np.zeros((num_envs, num_followers), dtype=np.int64)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.total_interventions = 0
        self.total_steps = 0

    def record(self, intervened, mask=None) -> None:
        """Count one step of ``intervened`` ``(B, N)``, only for the environments of ``mask`` ``(B,)``."""
        hit = np.asarray(intervened, dtype=bool)
        if mask is not None:
            hit = hit & np.asarray(mask, dtype=bool)[:, None]
        self.count += hit
        self.steps += 1 if mask is None else np.asarray(mask, dtype=np.int64)
        self.total_interventions += int(hit.sum())
        self.total_steps += hit.shape[1] * (hit.shape[0] if mask is None else int(np.count_nonzero(mask)))

    def episode_rate(self) -> np.ndarray:
        return self.count / np.maximum(self.steps, 1)[:, None]

    @property
    def rate(self) -> float:
        return self.total_interventions / self.total_steps if self.total_steps else 0.0

    def reset(self, mask=None) -> None:
        if mask is None:
            self.count[:] = 0
            self.steps[:] = 0
        else:
            self.count[mask] = 0
            self.steps[mask] = 0
