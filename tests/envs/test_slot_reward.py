"""The optional reward term ``reward_slot`` (RewardWeights.slot, 0 by default): each follower's
reward gets ``- slot · |slot_error_n|`` [m] (observation.slot_errors on the state after the step),
in FormationCore (kernel and numpy paths alike), VecFormationEnv and the PettingZoo env."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

import vapf_env
from vapf_env import kernels
from vapf_env.config import EnvConfig, RewardWeights
from vapf_env.core import FormationCore, slot_error_norms
from vapf_env.observation import slot_errors


def _norms(state) -> np.ndarray:
    e = slot_errors(state)
    return np.linalg.norm(e, axis=2)


def _core_rollout(steps=40, num_envs=4, seed=1, **kw):
    """(rewards, slot error norms after each step) of a random-action rollout without resets."""
    core = FormationCore("forest", num_envs=num_envs, **kw)
    core.reset(seed=seed)
    rng = np.random.default_rng(3)
    rewards, norms = [], []
    for k in range(steps):
        a = rng.uniform(-0.5, 0.5, (num_envs, core.num_followers, 3)) * core.config.a_max
        res = core.step(a, residual=rng.uniform(-0.3, 0.3, a.shape) if k % 2 else None)
        rewards.append(res.reward.copy())
        norms.append(_norms(core.state))
    return np.array(rewards), np.array(norms)


# ----------------------------------------------------------------------------- config
def test_config_default_serialised_and_overridable():
    assert RewardWeights().slot == 0.0
    c = EnvConfig.from_overrides(reward_slot=2.5)
    assert c.reward.slot == 2.5
    assert c.to_dict()["reward"]["slot"] == 2.5
    assert EnvConfig.from_dict(c.to_dict()) == c
    assert EnvConfig.from_dict(__import__("json").loads(c.to_json())).reward.slot == 2.5


@pytest.mark.parametrize("bad", [-1.0, -1e-12, math.nan, math.inf, -math.inf])
def test_bad_values_raise(bad):
    with pytest.raises(ValueError, match="slot"):
        RewardWeights(slot=bad)
    with pytest.raises(ValueError, match="slot"):
        EnvConfig.from_overrides(reward_slot=bad)
    with pytest.raises(ValueError, match="slot"):
        FormationCore("paper", reward_slot=bad)


def test_more_than_six_followers_raise():
    FormationCore("hexagon9", num_envs=1)  # off: fine
    with pytest.raises(ValueError, match="N <= 6"):
        FormationCore("hexagon9", num_envs=1, reward_slot=1.0)
    with pytest.raises(ValueError, match="N <= 6"):
        vapf_env.parallel_env("hexagon9", reward_slot=1.0)


def test_train_cli_accepts_reward_slot():
    from train.train import parse_args

    assert parse_args(["--env", "reward_slot=3"]).overrides == {"reward_slot": 3}
    with pytest.raises(SystemExit):
        parse_args(["--env", "reward_slot=-1"])


# ----------------------------------------------------------------------------- FormationCore
def test_zero_weight_changes_nothing():
    r0, _ = _core_rollout()
    r1, _ = _core_rollout(reward_slot=0.0)
    np.testing.assert_array_equal(r0, r1)


@pytest.mark.parametrize("enabled", [True, False])
def test_core_reward_difference(enabled, monkeypatch):
    monkeypatch.setattr(kernels, "ENABLED", enabled and kernels.ENABLED)
    r0, norms = _core_rollout()
    r1, norms1 = _core_rollout(reward_slot=1.7)
    np.testing.assert_array_equal(norms, norms1)  # the reward does not change the dynamics
    assert norms.max() > 0.05  # a real, non-trivial slot error
    np.testing.assert_allclose(r0 - r1, 1.7 * norms, rtol=1e-9, atol=1e-12)


def test_slot_error_norms_rms_is_formation_error():
    core = FormationCore("forest", num_envs=3, reward_slot=1.0)
    core.reset(seed=0)
    for _ in range(30):
        res = core.step(np.random.default_rng(0).uniform(-3, 3, (3, 3, 3)))
    n = slot_error_norms(core.state)
    np.testing.assert_allclose(np.sqrt((n * n).mean(axis=1)), res.formation_error, rtol=1e-7, atol=1e-9)


@pytest.mark.skipif(not kernels.ENABLED, reason="numba kernels not available")
@pytest.mark.parametrize("scenario,leader", [("forest", "composite"), ("paper", "agent")])
def test_kernel_and_numpy_paths_agree(scenario, leader, monkeypatch):
    """As test_kernels.test_fused_core_step_equals_numpy, with the slot term on, through resets."""

    def run(enabled):
        monkeypatch.setattr(kernels, "ENABLED", enabled)
        core = FormationCore(scenario, num_envs=5, leader=leader, reward_slot=0.9, reward_radial=0.3)
        core.reset(seed=4)
        rng = np.random.default_rng(0)
        out = []
        for k in range(120):
            a = rng.uniform(-1, 1, (5, core.num_followers, 3)) * core.config.a_max
            la = rng.uniform(-1, 1, (5, 3)) * core.config.a_max if leader == "agent" else None
            res = core.step(a, la, residual=rng.uniform(-1, 1, a.shape) if k % 2 else None)
            out.append(copy.deepcopy(res))
            done = res.terminated | res.truncated
            if done.any():
                core.reset(mask=done)
        return out

    got, want = run(True), run(False)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.reward, w.reward, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(g.terminated, w.terminated)


# ----------------------------------------------------------------------------- adapters
def test_vec_env_reward_difference():
    pytest.importorskip("stable_baselines3")
    from agents import CompositeVAPF
    from vapf_env.vec_env import VecFormationEnv

    def make(**kw):
        return VecFormationEnv(num_envs=3, scenario="forest", seed=2, expert=CompositeVAPF(), slot_error_obs=True,
                               **kw)

    v0, v1, vz = make(), make(reward_slot=2.0), make(reward_slot=0.0)
    o0, o1, oz = v0.reset(), v1.reset(), vz.reset()
    np.testing.assert_array_equal(o0, o1)
    rng = np.random.default_rng(5)
    seen = 0.0
    for _ in range(40):
        a = rng.uniform(-1, 1, (v0.num_envs, 3)).astype(np.float32)
        _, rw0, d0, _ = v0.step(a)
        _, rw1, d1, _ = v1.step(a)
        _, rwz, _, _ = vz.step(a)
        assert not d0.any()
        np.testing.assert_array_equal(rw0, rwz)
        norms = _norms(v1.core.state).reshape(-1)
        seen = max(seen, norms.max())
        want = (rw0.astype(np.float64) - 2.0 * norms).astype(np.float32)
        np.testing.assert_allclose(rw1, want, rtol=1e-6, atol=1e-5)
    assert seen > 0.05


def test_parallel_env_reward_difference():
    from agents import CompositeVAPF

    expert = CompositeVAPF()
    e0, e1 = vapf_env.parallel_env("paper"), vapf_env.parallel_env("paper", reward_slot=0.5)
    e0.reset(seed=0)
    e1.reset(seed=0)
    rng = np.random.default_rng(1)
    seen = 0.0
    for _ in range(60):
        act = {a: np.clip(v + rng.uniform(-0.3, 0.3, 3), -1, 1).astype(np.float32)
               for a, v in expert.actions(e0).items()}
        _, r0, t0, tr0, _ = e0.step(act)
        _, r1, _, _, _ = e1.step(act)
        assert not any(t0.values()) and not any(tr0.values())
        norms = _norms(e1.core.state)[0]
        seen = max(seen, norms.max())
        for i, name in enumerate(e0.possible_agents):
            assert r0[name] - r1[name] == pytest.approx(0.5 * norms[i], rel=1e-9, abs=1e-12)
    assert seen > 0.05
