"""``vapf-sweep``: Ray Tune trials of ``vapf-train`` or ``vapf-eval`` over the search space of a
YAML/JSON file (:mod:`vapf_env.train.sweep_space`), reporting the §6 metrics (docs/metrics.md) of
every trial as they arrive; results as one table (``results.csv``, ``results.json``) and the best
trial (``best.json``). Needs the ``sweep`` extra (``pip install "vapf-env[sweep]"``).

Example::

    vapf-sweep examples/sweep_residual.yaml              # local Ray, one trial per CPU
    vapf-sweep examples/sweep_residual.yaml --workers 1  # one trial at a time
    vapf-sweep space.yaml --address auto                 # a running Ray cluster (or RAY_ADDRESS)
    vapf-sweep space.yaml --resume                       # continue an interrupted sweep

Each trial runs its program as a child process (``python -m vapf_env.train.train`` / ``.eval``)
with the trial's directory as ``--run-dir`` (train: the layout of ``vapf-train --help``) or
``--json`` target (eval), so a trial is exactly the command recorded in the table. The child's
numba, OpenMP and torch threads are pinned to the trial's CPU share (``cpus_per_trial``:
``VAPF_NUM_THREADS``, ``NUMBA_NUM_THREADS``, ``OMP_NUM_THREADS``, ``--torch-threads``).
On a multi-node cluster ``--out`` must be a filesystem that every node sees (as for Tune's own
storage): the trials write their run directories there.

The search runs in the order of :func:`sweep_space.expand`: the trials are fixed by the file
(the random values too, from the file's ``seed``), and Tune runs them as a grid over that list.
``--resume`` re-reads the file, checks that it still expands to the trials of ``sweep.json``, and
runs only the trials without a ``result.json``; an interrupted training trial continues from its
``vapf-train`` checkpoint (``vapf-train --resume``).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

from vapf_env.agents.checkpoint import atomic_write_text, write_json
from vapf_env.train.callbacks import EVAL_KEYS, summarise
from vapf_env.train.sweep_space import SweepSpec, Trial, expand, load_sweep, trial_argv

__all__ = ["main", "build_parser", "run_sweep", "trial_command", "SWEEP_FILES", "THREAD_VARS"]

#: what vapf-sweep writes in --out (what --overwrite deletes)
SWEEP_FILES = ("sweep.json", "results.csv", "results.json", "best.json", "trials", "ray", ".stop")
#: written by an interrupted sweep: its trials stop their programs (vapf-train checkpoints) and no new one starts
STOP_FILE = ".stop"
#: the thread-count variables a trial's child process gets (its CPU share)
THREAD_VARS = ("VAPF_NUM_THREADS", "NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
_MODULES = {"train": "vapf_env.train.train", "eval": "vapf_env.train.eval"}
_POLL_S = 0.25


# ----------------------------------------------------------------------------- one trial
def trial_threads(spec: SweepSpec) -> int:
    """Threads of a trial's child: its whole CPUs, at least one."""
    return max(1, int(spec.cpus_per_trial))


def trial_command(spec: SweepSpec, trial: Trial, trial_dir: Path, *, threads: int, resume: str | None = None) -> list:
    """The child command of a trial (``resume``: ``--resume`` or ``--overwrite`` for a training run
    directory an earlier attempt left behind)."""
    argv = [sys.executable, "-m", _MODULES[spec.program], *trial_argv(spec.program, trial.params)]
    if spec.program == "train":
        argv += ["--run-dir", str(trial_dir), "--torch-threads", str(threads), "--no-progress"]
        if resume:
            argv.append(resume)
    else:
        argv += ["--json", str(trial_dir / "eval.json"), "--no-progress"]
    return argv


def _die_with_parent() -> None:  # the child gets SIGTERM if the Ray worker dies (vapf-train checkpoints on it)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the sweep's own cleanup still terminates it
        pass


