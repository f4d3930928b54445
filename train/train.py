"""``vapf-train``: train an SB3 PPO (default) or SAC policy on the batched :class:`VecFormationEnv`,
as a residual on top of an APF expert (default) or from scratch (docs/residual-learning.md).

Every option is declared once, as a field of :class:`Args` (its help text in the field's
metadata); the command line is generated from it (:func:`train.cli.dataclass_parser`).

The shipped ``models/residual_ppo.zip`` was trained by the command recorded in
``models/config.json`` (key ``command``): behaviour cloning (DAgger) of the hand-written
:class:`agents.teacher.EdgeOnTeacher` (``--bc-teacher edge-on``) into a residual faded by the
formation's clearance (the default :class:`vapf_env.config.ResidualConfig`: ``--scale 0.8
--residual-gate 1.5 --residual-fade formation``) that sees only the formation's relative state
(``--policy-obs``), then PPO fine-tuning; ``best/`` keeps the best held-out checkpoint (the expert,
the BC policy and every PPO evaluation compete).

Without ``--bc-teacher`` PPO starts from the expert (zero-initialised action head):
``reward_progress=0`` (the followers cannot move the env's virtual leader, so the shared
leader-progress term is pure noise to them) and ``reward_collision=100`` (with γ = 0.98 a penalty
of 10 is not worse than carrying on with −E per step) were the settings of those runs.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from vapf_env.agents.checkpoint import save_checkpoint, write_json
from vapf_env.train.callbacks import (_checkpoint_callback, _make_callback, _progress_callback, evaluate,
                                      plot_learning_curve)
from vapf_env.train.cli import announce_compile, dataclass_parser, from_namespace, option, parse_seeds

__all__ = ["Args", "parse_args", "main", "evaluate", "plot_learning_curve", "residual_config", "RUN_DIR_LAYOUT"]

#: the ``--help`` epilog: what a run directory holds
RUN_DIR_LAYOUT = """\
run directory (--run-dir):
  config.json         the run's settings: env_config (the EnvConfig, with --env applied), residual and
                      residual_config (the ResidualConfig of --scale/--residual-gate/--residual-fade), expert,
                      scenario, algo, args (every option), command, obs_dim, num_followers,
                      policy_obs_indices (with --policy-obs), bc (with --bc-teacher: teacher and rounds),
                      train_seconds and timesteps_done (at the end)
  NAME.zip            the final SB3 checkpoint (carrying the hash of config.json: vapf-eval refuses a mismatch); NAME is --name, default residual_ppo, residual_sac,
                      scratch_ppo or scratch_sac (scratch_observed_ppo / _sac with --expert-observation). Evaluate with vapf-eval --policy residual:RUN_DIR/NAME.zip
  best/NAME.zip       the best held-out checkpoint so far that is no less safe than the expert, with
  best/config.json    config.json plus best_timesteps and best_score (mean held-out formation error)
  bc/NAME.zip         with --bc-teacher: the behaviour-cloned policy before any PPO update (bc/config.json beside)
  checkpoint/         the last resumable checkpoint (NAME.zip, config.json, state.pt, actions.npy), written at
                      a rollout start every --checkpoint-freq timesteps and on SIGINT/SIGTERM or an error;
                      vapf-train --resume continues from it; removed when the run completes
  tb/                 TensorBoard logs (tensorboard --logdir RUN_DIR/tb), eval/<scenario>/<metric> included
  eval.json, eval.csv the held-out metrics (--eval-scenarios x --eval-seeds, every --eval-freq timesteps, at
                      the start and at the end): timesteps, phase (expert, untrained, bc, rl), scenario, episodes,
                      collision_episodes, the episode metrics' means, eval_seconds, best
  learning_curve.png  held-out formation error, success and collision rate against timesteps

A non-empty --run-dir is refused unless --resume or --overwrite is given; every file is written atomically.

