"""Per-seed comparison of two policies from a ``vapf-eval --json`` file.

A mean over seeds can hide how a change acts: on ``forest`` a few episodes in which the formation
splits around a cylinder (E > 0.5 m) dominate the mean. This prints, per scenario, the mean of
``--metric`` for both policies, the median of the per-seed ratio B / A, the share of seeds on
which B is lower, and how many seeds exceed ``--high``::

    vapf-eval --scenario forest --policy composite,residual:models/residual_ppo.zip --seeds 2000-2099 \\
        --json f.json
    python -m vapf_env.train.compare f.json composite residual:models/residual_ppo.zip
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

__all__ = ["compare", "main"]


def compare(records: list[dict], a: str, b: str, metric: str = "formation_error_mean",
            high: float = 0.5) -> dict[str, dict]:
    """``{scenario: {"seeds", "mean_a", "mean_b", "median_ratio", "share_lower", "high_a", "high_b"}}``
    over the seeds that both policies ran (NaN values of ``metric`` are left out)."""
    by: dict[tuple[str, str], dict[int, float]] = {}
    for r in records:
        for key in ("scenario", "policy", "seed", metric):
            if key not in r:
                raise ValueError(f"record {r!r} has no field {key!r} (a vapf-eval --json file?)")
        v = r[metric]
        if v is not None and math.isfinite(float(v)):
            by.setdefault((r["scenario"], r["policy"]), {})[int(r["seed"])] = float(v)
    policies = {p for _, p in by}
    for p in (a, b):
        if p not in policies:
            raise ValueError(f"policy {p!r} is not in the records; they hold {sorted(policies)}")
    out = {}
    for scn in sorted({s for s, _ in by}):
        ra, rb = by.get((scn, a), {}), by.get((scn, b), {})
        seeds = sorted(set(ra) & set(rb))
        if not seeds:
            continue
        va, vb = np.array([ra[s] for s in seeds]), np.array([rb[s] for s in seeds])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(va != 0, vb / va, np.nan)
        out[scn] = {"seeds": len(seeds), "mean_a": float(va.mean()), "mean_b": float(vb.mean()),
                    "median_ratio": float(np.nanmedian(ratio)) if np.isfinite(ratio).any() else float("nan"),
                    "share_lower": float(np.mean(vb < va)), "high_a": int(np.sum(va > high)),
                    "high_b": int(np.sum(vb > high))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m vapf_env.train.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("json", type=Path, help="a vapf-eval --json file")
    p.add_argument("a", help="reference policy name as vapf-eval prints it (e.g. composite)")
    p.add_argument("b", help="the other policy")
    p.add_argument("--metric", default="formation_error_mean")
    p.add_argument("--high", type=float, default=0.5, help="count seeds whose metric exceeds this")
    args = p.parse_args(argv)
    try:
        records = json.loads(args.json.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        p.error(f"{args.json}: {exc}")
    try:
        table = compare(records, args.a, args.b, args.metric, args.high)
    except ValueError as exc:
        p.error(str(exc))
    for scn, t in table.items():
        print(f"{scn}: {t['seeds']} seeds, {args.metric} {t['mean_a']:.3f} -> {t['mean_b']:.3f} "
              f"({t['mean_b'] / t['mean_a'] - 1:+.0%} of the mean), median per-seed ratio {t['median_ratio']:.2f}, "
              f"lower on {t['share_lower']:.0%} of seeds, seeds above {args.high:g}: {t['high_a']} -> {t['high_b']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
