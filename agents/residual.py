"""Helpers for Stable-Baselines3 residual policies on top of an APF expert.

A residual policy outputs ``a`` in ``Box(-1, 1, (3,))`` per follower; the applied action is
``clip(expert + scale · a, -1, 1)`` (:func:`vapf_env.vec_env.residual_action`). Known facts on
residual RL that these helpers implement:

- the action head is zero-initialised (:class:`ResidualActorCriticPolicy`,
  :class:`ResidualSACPolicy`), so the untrained policy's mean action is exactly the expert;
- with PPO a low ``log_std_init`` keeps early exploration from wrecking the expert
  (:func:`policy_kwargs`);
- SAC/TD3 warm up on expert-only transitions (zero residual) instead of uniform random actions
  (:func:`expert_warmup`);
- :meth:`ResidualPolicy.load` restores a checkpoint plus its ``config.json`` and refuses an env
  whose spaces or configuration do not match.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.sac.policies import SACPolicy

from vapf_env.config import EnvConfig
from vapf_env.observation import follower_layout, observe_followers, residual_observation
from vapf_env.vec_env import expert_actions, residual_action

__all__ = ["ResidualActorCriticPolicy", "ResidualSACPolicy", "policy_kwargs", "zero_action_head",
           "expert_warmup", "ResidualPolicy", "CheckpointMismatch", "ALGOS", "write_config", "make_expert",
           "MATCH_FIELDS", "CONFIG_NAME"]

ALGOS = ("ppo", "sac")
CONFIG_NAME = "config.json"
#: EnvConfig fields a checkpoint must share with the env it acts in: they change what the
#: observation means or what an action does. Scenario-specific ones (horizon, floor,
#: max_obstacles) and the reward weights may differ.
MATCH_FIELDS = ("a_max", "v_max", "substeps", "envelope", "leader", "num_obstacle_obs", "pos_scale", "dt",
                "r_drone", "floor_length", "gains")


class CheckpointMismatch(ValueError):
    """A residual checkpoint does not fit the env (spaces or configuration)."""


# ----------------------------------------------------------------------------- policies
def zero_action_head(policy) -> None:
    """Zero the weights and bias of the action-mean layer of an SB3 PPO/A2C or SAC policy."""
    if isinstance(policy, ActorCriticPolicy):
        layer = policy.action_net
    elif isinstance(policy, SACPolicy):
        layer = policy.actor.mu
    else:
        raise TypeError(f"zero_action_head: unsupported policy {type(policy).__name__}")
    with th.no_grad():
        layer.weight.zero_()
        layer.bias.zero_()


class ResidualActorCriticPolicy(ActorCriticPolicy):
    """``ActorCriticPolicy`` whose action mean starts at exactly 0 (zero residual = the expert)."""

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        zero_action_head(self)


class ResidualSACPolicy(SACPolicy):
    """``SACPolicy`` whose actor mean starts at exactly 0 and whose log-std layer starts at
    ``log_std_init`` (its weights zeroed), so tanh(mean) = 0 is the expert."""

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        zero_action_head(self)
        log_std = self.actor.log_std
        if isinstance(log_std, th.nn.Linear):
            with th.no_grad():
                log_std.weight.zero_()
                log_std.bias.fill_(float(self.actor.log_std_init))


def policy_kwargs(algo: str = "ppo", *, net_arch=(64, 64), log_std_init: float = -2.0) -> dict:
    """SB3 ``policy`` and ``policy_kwargs`` for a residual learner.

    Returns ``{"policy": class, "policy_kwargs": {...}}``; pass both to ``PPO(...)``/``SAC(...)``.
    PPO: zero-initialised action mean and ``log_std_init`` (σ = e^-2 ≈ 0.14 by default).
    SAC: zero-initialised mean and log-std bias ``log_std_init``.
    """
    algo = algo.lower()
    arch = [int(x) for x in net_arch]
    if algo == "ppo":
        return {"policy": ResidualActorCriticPolicy,
                "policy_kwargs": {"net_arch": dict(pi=arch, vf=arch), "log_std_init": float(log_std_init)}}
    if algo == "sac":
        return {"policy": ResidualSACPolicy,
                "policy_kwargs": {"net_arch": arch, "log_std_init": float(log_std_init)}}
    raise ValueError(f"unknown algo {algo!r}; valid algos are {ALGOS}")


def expert_warmup(model, steps: int) -> int:
    """Fill an off-policy model's replay buffer with expert-only transitions (zero residual).

    Runs ``steps`` vector steps of ``model.get_env()`` with action 0 (the expert exactly) and
    stores them as SB3's ``_store_transition`` does (terminal observations on autoreset,
    timeouts marked). Call before ``model.learn(...)``; set ``learning_starts`` to 0 so SB3 does
    not add uniform random actions on top. Returns the number of transitions stored.
    """
    env = model.get_env()
    if env is None:
        raise ValueError("expert_warmup: the model has no env")
    buf = model.replay_buffer
    if buf is None:
        raise ValueError("expert_warmup: the model has no replay buffer (not an off-policy algorithm?)")
    obs = env.reset()
    zero = np.zeros((env.num_envs,) + env.action_space.shape, dtype=np.float32)
    stored = 0
    for _ in range(int(steps)):
        new_obs, rewards, dones, infos = env.step(zero)
        next_obs = new_obs.copy()
        for i, done in enumerate(dones):
            if done and infos[i].get("terminal_observation") is not None:
                next_obs[i] = infos[i]["terminal_observation"]
        buf.add(obs, next_obs, zero, rewards, dones, infos)
        obs = new_obs
        stored += env.num_envs
    model._last_obs = obs
    return stored


# ----------------------------------------------------------------------------- config / experts
def make_expert(name: str):
    """An expert by its ``vapf-eval`` name (``composite``, ``conventional``, ``leader-follower``)."""
    from agents import EXPERTS

    if name not in EXPERTS:
        raise ValueError(f"unknown expert {name!r}; valid experts are {sorted(EXPERTS)}")
    return EXPERTS[name]()


def write_config(path: str | Path, *, env_config: EnvConfig, scenario: str, scale: float, algo: str,
                 expert: str | None, residual: bool, extra: dict | None = None,
                 slot_error_obs: bool = False, leader_accel_obs: bool = False) -> dict:
    """Write the run's ``config.json`` (env config via ``EnvConfig.to_dict()``) and return it.
    ``slot_error_obs`` and ``leader_accel_obs`` are recorded only when True, so configs of runs
    without them are unchanged (a missing field reads as False)."""
    data = {"format": "vapf-residual-v1", "algo": algo, "residual": bool(residual), "scale": float(scale),
            "expert": expert, "scenario": str(scenario), "env_config": env_config.to_dict()}
    if slot_error_obs:
        data["slot_error_obs"] = True
    if leader_accel_obs:
        data["leader_accel_obs"] = True
    if extra:
        data.update(extra)
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    return data


def _config_diff(saved: dict, config: EnvConfig) -> list[str]:
    current = config.to_dict()
    out = []
    for name in MATCH_FIELDS:
        if name in saved and saved[name] != current[name]:
            out.append(f"{name}: checkpoint {saved[name]!r} vs env {current[name]!r}")
    return out


class ResidualPolicy:
    """A trained residual (or from-scratch) SB3 policy with its expert, acting like an expert.

    ``policy(state) -> (B, N, 3)`` normalised follower actions (batched; used by ``vapf-eval``),
    ``policy.act(state)`` adds the expert's leader action, ``policy.actions(env)`` gives
    ``{agent: float32 (3,)}`` for a PettingZoo env. Actions are deterministic (the mean).
    """

    def __init__(self, model, config: dict, expert=None, path: str | None = None):
        self.model = model
        self.config = config
        self.expert = expert
        self.path = path
        self.residual = bool(config.get("residual", expert is not None))
        self.scale = float(config.get("scale", 0.3))
        self.slot_error_obs = bool(config.get("slot_error_obs", False))
        if self.slot_error_obs and not self.residual:
            raise CheckpointMismatch("slot_error_obs needs a residual checkpoint (the field follows expert_action)")
        self.leader_accel_obs = bool(config.get("leader_accel_obs", False))
        if self.leader_accel_obs and not self.residual:
            raise CheckpointMismatch("leader_accel_obs needs a residual checkpoint (the field follows expert_action)")
        self.saved_env = dict(config.get("env_config", {}))
        self.leader_mode = getattr(expert, "leader_mode", self.saved_env.get("leader", "composite"))
        self.name = f"residual:{path}" if path else "residual"

    def __repr__(self) -> str:
        return f"ResidualPolicy(path={self.path!r}, algo={self.config.get('algo')!r}, scale={self.scale})"

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> "ResidualPolicy":
        """Load ``path`` (an SB3 ``.zip``) and the ``config.json`` beside it."""
        path = Path(path)
        if not path.exists() and path.with_suffix(".zip").exists():
            path = path.with_suffix(".zip")
        if not path.is_file():
            raise FileNotFoundError(f"residual checkpoint {path} not found")
        cfg_path = path.parent / CONFIG_NAME
        if not cfg_path.is_file():
            raise FileNotFoundError(f"residual checkpoint {path}: no {CONFIG_NAME} beside it (written by vapf-train)")
        try:
            config = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{cfg_path}: invalid JSON: {exc}") from exc
        for key in ("algo", "env_config"):
            if key not in config:
                raise ValueError(f"{cfg_path}: missing field {key!r}")
        algo = str(config["algo"]).lower()
        if algo == "ppo":
            from stable_baselines3 import PPO as Algo
        elif algo == "sac":
            from stable_baselines3 import SAC as Algo
        else:
            raise ValueError(f"{cfg_path}: field 'algo' must be one of {ALGOS}, got {algo!r}")
        model = Algo.load(str(path), device=device)
        expert = make_expert(config["expert"]) if config.get("residual", True) and config.get("expert") else None
        if config.get("residual", True) and expert is None:
            raise ValueError(f"{cfg_path}: a residual checkpoint needs field 'expert'")
        slot = config.get("slot_error_obs", False)
        if not isinstance(slot, bool):
            raise ValueError(f"{cfg_path}: field 'slot_error_obs' must be true or false, got {slot!r}")
        lacc = config.get("leader_accel_obs", False)
        if not isinstance(lacc, bool):
            raise ValueError(f"{cfg_path}: field 'leader_accel_obs' must be true or false, got {lacc!r}")
        flags = f"slot_error_obs={slot}, leader_accel_obs={lacc}"
        policy = cls(model, config, expert, str(path))
        want = 3
        if model.action_space.shape != (want,):
            raise CheckpointMismatch(f"{path}: action space {model.action_space} is not Box(-1, 1, (3,))")
        obs_shape = tuple(model.observation_space.shape)
        saved_dim = config.get("obs_dim")
        if saved_dim is not None and obs_shape != (int(saved_dim),):
            raise CheckpointMismatch(
                f"{path}: the checkpoint's observation shape {obs_shape} differs from {cfg_path}'s obs_dim "
                f"{saved_dim} ({flags}); the config.json belongs with another checkpoint")
        n = config.get("num_followers")
        k = policy.saved_env.get("num_obstacle_obs")
        if n is not None and k is not None:
            dim = policy.obs_dim(int(n), int(k))
            if obs_shape != (dim,):
                raise CheckpointMismatch(
                    f"{path}: observation shape {obs_shape} does not fit {cfg_path} (N={n}, num_obstacle_obs={k}, "
                    f"residual={policy.residual}, {flags} give ({dim},)); was the checkpoint trained with "
                    f"other observation flags (--slot-error-obs, --leader-accel-obs)?")
        return policy

    def obs_dim(self, num_followers: int, num_obstacle_obs: int) -> int:
        """The lane observation size this policy builds for N followers and K obstacles."""
        return (follower_layout(num_followers, num_obstacle_obs).dim + (3 if self.residual else 0)
                + (3 if self.slot_error_obs else 0) + (3 if self.leader_accel_obs else 0))

    # ------------------------------------------------------------------ checks
    def check_compatible(self, config: EnvConfig, num_followers: int) -> None:
        """Raise :class:`CheckpointMismatch` naming what differs between checkpoint and env."""
        problems = _config_diff(self.saved_env, config)
        dim = self.obs_dim(num_followers, config.num_obstacle_obs)
        obs_shape = tuple(self.model.observation_space.shape)
        if obs_shape != (dim,):
            problems.insert(0, f"observation shape: checkpoint {obs_shape} vs env ({dim},) "
                               f"(N={num_followers}, num_obstacle_obs={config.num_obstacle_obs}, "
                               f"residual={self.residual}, slot_error_obs={self.slot_error_obs}, "
                               f"leader_accel_obs={self.leader_accel_obs})")
        if problems:
            raise CheckpointMismatch(f"residual checkpoint {self.path} does not match the env: " + "; ".join(problems))

    # ------------------------------------------------------------------ acting
    def reset(self) -> None:
        if self.expert is not None and hasattr(self.expert, "reset"):
            self.expert.reset()

    def _obs(self, state, expert_action):
        obs = observe_followers(state)
        if expert_action is not None:
            obs = residual_observation(obs, state, expert_action, slot_error_obs=self.slot_error_obs,
                                       leader_accel_obs=self.leader_accel_obs)
        return obs

    def _apply(self, obs, expert_action) -> np.ndarray:
        b, n, d = obs.shape
        a, _ = self.model.predict(obs.reshape(b * n, d), deterministic=True)
        a = np.asarray(a, dtype=np.float64).reshape(b, n, 3)
        if expert_action is None:
            return np.clip(a, -1.0, 1.0)
        return residual_action(expert_action, a, self.scale)

    def __call__(self, state) -> np.ndarray:
        """Normalised follower actions ``(B, N, 3)`` float64 for a batched ``state``."""
        self.check_compatible(state.config, state.num_followers)
        e = expert_actions(self.expert, state) if self.expert is not None else None
        return self._apply(self._obs(state, e), e)

    def act(self, state):
        """(followers ``(B, N, 3)``, leader ``(B, 3)``) normalised; the leader action is the
        expert's (needs an expert with ``act``)."""
        fol = self(state)
        if self.expert is None or not hasattr(self.expert, "leader_accel"):
            raise ValueError("ResidualPolicy.act needs an expert with a leader law")
        lead = self.expert.normalise(self.expert.leader_accel(state), state.config.a_max)
        return fol, lead

    def actions(self, env) -> dict[str, np.ndarray]:
        """``{follower: float32 (3,)}`` for a PettingZoo :class:`vapf_env.FormationParallelEnv`."""
        base = getattr(env, "unwrapped", env)
        core = getattr(base, "core", None)
        if core is None:
            raise ValueError(f"ResidualPolicy.actions needs a vapf_env ParallelEnv, got {type(env).__name__}")
        if getattr(base, "has_leader_agent", False):
            raise ValueError("ResidualPolicy.actions does not drive a 'leader' agent; use leader != 'agent'")
        state = core.state
        self.check_compatible(state.config, state.num_followers)
        names = list(base.follower_names)
        if self.expert is not None:
            ex = self.expert.actions(base)
            e = np.stack([np.asarray(ex[a], dtype=np.float64) for a in names])[None]
        else:
            e = None
        act = self._apply(self._obs(state, e), e)
        return {a: act[0, i].astype(np.float32) for i, a in enumerate(names)}
