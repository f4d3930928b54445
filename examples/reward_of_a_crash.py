"""The env's shaped return of the expert against that of a formation that dives into the floor
(docs/residual-learning.md, "From scratch").

    python examples/reward_of_a_crash.py --scenario random --seeds 0-63
    python examples/reward_of_a_crash.py --scenario random --seeds 0-63 --env reward_collision=100
    python examples/reward_of_a_crash.py --policy composite --policy dive --policy residual:runs/x200000/scratch_ppo.zip

Each seed is one episode from its reset, run in one batched ``VecFormationEnv`` (plain mode, the
env's own reward, no residual term) with each ``--policy``: ``dive`` (every follower commands
a = (0, 0, −1) until the episode ends, on the floor) or a ``vapf-eval`` policy name (default:
``composite`` and ``dive``; a ``residual:PATH`` acts as it does in ``vapf-eval``, adding its
expert where it has one). Prints per policy the episodes, their mean length and collision rate, and the mean
over lanes (followers) of the undiscounted and the discounted (``--gamma``) return. Where the
dive's discounted return is the higher one, a learner that maximises it is paid for ending the
episode in a crash.
"""

from __future__ import annotations

import argparse

import numpy as np

from vapf_env.train.cli import parse_override, parse_seeds
from vapf_env.vec_env import VecFormationEnv


def first_episodes(policy: str, scenario: str, seeds: list[int], gamma: float, overrides: dict) -> dict:
    """Run one episode per seed (lane i: ``seeds[0] + i``, consecutive seeds) and return its
    ``episodes``, ``length`` (mean steps), ``collided`` (fraction), ``return`` and
    ``discounted`` (means over the follower lanes)."""
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise ValueError("--seeds must be one consecutive range (the env seeds lane i with seed + i)")
    from vapf_env.train.eval import make_policy

    actor = None if policy == "dive" else make_policy(policy)
    if actor is not None and hasattr(actor, "reset"):
        actor.reset()
    venv = VecFormationEnv(num_envs=len(seeds), scenario=scenario, seed=seeds[0], **overrides)
    venv.reset()
    b, n = venv.num_envs_core, venv.num_followers
    live = np.ones(b, dtype=bool)
    ret, disc, length, hit = np.zeros((b, n)), np.zeros((b, n)), np.zeros(b, dtype=int), np.zeros(b, dtype=bool)
    t = 0
    while live.any():
        if actor is not None:
            act = actor(venv.core.state)
        else:
            act = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (b, n, 3))
        _, rew, done, infos = venv.step(np.ascontiguousarray(act, dtype=np.float32).reshape(b * n, 3))
        rew = rew.reshape(b, n)
        ret[live] += rew[live]
        disc[live] += gamma ** t * rew[live]
        ended = done.reshape(b, n)[:, 0] & live
        for i in np.nonzero(ended)[0]:
            length[i] = infos[i * n]["episode"]["l"]
            hit[i] = infos[i * n]["metrics"]["collisions"] > 0
        live &= ~ended
        t += 1
    return {"episodes": b, "length": float(length.mean()), "collided": float(hit.mean()),
            "return": float(ret.mean()), "discounted": float(disc.mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="random")
    p.add_argument("--seeds", type=parse_seeds, default=list(range(64)))
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--policy", action="append", metavar="POLICY", help="dive or a vapf-eval policy (repeatable)")
    p.add_argument("--env", dest="overrides", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                   help="an EnvConfig option, gain or reward weight (repeatable)")
    args = p.parse_args(argv)
    if not 0 < args.gamma <= 1:
        p.error(f"--gamma must be in (0, 1], got {args.gamma}")
    overrides = dict(args.overrides)
    print(f"{args.scenario}, seeds {args.seeds[0]}-{args.seeds[-1]}, gamma {args.gamma}, env {overrides or 'defaults'}")
    names = args.policy or ["composite", "dive"]
    w = max(10, *map(len, names))
    print(f"{'policy':<{w}} {'episodes':>8} {'length':>8} {'collided':>9} {'return':>10} {'discounted':>11}")
    for policy in names:
        try:
            r = first_episodes(policy, args.scenario, args.seeds, args.gamma, overrides)
        except (ValueError, KeyError, FileNotFoundError) as exc:  # a bad policy, scenario, seed list or --env
            p.error(str(exc.args[0] if exc.args else exc))
        print(f"{policy:<{w}} {r['episodes']:>8} {r['length']:>8.1f} {r['collided']:>9.2f} {r['return']:>10.1f} "
              f"{r['discounted']:>11.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
