"""Exact physical geometry: distances and collision tests of sphere drones against
upright cylinders, the floor and each other (the numpy reference; shapes as in
:mod:`vapf_env.laws`, lengths in m)."""

from __future__ import annotations

import numpy as np

__all__ = ["cylinder_distance", "cylinder_normal", "pair_distances", "collisions"]


def cylinder_distance(p, center, radius, height):
    """Signed Euclidean distance from points to solid upright cylinders.

    Args:
        p: ``(B, A, 3)`` points [m].
        center: ``(B, M, 3)`` cylinder centres at mid-height; radius, height: ``(B, M)``.
    Returns: ``(B, A, M)`` distance [m], negative inside the cylinder.
    """
    # in-place form of: radial = |d_xy| - r, vertical = |dz| - h/2,
    # outside = sqrt(max(radial, 0)² + max(vertical, 0)²), inside = min(max(radial, vertical), 0),
    # with the same operations in the same order (bit-identical), fewer temporaries
    radial = p[:, :, None, 0] - center[:, None, :, 0]
    dy = p[:, :, None, 1] - center[:, None, :, 1]
    vertical = p[:, :, None, 2] - center[:, None, :, 2]
    radial *= radial
    dy *= dy
    radial += dy
    np.sqrt(radial, out=radial)
    radial -= radius[:, None, :]
    np.abs(vertical, out=vertical)
    vertical -= 0.5 * height[:, None, :]
    inside = np.maximum(radial, vertical, out=dy)
    np.minimum(inside, 0.0, out=inside)
    np.maximum(radial, 0.0, out=radial)
    radial *= radial
    np.maximum(vertical, 0.0, out=vertical)
    vertical *= vertical
    radial += vertical
    np.sqrt(radial, out=radial)
    radial += inside
    return radial


def cylinder_normal(p, center, radius, height):
    """Outward unit normals of :func:`cylinder_distance`: its gradient in ``p``.

    Outside, the unit vector from the nearest surface point to ``p`` (radial on the side, ±z
    over the caps, between the two at the rim); inside or on the surface, the normal of the nearest
    face (radial where the side is nearer, ±z otherwise). On the axis the radial direction is +x
    and at mid-height ±z is +z (conventions; any unit vector is a subgradient there).

    Args: as :func:`cylinder_distance`. Returns: ``(B, A, M, 3)`` unit vectors.
    """
    rel = p[:, :, None, :] - center[:, None, :, :]  # (B, A, M, 3)
    rho = np.sqrt(rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1])
    on_axis = rho <= 0.0
    safe = np.where(on_axis, 1.0, rho)
    ex = np.where(on_axis, 1.0, rel[..., 0] / safe)
    ey = np.where(on_axis, 0.0, rel[..., 1] / safe)
    sz = np.where(rel[..., 2] < 0.0, -1.0, 1.0)
    radial = rho - radius[:, None, :]
    vertical = np.abs(rel[..., 2]) - 0.5 * height[:, None, :]
    outside = np.maximum(radial, vertical) > 0.0
    gr = np.where(outside, np.maximum(radial, 0.0), (radial >= vertical).astype(float))
    gz = np.where(outside, np.maximum(vertical, 0.0), (radial < vertical).astype(float))
    length = np.sqrt(gr * gr + gz * gz)
    gr, gz = gr / length, gz / length
    return np.stack([gr * ex, gr * ey, gz * sz], axis=-1)


def pair_distances(p):
    """Centre distances between all pairs ``i < j``. ``(B, N, 3) -> (B, N(N-1)/2)``."""
    n = p.shape[1]
    i, j = np.triu_indices(n, k=1)
    d = p[:, i, :] - p[:, j, :]
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def collisions(p, center, radius, height, active, *, r_drone: float, floor: bool):
    """Physical collision tests of sphere drones of radius ``r_drone``.

    Returns (hit ``(B,)`` any penetration, obstacle clearance ``(B, N, M)`` = distance to the
    cylinder minus r_drone (inf for inactive obstacles), pair distances ``(B, P)``).
    A drone penetrates a cylinder when its centre is closer than r_drone to it, the floor when
    z < r_drone, and another drone when the centres are closer than 2·r_drone.
    """
    dist = cylinder_distance(p, center, radius, height)
    dist -= r_drone
    np.copyto(dist, np.inf, where=~active[:, None, :])
    hit = (dist < 0).any(axis=(1, 2)) if dist.size else np.zeros(p.shape[0], dtype=bool)
    if floor:
        hit |= (p[..., 2] < r_drone).any(axis=1)
    pairs = pair_distances(p)
    if pairs.size:
        hit |= (pairs < 2.0 * r_drone).any(axis=1)
    return hit, dist, pairs