def _combine(summaries: list[dict]) -> dict:
    """One eval point of vapf-train (a summary per held-out scenario) as one: each metric the
    mean over the scenarios weighted by their episodes (NaN ones left out), counts summed."""
    out = {}
    for k in EVAL_KEYS:
        pairs = [(float(s[k]), s["episodes"]) for s in summaries if s.get(k) is not None and math.isfinite(float(s[k]))]
        w = sum(n for _, n in pairs)
        out[k] = sum(v * n for v, n in pairs) / w if w else float("nan")
    out["collision_episodes"] = int(sum(s["collision_episodes"] for s in summaries))
    out["episodes"] = int(sum(s["episodes"] for s in summaries))
    return out


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # not written yet (every file is written atomically, so never half)


def _points(program: str, trial_dir: Path) -> list[dict]:
    """The metrics the trial's child has written so far: eval, one cumulative summary of its
    episode records; train, one combined summary per held-out evaluation (with ``timesteps``)."""
    data = _read_json(trial_dir / "eval.json")
    if not data:
        return []
    if program == "eval":
        return [summarise(data)]
    groups: dict[int, list] = {}
    for h in data:
        groups.setdefault(int(h["timesteps"]), []).append(h)
    return [dict(_combine(v), timesteps=t) for t, v in groups.items()]


def _timesteps(trial: Trial) -> int:
    """A training trial's --timesteps (vapf-train's default where the file sets none)."""
    from vapf_env.train.train import Args

    return int(trial.params.get("timesteps", Args.timesteps))


