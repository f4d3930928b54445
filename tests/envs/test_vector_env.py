"""The Gymnasium VectorEnv (FormationVectorEnv): make_vec, same-step autoreset, and env i step for
step equal to Gymnasium's own SyncVectorEnv over the single env (the cartpole vector test's idea)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import vapf_env
from vapf_env.vector_env import FormationVectorEnv

ID = "vapf_env/Formation-v0"


def test_make_vec_gives_the_batched_env_with_its_spaces_and_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make_vec(ID, num_envs=8, vectorization_mode="vector_entry_point", scenario="forest")
    assert isinstance(env, FormationVectorEnv) and vapf_env.FormationVectorEnv is FormationVectorEnv
    assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    single = gym.make(ID, scenario="forest")
    assert env.num_envs == 8
    assert env.single_observation_space == single.observation_space
    assert env.single_action_space == single.action_space == gym.spaces.Box(-1, 1, (9,), np.float32)
    assert env.observation_space.shape == (8,) + single.observation_space.shape
    assert env.action_space.shape == (8, 9)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs) and info == {}
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert rew.shape == term.shape == trunc.shape == (8,) and rew.dtype == np.float64 and term.dtype == bool
    assert info["formation_error"].shape == (8,) and info["_formation_error"].all()
    env.close()


def _compare(a, b, keys=("formation_error", "collided")):
    """infos of FormationVectorEnv (a) against SyncVectorEnv's (b): the same values and masks for
    every key a has (b also has the single env's other keys)."""
    for key in a:
        if key == "final_obs":
            for x, y, m in zip(a[key], b[key], a["_final_obs"]):
                assert (x is None and y is None) if not m else np.array_equal(x, y)
        elif isinstance(a[key], dict):
            _compare(a[key], b[key])
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("scenario", ["random", "paper"])
def test_equals_sync_vector_env_with_same_step_autoreset(scenario):
    """Batch of B vs B single envs in Gymnasium's SyncVectorEnv: observations, rewards, ends and the
    infos' final_obs / final_info (with the episode metrics) bit for bit, across autoresets."""
    b, seed = 4, 21
    ours = gym.make_vec(ID, num_envs=b, vectorization_mode="vector_entry_point", scenario=scenario, horizon=3.0)
    ref = gym.make_vec(ID, num_envs=b, vectorization_mode="sync", scenario=scenario, horizon=3.0,
                       vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
    o1, _ = ours.reset(seed=seed)
    o2, _ = ref.reset(seed=seed)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    ends = 0
    for k in range(400):
        act = np.clip(rng.normal(0, 0.5, (b, 9)) + np.tile([0, 0, -0.4], 3), -1, 1)
        out1, out2 = ours.step(act), ref.step(act)
        for x, y in zip(out1[:4], out2[:4]):
            np.testing.assert_array_equal(x, y)
        _compare(out1[4], out2[4])
        ends += int((out1[2] | out1[3]).sum())
    assert ends >= 2 * b  # collisions and timeouts were reset
    assert ours.unwrapped.core.state.episode_id.min() >= 1


def test_record_episode_statistics_reads_same_step_autoreset():
    env = gym.wrappers.vector.RecordEpisodeStatistics(FormationVectorEnv(num_envs=3, scenario="paper", horizon=0.5))
    env.reset(seed=1)
    total = np.zeros(3)
    for k in range(25):
        _, rew, term, trunc, info = env.step(np.zeros((3, 9)))
        total += rew
        if (term | trunc).any():
            break
    assert k == 24 and trunc.all()
    np.testing.assert_allclose(info["episode"]["r"], total, rtol=1e-6)
    np.testing.assert_array_equal(info["episode"]["l"], 25)
    assert info["final_info"]["_metrics"].all()
    assert info["final_info"]["metrics"]["success"].dtype == bool


def test_seeds_partial_reset_and_bad_input():
    env = FormationVectorEnv(num_envs=3, scenario="random")
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros((3, 9)))
    o_int, _ = env.reset(seed=5)
    o_list, _ = env.reset(seed=[5, 6, 7])
    np.testing.assert_array_equal(o_int, o_list)  # env i gets seed + i
    single, _ = gym.make(ID, scenario="random").reset(seed=6)
    np.testing.assert_array_equal(o_int[1], single)
    env.step(np.full((3, 9), 0.3))
    moved, _ = env.reset(seed=5)
    env.step(np.full((3, 9), 0.3))
    obs, _ = env.reset(options={"reset_mask": np.array([False, True, False])})
    assert env.core.state.step.tolist() == [1, 0, 1]
    assert not np.array_equal(obs[1], moved[1])  # lane 1 continued its stream: a new random start
    for bad in (np.zeros((3, 8)), np.full((3, 9), np.nan), np.zeros(27)):
        with pytest.raises(ValueError):
            env.step(bad)
    for options in ({"reset_mask": np.zeros(3, bool)}, {"reset_mask": np.ones(2, bool)},
                    {"reset_mask": np.ones(3, int)}):
        with pytest.raises(ValueError, match="reset_mask"):
            env.reset(options=options)
    with pytest.raises(ValueError, match="partial reset"):
        env.reset(seed=0, options={"reset_mask": np.ones(3, bool)})
    with pytest.raises(ValueError, match="leader"):
        FormationVectorEnv(num_envs=2, leader="agent")
    with pytest.raises(ValueError, match="render_mode"):
        FormationVectorEnv(num_envs=2, render_mode="human")


def test_render_env_zero():
    pytest.importorskip("matplotlib")
    env = FormationVectorEnv(num_envs=2, scenario="paper", render_mode="rgb_array")
    assert env.render() is None
    env.reset(seed=0)
    env.step(np.zeros((2, 9)))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    env.close()
    assert FormationVectorEnv(num_envs=1).render() is None
