"""The ``vapf-sweep`` file: a YAML/JSON search space over the options of ``vapf-train`` or
``vapf-eval``, validated into a frozen :class:`SweepSpec` and expanded into a fixed list of
trials (:func:`expand`). Every problem is a ``ValueError`` that names the file and the field
(``space.yaml: search.learning_rate: ...``). No Ray here: the file can be checked, and its trials
listed, without the ``sweep`` extra.

Schema (every key but ``program`` and ``search`` optional)::

    name: residual              # the sweep's name (default: the file's stem); --out runs/sweeps/NAME
    program: train              # train (vapf-train trials) or eval (vapf-eval trials)
    metric: formation_error_mean  # the score that picks the best trial (a §6 metric, docs/metrics.md)
    mode: min                   # min or max
    seed: 0                     # seed of the numpy Generator that draws the random-search values
    num_samples: 1              # random draws per grid point
    cpus_per_trial: 1           # Ray CPUs of a trial; its numba/OpenMP/torch threads are pinned to it
    max_concurrent: null        # at most this many trials at once (null: as many as the CPUs allow)
    scheduler:                  # train only: ASHA early stopping on the held-out evaluations
      type: asha
      grace_period: 4096        # timesteps a trial runs before it can be stopped
      reduction_factor: 2
    fixed:                      # options shared by every trial (vapf-train / vapf-eval names)
      timesteps: 8192
      env: {reward_collision: 100}   # --env overrides
    search:                     # one domain per swept option; env.KEY sweeps an --env override
      learning_rate: {loguniform: [1.0e-4, 1.0e-3]}
      scale: {grid: [0.4, 0.8]}
      residual_gate: {uniform: [0.5, 2.0]}
      seed: {grid: [0, 1]}
      env.k_o: {choice: [10, 20]}

Domains: ``grid: [values]`` (every value; the grid is the Cartesian product of all grid
domains), ``choice: [values]`` (one drawn per trial), ``uniform: [lo, hi]``,
``loguniform: [lo, hi]`` (0 < lo) and ``randint: [lo, hi]`` (an integer, both ends included).
There are ``num_samples`` trials per grid point; the random domains draw from
``numpy.random.default_rng(seed)`` in trial order, so a file always expands to the same trials.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PROGRAMS", "DOMAINS", "SweepSpec", "Domain", "Trial", "load_sweep", "parse_sweep", "expand",
           "trial_argv", "TRAIN_RESERVED", "EVAL_OPTIONS"]

PROGRAMS = ("train", "eval")
DOMAINS = ("grid", "choice", "uniform", "loguniform", "randint")
_TOP_KEYS = ("name", "program", "metric", "mode", "seed", "num_samples", "cpus_per_trial", "max_concurrent",
             "scheduler", "fixed", "search")
_SCHEDULER_KEYS = ("type", "grace_period", "reduction_factor")
#: vapf-train options the sweep sets itself (each trial's run directory, its threads, no progress bar)
TRAIN_RESERVED = ("run_dir", "resume", "overwrite", "progress", "torch_threads", "overrides")
#: the vapf-eval options a trial may set (besides env.KEY); --json is the sweep's, --plot not swept
EVAL_OPTIONS = ("scenario", "policy", "seeds")


@dataclass(frozen=True)
class Domain:
    """One swept option: ``kind`` in :data:`DOMAINS` and its values (the list, or ``[lo, hi]``)."""

    kind: str
    values: tuple


@dataclass(frozen=True)
class Scheduler:
    type: str = "asha"
    grace_period: int = 1
    reduction_factor: float = 2.0


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file (see the module docstring for the meaning of each field)."""

    path: str
    name: str
    program: str
    metric: str
    mode: str
    seed: int
    num_samples: int
    cpus_per_trial: float
    max_concurrent: int | None
    scheduler: Scheduler | None
    fixed: dict
    search: dict  # option -> Domain

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["search"] = {k: {d.kind: list(d.values)} for k, d in self.search.items()}
        return out