def _run_trial(config: dict) -> None:
    """The Tune trainable: run the trial's child, report each new metric point, then a final one."""
    from ray import tune

    job = config["trial"]
    program, trial_dir = job["program"], Path(job["trial_dir"])
    trial_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    for var in THREAD_VARS:
        env.pop(var, None)
    env.update(job["env"])
    env["PYTHONUNBUFFERED"] = "1"
    import resource

    stop_file, running = Path(job["stop_file"]), trial_dir.parent / f"{trial_dir.name}.running"
    if stop_file.exists():  # the sweep was interrupted before this trial started: leave it to --resume
        return
    t0 = time.time()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # an actor runs one trial at a time
    log_path = trial_dir.parent / f"{trial_dir.name}.log"  # beside the run directory, which vapf-train wants empty
    running.touch()
    stopping = False
    try:
        with open(log_path, "a") as log:
            log.write(f"$ {shlex.join(job['command'])}\n")
            log.flush()
            proc = subprocess.Popen(job["command"], cwd=job["cwd"], env=env, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with_parent)
            seen = 0  # train: eval points reported; eval: episodes in the last report
            try:
                while proc.poll() is None:
                    if not stopping and stop_file.exists():  # interrupted: vapf-train saves a checkpoint and exits
                        stopping = True
                        proc.terminate()
                    points = [] if stopping else _points(program, trial_dir)
                    if program == "train":  # the run's last evaluation waits for its exit: a scheduler that
                        # stops a trial at max_t would otherwise stop it before vapf-train saves the model
                        new = [p for p in points[seen:] if p["timesteps"] < job["timesteps"]]
                    else:
                        new = [p for p in points if p["episodes"] > seen]
                    for p in new:
                        tune.report(dict(p, sweep_trial=job["trial_id"], final=False,
                                         trial_seconds=round(time.time() - t0, 2)))
                    if new:
                        seen = seen + len(new) if program == "train" else new[-1]["episodes"]
                    time.sleep(_POLL_S)
                rc = proc.returncode
            finally:
                if proc.poll() is None:  # stopped by Tune (ASHA): let vapf-train checkpoint
                    proc.terminate()
                    try:
                        proc.wait(30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
    finally:
        running.unlink(missing_ok=True)
    if stopping:
        return  # not finished: no result, --resume runs it (from its checkpoint)
    seconds = round(time.time() - t0, 2)
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = round(cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime, 2)
    if rc != 0:
        tail = log_path.read_text().strip().splitlines()[-2:]
        raise RuntimeError(f"trial {job['trial_id']}: {shlex.join(job['command'][2:3])} exited with {rc}: "
                           + " | ".join(tail))
    points = _points(program, trial_dir)
    if not points:
        raise RuntimeError(f"trial {job['trial_id']}: the run wrote no metrics (eval.json) in {trial_dir}")
    tune.report(dict(points[-1], sweep_trial=job["trial_id"], final=True, trial_seconds=seconds, trial_cpu_seconds=cpu))


# ----------------------------------------------------------------------------- the table
def _row(spec: SweepSpec, trial: Trial, result: dict, status: str, out: Path) -> dict:
    row = {"trial_id": trial.trial_id, "status": status}
    row.update({k: (",".join(map(str, v)) if isinstance(v, (list, tuple)) else v) for k, v in trial.swept.items()})
    if spec.program == "train":
        row["timesteps"] = result.get("timesteps")
    for k in (*EVAL_KEYS, "collision_episodes", "episodes", "trial_seconds", "trial_cpu_seconds"):
        v = result.get(k)
        row[k] = None if isinstance(v, float) and not math.isfinite(v) else v
    row["run_dir"] = str((out / "trials" / trial.trial_id).resolve())
    row["command"] = shlex.join([f"vapf-{spec.program}", *trial_argv(spec.program, trial.params)])
    return row


def best_row(spec: SweepSpec, rows: list[dict]) -> dict | None:
    """The finished (not stopped or failed) trial with the best ``spec.metric``."""
    done = [r for r in rows if r["status"] == "done" and r.get(spec.metric) is not None]
    if not done:
        return None
    sign = 1 if spec.mode == "min" else -1
    return min(done, key=lambda r: (sign * r[spec.metric], r["trial_id"]))


def write_table(spec: SweepSpec, trials: list[Trial], out: Path, rows: dict[str, dict]) -> None:
    """results.json / results.csv (one row per trial with a result, in trial order) and best.json."""
    ordered = [rows[t.trial_id] for t in trials if t.trial_id in rows]
    atomic_write_text(out / "results.json", json.dumps(ordered, indent=1))
    keys = list(dict.fromkeys(k for r in ordered for k in r))
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(ordered)
    atomic_write_text(out / "results.csv", buf.getvalue())
    best = best_row(spec, ordered)
    if best is not None:
        trial = next(t for t in trials if t.trial_id == best["trial_id"])
        write_json(out / "best.json", {"metric": spec.metric, "mode": spec.mode, "value": best[spec.metric],
                                       "trial_id": best["trial_id"], "swept": trial.swept, "params": trial.params,
                                       "command": best["command"], "run_dir": best["run_dir"], "result": best})


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


_SHOWN = ("formation_error_mean", "path_length", "reconfiguration_time", "local_minima", "collisions", "success")


def _make_callback(spec: SweepSpec, trials: list[Trial], out: Path, rows: dict, interrupted: dict):
    from ray import tune

    by_id = {t.trial_id: t for t in trials}

    class Report(tune.Callback):
        """Prints every result as it arrives and keeps the table (and result.json files) current."""

        def on_trial_result(self, iteration, trials, trial, result, **info):
            tid = result.get("sweep_trial")
            t = by_id.get(tid)
            if t is None:
                return
            swept = ", ".join(f"{k}={_fmt(v)}" for k, v in t.swept.items())
            at = f" t={result['timesteps']}" if "timesteps" in result else ""
            metrics = " ".join(f"{k}={_fmt(result.get(k))}" for k in _SHOWN)
            print(f"vapf-sweep: trial {tid} ({swept}){at}{' final' if result.get('final') else ''} "
                  f"[{result.get('episodes')} episodes]: {metrics}",
                  flush=True)

        def on_trial_complete(self, iteration, trials, trial, **info):
            result = trial.last_result or {}
            t = by_id.get(trial.config["trial"]["trial_id"])
            if result.get("final"):
                status = "done"
            elif spec.scheduler is not None and result and not interrupted["flag"]:
                status = "stopped"  # by ASHA
            else:
                return  # interrupted: not finished, --resume runs it again
            keep = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in result.items()
                    if k in (*EVAL_KEYS, "collision_episodes", "episodes", "timesteps", "trial_seconds",
                             "trial_cpu_seconds", "final")}  # undefined metrics (NaN) as null, as in vapf-eval's JSON
            write_json(out / "trials" / t.trial_id / "result.json", {"status": status, "result": keep,
                                                                      "params": t.params})
            rows[t.trial_id] = _row(spec, t, keep, status, out)
            write_table(spec, all_trials, out, rows)

        def on_trial_error(self, iteration, trials, trial, **info):
            t = by_id.get(trial.config["trial"]["trial_id"])
            rows[t.trial_id] = _row(spec, t, {}, "error", out)
            print(f"vapf-sweep: trial {t.trial_id} failed (log: {out / 'trials' / f'{t.trial_id}.log'})",
                  file=sys.stderr, flush=True)
            write_table(spec, all_trials, out, rows)

    all_trials = trials  # the methods' own "trials" argument is Tune's list
    return Report()


