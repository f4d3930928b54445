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
  whose spaces or configuration do not match;
- a residual can be warm-started by behaviour cloning (DAgger) from a hand-written teacher
  (:class:`EdgeOnTeacher`, :func:`behaviour_clone`) and then fine-tuned by PPO.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import SACPolicy

from vapf_env.config import EnvConfig
from vapf_env.observation import follower_layout, observe_followers, residual_observation
from vapf_env.vec_env import ResidualShape, expert_actions, residual_action

__all__ = ["ResidualActorCriticPolicy", "ResidualSACPolicy", "policy_kwargs", "zero_action_head",
           "expert_warmup", "ResidualPolicy", "CheckpointMismatch", "ALGOS", "write_config", "make_expert",
           "MATCH_FIELDS", "CONFIG_NAME", "EdgeOnTeacher", "TEACHERS", "behaviour_clone",
           "ObsSelect"]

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
class EdgeOnTeacher:
    """A hand-written residual that turns the formation edge-on to its direction of travel.

    The formation error E (SPEC §6) leaves the template's orientation free, so the triangle may
    fly in any plane through the leader. This teacher steers it into the *vertical* plane that
    holds the leader's horizontal velocity: seen from the side it is a triangle, seen from ahead
    a vertical line of width 0. Every follower then passes a cylinder on the same side as the
    leader, at about the leader's clearance, which removes most of the "split" episodes (a cylinder passing
    between the followers' slots, which the composite expert's un-inflated leader causes) that
    dominate the composite's forest error.

    With u the unit horizontal leader velocity (+x when it is 0) and z the vertical, the slots are
    s_k = r_a (cos φ_k u + sin φ_k z), φ_k = ``apex`` + 360°·k/N (``apex`` 0: one follower ahead
    of the leader at its height). Follower n takes slot π(n), the assignment that minimises
    Σ_n |p_n − p_l − s_π(n)|² (all N! of them; :attr:`TIE_BREAK` · Σ_n lateral_n · z(s_π(n)) is
    subtracted so that mirror-image followers, as at the start, are told apart by which side of
    the leader they are on rather than by their index). The correction [m/s²] is

        μ_n = μ_c + (m_n − mean_n m_n),   m_n = k_s (p_l + s_π(n) − p_n) + k_sd (v_l − v_n),

    with μ_c = k_c (p_l − c) + k_cd (v_l − v̄) the common-mode centroid PD (c and v̄ the followers'
    mean position and velocity): the shape part is a slot PD with its formation mean removed, the
    centroid part the common mode. The shape part is
    scaled by clip(|v_l,xy| / ``v_min``, 0, 1), so a leader at rest (at the start, at the goal,
    where its heading is noise) does not spin the formation. The raw residual
    is ``clip(μ_n / (scale · a_max), -1, 1)``, and the residual that times one fade for the whole
    formation (``fade="formation"``: w = clip(δ_min / gate, 0, 1), δ_min the smallest normalised
    clearance of any follower; :class:`~vapf_env.vec_env.ResidualShape`).
    Every input is in a follower's residual observation (``own_velocity``, ``leader_rel_position``,
    ``leader_rel_velocity``, ``others``), so a policy can represent the raw
    residual; the env then applies the fade (``residual_gate=gate, residual_fade="formation"``).

    The defaults (k_s 8 s⁻², k_sd 5 s⁻¹, apex 0°, gate 1.5, scale 0.8) came from a small grid on
    forest seeds 0-19, 2000-2059, 3000-3059, ``paper`` and ``random`` 0-59
    (docs/residual-learning.md). Needs N <= 3 (a planar template).

    ``teacher(state)`` gives the applied actions ``(B, N, 3)`` (it acts like an expert, for
    ``vapf-eval --policy teacher:edge-on``); ``teacher.residual(state)`` the residual in [-1, 1].
    """

    leader_mode = "composite"

    #: weight (dimensionless) of the geometric tie-break in the slot assignment's cost
    TIE_BREAK = 1e-3

    def __init__(self, ks: float = 8.0, ksd: float = 5.0, apex: float = 0.0, v_min: float = 0.2,
                 kc: float = 8.0, kcd: float = 6.0, gate: float = 1.5, scale: float = 0.8, expert=None,
                 fade: str = "formation"):
        for name, v in (("ks", ks), ("ksd", ksd), ("v_min", v_min), ("kc", kc), ("kcd", kcd), ("gate", gate)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"EdgeOnTeacher: {name} must be finite and >= 0, got {v!r}")
        if not np.isfinite(apex):
            raise ValueError(f"EdgeOnTeacher: apex must be finite (degrees), got {apex!r}")
        if not (np.isfinite(scale) and 0 < scale <= 1):
            raise ValueError(f"EdgeOnTeacher: scale must be in (0, 1], got {scale!r}")
        if fade not in ResidualShape.FADES:
            raise ValueError(f"EdgeOnTeacher: fade must be one of {ResidualShape.FADES}, got {fade!r}")
        self.ks, self.ksd, self.apex, self.v_min = float(ks), float(ksd), float(apex), float(v_min)
        self.kc, self.kcd, self.gate, self.scale, self.fade = float(kc), float(kcd), float(gate), float(scale), fade
        self.shape = ResidualShape(gate=self.gate, fade=fade)
        self.expert = expert if expert is not None else make_expert("composite")
        self.leader_mode = getattr(self.expert, "leader_mode", "composite")

    def __repr__(self) -> str:
        return (f"EdgeOnTeacher(ks={self.ks}, ksd={self.ksd}, apex={self.apex}, v_min={self.v_min}, "
                f"kc={self.kc}, kcd={self.kcd}, gate={self.gate}, scale={self.scale}, fade={self.fade!r})")

    def reset(self) -> None:
        if hasattr(self.expert, "reset"):
            self.expert.reset()

    def slots(self, state) -> np.ndarray:
        """Each follower's edge-on slot relative to the leader ``(B, N, 3)`` [m]."""
        b, n = state.num_envs, state.num_followers
        if n > 3:
            raise ValueError(f"EdgeOnTeacher needs a planar template (N <= 3 followers), got N = {n}")
        u = state.leader_vel.copy()
        u[:, 2] = 0.0
        length = np.sqrt((u * u).sum(axis=1, keepdims=True))
        u = np.where(length > 1e-9, u / np.where(length > 1e-9, length, 1.0), np.array([1.0, 0.0, 0.0]))
        phi = np.radians(self.apex) + 2.0 * np.pi * np.arange(n) / n
        up = np.array([0.0, 0.0, 1.0])
        slot = state.config.gains.r_a * (np.cos(phi)[None, :, None] * u[:, None, :]
                                         + np.sin(phi)[None, :, None] * up[None, None, :])  # (B, N, 3)
        perms = np.array(list(itertools.permutations(range(n))))  # (P, N): follower i -> slot perms[p, i]
        rel = state.pos - state.leader_pos[:, None, :]
        cand = slot[:, perms]  # (B, P, N, 3)
        cost = ((rel[:, None] - cand) ** 2).sum(axis=(2, 3))  # (B, P)
        # ties (the symmetric start: two followers mirror images across the plane) are broken by
        # geometry, not by follower index, so that one follower's observation decides its slot:
        # a follower to the left of the leader's velocity prefers a higher slot
        left = np.stack([-u[:, 1], u[:, 0], np.zeros(b)], axis=1)
        lat = (rel * left[:, None, :]).sum(axis=2)  # (B, N)
        cost = cost - self.TIE_BREAK * (lat[:, None, :] * cand[..., 2]).sum(axis=2)
        best = perms[np.argmin(cost, axis=1)]  # (B, N)
        return np.take_along_axis(slot, best[:, :, None], axis=1)

    def accel(self, state) -> np.ndarray:
        """The correction μ ``(B, N, 3)`` [m/s²], before the clip and the fade."""
        rel = state.pos - state.leader_pos[:, None, :]
        m = self.ks * (self.slots(state) - rel) + self.ksd * (state.leader_vel[:, None, :] - state.vel)
        speed = np.sqrt((state.leader_vel[:, :2] ** 2).sum(axis=1))
        w = np.clip(speed / self.v_min, 0.0, 1.0) if self.v_min > 0 else (speed > 0).astype(float)
        common = (self.kc * (state.leader_pos - state.pos.mean(axis=1))
                  + self.kcd * (state.leader_vel - state.vel.mean(axis=1)))  # (B, 3): the centroid PD
        centroid = np.broadcast_to(common[:, None, :], state.pos.shape).copy()
        return centroid + w[:, None, None] * (m - m.mean(axis=1, keepdims=True))

    def raw_residual(self, state) -> np.ndarray:
        """``clip(μ / (scale · a_max), -1, 1)`` ``(B, N, 3)``, without the fade."""
        return np.clip(self.accel(state) / (self.scale * state.config.a_max), -1.0, 1.0)

    def residual(self, state) -> np.ndarray:
        """Residual actions ``(B, N, 3)`` in [-1, 1]: :meth:`raw_residual` times the fade."""
        return self.shape.apply(self.raw_residual(state), state)

    def __call__(self, state) -> np.ndarray:
        """Applied normalised follower actions ``(B, N, 3)``: the expert plus the residual."""
        return residual_action(expert_actions(self.expert, state), self.residual(state), self.scale)


