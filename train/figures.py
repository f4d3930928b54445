"""The residual's figures for docs/: learning curves of several training seeds, a per-episode
scatter of a policy's formation error against the expert's, and the trajectories of two policies
on one episode, side by side. Every figure is drawn from files a run wrote (``eval.json`` of
``vapf-train``, a ``vapf-eval --json`` file) or from a fresh rollout; nothing is typed in.

    python -m vapf_env.train.figures curves OUT.png RUN_DIR [RUN_DIR ...]
    python -m vapf_env.train.figures scatter OUT.png EVAL.json [EVAL.json ...] --scenario forest --expert composite \\
        --group 'residual:*/best/*'
    python -m vapf_env.train.figures traces OUT.png --scenario forest --seed 7 \\
        --policy composite --policy residual:models/residual_ppo.zip
"""

from __future__ import annotations

import argparse
import fnmatch
import io
import itertools
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["plot_seed_curves", "plot_seed_scatter", "plot_traces", "main"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    from vapf_env.agents.checkpoint import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, dpi=100, format="png")
    _plt().close(fig)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, buf.getvalue())


def _history(run_dir) -> tuple[list[dict], bool]:
    """(the run's eval.json records, whether it is a residual run: its t = 0 record is the expert)."""
    f = Path(run_dir) / "eval.json"
    try:
        hist = json.loads(f.read_text())
        residual = bool(json.loads((Path(run_dir) / "config.json").read_text()).get("residual", True))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{f}: not a vapf-train run directory ({exc})") from None
    return hist, residual


#: eval.json fields that are fractions of the eval episodes (never drawn on a log axis)
FRACTIONS = ("success", "collisions")


