"""Uniform random follower actions with and without the safety filter (docs/residual-learning.md,
"Safety filter").

    python examples/safety_random_actions.py --scenario random --seeds 0-199
    python examples/safety_random_actions.py --scenario stop --seeds 0-49

Every follower's normalised action is drawn uniformly from [-1, 1]³ each step by one
``numpy.random.default_rng(--action-seed)`` for the whole batch (so a row depends on the seed
list, and a rerun is bit for bit). Prints vapf-eval's table for "random" and "random+safety".
"""

from __future__ import annotations

import argparse

import numpy as np

from vapf_env.config import SafetyConfig
from vapf_env.train.cli import parse_seeds
from vapf_env.train.eval import format_table, rollout


class UniformRandom:
    """``policy(state) -> (B, N, 3)`` uniform in [-1, 1] per component (leader: the composite law)."""

    leader_mode = "composite"

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, state):
        return self.rng.uniform(-1.0, 1.0, size=(state.num_envs, state.num_followers, 3))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="random")
    p.add_argument("--seeds", default="0-199")
    p.add_argument("--action-seed", type=int, default=0)
    args = p.parse_args()
    seeds = parse_seeds(args.seeds)
    rows = {}
    for name, safety in (("random", None), ("random+safety", SafetyConfig())):
        rows[name], _ = rollout(args.scenario, UniformRandom(args.action_seed), seeds, safety=safety)
        hit = sum(r["collisions"] > 0 for r in rows[name])
        print(f"{name}: {hit}/{len(seeds)} collision episodes", flush=True)
    print(format_table(args.scenario, rows))


if __name__ == "__main__":
    main()
