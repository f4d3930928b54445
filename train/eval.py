"""``vapf-eval``: score policies on scenarios with the paper's metrics (docs/metrics.md).

Example::

    vapf-eval --scenario paper --policy all --seeds 0-9
    vapf-eval --scenario paper gap my_layout.yaml --policy composite,conventional \\
        --seeds 0,3,5 --json out.json --plot figures/
    vapf-eval --scenario paper --policy composite --env k_o=20 --env delta0=1

``--safety`` (opt-in) evaluates every policy through the braking-feasibility safety filter
(:func:`vapf_env.safety.filter_state`, ``--safety-margin`` / ``--safety-brake`` its
:class:`vapf_env.config.SafetyConfig`): the table gains the column ``interv.`` (the fraction of
follower-steps the filter changed) and each ``--json`` record ``safety_intervention_rate`` and
``safety``. Without it nothing changes.

``--env KEY=VALUE`` (repeatable) overrides an :class:`vapf_env.config.EnvConfig` option, gain or
reward weight of every env; the experts act with the env's gains, so a gain override reaches the
virtual leader and the followers alike. The overrides are printed in the header and recorded in
every ``--json`` record (``env_overrides``).

Every seed of a policy runs as one batch of a :class:`vapf_env.FormationCore` whose virtual
leader is the policy's ``leader_mode``; lane i is seeded with ``seeds[i]``. A lane runs until
it terminates (collision or success) or truncates (horizon); its metrics are recorded at that
moment and the lane is then frozen (no autoreset). The table printed per scenario is the
paper's Table 3 extended: mean ± std over the episodes for every policy.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vapf_env.core import FormationCore
from vapf_env.metrics import METRIC_NAMES
from vapf_env.scenarios import get_scenario, scenario_names

from vapf_env.agents.checkpoint import atomic_write_text

from .cli import announce_compile, format_overrides, parse_override, parse_seeds, require_extra

__all__ = ["main", "validate_args", "rollout", "parse_seeds", "make_policy", "format_table", "Trace", "POLICY_NAMES"]

POLICY_NAMES = ("composite", "composite-paper", "conventional", "leader-follower")
#: what ``--policy all`` expands to
ALL_POLICIES = ("composite", "composite-paper", "conventional", "leader-follower")

#: columns of the printed table: (metric, header, format)
TABLE_COLUMNS = (
    ("path_length", "path (m)", "{:.2f}"),
    ("formation_error_mean", "form. err (m)", "{:.3f}"),
    ("reconfiguration_time", "reconfig (s)", "{:.2f}"),
    ("local_minima", "local minima", "{:.2f}"),
    ("collisions", "collisions", "{:.2f}"),
    ("success", "success", "{:.2f}"),
    ("separation_variation", "sep. var.", "{:.3f}"),
    ("min_clearance", "min clear (m)", "{:.3f}"),
    ("time_to_goal", "t goal (s)", "{:.2f}"),
)


# ----------------------------------------------------------------------------- parsing
def expand_policies(specs: Sequence[str]) -> list[str]:
    """Split comma lists, expand ``all``, validate names. A list is split only at commas followed by
    a policy (``residual:``, ``teacher:``, ``all`` or a name), so that ``residual:PATH`` keeps a
    comma inside its path and ``residual:A,residual:B`` is two policies."""
    import re

    names = "|".join(re.escape(n) for n in (*POLICY_NAMES, "all"))
    split = re.compile(rf",(?=\s*(?:residual:|teacher:|(?:{names})\s*(?:,|$)))")
    out: list[str] = []
    for spec in specs:
        for p in split.split(spec):
            p = p.strip()
            if p == "all":
                out.extend(ALL_POLICIES)
            elif p in POLICY_NAMES:
                out.append(p)
            elif p.startswith("residual:") and len(p) > len("residual:"):
                out.append(p)
            elif p.startswith("teacher:") and p[len("teacher:"):] in _teacher_names():
                out.append(p)
            else:
                raise ValueError(f"unknown policy {p!r}; valid policies are {', '.join(POLICY_NAMES)}, "
                                 f"all, residual:PATH, or teacher:NAME with NAME in {_teacher_names()}")
    seen = set()
    return [p for p in out if not (p in seen or seen.add(p))]


def _teacher_names() -> tuple:
    from vapf_env.agents.teacher import TEACHERS

    return tuple(sorted(TEACHERS))


def make_policy(name: str):
    """Build the policy named ``name`` (see :data:`POLICY_NAMES`, or ``residual:PATH``)."""
    from vapf_env.agents import EXPERTS

    if name in POLICY_NAMES:
        return EXPERTS[name]()
    if name.startswith("residual:"):
        path = name[len("residual:"):]
        try:
            from vapf_env.agents.residual import ResidualPolicy
        except ImportError as exc:
            raise RuntimeError(f"policy {name!r} needs vapf_env.agents.residual.ResidualPolicy, which is not "
                               f"available: {exc}") from exc
        policy = ResidualPolicy.load(path)
        if not callable(policy) or not hasattr(policy, "leader_mode"):
            raise RuntimeError(f"ResidualPolicy.load({path!r}) did not return a policy with a leader_mode "
                               "that is callable on a State")
        return policy
    if name.startswith("teacher:") and name[len("teacher:"):] in _teacher_names():
        from vapf_env.agents.teacher import TEACHERS

        return TEACHERS[name[len("teacher:"):]]()  # the hand-written residual with its default gains
    raise ValueError(f"unknown policy {name!r}; valid policies are {', '.join(POLICY_NAMES)}, all, "
                     f"residual:PATH, or teacher:NAME with NAME in {_teacher_names()}")


# ----------------------------------------------------------------------------- rollout
@dataclass
class Trace:
    """Recorded history of one lane, sampled every step including t = 0.

    time ``(T,)``; pos ``(T, N, 3)``; leader ``(T, 3)``; target ``(T, 3)``; error ``(T,)`` E(t);
    pairs ``(T, P)``; alpha, beta ``(T, N)`` pitch (flight-path) and heading angles [rad];
    obstacles: list of (centre (T, 3), radius, height) of the active cylinders.
    """

    time: np.ndarray
    pos: np.ndarray
    leader: np.ndarray
    target: np.ndarray
    error: np.ndarray
    pairs: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    obstacles: list = field(default_factory=list)


def rollout(scenario, policy, seeds: Sequence[int], *, record: bool = False, progress=None,
            max_steps: int | None = None, safety=None, **overrides: Any):
    """Run ``policy`` on ``scenario`` for every seed as one batch.

    Args:
        scenario: name, file or :class:`vapf_env.Scenario`.
        policy: an expert (``leader_mode`` attribute, ``policy(state) -> (B, N, 3)`` normalised).
        seeds: one seed per lane.
        record: also return a :class:`Trace` per lane.
        progress: optional tqdm-like object; ``update(1)`` is called once per finished episode.
        max_steps: stop after this many steps (unfinished lanes are recorded as they stand).
        safety: a :class:`vapf_env.config.SafetyConfig` to filter the policy's μ through
            :func:`vapf_env.safety.filter_state` (None: unfiltered); each metric dict then also has
            ``safety_intervention_rate``, the episode's fraction of filtered follower-steps.
        overrides: :class:`vapf_env.config.EnvConfig` options for the core, over the policy's own
            ``env_overrides`` where it has them (a checkpoint's leader and gains), else its
            ``leader_mode``.
    Returns: (list of metric dicts, one per seed in order; list of traces or None).
    """
    from vapf_env.dynamics import flight_angles
    from vapf_env.geometry import pair_distances

    seeds = [int(s) for s in seeds]
    env = dict(getattr(policy, "env_overrides", {"leader": policy.leader_mode}))  # (a checkpoint's own env)
    core = FormationCore(scenario, num_envs=len(seeds), **{**env, **overrides})
    core.seed_lanes(seeds)
    core.reset()
    if hasattr(policy, "reset"):
        policy.reset()
    a_max = core.config.a_max
    b = core.num_envs
    done = np.zeros(b, dtype=bool)
    results: list[dict | None] = [None] * b
    hist: dict[str, list] = {k: [] for k in ("time", "pos", "leader", "target", "error", "pairs", "alpha",
                                             "beta", "obst")}
    end_step = np.full(b, -1)
    monitor = None
    if safety is not None:
        from vapf_env.safety import InterventionMonitor, filter_state

        monitor = InterventionMonitor(b, core.num_followers)

    def finish(i: int) -> dict:
        out = core.episode_metrics(i)
        if monitor is not None:
            out["safety_intervention_rate"] = float(monitor.episode_rate()[i].mean())
        return out

    def snap(error):
        s = core.state
        alpha, beta, _ = flight_angles(s.vel)
        hist["time"].append(s.time.copy())
        hist["pos"].append(s.pos.copy())
        hist["leader"].append(s.leader_pos.copy())
        hist["target"].append(s.target_pos.copy())
        hist["error"].append(np.asarray(error, float).copy())
        hist["pairs"].append(pair_distances(s.pos))
        hist["alpha"].append(alpha)
        hist["beta"].append(beta)
        hist["obst"].append(s.obstacle_center.copy())

    if record:
        snap(core.error)
    steps = core.horizon_steps if max_steps is None else min(max_steps, core.horizon_steps)
    for k in range(steps):
        action = np.asarray(policy(core.state), dtype=np.float64)
        if monitor is None:
            res = core.step(action * a_max)
        else:
            mu, hit = filter_state(core.state, action * a_max, safety)
            monitor.record(hit, ~done)
            res = core.step(mu)
        if record:
            snap(res.formation_error)
        fin = (res.terminated | res.truncated) & ~done
        for i in np.nonzero(fin)[0]:
            results[i] = finish(int(i))
            end_step[i] = k + 1
            if progress is not None:
                progress.update(1)
        done |= fin
        if done.all():
            break
    for i in np.nonzero(~done)[0]:  # only with max_steps
        results[i] = finish(int(i))
        end_step[i] = steps
        if progress is not None:
            progress.update(1)
    traces = None
    if record:
        arr = {k: np.stack(v) for k, v in hist.items()}
        s = core.state
        traces = []
        for i in range(b):
            t_end = end_step[i] + 1
            obst = [(arr["obst"][:t_end, i, j], float(s.obstacle_radius[i, j]), float(s.obstacle_height[i, j]))
                    for j in np.nonzero(s.obstacle_active[i])[0]]
            traces.append(Trace(time=arr["time"][:t_end, i], pos=arr["pos"][:t_end, i],
                                leader=arr["leader"][:t_end, i], target=arr["target"][:t_end, i],
                                error=arr["error"][:t_end, i], pairs=arr["pairs"][:t_end, i],
                                alpha=arr["alpha"][:t_end, i], beta=arr["beta"][:t_end, i], obstacles=obst))
    return results, traces


# ----------------------------------------------------------------------------- table
def _mean_std(values) -> str | None:
    x = np.array([np.nan if v is None else float(v) for v in values], dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    return x.mean(), x.std(), x.size


def format_table(scenario: str, rows: dict[str, list[dict]]) -> str:
    """Table-3 style: one row per policy, mean ± std per metric over its episodes.
    Metrics that can be NaN (reconfiguration, time to goal) average the finite episodes and show
    their count in brackets when some are missing."""
    columns = TABLE_COLUMNS
    if any("safety_intervention_rate" in r for recs in rows.values() for r in recs):
        columns = columns + (("safety_intervention_rate", "interv.", "{:.4f}"),)
    header = ["policy"] + [h for _, h, _ in columns]
    lines = []
    for pol, recs in rows.items():
        cells = [pol]
        for key, _, fmt in columns:
            ms = _mean_std([r.get(key) for r in recs])
            if ms is None:
                cells.append("n/a")
                continue
            mean, std, count = ms
            cell = f"{fmt.format(mean)} ± {fmt.format(std)}"
            if count < len(recs):
                cell += f" [{count}]"
            cells.append(cell)
        lines.append(cells)
    widths = [max(len(h), *(len(r[c]) for r in lines)) for c, h in enumerate(header)]
    n_ep = max((len(r) for r in rows.values()), default=0)
    out = [f"scenario {scenario}: {n_ep} episodes per policy (mean ± std)"]
    out.append("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    out.append("  ".join("-" * w for w in widths))
    out.extend("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in lines)
    return "\n".join(out)


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vapf-eval",
        description="Score policies on scenarios with the paper's metrics (Table 3 style).",
        epilog=f"built-in scenarios: {', '.join(scenario_names())}; policies: {', '.join(POLICY_NAMES)}, "
               "all, residual:PATH")
    p.add_argument("--scenario", nargs="+", default=["paper"], metavar="NAME|FILE",
                   help="scenario names or JSON/YAML files (several allowed; default: paper)")
    p.add_argument("--policy", nargs="+", default=["all"], metavar="POLICY",
                   help="composite, composite-paper (the paper's law as published), conventional, "
                        "leader-follower, all (these four), residual:PATH, or "
                        "teacher:edge-on (the hand-written residual that vapf-train --bc-teacher clones); several "
                        "allowed, also comma-separated (default: all)")
    p.add_argument("--seeds", default="0-9", help="seed range like 0-19, or a list like 0,3,5 (default 0-9)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT.json",
                   help="write one record per episode (every metric plus scenario, policy, seed)")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="write PNG figures of the first seed of each scenario and policy to DIR")
    p.add_argument("--env", dest="overrides", type=parse_override, action="append", default=[], metavar="KEY=VALUE",
                   help="EnvConfig option, gain or reward_* weight of every env, repeatable (e.g. --env k_o=20 "
                        "--env delta0=1); the experts take the env's gains; recorded in --json as env_overrides")
    p.add_argument("--safety", action="store_true",
                   help="filter every policy's action through the braking-feasibility safety filter "
                        "(vapf_env.safety; off by default); adds the column interv. (fraction of filtered follower-steps)")
    p.add_argument("--safety-margin", type=float, default=None, metavar="M",
                   help="with --safety: the clearance kept beyond contact [m] (default SafetyConfig's 0.05)")
    p.add_argument("--safety-brake", type=float, default=None, metavar="F",
                   help="with --safety: a_brake / a_max in (0, 1] (default SafetyConfig's 0.7)")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    return p


def safety_config(args: argparse.Namespace):
    """The :class:`vapf_env.config.SafetyConfig` of ``--safety`` (None without it); ``ValueError``
    naming the flag on a bad value or on ``--safety-*`` without ``--safety``."""
    from vapf_env.config import SafetyConfig

    extra = {k: v for k, v in (("margin", getattr(args, "safety_margin", None)),
                                ("brake", getattr(args, "safety_brake", None))) if v is not None}
    if not getattr(args, "safety", False):
        if extra:
            raise ValueError(f"--safety-{next(iter(extra))} needs --safety")
        return None
    try:
        return SafetyConfig(**extra)
    except ValueError as exc:
        raise ValueError(f"--safety: {exc}") from None


def validate_args(args: argparse.Namespace) -> tuple[list[int], list[str], list[str], dict]:
    """The seeds, policy names, scenarios and ``--env`` overrides of parsed ``vapf-eval`` arguments;
    ``ValueError`` naming the flag (``--seeds: ...``) otherwise. Builds no policy and runs nothing
    (``vapf-sweep`` checks its trials with it)."""
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        raise ValueError(f"--seeds: {exc}") from None
    try:
        policies = expand_policies(args.policy)
    except ValueError as exc:
        raise ValueError(f"--policy: {exc}") from None
    scenarios = []
    for name in args.scenario:
        try:
            get_scenario(name)
        except KeyError as exc:
            raise ValueError(f"--scenario: {exc.args[0] if exc.args else exc}") from None
        except (ValueError, FileNotFoundError) as exc:
            raise ValueError(f"--scenario: {exc}") from None
        scenarios.append(name)
    overrides = dict(args.overrides)
    if "leader" in overrides:
        raise ValueError("--env leader=...: vapf-eval builds each policy's env with the leader mode it belongs with")
    try:
        from vapf_env.config import EnvConfig

        EnvConfig.from_overrides(**overrides)
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"--env: {exc.args[0] if exc.args else exc}") from None
    return seeds, policies, scenarios, overrides


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        seeds, policies, scenarios, overrides = validate_args(args)
        safety = safety_config(args)
    except ValueError as exc:
        parser.error(str(exc))
    json_path = plot_dir = None
    try:  # outputs are checked before any episode runs
        json_path = check_output_file(args.json, "--json") if args.json is not None else None
        plot_dir = check_output_dir(args.plot, "--plot") if args.plot is not None else None
    except ValueError as exc:
        parser.error(str(exc))
    if plot_dir is not None:
        try:
            require_extra("matplotlib", "plot", "vapf-eval --plot")
        except ImportError as exc:
            parser.error(str(exc))
    built = {}
    for name in policies:
        try:
            built[name] = make_policy(name)
        except Exception as exc:  # noqa: BLE001 - a residual checkpoint may fail in many ways
            parser.error(f"--policy: {name}: {exc}")

    from tqdm.auto import tqdm

    records: list[dict] = []
    plots: list[Path] = []
    errors: list[str] = []

    def fail(what: str, exc: BaseException) -> None:
        errors.append(f"{what}: {exc}")
        print(f"vapf-eval: {what}: {exc}", file=sys.stderr, flush=True)

    def write_json() -> None:
        if json_path is not None:
            try:
                atomic_write_text(json_path, json.dumps(records, indent=1))
            except OSError as exc:
                fail(f"--json {json_path}", exc)

    total = len(scenarios) * len(policies) * len(seeds)
    print(f"env overrides: {format_overrides(overrides)}", flush=True)
    announce_compile("vapf-eval")
    for name, pol in built.items():  # a checkpoint's own env (rollout builds it under the overrides)
        own = {k: v for k, v in getattr(pol, "env_overrides", {}).items() if k != "leader"}
        if own:
            print(f"{name} runs in its checkpoint's env: {format_overrides(own)}", flush=True)
    if safety is not None:
        print(f"safety filter: {safety.to_dict()}", flush=True)
    with tqdm(total=total, desc="vapf-eval", unit="ep", disable=args.no_progress, file=sys.stderr) as bar:
        for scn in scenarios:
            rows: dict[str, list[dict]] = {}
            for pname, pol in built.items():
                bar.set_postfix_str(f"{Path(scn).stem}/{pname}")
                try:
                    res, traces = rollout(scn, pol, seeds, record=plot_dir is not None, progress=bar, safety=safety,
                                          **overrides)
                except Exception as exc:  # noqa: BLE001 - e.g. a checkpoint that does not fit this scenario
                    fail(f"{scn} / {pname}", exc)
                    bar.update(len(seeds))
                    continue
                rows[pname] = res
                for seed, r in zip(seeds, res):
                    rec = {"scenario": str(scn), "policy": pname, "seed": seed, "env_overrides": overrides}
                    rec.update({k: _json_value(r[k]) for k in METRIC_NAMES})
                    if safety is not None:
                        rec["safety"] = safety.to_dict()
                        rec["safety_intervention_rate"] = r["safety_intervention_rate"]
                    records.append(rec)
                write_json()  # what finished is on disk, whatever fails later
                if plot_dir is not None:
                    from .plots import plot_trace

                    label = f"{Path(scn).stem}_{pname.replace(':', '_').replace('/', '_')}_seed{seeds[0]}"
                    try:
                        plots.append(plot_trace(traces[0], plot_dir / f"{label}.png",
                                                title=f"{Path(scn).stem} / {pname} / seed {seeds[0]}"))
                    except Exception as exc:  # noqa: BLE001 - a figure must not lose the results
                        fail(f"--plot {plot_dir / label}.png", exc)
            if rows:
                bar.clear()
                print(("\n" if scn != scenarios[0] else "") + format_table(str(scn), rows), flush=True)
    if json_path is not None and records and not any(e.startswith("--json") for e in errors):
        print(f"wrote {len(records)} episode records to {json_path}")
    for p in plots:
        print(f"wrote {p}")
    if errors:
        print(f"vapf-eval: {len(errors)} part(s) failed (the rest is above" +
              (f" and in {json_path}" if json_path is not None else "") + "):", file=sys.stderr)
        for e in errors:
            print(f"  {e}", file=sys.stderr)
        return 2
    return 0


def check_output_file(path: Path, flag: str) -> Path:
    """``path`` as a file that can be written (its directory is created); ``ValueError`` naming
    ``flag`` otherwise. Nothing is written to ``path`` itself."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory")
    check_output_dir(path.parent, flag)
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path} is not writable")
    return path


def check_output_dir(path: Path, flag: str) -> Path:
    """``path`` as a directory that files can be created in (created if missing), proven by a
    temporary file; ``ValueError`` naming ``flag`` otherwise."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ValueError(f"{flag}: cannot write into {path}: {exc.strerror or exc}") from None
    return path


if __name__ == "__main__":
    sys.exit(main())