def plot_seed_curves(run_dirs: Sequence[str | Path], path: str | Path, metric: "str | Sequence[str]" = "formation_error_mean",
                     expert_from: Sequence[str | Path] = (), log: bool = False) -> Path:
    """``metric`` (one eval.json field, or several: one row each) on the runs' eval seeds
    (``--eval-seeds``) against timesteps, one thin line per run (its ``eval.json``) and scenario,
    and the median over runs as a thick line. The expert's level is a dashed line: the t = 0 record
    of the residual runs (the zero residual is the expert) among ``run_dirs`` and ``expert_from``
    (residual runs on the same eval seeds, for runs from scratch, whose t = 0 record is their
    untrained policy). ``log``: a logarithmic y axis, except for the fractions of :data:`FRACTIONS`
    (``collisions``: the fraction of eval episodes with a collision). A field that the records lack
    raises ``ValueError`` naming it."""
    plt = _plt()
    metrics = [metric] if isinstance(metric, str) else list(metric)
    if not metrics:
        raise ValueError("plot_seed_curves: no metric to draw")
    hists, reference = [], []
    for d in run_dirs:
        hist, residual = _history(d)
        hists.append((Path(d).name, hist, residual))
    for d in expert_from:
        hist, residual = _history(d)
        if not residual:
            raise ValueError(f"--expert-from {d}: a run from scratch (its t = 0 record is not the expert)")
        reference.append(hist)
    scenarios = sorted({h["scenario"] for _, hs, _r in hists for h in hs})
    for m in metrics:
        missing = [name for name, hs, _r in hists if any(m not in h for h in hs)]
        if missing:
            raise ValueError(f"metric {m!r} is not in the eval.json of {missing}")
    fig, axes = plt.subplots(len(metrics), len(scenarios), figsize=(5.5 * len(scenarios), 4 * len(metrics)),
                             squeeze=False)
    for (row, metric), (col, scn) in itertools.product(enumerate(metrics), enumerate(scenarios)):
        ax = axes[row][col]
        curves, expert = [], []
        for hs in reference:
            expert += [h[metric] for h in hs if h["scenario"] == scn and h.get("phase") == "expert"]
        for name, hs, residual in hists:
            rows = [h for h in hs if h["scenario"] == scn]
            if residual:
                expert += [h[metric] for h in rows if h.get("phase") == "expert"]
                rows = [h for h in rows if h.get("phase") != "expert"]
            x = np.array([h["timesteps"] for h in rows])
            y = np.array([h[metric] for h in rows])
            ax.plot(x, y, "-", lw=0.8, alpha=0.6, label=name)
            curves.append((x, y))
        if curves and all(len(c[0]) == len(curves[0][0]) and np.array_equal(c[0], curves[0][0]) for c in curves):
            ax.plot(curves[0][0], np.median([c[1] for c in curves], axis=0), "k-", lw=2.2, label="median")
        if expert:
            ax.axhline(float(np.median(expert)), color="r", ls="--", lw=1.2, label="expert")
        ax.set_title(scn)
        ax.set_xlabel("PPO timesteps (lane-steps; 0: after BC, or untrained)")
        ax.set_ylabel(f"{metric} on the run's eval seeds")
        if log and metric not in FRACTIONS:
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_seed_scatter(records: list[dict], path: str | Path, scenario: str, expert: str, groups: dict[str, str],
                      metric: str = "formation_error_mean") -> Path:
    """Per episode seed: ``metric`` of each policy matched by a group (fnmatch pattern) against the
    ``expert``'s, one colour per group, with the diagonal (below it: better than the expert)."""
    plt = _plt()
    recs = [r for r in records if r["scenario"] == scenario]
    base = {int(r["seed"]): r[metric] for r in recs if r["policy"] == expert}
    if not base:
        raise ValueError(f"no records of the expert {expert!r} on {scenario!r}")
    fig, ax = plt.subplots(figsize=(5, 5))
    hi = max(v for v in base.values() if v is not None)
    for label, pattern in groups.items():
        pts = [(base[int(r["seed"])], r[metric]) for r in recs
               if fnmatch.fnmatchcase(r["policy"], pattern) and int(r["seed"]) in base
               and r[metric] is not None and base[int(r["seed"])] is not None]
        if not pts:
            raise ValueError(f"group {label}={pattern}: no records on {scenario!r} with the expert's seeds")
        x, y = np.array(pts).T
        runs = len({r["policy"] for r in recs if fnmatch.fnmatchcase(r["policy"], pattern)})
        ax.scatter(x, y, s=9, alpha=0.5, label=f"{label} ({runs} runs, {len(x)} episodes; below the line: "
                                              f"{np.mean(y < x):.0%})")
        hi = max(hi, float(y.max()))
    ax.plot([0, hi * 1.05], [0, hi * 1.05], "k:", lw=1)
    ax.set_xlim(0, hi * 1.05)
    ax.set_ylim(0, hi * 1.05)
    ax.set_xlabel(f"{expert}: {metric} [m]")
    ax.set_ylabel(f"{metric} [m]")
    ax.set_title(f"{Path(scenario).stem}: per episode")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_traces(traces: dict, path: str | Path, title: str = "") -> Path:
    """Top view (x-y) and side view (x-z) of each policy's :class:`train.eval.Trace` on one
    episode (followers, leader, target, cylinders at their last pose), and E(t) of all of them."""
    plt = _plt()
    k = len(traces)
    fig = plt.figure(figsize=(4.6 * (k + 1), 6.4))
    gs = fig.add_gridspec(2, k + 1, height_ratios=(1.6, 1))
    colours = plt.cm.tab10(np.arange(10))
    for col, (name, tr) in enumerate(traces.items()):
        top, side = fig.add_subplot(gs[0, col]), fig.add_subplot(gs[1, col])
        for centre, radius, height in tr.obstacles:
            top.add_patch(plt.Circle(centre[-1, :2], radius, color="grey", alpha=0.4))
            base = (centre[-1, 0] - radius, centre[-1, 2] - height / 2)  # the centre is mid-height
            side.add_patch(plt.Rectangle(base, 2 * radius, height, color="grey", alpha=0.25))
        for i in range(tr.pos.shape[1]):
            top.plot(tr.pos[:, i, 0], tr.pos[:, i, 1], lw=1, color=colours[i % 10])
            side.plot(tr.pos[:, i, 0], tr.pos[:, i, 2], lw=1, color=colours[i % 10])
        for ax, j in ((top, 1), (side, 2)):
            ax.plot(tr.leader[:, 0], tr.leader[:, j], "k--", lw=0.8, label="leader")
            ax.plot(tr.target[:, 0], tr.target[:, j], "r:", lw=1, label="target")
            ax.set_xlabel("x [m]")
        top.set_aspect("equal")
        top.set_title(f"{name}: top view", fontsize=9)
        top.set_ylabel("y [m]")
        top.legend(fontsize=7, loc="best")
        side.set_ylim(0, max(3.0, float(tr.pos[:, :, 2].max()) + 0.5))
        side.set_title(f"{name}: side view", fontsize=9)
        side.set_ylabel("z [m]")
    err = fig.add_subplot(gs[:, k])
    for (name, tr), c in zip(traces.items(), colours):
        err.plot(tr.time, tr.error, color=c, lw=1, label=f"{name} (mean {np.mean(tr.error):.3f} m)")
    err.axhline(0.2, color="r", ls=":", lw=0.8, label="ε_f")
    err.set_xlabel("t [s]")
    err.set_ylabel("E(t) [m]")
    err.set_title("formation error")
    err.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, Path(path))


