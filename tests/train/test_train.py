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
    code = ("import sys\nfrom vapf_env.train.train import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules, 'imported'\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for word in ("config.json", "best/NAME.zip", "tb/", "eval.csv", "learning_curve.png", "--eval-seeds SEEDS",
                 "(default: 1000-1007)", "--no-success-termination", "(default: 0.8)"):
        assert word in " ".join(proc.stdout.split()), word  # argparse wraps the help


def test_the_shipped_command_parses_to_the_shipped_settings(tmp_path):
    """models/config.json's ``command`` gives every setting its ``args`` recorded; what the
    recorded args hold beyond Args are the options removed after v0.1-lab, at neutral values."""
    import shlex

    from agents.residual import REMOVED_OPTIONS

    shipped = json.loads((Path(__file__).resolve().parents[2] / "models" / "config.json").read_text())
    words = shlex.split(shipped["command"])
    assert words[0] == "vapf-train"
    i = words.index("--run-dir")  # (the run directory it wrote may exist here: parse with a fresh one)
    words[i + 1] = str(tmp_path / "run")
    args = json.loads(json.dumps(dataclasses_asdict(parse_args(words[1:]))))
    recorded = dict(shipped["args"], run_dir=args["run_dir"])
    # options added after the shipped run steer a run (checkpoints, resume), not what it computes
    later = {"checkpoint_freq", "resume", "overwrite", "expert_observation"}
    assert args["expert_observation"] is False  # (added later; off in the shipped run)
    assert {k: recorded[k] for k in args if k not in later} == {k: v for k, v in args.items() if k not in later}
    assert not args["resume"] and not args["overwrite"]
    assert set(recorded) - set(args) <= {"slot_error_obs", "leader_accel_obs", "residual_common", "use_sde",
                                         "sde_sample_freq", "teacher_gate", "teacher_fade"}
    assert all(recorded[k] == v for k, v in REMOVED_OPTIONS.items() if k in recorded)
    from train.train import residual_config

    assert residual_config(parse_args(words[1:])).to_dict() == {"scale": 0.8, "gate": 1.5, "fade": "formation"}


def dataclasses_asdict(obj):
    import dataclasses

    return dataclasses.asdict(obj)


# ----------------------------------------------------------------------------- run directories, resume
RUN = ["--num-envs", "2", "--n-steps", "32", "--batch-size", "64", "--n-epochs", "2", "--eval-freq", "192",
       "--seed", "5", *TINY]


def test_an_existing_run_dir_is_refused_unless_resume_or_overwrite(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["--timesteps", "192", "--run-dir", str(run), *RUN]) == 0
    before = (run / "residual_ppo.zip").read_bytes()
    with pytest.raises(SystemExit):
        parse_args(["--run-dir", str(run)])
    assert "exists and is not empty; pass --resume" in capsys.readouterr().err
    assert (run / "residual_ppo.zip").read_bytes() == before  # nothing was touched
    for bad, word in ((["--resume", "--overwrite"], "exclude each other"), (["--resume"], "the run has completed"),
                      (["--resume", "--algo", "sac"], "needs --algo ppo")):
        with pytest.raises(SystemExit):
            parse_args(["--run-dir", str(run), *bad])
        assert word in capsys.readouterr().err
    (run / "mine.txt").write_text("a file of the user's")
    assert main(["--timesteps", "192", "--run-dir", str(run), "--overwrite", "--learning-rate", "1e-3", *RUN]) == 0
    assert (run / "mine.txt").is_file()  # --overwrite deletes only what vapf-train writes
    assert json.loads((run / "config.json").read_text())["args"]["learning_rate"] == 1e-3
    assert not list(run.glob(".*tmp*")) and not (run / "checkpoint").exists()


def _interrupt_at(monkeypatch, call: int, sig=None):
    """Send ``sig`` (SIGINT) to this process during the ``call``-th VecFormationEnv step."""
    import os
    import signal

    from vapf_env.vec_env import VecFormationEnv

    orig = VecFormationEnv.step_wait
    count = {"n": 0}

    def step_wait(self):
        count["n"] += 1
        if count["n"] == call:
            os.kill(os.getpid(), sig or signal.SIGINT)
        return orig(self)

    monkeypatch.setattr(VecFormationEnv, "step_wait", step_wait)


def _weights(path):
    from agents.checkpoint import read_weights

    return {k: v.numpy() for k, v in read_weights(path).items()}


def test_bc_teacher_keeps_the_clone_before_ppo_in_bc(tmp_path):
    run = tmp_path / "run"
    bc = ["--bc-teacher", "edge-on", "--bc-steps", "128", "--bc-rounds", "1", "--bc-epochs", "1"]
    assert main(["--timesteps", "128", "--run-dir", str(run), *RUN, "--learning-rate", "1e-2", *bc]) == 0
    clone, final = _weights(run / "bc" / "residual_ppo.zip"), _weights(run / "residual_ppo.zip")
    cfg = json.loads((run / "bc" / "config.json").read_text())
    assert cfg["bc"]["rounds"] and "train_seconds" not in cfg  # written after BC, before PPO
    ResidualPolicy.load(run / "bc" / "residual_ppo.zip")  # vapf-eval --policy residual:RUN/bc/NAME.zip scores it
    head = [k for k in clone if k.startswith("action_net")]
    assert head and any(clone[k].any() for k in head)  # BC moved the zero-initialised head
    assert not all(np.array_equal(clone[k], final[k]) for k in clone)  # and PPO moved it again
    assert main(["--timesteps", "128", "--run-dir", str(run), "--overwrite", *RUN, "--learning-rate", "1e-2"]) == 0
    assert not (run / "bc").exists()  # --overwrite clears it with the rest of the run


