"""Tiny runs of ``vapf-eval`` (train/eval.py) through ``main()`` and one subprocess."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from helpers import LEGACY_MODEL
from train.cli import announce_compile
from train.eval import main, parse_seeds
from vapf_env.metrics import METRIC_NAMES


def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,3,5") == [0, 3, 5]
    assert parse_seeds("0-1,5") == [0, 1, 5]
    for bad in ("", "a-b", "3-1", "-1", "1..4", "1,,2"):
        with pytest.raises(ValueError):
            parse_seeds(bad)


def test_main_json_and_plot(tmp_path, capsys):
    out = tmp_path / "out.json"
    rc = main(["--scenario", "collinear", "--policy", "composite,leader-follower", "--seeds", "0,2",
               "--json", str(out), "--plot", str(tmp_path / "figs"), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "composite" in text and "leader-follower" in text and "±" in text
    recs = json.loads(out.read_text())
    assert len(recs) == 4
    for r in recs:
        assert {"scenario", "policy", "seed"} <= set(r)
        assert set(METRIC_NAMES) <= set(r)
    assert sorted({r["seed"] for r in recs}) == [0, 2]
    pngs = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert len(pngs) == 2 and all(p.startswith("collinear_") for p in pngs)


@pytest.mark.parametrize("cold", [True, False])
def test_a_cold_kernel_cache_is_announced(cold, monkeypatch, capsys):
    """The first run after an install compiles the numba kernels (about a minute, with the progress
    bar at 0 %): vapf-eval says so on stderr; with the kernels cached it does not."""
    nb = pytest.importorskip("vapf_env._numba")
    from vapf_env import backend

    monkeypatch.setattr(nb, "CACHE_WARM", not cold)
    with backend.use_backend("numba"):
        assert backend.kernels_compile_first() is cold
        assert main(["--scenario", "collinear", "--policy", "composite", "--seeds", "0", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert ("vapf-eval: compiling the numba kernels" in err) is cold
    with backend.use_backend("numba"):
        announce_compile("vapf-train")  # (vapf-train and vapf-bench call it before their first steps)
    assert ("vapf-train: compiling the numba kernels" in capsys.readouterr().err) is cold
    with backend.use_backend("numpy"):
        assert not backend.kernels_compile_first()  # the numpy backend compiles nothing
        announce_compile("vapf-train")
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("args, word", [
    (["--policy", "nope"], "valid policies"),
    (["--scenario", "nowhere"], "built-in scenarios"),
    (["--seeds", "1-x"], "seed"),
])
def test_bad_args(args, word, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args + ["--no-progress"])
    assert exc.value.code == 2
    assert word in capsys.readouterr().err


def test_residual_hook_errors_clearly(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--policy", f"residual:{tmp_path / 'missing.zip'}", "--seeds", "0", "--no-progress"])
    assert exc.value.code == 2
    assert "residual" in capsys.readouterr().err


def test_subprocess_console_entry(tmp_path):
    out = tmp_path / "o.json"
    proc = subprocess.run([sys.executable, "-m", "vapf_env.train.eval", "--scenario", "moving", "--policy", "conventional",
                           "--seeds", "0", "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "conventional" in proc.stdout
    assert len(json.loads(out.read_text())) == 1


def test_env_overrides_reach_env_and_experts_and_are_recorded(tmp_path, capsys):
    out = tmp_path / "o.json"
    assert main(["--scenario", "paper", "--policy", "composite-paper", "--seeds", "0", "--env", "k_o=20", "--env",
                 "delta0=1", "--env", "formation_radius=r_a", "--json", str(out), "--no-progress"]) == 0
    assert "env overrides: k_o=20, delta0=1, formation_radius='r_a'" in capsys.readouterr().out
    (rec,) = json.loads(out.read_text())
    assert rec["env_overrides"] == {"k_o": 20, "delta0": 1, "formation_radius": "r_a"}
    # the followers act with the env's k_o and δ0 too (v0.1-lab's law: 28.06 m / 0.740 m, the leader
    # only), scored as v0.1-lab scored (the template at r_a)
    assert round(rec["path_length"], 2) == 26.79 and round(rec["formation_error_mean"], 3) == 0.439
    assert main(["--scenario", "paper", "--policy", "composite", "--seeds", "0", "--json", str(out),
                 "--no-progress"]) == 0
    assert json.loads(out.read_text())[0]["env_overrides"] == {}


@pytest.mark.parametrize("args, word", [
    (["--env", "k_zz=1"], "unknown env option 'k_zz'"),
    (["--env", "k_o=-1"], "k_o must be >= 0"),
    (["--env", "leader=rigid"], "leader mode"),
    (["--env", "novalue"], "KEY=VALUE"),
])
def test_bad_env_overrides(args, word, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--policy", "composite", "--seeds", "0", "--no-progress", *args])
    assert exc.value.code == 2
    assert word in capsys.readouterr().err


def test_a_gain_override_the_shipped_residual_was_not_trained_with_is_refused(capsys):
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[2] / "models" / "residual_ppo.zip"
    pytest.importorskip("stable_baselines3")
    if not shipped.exists():
        pytest.skip("models/residual_ppo.zip not trained yet")
    assert main(["--policy", f"residual:{shipped}", "--seeds", "0", "--env", "k_o=20", "--no-progress"]) == 2
    assert "gains" in capsys.readouterr().err


# ----------------------------------------------------------------------------- nothing lost
def test_unwritable_outputs_are_refused_before_any_episode_runs(tmp_path, capsys, monkeypatch):
    import train.eval as ev

    ran = []
    monkeypatch.setattr(ev, "rollout", lambda *a, **k: ran.append(1) or ([], None))
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    for flag, target, word in (("--json", blocker / "out.json", "cannot write into"),
                               ("--plot", blocker / "figs", "cannot write into"),
                               ("--json", tmp_path, "is a directory")):
        with pytest.raises(SystemExit) as exc:
            main(["--policy", "composite", "--seeds", "0", "--no-progress", flag, str(target)])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and flag in err and word in err
    assert not ran


def test_a_policy_that_fails_on_one_scenario_loses_nothing_else(tmp_path, capsys):
    """The shipped residual (N = 3) does not fit hexagon9 (N = 9): the other tables are printed
    and every finished record is written, and the exit status says something failed."""
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[2] / "models" / "residual_ppo.zip"
    pytest.importorskip("stable_baselines3")
    if not shipped.exists():
        pytest.skip("models/residual_ppo.zip not shipped")
    out = tmp_path / "o.json"
    rc = main(["--scenario", "paper", "hexagon9", "--policy", f"composite,residual:{shipped}", "--seeds", "0",
               "--json", str(out), "--no-progress", "--env", "horizon=2.0"])
    cap = capsys.readouterr()
    assert rc == 2
    assert "scenario paper" in cap.out and "scenario hexagon9" in cap.out  # hexagon9's composite row
    assert f"residual:{shipped} runs in its checkpoint's env" not in cap.out  # (trained in the default env)
    assert "hexagon9 / residual" in cap.err and "observation shape" in cap.err
    recs = json.loads(out.read_text())
    assert sorted((r["scenario"], r["policy"].split(":")[0]) for r in recs) == [
        ("hexagon9", "composite"), ("paper", "composite"), ("paper", "residual")]


def test_a_checkpoint_from_before_the_feedback_is_scored_in_its_own_env_and_says_so(capsys):
    """The model shipped until 0.4 (tests/agents/data/shipped_v0.2, gains without k_f): vapf-eval
    builds its env with k_f = 0 and prints so."""
    pytest.importorskip("stable_baselines3")
    legacy = LEGACY_MODEL
    assert main(["--scenario", "paper", "--policy", f"residual:{legacy}", "--seeds", "0", "--no-progress",
                 "--env", "horizon=1.0"]) == 0
    assert f"residual:{legacy} runs in its checkpoint's env: k_f=0.0" in capsys.readouterr().out


def test_a_failing_figure_loses_no_results(tmp_path, capsys, monkeypatch):
    import train.plots

    def broken(*a, **k):
        raise OSError("No space left on device")

    monkeypatch.setattr(train.plots, "plot_trace", broken)
    out = tmp_path / "o.json"
    rc = main(["--scenario", "collinear", "--policy", "composite,conventional", "--seeds", "0", "--json", str(out),
               "--plot", str(tmp_path / "figs"), "--no-progress", "--env", "horizon=2.0"])
    cap = capsys.readouterr()
    assert rc == 2 and "No space left" in cap.err
    assert "conventional" in cap.out and len(json.loads(out.read_text())) == 2


def test_policy_lists_split_at_commas_before_a_policy_only():
    """``residual:A,residual:B`` is two policies wherever it stands in a list; a comma inside a
    checkpoint path that is not followed by a policy stays in the path."""
    from train.eval import expand_policies

    assert expand_policies(["residual:a.zip,residual:b.zip"]) == ["residual:a.zip", "residual:b.zip"]
    assert expand_policies(["composite,residual:x,y.zip,teacher:edge-on"]) == [
        "composite", "residual:x,y.zip", "teacher:edge-on"]
    assert expand_policies(["residual:a.zip,all"])[1:] == ["composite", "composite-paper", "conventional",
                                                           "leader-follower"]