# ----------------------------------------------------------------------------- the sweep
def _load_rows(spec: SweepSpec, trials: list[Trial], out: Path) -> dict:
    rows = {}
    for t in trials:
        rec = _read_json(out / "trials" / t.trial_id / "result.json")
        if rec and rec.get("status") in ("done", "stopped"):
            rows[t.trial_id] = _row(spec, t, rec["result"], rec["status"], out)
    return rows


def _check_out(args, spec: SweepSpec, trials: list[Trial], out: Path) -> None:
    record = {"spec": spec.to_json(), "trials": [{"trial_id": t.trial_id, "params": t.params} for t in trials]}
    if args.resume:
        old = _read_json(out / "sweep.json")
        if old is None:
            raise SystemExit(f"vapf-sweep: --resume: {out} holds no sweep (sweep.json)")
        was = json.loads(json.dumps(old["trials"]))
        now = json.loads(json.dumps(record["trials"]))
        if was != now:
            diff = [a["trial_id"] for a, b in zip(was, now) if a != b] or ["the number of trials"]
            raise SystemExit(f"vapf-sweep: --resume: {args.file} no longer expands to the trials of {out}/sweep.json "
                             f"(differing: {', '.join(diff[:5])}); run it in a new --out or with --overwrite")
        return
    if out.exists() and not out.is_dir():
        raise SystemExit(f"vapf-sweep: --out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise SystemExit(f"vapf-sweep: --out {out} is not empty; pass --resume to continue that sweep or "
                             "--overwrite to replace it")
        for name in SWEEP_FILES:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    if not args.print_commands:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "sweep.json", record)