#: teachers of ``vapf-train --bc-teacher``
TEACHERS = {"edge-on": EdgeOnTeacher}


def behaviour_clone(model, venv, teacher, lane_steps: int, *, rounds: int = 4, epochs: int = 10,
                    batch_size: int = 4096, learning_rate: float = 1e-3, value_epochs: int = 5, seed: int = 0,
                    log=None) -> list[dict]:
    """Warm-start a PPO residual ``model`` by DAgger on ``teacher``'s residual actions.

    Each of ``rounds`` rounds steps the :class:`vapf_env.VecFormationEnv` ``venv`` (residual mode)
    for ``lane_steps / rounds`` lane-steps and labels every lane observation with
    ``teacher.residual(venv.core.state)`` of the state it was observed in (``raw_residual`` when
    the env applies the teacher's :class:`~vapf_env.vec_env.ResidualShape` itself; another shape
    raises ``ValueError``). Round 0 acts with the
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
    if not np.isclose(getattr(teacher, "scale", venv.residual_scale), venv.residual_scale):
        raise ValueError(f"behaviour_clone: the teacher's scale {teacher.scale} differs from the env's "
                         f"residual_scale {venv.residual_scale}")
    shape = getattr(venv, "residual_shape", None)
    shaped = shape is not None and shape.active
    if shaped and getattr(teacher, "shape", None) != shape:
        raise ValueError(f"behaviour_clone: the env shapes residuals by {shape} but the teacher by "
                         f"{getattr(teacher, 'shape', None)}; build the teacher with the env's gate and fade")
    # an env that applies the teacher's fade itself is taught the teacher's raw residual
    target = teacher.raw_residual if shaped else teacher.residual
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
def make_expert(name: str):
    """An expert by its ``vapf-eval`` name (``composite``, ``conventional``, ``leader-follower``)."""
    from agents import EXPERTS

    if name not in EXPERTS:
        raise ValueError(f"unknown expert {name!r}; valid experts are {sorted(EXPERTS)}")
    return EXPERTS[name]()


def write_config(path: str | Path, *, env_config: EnvConfig, scenario: str, scale: float, algo: str,
                 expert: str | None, residual: bool, extra: dict | None = None, residual_gate: float = 0.0,
                 residual_fade: str | None = None) -> dict:
    """Write the run's ``config.json`` (env config via ``EnvConfig.to_dict()``) and return it.
    ``residual_gate`` and ``residual_fade`` are recorded only when set, so configs of runs without
    them are unchanged (a missing gate reads as off, a missing fade as ``own``)."""
    data = {"format": "vapf-residual-v1", "algo": algo, "residual": bool(residual), "scale": float(scale),
            "expert": expert, "scenario": str(scenario), "env_config": env_config.to_dict()}
    if residual_gate:
        data["residual_gate"] = float(residual_gate)
    if residual_fade is not None:
        data["residual_fade"] = str(residual_fade)
    if extra:
        data.update(extra)
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    return data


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
        check_removed_options(config, path or "config.json")
        gate, fade = config.get("residual_gate", 0.0), config.get("residual_fade")
        if isinstance(gate, bool) or not isinstance(gate, (int, float)):
            raise CheckpointMismatch(f"residual_gate must be a number, got {gate!r}")
        if fade not in (None, *ResidualShape.FADES):
            raise CheckpointMismatch(f"residual_fade must be one of {ResidualShape.FADES}, got {fade!r}")
        try:
            self.residual_shape = ResidualShape(gate, fade)
        except ValueError as exc:
            raise CheckpointMismatch(f"residual shape in config: {exc}") from None
        if self.residual_shape.active and not self.residual:
            raise CheckpointMismatch("residual_gate needs a residual checkpoint")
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
        check_removed_options(config, str(cfg_path))
        policy = cls(model, config, expert, str(path))
        want = 3
        if model.action_space.shape != (want,):
            raise CheckpointMismatch(f"{path}: action space {model.action_space} is not Box(-1, 1, (3,))")
        obs_shape = tuple(model.observation_space.shape)
        saved_dim = config.get("obs_dim")
        if saved_dim is not None and obs_shape != (int(saved_dim),):
            raise CheckpointMismatch(
                f"{path}: the checkpoint's observation shape {obs_shape} differs from {cfg_path}'s obs_dim "
                f"{saved_dim}; the config.json belongs with another checkpoint")
        n = config.get("num_followers")
        k = policy.saved_env.get("num_obstacle_obs")
        if n is not None and k is not None:
            dim = policy.obs_dim(int(n), int(k))
            if obs_shape != (dim,):
                raise CheckpointMismatch(
                    f"{path}: observation shape {obs_shape} does not fit {cfg_path} (N={n}, num_obstacle_obs={k}, "
                    f"residual={policy.residual} give ({dim},)); the config.json belongs with another checkpoint")
        return policy

    def obs_dim(self, num_followers: int, num_obstacle_obs: int) -> int:
        """The lane observation size this policy builds for N followers and K obstacles."""
        return follower_layout(num_followers, num_obstacle_obs).dim + (3 if self.residual else 0)

    # ------------------------------------------------------------------ checks
    def check_compatible(self, config: EnvConfig, num_followers: int) -> None:
        """Raise :class:`CheckpointMismatch` naming what differs between checkpoint and env."""
        problems = _config_diff(self.saved_env, config)
        dim = self.obs_dim(num_followers, config.num_obstacle_obs)
        obs_shape = tuple(self.model.observation_space.shape)
        if obs_shape != (dim,):
            problems.insert(0, f"observation shape: checkpoint {obs_shape} vs env ({dim},) "
                               f"(N={num_followers}, num_obstacle_obs={config.num_obstacle_obs}, "
                               f"residual={self.residual})")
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
        if expert_action is None:
            return np.clip(a, -1.0, 1.0)
        if self.residual_shape.active:
            a = self.residual_shape.apply(a, state)
        return residual_action(expert_action, a, self.scale)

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
