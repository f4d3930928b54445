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


