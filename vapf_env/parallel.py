"""PettingZoo ``ParallelEnv`` adapter: the batched core with B = 1."""

from __future__ import annotations

import math
import operator
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .config import EnvConfig
from .extras import warn_torch_threads
from .core import FormationCore
from .metrics import info_metrics
from .observation import follower_layout, leader_layout, observe_followers, observe_leader
from .backend import get_backend
from .render import Trail
from .validation import ACTION_RESCALE_ABOVE, POLICY_DTYPES, as_action, bound_actions, check_action_dict, to_accel

__all__ = ["FormationParallelEnv", "parallel_env", "state_vector", "follower_infos", "lane_results"]

_AIR_KEYS = ("alpha", "beta", "bank", "lift", "thrust")
_NDARRAY = np.ndarray


def follower_infos(res, names: list[str]) -> dict[str, dict]:
    """Per-follower info of lane 0 of a :class:`vapf_env.core.StepResult`: the aircraft mapping
    (``alpha``, ``beta``, ``bank`` [rad], ``lift``, ``thrust`` [N]), ``formation_error`` [m] and
    ``collided``, as Python scalars."""
    error, collided = res.formation_error.item(0), res.collided.item(0)  # a float and a bool
    air = res.aircraft
    cols = [v.tolist()[0] for v in air.values()]
    if tuple(air) == _AIR_KEYS:  # always (core.StepResult's aircraft dict): a dict display per follower
        return {a: {"alpha": al, "beta": be, "bank": ba, "lift": li, "thrust": th, "formation_error": error,
                    "collided": collided} for a, al, be, ba, li, th in zip(names, *cols)}
    keys = (*air, "formation_error", "collided")
    return {a: dict(zip(keys, row + (error, collided))) for a, row in zip(names, zip(*cols))}


def lane_results(res, names: list[str]) -> tuple[dict, dict, bool, bool]:
    """(rewards, :func:`follower_infos`, terminated, truncated) of a one-lane
    :class:`vapf_env.core.StepResult`, as Python scalars: from its ``per_drone`` and ``flags``
    blocks with one call each where it has them (the fused B = 1 step's), else field by field."""
    d, flags = res.per_drone, res.flags
    if d is None or flags is None or flags.shape[1] != 1:
        return (dict(zip(names, res.reward.tolist()[0])), follower_infos(res, names), res.terminated.item(0),
                res.truncated.item(0))
    (collided,), _, (term,), (trunc,) = flags.tolist()
    error = res.formation_error.item(0)
    (rew,), (alpha,), (beta,), (bank,), (lift,), (thrust,) = d.tolist()  # each: a value per follower
    # (a loop by index: a comprehension over a zip of six lists cost 0.9 µs more at N = 3)
    rewards, infos = {}, {}
    i = 0
    for a in names:
        infos[a] = {"alpha": alpha[i], "beta": beta[i], "bank": bank[i], "lift": lift[i], "thrust": thrust[i],
                    "formation_error": error, "collided": collided}
        rewards[a] = rew[i]
        i += 1
    return rewards, infos, term, trunc


def state_vector(state) -> np.ndarray:
    """Global state ``(B, S)`` float32 for centralised critics: follower positions and velocities,
    leader and target position and velocity, then per obstacle centre, velocity, r, h, active."""
    b = state.num_envs
    parts = [state.pos.reshape(b, -1), state.vel.reshape(b, -1), state.leader_pos, state.leader_vel,
             state.target_pos, state.target_vel,
             np.concatenate([state.obstacle_center, state.obstacle_vel, state.obstacle_radius[..., None],
                             state.obstacle_height[..., None], state.obstacle_active[..., None]],
                            axis=2).reshape(b, -1)]
    return np.concatenate(parts, axis=1).astype(np.float32)


