"""Residual wrappers (PettingZoo, Gymnasium) and the agents.residual SB3 helpers."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.config import ResidualConfig
from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402

from agents import CompositeVAPF  # noqa: E402
from agents.residual import (CheckpointMismatch, ResidualPolicy, expert_warmup, policy_kwargs,  # noqa: E402
                             write_config)
from vapf_env.vec_env import VecFormationEnv  # noqa: E402

from helpers import LEGACY_MODEL, edit_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "residual_ppo.zip"


# ----------------------------------------------------------------------------- wrappers
def test_parallel_wrapper_spaces_and_obs():
    env = vapf_env.parallel_env("paper")
    renv = ResidualParallelEnv(env, CompositeVAPF(), scale=0.3)
    obs, _ = renv.reset(seed=0)
    for a in renv.possible_agents:
        sp = renv.observation_space(a)
        assert sp.shape == (env.observation_space(a).shape[0] + 3,)
        assert sp.contains(obs[a])
        assert renv.action_space(a).shape == (3,)
    np.testing.assert_array_equal(obs["follower_0"][renv.layout.slice("expert_action")],
                                  CompositeVAPF().actions(env)["follower_0"])


@pytest.mark.parametrize("scenario", ["paper", "forest"])
def test_parallel_zero_residual_is_expert_bit_for_bit(scenario):
    ref = vapf_env.parallel_env(scenario)
    ex_ref = CompositeVAPF()
    ref.reset(seed=2)
    renv = ResidualParallelEnv(vapf_env.parallel_env(scenario), CompositeVAPF(), scale=0.3)
    renv.reset(seed=2)
    zero = {a: np.zeros(3, np.float32) for a in renv.possible_agents}
    for k in range(400):
        _, r_ref, t_ref, tr_ref, _ = ref.step(ex_ref.actions(ref))
        _, r, t, tr, info = renv.step(zero)
        np.testing.assert_array_equal(renv.core.state.pos, ref.core.state.pos)
        np.testing.assert_array_equal(renv.core.state.vel, ref.core.state.vel)
        assert r == r_ref and t == t_ref and tr == tr_ref  # zero residual: no penalty either
        if any(t.values()) or any(tr.values()):
            break


def test_parallel_residual_applies_clip_and_penalty():
    scale = 0.3
    renv = ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF(), ResidualConfig(scale=scale, gate=0.0))
    base = vapf_env.parallel_env("paper")
    renv.reset(seed=0)
    base.reset(seed=0)
    a = {"follower_0": np.array([1.0, -1.0, 0.5], np.float32), "follower_1": np.array([3.0, 0, 0], np.float32),
         "follower_2": np.zeros(3, np.float32)}
    e = {k: v.astype(np.float64) for k, v in CompositeVAPF().actions(base).items()}
    applied = {k: np.clip(e[k] + scale * np.clip(a[k].astype(np.float64), -1, 1), -1, 1) for k in a}
    _, r_base, *_ = base.step(applied)
    _, r, _, _, info = renv.step(a)
    np.testing.assert_array_equal(renv.core.state.pos, base.core.state.pos)
    w = base.config.reward.residual
    for k in a:
        np.testing.assert_allclose(info[k]["applied_action"], applied[k].astype(np.float32))
        corr = applied[k] - e[k]
        assert r[k] == r_base[k] - w * float((corr * corr).sum())  # vapf_env.residual.residual_penalty
    assert r["follower_0"] < r_base["follower_0"]
    with pytest.raises(ValueError, match="NaN"):
        renv.step({**a, "follower_2": np.array([np.nan, 0, 0])})
    with pytest.raises(ValueError, match="shape"):
        renv.step({**a, "follower_2": np.zeros(4)})


def test_gym_residual_zero_is_expert_bit_for_bit_and_check_env():
    from stable_baselines3.common.env_checker import check_env

    ref = gym.make("vapf_env/Formation-v0", scenario="paper").unwrapped
    ex_ref = CompositeVAPF()
    ref.reset(seed=1)
    renv = ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="paper").unwrapped, CompositeVAPF())
    obs, _ = renv.reset(seed=1)
    assert renv.observation_space.contains(obs)
    n = len(ref.names)
    for k in range(400):
        e = ex_ref(ref.core.state)[0].reshape(-1)
        np.testing.assert_array_equal(obs[-3 * n:], e.astype(np.float32))
        _, r_ref, t_ref, tr_ref, _ = ref.step(e)
        obs, r, t, tr, _ = renv.step(np.zeros(3 * n, np.float32))
        np.testing.assert_array_equal(renv.unwrapped.core.state.pos, ref.core.state.pos)
        assert r == r_ref and t == t_ref and tr == tr_ref
        if t or tr:
            break
    check_env(gym.make("vapf_env/Formation-v0", scenario="paper").unwrapped)
    check_env(ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="paper").unwrapped, CompositeVAPF()))


def test_wrappers_reject_bad_input():
    with pytest.raises(ValueError):
        ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF(), scale=0.0)
    with pytest.raises(ValueError, match="leader"):
        ResidualParallelEnv(vapf_env.parallel_env("paper", leader="rigid"), CompositeVAPF())
    renv = ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF())
    with pytest.raises(RuntimeError):
        renv.step({a: np.zeros(3) for a in renv.possible_agents})
    genv = ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="paper").unwrapped, CompositeVAPF())
    genv.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        genv.step(np.full(9, np.inf, np.float32))


# ----------------------------------------------------------------------------- SB3 helpers
def _venv(**kw):
    return VecFormationEnv(num_envs=2, scenario="paper", seed=0, expert=CompositeVAPF(), **kw)


def test_ppo_policy_starts_as_expert():
    pk = policy_kwargs("ppo", log_std_init=-2.0)
    model = PPO(pk["policy"], _venv(), policy_kwargs=pk["policy_kwargs"], n_steps=32, batch_size=32, device="cpu")
    obs = model.get_env().reset()
    act, _ = model.predict(obs, deterministic=True)
    assert np.all(act == 0.0)
    std = model.policy.log_std.detach().numpy()
    np.testing.assert_allclose(std, -2.0)


def test_sac_policy_starts_as_expert_and_warmup_fills_buffer_with_zero_residuals():
    pk = policy_kwargs("sac", log_std_init=-3.0)
    venv = _venv()
    model = SAC(pk["policy"], venv, policy_kwargs=pk["policy_kwargs"], buffer_size=1000, learning_starts=0,
                device="cpu")
    act, _ = model.predict(venv.reset(), deterministic=True)
    assert np.all(act == 0.0)
    stored = expert_warmup(model, 20)
    assert stored == 20 * venv.num_envs
    buf = model.replay_buffer
    assert buf.pos == 20
    assert np.all(buf.actions[:20] == 0.0)
    assert np.any(buf.rewards[:20] != 0.0)
    assert not np.array_equal(buf.observations[0], buf.observations[19])


def _save(tmp_path: Path, venv, algo="ppo", scenario="paper"):
    pk = policy_kwargs(algo)
    cls = PPO if algo == "ppo" else SAC
    kw = dict(n_steps=16, batch_size=16) if algo == "ppo" else dict(buffer_size=100)
    model = cls(pk["policy"], venv, policy_kwargs=pk["policy_kwargs"], device="cpu", **kw)
    path = tmp_path / f"residual_{algo}.zip"
    model.save(str(path))
    write_config(tmp_path / "config.json", env_config=venv.config, scenario=scenario, algo=algo, expert="composite",
                 residual=venv.residual)
    return path


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_untrained_checkpoint_acts_as_expert(tmp_path, algo):
    path = _save(tmp_path, _venv(), algo)
    policy = ResidualPolicy.load(path)
    assert policy.leader_mode == "composite"
    # batched
    core = vapf_env.FormationCore("forest", num_envs=3)
    core.reset(seed=0)
    np.testing.assert_array_equal(policy(core.state), CompositeVAPF()(core.state))
    # PettingZoo
    env = vapf_env.parallel_env("paper")
    env.reset(seed=0)
    acts = policy.actions(env)
    ref = CompositeVAPF().actions(env)
    for a in env.possible_agents:
        assert acts[a].dtype == np.float32
        np.testing.assert_array_equal(acts[a], ref[a])


def test_mismatched_checkpoint_raises(tmp_path):
    path = _save(tmp_path, _venv(num_obstacle_obs=2))
    policy = ResidualPolicy.load(path)
    env = vapf_env.parallel_env("paper")
    env.reset(seed=0)
    with pytest.raises(CheckpointMismatch, match="num_obstacle_obs"):
        policy.actions(env)
    core = vapf_env.FormationCore("paper", num_envs=1)
    core.reset(seed=0)
    with pytest.raises(CheckpointMismatch, match="observation shape"):
        policy(core.state)
    # same spaces, different dynamics
    other = tmp_path / "other"
    other.mkdir()
    path2 = _save(other, _venv(a_max=4.0))
    p2 = ResidualPolicy.load(path2)
    with pytest.raises(CheckpointMismatch, match="a_max"):
        p2(core.state)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        ResidualPolicy.load(tmp_path / "nope.zip")
    path = _save(tmp_path, _venv())
    (tmp_path / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        ResidualPolicy.load(path)
    (tmp_path / "config.json").write_text(json.dumps({"algo": "dqn", "env_config": {}}))
    with pytest.raises(ValueError, match="algo"):
        ResidualPolicy.load(path)


@pytest.mark.skipif(not SHIPPED.exists(), reason="models/residual_ppo.zip not trained yet")
def test_shipped_model_loads_and_completes_an_episode():
    policy = ResidualPolicy.load(SHIPPED)
    env = vapf_env.parallel_env("paper", **policy.env_overrides)
    env.reset(seed=0)
    for _ in range(env.core.horizon_steps + 1):
        _, _, term, trunc, infos = env.step(policy.actions(env))
        if any(term.values()) or any(trunc.values()):
            break
    ep = infos["follower_0"]["metrics"]
    assert np.isfinite(ep["formation_error_mean"])
    assert ep["collisions"] == 0


@pytest.mark.skipif(not SHIPPED.exists(), reason="models/residual_ppo.zip not trained yet")
def test_shipped_model_beats_the_expert_on_paper_and_forest_and_matches_its_config():
    """The shipped residual's target rows (docs/residual-learning.md): on ``paper`` and on forest seeds 0-19 the shipped residual's mean
    E is at least 30 % below the composite's it was trained on (0.6.1's, in the default env), with no collision, no local minimum, every episode a
    success and the path within +3 %; and it is the per-drone residual faded by the formation's
    clearance that its config.json says."""
    from train.eval import rollout

    policy = ResidualPolicy.load(SHIPPED)
    assert policy.residual == ResidualConfig(scale=0.8, gate=1.5, fade="formation") == ResidualConfig()
    trained_on = {k: v for k, v in policy.env_overrides.items() if k != "leader"}  # (0.6.1's default env)
    assert trained_on == {}
    for scenario, seeds in (("paper", [0]), ("forest", list(range(20)))):
        comp, _ = rollout(scenario, CompositeVAPF(), seeds, **trained_on)
        res, _ = rollout(scenario, policy, seeds)
        assert all(r["collisions"] == 0 and r["local_minima"] == 0 and r["success"] for r in res), scenario
        mean = lambda rows, k: np.mean([r[k] for r in rows])  # noqa: E731
        assert mean(res, "formation_error_mean") < 0.7 * mean(comp, "formation_error_mean"), scenario
        assert mean(res, "path_length") < 1.03 * mean(comp, "path_length"), scenario




@pytest.mark.skipif(not SHIPPED.exists(), reason="models/residual_ppo.zip not trained yet")
@pytest.mark.parametrize("scope", ["args", "top"])
def test_removed_options_load_at_their_neutral_values_only(tmp_path, scope):
    """The model shipped until 0.4 (tests/agents/data/shipped_v0.2: its zip, without a config hash,
    and its config.json) still names the options removed after v0.1-lab, at their neutral values: it loads. The same
    config with any of them set otherwise is refused, naming the option."""
    import shutil

    from agents.residual import REMOVED_OPTIONS

    legacy = LEGACY_MODEL
    shipped = json.loads((legacy.parent / "config.json").read_text())
    assert {k: shipped["args"][k] for k in ("slot_error_obs", "leader_accel_obs", "residual_common", "use_sde",
                                            "sde_sample_freq")} == {k: v for k, v in REMOVED_OPTIONS.items()
                                                                    if k != "residual_lookahead"}
    for key, value in (("slot_error_obs", True), ("leader_accel_obs", True), ("residual_common", True),
                       ("residual_lookahead", 0.4), ("use_sde", True), ("sde_sample_freq", 4)):
        run = tmp_path / key
        run.mkdir()
        shutil.copy(legacy, run / legacy.name)
        cfg = json.loads(json.dumps(shipped))
        (cfg["args"] if scope == "args" else cfg)[key] = REMOVED_OPTIONS[key]
        (run / "config.json").write_text(json.dumps(cfg))
        ResidualPolicy.load(run / legacy.name)  # the neutral value is tolerated
        (cfg["args"] if scope == "args" else cfg)[key] = value
        (run / "config.json").write_text(json.dumps(cfg))
        with pytest.raises(CheckpointMismatch, match=rf"{key}={value!r} was removed.*v0\.1-lab"):
            ResidualPolicy.load(run / legacy.name)
