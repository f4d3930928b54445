"""PettingZoo and Gymnasium conformance of the adapters."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

import vapf_env
from vapf_env.metrics import METRIC_NAMES


@pytest.mark.parametrize("scenario", ["paper", "forest", "hexagon9"])
def test_parallel_api(scenario):
    env = vapf_env.parallel_env(scenario)
    parallel_api_test(env, num_cycles=1000)


def test_parallel_api_with_leader_agent():
    env = vapf_env.parallel_env("paper", leader="agent")
    assert env.possible_agents == ["follower_0", "follower_1", "follower_2", "leader"]
    parallel_api_test(env, num_cycles=200)


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_parallel_seed(scenario):
    parallel_seed_test(lambda: vapf_env.parallel_env(scenario))


def test_possible_agents_and_spaces():
    env = vapf_env.parallel_env("paper")
    assert env.possible_agents == ["follower_0", "follower_1", "follower_2"]
    sp = env.action_space("follower_0")
    assert sp.shape == (3,) and sp.dtype == np.float32 and sp.low.min() == -1 and sp.high.max() == 1
    assert env.observation_space("follower_1").shape == (env.layout.dim,)
    obs, _ = env.reset(seed=0)
    assert env.state().shape == env.state_space.shape


@pytest.mark.parametrize("scenario", ["paper", "random", "hexagon9", "moving"])
def test_observations_lie_in_their_spaces(scenario):
    env = vapf_env.parallel_env(scenario)
    rng = np.random.default_rng(0)
    for ep in range(2):
        obs, _ = env.reset(seed=ep)
        steps = 0
        while env.agents and steps < 300:
            for a, o in obs.items():
                assert o.dtype == np.float32
                assert env.observation_space(a).contains(o), (a, o)
            obs, *_ = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
            steps += 1


def test_observation_layout_names_its_slices():
    env = vapf_env.parallel_env("paper")
    obs, _ = env.reset(seed=0)
    parts = env.layout.split(obs["follower_0"])
    s = env.core.state
    c = env.config
    np.testing.assert_allclose(parts["leader_rel_position"], (s.pos[0, 0] - s.leader_pos[0]) / c.pos_scale, rtol=1e-6)
    np.testing.assert_allclose(parts["target_rel_leader"], (s.target_pos[0] - s.leader_pos[0]) / c.pos_scale,
                               rtol=1e-6)
    blocks = parts["obstacles"].reshape(c.num_obstacle_obs, 7)
    # paper has 3 obstacles: 3 masked-in rows sorted by clearance, one zero row
    assert blocks[:, 6].tolist() == [1, 1, 1, 0]
    assert np.all(np.diff(blocks[:3, 5]) >= 0)
    assert np.all(blocks[3] == 0)
    with pytest.raises(KeyError, match="no field"):
        env.layout.slice("nope")


def test_episode_info_holds_all_metrics_and_agents_cleared():
    env = vapf_env.parallel_env("gap", horizon=2.0)
    env.reset(seed=0)
    while env.agents:
        _, _, terms, truncs, infos = env.step({a: np.zeros(3, np.float32) for a in env.agents})
    for a, info in infos.items():
        assert set(METRIC_NAMES) <= set(info["metrics"])
        assert "episode" not in info  # SB3's Monitor and Gymnasium's recorders own that key
        assert "bank" in info and "thrust" in info
    assert all(truncs.values()) or all(terms.values())


def test_collision_terminates_all_agents():
    env = vapf_env.parallel_env("collinear")
    env.reset(seed=0)
    # drive every follower straight down into the floor
    down = np.array([0.0, 0.0, -1.0], np.float32)
    for _ in range(400):
        _, _, terms, truncs, infos = env.step({a: down for a in env.agents})
        if not env.agents:
            break
    assert all(terms.values()) and not any(truncs.values())
    assert infos["follower_0"]["metrics"]["collisions"] >= 1
    assert infos["follower_0"]["metrics"]["success"] is False


def test_undefined_metrics_are_none_in_infos_and_nan_in_the_metrics():
    """A collided episode has no reconfiguration or success time: NaN in core.episode_metrics
    (docs/metrics.md), None in the infos of the PettingZoo env and of the SB3 VecEnv (NaN != NaN would make two
    identical episodes' infos unequal), every defined metric the same in both."""
    env = vapf_env.parallel_env("collinear")
    env.reset(seed=0)
    down = np.array([0.0, 0.0, -1.0], np.float32)
    while env.agents:
        _, _, _, _, infos = env.step({a: down for a in env.agents})
    ep, raw = infos["follower_0"]["metrics"], env.core.episode_metrics(0)
    assert ep["time_to_goal"] is None and np.isnan(raw["time_to_goal"])
    for key, v in raw.items():
        assert ep[key] == v if v == v else ep[key] is None, key
    v = vapf_env.VecFormationEnv(num_envs=2, scenario="collinear", seed=0)
    v.reset()
    for _ in range(400):
        _, _, done, vinfos = v.step(np.tile([0.0, 0.0, -1.0], (v.num_envs, 1)).astype(np.float32))
        if done.any():
            break
    ended = [i["metrics"] for i in vinfos if "metrics" in i]
    assert ended and all(e["time_to_goal"] is None for e in ended)


def test_gymnasium_env_checker():
    env = gym.make("vapf_env/Formation-v0", scenario="paper")
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (9,)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and "formation_error" in info


def test_render_rgb_array():
    pytest.importorskip("matplotlib")
    env = vapf_env.parallel_env("paper", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step({a: np.zeros(3, np.float32) for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something was drawn
    env.close()
    assert vapf_env.parallel_env("paper").render() is None


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_gym_env_is_the_parallel_env_seen_as_one_agent(scenario):
    """Formation-v0 runs on the core directly; step for step it is the PettingZoo env with the
    followers' observations concatenated, their mean reward and follower 0's info, bit for bit."""
    g = gym.make("vapf_env/Formation-v0", scenario=scenario, horizon=4.0).unwrapped
    p = vapf_env.parallel_env(scenario, horizon=4.0)
    assert not hasattr(g, "penv")
    obs_g, _ = g.reset(seed=3)
    obs_p, _ = p.reset(seed=3)
    names = p.possible_agents
    rng = np.random.default_rng(0)
    while True:
        np.testing.assert_array_equal(obs_g, np.concatenate([obs_p[a] for a in names]))
        act = np.clip(rng.normal(0, 0.6, 9) + np.tile([0, 0, -0.3], 3), -1, 1).astype(np.float32)
        obs_g, r_g, t_g, tr_g, info = g.step(act)
        obs_p, r_p, t_p, tr_p, infos = p.step({a: act[3 * i:3 * i + 3] for i, a in enumerate(names)})
        assert r_g == float(np.mean([r_p[a] for a in names]))
        assert (t_g, tr_g) == (t_p[names[0]], tr_p[names[0]])
        want = dict(infos[names[0]])
        want.pop("bank")
        assert info == dict(want, followers=infos)
        if t_g or tr_g:
            break
    assert "metrics" in info and "episode" not in info
    with pytest.raises(RuntimeError, match="episode ended"):
        g.step(act)
