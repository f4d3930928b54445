"""Several training seeds of one recipe, scored on held-out episodes: the seed table.

One training seed is one run; a table built from one run cannot say whether a difference between
two recipes is larger than what a new seed would change. This reads a ``vapf-eval --json`` file in
which each policy is one trained checkpoint (or a deterministic policy such as the expert, which is
one run), puts the checkpoints into labelled groups (``--group LABEL=PATTERN``, an ``fnmatch``
pattern over the policy names), and prints per scenario and group:

- for the formation error and the path: the median over runs of the run's episode mean, its min and
  max (the spread across training seeds), and the interquartile mean (IQM) of all run x episode
  values with a 95 % bootstrap confidence interval;
- for the safety counts: collision episodes, stall events (``local_minima``) and successes per run,
  as the median and the [min, max] over runs.

The IQM is the mean of the middle 50 % (``scipy.stats.trim_mean(x, 0.25)``), as in rliable
(Agarwal et al., 2021). The interval is a percentile bootstrap that resamples both sources of
chance: the evaluation episodes and the runs, each with replacement. Unlike rliable's stratified
bootstrap, which draws the runs again for each task, a run is drawn whole: a training seed acts on
every episode alike, and drawing it per episode would average its effect away. A deterministic
policy (one run) so gets the interval of its episodes alone. The bootstrap has its own seeded
Generator: the same file gives the same table. Example::

    vapf-eval --scenario forest --seeds 0-99 --json f.json --no-progress \\
        --policy composite,residual:runs/s1/bc/residual_ppo.zip,residual:runs/s2/bc/residual_ppo.zip
    python -m vapf_env.train.seeds f.json --group expert=composite --group bc='residual:*/bc/*'
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["iqm", "bootstrap_ci", "score_matrix", "seed_table", "format_seed_table", "main"]

#: metrics summarised by IQM and a bootstrap interval (lower is better for both)
CONTINUOUS = ("formation_error_mean", "path_length")
#: per-run counts: collision episodes, stall events, successful episodes
COUNTS = ("collision_episodes", "local_minima", "success")


def iqm(values) -> float:
    """The interquartile mean of ``values`` (any shape, flattened): the mean of the middle 50 %."""
    from scipy.stats import trim_mean

    x = np.asarray(values, dtype=float).ravel()
    if x.size == 0:
        raise ValueError("iqm of no values")
    return float(trim_mean(x, 0.25))


def bootstrap_ci(scores, statistic=iqm, reps: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic`` over a ``(runs, episodes)`` score matrix.

    Each replicate draws the episodes (columns) and the runs (whole rows) with replacement.
    Returns ``(low, high)``."""
    m = np.asarray(scores, dtype=float)
    if m.ndim != 2 or m.size == 0:
        raise ValueError(f"scores must be a non-empty (runs, episodes) matrix, got shape {m.shape}")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    if int(reps) < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    runs, eps = m.shape
    rng = np.random.default_rng(seed)
    stats = np.empty(reps)
    for k in range(reps):
        cols = rng.integers(0, eps, size=eps)
        rows = rng.integers(0, runs, size=runs)
        stats[k] = statistic(m[np.ix_(rows, cols)])
    a = (1 - level) / 2
    return float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


def _value(rec: dict, metric: str) -> float:
    if metric == "collision_episodes":
        return float(float(rec["collisions"]) > 0)
    v = rec[metric]
    return math.nan if v is None else float(v)


def score_matrix(records: list[dict], scenario: str, policies: Sequence[str], metric: str) -> np.ndarray:
    """``(runs, episodes)``: ``metric`` of each policy (a run) on the episode seeds all of them ran."""
    by = {p: {} for p in policies}
    for r in records:
        if r["scenario"] == scenario and r["policy"] in by:
            by[r["policy"]][int(r["seed"])] = _value(r, metric)
    seeds = sorted(set.intersection(*(set(d) for d in by.values()))) if by else []
    if not seeds:
        raise ValueError(f"{scenario}: the policies {list(policies)} share no episode seeds")
    return np.array([[by[p][s] for s in seeds] for p in policies])


