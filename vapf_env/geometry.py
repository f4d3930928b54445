"""Exact physical geometry: distances and collision tests of sphere drones against
upright cylinders, the floor and each other (the numpy reference; shapes as in
:mod:`vapf_env.laws`, lengths in m)."""

from __future__ import annotations

import numpy as np

__all__ = ["cylinder_distance", "pair_distances", "collisions"]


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