class FormationParallelEnv(ParallelEnv):
    """Drone-formation obstacle avoidance (PettingZoo parallel API).

    ## Description
    N follower drones keep a formation of radius r_a around a virtual leader that tracks a
    moving target through upright cylinders (docs/design.md). Each follower is a double integrator
    ẍ = μ; the leader is driven by the env's leader law (``leader`` option) unless
    ``leader="agent"``, which adds an agent ``"leader"``.

    ## Action Space
    ``Box(-1, 1, (3,), float32)`` per agent: μ / a_max. μ is norm-clipped to a_max (the physical
    limit); any finite value is accepted (one beyond ±1e6 is first divided by its largest
    component, :func:`vapf_env.validation.bound_actions`, so ±1e308 gives μ = ±a_max along its
    direction, not an overflow), NaN/inf raise ``ValueError``.

    ## Observation Space
    ``Box(float32)`` per follower with the named slices of
    :func:`vapf_env.observation.follower_layout`; see :mod:`vapf_env.observation` and
    docs/design.md.

    ## Rewards
    Shaped (weights in :class:`vapf_env.config.RewardWeights`): −formation error − collision
    penalty + shared leader progress − control effort.

    ## Starting State
    The scenario's positions (random scenarios draw them from the env's seeded RNG).

    ## Episode End
    Termination for all agents on a collision or on success (leader within goal_radius of the
    target's final position after it stopped, E ≤ ε_f, no collision). Truncation at the horizon.
    ``infos[agent]["metrics"]`` then holds the episode metrics (docs/metrics.md), an undefined one (NaN in
    :meth:`FormationCore.episode_metrics`) as None (:func:`vapf_env.metrics.info_metrics`).
    ``info["episode"]`` is left to the recorders that own it (SB3's ``Monitor``/``VecMonitor``,
    Gymnasium's ``RecordEpisodeStatistics``).

    ## Arguments
    ``scenario`` (name, file or Scenario), ``render_mode`` (None, "rgb_array", "human") and any
    :class:`vapf_env.config.EnvConfig` field, gain or ``reward_*`` weight as keyword.

    ## Version History
    v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "name": "vapf_formation_v0", "is_parallelizable": True,
                "render_fps": 25}

    def __init__(self, scenario: Any = "paper", render_mode: str | None = None, config: EnvConfig | None = None,
                 **overrides: Any):
        if render_mode not in (None, "human", "rgb_array"):
            raise ValueError(f"render_mode must be None, 'human' or 'rgb_array', got {render_mode!r}")
        warn_torch_threads("FormationParallelEnv")
        self.core = FormationCore(scenario, num_envs=1, config=config, **overrides)
        self.config = self.core.config
        self._a_max = np.array(self.config.a_max, dtype=np.float64)  # 0-d: the cheapest scalar operand of a ufunc
        self._accel_shape = (1, self.core.num_followers, 3)
        self._a_max_float = float(self.config.a_max)
        self.render_mode = render_mode
        n = self.core.num_followers
        self.follower_names = [f"follower_{i}" for i in range(n)]
        # the followers' actions of an action dict in follower order, as a tuple, in one call
        # (itemgetter of several names: scenarios have N >= 2 followers, scenario_schema)
        self._rows = operator.itemgetter(*self.follower_names)
        # (name, index of its row of lane 0 of the observations): a view by one index is half as
        # costly as iterating the lane's rows
        self._obs_rows = [(a, (0, i)) for i, a in enumerate(self.follower_names)]
        self.has_leader_agent = self.config.leader == "agent"
        self.possible_agents = self.follower_names + (["leader"] if self.has_leader_agent else [])
        self.agents: list[str] = []
        self._live: list[str] | None = None  # the list reset() put in self.agents
        self._live_set = frozenset(self.possible_agents)
        k = self.config.num_obstacle_obs
        self.layout = follower_layout(n, k)
        self.leader_obs_layout = leader_layout(n, k)
        low, high = self.layout.bounds()
        fspace = spaces.Box(low, high, dtype=np.float32)
        self.observation_spaces = {a: fspace for a in self.follower_names}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (3,), np.float32) for a in self.possible_agents}
        if self.has_leader_agent:
            llow, lhigh = self.leader_obs_layout.bounds()
            self.observation_spaces["leader"] = spaces.Box(llow, lhigh, dtype=np.float32)
        s_dim = state_vector(self.core.state).shape[1]
        self.state_space = spaces.Box(-np.inf, np.inf, (s_dim,), np.float32)
        self._trail = Trail(render_mode)

    def observation_space(self, agent: str):
        self._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        self._check_agent(agent)
        return self.action_spaces[agent]

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    # ------------------------------------------------------------------ API
    def _observations(self) -> dict[str, np.ndarray]:
        fobs = observe_followers(self.core.state)
        obs = {a: fobs[row] for a, row in self._obs_rows}  # row views
        if self.has_leader_agent:
            obs["leader"] = observe_leader(self.core.state)[0]
        return obs

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.core.reset(seed=seed)
        self.agents = self._live = list(self.possible_agents)
        self._trail.reset(self.core.state)
        infos = {a: {} for a in self.agents}
        return self._observations(), infos

    def step(self, actions: dict):
        core = self.core
        if not core._started:
            raise RuntimeError("step() called before reset()")
        agents = self.agents
        if not agents:
            raise RuntimeError("step() called after the episode ended; call reset()")
        # a plain dict keyed by exactly the live agents passes check_action_dict: skip its set work
        if type(actions) is not dict or agents is not self._live or actions.keys() != self._live_set:
            check_action_dict(actions, agents, self.possible_agents)
        follower = self._follower_accel(actions)
        leader = to_accel(as_action(actions["leader"], "leader")[None], self.config.a_max) if self.has_leader_agent else None
        if get_backend() is core.backend:  # the observations' backend: the step and them in one call
            res, fobs = core.step_observe(follower, leader)
        else:
            res = core.step(follower, leader)
            fobs = observe_followers(core.state)
        if self.render_mode is not None:
            self._trail.append(core.state)
        names = self.follower_names
        obs = {}
        for a, row in self._obs_rows:  # row views (self._observations without the leader; a loop, as lane_results)
            obs[a] = fobs[row]
        rewards, infos, term, trunc = lane_results(res, names)
        if self.has_leader_agent:
            obs["leader"] = observe_leader(core.state)[0]
            rewards["leader"] = float(res.reward[0].sum()) / len(names)  # (numpy's mean: the sum over the count)
            infos["leader"] = {"formation_error": res.formation_error.item(0), "collided": res.collided.item(0)}
        terms = dict.fromkeys(agents, term)
        truncs = dict.fromkeys(agents, trunc)
        if term or trunc:
            ep = info_metrics(core.episode_metrics(0))
            for a in agents:
                infos[a]["metrics"] = dict(ep)
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def _follower_accel(self, actions: dict) -> np.ndarray:
        """The followers' commanded μ ``(1, N, 3)`` float64 [m/s²] (a new array) of their actions:
        float32/float64 arrays of shape (3,) with finite entries within ±:data:`ACTION_RESCALE_ABOVE`
        (what a policy gives), checked and scaled by the core's backend in one call
        (:meth:`vapf_env.backend.Backend.scaled_actions`: at B = 1 each numpy call costs more than
        the arithmetic); anything else through :meth:`_follower_accel_checked`."""
        rows = self._rows(actions)
        for x in rows:
            if type(x) is not _NDARRAY or x.ndim != 1 or x.dtype not in POLICY_DTYPES:
                return self._follower_accel_checked(actions)
        mu = self.core.backend.scaled_actions(rows, self._a_max_float, ACTION_RESCALE_ABOVE)
        return self._follower_accel_checked(actions) if mu is None else mu

    def _follower_accel_checked(self, actions: dict) -> np.ndarray:
        """:meth:`_follower_accel` of any actions: one conversion and one finiteness check for all;
        on any problem the per-agent check runs and names the agent; huge but finite actions keep
        their direction (:func:`vapf_env.validation.bound_actions`)."""
        names = self.follower_names
        try:
            arr = np.array([[actions[a] for a in names]], dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != self._accel_shape:
            arr = np.stack([as_action(actions[a], a) for a in names])[None]
        flat = arr.ravel().tolist()
        if not math.isfinite(sum(flat)):
            arr = np.stack([as_action(actions[a], a) for a in names])[None]
        if max(flat) > ACTION_RESCALE_ABOVE or min(flat) < -ACTION_RESCALE_ABOVE:
            arr = bound_actions(arr)  # the same direction, no overflow in a · a_max
        return np.multiply(arr, self._a_max, out=arr)  # μ = action · a_max in place

    def state(self) -> np.ndarray:
        return state_vector(self.core.state)[0]

    def render(self):
        return self._trail.frame(self.core.state)

    def close(self) -> None:
        self._trail.close()


def parallel_env(scenario: Any = "paper", render_mode: str | None = None, **overrides: Any) -> FormationParallelEnv:
    """Create the PettingZoo ``ParallelEnv`` (:class:`FormationParallelEnv`)."""
    return FormationParallelEnv(scenario=scenario, render_mode=render_mode, **overrides)
