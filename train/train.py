"""``vapf-train``: train an SB3 PPO (default) or SAC policy on the batched :class:`VecFormationEnv`,
as a residual on top of an APF expert (default) or from scratch.

The shipped ``models/residual_ppo.zip`` was trained by the command in the README (section
"Residual learning"; it is also recorded in ``models/config.json``): behaviour cloning (DAgger)
of the hand-written :class:`agents.residual.EdgeOnTeacher` (``--bc-teacher edge-on``) into a
residual faded by the formation's clearance (``--residual-gate 1.5 --residual-fade formation``)
that sees only the formation's relative state (``--policy-obs``), then PPO fine-tuning; ``best/`` keeps the best
held-out checkpoint (the expert, the BC policy and every PPO evaluation compete).

Without ``--bc-teacher`` PPO starts from the expert (zero-initialised action head):
``reward_progress=0`` (the followers cannot move the env's virtual leader, so the shared
leader-progress term is pure noise to them) and ``reward_collision=100`` (with γ = 0.98 a penalty
of 10 is not worse than carrying on with −E per step) were the settings of those runs.

The run directory receives ``config.json`` (env config, scenario, scale, algo, all arguments),
the checkpoint ``<name>.zip`` (``residual_ppo.zip`` by default), TensorBoard logs under ``tb/``,
``eval.json`` / ``eval.csv`` (the SPEC §6 metrics on held-out seeds at every evaluation),
``best/`` (the best evaluated checkpoint that is no less safe than the expert, with its config) and
``learning_curve.png``. ``vapf-eval --policy residual:RUN_DIR/residual_ppo.zip`` evaluates it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from train.cli import parse_override, parse_seeds

__all__ = ["Args", "parse_args", "main", "evaluate", "plot_learning_curve"]

#: metrics averaged over the held-out episodes in eval.json / eval.csv
EVAL_KEYS = ("formation_error_mean", "formation_error_max", "path_length", "collisions", "local_minima",
             "success", "time_to_goal", "min_clearance", "reconfiguration_time", "control_effort")


@dataclass
class Args:
    """Command-line options of ``vapf-train``."""

    algo: str = "ppo"
    """``ppo`` (default) or ``sac``."""
    residual: bool = True
    """learn a residual on top of ``--expert`` (``--no-residual``: from scratch)."""
    expert: str = "composite"
    """the expert of residual mode (``composite``, ``conventional``, ``leader-follower``)."""
    scenario: str = "random"
    """training scenario (name or file); ``random`` is domain-randomised."""
    num_envs: int = 16
    """B environments; SB3 sees B·N lanes."""
    timesteps: int = 200_000
    """total lane-steps (SB3 timesteps)."""
    seed: int = 0
    """seed of torch/numpy and of the training environments (env i gets seed + i)."""
    run_dir: str = "runs/residual_ppo"
    """output directory."""
    name: str | None = None
    """checkpoint name without .zip (default ``residual_<algo>`` or ``scratch_<algo>``)."""
    scale: float = 0.8
    """residual scale: applied = clip(expert + scale·w·a, -1, 1) (ResidualConfig.scale)."""
    learning_rate: float = 3e-4
    n_steps: int = 256
    """PPO rollout length per lane."""
    batch_size: int = 1024
    n_epochs: int = 5
    gamma: float = 0.99
    ent_coef: float = 0.0
    log_std_init: float = -2.0
    """initial log σ of the residual (PPO) / SAC log-std bias."""
    success_termination: bool = True
    """End training episodes on success (the env default). --no-success-termination runs them to
    the horizon, so the policy also trains on the formation at rest after the goal."""
    bc_teacher: str | None = None
    """warm-start the residual by behaviour cloning (DAgger) from this hand-written teacher before
    PPO (``edge-on``: :class:`agents.residual.EdgeOnTeacher`); None: no BC."""
    bc_steps: int = 1_000_000
    """lane-steps of BC data (over all rounds; not counted in --timesteps)."""
    bc_rounds: int = 4
    bc_epochs: int = 10
    teacher_kc: float = 8.0
    """EdgeOnTeacher centroid gain k_c [1/s²]."""
    teacher_kcd: float = 6.0
    """EdgeOnTeacher centroid damping k_cd [1/s]."""
    teacher_ks: float = 8.0
    """EdgeOnTeacher slot gain k_s [1/s²]."""
    teacher_ksd: float = 5.0
    """EdgeOnTeacher slot damping k_sd [1/s]."""
    teacher_apex: float = 0.0
    """EdgeOnTeacher angle of the first slot in the edge-on plane [deg] (0: ahead of the leader)."""
    residual_gate: float = 1.5
    """fade the residual out by the normalised clearance to the nearest cylinder: × clip(δ / gate,
    0, 1), δ of the follower or of the formation (see --residual-fade) (0: off)."""
    residual_fade: str = "formation"
    """whose clearance fades the residual: ``own`` (each follower's) or ``formation`` (the smallest
    of the environment's followers)."""
    policy_obs: tuple | None = None
    """the networks see only these observation parts (field names or ``obstacles.K.FEATURE``;
    :class:`agents.residual.ObsSelect`); None: all of it."""
    net_arch: tuple = (64, 64)
    warmup_steps: int = 500
    """SAC/TD3: vector steps of expert-only (zero-residual) transitions put in the replay buffer."""
    buffer_size: int = 200_000
    eval_freq: int = 100_000
    """evaluate every this many timesteps (and at the start and the end); 0 disables."""
    eval_scenarios: tuple = ("forest", "paper")
    eval_seeds: tuple = tuple(range(1000, 1008))
    """held-out seeds (the shipped model's report uses seeds 0-19 of forest, never seen)."""
    progress: bool = True
    device: str = "cpu"
    torch_threads: int = 1
    overrides: dict = field(default_factory=dict)
    """EnvConfig overrides (``--env KEY=VALUE``)."""


def _seed_list(text: str) -> tuple:
    try:
        return tuple(parse_seeds(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_args(argv: Sequence[str] | None = None) -> Args:
    d = Args()
    p = argparse.ArgumentParser(prog="vapf-train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--algo", choices=("ppo", "sac"), default=d.algo)
    p.add_argument("--residual", action=argparse.BooleanOptionalAction, default=d.residual,
                   help="residual on top of --expert (--no-residual: from scratch)")
    p.add_argument("--expert", default=d.expert, choices=("composite", "conventional", "leader-follower"))
    p.add_argument("--scenario", default=d.scenario)
    p.add_argument("--num-envs", type=int, default=d.num_envs)
    p.add_argument("--timesteps", type=int, default=d.timesteps)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--run-dir", default=d.run_dir)
    p.add_argument("--name", default=None)
    p.add_argument("--scale", type=float, default=d.scale)
    p.add_argument("--learning-rate", type=float, default=d.learning_rate)
    p.add_argument("--n-steps", type=int, default=d.n_steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--n-epochs", type=int, default=d.n_epochs)
    p.add_argument("--gamma", type=float, default=d.gamma)
    p.add_argument("--ent-coef", type=float, default=d.ent_coef)
    p.add_argument("--log-std-init", type=float, default=d.log_std_init)
    p.add_argument("--success-termination", action=argparse.BooleanOptionalAction, default=d.success_termination,
                   help="end training episodes on success (evaluation always does)")
    p.add_argument("--bc-teacher", choices=("edge-on",), default=d.bc_teacher,
                   help="behaviour-clone this hand-written teacher (DAgger) before PPO")
    p.add_argument("--bc-steps", type=int, default=d.bc_steps, help="lane-steps of BC data")
    p.add_argument("--bc-rounds", type=int, default=d.bc_rounds)
    p.add_argument("--bc-epochs", type=int, default=d.bc_epochs)
    p.add_argument("--teacher-kc", type=float, default=d.teacher_kc)
    p.add_argument("--teacher-kcd", type=float, default=d.teacher_kcd)
    p.add_argument("--teacher-ks", type=float, default=d.teacher_ks, help="edge-on teacher slot gain [1/s²]")
    p.add_argument("--teacher-ksd", type=float, default=d.teacher_ksd, help="edge-on teacher slot damping [1/s]")
    p.add_argument("--teacher-apex", type=float, default=d.teacher_apex,
                   help="edge-on teacher: angle of the first slot in the plane [deg]")
    p.add_argument("--residual-gate", type=float, default=d.residual_gate,
                   help="fade the residual out within this normalised clearance of a cylinder (0: off)")
    p.add_argument("--residual-fade", choices=("own", "formation"), default=d.residual_fade,
                   help="fade by each follower's clearance or the formation's smallest (default: own)")
    p.add_argument("--policy-obs", type=lambda s: tuple(x for x in s.split(",") if x), default=d.policy_obs,
                   help="comma-separated observation parts the networks see (e.g. "
                        "leader_rel_position,others,obstacles.0.clearance); default: all")
    p.add_argument("--net-arch", type=lambda s: tuple(int(x) for x in s.split(",")), default=d.net_arch)
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--buffer-size", type=int, default=d.buffer_size)
    p.add_argument("--eval-freq", type=int, default=d.eval_freq)
    p.add_argument("--eval-scenarios", type=lambda s: tuple(x for x in s.split(",") if x), default=d.eval_scenarios)
    p.add_argument("--eval-seeds", type=_seed_list, default=d.eval_seeds, help="e.g. 1000-1007")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=d.progress)
    p.add_argument("--device", default=d.device)
    p.add_argument("--torch-threads", type=int, default=d.torch_threads)
    p.add_argument("--env", dest="overrides", type=parse_override, action="append", default=[],
                   metavar="KEY=VALUE", help="EnvConfig override, repeatable (e.g. --env k_v=3)")
    ns = p.parse_args(argv)
    kw = vars(ns)
    kw["overrides"] = dict(kw["overrides"])
    args = Args(**kw)
    for name in ("num_envs", "timesteps", "n_steps", "batch_size", "n_epochs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.eval_freq < 0:
        p.error("--eval-freq must be >= 0")
    try:
        residual_config(args)
    except ValueError as exc:
        p.error(f"--scale / --residual-gate / --residual-fade: {exc}")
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


def residual_config(args: Args):
    """The run's :class:`vapf_env.config.ResidualConfig` (``--scale``, ``--residual-gate``,
    ``--residual-fade``), used by the env, the teacher and config.json alike."""
    from vapf_env.config import ResidualConfig

    return ResidualConfig(scale=args.scale, gate=args.residual_gate, fade=args.residual_fade)


def _teacher(args: Args):
    """The BC teacher of ``args`` (``--bc-teacher``), with the run's residual config."""
    from agents import make_expert
    from agents.teacher import TEACHERS

    return TEACHERS[args.bc_teacher](ks=args.teacher_ks, ksd=args.teacher_ksd, apex=args.teacher_apex,
                                     kc=args.teacher_kc, kcd=args.teacher_kcd, residual=residual_config(args),
                                     expert=make_expert(args.expert))


# ----------------------------------------------------------------------------- evaluation
def evaluate(policy, scenario: str, seeds: Sequence[int], **overrides) -> list[dict]:
    """Run ``policy`` (``policy(state) -> (B, N, 3)``, ``leader_mode``) on ``scenario`` for every seed
    as one batch; returns the §6 metric dicts in seed order."""
    from vapf_env.core import FormationCore

    core = FormationCore(scenario, num_envs=len(seeds), leader=policy.leader_mode, **overrides)
    core.seed_lanes([int(s) for s in seeds])
    core.reset()
    if hasattr(policy, "reset"):
        policy.reset()
    done = np.zeros(core.num_envs, dtype=bool)
    out: list = [None] * core.num_envs
    for _ in range(core.horizon_steps):
        res = core.step(np.asarray(policy(core.state), dtype=np.float64) * core.config.a_max)
        fin = (res.terminated | res.truncated) & ~done
        for i in np.nonzero(fin)[0]:
            out[i] = core.episode_metrics(int(i))
        done |= fin
        if done.all():
            break
    return out


def summarise(records: list[dict]) -> dict:
    out = {}
    for k in EVAL_KEYS:
        vals = np.array([float(r[k]) for r in records if k in r and r[k] is not None], dtype=float)
        vals = vals[np.isfinite(vals)]
        out[k] = float(vals.mean()) if len(vals) else float("nan")
    out["collision_episodes"] = int(sum(1 for r in records if r["collisions"] > 0))
    out["episodes"] = len(records)
    return out


def plot_learning_curve(history: list[dict], path: Path, title: str = "") -> None:
    """Held-out formation error (and success) against timesteps; the t = 0 point is the expert."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({h["scenario"] for h in history})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for s in scenarios:
        every = [h for h in history if h["scenario"] == s]
        # with --bc-teacher the expert is evaluated before BC: it is the dashed line, not a point
        hs = [h for h in every if h.get("phase") != "expert"] or every
        x = [h["timesteps"] for h in hs]
        line, = axes[0].plot(x, [h["formation_error_mean"] for h in hs], "o-", label=f"{s}")
        bc = [h for h in hs if h.get("phase") == "bc"]
        if bc:
            axes[0].plot([h["timesteps"] for h in bc], [h["formation_error_mean"] for h in bc], "*",
                         ms=14, color=line.get_color(), label=f"{s}: after BC (t=0)")
        axes[0].axhline(every[0]["formation_error_mean"], ls="--", color=line.get_color(), alpha=0.6,
                        label=f"{s}: expert")
        axes[1].plot(x, [h["success"] for h in hs], "o-", color=line.get_color(), label=f"{s} success")
        axes[1].plot(x, [h["collision_episodes"] / max(h["episodes"], 1) for h in hs], "x:",
                     color=line.get_color(), label=f"{s} collision rate")
    axes[0].set_xlabel("timesteps (lane-steps)")
    axes[0].set_ylabel("formation_error_mean [m]")
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("timesteps (lane-steps)")
    axes[1].set_ylim(-0.05, 1.05)
    axes[1].legend(fontsize=8)
    fig.suptitle(title or "held-out evaluation")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _progress_callback(total: int):
    """A tqdm progress bar over timesteps (SB3's own bar needs ``rich``, not a dependency here)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class TqdmCallback(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, unit="step", desc="vapf-train", dynamic_ncols=True)
            self._last = self.num_timesteps

        def _on_step(self) -> bool:
            self.bar.update(self.num_timesteps - self._last)
            self._last = self.num_timesteps
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return TqdmCallback()


def _make_callback(args: Args, run_dir: Path, config: dict, expert_factory, ckpt_name: str):
    from stable_baselines3.common.callbacks import BaseCallback

    from agents.residual import ResidualPolicy

    class EvalCallback(BaseCallback):
        """Scores the current policy on held-out seeds with the §6 metrics every ``eval_freq``
        timesteps (and at the start and the end); writes eval.json, eval.csv, the curve, and
        logs ``eval/<scenario>/<metric>`` to TensorBoard."""

        def __init__(self):
            super().__init__()
            self.history: list[dict] = []
            self._next = 0
            self.best_score = float("inf")

        def run_eval(self, phase: str | None = None, log: bool = True) -> None:
            """Evaluate now; ``phase`` labels the records (``expert``: the untrained residual,
            ``bc``: after behaviour cloning, ``rl``: during training)."""
            phase = phase or "rl"
            policy = ResidualPolicy(self.model, config, expert_factory() if args.residual else None)
            for scn in args.eval_scenarios:
                t = time.time()
                recs = evaluate(policy, scn, args.eval_seeds, **args.overrides)
                s = summarise(recs)
                s.update(timesteps=int(self.num_timesteps), scenario=scn, eval_seconds=round(time.time() - t, 2),
                         phase=phase)
                self.history.append(s)
                if log:
                    for k in ("formation_error_mean", "success", "collisions", "local_minima", "path_length"):
                        self.logger.record(f"eval/{scn}/{k}", s[k])
            self.select()
            self.write()

        def select(self) -> None:
            """Keep the best checkpoint so far in ``best/``: the lowest held-out formation error
            among evaluations with no more collision episodes and no lower success than the
            expert's (the first evaluation, where the zero-initialised residual is the expert; with
            ``--bc-teacher`` it runs before behaviour cloning)."""
            k = len(args.eval_scenarios)
            now, base = self.history[-k:], self.history[:k]
            ok = all(h["collision_episodes"] <= b["collision_episodes"] and h["success"] >= b["success"] - 1e-9
                     for h, b in zip(now, base))
            score = float(np.mean([h["formation_error_mean"] for h in now]))
            if ok and score < self.best_score:
                self.best_score = score
                best = run_dir / "best"
                best.mkdir(exist_ok=True)
                self.model.save(str(best / ckpt_name))
                (best / "config.json").write_text(json.dumps(
                    dict(config, best_timesteps=int(self.num_timesteps), best_score=score), indent=2,
                    sort_keys=True, default=str))
                for h in now:
                    h["best"] = True

        def write(self) -> None:
            (run_dir / "eval.json").write_text(json.dumps(self.history, indent=2))
            keys = ["timesteps", "phase", "scenario", "episodes", "collision_episodes", *EVAL_KEYS, "eval_seconds", "best"]
            with open(run_dir / "eval.csv", "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
                w.writeheader()
                w.writerows(self.history)
            try:
                plot_learning_curve(self.history, run_dir / "learning_curve.png",
                                    title=f"{args.algo.upper()} {'residual' if args.residual else 'scratch'} "
                                          f"on {args.scenario}")
            except Exception as exc:  # plotting must never kill a training run
                print(f"vapf-train: could not plot the learning curve: {exc}", file=sys.stderr)

        def _on_training_start(self) -> None:
            if args.eval_freq > 0:
                self.run_eval(phase="bc" if args.bc_teacher else "expert")
                self._next = self.num_timesteps + args.eval_freq

        def _on_step(self) -> bool:
            if args.eval_freq > 0 and self.num_timesteps >= self._next:
                self.run_eval()
                self._next = self.num_timesteps + args.eval_freq
            return True

        def _on_training_end(self) -> None:
            if args.eval_freq > 0 and (not self.history or self.history[-1]["timesteps"] != self.num_timesteps):
                self.run_eval()

    return EvalCallback()


# ----------------------------------------------------------------------------- main
def train(args: Args) -> Path:
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.utils import set_random_seed

    from agents import make_expert
    from agents.residual import expert_warmup, policy_kwargs, write_config
    from vapf_env.vec_env import VecFormationEnv

    # --- seeding: one explicit block
    set_random_seed(args.seed)
    torch.set_num_threads(max(1, args.torch_threads))

    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    name = args.name or f"{'residual' if args.residual else 'scratch'}_{args.algo}"
    expert = make_expert(args.expert) if args.residual else None
    overrides = dict(args.overrides)
    if expert is not None:
        overrides.setdefault("leader", expert.leader_mode)
    venv = VecFormationEnv(num_envs=args.num_envs, scenario=args.scenario, seed=args.seed, expert=expert,
                           residual=residual_config(args) if args.residual else None,
                           terminate_on_success=args.success_termination, **overrides)
    config = write_config(
        run_dir / "config.json", env_config=venv.config, scenario=args.scenario, algo=args.algo, residual=venv.residual,
        expert=args.expert if args.residual else None,
        extra={"checkpoint": f"{name}.zip", "args": asdict(args),
               "command": "vapf-train " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("vapf-train") else None,
               "obs_dim": int(venv.observation_space.shape[0]), "num_followers": venv.num_followers})
    obs_indices = None
    if args.policy_obs:
        try:
            obs_indices = venv.layout.indices(args.policy_obs)
        except KeyError as exc:
            raise SystemExit(f"vapf-train: --policy-obs: {exc.args[0]}") from None
        config["policy_obs_indices"] = obs_indices
    pk = policy_kwargs(args.algo, net_arch=args.net_arch, log_std_init=args.log_std_init, obs_indices=obs_indices)
    if not args.residual:  # from scratch: the default SB3 initialisation
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.sac.policies import SACPolicy

        pk["policy"] = ActorCriticPolicy if args.algo == "ppo" else SACPolicy
    tb = str(run_dir / "tb")
    common = dict(learning_rate=args.learning_rate, gamma=args.gamma, tensorboard_log=tb, seed=args.seed,
                  device=args.device, verbose=0, policy_kwargs=pk["policy_kwargs"])
    if args.algo == "ppo":
        model = PPO(pk["policy"], venv, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                    ent_coef=args.ent_coef, **common)
    else:
        model = SAC(pk["policy"], venv, buffer_size=args.buffer_size, batch_size=min(args.batch_size, 256),
                    learning_starts=0, train_freq=1, gradient_steps=1, **common)
        if args.residual and args.warmup_steps > 0:
            expert_warmup(model, args.warmup_steps)
    callback = _make_callback(args, run_dir, config, lambda: make_expert(args.expert), f"{name}.zip")
    callbacks = [callback] + ([_progress_callback(args.timesteps)] if args.progress else [])
    t0 = time.time()
    if args.bc_teacher is not None:
        from agents.residual import behaviour_clone

        callback.init_callback(model)
        if args.eval_freq > 0:
            callback.run_eval(phase="expert", log=False)  # the baseline of best/ selection
        teacher = _teacher(args)
        t_bc = time.time()
        bc = behaviour_clone(model, venv, teacher, args.bc_steps, rounds=args.bc_rounds, epochs=args.bc_epochs,
                             seed=args.seed, log=lambda rec: print(f"vapf-train: BC {rec}", flush=True))
        config["bc"] = {"teacher": repr(teacher), "rounds": bc, "seconds": round(time.time() - t_bc, 1)}
    model.learn(total_timesteps=args.timesteps, callback=callbacks, tb_log_name=name)
    ckpt = run_dir / f"{name}.zip"
    model.save(str(ckpt))
    config["train_seconds"] = round(time.time() - t0, 1)
    config["timesteps_done"] = int(model.num_timesteps)
    (run_dir / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True, default=str))
    venv.close()
    print(f"vapf-train: saved {ckpt} ({model.num_timesteps} timesteps in {config['train_seconds']} s)")
    if callback.history:
        for h in callback.history[-len(args.eval_scenarios):]:
            print(f"  eval {h['scenario']}: formation_error_mean={h['formation_error_mean']:.4f} "
                  f"success={h['success']:.2f} collisions={h['collisions']:.2f}")
    return ckpt


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    train(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
