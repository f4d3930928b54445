"""Resumable ``vapf-train`` runs: checkpoints at PPO rollout boundaries, on SIGINT/SIGTERM and
every ``--checkpoint-freq`` timesteps, and ``--resume`` from them (docs/residual-learning.md).

A resumed PPO run ends with the same model, bit for bit, as the uninterrupted run. What that
takes is saved in ``RUN_DIR/checkpoint/``, nothing of it pickled:

- ``NAME.zip``: the weights and the optimiser state at the start of a rollout (the rollout that
  was running when the run stopped is discarded and collected again);
- ``state.pt``: the step counters, the torch, numpy and ``random`` RNG states, SB3's episode
  buffers and the held-out evaluations so far, read with ``torch.load(weights_only=True)``;
- ``actions.npy`` (read with ``allow_pickle=False``): every action the training envs were
  stepped with, with the resets and seeds in ``state.pt``. The envs are deterministic given
  their seed and actions, so ``--resume`` rebuilds them and replays the log (at the env's own
  speed, no network) instead of saving simulator internals.

SAC keeps a replay buffer that is not saved: its checkpoints hold the weights only (loadable by
``vapf-eval``), and ``--resume`` refuses a SAC run.
"""

from __future__ import annotations

import random
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from vapf_env.agents.checkpoint import CheckpointError, atomic_write_bytes, config_digest, save_checkpoint, write_json

__all__ = ["ActionLog", "StopOnSignal", "Snapshot", "write_checkpoint", "read_checkpoint", "restore", "CHECKPOINT_DIR"]

CHECKPOINT_DIR = "checkpoint"
STATE_FORMAT = "vapf-train-state-v1"


class ActionLog(VecEnvWrapper):
    """Records every ``reset``, ``seed`` and the actions of every ``step`` of a VecEnv, so that a
    fresh env of the same construction can be brought to the same state (:meth:`replay`)."""

    def __init__(self, venv):
        super().__init__(venv)
        self.actions: list[np.ndarray] = []
        self.events: list[tuple[str, int, Any]] = []  # (kind, number of steps before it, value)

    def reset(self):
        self.events.append(("reset", len(self.actions), None))
        return self.venv.reset()

    def seed(self, seed=None):
        self.events.append(("seed", len(self.actions), None if seed is None else int(seed)))
        return self.venv.seed(seed)

    def step_async(self, actions) -> None:
        self.actions.append(np.array(actions, copy=True))
        self.venv.step_async(actions)

    def step_wait(self):
        return self.venv.step_wait()

    def truncate(self, steps: int, events: int) -> None:
        """Forget what came after ``steps`` steps and ``events`` events."""
        del self.actions[steps:]
        del self.events[events:]

    def replay(self, actions: np.ndarray, events: list) -> tuple[np.ndarray | None, np.ndarray]:
        """Apply the recorded ``events`` and ``actions`` ``(T, lanes, 3)`` to the wrapped env, and
        record them. Returns the last observation and the last step's dones (all True after a reset)."""
        obs, dones = None, np.ones(self.num_envs, dtype=bool)
        pending = sorted(events, key=lambda e: e[1])
        k = 0
        for t in range(len(actions) + 1):
            while k < len(pending) and pending[k][1] == t:
                kind, _, value = pending[k]
                if kind == "reset":
                    obs, dones = self.reset(), np.ones(self.num_envs, dtype=bool)
                elif kind == "seed":
                    self.seed(value)
                k += 1
            if t < len(actions):
                obs, _, dones, _ = self.step(actions[t])
        return obs, dones


class StopOnSignal:
    """While active, the first SIGINT or SIGTERM sets :attr:`requested` (training stops at the
    next step and saves a checkpoint); a second one aborts at once (``KeyboardInterrupt``)."""

    def __init__(self):
        self.requested: str | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.requested is not None:
            self.__exit__()
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name
        print(f"vapf-train: {self.requested}: stopping at the next step and saving a checkpoint "
              "(send it again to abort without saving)", flush=True)

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}
        return False


class Snapshot:
    """What a PPO run is at the start of a rollout (weights excepted: they do not change during
    a rollout): counters, RNG states, episode buffers, evaluation history, log lengths."""

    def __init__(self, model, log: ActionLog, callback):
        self.num_timesteps = int(model.num_timesteps)
        self.n_updates = int(model._n_updates)
        self.episode_num = int(model._episode_num)
        self.ep_info = [dict(e) for e in (model.ep_info_buffer or [])]
        self.last_obs = np.array(model._last_obs, copy=True)
        self.episode_starts = np.array(model._last_episode_starts, copy=True)
        self.steps, self.events = len(log.actions), len(log.events)
        import torch

        self.torch_rng = torch.get_rng_state()
        np_state = np.random.get_state()
        self.numpy_rng = [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])]
        self.python_rng = random.getstate()
        self.history = [dict(h) for h in callback.history]
        self.best_score = float(callback.best_score)
        self.next_eval = int(callback._next)


