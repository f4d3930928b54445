"""A hand-written residual on top of the composite expert, as a probe of issue 4's target.

Not a learned policy: ``SlotPD`` adds ``scale · clip(a)`` to the composite VAPF's action, with

    a = (k_ff · μ_l + g · (k_p · (slot − p) + k_d · (v_l − v))) / (scale · a_max)

per follower, where ``slot − p`` is the follower's slot error
(:func:`vapf_env.observation.slot_errors`: the best-fit template slot that attains the formation
error E, minus its position), ``v_l`` the leader's velocity and μ_l the leader's acceleration
(the core's leader law, norm-clipped to a_max: :func:`vapf_env.observation.leader_accels` · a_max),
a feed-forward of the leader's manoeuvres. With ``gate`` > 0, g switches the slot PD off (g = 0)
for a follower while it or the leader is within normalised clearance ``gate`` of an active
obstacle (else g = 1; the feed-forward is never gated). It shows what a simple feedback residual of the size the
trained ones have (``--scale``) can do to E::

    python -m train.slot_pd_probe --kp 4 --kd 3 --scale 0.3 --seeds 0-19

prints composite and SlotPD side by side on ``forest`` (the given seeds) and ``paper``.
"""

from __future__ import annotations

import argparse

import numpy as np

from agents import CompositeVAPF
from vapf_env import laws
from vapf_env.observation import leader_accels, slot_errors

__all__ = ["SlotPD", "main"]


class SlotPD:
    """Composite VAPF plus the slot PD correction (see the module docstring)."""

    leader_mode = "composite"

    def __init__(self, kp: float, kd: float, scale: float = 0.3, gate: float = 0.0, ff: float = 0.0):
        for name, v in (("kp", kp), ("kd", kd), ("gate", gate), ("ff", ff)):
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"SlotPD: {name} must be finite and >= 0, got {v!r}")
        if not (np.isfinite(scale) and 0 < scale <= 1):
            raise ValueError(f"SlotPD: scale must be in (0, 1], got {scale!r}")
        self.kp, self.kd, self.scale, self.gate, self.ff = float(kp), float(kd), float(scale), float(gate), float(ff)
        self.expert = CompositeVAPF()

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, state) -> np.ndarray:
        """Normalised follower actions ``(B, N, 3)``."""
        action = np.asarray(self.expert(state), dtype=float)
        acc = self.kp * slot_errors(state) + self.kd * (state.leader_vel[:, None] - state.vel)
        if self.gate > 0:
            field = state.obstacle_field()
            agents = np.concatenate([state.pos, state.leader_pos[:, None]], axis=1)
            _, delta, _ = laws.clearance(agents, field)
            near = (field.active[:, None, :] & (delta < self.gate)).any(axis=2)  # (B, N + 1)
            acc = acc * (~near[:, :-1] & ~near[:, -1:])[..., None]
        if self.ff > 0:
            acc = acc + (self.ff * state.config.a_max) * leader_accels(state)[:, None, :]
        residual = np.clip(acc / (self.scale * state.config.a_max), -1.0, 1.0)
        return np.clip(action + self.scale * residual, -1.0, 1.0)


def _summary(rows: list[dict]) -> str:
    mean = lambda k: float(np.mean([r[k] for r in rows]))  # noqa: E731
    total = lambda k: int(np.sum([r[k] for r in rows]))  # noqa: E731
    return (f"E {mean('formation_error_mean'):.3f}  path {mean('path_length'):.2f} m  collisions "
            f"{total('collisions')}  local minima {total('local_minima')}  success {mean('success'):.2f}")


def main(argv=None) -> int:
    from train.eval import parse_seeds, rollout

    p = argparse.ArgumentParser(prog="python -m train.slot_pd_probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--kp", type=float, default=4.0, help="slot gain [1/s²]")
    p.add_argument("--kd", type=float, default=3.0, help="gain on the velocity relative to the leader [1/s]")
    p.add_argument("--scale", type=float, default=0.3, help="residual scale (as vapf-train --scale)")
    p.add_argument("--gate", type=float, default=0.0, help="slot PD off within this normalised clearance (0: never)")
    p.add_argument("--ff", type=float, default=0.0, help="gain on the leader's acceleration (feed-forward)")
    p.add_argument("--seeds", default="0-19", help="forest seeds")
    args = p.parse_args(argv)
    for scenario, seeds in (("forest", parse_seeds(args.seeds)), ("paper", [0])):
        for name, policy in (("composite", CompositeVAPF()), ("slot PD", SlotPD(args.kp, args.kd, args.scale,
                                                                                  args.gate, args.ff))):
            rows, _ = rollout(scenario, policy, seeds)
            print(f"{scenario:<7} {name:<10} {_summary(rows)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