def _groups(specs: Sequence[str]) -> dict[str, str]:
    out = {}
    for g in specs:
        label, sep, pattern = g.partition("=")
        if not sep:
            label, pattern = g, g
        out[label] = pattern
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vapf_env.train.figures", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="kind", required=True)
    c = sub.add_parser("curves", help="learning curves of several runs (their eval.json)")
    c.add_argument("out", type=Path)
    c.add_argument("runs", nargs="+", type=Path)
    c.add_argument("--expert-from", nargs="*", type=Path, default=[], metavar="RUN_DIR",
                   help="residual runs on the same eval seeds whose t = 0 record gives the expert's line")
    c.add_argument("--log", action="store_true", help="a logarithmic y axis (not for fractions)")
    c.add_argument("--metric", action="append", metavar="FIELD",
                   help="an eval.json field, one row each (repeatable; default formation_error_mean)")
    s = sub.add_parser("scatter", help="per-episode metric against the expert's (a vapf-eval --json file)")
    s.add_argument("out", type=Path)
    s.add_argument("json", type=Path, nargs="+", help="vapf-eval --json files (their records are joined)")
    s.add_argument("--scenario", required=True)
    s.add_argument("--expert", default="composite")
    s.add_argument("--group", action="append", required=True, metavar="[LABEL=]PATTERN")
    t = sub.add_parser("traces", help="top views and E(t) of several policies on one episode")
    t.add_argument("out", type=Path)
    t.add_argument("--scenario", required=True)
    t.add_argument("--seed", type=int, required=True)
    t.add_argument("--policy", action="append", required=True, metavar="[LABEL=]POLICY",
                   help="a vapf-eval policy name (repeatable)")
    args = p.parse_args(argv)
    try:
        if args.kind == "curves":
            out = plot_seed_curves(args.runs, args.out, metric=args.metric or "formation_error_mean",
                                   expert_from=args.expert_from, log=args.log)
        elif args.kind == "scatter":
            records = []
            for f in args.json:
                try:
                    records += json.loads(f.read_text())
                except (OSError, ValueError) as exc:
                    raise ValueError(f"{f}: {exc}") from None
            out = plot_seed_scatter(records, args.out, args.scenario, args.expert, _groups(args.group))
        else:
            from vapf_env.train.eval import make_policy, rollout

            traces = {}
            for label, name in _groups(args.policy).items():
                _, tr = rollout(args.scenario, make_policy(name), [args.seed], record=True)
                traces[label] = tr[0]
            out = plot_traces(traces, args.out, title=f"{Path(args.scenario).stem}, seed {args.seed}")
    except (ValueError, KeyError) as exc:  # KeyError: an unknown scenario name
        p.error(str(exc).strip('"'))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