def _init_ray(args, spec: SweepSpec):
    import ray

    kwargs = dict(include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    address = args.address or os.environ.get("RAY_ADDRESS")
    if address:  # a cluster: its resources decide how many trials run at once
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise SystemExit(f"vapf-sweep: cannot connect to the Ray cluster at {address!r} (--address or "
                             f"RAY_ADDRESS): {exc}") from None
    else:
        workers = args.workers or max(1, int((os.cpu_count() or 1) // spec.cpus_per_trial))
        # address="local": a new local instance, never one that `ray start` left on this machine
        ray.init(address="local", num_cpus=workers * spec.cpus_per_trial, **kwargs)
    return ray


def run_sweep(args) -> int:
    spec = load_sweep(args.file)
    trials = expand(spec)
    out = Path(args.out or Path("runs") / "sweeps" / spec.name)
    _check_out(args, spec, trials, out)
    rows = _load_rows(spec, trials, out)
    todo = [t for t in trials if t.trial_id not in rows]
    print(f"vapf-sweep: {spec.path}: {len(trials)} trials of vapf-{spec.program}"
          + (f", {len(trials) - len(todo)} already finished" if args.resume else "") + f"; results in {out}",
          flush=True)
    if not todo:
        write_table(spec, trials, out, rows)
        print(f"vapf-sweep: nothing left to run; table in {out / 'results.csv'}")
        return 0
    threads = trial_threads(spec)
    share = ({v: str(threads) for v in THREAD_VARS} if args.pin_threads
             else {"VAPF_NUM_THREADS": str(os.cpu_count() or 1)})
    jobs = []
    for t in todo:
        tdir = (out / "trials" / t.trial_id).resolve()
        resume = None
        if spec.program == "train" and tdir.is_dir() and any(tdir.iterdir()):
            resume = "--resume" if (tdir / "checkpoint" / "state.pt").is_file() else "--overwrite"
        cmd = trial_command(spec, t, tdir, threads=threads if args.pin_threads else (os.cpu_count() or 1),
                            resume=resume)
        jobs.append({"trial_id": t.trial_id, "program": spec.program, "trial_dir": str(tdir), "command": cmd,
                     "cwd": os.getcwd(), "env": share, "timesteps": _timesteps(t),
                     "stop_file": str((out / STOP_FILE).resolve())})
    if args.print_commands:
        for j in jobs:
            print(shlex.join(j["command"]))
        return 0
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # before Tune is imported: its tables off (verbose=0)
    t0 = time.time()
    ray = _init_ray(args, spec)
    t_init = time.time() - t0
    from ray import tune

    interrupted = {"flag": False}
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"  # ours below tells Tune (SIGUSR1) and remembers it
    os.environ["TUNE_DISABLE_STRICT_METRIC_CHECKING"] = "1"  # a trial stopped by a SIGINT ends with no metrics

    stop_file = out / STOP_FILE
    stop_file.unlink(missing_ok=True)

    def stop_tune_when_trials_ended():  # each running trial first lets its program save its checkpoint
        deadline = time.time() + 120
        while time.time() < deadline and any((out / "trials").glob("*.running")):
            time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGUSR1)  # Tune's own "stop the experiment" signal

    def on_sigint(sig, frame):
        interrupted["flag"] = True
        print("vapf-sweep: interrupted; stopping the running trials (Ctrl-C again aborts at once; continue with "
              "--resume)", file=sys.stderr, flush=True)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        stop_file.touch()
        threading.Thread(target=stop_tune_when_trials_ended, daemon=True).start()

    previous = signal.signal(signal.SIGINT, on_sigint)
    scheduler = None
    if spec.scheduler is not None:
        from ray.tune.schedulers import ASHAScheduler

        scheduler = ASHAScheduler(time_attr="timesteps", max_t=max(_timesteps(t) for t in trials),
                                  grace_period=spec.scheduler.grace_period,
                                  reduction_factor=spec.scheduler.reduction_factor)
    storage = (out / "ray").resolve()
    attempt = len(list(storage.glob("tune-*"))) if storage.is_dir() else 0
    tuner = tune.Tuner(
        tune.with_resources(_run_trial, {"cpu": spec.cpus_per_trial}),
        param_space={"trial": tune.grid_search(jobs)},
        tune_config=tune.TuneConfig(metric=spec.metric, mode=spec.mode, scheduler=scheduler, reuse_actors=True,
                                    max_concurrent_trials=spec.max_concurrent,
                                    trial_dirname_creator=lambda tr: f"trial_{tr.config['trial']['trial_id']}"),
        run_config=tune.RunConfig(name=f"tune-{attempt}", storage_path=str(storage), verbose=0,
                                  callbacks=[_make_callback(spec, trials, out, rows, interrupted)],
                                  failure_config=tune.FailureConfig(max_failures=0)),
    )
    try:
        tuner.fit()
    finally:
        signal.signal(signal.SIGINT, previous)
        ray.shutdown()
        stop_file.unlink(missing_ok=True)
    wall = time.time() - t0
    write_table(spec, trials, out, rows)
    finished = [t for t in trials if t.trial_id in rows and rows[t.trial_id]["status"] in ("done", "stopped")]
    failed = [t.trial_id for t in trials if t.trial_id in rows and rows[t.trial_id]["status"] == "error"]
    ran = [rows[j["trial_id"]] for j in jobs if j["trial_id"] in rows]
    own, cpu = (sum(r.get(k) or 0.0 for r in ran) for k in ("trial_seconds", "trial_cpu_seconds"))
    print(f"vapf-sweep: {len(finished)} of {len(trials)} trials finished in {wall:.1f} s (Ray start {t_init:.1f} s, "
          f"the trials' own commands {own:.1f} s, their CPU time {cpu:.1f} s); table in {out / 'results.csv'}",
          flush=True)
    best = _read_json(out / "best.json")
    if best:
        print(f"vapf-sweep: best {spec.metric} = {_fmt(best['value'])}: trial {best['trial_id']} "
              f"({', '.join(f'{k}={_fmt(v)}' for k, v in best['swept'].items())}); {out / 'best.json'}")
    if failed:
        print(f"vapf-sweep: {len(failed)} trial(s) failed: {', '.join(failed)} (their trials/ID.log); --resume reruns them",
              file=sys.stderr)
    if interrupted["flag"] or len(finished) + len(failed) < len(trials):
        print(f"vapf-sweep: {len(trials) - len(finished)} trial(s) not finished; continue with: "
              f"vapf-sweep {shlex.quote(str(args.file))} --resume --out {shlex.quote(str(out))}", file=sys.stderr)
        return 130 if interrupted["flag"] else 1
    return 1 if failed else 0


# ----------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vapf-sweep", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Ray Tune trials of vapf-train or vapf-eval over the search space of a YAML/JSON file\n"
                    "(the file's schema: docs/sweeps.md, or the docstring of vapf_env.train.sweep_space).",
        epilog="output directory (--out):\n"
               "  sweep.json              the validated file and the list of trials (what --resume checks)\n"
               "  results.csv, .json      one row per finished trial: its swept values, the §6 metrics (the means\n"
               "                          over its episodes; train: its last held-out evaluation), status (done,\n"
               "                          stopped by ASHA, error), trial_seconds, run_dir and the command\n"
               "  best.json               the best finished trial by the file's metric/mode, with its full params\n"
               "  trials/ID/              the trial's run directory (train: vapf-train's layout; eval: eval.json)\n"
               "                          and result.json (written when it finished)\n"
               "  trials/ID.log           the trial's output (each attempt's command first)\n"
               "  ray/                    Ray Tune's own experiment state")
    p.add_argument("file", type=Path, help="the sweep file (.yaml, .yml or .json)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/sweeps/NAME)")
    p.add_argument("--workers", type=int, default=None,
                   help="local Ray only: trials at once (Ray gets workers x cpus_per_trial CPUs; default: every CPU)")
    p.add_argument("--address", default=None,
                   help="a running Ray cluster (auto, or ray://HOST:PORT); default: RAY_ADDRESS, else a local Ray")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out: run only its unfinished trials")
    p.add_argument("--overwrite", action="store_true", help="replace the sweep in a non-empty --out")
    p.add_argument("--pin-threads", action=argparse.BooleanOptionalAction, default=True,
                   help="pin each trial's numba/OpenMP/torch threads to its CPU share (--no-pin-threads: every "
                        "trial uses every core, for measuring oversubscription)")
    p.add_argument("--print-commands", action="store_true",
                   help="print the trials' commands (those left, with --resume) and exit without Ray")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite exclude each other")
    if args.workers is not None and args.workers < 1:
        parser.error("--workers must be >= 1")
    if not args.print_commands:  # before anything is written
        from vapf_env.train.cli import require_extra

        try:
            require_extra("ray.tune", "sweep", "vapf-sweep")
        except ImportError as exc:
            raise SystemExit(f"vapf-sweep: {exc}") from None
    try:
        return run_sweep(args)
    except ValueError as exc:
        raise SystemExit(f"vapf-sweep: {exc}") from None


if __name__ == "__main__":
    sys.exit(main())