@dataclass(frozen=True)
class Trial:
    """One trial: its id (``000``, ``001``, ...), the swept values and the full parameter set."""

    trial_id: str
    swept: dict
    params: dict


# ----------------------------------------------------------------------------- loading
def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file (``.yaml``, ``.yml`` or ``.json``)."""
    path = Path(path)
    label = path.name
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the sweep file: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - yaml/json syntax errors of every kind
        raise ValueError(f"{label}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'}: {exc}") from None
    return parse_sweep(data, label, default_name=path.stem)


def _err(label: str, field: str, msg: str) -> ValueError:
    return ValueError(f"{label}: {field}: {msg}")


def _number(label, field, v, *, integer=False, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise _err(label, field, f"expected {'an integer' if integer else 'a number'}, got {v!r}")
    if not math.isfinite(v):
        raise _err(label, field, f"expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise _err(label, field, f"expected a number > 0, got {v!r}")
    return v


def parse_sweep(data: Any, label: str = "<sweep>", default_name: str = "sweep") -> SweepSpec:
    """Validate the parsed contents of a sweep file; ``label`` names the file in every error."""
    from vapf_env.train.callbacks import EVAL_KEYS

    if not isinstance(data, dict):
        raise ValueError(f"{label}: expected a mapping at the top level, got {type(data).__name__}")
    unknown = sorted(set(map(str, data)) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"{label}: unknown field(s) {', '.join(unknown)}; valid fields are {', '.join(_TOP_KEYS)}")
    program = data.get("program")
    if program not in PROGRAMS:
        raise _err(label, "program", f"expected one of {', '.join(PROGRAMS)}, got {program!r}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise _err(label, "name", f"expected a name of letters, digits, '_', '.' and '-', got {name!r}")
    metric = data.get("metric", "formation_error_mean")
    if metric not in EVAL_KEYS:
        raise _err(label, "metric", f"unknown metric {metric!r}; valid metrics are {', '.join(EVAL_KEYS)}")
    mode = data.get("mode", "min")
    if mode not in ("min", "max"):
        raise _err(label, "mode", f"expected min or max, got {mode!r}")
    seed = _number(label, "seed", data.get("seed", 0), integer=True)
    if seed < 0:
        raise _err(label, "seed", f"expected an integer >= 0, got {seed!r}")
    num_samples = _number(label, "num_samples", data.get("num_samples", 1), integer=True, positive=True)
    cpus = _number(label, "cpus_per_trial", data.get("cpus_per_trial", 1), positive=True)
    max_conc = data.get("max_concurrent")
    if max_conc is not None:
        _number(label, "max_concurrent", max_conc, integer=True, positive=True)
    scheduler = _parse_scheduler(label, data.get("scheduler"), program)
    fixed = data.get("fixed", {}) or {}
    if not isinstance(fixed, dict):
        raise _err(label, "fixed", f"expected a mapping of options, got {type(fixed).__name__}")
    fixed = {str(k): v for k, v in fixed.items()}
    if "env" in fixed:
        if not isinstance(fixed["env"], dict):
            raise _err(label, "fixed.env", f"expected a mapping KEY: VALUE of --env overrides, got {fixed['env']!r}")
        fixed.update({f"env.{k}": v for k, v in fixed.pop("env").items()})
    search = data.get("search")
    if not isinstance(search, dict) or not search:
        raise _err(label, "search", "expected a non-empty mapping of option: {grid|choice|uniform|loguniform|"
                                    "randint: ...}")
    domains = {str(k): _parse_domain(label, f"search.{k}", v) for k, v in search.items()}
    for where, keys in (("fixed", fixed), ("search", domains)):
        _check_names(label, where, program, keys)
    both = sorted(set(fixed) & set(domains))
    if both:
        raise _err(label, ", ".join(f"search.{k}" for k in both), "also in fixed; give each option in one place")
    spec = SweepSpec(path=label, name=name, program=program, metric=metric, mode=mode, seed=seed,
                     num_samples=num_samples, cpus_per_trial=float(cpus), max_concurrent=max_conc,
                     scheduler=scheduler, fixed=fixed, search=domains)
    if program == "train":  # the metrics of a training trial are vapf-train's held-out evaluations
        values = spec.search["eval_freq"].values if "eval_freq" in spec.search else (spec.fixed.get("eval_freq"),)
        if 0 in values:
            raise _err(label, f"{'search' if 'eval_freq' in spec.search else 'fixed'}.eval_freq",
                       "0 turns off vapf-train's held-out evaluations, which are what scores a training trial; "
                       "give eval_freq > 0")
    for trial in expand(spec):  # every trial is a valid command line (types, ranges, scenarios, ...)
        _check_trial(spec, trial)
    return spec


def _parse_scheduler(label, sched, program):
    if sched is None:
        return None
    if not isinstance(sched, dict):
        raise _err(label, "scheduler", f"expected a mapping like {{type: asha}}, got {sched!r}")
    unknown = sorted(set(map(str, sched)) - set(_SCHEDULER_KEYS))
    if unknown:
        raise _err(label, "scheduler", f"unknown field(s) {', '.join(unknown)}; valid: {', '.join(_SCHEDULER_KEYS)}")
    if sched.get("type", "asha") != "asha":
        raise _err(label, "scheduler.type", f"only asha is supported, got {sched.get('type')!r}")
    if program != "train":
        raise _err(label, "scheduler", "ASHA stops training trials early; eval trials have nothing to stop")
    gp = _number(label, "scheduler.grace_period", sched.get("grace_period", 1), integer=True, positive=True)
    rf = _number(label, "scheduler.reduction_factor", sched.get("reduction_factor", 2))
    if rf <= 1:
        raise _err(label, "scheduler.reduction_factor", f"expected a number > 1, got {rf!r}")
    return Scheduler(grace_period=gp, reduction_factor=float(rf))


def _parse_domain(label: str, field: str, spec: Any) -> Domain:
    if not isinstance(spec, dict) or len(spec) != 1:
        raise _err(label, field, f"expected one of {{{'|'.join(DOMAINS)}: ...}} (a fixed value belongs in fixed), "
                                 f"got {spec!r}")
    (kind, values), = spec.items()
    if kind not in DOMAINS:
        raise _err(label, field, f"unknown domain {kind!r}; valid domains are {', '.join(DOMAINS)}")
    if not isinstance(values, list) or not values:
        raise _err(label, field, f"{kind}: expected a non-empty list, got {values!r}")
    if kind in ("uniform", "loguniform", "randint"):
        if len(values) != 2:
            raise _err(label, field, f"{kind}: expected [lo, hi], got {values!r}")
        lo, hi = (_number(label, field, v, integer=kind == "randint") for v in values)
        if hi < lo or (kind != "randint" and hi == lo):
            raise _err(label, field, f"{kind}: expected lo < hi, got {values!r}")
        if kind == "loguniform" and lo <= 0:
            raise _err(label, field, f"loguniform: expected 0 < lo, got {values!r}")
    return Domain(kind, tuple(values))


def _check_names(label: str, where: str, program: str, keys) -> None:
    """Unknown option names (and the ones the sweep sets itself) -> ValueError naming them."""
    from vapf_env.train.train import Args

    if program == "train":
        valid = [f.name for f in dataclasses.fields(Args) if f.name not in TRAIN_RESERVED]
    else:
        valid = list(EVAL_OPTIONS)
    bad = sorted(k for k in keys if not (k in valid or (k.startswith("env.") and len(k) > 4)))
    if bad:
        reserved = [k for k in bad if k in TRAIN_RESERVED or k in ("json", "plot")]
        why = f" ({', '.join(reserved)}: set by vapf-sweep itself)" if reserved else ""
        raise _err(label, f"{where}.{bad[0]}" if len(bad) == 1 else where,
                   f"unknown vapf-{program} option(s) {', '.join(bad)}{why}; valid options are "
                   f"{', '.join(valid)} and env.KEY (an --env override)")


# ----------------------------------------------------------------------------- trials
def _draw(rng: np.random.Generator, d: Domain):
    if d.kind == "choice":
        return d.values[int(rng.integers(len(d.values)))]
    lo, hi = d.values
    if d.kind == "uniform":
        return float(rng.uniform(lo, hi))
    if d.kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    return int(rng.integers(lo, hi + 1))  # randint, both ends included


def expand(spec: SweepSpec) -> list[Trial]:
    """The sweep's trials in order: the Cartesian product of the grid domains (in file order, the
    last one varying fastest), ``num_samples`` trials per grid point, the random domains drawn from
    ``default_rng(spec.seed)`` trial by trial."""
    rng = np.random.default_rng(spec.seed)
    grid = [(k, d.values) for k, d in spec.search.items() if d.kind == "grid"]
    rand = [(k, d) for k, d in spec.search.items() if d.kind != "grid"]
    trials = []
    for point in itertools.product(*(v for _, v in grid)):
        for _ in range(spec.num_samples):
            swept = dict(zip((k for k, _ in grid), point))
            swept.update({k: _draw(rng, d) for k, d in rand})
            swept = {k: swept[k] for k in spec.search}  # file order
            trials.append(Trial(f"{len(trials):03d}", swept, {**spec.fixed, **swept}))
    return trials


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def trial_argv(program: str, params: dict) -> list[str]:
    """The ``vapf-train`` / ``vapf-eval`` arguments of a trial's parameters (without the options the
    sweep adds: run directory, --json, threads)."""
    from vapf_env.train.train import Args

    types = {f.name: f.type for f in dataclasses.fields(Args)} if program == "train" else {}
    argv: list[str] = []
    for k, v in params.items():
        if k.startswith("env."):
            argv += ["--env", f"{k[4:]}={json.dumps(v)}"]
        elif isinstance(v, bool) and program == "train" and types.get(k) in (bool, "bool"):
            argv.append(_flag(k) if v else "--no-" + k.replace("_", "-"))
        elif isinstance(v, (list, tuple)):
            if program == "eval" and k == "scenario":
                argv += [_flag(k), *map(str, v)]
            else:
                argv += [_flag(k), ",".join(map(str, v))]
        elif v is None:
            continue  # the option's default (vapf-train's None defaults)
        else:
            argv += [_flag(k), str(v)]
    return argv


def _describe(params: dict, keys) -> str:
    return ", ".join(f"{k}={params[k]!r}" for k in keys)


def _check_trial(spec: SweepSpec, trial: Trial) -> None:
    """Parse the trial's command line as the program would; a refusal becomes a ValueError naming
    the file and the field whose flag the message names (else every field of the trial)."""
    argv = trial_argv(spec.program, trial.params)
    try:
        if spec.program == "train":
            from vapf_env.train.train import parse_args

            with contextlib.redirect_stderr(io.StringIO()) as err:
                try:
                    parse_args([*argv, "--run-dir", "/nonexistent/vapf-sweep-check", "--no-progress"])
                    return
                except SystemExit:
                    pass
            message = err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "refused"
            message = message.split(": error: ", 1)[-1]
        else:
            from vapf_env.train.eval import build_parser, validate_args

            with contextlib.redirect_stderr(io.StringIO()) as err:
                try:
                    ns = build_parser().parse_args(argv)
                except SystemExit:
                    raise ValueError(err.getvalue().strip().splitlines()[-1].split(": error: ", 1)[-1]) from None
            _, policies, _, _ = validate_args(ns)
            if len(policies) != 1:
                raise ValueError(f"--policy: a trial scores one policy, got {', '.join(policies)} (sweep the policy "
                                 "with search.policy: {grid: [...]})")
            return
    except ValueError as exc:
        message = str(exc)
    fields = [k for k in trial.params if _flag(k) in message or
              (k.startswith("env.") and "--env" in message and k[4:] in message)]
    if not fields and "--env" in message:
        fields = [k for k in trial.params if k.startswith("env.")]
    where = [f"{'search' if k in spec.search else 'fixed'}.{k}" for k in fields] or ["search"]
    raise ValueError(f"{spec.path}: {', '.join(where)}: trial {trial.trial_id} "
                     f"({_describe(trial.params, fields or list(trial.params))}): {message}")