def seed_table(records: list[dict], groups: dict[str, str], reps: int = 2000, seed: int = 0) -> dict:
    """``{scenario: {label: {"runs", "episodes", metric: {...}}}}`` for the ``groups``
    (label -> fnmatch pattern over policy names); see the module docstring for the fields."""
    for r in records:
        for key in ("scenario", "policy", "seed", "collisions", *CONTINUOUS, "local_minima", "success"):
            if key not in r:
                raise ValueError(f"record {r!r} has no field {key!r} (a vapf-eval --json file?)")
    names = sorted({r["policy"] for r in records})
    members = {}
    for label, pattern in groups.items():
        members[label] = [p for p in names if fnmatch.fnmatchcase(p, pattern)]
        if not members[label]:
            raise ValueError(f"--group {label}={pattern}: matches none of the policies {names}")
    out: dict = {}
    for scn in dict.fromkeys(r["scenario"] for r in records):
        ran = {r["policy"] for r in records if r["scenario"] == scn}
        table = {}
        for label, pols in members.items():
            pols = [p for p in pols if p in ran]
            if not pols:
                continue
            row: dict = {"runs": len(pols)}
            for metric in CONTINUOUS:
                m = score_matrix(records, scn, pols, metric)
                m = m[:, np.isfinite(m).all(axis=0)]
                if m.size == 0:
                    continue
                per_run = m.mean(axis=1)
                lo, hi = bootstrap_ci(m, reps=reps, seed=seed)
                row["episodes"] = m.shape[1]
                row[metric] = {"per_run": per_run.tolist(), "median": float(np.median(per_run)),
                               "min": float(per_run.min()), "max": float(per_run.max()), "iqm": iqm(m),
                               "ci": [lo, hi]}
            for metric in COUNTS:
                per_run = score_matrix(records, scn, pols, metric).sum(axis=1)
                row[metric] = {"per_run": per_run.tolist(), "median": float(np.median(per_run)),
                               "min": float(per_run.min()), "max": float(per_run.max())}
            table[label] = row
        out[scn] = table
    return out


def _spread(d: dict, fmt: str) -> str:
    if d["min"] == d["max"]:
        return format(d["median"], fmt)
    return f"{d['median']:{fmt}} [{d['min']:{fmt}}, {d['max']:{fmt}}]"


def format_seed_table(table: dict) -> str:
    """Markdown, one table per scenario."""
    lines = []
    for scn, rows in table.items():
        lines += [f"### {Path(scn).stem}", "",
                  "| policy | runs | episodes | E (m): median [min, max] | E IQM [95 % CI] "
                  "| path (m): median [min, max] | path IQM [95 % CI] "
                  "| collision episodes | stall events | successes |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for label, r in rows.items():
            cells = [label, str(r["runs"]), str(r.get("episodes", "-"))]
            for metric in CONTINUOUS:
                d = r.get(metric)
                if d is None:
                    cells += ["-", "-"]
                    continue
                cells += [_spread(d, ".3f" if metric == "formation_error_mean" else ".2f"),
                          f"{d['iqm']:.3f} [{d['ci'][0]:.3f}, {d['ci'][1]:.3f}]" if metric == "formation_error_mean"
                          else f"{d['iqm']:.2f} [{d['ci'][0]:.2f}, {d['ci'][1]:.2f}]"]
            cells += [_spread(r[m], ".0f") for m in COUNTS]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vapf_env.train.seeds", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("json", nargs="+", type=Path, help="vapf-eval --json files (their records are joined)")
    p.add_argument("--group", action="append", required=True, metavar="LABEL=PATTERN",
                   help="a group of runs: the policies whose names match the fnmatch PATTERN (repeatable)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates (default 2000)")
    p.add_argument("--out", type=Path, help="also write the table as JSON here")
    args = p.parse_args(argv)
    groups = {}
    for g in args.group:
        label, sep, pattern = g.partition("=")
        if not sep or not label or not pattern:
            p.error(f"--group {g!r}: expected LABEL=PATTERN")
        groups[label] = pattern
    records = []
    for path in args.json:
        try:
            records += json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            p.error(f"{path}: {exc}")
    try:
        table = seed_table(records, groups, reps=args.reps)
    except ValueError as exc:
        p.error(str(exc))
    print(format_seed_table(table))
    if args.out is not None:
        args.out.write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