example: vapf-train --run-dir runs/try --timesteps 200000 --env k_v=3 --env reward_collision=100
(--env overrides reach the env's leader and the expert's followers alike: the expert takes the env's gains)"""


def _words(text: str) -> tuple:
    return tuple(x for x in text.split(",") if x)


def _ints(text: str) -> tuple:
    return tuple(int(x) for x in text.split(",") if x)


def _seed_list(text: str) -> tuple:
    try:
        return tuple(parse_seeds(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass
class Args:
    """Command-line options of ``vapf-train``: one field per option (``--field-name``)."""

    algo: str = option("ppo", "SB3 algorithm", choices=("ppo", "sac"))
    residual: bool = option(True, "learn a residual on top of --expert (--no-residual: a policy from scratch)")
    expert_observation: bool = option(False, "with --no-residual: a policy from scratch that observes --expert's "
                                             "action (VecFormationEnv(expert_observation=True)); not added to "
                                             "its action")
    expert: str = option("composite", "the expert of residual mode (or of --expert-observation)",
                         choices=("composite", "conventional", "leader-follower"))
    scenario: str = option("random", "training scenario (name or file); random is domain-randomised")
    num_envs: int = option(16, "B environments; SB3 sees B*N lanes")
    timesteps: int = option(200_000, "total lane-steps (SB3 timesteps)")
    seed: int = option(0, "seed of torch/numpy and of the training environments (env i gets seed + i)")
    run_dir: str = option("runs/residual_ppo", "output directory (layout below)")
    name: str | None = option(None, "checkpoint name without .zip (None: residual_<algo> or scratch_<algo>)")
    scale: float = option(0.8, "residual scale: applied = clip(expert + scale*w*a, -1, 1) (ResidualConfig.scale, > 0)")
    residual_gate: float = option(1.5, "fade the residual out by the normalised clearance delta to the nearest "
                                       "cylinder, w = clip(delta / gate, 0, 1) (ResidualConfig.gate; 0: off)")
    residual_fade: str = option("formation", "whose clearance fades the residual: each follower's own, or the "
                                             "smallest of the formation's (ResidualConfig.fade)",
                                choices=("own", "formation"))
    learning_rate: float = option(3e-4, "learning rate")
    n_steps: int = option(256, "PPO rollout length per lane")
    batch_size: int = option(1024, "minibatch size (SAC: at most 256)")
    n_epochs: int = option(5, "PPO epochs per rollout")
    gamma: float = option(0.99, "discount factor")
    ent_coef: float = option(0.0, "PPO entropy coefficient")
    log_std_init: float = option(-2.0, "initial log sigma of the residual (PPO) / SAC log-std bias")
    success_termination: bool = option(True, "end training episodes on success (the env default); "
                                             "--no-success-termination runs them to the horizon, so the policy "
                                             "also trains on the formation at rest after the goal")
    bc_teacher: str | None = option(None, "warm-start the residual by behaviour cloning (DAgger) of this "
                                          "hand-written teacher before PPO (None: no BC)", choices=("edge-on",))
    bc_steps: int = option(1_000_000, "lane-steps of BC data over all rounds (not counted in --timesteps)")
    bc_rounds: int = option(4, "DAgger rounds (round 0 acts with the teacher, later ones with the policy)")
    bc_epochs: int = option(10, "passes over the labels after each round")
    teacher_kc: float = option(8.0, "edge-on teacher centroid gain k_c [1/s^2]")
    teacher_kcd: float = option(6.0, "edge-on teacher centroid damping k_cd [1/s]")
    teacher_ks: float = option(8.0, "edge-on teacher slot gain k_s [1/s^2]")
    teacher_ksd: float = option(5.0, "edge-on teacher slot damping k_sd [1/s]")
    teacher_apex: float = option(0.0, "edge-on teacher angle of the first slot in the plane [deg] (0: ahead)")
    policy_obs: tuple | None = option(None, "comma-separated observation parts the networks see, field names or "
                                            "obstacles.K.FEATURE (e.g. leader_rel_position,others,"
                                            "obstacles.0.clearance); None: all", parse=_words, metavar="PARTS")
    net_arch: tuple = option((64, 64), "hidden layer sizes, comma-separated", parse=_ints, metavar="SIZES")
    warmup_steps: int = option(500, "SAC: vector steps of expert-only (zero-residual) transitions put in the "
                                    "replay buffer first")
    buffer_size: int = option(200_000, "SAC replay buffer size")
    eval_freq: int = option(100_000, "evaluate every this many timesteps (and at the start and the end); 0: never")
    eval_scenarios: tuple = option(("forest", "paper"), "held-out evaluation scenarios, comma-separated",
                                   parse=_words, metavar="NAMES")
    eval_seeds: tuple = option(tuple(range(1000, 1008)), "held-out seeds, e.g. 1000-1007 or 3,5,9",
                               parse=_seed_list, metavar="SEEDS", show="1000-1007")
    progress: bool = option(True, "show a progress bar")
    device: str = option("cpu", "torch device")
    torch_threads: int = option(1, "torch threads")
    checkpoint_freq: int = option(100_000, "save a resumable checkpoint (checkpoint/) every this many timesteps, at "
                                           "the start of a rollout; one is also saved on SIGINT/SIGTERM or an error "
                                           "(0: only then)")
    resume: bool = option(False, "continue the run in --run-dir from checkpoint/ (same options as the run; PPO ends "
                                 "with the same model as an uninterrupted run)")
    overwrite: bool = option(False, "replace the run in a non-empty --run-dir (its vapf-train files are deleted "
                                    "first)")
    overrides: dict = option(help="EnvConfig option, gain or reward_* weight, repeatable (e.g. --env k_v=3)",
                             flag="--env", append=True, default_factory=dict, show="none")


def build_parser() -> argparse.ArgumentParser:
    """The ``vapf-train`` parser, generated from :class:`Args`."""
    return dataclass_parser(Args, prog="vapf-train", epilog=RUN_DIR_LAYOUT,
                            description="Train an SB3 PPO (default) or SAC policy on the batched VecFormationEnv,\n"
                                        "as a residual on top of an APF expert (default) or from scratch.")


def parse_args(argv: Sequence[str] | None = None) -> Args:
    p = build_parser()
    args = from_namespace(Args, p.parse_args(argv))
    for name in ("num_envs", "timesteps", "n_steps", "batch_size", "n_epochs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    from vapf_env.validation import MAX_NUM_ENVS

    if args.num_envs > MAX_NUM_ENVS:
        p.error(f"--num-envs must be at most {MAX_NUM_ENVS} (MAX_NUM_ENVS), got {args.num_envs}")
    for name in ("learning_rate", "gamma", "scale", "residual_gate", "ent_coef", "log_std_init", "teacher_kc",
                 "teacher_kcd", "teacher_ks", "teacher_ksd", "teacher_apex"):
        if not np.isfinite(getattr(args, name)):
            p.error(f"--{name.replace('_', '-')} must be finite, got {getattr(args, name)!r}")
    if not 0 < args.gamma <= 1 or not args.learning_rate > 0:
        p.error(f"--gamma must be in (0, 1] and --learning-rate > 0, got {args.gamma!r}, {args.learning_rate!r}")
    if args.eval_freq < 0:
        p.error("--eval-freq must be >= 0")
    if args.checkpoint_freq < 0:
        p.error("--checkpoint-freq must be >= 0")
    problem = check_run_dir(args)
    if problem:
        p.error(problem)
    try:
        residual_config(args)
    except ValueError as exc:
        p.error(f"--scale / --residual-gate / --residual-fade: {exc}")
    if args.expert_observation and args.residual:
        p.error("--expert-observation needs --no-residual (in residual mode the expert is observed already)")
    if args.bc_teacher is not None:
        if args.algo != "ppo" or not args.residual:
            p.error("--bc-teacher needs --algo ppo in residual mode")
        for name in ("bc_steps", "bc_rounds", "bc_epochs"):
            if getattr(args, name) < 1:
                p.error(f"--{name.replace('_', '-')} must be >= 1")
        try:
            _teacher(args)
        except ValueError as exc:
            p.error(f"--bc-teacher {args.bc_teacher}: {exc}")
    from vapf_env.config import EnvConfig
    from vapf_env.scenarios import get_scenario

    for scn in (args.scenario, *args.eval_scenarios):
        try:
            get_scenario(scn)
        except (KeyError, ValueError, FileNotFoundError) as exc:
            p.error(f"scenario {scn!r}: {exc.args[0] if exc.args else exc}")
    try:
        EnvConfig.from_overrides(**args.overrides)
    except (KeyError, ValueError, TypeError) as exc:
        p.error(f"--env: {exc.args[0] if exc.args else exc}")
    return args


#: what vapf-train writes in a run directory (what --overwrite deletes)
RUN_FILES = ("config.json", "best", "bc", "tb", "eval.json", "eval.csv", "learning_curve.png", "checkpoint",
             ".checkpoint.tmp", ".checkpoint.old")


def _ckpt_name(args: Args) -> str:
    default = "residual" if args.residual else ("scratch_observed" if args.expert_observation else "scratch")
    return f"{args.name or default + '_' + args.algo}.zip"


def check_run_dir(args: Args) -> str | None:
    """Why ``args.run_dir`` cannot be used as asked (None if it can): a non-empty directory
    without ``--resume`` / ``--overwrite``, both flags, or ``--resume`` with nothing to resume."""
    run = Path(args.run_dir)
    if args.resume and args.overwrite:
        return "--resume and --overwrite exclude each other"
    if run.exists() and not run.is_dir():
        return f"--run-dir {run} exists and is not a directory"
    busy = run.is_dir() and any(run.iterdir())
    if args.resume:
        if args.algo != "ppo":
            return "--resume needs --algo ppo (SAC's replay buffer is not checkpointed)"
        if not (run / "checkpoint" / "state.pt").is_file():
            done = (run / _ckpt_name(args)).is_file()
            return (f"--resume: {run} has no resumable checkpoint (checkpoint/state.pt)"
                    + ("; the run has completed" if done else ""))
    elif busy and not args.overwrite:
        return (f"--run-dir {run} exists and is not empty; pass --resume to continue that run or --overwrite "
                "to replace it")
    return None


def residual_config(args: Args):
    """The run's :class:`vapf_env.config.ResidualConfig` (``--scale``, ``--residual-gate``,
    ``--residual-fade``), used by the env, the teacher and config.json alike."""
    from vapf_env.config import ResidualConfig

    return ResidualConfig(scale=args.scale, gate=args.residual_gate, fade=args.residual_fade)


def _teacher(args: Args):
    """The BC teacher of ``args`` (``--bc-teacher``), with the run's residual config."""
    from vapf_env.agents import make_expert
    from vapf_env.agents.teacher import TEACHERS

    return TEACHERS[args.bc_teacher](ks=args.teacher_ks, ksd=args.teacher_ksd, apex=args.teacher_apex,
                                     kc=args.teacher_kc, kcd=args.teacher_kcd, residual=residual_config(args),
                                     expert=make_expert(args.expert))


# ----------------------------------------------------------------------------- main
def _prepare_run_dir(args: Args, run_dir: Path) -> None:
    if args.overwrite and run_dir.is_dir():
        import shutil

        for entry in (*RUN_FILES, _ckpt_name(args)):
            target = run_dir / entry
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)


def train(args: Args) -> Path:
    problem = check_run_dir(args)  # parse_args checked it too; the directory may have changed since
    if problem:
        raise SystemExit(f"vapf-train: {problem}")
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.utils import set_random_seed

    from vapf_env.agents import make_expert
    from vapf_env.agents.checkpoint import RUN_CONTROL_ARGS, CheckpointError, config_digest
    from vapf_env.agents.residual import expert_warmup, policy_kwargs, policy_record, write_config
    from vapf_env.train.resume import CHECKPOINT_DIR, ActionLog, StopOnSignal, read_checkpoint, restore
    from vapf_env.vec_env import VecFormationEnv

    announce_compile("vapf-train")
    # --- seeding: one explicit block
    set_random_seed(args.seed)
    torch.set_num_threads(max(1, args.torch_threads))

    run_dir = Path(args.run_dir)
    name = _ckpt_name(args)[:-len(".zip")]
    expert = make_expert(args.expert) if args.residual or args.expert_observation else None
    overrides = dict(args.overrides)
    if expert is not None:
        overrides.setdefault("leader", expert.leader_mode)
    venv = VecFormationEnv(num_envs=args.num_envs, scenario=args.scenario, seed=args.seed, expert=expert,
                           residual=residual_config(args) if args.residual else None,
                           expert_observation=args.expert_observation, terminate_on_success=args.success_termination, **overrides)
    obs_indices = None
    if args.policy_obs:
        try:
            obs_indices = venv.layout.indices(args.policy_obs)
        except KeyError as exc:
            raise SystemExit(f"vapf-train: --policy-obs: {exc.args[0]}") from None
    config = write_config(
        None, env_config=venv.config, scenario=args.scenario, algo=args.algo, residual=venv.residual,
        expert=args.expert if expert is not None else None, num_followers=venv.num_followers,
        expert_observation=args.expert_observation,
        policy=policy_record(args.net_arch, args.log_std_init, obs_indices),
        extra={"checkpoint": f"{name}.zip", "args": asdict(args),
               "command": shlex.join(["vapf-train", *sys.argv[1:]]) if sys.argv[0].endswith("vapf-train") else None})
    state = None
    if args.resume:
        old = json.loads((run_dir / "config.json").read_text())
        if config_digest(old) != config_digest(config):
            was, now = old.get("args", {}), json.loads(json.dumps(config["args"], default=str))
            diff = sorted(k for k in set(was) | set(now) if k not in RUN_CONTROL_ARGS and was.get(k) != now.get(k))
            raise SystemExit(f"vapf-train: --resume: these options differ from the run's config.json: "
                             f"{diff or 'none of the options; its env or policy settings do'}")
        try:
            state = read_checkpoint(run_dir, f"{name}.zip", config)
        except CheckpointError as exc:
            raise SystemExit(f"vapf-train: {exc}") from None
        config = dict(old, resumed=int(state["num_timesteps"]))
    else:
        _prepare_run_dir(args, run_dir)
    write_json(run_dir / "config.json", config)
    log = ActionLog(venv) if args.algo == "ppo" else None
    env = log if log is not None else venv
    pk = policy_kwargs(args.algo, net_arch=args.net_arch, log_std_init=args.log_std_init, obs_indices=obs_indices)
    if not args.residual:  # from scratch: the default SB3 initialisation
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.sac.policies import SACPolicy

        pk["policy"] = ActorCriticPolicy if args.algo == "ppo" else SACPolicy
    tb = str(run_dir / "tb")
    common = dict(learning_rate=args.learning_rate, gamma=args.gamma, tensorboard_log=tb, seed=args.seed,
                  device=args.device, verbose=0, policy_kwargs=pk["policy_kwargs"])
    if args.algo == "ppo":
        model = PPO(pk["policy"], env, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                    ent_coef=args.ent_coef, **common)
    else:
        model = SAC(pk["policy"], env, buffer_size=args.buffer_size, batch_size=min(args.batch_size, 256),
                    learning_starts=0, train_freq=1, gradient_steps=1, **common)
    callback = _make_callback(args, run_dir, config, lambda: make_expert(args.expert), f"{name}.zip")
    stop = StopOnSignal()
    saver = _checkpoint_callback(args, run_dir, f"{name}.zip", config, log, callback, stop)
    callbacks = [callback, saver] + ([_progress_callback(args.timesteps)] if args.progress else [])
    t0 = time.time()
    with stop:
        try:
            if state is not None:
                callback.init_callback(model)
                restore(model, log, callback, state, run_dir / CHECKPOINT_DIR / f"{name}.zip")
                callback.resumed = True
                if state.get("bc") is not None:
                    config["bc"] = state["bc"]
                print(f"vapf-train: resumed {run_dir} at {model.num_timesteps} timesteps", flush=True)
            else:
                if args.algo == "sac" and args.residual and args.warmup_steps > 0:
                    expert_warmup(model, args.warmup_steps)
                if args.bc_teacher is not None:
                    from vapf_env.agents.residual import behaviour_clone

                    callback.init_callback(model)
                    if args.eval_freq > 0:
                        callback.run_eval(phase="expert", log=False)  # the baseline of best/ selection
                    teacher = _teacher(args)
                    t_bc = time.time()
                    bc = behaviour_clone(model, env, teacher, args.bc_steps, rounds=args.bc_rounds,
                                         epochs=args.bc_epochs, seed=args.seed,
                                         log=lambda rec: print(f"vapf-train: BC {rec}", flush=True))
                    config["bc"] = {"teacher": repr(teacher), "rounds": bc, "seconds": round(time.time() - t_bc, 1)}
                    # the clone before any PPO update: its own row in the tables (what RL adds is the rest)
                    (run_dir / "bc").mkdir(exist_ok=True)
                    save_checkpoint(model, run_dir / "bc" / f"{name}.zip", config)
                    write_json(run_dir / "bc" / "config.json", config)
            model.learn(total_timesteps=args.timesteps - model.num_timesteps, callback=callbacks, tb_log_name=name,
                        reset_num_timesteps=state is None)
        except Exception as exc:  # an error (not a second signal, which aborts): keep what was done
            where = saver.save("error")
            if where is not None:
                print(f"vapf-train: {type(exc).__name__}: saved a checkpoint in {where} (vapf-train --resume "
                      "continues it)", file=sys.stderr, flush=True)
            raise
    if stop.requested is not None:
        where = saver.save(stop.requested)
        config["stopped"] = {"signal": stop.requested, "timesteps": int(model.num_timesteps)}
        write_json(run_dir / "config.json", config)
        venv.close()
        print(f"vapf-train: stopped by {stop.requested} at {model.num_timesteps} timesteps; "
              + (f"checkpoint in {where}; continue with --resume" if where else "nothing to checkpoint yet"))
        raise SystemExit(130 if stop.requested == "SIGINT" else 143)
    ckpt = run_dir / f"{name}.zip"
    save_checkpoint(model, ckpt, config)
    config.pop("stopped", None)
    config["train_seconds"] = round(time.time() - t0, 1)
    config["timesteps_done"] = int(model.num_timesteps)
    write_json(run_dir / "config.json", config)
    import shutil

    shutil.rmtree(run_dir / CHECKPOINT_DIR, ignore_errors=True)
    venv.close()
    print(f"vapf-train: saved {ckpt} ({model.num_timesteps} timesteps in {config['train_seconds']} s)")
    if callback.history:
        for h in callback.history[-len(args.eval_scenarios):]:
            print(f"  eval {h['scenario']}: formation_error_mean={h['formation_error_mean']:.4f} "
                  f"success={h['success']:.2f} collisions={h['collisions']:.2f}")
    return ckpt


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    from vapf_env.train.cli import require_extra

    try:  # before anything is written or run
        for module in ("torch", "stable_baselines3", "tensorboard"):
            require_extra(module, "train", "vapf-train")
    except ImportError as exc:
        raise SystemExit(f"vapf-train: {exc}") from None
    train(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
