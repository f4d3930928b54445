"""Helpers for Stable-Baselines3 residual policies on top of an APF expert.

A residual policy outputs ``a`` in ``Box(-1, 1, (3,))`` per follower; the applied action is
``clip(expert + scale · w · a, -1, 1)`` with the scale and clearance fade w of a
:class:`vapf_env.config.ResidualConfig` (:func:`vapf_env.residual.apply_residual`;
docs/residual-learning.md). Known facts on residual RL that these helpers implement:

- the action head is zero-initialised (:class:`ResidualActorCriticPolicy`,
  :class:`ResidualSACPolicy`), so the untrained policy's mean action is exactly the expert;
- with PPO a low ``log_std_init`` keeps early exploration from wrecking the expert
  (:func:`policy_kwargs`);
- SAC/TD3 warm up on expert-only transitions (zero residual) instead of uniform random actions
  (:func:`expert_warmup`);
- :meth:`ResidualPolicy.load` builds the network from the ``config.json`` beside a checkpoint and
  copies in only its weights (nothing in the file is unpickled, :mod:`agents.checkpoint`), and
  refuses an env whose spaces or configuration do not match;
- a residual can be warm-started by behaviour cloning (DAgger) from a hand-written teacher
  (:class:`agents.teacher.EdgeOnTeacher`, :func:`behaviour_clone`) and then fine-tuned by PPO.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from gymnasium import spaces

from vapf_env.extras import require_extra

require_extra("stable_baselines3", "train", "vapf_env.agents.residual (SB3 residual policies)")
th = require_extra("torch", "train", "vapf_env.agents.residual (SB3 residual policies)")
from stable_baselines3.common.policies import ActorCriticPolicy  # noqa: E402
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor  # noqa: E402
from stable_baselines3.sac.policies import SACPolicy  # noqa: E402

from vapf_env.agents import make_expert
from vapf_env.agents.checkpoint import CheckpointError, config_digest, read_config_hash, read_weights, write_json
from vapf_env.agents.teacher import TEACHERS, EdgeOnTeacher
from vapf_env.config import EnvConfig, Gains, ResidualConfig
from vapf_env.observation import follower_layout, observe_followers
from vapf_env.residual import apply_residual, expert_actions, residual_layout, residual_observation

__all__ = ["ResidualActorCriticPolicy", "ResidualSACPolicy", "policy_kwargs", "zero_action_head",
           "expert_warmup", "ResidualPolicy", "CheckpointMismatch", "ALGOS", "write_config", "make_expert",
           "MATCH_FIELDS", "CONFIG_NAME", "EdgeOnTeacher", "TEACHERS", "behaviour_clone", "read_residual_config",
           "REMOVED_OPTIONS", "check_removed_options", "policy_record", "build_policy", "WeightsOnlyModel",
           "ObsSelect"]

ALGOS = ("ppo", "sac")
CONFIG_NAME = "config.json"
#: EnvConfig fields a checkpoint must share with the env it acts in: they change what the
#: observation means or what an action does. Scenario-specific ones (horizon, floor,
#: max_obstacles) and the reward weights may differ.
MATCH_FIELDS = ("a_max", "v_max", "substeps", "envelope", "leader", "num_obstacle_obs", "pos_scale", "dt",
                "r_drone", "floor_length", "gains")


class CheckpointMismatch(CheckpointError):
    """A residual checkpoint does not fit the env (spaces or configuration) or its config.json."""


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


class ObsSelect(BaseFeaturesExtractor):
    """Features extractor that passes only the observation entries ``indices`` (flat, in that
    order) to the policy and value networks: a residual that sees what it needs and nothing a
    training scenario could make it overfit to (e.g. ``ObservationLayout.indices``)."""

    def __init__(self, observation_space: spaces.Box, indices):
        dim = int(np.prod(observation_space.shape))
        idx = list(indices)
        if not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in idx):
            raise ValueError(f"ObsSelect: indices must be integers, got {indices!r}")
        idx = [int(i) for i in idx]
        if not idx or min(idx) < 0 or max(idx) >= dim:
            raise ValueError(f"ObsSelect: indices must be a non-empty list in [0, {dim}), got {indices!r}")
        super().__init__(observation_space, features_dim=len(idx))
        self.register_buffer("index", th.as_tensor(idx, dtype=th.long), persistent=False)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return observations.flatten(1).index_select(1, self.index)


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


def policy_kwargs(algo: str = "ppo", *, net_arch=(64, 64), log_std_init: float = -2.0, obs_indices=None) -> dict:
    """SB3 ``policy`` and ``policy_kwargs`` for a residual learner.

    Returns ``{"policy": class, "policy_kwargs": {...}}``; pass both to ``PPO(...)``/``SAC(...)``.
    PPO: zero-initialised action mean and ``log_std_init`` (σ = e^-2 ≈ 0.14 by default).
    SAC: zero-initialised mean and log-std bias ``log_std_init``.
    ``obs_indices``: the networks see only these observation entries (:class:`ObsSelect`).
    """
    algo = algo.lower()
    arch = [int(x) for x in net_arch]
    if algo == "ppo":
        out = {"policy": ResidualActorCriticPolicy,
               "policy_kwargs": {"net_arch": dict(pi=arch, vf=arch), "log_std_init": float(log_std_init)}}
    elif algo == "sac":
        out = {"policy": ResidualSACPolicy,
               "policy_kwargs": {"net_arch": arch, "log_std_init": float(log_std_init)}}
    else:
        raise ValueError(f"unknown algo {algo!r}; valid algos are {ALGOS}")
    if obs_indices is not None:
        out["policy_kwargs"].update(features_extractor_class=ObsSelect,
                                    features_extractor_kwargs={"indices": [int(i) for i in obs_indices]})
    return out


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


# ----------------------------------------------------------------------------- teacher and BC
def behaviour_clone(model, venv, teacher, lane_steps: int, *, rounds: int = 4, epochs: int = 10,
                    batch_size: int = 4096, learning_rate: float = 1e-3, value_epochs: int = 5, seed: int = 0,
                    log=None) -> list[dict]:
    """Warm-start a PPO residual ``model`` by DAgger on ``teacher``'s residual actions.

    Each of ``rounds`` rounds steps the :class:`vapf_env.VecFormationEnv` ``venv`` (residual mode,
    with the teacher's :class:`~vapf_env.config.ResidualConfig`: the env applies its scale and
    fade, another config raises ``ValueError``) for ``lane_steps / rounds`` lane-steps and labels
    every lane observation with ``teacher.raw_residual(venv.core.state)`` of the state it was
    observed in. Round 0 acts with the
    teacher, later rounds with the model's own deterministic action (DAgger: the labels then cover
    the states the learner visits). After each round the action mean is fitted to all labels so
    far (MSE, Adam, ``epochs`` passes). After the last round the value net is fitted to that
    round's discounted returns (``model.gamma``; the last 1/(1-γ)·4 steps of the round, whose
    returns are cut short, are left out), so that PPO fine-tuning does not start from a random
    critic. ``log_std`` is left as it is.

    Returns one dict per round (``round``, ``samples``, ``loss``: the final epoch's mean MSE,
    ``teacher_rms``: the labels' RMS, ``value_loss`` on the last one).
    """
    from stable_baselines3 import PPO

    if not isinstance(model, PPO):
        raise TypeError(f"behaviour_clone supports PPO models, got {type(model).__name__}")
    if getattr(venv, "expert", None) is None:
        raise ValueError("behaviour_clone needs a VecFormationEnv in residual mode (with an expert)")
    if rounds < 1 or epochs < 1 or batch_size < 1:
        raise ValueError(f"behaviour_clone: rounds, epochs and batch_size must be >= 1, got {rounds}, {epochs}, "
                         f"{batch_size}")
    if lane_steps < rounds * venv.num_envs:
        raise ValueError(f"behaviour_clone: lane_steps must be at least rounds x lanes = {rounds * venv.num_envs} "
                         f"(one vector step a round), got {lane_steps}")
    if teacher.residual != venv.residual:
        raise ValueError(f"behaviour_clone: the teacher's residual config {teacher.residual} differs from the "
                         f"env's {venv.residual}; build both from the same ResidualConfig")
    target = teacher.raw_residual  # the env applies the scale and the fade
    lanes = venv.num_envs
    steps = max(1, int(lane_steps) // (rounds * lanes))
    policy = model.policy
    opt = th.optim.Adam(policy.parameters(), lr=learning_rate)
    gen = th.Generator().manual_seed(int(seed))
    obs_all: list[np.ndarray] = []
    lab_all: list[np.ndarray] = []
    history: list[dict] = []
    obs = venv.reset()
    for r in range(rounds):
        round_obs, round_rew, round_done = [], [], []
        for _ in range(steps):
            label = target(venv.core.state).reshape(lanes, 3).astype(np.float32)
            obs_all.append(obs.copy())
            lab_all.append(label)
            round_obs.append(obs_all[-1])
            act = label if r == 0 else policy.predict(obs, deterministic=True)[0]
            obs, rew, done, _ = venv.step(act)
            round_rew.append(rew.astype(np.float32))
            round_done.append(done.copy())
        x = th.as_tensor(np.concatenate(obs_all))
        y = th.as_tensor(np.concatenate(lab_all))
        policy.set_training_mode(True)
        for _ in range(epochs):
            perm = th.randperm(len(x), generator=gen)
            total, count = 0.0, 0
            for i in range(0, len(x), batch_size):
                idx = perm[i:i + batch_size]
                mean = policy.get_distribution(x[idx]).distribution.mean
                loss = th.mean((mean - y[idx]) ** 2)
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
                count += len(idx)
        rec = {"round": r, "samples": int(len(x)), "loss": total / count,
               "teacher_rms": float(th.sqrt(th.mean(y ** 2)))}
        history.append(rec)
        if log is not None:
            log(rec)
    # the critic, on the last round's own returns
    rew = np.stack(round_rew)  # (T, lanes)
    done = np.stack(round_done)
    ret = np.zeros_like(rew)
    acc = np.zeros(lanes, dtype=np.float32)
    for t in range(len(rew) - 1, -1, -1):
        acc = rew[t] + model.gamma * acc * (~done[t])
        ret[t] = acc
    keep = max(0, len(rew) - int(4 / max(1e-6, 1 - model.gamma)))
    if keep > 0 and value_epochs > 0:
        xv = th.as_tensor(np.concatenate(round_obs[:keep]))
        yv = th.as_tensor(ret[:keep].reshape(-1, 1))
        # only the critic's own layers move (a shared features extractor is left as the actor has it)
        critic = [prm for name, prm in policy.named_parameters()
                  if name.startswith(("mlp_extractor.value_net.", "value_net."))]
        vopt = th.optim.Adam(critic, lr=learning_rate)
        for _ in range(value_epochs):
            perm = th.randperm(len(xv), generator=gen)
            total, count = 0.0, 0
            for i in range(0, len(xv), batch_size):
                idx = perm[i:i + batch_size]
                vloss = th.mean((policy.predict_values(xv[idx]) - yv[idx]) ** 2)
                vopt.zero_grad()
                vloss.backward()
                vopt.step()
                total += vloss.item() * len(idx)
                count += len(idx)
        history[-1]["value_loss"] = total / count
    policy.set_training_mode(False)
    return history


# ----------------------------------------------------------------------------- config / experts
def policy_record(net_arch=(64, 64), log_std_init: float = -2.0, obs_indices=None) -> dict:
    """The network a checkpoint's weights belong to, as config.json records it (key ``policy``):
    the :func:`policy_kwargs` arguments ``net_arch``, ``log_std_init`` and ``obs_indices``."""
    return {"net_arch": [int(x) for x in net_arch], "log_std_init": float(log_std_init),
            "obs_indices": None if obs_indices is None else [int(i) for i in obs_indices]}


def write_config(path: str | Path | None, *, env_config: EnvConfig, scenario: str, algo: str, expert: str | None,
                 residual: ResidualConfig | None, num_followers: int | None = None, policy: dict | None = None,
                 extra: dict | None = None, expert_observation: bool = False) -> dict:
    """Write the run's ``config.json`` atomically (``path`` None: only build it) and return it:
    ``env_config`` (``EnvConfig.to_dict()``), ``residual`` (true for a residual run) with
    ``residual_config`` (``ResidualConfig.to_dict()``, None from scratch), ``expert``, ``scenario``,
    ``algo``, ``num_followers`` (default: the scenario's N), ``obs_dim`` (the lane observation
    size), ``policy`` (:func:`policy_record`, default: :func:`policy_kwargs`' defaults; the network
    :meth:`ResidualPolicy.load` builds) and ``extra``; with ``expert_observation`` (a from-scratch
    run that observes ``expert``'s action, ``VecFormationEnv(expert_observation=True)``) also
    ``expert_observation: true`` (the key is absent otherwise)."""
    if expert_observation and (residual is not None or expert is None):
        raise ValueError("write_config: expert_observation needs an expert and no residual")
    if num_followers is None:
        from vapf_env.scenarios import get_scenario

        num_followers = get_scenario(scenario).num_followers
    layout = follower_layout(int(num_followers), env_config.num_obstacle_obs)
    if residual is not None or expert_observation:
        layout = residual_layout(layout)
    data = {"format": "vapf-residual-v1", "algo": algo, "residual": residual is not None,
            "residual_config": residual.to_dict() if residual is not None else None, "expert": expert,
            "scenario": str(scenario), "env_config": env_config.to_dict(), "num_followers": int(num_followers),
            "obs_dim": layout.dim, "policy": policy if policy is not None else policy_record()}
    if expert_observation:
        data["expert_observation"] = True
    if data["policy"]["obs_indices"] is not None:
        data["policy_obs_indices"] = data["policy"]["obs_indices"]
    if extra:
        data.update(extra)
    if path is not None:
        write_json(path, data)
    return data


def read_residual_config(config: dict) -> ResidualConfig | None:
    """The :class:`ResidualConfig` a ``config.json`` records (None for a from-scratch run), as
    :func:`write_config` writes it or, for runs before it, from the top-level ``scale``,
    ``residual_gate`` and ``residual_fade`` (missing: 0.3, 0 and ``own``, as then). Raises
    :class:`CheckpointMismatch` naming a bad field."""
    if not config.get("residual", True):
        return None
    try:
        if config.get("residual_config") is not None:
            return ResidualConfig.from_dict(config["residual_config"])
        return ResidualConfig(scale=config.get("scale", 0.3), gate=config.get("residual_gate", 0.0),
                              fade=config.get("residual_fade") or "own")
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointMismatch(f"residual settings in config.json: {exc.args[0] if exc.args else exc}") from None


#: options of abandoned experiments, removed after tag v0.1-lab, with the neutral value at which a
#: config.json (its top level or its ``args``) may still name them
REMOVED_OPTIONS = {"slot_error_obs": False, "leader_accel_obs": False, "residual_common": False,
                   "residual_lookahead": 0.0, "use_sde": False, "sde_sample_freq": -1}


def check_removed_options(config: dict, where: str = "config.json") -> None:
    """Raise :class:`CheckpointMismatch` naming an option of :data:`REMOVED_OPTIONS` that ``config``
    (or its ``args``) sets to anything but its neutral value; at that value it is tolerated."""
    for scope, data in (("", config), ("args.", config.get("args") or {})):
        for key, neutral in REMOVED_OPTIONS.items():
            if key in data and (data[key] != neutral or isinstance(data[key], bool) != isinstance(neutral, bool)):
                raise CheckpointMismatch(
                    f"{where}: option {scope}{key}={data[key]!r} was removed (an experiment that was not adopted); "
                    f"reproduce this run with git tag v0.1-lab")


#: Gains fields added after checkpoints were first saved, with the values of the law that a
#: checkpoint without them was trained on (0.6's formation feedback of the composite leader off)
GAINS_ADDED = {"k_f": 0.0, "e_f": 0.1, "f_min": 0.5}


def _config_diff(saved: dict, config: EnvConfig) -> list[str]:
    current = config.to_dict()
    out = []
    for name in MATCH_FIELDS:
        if name not in saved:
            continue
        value = saved[name]
        if name == "gains" and isinstance(value, dict):
            value = {**GAINS_ADDED, **value}
        if value != current[name]:
            msg = f"{name}: checkpoint {value!r} vs env {current[name]!r}"
            if name == "gains" and isinstance(value, dict) and value.get("k_f") != current[name].get("k_f"):
                msg += (f" (k_f: the checkpoint was trained with the composite leader's formation feedback k_f="
                        f"{value.get('k_f')!r}; build the env with k_f={value.get('k_f')!r}, e.g. vapf-eval --env "
                        f"k_f={value.get('k_f')!r})")
            out.append(msg)
    return out


def _policy_arch(config: dict, where: str = "config.json") -> dict:
    """The :func:`policy_record` of a config.json: its ``policy`` key, or, for runs before it,
    ``args.net_arch``, ``args.log_std_init`` and ``policy_obs_indices``."""
    rec = config.get("policy")
    if rec is None:
        args = config.get("args") or {}
        if "net_arch" not in args:
            raise CheckpointMismatch(f"{where}: no 'policy' (network) record and no args.net_arch; cannot build the "
                                     "network the weights belong to")
        rec = {"net_arch": args["net_arch"], "log_std_init": args.get("log_std_init", -2.0),
               "obs_indices": config.get("policy_obs_indices")}
    try:
        return policy_record(rec["net_arch"], rec["log_std_init"], rec.get("obs_indices"))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointMismatch(f"{where}: malformed 'policy' record {rec!r}: {exc}") from None


def build_policy(config: dict, where: str = "config.json", device: str = "cpu"):
    """The SB3 policy network (untrained) that a config.json describes: algo, residual or from
    scratch, ``obs_dim`` (lane observation size), Box(-1, 1, (3,)) actions and the
    :func:`policy_record` (net_arch, log_std_init, obs_indices)."""
    algo = str(config["algo"]).lower()
    arch = _policy_arch(config, where)
    dim = config.get("obs_dim")
    if isinstance(dim, bool) or not isinstance(dim, int) or not 0 < dim <= 100_000:
        raise CheckpointMismatch(f"{where}: field 'obs_dim' must be a positive int, got {dim!r}")
    obs_space = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    try:
        pk = policy_kwargs(algo, **arch)
        cls = pk["policy"]
        if not config.get("residual", True):  # from scratch: vapf-train's SB3 default classes
            cls = ActorCriticPolicy if algo == "ppo" else SACPolicy
        policy = cls(obs_space, act_space, lambda _: 0.0, **pk["policy_kwargs"])
    except (TypeError, ValueError) as exc:
        raise CheckpointMismatch(f"{where}: cannot build the network {arch}: {exc}") from None
    return policy.to(device)


class WeightsOnlyModel:
    """What :class:`ResidualPolicy` needs of an SB3 algorithm, around a policy network built from
    config.json: ``policy``, ``observation_space``, ``action_space`` and ``predict``."""

    def __init__(self, policy):
        self.policy = policy
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        return self.policy.predict(observation, state, episode_start, deterministic)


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
        check_removed_options(config, path or "config.json")
        self.expert_observation = config.get("expert_observation", False)
        if not isinstance(self.expert_observation, bool):
            raise CheckpointMismatch(f"{path or 'config.json'}: field 'expert_observation' must be a bool, "
                                     f"got {self.expert_observation!r}")
        self.residual = read_residual_config(dict(config, residual=config.get("residual", expert is not None)))
        if self.expert_observation and (self.residual is not None or expert is None):
            raise CheckpointMismatch(f"{path or 'config.json'}: 'expert_observation' needs an expert and a "
                                     "from-scratch run ('residual': false)")
        self.saved_env = dict(config.get("env_config", {}))
        self.leader_mode = getattr(expert, "leader_mode", self.saved_env.get("leader", "composite"))
        self.name = f"residual:{path}" if path else "residual"

    @property
    def env_overrides(self) -> dict:
        """The env keyword overrides (``FormationCore(..., **policy.env_overrides)``) of the env this
        checkpoint was trained in where today's defaults differ: its leader mode and the gains it
        saved (a checkpoint saved before a gain existed is read with that gain's old law,
        :data:`GAINS_ADDED`: e.g. ``k_f=0.0`` before 0.6's formation feedback)."""
        out = {"leader": self.leader_mode}
        saved = self.saved_env.get("gains")
        if isinstance(saved, dict):
            defaults = Gains().to_dict()
            out.update({k: v for k, v in {**GAINS_ADDED, **saved}.items() if k in defaults and v != defaults[k]})
        return out

    def __repr__(self) -> str:
        return f"ResidualPolicy(path={self.path!r}, algo={self.config.get('algo')!r}, residual={self.residual!r})"

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> "ResidualPolicy":
        """Load ``path`` (a checkpoint ``.zip`` of ``vapf-train``) and the ``config.json`` beside it.

        Nothing in the zip is unpickled: the network is built from config.json
        (:func:`build_policy`) and only its weights are read (:func:`agents.checkpoint.read_weights`).
        Raises :class:`CheckpointMismatch` (a ``ValueError``) naming what is wrong: an unsafe or
        malformed zip, weights that do not fit the network config.json describes, or a zip whose
        config hash is that of another config.json."""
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
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{cfg_path}: invalid JSON: {exc}") from exc
        if not isinstance(config, dict):
            raise ValueError(f"{cfg_path}: expected a JSON object")
        for key in ("algo", "env_config"):
            if key not in config:
                raise ValueError(f"{cfg_path}: missing field {key!r}")
        algo = str(config["algo"]).lower()
        if algo not in ALGOS:
            raise ValueError(f"{cfg_path}: field 'algo' must be one of {ALGOS}, got {algo!r}")
        check_removed_options(config, str(cfg_path))
        saved_hash = read_config_hash(path)
        if saved_hash is not None and saved_hash != config_digest(config):
            raise CheckpointMismatch(
                f"{path}: its config hash {saved_hash[:12]}... is not that of {cfg_path} ({config_digest(config)[:12]}...): "
                "the config.json belongs with another run (a re-run that stopped before saving its model?)")
        observes = config.get("residual", True) or config.get("expert_observation") is True
        expert = make_expert(config["expert"]) if observes and config.get("expert") else None
        if observes and expert is None:
            raise ValueError(f"{cfg_path}: a residual (or expert-observing) checkpoint needs field 'expert'")
        weights = read_weights(path, device=device)
        model = WeightsOnlyModel(build_policy(config, str(cfg_path), device=device))
        try:
            model.policy.load_state_dict(weights, strict=True)
        except (RuntimeError, KeyError) as exc:
            raise CheckpointMismatch(f"{path}: its weights do not fit the network {cfg_path} describes "
                                     f"({_policy_arch(config, str(cfg_path))}): {exc}") from None
        policy = cls(model, config, expert, str(path))
        n, k = config.get("num_followers"), policy.saved_env.get("num_obstacle_obs")
        if n is not None and k is not None and policy.obs_dim(int(n), int(k)) != config["obs_dim"]:
            raise CheckpointMismatch(
                f"{cfg_path}: obs_dim {config['obs_dim']} does not fit N={n}, num_obstacle_obs={k}, "
                f"residual={policy.residual is not None}, expert_observation={policy.expert_observation} "
                f"({policy.obs_dim(int(n), int(k))})")
        return policy

    @property
    def observes_expert(self) -> bool:
        """Whether the observation carries the expert's action (residual or expert_observation)."""
        return self.residual is not None or self.expert_observation

    def obs_dim(self, num_followers: int, num_obstacle_obs: int) -> int:
        """The lane observation size this policy builds for N followers and K obstacles."""
        return follower_layout(num_followers, num_obstacle_obs).dim + (3 if self.observes_expert else 0)

    # ------------------------------------------------------------------ checks
    def check_compatible(self, config: EnvConfig, num_followers: int) -> None:
        """Raise :class:`CheckpointMismatch` naming what differs between checkpoint and env."""
        problems = _config_diff(self.saved_env, config)
        dim = self.obs_dim(num_followers, config.num_obstacle_obs)
        obs_shape = tuple(self.model.observation_space.shape)
        if obs_shape != (dim,):
            problems.insert(0, f"observation shape: checkpoint {obs_shape} vs env ({dim},) "
                               f"(N={num_followers}, num_obstacle_obs={config.num_obstacle_obs}, "
                               f"residual={self.residual is not None}, expert_observation={self.expert_observation})")
        if problems:
            raise CheckpointMismatch(f"residual checkpoint {self.path} does not match the env: " + "; ".join(problems))

    # ------------------------------------------------------------------ acting
    def reset(self) -> None:
        if self.expert is not None and hasattr(self.expert, "reset"):
            self.expert.reset()

    def _obs(self, state, expert_action):
        obs = observe_followers(state)
        if expert_action is not None:
            obs = residual_observation(obs, state, expert_action)
        return obs

    def _apply(self, obs, expert_action, state) -> np.ndarray:
        b, n, d = obs.shape
        a, _ = self.model.predict(obs.reshape(b * n, d), deterministic=True)
        a = np.asarray(a, dtype=np.float64).reshape(b, n, 3)
        if self.residual is None:  # from scratch (the expert, if any, only observed)
            return np.clip(a, -1.0, 1.0)
        return apply_residual(self.residual, expert_action, a, state)

    def __call__(self, state) -> np.ndarray:
        """Normalised follower actions ``(B, N, 3)`` float64 for a batched ``state``."""
        self.check_compatible(state.config, state.num_followers)
        e = expert_actions(self.expert, state) if self.expert is not None else None
        return self._apply(self._obs(state, e), e, state)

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
        act = self._apply(self._obs(state, e), e, state)
        return {a: act[0, i].astype(np.float32) for i, a in enumerate(names)}
