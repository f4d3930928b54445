"""Multi-agent PPO with Ray RLlib over the PettingZoo env: every follower is an agent of
RLlib's ``ParallelPettingZooEnv`` wrapper of :func:`vapf_env.parallel_env`, and all of them share
one policy (``policy_mapping_fn`` maps each to ``"shared"``); the virtual leader is the env's own.
The §6 metrics (docs/metrics.md) that the env puts in ``info["metrics"]`` at an episode's end are
logged by :class:`MetricsCallback` as ``env_runners/vapf/<metric>`` of each training result.

Needs the ``rllib`` extra (``pip install "vapf-env[rllib]"``): ray[rllib] pins gymnasium exactly
(2.61: ``gymnasium==1.2.2``), which the project's ``gymnasium>=1.0`` allows.

Example::

    python -m vapf_env.train.rllib --scenario paper --iterations 5
    python -m vapf_env.train.rllib --throughput      # RLlib sampling vs VecFormationEnv + SB3 (samples/s)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Sequence

from vapf_env.extras import require_extra
from vapf_env.train.callbacks import EVAL_KEYS, silent_logger

__all__ = ["ENV_NAME", "POLICY_ID", "make_env", "build_config", "train", "sampling_throughput", "main"]

ENV_NAME = "vapf_env_parallel"
POLICY_ID = "shared"
WHO = "vapf_env.train.rllib"


def _rllib():
    return require_extra("ray.rllib", "rllib", WHO)


def make_env(env_config: dict):
    """RLlib's env creator: ``ParallelPettingZooEnv(vapf_env.parallel_env(scenario, **overrides))``."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import vapf_env

    cfg = dict(env_config)
    return ParallelPettingZooEnv(vapf_env.parallel_env(cfg.pop("scenario", "paper"), **cfg))


def _metrics_callback():
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class MetricsCallback(RLlibCallback):
        """Logs the env's episode metrics (``info["metrics"]`` of the first follower at the
        episode's last step) as ``vapf/<metric>``, averaged over the iteration's episodes."""

        def on_episode_end(self, *, episode, metrics_logger=None, **kwargs):
            infos = episode.get_infos(-1)
            metrics = next((i.get("metrics") for i in infos.values() if isinstance(i, dict) and i.get("metrics")),
                           None)
            if metrics is None or metrics_logger is None:
                return
            for k in EVAL_KEYS:
                v = metrics.get(k)
                if v is not None and math.isfinite(float(v)):
                    metrics_logger.log_value(("vapf", k), float(v), reduce="mean", window=100)
            metrics_logger.log_value(("vapf", "episodes"), 1, reduce="sum")

    return MetricsCallback


def build_config(scenario: str = "paper", *, seed: int = 0, num_env_runners: int = 0, envs_per_runner: int = 1,
                 train_batch: int = 2000, minibatch: int = 500, epochs: int = 1, lr: float = 3e-4,
                 hidden: Sequence[int] = (64, 64), overrides: dict | None = None):
    """A ``PPOConfig`` for the followers of ``scenario`` sharing one policy (new API stack)."""
    _rllib()
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)
    return (PPOConfig()
            .environment(ENV_NAME, env_config={"scenario": scenario, **(overrides or {})})
            .multi_agent(policies={POLICY_ID}, policy_mapping_fn=lambda agent_id, *a, **k: POLICY_ID)
            .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=envs_per_runner,
                         num_cpus_per_env_runner=1)
            .learners(num_learners=0)
            .training(train_batch_size_per_learner=train_batch, minibatch_size=minibatch, num_epochs=epochs, lr=lr)
            .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=list(hidden)))
            .callbacks(_metrics_callback())
            .debugging(seed=seed))


def _vapf_metrics(result: dict) -> dict:
    return {k: float(v) for k, v in result.get("env_runners", {}).get("vapf", {}).items()}