@pytest.mark.parametrize("bc", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["ppo", "bc+ppo"])
def test_a_signal_saves_a_checkpoint_and_resume_ends_with_the_uninterrupted_model(tmp_path, monkeypatch, capsys, bc):
    import signal

    extra = ["--bc-teacher", "edge-on", "--bc-steps", "240", "--bc-rounds", "2", "--bc-epochs", "1"] if bc else []
    args = ["--timesteps", "768", "--checkpoint-freq", "384", *RUN, *extra]
    full = tmp_path / "full"
    assert main(["--run-dir", str(full), *args]) == 0
    run = tmp_path / "stopped"
    _interrupt_at(monkeypatch, 40 + 40 * bc, signal.SIGTERM)  # 40th PPO step: second rollout (BC steps 40)
    with pytest.raises(SystemExit) as stop:
        main(["--run-dir", str(run), *args])
    assert stop.value.code == 143 and "stopped by SIGTERM" in capsys.readouterr().out
    monkeypatch.undo()
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["stopped"] == {"signal": "SIGTERM", "timesteps": 240} and not (run / "residual_ppo.zip").exists()
    ckpt = run / "checkpoint" / "residual_ppo.zip"
    assert json.loads((run / "checkpoint" / "config.json").read_text())["checkpoint_timesteps"] == 192
    ResidualPolicy.load(ckpt)  # what was saved is a model vapf-eval can score
    assert main(["--run-dir", str(run), "--resume", *args]) == 0
    assert "resumed" in capsys.readouterr().out
    a, b = _weights(full / "residual_ppo.zip"), _weights(run / "residual_ppo.zip")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    strip = lambda h: [{k: v for k, v in r.items() if k != "eval_seconds"} for r in h]  # noqa: E731
    assert strip(json.loads((run / "eval.json").read_text())) == strip(json.loads((full / "eval.json").read_text()))
    assert not (run / "checkpoint").exists()  # removed when the run completed


def test_resume_refuses_other_options_and_a_periodic_checkpoint_is_written(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    args = ["--timesteps", "768", "--checkpoint-freq", "192", *RUN]
    _interrupt_at(monkeypatch, 75)  # third rollout: the periodic checkpoint of its start is there already
    with pytest.raises(SystemExit):
        main(["--run-dir", str(run), *args])
    monkeypatch.undo()
    state = run / "checkpoint" / "state.pt"
    assert state.is_file()
    with pytest.raises(SystemExit, match=r"differ from the run's config.json: \['learning_rate'\]"):
        main(["--run-dir", str(run), "--resume", "--learning-rate", "1e-3", *args])


@pytest.mark.slow
def test_ppo_from_scratch_with_the_expert_observed(tmp_path):
    """--no-residual --expert-observation: config.json records the expert and expert_observation,
    the loaded policy observes the expert's action and applies the network's action unchanged
    (no residual), and --expert-observation without --no-residual is refused."""
    from vapf_env.residual import expert_actions, residual_observation
    from vapf_env.observation import observe_followers

    with pytest.raises(SystemExit):
        parse_args(["--expert-observation"])
    run = tmp_path / "observed"
    main(["--no-residual", "--expert-observation", "--timesteps", "512", "--num-envs", "1", "--n-steps", "256",
          "--batch-size", "256", "--eval-freq", "512", "--run-dir", str(run), *TINY])
    phases = [h["phase"] for h in json.loads((run / "eval.json").read_text())]
    assert phases[0] == "untrained" and set(phases[1:]) == {"rl"}  # not "expert": nothing here is the expert
    config = json.loads((run / "config.json").read_text())
    assert config["residual"] is False and config["expert"] == "composite" and config["expert_observation"] is True
    policy = ResidualPolicy.load(run / "scratch_observed_ppo.zip")
    assert policy.residual is None and policy.expert is not None and policy.expert_observation
    core = vapf_env.FormationCore("paper", num_envs=2, horizon=2.0)
    core.reset(seed=0)
    obs = residual_observation(observe_followers(core.state), core.state, expert_actions(policy.expert, core.state))
    assert obs.shape[-1] == config["obs_dim"]
    raw, _ = policy.model.predict(obs.reshape(-1, obs.shape[-1]), deterministic=True)
    np.testing.assert_array_equal(policy(core.state), np.clip(np.asarray(raw, np.float64), -1, 1).reshape(2, 3, 3))
    with pytest.raises(ValueError, match="'expert_observation' needs an expert"):
        ResidualPolicy(policy.model, config, expert=None)
    with pytest.raises(ValueError, match="'expert_observation' must be a bool"):
        ResidualPolicy(policy.model, dict(config, expert_observation="yes"), expert=policy.expert)
