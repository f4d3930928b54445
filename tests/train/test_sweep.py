"""vapf-sweep: the sweep file's validation (ValueError naming the file and the field) and its
deterministic expansion (no Ray needed), a 2-trial sweep of vapf-eval through Ray Tune, and
--resume after a SIGINT mid-sweep (the Ray tests skip without the sweep extra)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from vapf_env.train.sweep_space import expand, load_sweep, parse_sweep, trial_argv

ROOT = Path(__file__).resolve().parents[2]

EVAL_SPEC = {"program": "eval", "fixed": {"policy": "composite", "scenario": "paper", "seeds": "0-1"},
             "search": {"env.k_o": {"grid": [3, 10]}}}
TRAIN_SPEC = {"program": "train", "seed": 7, "num_samples": 3, "fixed": {"timesteps": 2048, "env": {"k_v": 2}},
              "search": {"scale": {"grid": [0.4, 0.8]}, "learning_rate": {"loguniform": [1e-4, 1e-3]},
                         "residual_gate": {"uniform": [0.5, 2.0]}, "seed": {"randint": [0, 9]},
                         "expert": {"choice": ["composite", "conventional"]}}}


def _write(tmp_path: Path, data, name="space.yaml") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data) if name.endswith(".json") else yaml.safe_dump(data))
    return path


def _with(base: dict, **changes) -> dict:
    out = json.loads(json.dumps(base))
    for dotted, value in changes.items():
        *parents, last = dotted.split("__")
        d = out
        for k in parents:
            d = d.setdefault(k, {})
        if value is None:
            d.pop(last, None)
        else:
            d[last] = value
    return out


BAD = [  # (the file's contents, the field the message must name, a fragment of the reason)
    (_with(EVAL_SPEC, program="bench"), "program", "train, eval"),
    (_with(EVAL_SPEC, colour="red"), "colour", "unknown field"),
    (_with(EVAL_SPEC, search=None), "search", "non-empty"),
    (_with(EVAL_SPEC, metric="speed"), "metric", "unknown metric"),
    (_with(EVAL_SPEC, num_samples=0), "num_samples", "> 0"),
    (_with(EVAL_SPEC, scheduler={"type": "asha"}), "scheduler", "training trials"),
    (_with(EVAL_SPEC, search__seed={"grid": [1]}), "search.seed", "unknown vapf-eval option"),
    (_with(EVAL_SPEC, search__json={"grid": ["x.json"]}), "search.json", "unknown vapf-eval option"),
    (_with(EVAL_SPEC, search__k_o={"grid": [3]}), "search.k_o", "env.KEY"),
    (_with(EVAL_SPEC, fixed__policy=None, search__policy={"grid": ["composite", "nonsense"]}), "search.policy",
     "unknown policy"),
    (_with(EVAL_SPEC, fixed__policy="all"), "fixed.policy", "one policy"),
    (_with(EVAL_SPEC, fixed__scenario="atlantis"), "fixed.scenario", "atlantis"),
    (_with(EVAL_SPEC, search={"env.k_o": {"grid": [-1]}}), "search.env.k_o", "k_o"),
    (_with(EVAL_SPEC, search={"env.k_o": {"gird": [3]}}), "search.env.k_o", "unknown domain"),
    (_with(EVAL_SPEC, search={"env.k_o": 3}), "search.env.k_o", "fixed"),
    (_with(EVAL_SPEC, fixed__env={"k_0": 3}), "fixed.env.k_0", "k_0"),
    (_with(TRAIN_SPEC, search__learning_rate={"loguniform": [0, 1e-3]}), "search.learning_rate", "0 < lo"),
    (_with(TRAIN_SPEC, search__learning_rate={"uniform": [1e-3]}), "search.learning_rate", "[lo, hi]"),
    (_with(TRAIN_SPEC, search__learning_rate={"grid": [-1.0]}), "search.learning_rate", "learning-rate"),
    (_with(TRAIN_SPEC, search__n_steps={"grid": ["many"]}), "search.n_steps", "invalid int"),
    (_with(TRAIN_SPEC, search__run_dir={"grid": ["a"]}), "search.run_dir", "set by vapf-sweep"),
    (_with(TRAIN_SPEC, search__lr={"grid": [1e-3]}), "search.lr", "unknown vapf-train option"),
    (_with(TRAIN_SPEC, fixed__eval_freq=0), "fixed.eval_freq", "eval_freq > 0"),
    (_with(TRAIN_SPEC, fixed__scale=0.5), "search.scale", "also in fixed"),
    (_with(TRAIN_SPEC, scheduler={"type": "hyperband"}), "scheduler.type", "asha"),
    (_with(TRAIN_SPEC, scheduler={"type": "asha", "reduction_factor": 1}), "scheduler.reduction_factor", "> 1"),
]


@pytest.mark.parametrize("data,field,reason", BAD, ids=[f"{b[1]}:{b[2]}" for b in BAD])
def test_bad_sweep_files_name_the_file_and_the_field(tmp_path, data, field, reason):
    path = _write(tmp_path, data)
    with pytest.raises(ValueError) as info:
        load_sweep(path)
    msg = str(info.value)
    assert msg.startswith("space.yaml: "), msg
    assert field in msg and reason in msg, msg


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ValueError, match="missing.yaml: cannot read"):
        load_sweep(tmp_path / "missing.yaml")
    (tmp_path / "broken.json").write_text("{program: eval")
    with pytest.raises(ValueError, match="broken.json: not valid JSON"):
        load_sweep(tmp_path / "broken.json")
    (tmp_path / "list.yaml").write_text("- program: eval\n")
    with pytest.raises(ValueError, match="list.yaml: expected a mapping"):
        load_sweep(tmp_path / "list.yaml")


def test_expansion_is_a_seeded_grid_times_samples(tmp_path):
    spec = load_sweep(_write(tmp_path, TRAIN_SPEC, "space.json"))
    trials = expand(spec)
    assert [t.trial_id for t in trials] == [f"{i:03d}" for i in range(6)]  # 2 grid points x 3 samples
    assert [t.swept["scale"] for t in trials] == [0.4] * 3 + [0.8] * 3
    assert list(trials[0].swept) == list(TRAIN_SPEC["search"])  # file order
    for t in trials:
        assert 1e-4 <= t.params["learning_rate"] <= 1e-3 and 0.5 <= t.params["residual_gate"] <= 2.0
        assert t.params["seed"] in range(10) and t.params["expert"] in ("composite", "conventional")
        assert t.params["timesteps"] == 2048 and t.params["env.k_v"] == 2
    assert len({t.params["learning_rate"] for t in trials}) == 6  # drawn per trial
    assert expand(parse_sweep(TRAIN_SPEC)) == expand(parse_sweep(TRAIN_SPEC))  # no global RNG
    assert expand(parse_sweep(_with(TRAIN_SPEC, seed=8)))[0].params != trials[0].params
    argv = trial_argv("train", trials[0].params)
    assert ["--env", "k_v=2"] == argv[argv.index("--env"):argv.index("--env") + 2]
    assert "--learning-rate" in argv and "--residual-gate" in argv


def test_shipped_examples_are_valid():
    for name in ("sweep_residual.yaml", "sweep_eval.yaml"):
        assert expand(load_sweep(ROOT / "examples" / name))


def test_missing_ray_names_the_extra(tmp_path):
    path = _write(tmp_path, EVAL_SPEC)
    code = ("import sys; sys.modules['ray'] = None; from vapf_env.train.sweep import main; "
            f"main([{str(path)!r}, '--out', {str(tmp_path / 'out')!r}])")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and 'pip install "vapf-env[sweep]"' in proc.stderr, proc.stderr
    assert not (tmp_path / "out").exists()  # nothing written


# ----------------------------------------------------------------------------- through Ray
def _sweep(*args, **kw):
    return subprocess.run([sys.executable, "-m", "vapf_env.train.sweep", *map(str, args)], capture_output=True,
                          text=True, timeout=300, **kw)


@pytest.mark.slow  # (starts Ray: about 12 s; `-m "not slow"` stays under 2 minutes on 2 cores)
def test_two_trial_eval_sweep(tmp_path):
    pytest.importorskip("ray.tune")
    from vapf_env.train.callbacks import summarise

    path = _write(tmp_path, EVAL_SPEC)
    proc = _sweep(path, "--out", tmp_path / "out", "--workers", "2")  # (a 300 s hang guard)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = tmp_path / "out"
    rows = json.loads((out / "results.json").read_text())
    assert [r["trial_id"] for r in rows] == ["000", "001"] and [r["env.k_o"] for r in rows] == [3, 10]
    for r in rows:  # the table holds vapf-eval's own records, summarised
        records = json.loads((out / "trials" / r["trial_id"] / "eval.json").read_text())
        assert {rec["env_overrides"]["k_o"] for rec in records} == {r["env.k_o"]} and r["episodes"] == 2
        assert r["formation_error_mean"] == pytest.approx(summarise(records)["formation_error_mean"])
        assert r["status"] == "done" and r["command"].startswith("vapf-eval --policy composite")
    assert (out / "results.csv").read_text().splitlines()[0].startswith("trial_id,status,env.k_o,")
    best = json.loads((out / "best.json").read_text())
    assert best["value"] == min(r["formation_error_mean"] for r in rows)
    assert "trial 000 (env.k_o=3)" in proc.stdout and "formation_error_mean=" in proc.stdout  # as they arrive


@pytest.mark.slow
def test_resume_after_sigint_runs_only_the_unfinished_trials(tmp_path):
    pytest.importorskip("ray.tune")
    spec = _with(EVAL_SPEC, search={"env.k_o": {"grid": [3, 4, 5, 10]}}, fixed__seeds="0-3")
    path = _write(tmp_path, spec)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "vapf_env.train.sweep", str(path), "--out", str(out),
                             "--workers", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 240
    while not (out / "trials" / "000" / "result.json").exists():
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[0]
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    text = proc.communicate(timeout=120)[0]
    assert proc.returncode == 130, text
    assert "--resume" in text
    finished = {p.parent.name: p.stat().st_mtime_ns for p in (out / "trials").glob("*/result.json")}
    assert "000" in finished and len(finished) < 4, (finished, text)
    rows = json.loads((out / "results.json").read_text())
    assert sorted(r["trial_id"] for r in rows) == sorted(finished)  # the table of what finished
    resumed = _sweep(path, "--out", out, "--resume", "--workers", "1")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"{len(finished)} already finished" in resumed.stdout
    for tid, mtime in finished.items():  # not run again
        assert (out / "trials" / tid / "result.json").stat().st_mtime_ns == mtime
        assert (out / "trials" / f"{tid}.log").read_text().count("$ ") == 1
        assert f"vapf-sweep: trial {tid} (" not in resumed.stdout  # no result line (the best line may name it)
    rows = json.loads((out / "results.json").read_text())
    assert [r["trial_id"] for r in rows] == ["000", "001", "002", "003"]
    assert all(r["status"] == "done" and r["episodes"] == 4 for r in rows)
    again = _sweep(path, "--out", out, "--resume")
    assert again.returncode == 0 and "nothing left to run" in again.stdout, again.stdout + again.stderr
    refused = _sweep(path, "--out", out)  # a non-empty --out needs --resume or --overwrite
    assert refused.returncode != 0 and "--resume" in refused.stderr
    # a changed file is not resumed into the old directory
    changed = _write(tmp_path, _with(spec, search={"env.k_o": {"grid": [3, 4]}}), "changed.yaml")
    refused = _sweep(changed, "--out", out, "--resume")
    assert refused.returncode != 0 and "no longer expands" in refused.stderr
