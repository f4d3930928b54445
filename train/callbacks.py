"""The training run's evaluation and SB3 callbacks: held-out evaluation of a policy
(:func:`evaluate`, :func:`summarise`), the learning curve, the progress bar, the periodic
evaluation that keeps the best checkpoint, and the checkpoint/stop-on-signal callback."""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from vapf_env.agents.checkpoint import atomic_write_bytes, atomic_write_text, save_checkpoint, write_json

if TYPE_CHECKING:
    from vapf_env.train.train import Args

__all__ = ["EVAL_KEYS", "evaluate", "summarise", "plot_learning_curve", "silent_logger"]

#: metrics averaged over the held-out episodes in eval.json / eval.csv
EVAL_KEYS = ("formation_error_mean", "formation_error_max", "path_length", "collisions", "local_minima",
             "success", "time_to_goal", "min_clearance", "reconfiguration_time", "control_effort")


def silent_logger(model):
    """Give the SB3 ``model`` a logger that writes nothing, and return it. Without one, every
    ``learn`` (and ``_setup_learn``) of a model built without ``tensorboard_log`` makes a new empty
    folder ``SB3-<date>`` in the system's temporary directory (SB3's ``configure``); the bench's
    PPO rows call ``learn`` once per repeat."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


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
    buf = io.BytesIO()
    fig.savefig(buf, dpi=100, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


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

    from vapf_env.agents.residual import ResidualPolicy

    class EvalCallback(BaseCallback):
        """Scores the current policy on held-out seeds with the §6 metrics every ``eval_freq``
        timesteps (and at the start and the end); writes eval.json, eval.csv, the curve, and
        logs ``eval/<scenario>/<metric>`` to TensorBoard."""

        def __init__(self):
            super().__init__()
            self.history: list[dict] = []
            self._next = 0
            self.best_score = float("inf")
            self.resumed = False  # a resumed run has its start evaluations already

        def run_eval(self, phase: str | None = None, log: bool = True) -> None:
            """Evaluate now; ``phase`` labels the records (``expert``: the untrained residual,
            ``untrained``: a policy from scratch before training, ``bc``: after behaviour cloning,
            ``rl``: during training)."""
            phase = phase or "rl"
            policy = ResidualPolicy(self.model, config, expert_factory() if args.residual or args.expert_observation else None)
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
                save_checkpoint(self.model, best / ckpt_name, config)
                write_json(best / "config.json", dict(config, best_timesteps=int(self.num_timesteps), best_score=score))
                for h in now:
                    h["best"] = True

        def write(self) -> None:
            atomic_write_text(run_dir / "eval.json", json.dumps(self.history, indent=2))
            keys = ["timesteps", "phase", "scenario", "episodes", "collision_episodes", *EVAL_KEYS, "eval_seconds", "best"]
            buf = io.StringIO(newline="")
            w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(self.history)
            atomic_write_text(run_dir / "eval.csv", buf.getvalue())
            try:
                plot_learning_curve(self.history, run_dir / "learning_curve.png",
                                    title=f"{args.algo.upper()} {'residual' if args.residual else 'scratch'} "
                                          f"on {args.scenario}")
            except Exception as exc:  # plotting must never kill a training run
                print(f"vapf-train: could not plot the learning curve: {exc}", file=sys.stderr)

        def _on_training_start(self) -> None:
            if args.eval_freq > 0 and not self.resumed:
                # the start: after BC, the expert (a zero residual) or an untrained policy from scratch
                self.run_eval(phase="bc" if args.bc_teacher else ("expert" if args.residual else "untrained"))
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


def _checkpoint_callback(args: Args, run_dir: Path, name: str, config: dict, log, evaluator, stop):
    """Snapshots the run at every rollout start, writes ``checkpoint/`` every ``--checkpoint-freq``
    timesteps, and stops training at the next step once ``stop.requested`` (a signal) is set."""
    from stable_baselines3.common.callbacks import BaseCallback

    from vapf_env.train.resume import Snapshot, write_checkpoint

    class CheckpointCallback(BaseCallback):
        def __init__(self):
            super().__init__()
            self.snap = None
            self._next = args.checkpoint_freq

        def _on_rollout_start(self) -> None:
            if log is None:
                return
            self.snap = Snapshot(self.model, log, evaluator)
            if args.checkpoint_freq > 0 and self.num_timesteps >= self._next:
                write_checkpoint(run_dir, name, self.model, config, log, self.snap, reason="periodic")
                self._next = self.num_timesteps + args.checkpoint_freq

        def _on_step(self) -> bool:
            return stop.requested is None

        def save(self, reason: str) -> Path:
            """Write checkpoint/ now: PPO from the last rollout start (resumable), SAC its weights."""
            if log is not None and self.snap is None:
                return None
            return write_checkpoint(run_dir, name, self.model, config, log, self.snap, reason=reason)

    return CheckpointCallback()
