"""Residual wrappers (PettingZoo, Gymnasium) and the agents.residual SB3 helpers."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402

from agents import CompositeVAPF  # noqa: E402
from agents.residual import (CheckpointMismatch, ResidualPolicy, expert_warmup, policy_kwargs,  # noqa: E402
                             write_config)
from vapf_env.vec_env import VecFormationEnv  # noqa: E402

from helpers import edit_config  # noqa: E402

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
    renv = ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF(), scale=scale)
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
        assert r[k] == pytest.approx(r_base[k] - w * float(corr @ corr), abs=1e-12)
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
    write_config(tmp_path / "config.json", env_config=venv.config, scenario=scenario, scale=venv.residual_scale,
                 algo=algo, expert="composite", residual=True)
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
    env = vapf_env.parallel_env("paper", leader=policy.leader_mode)
    env.reset(seed=0)
    for _ in range(env.core.horizon_steps + 1):
        _, _, term, trunc, infos = env.step(policy.actions(env))
        if any(term.values()) or any(trunc.values()):
            break
    ep = infos["follower_0"]["episode"]
    assert np.isfinite(ep["formation_error_mean"])
    assert ep["collisions"] == 0


@pytest.mark.skipif(not SHIPPED.exists(), reason="models/residual_ppo.zip not trained yet")
def test_shipped_model_beats_the_expert_on_paper_and_forest_and_matches_its_config():
    """The README's target rows: on ``paper`` and on forest seeds 0-19 the shipped residual's mean
    E is at least 30 % below the composite's, with no collision, no local minimum, every episode a
    success and the path within +3 %; and it is the per-drone residual faded by the formation's
    clearance that its config.json says."""
    from agents.residual import ResidualShape
    from train.eval import rollout

    policy = ResidualPolicy.load(SHIPPED)
    assert policy.residual_shape == ResidualShape(gate=1.5, fade="formation")
    assert policy.scale == 0.8
    for scenario, seeds in (("paper", [0]), ("forest", list(range(20)))):
        comp, _ = rollout(scenario, CompositeVAPF(), seeds)
        res, _ = rollout(scenario, policy, seeds)
        assert all(r["collisions"] == 0 and r["local_minima"] == 0 and r["success"] for r in res), scenario
        mean = lambda rows, k: np.mean([r[k] for r in rows])  # noqa: E731
        assert mean(res, "formation_error_mean") < 0.7 * mean(comp, "formation_error_mean"), scenario
        assert mean(res, "path_length") < 1.03 * mean(comp, "path_length"), scenario


# ----------------------------------------------------------------------------- slot-error observation
def test_slot_error_obs_same_feature_in_all_adapters_and_zero_residual_is_expert():
    """The optional slot_error field: in every space, equal across the three adapters for the
    same state, its RMS over the followers is E, and a zero residual still is the expert bit for
    bit (each adapter against the plain env it wraps; the PettingZoo expert acts in float32, so
    the PettingZoo rollout is compared with a PettingZoo reference)."""
    from vapf_env.core import FormationCore
    from vapf_env.observation import slot_errors

    scenario, seed, steps = "paper", 3, 150
    v = VecFormationEnv(num_envs=1, scenario=scenario, seed=seed, expert=CompositeVAPF(), slot_error_obs=True)
    p = ResidualParallelEnv(vapf_env.parallel_env(scenario), CompositeVAPF(), slot_error_obs=True)
    g = ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario=scenario).unwrapped, CompositeVAPF(),
                          slot_error_obs=True)
    ref_p, ex_p = vapf_env.parallel_env(scenario), CompositeVAPF()
    ref_c, ex_c = FormationCore(scenario, num_envs=1), CompositeVAPF()
    assert v.layout.names[-2:] == ("expert_action", "slot_error")
    assert p.layout.names[-2:] == ("expert_action", "slot_error")
    sl = v.layout.slice("slot_error")
    n = v.num_followers
    ov = v.reset()
    op, _ = p.reset(seed=seed)
    og, _ = g.reset(seed=seed)
    ref_p.reset(seed=seed)
    ref_c.reset(seed=seed)
    assert g.observation_space.shape == (ref_p.observation_space("follower_0").shape[0] * n + 6 * n,)
    # the same (initial) state: the same whole lane observation in all three adapters
    for i, a in enumerate(p.follower_names):
        np.testing.assert_array_equal(op[a], ov[i])
    np.testing.assert_array_equal(og[-3 * n:], ov[:, sl].reshape(-1))
    assert np.any(ov[:, sl] != 0)
    for k in range(steps):
        se_v, se_p, se_g = (slot_errors(e.core.state)[0] for e in (v, p, g.unwrapped))
        assert v.observation_space.contains(ov[0]) and g.observation_space.contains(og)
        np.testing.assert_array_equal(ov[:, sl], se_v.astype(np.float32))
        np.testing.assert_array_equal(og[-3 * n:], se_g.reshape(-1).astype(np.float32))
        for i, a in enumerate(p.follower_names):
            assert p.observation_space(a).contains(op[a])
            np.testing.assert_array_equal(op[a][sl], se_p[i].astype(np.float32))
        assert float(np.sqrt((se_v * se_v).sum() / n)) == pytest.approx(float(ref_c.error[0]), abs=1e-12)
        ov, _, dv, _ = v.step(np.zeros((n, 3), np.float32))
        op, *_ = p.step({a: np.zeros(3, np.float32) for a in p.follower_names})
        og, *_ = g.step(np.zeros(3 * n, np.float32))
        ref_p.step(ex_p.actions(ref_p))
        e = ex_c(ref_c.state)
        ref_c.step(e * ref_c.config.a_max, residual=np.zeros_like(e))
        if dv.any():
            break
        np.testing.assert_array_equal(p.core.state.pos, ref_p.core.state.pos)
        np.testing.assert_array_equal(v.core.state.pos, ref_c.state.pos)
        np.testing.assert_array_equal(g.unwrapped.core.state.pos, ref_c.state.pos)
    assert k == steps - 1


def test_slot_error_obs_is_zero_at_the_ideal_formation_and_off_by_default():
    from vapf_env.metrics import thomson_template
    from vapf_env.observation import slot_errors

    core = vapf_env.FormationCore("paper", num_envs=1)
    core.reset(seed=0)
    st = core.state
    st.pos[:] = st.leader_pos[:, None, :] + thomson_template(core.num_followers, st.config.gains.r_a)
    np.testing.assert_allclose(slot_errors(st), 0.0, atol=1e-12)
    assert "slot_error" not in _venv().layout.names
    assert "slot_error" not in ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF()).layout.names
    with pytest.raises(ValueError, match="slot_error_obs"):
        ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF(), slot_error_obs="yes")
    with pytest.raises(ValueError, match="expert"):
        VecFormationEnv(num_envs=1, scenario="paper", slot_error_obs=True)


def _save_slot(tmp_path: Path, slot: bool, config_slot: bool | None = None):
    venv = _venv(slot_error_obs=slot)
    pk = policy_kwargs("ppo")
    model = PPO(pk["policy"], venv, policy_kwargs=pk["policy_kwargs"], device="cpu", n_steps=16, batch_size=16)
    path = tmp_path / "residual_ppo.zip"
    model.save(str(path))
    write_config(tmp_path / "config.json", env_config=venv.config, scenario="paper", scale=venv.residual_scale,
                 algo="ppo", expert="composite", residual=True,
                 slot_error_obs=slot if config_slot is None else config_slot,
                 extra={"obs_dim": int(venv.observation_space.shape[0]), "num_followers": venv.num_followers})
    return path


def test_slot_error_checkpoint_round_trip_and_mismatch(tmp_path):
    path = _save_slot(tmp_path, True)
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["slot_error_obs"] is True
    policy = ResidualPolicy.load(path)
    assert policy.slot_error_obs
    core = vapf_env.FormationCore("forest", num_envs=2)
    core.reset(seed=0)
    np.testing.assert_array_equal(policy(core.state), CompositeVAPF()(core.state))  # untrained: the expert
    env = vapf_env.parallel_env("paper")
    env.reset(seed=0)
    acts, ref = policy.actions(env), CompositeVAPF().actions(env)
    for a in env.possible_agents:
        np.testing.assert_array_equal(acts[a], ref[a])
    # the observation the policy builds is the VecEnv's
    v = _venv(slot_error_obs=True)
    obs = v.reset()
    e = CompositeVAPF()(v.core.state)
    np.testing.assert_array_equal(policy._obs(v.core.state, e).reshape(obs.shape), obs)
    # a config that says the opposite of the checkpoint is refused at load
    for slot, config_slot in ((True, False), (False, True)):
        d = tmp_path / f"bad_{slot}"
        d.mkdir()
        bad = _save_slot(d, slot, config_slot)
        edit_config(d, drop=("obs_dim",))  # only the N/K/flag check is left
        with pytest.raises(CheckpointMismatch, match="slot_error_obs"):
            ResidualPolicy.load(bad)
    # obs_dim disagreeing with the checkpoint is refused too
    d = tmp_path / "bad_dim"
    d.mkdir()
    bad = _save_slot(d, False)
    edit_config(d, obs_dim=json.loads((d / "config.json").read_text())["obs_dim"] + 3)
    with pytest.raises(CheckpointMismatch, match="obs_dim"):
        ResidualPolicy.load(bad)
    # at act time: a policy that would build the slot-error observation for a plain checkpoint
    d = tmp_path / "plain"
    d.mkdir()
    plain = ResidualPolicy.load(_save(d, _venv()))
    plain.slot_error_obs = True
    with pytest.raises(CheckpointMismatch, match="slot_error_obs=True"):
        plain(core.state)