def train(iterations: int = 3, *, log=print, **config_kwargs) -> list[dict]:
    """Train for ``iterations``; returns, per iteration, the env steps sampled so far and the
    mean episode metrics of that iteration (``vapf/<metric>``)."""
    import ray
    import torch

    torch.set_num_threads(1)  # docs/performance.md#torch-threads
    started = not ray.is_initialized()
    if started:
        ray.init(include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    algo = build_config(**config_kwargs).build_algo()
    history = []
    try:
        for i in range(iterations):
            t = time.time()
            result = algo.train()
            rec = {"iteration": i + 1, "env_steps": int(result.get("num_env_steps_sampled_lifetime", 0)),
                   "seconds": round(time.time() - t, 2), **_vapf_metrics(result)}
            history.append(rec)
            if log:
                log(f"{WHO}: {json.dumps(rec)}")
    finally:
        algo.stop()
        if started:
            ray.shutdown()
    return history


def _sb3_sampling(scenario: str, num_envs: int, steps: int, seed: int) -> tuple[int, float]:
    """Agent-steps/s of SB3 PPO's rollout collection on the native ``VecFormationEnv`` (one lane per
    follower), the policy's forward pass included, no update."""
    from stable_baselines3 import PPO

    from vapf_env.vec_env import VecFormationEnv

    venv = VecFormationEnv(num_envs=num_envs, scenario=scenario, seed=seed)
    n_steps = max(1, steps // venv.num_envs)
    model = silent_logger(PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=n_steps * venv.num_envs, seed=seed,
                              device="cpu", policy_kwargs={"net_arch": [64, 64]}))
    _, callback = model._setup_learn(n_steps * venv.num_envs, callback=None)
    callback.on_training_start(locals(), globals())
    model.collect_rollouts(venv, callback, model.rollout_buffer, n_rollout_steps=min(n_steps, 8))  # warm-up (JIT)
    t = time.perf_counter()
    model.collect_rollouts(venv, callback, model.rollout_buffer, n_rollout_steps=n_steps)
    dt = time.perf_counter() - t
    venv.close()
    return n_steps * venv.num_envs, dt


def _rllib_sampling(scenario: str, envs_per_runner: int, steps: int, seed: int) -> tuple[int, float]:
    """Agent-steps/s of RLlib's local env runner sampling with the PPO module (inference included)."""
    algo = build_config(scenario, seed=seed, envs_per_runner=envs_per_runner, train_batch=steps).build_algo()
    try:
        runner = algo.env_runner
        runner.sample(num_timesteps=64 * envs_per_runner)  # warm-up (JIT, module build)
        t = time.perf_counter()
        episodes = runner.sample(num_timesteps=steps // 3, force_reset=True)
        dt = time.perf_counter() - t
        agent_steps = sum(e.agent_steps() for e in episodes)
    finally:
        algo.stop()
    return agent_steps, dt


def sampling_throughput(scenario: str = "paper", steps: int = 12_000, seed: int = 0) -> list[dict]:
    """The same run measures both: RLlib (1 and 8 envs per runner) and SB3 on VecFormationEnv
    (B = 1 and 64), agent-steps (follower-steps) per second, torch on one thread."""
    import ray
    import torch

    torch.set_num_threads(1)
    ray.init(include_dashboard=False, logging_level="WARNING", log_to_driver=False, num_cpus=1)
    rows = []

    def row(sampler, envs, measured):
        n, dt = measured
        rows.append({"sampler": sampler, "envs": envs, "agent_steps": int(n), "seconds": round(dt, 3),
                     "agent_steps_per_s": round(n / dt)})

    try:
        for n in (1, 8):
            row("RLlib ParallelPettingZooEnv, local env runner", n, _rllib_sampling(scenario, n, steps, seed))
    finally:
        ray.shutdown()
    for b in (1, 64):  # B = 64 is fast: ten times the steps, for a measurable time
        row("SB3 PPO.collect_rollouts on VecFormationEnv", b, _sb3_sampling(scenario, b, steps * (10 if b > 1 else 1),
                                                                            seed))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=f"python -m {WHO}", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--throughput", action="store_true", help="measure sampling samples/s against SB3 and exit")
    args = p.parse_args(argv)
    try:
        _rllib()
    except ImportError as exc:
        raise SystemExit(f"{WHO}: {exc}") from None
    if args.throughput:
        for row in sampling_throughput(args.scenario, seed=args.seed):
            print(json.dumps(row))
        return 0
    train(args.iterations, scenario=args.scenario, seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
