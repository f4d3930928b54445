"""vapf-train: argument parsing and tiny PPO / SAC runs (budgets of a few thousand steps)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import vapf_env  # noqa: E402
from agents.residual import ResidualPolicy  # noqa: E402
from train.train import Args, main, parse_args  # noqa: E402

# short episodes so that the smoke runs see autoresets and the evaluations are quick
TINY = ["--env", "horizon=2.0", "--eval-scenarios", "paper", "--eval-seeds", "0", "--no-progress"]


def test_parse_args_defaults_and_errors():
    a = parse_args([])
    assert (a.algo, a.residual, a.scenario, a.expert) == ("ppo", True, "random", "composite")
    assert a.scale == Args().scale
    b = parse_args(["--algo", "sac", "--no-residual", "--num-envs", "4", "--timesteps", "10", "--seed", "3",
                    "--eval-seeds", "5-7,9", "--env", "k_o=0.7", "--env", "leader=composite"])
    assert (b.algo, b.residual, b.num_envs, b.timesteps, b.seed) == ("sac", False, 4, 10, 3)
    assert b.eval_seeds == (5, 6, 7, 9)
    assert b.overrides == {"k_o": 0.7, "leader": "composite"}
    for bad in (["--num-envs", "0"], ["--algo", "dqn"], ["--scale", "-1"], ["--env", "novalue"],
                ["--scenario", "papr"], ["--eval-scenarios", "forest,nope"], ["--env", "k_zz=1"],
                ["--env", "k_o=-1"]):
        with pytest.raises(SystemExit):
            parse_args(bad)


def test_ppo_residual_smoke_run(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["--timesteps", "2048", "--num-envs", "2", "--n-steps", "256", "--batch-size", "256",
                 "--n-epochs", "2", "--eval-freq", "1024", "--run-dir", str(run), "--seed", "1", *TINY]) == 0
    assert "saved" in capsys.readouterr().out
    ckpt = run / "residual_ppo.zip"
    assert ckpt.is_file()
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == "ppo" and cfg["residual"] is True
    assert cfg["residual_config"] == {"scale": 0.8, "gate": 1.5, "fade": "formation"}  # ResidualConfig()
    assert cfg["scenario"] == "random" and cfg["expert"] == "composite"
    assert cfg["env_config"]["horizon"] == 2.0 and cfg["timesteps_done"] >= 2048
    hist = json.loads((run / "eval.json").read_text())
    steps = [h["timesteps"] for h in hist]
    assert steps[0] == 0 and steps[-1] >= 2048 and len(steps) >= 3
    assert all(np.isfinite(h["formation_error_mean"]) for h in hist)
    assert (run / "eval.csv").read_text().startswith("timesteps,phase,scenario")
    assert (run / "learning_curve.png").stat().st_size > 1000
    # the t = 0 evaluation (the expert) is the first "best"; best/ loads like the final checkpoint
    assert hist[0].get("best") is True
    assert json.loads((run / "best" / "config.json").read_text())["best_timesteps"] >= 0
    ResidualPolicy.load(run / "best" / "residual_ppo.zip")
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").rglob("*"))
    # the checkpoint loads and acts
    policy = ResidualPolicy.load(ckpt)
    env = vapf_env.parallel_env("paper", horizon=2.0)
    env.reset(seed=0)
    acts = policy.actions(env)
    assert set(acts) == set(env.possible_agents)
    assert all(np.all(np.abs(a) <= 1) for a in acts.values())
    # vapf-eval's loader accepts it
    from train.eval import make_policy

    assert isinstance(make_policy(f"residual:{ckpt}"), ResidualPolicy)


def test_training_is_seeded(tmp_path):
    outs = []
    for k in range(2):
        run = tmp_path / f"r{k}"
        main(["--timesteps", "512", "--num-envs", "1", "--n-steps", "256", "--batch-size", "128", "--n-epochs", "1",
              "--eval-freq", "0", "--run-dir", str(run), "--seed", "7", *TINY])
        from stable_baselines3 import PPO

        outs.append(PPO.load(str(run / "residual_ppo.zip"), device="cpu").policy.action_net.weight.detach().numpy())
    np.testing.assert_array_equal(outs[0], outs[1])
    assert np.any(outs[0] != 0)  # it learned something away from the zero init


@pytest.mark.slow
def test_sac_residual_smoke_run(tmp_path):
    run = tmp_path / "sac"
    main(["--algo", "sac", "--timesteps", "600", "--num-envs", "1", "--warmup-steps", "50", "--batch-size", "64",
          "--buffer-size", "5000", "--eval-freq", "0", "--run-dir", str(run), *TINY])
    ckpt = run / "residual_sac.zip"
    assert ckpt.is_file()
    from stable_baselines3 import SAC

    model = SAC.load(str(ckpt), device="cpu")
    assert model.num_timesteps >= 600
    policy = ResidualPolicy.load(ckpt)
    core = vapf_env.FormationCore("paper", num_envs=2, horizon=2.0)
    core.reset(seed=0)
    out = policy(core.state)
    assert out.shape == (2, 3, 3) and np.all(np.isfinite(out))


@pytest.mark.slow
def test_ppo_from_scratch_smoke_run(tmp_path):
    run = tmp_path / "scratch"
    main(["--no-residual", "--timesteps", "1024", "--num-envs", "1", "--n-steps", "256", "--batch-size", "256",
          "--eval-freq", "0", "--run-dir", str(run), *TINY])
    policy = ResidualPolicy.load(run / "scratch_ppo.zip")
    assert policy.expert is None and not policy.residual
    core = vapf_env.FormationCore("paper", num_envs=1, horizon=2.0)
    core.reset(seed=0)
    assert policy(core.state).shape == (1, 3, 3)
    assert Path(run / "config.json").is_file()




def test_every_option_is_declared_once_with_help_and_default_and_help_skips_torch():
    """Args is the one declaration: the parser has one option per field, each with its help text
    and default in --help, and --help documents the run directory without importing torch."""
    import dataclasses
    import subprocess
    import sys

    from train.train import build_parser

    fields = dataclasses.fields(Args)
    actions = [a for a in build_parser()._actions if a.dest != "help"]
    assert [a.dest for a in actions] == [f.name for f in fields]
    for a in actions:
        assert a.help and "(default: " in a.help and a.help.count("(default: ") == 1, a.dest
    code = ("import sys\nfrom train.train import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules, 'imported'\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for word in ("config.json", "best/NAME.zip", "tb/", "eval.csv", "learning_curve.png", "--eval-seeds SEEDS",
                 "(default: 1000-1007)", "--no-success-termination", "(default: 0.8)"):
        assert word in " ".join(proc.stdout.split()), word  # argparse wraps the help


def test_the_shipped_command_parses_to_the_shipped_settings():
    """models/config.json's ``command`` gives every setting its ``args`` recorded; what the
    recorded args hold beyond Args are the options removed after v0.1-lab, at neutral values."""
    import shlex

    from agents.residual import REMOVED_OPTIONS

    shipped = json.loads((Path(__file__).resolve().parents[2] / "models" / "config.json").read_text())
    words = shlex.split(shipped["command"])
    assert words[0] == "vapf-train"
    args = json.loads(json.dumps(dataclasses_asdict(parse_args(words[1:]))))
    recorded = shipped["args"]
    assert {k: recorded[k] for k in args} == args
    assert set(recorded) - set(args) == {"slot_error_obs", "leader_accel_obs", "residual_common", "use_sde",
                                         "sde_sample_freq", "teacher_gate", "teacher_fade"}
    assert all(recorded[k] == v for k, v in REMOVED_OPTIONS.items() if k in recorded)
    from train.train import residual_config

    assert residual_config(parse_args(words[1:])).to_dict() == {"scale": 0.8, "gate": 1.5, "fade": "formation"}


def dataclasses_asdict(obj):
    import dataclasses

    return dataclasses.asdict(obj)
