"""The hand-written residual teacher of the shipped model (numpy only: no SB3, no torch).

:class:`EdgeOnTeacher` acts like an expert (``vapf-eval --policy teacher:edge-on``) and labels
the states that ``vapf-train --bc-teacher edge-on`` clones into a residual policy
(:func:`agents.residual.behaviour_clone`; docs/residual-learning.md).
"""

from __future__ import annotations

import itertools

import numpy as np

from vapf_env.config import ResidualConfig
from vapf_env.metrics import formation_radius
from vapf_env.residual import apply_residual, expert_actions, resolve_residual, shape_residual

__all__ = ["EdgeOnTeacher", "TEACHERS"]


class EdgeOnTeacher:
    """A hand-written residual that turns the formation edge-on to its direction of travel.

    The formation error E (docs/metrics.md) leaves the template's orientation free, so the
    triangle may fly in any plane through the leader. This teacher steers it into the *vertical*
    plane that holds the leader's horizontal velocity: seen from the side it is a triangle, seen
    from ahead a vertical line of width 0. Every follower then passes a cylinder on the same side
    as the leader, at about the leader's clearance, which removes most of the "split" episodes (a
    cylinder passing between the followers' slots, which the composite expert's un-inflated leader
    causes) that dominate the composite's forest error.

    With u the unit horizontal leader velocity (+x when it is 0) and z the vertical, the slots are
    s_k = r (cos φ_k u + sin φ_k z), r the env's formation radius
    (:func:`vapf_env.metrics.formation_radius`), φ_k = ``apex`` + 360°·k/N (``apex`` 0: one follower ahead
    of the leader at its height). Follower n takes slot π(n), the assignment that minimises
    Σ_n |p_n − p_l − s_π(n)|² (all N! of them; :attr:`TIE_BREAK` · Σ_n lateral_n · z(s_π(n)) is
    subtracted so that mirror-image followers, as at the start, are told apart by which side of
    the leader they are on rather than by their index). The correction [m/s²] is

        μ_n = μ_c + w_v (m_n − mean_n m_n),   m_n = k_s (p_l + s_π(n) − p_n) + k_sd (v_l − v_n),

    with μ_c = k_c (p_l − c) + k_cd (v_l − v̄) the common-mode centroid PD (c and v̄ the followers'
    mean position and velocity) and w_v = clip(|v_l,xy| / ``v_min``, 0, 1), so that a leader at
    rest (at the start, at the goal, where its heading is noise) does not spin the formation.
    The raw residual is ``clip(μ_n / (scale · a_max), -1, 1)`` (:meth:`raw_residual`); the
    applied action adds it to the expert's as every residual adapter does, with the scale and
    clearance fade of :attr:`residual` (:func:`vapf_env.residual.apply_residual`). Every input of
    the raw residual is in a follower's residual observation (``own_velocity``,
    ``leader_rel_position``, ``leader_rel_velocity``, ``others``), so a policy can represent it;
    an env with the same :class:`~vapf_env.config.ResidualConfig` applies the fade.

    Args:
        ks, ksd: slot gain k_s [1/s²] and damping k_sd [1/s] (>= 0).
        apex: angle of the first slot in the edge-on plane [deg].
        v_min: leader speed [m/s] under which the shape part fades out (>= 0).
        kc, kcd: centroid gain k_c [1/s²] and damping k_cd [1/s] (>= 0).
        residual: the :class:`~vapf_env.config.ResidualConfig` (default: the shipped recipe).
        expert: the expert it corrects (default: :class:`agents.CompositeVAPF` with the env's gains).

    The defaults (k_s 8 s⁻², k_sd 5 s⁻¹, apex 0°, gate 1.5, scale 0.8) came from a small grid on
    forest seeds 0-19, 2000-2059, 3000-3059, ``paper`` and ``random`` 0-59
    (docs/residual-learning.md). Needs N <= 3 (a planar template).

    ``teacher(state)`` gives the applied actions ``(B, N, 3)``;
    ``teacher.shaped_residual(state)`` the faded residual in [-1, 1].
    """

    leader_mode = "composite"
    #: weight (dimensionless) of the geometric tie-break in the slot assignment's cost
    TIE_BREAK = 1e-3

    def __init__(self, ks: float = 8.0, ksd: float = 5.0, apex: float = 0.0, v_min: float = 0.2, kc: float = 8.0,
                 kcd: float = 6.0, residual: ResidualConfig | None = None, expert=None):
        for name, v in (("ks", ks), ("ksd", ksd), ("v_min", v_min), ("kc", kc), ("kcd", kcd)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"EdgeOnTeacher: {name} must be finite and >= 0, got {v!r}")
        if not np.isfinite(apex):
            raise ValueError(f"EdgeOnTeacher: apex must be finite (degrees), got {apex!r}")
        self.ks, self.ksd, self.apex, self.v_min = float(ks), float(ksd), float(apex), float(v_min)
        self.kc, self.kcd = float(kc), float(kcd)
        self.residual = resolve_residual(residual)
        if expert is None:
            from vapf_env.agents import make_expert

            expert = make_expert("composite")
        self.expert = expert
        self.leader_mode = getattr(expert, "leader_mode", "composite")

    def __repr__(self) -> str:
        return (f"EdgeOnTeacher(ks={self.ks}, ksd={self.ksd}, apex={self.apex}, v_min={self.v_min}, "
                f"kc={self.kc}, kcd={self.kcd}, residual={self.residual!r})")

    def reset(self) -> None:
        if hasattr(self.expert, "reset"):
            self.expert.reset()

    def slots(self, state) -> np.ndarray:
        """Each follower's edge-on slot relative to the leader ``(B, N, 3)`` [m]."""
        b, n = state.num_envs, state.num_followers
        if n > 3:
            raise ValueError(f"EdgeOnTeacher needs a planar template (N <= 3 followers), got N = {n}")
        u = state.leader_vel.copy()
        u[:, 2] = 0.0
        length = np.sqrt((u * u).sum(axis=1, keepdims=True))
        u = np.where(length > 1e-9, u / np.where(length > 1e-9, length, 1.0), np.array([1.0, 0.0, 0.0]))
        phi = np.radians(self.apex) + 2.0 * np.pi * np.arange(n) / n
        up = np.array([0.0, 0.0, 1.0])
        slot = formation_radius(n, state.config) * (np.cos(phi)[None, :, None] * u[:, None, :]
                                         + np.sin(phi)[None, :, None] * up[None, None, :])  # (B, N, 3)
        perms = np.array(list(itertools.permutations(range(n))))  # (P, N): follower i -> slot perms[p, i]
        rel = state.pos - state.leader_pos[:, None, :]
        cand = slot[:, perms]  # (B, P, N, 3)
        cost = ((rel[:, None] - cand) ** 2).sum(axis=(2, 3))  # (B, P)
        # ties (the symmetric start: two followers mirror images across the plane) are broken by
        # geometry, not by follower index, so that one follower's observation decides its slot:
        # a follower to the left of the leader's velocity prefers a higher slot
        left = np.stack([-u[:, 1], u[:, 0], np.zeros(b)], axis=1)
        lat = (rel * left[:, None, :]).sum(axis=2)  # (B, N)
        cost = cost - self.TIE_BREAK * (lat[:, None, :] * cand[..., 2]).sum(axis=2)
        best = perms[np.argmin(cost, axis=1)]  # (B, N)
        return np.take_along_axis(slot, best[:, :, None], axis=1)

    def accel(self, state) -> np.ndarray:
        """The correction μ ``(B, N, 3)`` [m/s²], before the clip and the fade."""
        rel = state.pos - state.leader_pos[:, None, :]
        m = self.ks * (self.slots(state) - rel) + self.ksd * (state.leader_vel[:, None, :] - state.vel)
        speed = np.sqrt((state.leader_vel[:, :2] ** 2).sum(axis=1))
        w = np.clip(speed / self.v_min, 0.0, 1.0) if self.v_min > 0 else (speed > 0).astype(float)
        common = (self.kc * (state.leader_pos - state.pos.mean(axis=1))
                  + self.kcd * (state.leader_vel - state.vel.mean(axis=1)))  # (B, 3): the centroid PD
        centroid = np.broadcast_to(common[:, None, :], state.pos.shape).copy()
        return centroid + w[:, None, None] * (m - m.mean(axis=1, keepdims=True))

    def raw_residual(self, state) -> np.ndarray:
        """``clip(μ / (scale · a_max), -1, 1)`` ``(B, N, 3)``, without the fade."""
        return np.clip(self.accel(state) / (self.residual.scale * state.config.a_max), -1.0, 1.0)

    def shaped_residual(self, state) -> np.ndarray:
        """The raw residual with the clearance fade of :attr:`residual` ``(B, N, 3)`` in [-1, 1]."""
        return shape_residual(self.residual, self.raw_residual(state), state)

    def __call__(self, state) -> np.ndarray:
        """Applied normalised follower actions ``(B, N, 3)``: the expert plus the residual."""
        return apply_residual(self.residual, expert_actions(self.expert, state), self.raw_residual(state), state)


#: teachers of ``vapf-train --bc-teacher`` and ``vapf-eval --policy teacher:NAME``
TEACHERS = {"edge-on": EdgeOnTeacher}
