"""``vapf-bench``: throughput of the formation simulator beside its peers (SPEC.md §8, issue 5).

Every figure is measured in one process run, and the benchmarks are *interleaved*: after a
warm-up and a calibration of each benchmark, the repeats run in rounds (round r runs repeat r
of every benchmark). A slow period of the machine (other jobs on the same cores) then hits all
rows alike, and each ratio is also reported per round (paired), with its spread.

Rows:

- ``core``: :class:`vapf_env.core.FormationCore` agent-steps/s (B·N per step) at
  B ∈ {1, 64, 1024, 4096}, N = 3, M = 8 active obstacles, with fixed random actions and with
  the composite expert (``agents.CompositeVAPF``) computed every step. Lanes are not reset.
- ``scaling``: the same with the expert at B = 1024 for N ∈ {3, 9, 27} (M = 8) and
  M ∈ {0, 8, 32} (N = 3).
- ``vecenv``: :class:`vapf_env.vec_env.VecFormationEnv` agent-steps/s at B ∈ {64, 1024, 4096} on
  the same scenario, plain (random actions) and residual (the composite expert, zero residual):
  what a user trains with (observations, rewards, infos, autoreset). Its peer is VMAS's
  ``env.step`` (which also returns observations, rewards, dones and infos) at the same B.

  Each repeat of a ``core``, ``scaling`` or ``vecenv`` row times whole episodes of the bench
  scenario (its horizon: 1500 steps; :data:`QUICK_EPISODE` with ``--quick``), each from the same
  start state (rewound, untimed), as many as take about ``--min-time`` (at least one). A step's
  cost changes along the episode (the formation crosses the grid of columns from about step 90
  to 350, at about twice the cost of a step after it), so every repeat times the same steps and
  the median filters the machine's noise, not the phases of the episode (until 0.6.10 a repeat
  timed the next ~1 s of steps, so the median depended on where the rounds fell: 0.83x VMAS with
  3 rounds against 1.21x with 5 on the same code). A residual row is paired with ``core/expert``
  at its B: they time the same episode.
- ``reset``: ``FormationCore(name, num_envs=4096).reset()`` lane-resets/s for every built-in
  scenario (every lane draws a new layout; the generators are seeded once, at setup).
- ``env``: PettingZoo ``parallel_env("paper")`` and ``parallel_env("random")`` env-steps/s at
  B = 1, random actions, reset when the episode ends.
- ``train``: SB3 PPO training fps (samples / wall time of ``learn``) on
  ``VecFormationEnv(num_envs=64)`` in residual mode, with :data:`PPO_HPARAMS`.
- peers: mpe2 ``simple_spread`` (the newest of ``simple_spread_v4`` / ``_v3`` it has; parallel,
  continuous, N = 3), VMAS ``simple_spread`` and ``navigation`` on CPU (N = 3, B = 4096; simple_spread
  also at B = 64 and 1024), and SB3
  PPO + SuperSuit on mpe2 (8 copies) with the same PPO hyperparameters. Each peer row names the
  installed version it measured (``peer_version``); a peer that is not installed, or that has none
  of the versions, is listed as not available, saying which.

``--soak`` runs random actions over ``random`` scenarios and counts NaN/inf, exceptions and
out-of-bounds states (speed > v_max, |μ| > a_max); the expected count is zero.

Examples::

    vapf-bench                       # full table
    vapf-bench --json bench.json     # also write the figures as JSON
    vapf-bench --quick               # smallest configuration (used by the tests)
    vapf-bench --soak                # >= 1e7 agent-steps of random actions
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import statistics
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .cli import announce_compile
from .soak import run_soak

__all__ = ["main", "bench_scenario", "run_soak", "PPO_HPARAMS", "TARGETS"]

#: PPO hyperparameters used for both training rows (ours and the SuperSuit peer)
PPO_HPARAMS: dict[str, Any] = dict(n_steps=64, batch_size=256, n_epochs=4, learning_rate=3e-4, gamma=0.99,
                                   gae_lambda=0.95, clip_range=0.2, ent_coef=0.0,
                                   policy_kwargs=dict(net_arch=[64, 64]))
#: the steps of a timed episode of the core, scaling and vecenv rows with ``--quick`` (a smoke run:
#: the full table times the bench scenario's whole episode, its horizon)
QUICK_EPISODE = 100
#: episode length of the mpe2 peers (close to our paper horizon of 1500 steps, so that both
#: sides reset about as often)
MPE_MAX_CYCLES = 1500

#: issue 5 targets: (name, description, ours row, reference row or None, minimum ratio or value)
TARGETS = (
    ("core_expert_4096", "core + expert, B=4096, N=3, M=8 >= 3,000,000 agent-steps/s",
     "core/expert/B=4096", None, 3.0e6),
    ("core_vs_vmas_spread", "core + expert B=4096 >= 1x VMAS simple_spread (agent-steps/s)",
     "core/expert/B=4096", "peer/vmas simple_spread/B=4096", 1.0),
    ("core_vs_vmas_nav", "core + expert B=4096 >= 10x VMAS navigation (agent-steps/s)",
     "core/expert/B=4096", "peer/vmas navigation/B=4096", 10.0),
    ("core_threads_vs_vmas_spread", "the same with kernel threads (opt-in) >= 1x VMAS simple_spread",
     "core/expert/B=4096/threads", "peer/vmas simple_spread/B=4096", 1.0),
    ("core_threads_vs_vmas_nav", "the same with kernel threads (opt-in) >= 10x VMAS navigation",
     "core/expert/B=4096/threads", "peer/vmas navigation/B=4096", 10.0),
    ("env_vs_mpe", "parallel_env (B=1) >= 5x mpe2 simple_spread (v4, or v3 before mpe2 1.2; env-steps/s)",
     "env/parallel_env paper", "peer/mpe2 simple_spread", 5.0),
    ("ppo_vs_supersuit", "PPO fps on VecFormationEnv >= 2x SB3+SuperSuit on mpe2",
     "train/ppo VecFormationEnv residual", "peer/ppo supersuit mpe2", 2.0),
    ("reset_forest", "issue 18: reset of a forest lane <= 50 us amortised at B=4096 (>= 20,000 lane-resets/s)",
     "reset/forest/B=4096", None, 2.0e4),
    ("reset_every_scenario", "issue 18: no built-in scenario's reset above 100 us a lane at B=4096 (the slowest "
     ">= 10,000 lane-resets/s)", "reset/*/B=4096", None, 1.0e4),
    ("vecenv_vs_core", "issue 18: VecFormationEnv residual B=4096 >= 70% of core/expert B=4096 (agent-steps/s)",
     "vecenv/residual/B=4096", "core/expert/B=4096", 0.7),
    ("vecenv_vs_vmas_spread", "issue 18: VecFormationEnv residual B=4096 >= 1.5x VMAS simple_spread env.step",
     "vecenv/residual/B=4096", "peer/vmas simple_spread/B=4096", 1.5),
    ("vecenv_threads_vs_vmas_spread", "issue 18: the same with kernel threads (opt-in) >= 3x VMAS simple_spread "
     "env.step", "vecenv/residual/B=4096/threads", "peer/vmas simple_spread/B=4096", 3.0),
    ("env_vs_mpe_8x", "issue 18: parallel_env (B=1) >= 8x mpe2 simple_spread (env-steps/s)",
     "env/parallel_env paper", "peer/mpe2 simple_spread", 8.0),
    ("scaling_n9", "N=9 >= 50% of N=3 (B=1024, expert, agent-steps/s)",
     "scaling/expert/B=1024/N=9 M=8", "scaling/expert/B=1024/N=3 M=8", 0.5),
    ("scaling_m32", "M=32 >= 40% of M=8 (B=1024, expert, agent-steps/s)",
     "scaling/expert/B=1024/N=3 M=32", "scaling/expert/B=1024/N=3 M=8", 0.4),
)


# ----------------------------------------------------------------------------- scenarios
def bench_scenario(n: int = 3, m: int = 8):
    """A fixed benchmark :class:`vapf_env.scenarios.Scenario`: N followers on the Thomson
    template around the leader at (0, 0, 2), M active cylinders on a grid along the route
    (4 across, 2 m apart; rows 1.5 m apart from x = 4), a target on a line along +x."""
    from vapf_env.metrics import thomson_template
    from vapf_env.scenarios import Obstacle, Scenario, TargetSpec

    start = np.array([0.0, 0.0, 2.0])
    followers = [tuple(float(x) for x in start + p) for p in thomson_template(n, 1.0)]
    obstacles = tuple(Obstacle(center=(4.0 + 1.5 * (j // 4), -3.0 + 2.0 * (j % 4), 1.5), radius=0.3, height=3.0)
                      for j in range(m))
    target = TargetSpec(kind="line", start=(2.0, 0.0, 2.0), velocity=(0.8, 0.0, 0.0), duration=25.0)
    return Scenario(followers=tuple(followers), leader=tuple(start), target=target, obstacles=obstacles,
                    horizon=30.0, name=f"bench_n{n}_m{m}")


def _expert_factory():
    """``agents.CompositeVAPF`` or None (with the reason) when it cannot be imported."""
    try:
        from vapf_env.agents import CompositeVAPF
    except Exception as exc:  # noqa: BLE001 - reported as "not available"
        return None, f"agents.CompositeVAPF not available ({type(exc).__name__}: {exc})"
    return CompositeVAPF, ""


# ----------------------------------------------------------------------------- benchmarks
class NotAvailable(Exception):
    """A benchmark cannot run here (missing package or component); the message says why."""


@dataclass
class Bench:
    """One row: ``setup()`` returns ``run(k) -> units`` that does k iterations.

    ``unit`` names what a rate counts (agent-steps/s, env-steps/s, samples/s); ``per_iter`` is
    the number of units per iteration (for the table's second rate column, env-steps/s).
    """

    key: str
    config: str
    unit: str
    setup: Callable[[], Callable[[int], float]]
    env_per_iter: float = 0.0  # env-steps per iteration (0: not applicable)
    agents_per_env: float = 0.0
    min_iters: int = 1
    #: the key of a row this one is paired with: it times the same iteration count from the same
    #: start (both rewound after calibration), so that the two time the same episode steps
    pair: str | None = None
    rates: list[float] = field(default_factory=list)
    note: str = ""
    iters: int = 0
    #: episodes timed per repeat (rows whose ``run`` has ``episode`` and ``rewind``: each repeat
    #: times whole episodes from the start state; 0: a repeat times ``iters`` iterations on)
    episodes: int = 0
    _run: Callable[[int], float] | None = None


def _thread_count():
    """``vapf_env._numba.thread_count`` where the process-wide backend is numba, else None."""
    from vapf_env.backend import get_backend

    if get_backend().name != "numba":
        return None
    from vapf_env._numba import thread_count

    return thread_count


@contextlib.contextmanager
def _one_thread(n: int):
    yield 1


def _core_bench(scenario, b: int, *, expert: bool, seed: int = 0, threads: int = 1, episode: int | None = None):
    """Core steps at batch ``b``; the kernels run on ``threads`` threads
    (vapf_env._numba.set_num_threads) while the row is timed, and on the caller's setting otherwise.
    A repeat times whole episodes of ``episode`` steps (None: the scenario's horizon) from the
    start state (:func:`run_benches`). ``run.state()``: the state it steps."""
    def setup():
        from vapf_env.core import FormationCore

        thread_count = _thread_count()
        if threads > 1 and thread_count is None:
            raise NotAvailable("kernel threads need the numba backend")
        core = FormationCore(scenario, num_envs=b)
        core.reset(seed=seed)
        n = core.num_followers
        a_max = core.config.a_max
        if expert:
            cls, why = _expert_factory()
            if cls is None:
                raise NotAvailable(why)
            pol = cls()

            def steps(k: int) -> float:
                for _ in range(k):
                    core.step(pol(core.state) * a_max)
                return k * b * n
        else:
            rng = np.random.default_rng(seed)
            pool = [rng.uniform(-1.0, 1.0, (b, n, 3)) * a_max for _ in range(8)]

            def steps(k: int) -> float:
                for i in range(k):
                    core.step(pool[i % 8])
                return k * b * n

        def run(k: int) -> float:
            with (thread_count or _one_thread)(threads) as got:
                if got != threads:
                    raise NotAvailable("numba's threading layer is not usable here "
                                       "(see vapf_env._numba.set_num_threads)")
                return steps(k)

        def rewind() -> None:  # back to the start state (untimed; see Bench.pair)
            core.reset(seed=seed)
            if expert and hasattr(pol, "reset"):
                pol.reset()
        run.rewind = rewind
        run.state = lambda: core.state
        run.episode = episode or core.horizon_steps  # (run_benches times whole episodes)
        return run
    return setup


def _vec_env_bench(scenario, b: int, *, residual: bool, seed: int = 0, threads: int = 1,
                   episode: int | None = None):
    """``VecFormationEnv`` steps at batch ``b`` (agent-steps/s, B·N per step): with random actions
    (plain) or, in residual mode on the composite expert, with a zero residual (the applied action
    is the expert's, as in ``core/expert``). Autoresets included: the episodes end at the horizon
    or a collision (``terminate_on_success=False``), so that the residual row steps the same
    trajectories as its ``core/expert`` row (tested) and their ratio is the adapter's cost. With
    success ending the episode, the lanes of the bench episode succeed at about step 1250 and
    restart the approach and the grid, whose steps cost about twice the holding steps the core row
    times there (docs/performance.md). The kernels run on ``threads`` threads while the row is
    timed, and a repeat times whole episodes (as in :func:`_core_bench`). ``run.state()``: the
    state it steps."""
    def setup():
        thread_count = _thread_count()
        if threads > 1 and thread_count is None:
            raise NotAvailable("kernel threads need the numba backend")
        try:
            from vapf_env.vec_env import VecFormationEnv
        except Exception as exc:  # noqa: BLE001
            raise NotAvailable(f"VecFormationEnv / stable-baselines3 not available ({type(exc).__name__}: {exc})") \
                from exc
        expert = None
        if residual:
            cls, why = _expert_factory()
            if cls is None:
                raise NotAvailable(why)
            expert = cls()
        env = VecFormationEnv(num_envs=b, scenario=scenario, seed=seed, expert=expert, terminate_on_success=False)
        env.reset()
        rng = np.random.default_rng(seed)
        pool = ([np.zeros((env.num_envs, 3), np.float32)] if residual else
                [rng.uniform(-1.0, 1.0, (env.num_envs, 3)).astype(np.float32) for _ in range(8)])

        def run(k: int) -> float:
            with (thread_count or _one_thread)(threads) as got:
                if got != threads:
                    raise NotAvailable("numba's threading layer is not usable here "
                                       "(see vapf_env._numba.set_num_threads)")
                for i in range(k):
                    env.step(pool[i % len(pool)])
            return k * env.num_envs

        def rewind() -> None:  # back to the start state (untimed; see Bench.pair)
            env.seed(seed)
            env.reset()
        run.rewind = rewind
        run.state = lambda: env.core.state
        run.episode = episode or env.core.horizon_steps  # (run_benches times whole episodes)
        return run
    return setup


def _reset_bench(scenario: str, b: int, seed: int = 0):
    """Full resets of a ``b``-lane core (lane-resets/s): every lane draws a new layout from its
    generator, as an autoreset does (the generators are seeded once, at setup)."""
    def setup():
        from vapf_env.core import FormationCore

        core = FormationCore(scenario, num_envs=b)
        core.reset(seed=seed)

        def run(k: int) -> float:
            for _ in range(k):
                core.reset()
            return k * b
        return run
    return setup


def _parallel_env_bench(seed: int = 0, scenario: str = "paper"):
    def setup():
        import vapf_env

        env = vapf_env.parallel_env(scenario)
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        names = list(env.possible_agents)
        pool = [{a: rng.uniform(-1, 1, 3).astype(np.float32) for a in names} for _ in range(64)]
        return _parallel_runner(env, pool)
    return setup


def _parallel_runner(env, pool):
    """A bench ``run(k)`` that steps a PettingZoo ParallelEnv ``k`` times with actions cycled from
    ``pool``, resetting when the episode ends."""
    state = {"i": 0}

    def run(k: int) -> float:
        i = state["i"]
        for _ in range(k):
            env.step(pool[i % len(pool)])
            i += 1
            if not env.agents:
                env.reset()
        state["i"] = i
        return k
    return run


#: the simple_spread versions a peer row takes, newest first (mpe2 1.2 has v4 and no v3)
SIMPLE_SPREAD_VERSIONS = ("simple_spread_v4", "simple_spread_v3")


def peer_version(dist: str) -> str | None:
    """The installed version of the distribution ``dist`` (e.g. ``"mpe2"``), None if absent."""
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def simple_spread():
    """(module, "simple_spread_vK (mpe2 X.Y.Z)") of the newest simple_spread that mpe2 has;
    :class:`NotAvailable` saying what is missing otherwise."""
    import importlib

    version = peer_version("mpe2")
    if version is None:
        raise NotAvailable("mpe2 not installed; pip install 'vapf-env[bench]'")
    errors = []
    for name in SIMPLE_SPREAD_VERSIONS:
        try:
            return importlib.import_module(f"mpe2.{name}"), f"{name} (mpe2 {version})"
        except Exception as exc:  # noqa: BLE001 - e.g. a missing pygame, or the name not in this mpe2
            errors.append(f"{name}: {type(exc).__name__}: {exc}")
    raise NotAvailable(f"mpe2 {version} is installed but has none of {SIMPLE_SPREAD_VERSIONS} ({'; '.join(errors)})")


def _spread_label() -> str:
    try:
        return simple_spread()[1]
    except NotAvailable:
        return "simple_spread (mpe2 not available)"


def _mpe_bench(seed: int = 0):
    def setup():
        module, _ = simple_spread()
        env = module.parallel_env(N=3, continuous_actions=True, max_cycles=MPE_MAX_CYCLES)
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        names = list(env.possible_agents)
        spaces_ = {a: env.action_space(a) for a in names}
        pool = [{a: rng.uniform(spaces_[a].low, spaces_[a].high).astype(np.float32) for a in names}
                for _ in range(64)]
        return _parallel_runner(env, pool)
    return setup


def _vmas_bench(scenario: str, b: int, n: int = 3, seed: int = 0):
    """VMAS's ``env.step`` (it returns observations, rewards, dones and infos) at batch ``b`` on CPU,
    random actions, no resets (agent-steps/s)."""
    def setup():
        try:
            import torch
            import vmas
        except Exception as exc:  # noqa: BLE001
            raise NotAvailable(f"vmas/torch not installed ({exc}); pip install 'vapf-env[bench]'") from exc
        torch.manual_seed(seed)
        env = vmas.make_env(scenario, num_envs=b, device="cpu", continuous_actions=True, seed=seed, n_agents=n)
        pool = [[env.get_random_action(a) for a in env.agents] for _ in range(4)]

        def run(k: int) -> float:
            with torch.no_grad():
                for i in range(k):
                    env.step(pool[i % 4])
            return k * b * n
        return run
    return setup


def _ppo_model(env, seed: int):
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(seed)
    # seed=None: SuperSuit's ConcatVecEnv has no ``seed`` (SPEC §8); the same path for both rows
    from .callbacks import silent_logger

    return silent_logger(PPO("MlpPolicy", env, seed=None, verbose=0, device="cpu", **PPO_HPARAMS))


def _ppo_run(model, rollout: int):
    def run(k: int) -> float:
        before = model.num_timesteps
        model.learn(total_timesteps=k * rollout, reset_num_timesteps=False, progress_bar=False)
        return model.num_timesteps - before
    return run


def _ppo_ours_bench(num_envs: int, seed: int = 0):
    def setup():
        try:
            import stable_baselines3  # noqa: F401
            from vapf_env.vec_env import VecFormationEnv
        except Exception as exc:  # noqa: BLE001
            raise NotAvailable(f"VecFormationEnv / stable-baselines3 not available ({type(exc).__name__}: {exc})") \
                from exc
        cls, why = _expert_factory()
        if cls is None:
            raise NotAvailable(why)
        env = VecFormationEnv(num_envs=num_envs, scenario="random", seed=seed, expert=cls())
        model = _ppo_model(env, seed)
        return _ppo_run(model, PPO_HPARAMS["n_steps"] * env.num_envs)
    return setup


def _ppo_supersuit_bench(copies: int, seed: int = 0):
    def setup():
        try:
            import stable_baselines3  # noqa: F401
            import supersuit as ss
        except Exception as exc:  # noqa: BLE001
            raise NotAvailable(f"supersuit/stable-baselines3 not installed ({type(exc).__name__}: {exc}); "
                               "pip install 'vapf-env[bench]'") from exc
        module, _ = simple_spread()
        env = module.parallel_env(N=3, continuous_actions=True, max_cycles=MPE_MAX_CYCLES)
        env = ss.pettingzoo_env_to_vec_env_v1(env)
        env = ss.concat_vec_envs_v1(env, copies, num_cpus=1, base_class="stable_baselines3")
        model = _ppo_model(env, seed)
        return _ppo_run(model, PPO_HPARAMS["n_steps"] * env.num_envs)
    return setup


def build_benches(quick: bool, reset_envs: int | None = None) -> list[Bench]:
    """The rows; ``reset_envs`` is the reset rows' B (default 4096, 16 with ``quick``)."""
    core_b = (1, 16) if quick else (1, 64, 1024, 4096)
    scale_b = 16 if quick else 1024
    scale = ((3, 8), (9, 8), (3, 0)) if quick else ((3, 8), (9, 8), (27, 8), (3, 0), (3, 32))
    vmas_b = 16 if quick else 4096
    episode = QUICK_EPISODE if quick else None  # (None: the bench scenario's horizon)
    benches: list[Bench] = []
    scn38 = bench_scenario(3, 8)
    for expert in (False, True):
        label = "expert" if expert else "random"
        for b in core_b:
            benches.append(Bench(f"core/{label}/B={b}", f"N=3 M=8 {'composite expert' if expert else 'random actions'}",
                                 "agent-steps/s", _core_bench(scn38, b, expert=expert, episode=episode), env_per_iter=b,
                                 agents_per_env=3))
    threads = os.cpu_count() or 1
    if threads > 1:
        # the smallest batch the kernels run on threads (vapf_env._numba.PARALLEL_MIN_LANES; without
        # numba the rows say "not available")
        min_lanes = 256
        for b in ((min_lanes,) if quick else (1024, 4096)):
            benches.append(Bench(f"core/expert/B={b}/threads", f"N=3 M=8 composite expert, {threads} kernel threads "
                                 "(vapf_env._numba.set_num_threads)", "agent-steps/s",
                                 _core_bench(scn38, b, expert=True, threads=threads, episode=episode), env_per_iter=b, agents_per_env=3))
    for n, m in scale:
        benches.append(Bench(f"scaling/expert/B={scale_b}/N={n} M={m}", f"B={scale_b}, composite expert", "agent-steps/s",
                             _core_bench(bench_scenario(n, m), scale_b, expert=True, episode=episode), env_per_iter=scale_b,
                             agents_per_env=n))
    vec_b = (16,) if quick else (64, 1024, 4096)
    vec_what = "VecFormationEnv N=3 M=8 (bench scenario, episodes end at the horizon)"
    for residual in (False, True):
        label = "residual" if residual else "plain"
        what = "residual mode on the composite expert, zero residual" if residual else "random actions"
        for b in vec_b:
            benches.append(Bench(f"vecenv/{label}/B={b}", f"{vec_what}, {what}",
                                 "agent-steps/s", _vec_env_bench(scn38, b, residual=residual, episode=episode), env_per_iter=b,
                                 agents_per_env=3, pair=f"core/expert/B={b}" if residual else None))
    if threads > 1:  # the residual VecEnv on kernel threads (opt-in), at the largest batch
        b = 256 if quick else 4096  # (256: the smallest batch the kernels run on threads)
        benches.append(Bench(f"vecenv/residual/B={b}/threads", f"{vec_what}, residual mode "
                             f"on the composite expert, zero residual, {threads} kernel threads", "agent-steps/s",
                             _vec_env_bench(scn38, b, residual=True, threads=threads,
                                             episode=episode), env_per_iter=b,
                             agents_per_env=3))
    from vapf_env.scenarios import scenario_names

    reset_b = reset_envs or (16 if quick else 4096)
    for name in (("paper", "forest", "random") if quick else scenario_names()):
        benches.append(Bench(f"reset/{name}/B={reset_b}", f"FormationCore({name!r}).reset() of all {reset_b} lanes",
                             "lane-resets/s", _reset_bench(name, reset_b)))
    for name in ("paper", "random"):
        benches.append(Bench(f"env/parallel_env {name}", "B=1, random actions, reset on episode end", "env-steps/s",
                             _parallel_env_bench(scenario=name), env_per_iter=1))
    spread = _spread_label()
    benches.append(Bench("peer/mpe2 simple_spread", f"{spread}, parallel, continuous, N=3, max_cycles={MPE_MAX_CYCLES}",
                         "env-steps/s", _mpe_bench(), env_per_iter=1))
    vmas_v = peer_version("vmas")
    for scn in ("simple_spread", "navigation"):
        benches.append(Bench(f"peer/vmas {scn}/B={vmas_b}", f"VMAS {vmas_v or 'n/a'}, CPU, N=3, random actions, env.step",
                             "agent-steps/s", _vmas_bench(scn, vmas_b), env_per_iter=vmas_b, agents_per_env=3))
    if not quick:  # the peers of the smaller VecEnv rows
        for b in (64, 1024):
            benches.append(Bench(f"peer/vmas simple_spread/B={b}", f"VMAS {vmas_v or 'n/a'}, CPU, N=3, random actions, "
                                 "env.step", "agent-steps/s", _vmas_bench("simple_spread", b), env_per_iter=b,
                                 agents_per_env=3))
    ppo_envs = 4 if quick else 64
    benches.append(Bench("train/ppo VecFormationEnv residual", f"num_envs={ppo_envs} (x3 lanes), random, composite expert",
                         "samples/s", _ppo_ours_bench(ppo_envs)))
    benches.append(Bench("peer/ppo supersuit mpe2", f"SuperSuit {peer_version('supersuit') or 'n/a'}, SB3 "
                         f"{peer_version('stable-baselines3') or 'n/a'}, 8 copies of {spread} (x3 lanes)", "samples/s",
                         _ppo_supersuit_bench(8)))
    return benches


# ----------------------------------------------------------------------------- timing
def _episode_of(run) -> int:
    """The episode length [iterations] of a row's ``run`` that times whole episodes (it has
    ``episode`` and ``rewind``), else 0."""
    return int(getattr(run, "episode", 0) or 0) if getattr(run, "rewind", None) is not None else 0


def _timed_episodes(run, episode: int, episodes: int) -> tuple[float, float]:
    """(units, seconds) of ``episodes`` whole episodes of ``run``, each from the start state
    (``run.rewind()``, untimed)."""
    units = elapsed = 0.0
    for _ in range(episodes):
        run.rewind()
        t0 = time.perf_counter()
        units += run(episode)
        elapsed += time.perf_counter() - t0
    return units, elapsed


def _calibrate(bench: Bench, min_time: float) -> None:
    """Warm up, then pick the iteration count so that one repeat takes about ``min_time``. A row
    that times whole episodes (:func:`_episode_of`) times one after the warm-up and repeats
    as many as take about ``min_time`` (at least one)."""
    run = bench._run
    k = bench.min_iters
    run(k)  # warm-up (imports, caches, first allocations)
    episode = _episode_of(run)
    if episode:
        _, dt = _timed_episodes(run, episode, 1)
        bench.iters = episode
        bench.episodes = max(1, int(round(min_time / max(dt, 1e-9))))
        return
    while True:
        t0 = time.perf_counter()
        run(k)
        dt = time.perf_counter() - t0
        if dt >= min_time / 4 or k >= 1 << 20:
            break
        k *= 2
    bench.iters = max(bench.min_iters, int(math.ceil(k * min_time / max(dt, 1e-9))))


def run_benches(benches: list[Bench], *, repeats: int, min_time: float, log=print) -> None:
    for bench in benches:
        try:
            bench._run = bench.setup()
            _calibrate(bench, min_time)
        except NotAvailable as exc:
            bench.note = f"not available: {exc}"
            bench._run = None
        except Exception as exc:  # noqa: BLE001 - a broken row must not hide the others
            bench.note = f"error: {type(exc).__name__}: {exc}"
            bench._run = None
            traceback.print_exc(file=sys.stderr)
        per = (f"{bench.episodes} episode(s) of {bench.iters} steps per repeat" if bench.episodes else
               f"{bench.iters} iterations per repeat")
        log(f"  set up {bench.key}: {bench.note or per}")
    by_key = {b.key: b for b in benches}
    for bench in benches:  # paired rows: the same steps from the same start (Bench.pair)
        other = by_key.get(bench.pair) if bench.pair else None
        if bench._run is None or other is None or other._run is None:
            continue
        if bench.episodes and other.episodes and bench.iters == other.iters:
            continue  # (both time whole episodes of the same length from their start)
        bench.iters = other.iters = min(bench.iters, other.iters)
        for b in (bench, other):
            rewind = getattr(b._run, "rewind", None)
            if rewind is not None:
                rewind()
    for r in range(repeats):
        for bench in benches:
            if bench._run is None:
                continue
            try:
                if bench.episodes:
                    units, elapsed = _timed_episodes(bench._run, bench.iters, bench.episodes)
                    bench.rates.append(units / elapsed)
                    continue
                t0 = time.perf_counter()
                units = bench._run(bench.iters)
                bench.rates.append(units / (time.perf_counter() - t0))
            except Exception as exc:  # noqa: BLE001
                bench.note = f"error in repeat {r}: {type(exc).__name__}: {exc}"
                bench._run = None
                traceback.print_exc(file=sys.stderr)
        log(f"  round {r + 1}/{repeats} done")


def _stats(rates: list[float]) -> dict:
    if not rates:
        return {}
    med = statistics.median(rates)
    return {"median": med, "min": min(rates), "max": max(rates), "spread_pct": 100.0 * (max(rates) - min(rates)) / med,
            "repeats": len(rates)}


def _fmt(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:,.3g}"


def evaluate_targets(benches: list[Bench]) -> list[dict]:
    by_key = {b.key: b for b in benches}
    out = []
    for name, desc, ours_key, ref_key, target in TARGETS:
        if "*" in ours_key:  # the slowest of the matching rows
            head, tail = ours_key.split("*")
            rows = [b for b in benches if b.key.startswith(head) and b.key.endswith(tail) and b.rates]
            if rows:
                ours_key = min(rows, key=lambda b: statistics.median(b.rates)).key
        ours = by_key.get(ours_key)
        ref = by_key.get(ref_key) if ref_key else None
        rec: dict[str, Any] = {"name": name, "target": desc, "ours": ours_key, "reference": ref_key,
                               "threshold": target}
        if ours is None or not ours.rates or (ref_key and (ref is None or not ref.rates)):
            missing = [k for k, b in ((ours_key, ours), (ref_key, ref)) if k and (b is None or not b.rates)]
            rec.update(value=None, met=None, note=f"not measured: {', '.join(missing)} missing in this run")
        elif ref is None:
            v = statistics.median(ours.rates)
            rec.update(value=v, value_min=min(ours.rates), value_max=max(ours.rates), met=bool(v >= target))
        else:
            paired = [a / b for a, b in zip(ours.rates, ref.rates)]
            v = statistics.median(ours.rates) / statistics.median(ref.rates)
            rec.update(value=v, value_min=min(paired), value_max=max(paired), met=bool(v >= target))
        out.append(rec)
    return out


def format_table(benches: list[Bench], targets: list[dict], header: str) -> str:
    lines = [header, ""]
    w = max(len(b.key) for b in benches)
    lines.append(f"{'benchmark':<{w}}  {'median':>13}  {'min':>13}  {'max':>13}  {'spread':>7}  {'unit':<14} "
                 f"{'env-steps/s':>12}  config")
    lines.append("-" * (w + 110))
    for b in benches:
        s = _stats(b.rates)
        if not s:
            lines.append(f"{b.key:<{w}}  {'—':>13}  {'':>13}  {'':>13}  {'':>7}  {b.unit:<14} {'':>12}  "
                         f"{b.config}  [{b.note}]")
            continue
        env_rate = ""
        if b.agents_per_env:
            env_rate = _fmt(s["median"] / b.agents_per_env)
        elif b.unit == "env-steps/s":
            env_rate = _fmt(s["median"])
        note = f"  [{b.note}]" if b.note else ""
        lines.append(f"{b.key:<{w}}  {_fmt(s['median']):>13}  {_fmt(s['min']):>13}  {_fmt(s['max']):>13}  "
                     f"{s['spread_pct']:>6.1f}%  {b.unit:<14} {env_rate:>12}  {b.config}{note}")
    lines += ["", "Targets (issue 5); ratio = median/median, [min, max] over the paired rounds:"]
    for t in targets:
        if t["value"] is None:
            lines.append(f"  ?    {t['target']}: {t['note']}")
            continue
        mark = "MET " if t["met"] else "MISS"
        if t["reference"] is None:
            val = f"{_fmt(t['value'])} [{_fmt(t['value_min'])}, {_fmt(t['value_max'])}] " \
                  f"= {t['value'] / t['threshold']:.2f}x of target"
        else:
            val = f"ratio {t['value']:.2f} [{t['value_min']:.2f}, {t['value_max']:.2f}] (need >= {t['threshold']:g})"
        lines.append(f"  {mark} {t['target']}: {val}")
    return "\n".join(lines)


def _machine() -> dict:
    info = {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "numpy": np.__version__}
    try:
        info["loadavg"] = os.getloadavg()
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except Exception:  # noqa: BLE001
        pass
    return info


# ----------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vapf-bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smallest configuration (B<=16, short repeats)")
    from vapf_env.train.cli import positive_int, positive_number
    from vapf_env.validation import check_num_envs

    def batch(text: str) -> int:
        try:
            return check_num_envs(positive_int(text), "a batch size (--soak-envs, --reset-envs)")
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    p.add_argument("--repeats", type=positive_int, default=None, help="repeats per figure (default 5, --quick 3)")
    p.add_argument("--min-time", type=positive_number, default=None,
                   help="seconds per repeat (default 1.0, --quick 0.05)")
    p.add_argument("--only", default=None, help="comma-separated substrings: run only matching rows")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the results as JSON")
    p.add_argument("--soak", action="store_true", help="run the soak test instead of the table")
    p.add_argument("--soak-steps", type=positive_number, default=1e7, help="soak agent-steps (default 1e7)")
    p.add_argument("--soak-envs", type=batch, default=4096, help="soak batch size B (default 4096)")
    p.add_argument("--reset-envs", type=batch, default=None,
                   help="B of the reset/* rows (default 4096, --quick 16; the issue-18 targets are at 4096)")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    announce_compile("vapf-bench")  # (the warm-up before each row's timing compiles them)
    cmd = "vapf-bench " + " ".join(sys.argv[1:] if argv is None else argv)
    result: dict[str, Any] = {"command": cmd.strip(), "machine": _machine(),
                              "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    if args.soak:
        print(f"soak: {args.soak_steps:,.0f} agent-steps of random actions on 'random' scenarios, B={args.soak_envs}")
        soak = run_soak(args.soak_steps, args.soak_envs, seed=args.seed)
        result["soak"] = soak
        print(f"soak: {soak['agent_steps']:,} agent-steps ({soak['batch_steps']} batch steps, "
              f"{soak['episodes_ended']} episodes ended) in {soak['wall_s']:.1f} s")
        for k, v in soak["counts"].items():
            print(f"  {k:<24} {v}")
        for e in soak["examples"]:
            print(f"  example: {e}")
        print(f"soak faults: {soak['faults']}")
        status = 0 if soak["faults"] == 0 else 1
    else:
        repeats = args.repeats or (3 if args.quick else 5)
        if repeats < 3:
            raise SystemExit("vapf-bench: --repeats must be at least 3")
        min_time = args.min_time or (0.05 if args.quick else 1.0)
        benches = build_benches(args.quick, args.reset_envs)
        if args.only:
            keys = [s.strip() for s in args.only.split(",") if s.strip()]
            benches = [b for b in benches if any(k in b.key for k in keys)]
        print(f"vapf-bench: {len(benches)} benchmarks, {repeats} interleaved rounds of ~{min_time:g} s each")
        run_benches(benches, repeats=repeats, min_time=min_time)
        targets = evaluate_targets(benches)
        m = result["machine"]
        header = (f"command: {result['command']}\nmachine: {m['cpus']} CPUs, {m['platform']}, numpy {m['numpy']}"
                  + (f", torch {m['torch']} ({m['torch_threads']} threads)" if "torch" in m else "")
                  + f"\nPPO hyperparameters (both training rows): {PPO_HPARAMS}"
                  + "\ncore and scaling rows run the kernels on 1 thread, rows ending /threads on "
                  + f"{os.cpu_count()} (opt-in: vapf_env._numba.set_num_threads / VAPF_NUM_THREADS)"
                  + "\ncore, scaling and vecenv rows: each repeat times whole episodes from the start state"
                  + f" ({'/'.join(str(k) for k in sorted({b.iters for b in benches if b.episodes})) or '-'} steps)"
                  + f"\nmedian of {repeats} repeats after warm-up; spread = (max - min) / median")
        print()
        print(format_table(benches, targets, header))
        result.update(repeats=repeats, min_time=min_time, ppo_hparams=PPO_HPARAMS, targets=targets,
                      rows=[{"key": b.key, "config": b.config, "unit": b.unit, "rates": b.rates, **_stats(b.rates),
                             "env_steps_per_s": (_stats(b.rates)["median"] / b.agents_per_env
                                                 if b.rates and b.agents_per_env else None),
                             "note": b.note} for b in benches])
        status = 0
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2, default=float)
        print(f"wrote {args.json}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