def write_checkpoint(run_dir: Path, name: str, model, config: dict, log: ActionLog | None = None,
                     snap: Snapshot | None = None, *, reason: str) -> Path:
    """Write ``RUN_DIR/checkpoint/`` (a new directory renamed over the old one): the model as
    ``NAME.zip`` with config.json beside it and, for PPO (``log`` and ``snap`` given), the
    resumable state. Returns the directory."""
    import torch

    final = run_dir / CHECKPOINT_DIR
    tmp = run_dir / f".{CHECKPOINT_DIR}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    timesteps = snap.num_timesteps if snap is not None else int(model.num_timesteps)
    save_checkpoint(model, tmp / name, config)
    write_json(tmp / "config.json", dict(config, checkpoint_timesteps=timesteps, checkpoint_reason=reason))
    if log is not None and snap is not None:
        acts = log.actions[:snap.steps]
        arr = np.stack(acts).astype(np.result_type(*acts)) if acts else np.zeros((0, log.num_envs, 3), np.float32)
        with open(tmp / "actions.npy", "wb") as fh:
            np.save(fh, arr, allow_pickle=False)
        state = {"format": STATE_FORMAT, "config_sha256": config_digest(config), "num_timesteps": snap.num_timesteps,
                 "n_updates": snap.n_updates, "episode_num": snap.episode_num, "ep_info": snap.ep_info,
                 "last_obs": torch.from_numpy(snap.last_obs), "episode_starts": torch.from_numpy(snap.episode_starts),
                 "events": [list(e) for e in log.events[:snap.events]], "torch_rng": snap.torch_rng,
                 "numpy_rng": snap.numpy_rng, "python_rng": snap.python_rng, "history": snap.history,
                 "best_score": snap.best_score, "next_eval": snap.next_eval, "bc": config.get("bc")}
        buf = __import__("io").BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(tmp / "state.pt", buf.getvalue())
    old = run_dir / f".{CHECKPOINT_DIR}.old"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def read_checkpoint(run_dir: Path, name: str, config: dict) -> dict:
    """The resumable state of ``RUN_DIR/checkpoint/`` (weights-only loads), checked against the
    run's ``config`` (its hash); raises :class:`CheckpointError` naming what is wrong."""
    import torch

    from vapf_env.agents.checkpoint import read_config_hash

    ckpt = run_dir / CHECKPOINT_DIR
    state_path, zip_path, act_path = ckpt / "state.pt", ckpt / name, ckpt / "actions.npy"
    for p in (state_path, zip_path, act_path):
        if not p.is_file():
            raise CheckpointError(f"--resume: {p} is missing; {run_dir} has no resumable checkpoint "
                                  "(SAC runs and runs stopped before their first rollout have none)")
    try:
        state = torch.load(state_path, weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"--resume: {state_path} is not a weights-only state file (refused): {exc}") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CheckpointError(f"--resume: {state_path}: not a {STATE_FORMAT} file")
    want = config_digest(config)
    if state.get("config_sha256") != want or read_config_hash(zip_path) != want:
        raise CheckpointError(f"--resume: the checkpoint in {ckpt} belongs with other options than these "
                              f"(config hash {str(state.get('config_sha256'))[:12]}... vs {want[:12]}...); resume "
                              "with the run's own options (its config.json 'args')")
    state["actions"] = np.load(act_path, allow_pickle=False)
    return state


def restore(model, log: ActionLog, callback, state: dict, zip_path: Path) -> None:
    """Bring a freshly built PPO ``model``, its env ``log`` (fresh) and ``callback`` to ``state``."""
    import torch

    from vapf_env.agents.checkpoint import read_weights

    read_weights(zip_path)  # the zip passes the entry checks (set_parameters reads its .pth files weights-only)
    model.set_parameters(str(zip_path), exact_match=True, device=model.device)
    obs, dones = log.replay(state["actions"], [tuple(e) for e in state["events"]])
    saved = state["last_obs"].numpy()
    if obs is None or obs.shape != saved.shape or not np.array_equal(obs, saved):
        raise CheckpointError("--resume: replaying the recorded actions did not reproduce the saved observation "
                              "(the envs are not those of the run: another vapf-env version?)")
    model._last_obs = obs
    model._last_episode_starts = state["episode_starts"].numpy()
    model.num_timesteps = int(state["num_timesteps"])
    model._n_updates = int(state["n_updates"])
    model._episode_num = int(state["episode_num"])
    from collections import deque

    model.ep_info_buffer = deque(state["ep_info"], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    callback.history = list(state["history"])
    callback.best_score = float(state["best_score"])
    callback._next = int(state["next_eval"])
    torch.set_rng_state(state["torch_rng"])
    kind, keys, pos, has_gauss, cached = state["numpy_rng"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = state["python_rng"]
    random.setstate((py[0], tuple(py[1]), py[2]))
