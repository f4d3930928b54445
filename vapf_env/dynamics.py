"""Drone dynamics (paper eqs. 1-6): the feedback-linearised double integrator and the
mapping of the virtual acceleration μ to thrust, lift and bank angle."""

from __future__ import annotations

import numpy as np

from .laws import clip_norm, norm

__all__ = ["integrate", "flight_angles", "aircraft_mapping", "flight_and_aircraft"]


def integrate(p, v, mu, *, dt: float, a_max: float, v_max: float, substeps: int = 1):
    """Semi-implicit Euler for ẍ = μ with norm limits.

    μ is norm-clipped to ``a_max`` [m/s²]; after each velocity update the speed is
    norm-clipped to ``v_max`` [m/s]; the position then moves with the new velocity.

    Args: p, v, mu: ``(..., 3)``. Returns: (p, v, clipped μ), each ``(..., 3)``.
    """
    mu = clip_norm(mu, a_max)
    h = dt / substeps
    for _ in range(substeps):
        v = clip_norm(v + mu * h, v_max)
        p = p + v * h
    return p, v, mu


def flight_angles(v):
    """Flight-path angle α and heading β from the velocity ``(..., 3)`` [rad].
    Both are 0 where the speed is below 1e-6 m/s."""
    speed = norm(v)
    still = speed < 1e-6
    horiz = np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)
    alpha = np.where(still, 0.0, np.arctan2(v[..., 2], horiz))
    beta = np.where(still, 0.0, np.arctan2(v[..., 1], v[..., 0]))
    return alpha, beta, speed


def aircraft_mapping(v, mu, *, mass: float = 1.0, gravity: float = 9.81, drag_coeff: float = 0.05):
    """Map μ ``(..., 3)`` to bank angle δ [rad], lift L [N] and thrust T [N] (paper eqs. 4-6).

    Reported for feasibility checks only; the simulation integrates μ directly.
    The bank angle is ``atan2`` of the paper's fraction (identical where its denominator is
    positive, and keeps L ≥ 0 otherwise). The thrust uses the component of μ + g along the
    velocity, ``T = m[(μ_z + g) sin α + (μ_x cos β + μ_y sin β) cos α] + D``: the paper prints
    a minus sign before the second term, which would make thrust fall as forward acceleration
    grows (docs/design.md lists this deviation from the paper).
    """
    alpha, beta, speed = flight_angles(v)
    ca, sa, cb, sb = np.cos(alpha), np.sin(alpha), np.cos(beta), np.sin(beta)
    mx, my, mz = mu[..., 0], mu[..., 1], mu[..., 2]
    along_h = mx * cb + my * sb
    lateral = my * cb - mx * sb
    normal = (mz + gravity) * ca - along_h * sa
    bank = np.arctan2(lateral, normal)
    lift = mass * np.sqrt(lateral**2 + normal**2)
    drag = drag_coeff * speed**2
    thrust = mass * ((mz + gravity) * sa + along_h * ca) + drag
    return {"alpha": alpha, "beta": beta, "bank": bank, "lift": lift, "thrust": thrust}


def flight_and_aircraft(v, mu, *, mass: float = 1.0, gravity: float = 9.81, drag_coeff: float = 0.05):
    """(alpha, beta, speed) of :func:`flight_angles` and the dict of :func:`aircraft_mapping`.
    ``v`` [m/s], ``mu`` [m/s²]: ``(..., 3)`` of the same shape; angles [rad], speed [m/s]."""
    air = aircraft_mapping(v, mu, mass=mass, gravity=gravity, drag_coeff=drag_coeff)
    return air["alpha"], air["beta"], norm(v), air
