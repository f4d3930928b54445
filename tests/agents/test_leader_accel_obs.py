"""The optional residual observation field ``leader_accel`` (``leader_accel_obs=True``): the virtual
leader's acceleration of the current state from the core's leader law, norm-clipped to a_max and
divided by a_max, world frame, in the three residual adapters, ``ResidualPolicy`` and vapf-train."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.core import FormationCore, leader_acceleration
from vapf_env.observation import leader_accels, observe_followers
from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402

from agents import CompositeVAPF  # noqa: E402
from agents.residual import CheckpointMismatch, ResidualPolicy, policy_kwargs, write_config  # noqa: E402
from vapf_env.vec_env import VecFormationEnv  # noqa: E402

from helpers import edit_config  # noqa: E402


def _reference(state) -> np.ndarray:
    """leader_acceleration(state) norm-clipped to a_max, / a_max, in plain numpy."""
    mu, _ = leader_acceleration(state)
    a_max = state.config.a_max
    n = np.linalg.norm(mu, axis=-1, keepdims=True)
    return mu * np.minimum(1.0, a_max / np.maximum(n, 1e-300)) / a_max


def _venv(scenario="paper", num_envs=2, seed=0, **kw):
    return VecFormationEnv(num_envs=num_envs, scenario=scenario, seed=seed, expert=CompositeVAPF(), **kw)


# ----------------------------------------------------------------------------- the field
def test_field_is_the_core_leader_law_on_a_rollout():
    """On a forest rollout (zero residual) the field equals leader_acceleration(state) clipped and
    normalised, is the same in the N lanes of an environment, and is the acceleration the leader
    then actually gets: (v_l' − v_l) / dt wherever the speed is not clipped."""
    v = _venv("forest", num_envs=3, seed=5, leader_accel_obs=True)
    b, n = v.num_envs_core, v.num_followers
    assert v.layout.names[-2:] == ("expert_action", "leader_accel")
    sl = v.layout.slice("leader_accel")
    dt, v_max = v.config.dt, v.config.v_max
    obs = v.reset()
    checked = 0
    for _ in range(120):
        st = v.core.state
        la = obs[:, sl].reshape(b, n, 3)
        ref = _reference(st)
        np.testing.assert_allclose(la, np.broadcast_to(ref[:, None], (b, n, 3)), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(la, np.broadcast_to(leader_accels(st).astype(np.float32)[:, None], la.shape))
        assert np.all(np.linalg.norm(la, axis=-1) <= 1 + 1e-6)
        assert v.observation_space.contains(obs[0])
        vl0 = st.leader_vel.copy()
        obs, _, done, _ = v.step(np.zeros((v.num_envs, 3), np.float32))
        if done.any():
            break
        vl1 = v.core.state.leader_vel
        free = np.linalg.norm(vl1, axis=-1) < v_max * (1 - 1e-9)
        got = (vl1 - vl0) / dt / v.config.a_max
        np.testing.assert_allclose(got[free], ref[free], atol=1e-9)
        checked += int(free.sum())
    assert checked > 100
    # the start transient the field is meant for: the leader accelerates hard at t = 0
    v.reset()
    assert np.all(np.linalg.norm(leader_accels(v.core.state), axis=-1) > 0.3)


def test_field_clips_to_a_max_and_leaves_the_state_alone():
    core = FormationCore("paper", num_envs=2)
    core.reset(seed=0)
    st = core.state
    to_target = st.target_pos - st.leader_pos
    to_target /= np.linalg.norm(to_target, axis=-1, keepdims=True)
    st.leader_vel[:] = -st.config.v_max * to_target  # damping + attraction > a_max, towards the target
    mu, _ = leader_acceleration(st)
    assert np.all(np.linalg.norm(mu, axis=-1) > st.config.a_max)
    latch, pos, vel = st.leader_latch.copy(), st.leader_pos.copy(), st.leader_vel.copy()
    la = leader_accels(st)
    np.testing.assert_allclose(np.linalg.norm(la, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(la, _reference(st), atol=1e-12)
    np.testing.assert_allclose(la * np.linalg.norm(mu, axis=-1, keepdims=True) / st.config.a_max, mu / st.config.a_max,
                               atol=1e-12)  # the same direction
    np.testing.assert_array_equal(st.leader_latch, latch)
    np.testing.assert_array_equal(st.leader_pos, pos)
    np.testing.assert_array_equal(st.leader_vel, vel)


def test_off_by_default_and_bad_input():
    plain = _venv()
    assert "leader_accel" not in plain.layout.names and not plain.leader_accel_obs
    obs = plain.reset()
    want = np.concatenate([observe_followers(plain.core.state),
                           CompositeVAPF()(plain.core.state).astype(np.float32)], axis=2)
    np.testing.assert_array_equal(obs, want.reshape(obs.shape))  # flag off: the observation as before
    assert "leader_accel" not in ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF()).layout.names
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="leader_accel_obs"):
            _venv(leader_accel_obs=bad)
        with pytest.raises(ValueError, match="leader_accel_obs"):
            ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF(), leader_accel_obs=bad)
        with pytest.raises(ValueError, match="leader_accel_obs"):
            ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="paper").unwrapped, CompositeVAPF(),
                              leader_accel_obs=bad)
    with pytest.raises(ValueError, match="expert"):
        VecFormationEnv(num_envs=1, scenario="paper", leader_accel_obs=True)
    with pytest.raises(ValueError, match="leader_accel_obs"):
        core = FormationCore("paper", num_envs=1, leader="agent")
        core.reset(seed=0)
        leader_accels(core.state)


# ----------------------------------------------------------------------------- the three adapters
@pytest.mark.parametrize("slot", [False, True])
def test_adapters_agree_and_zero_residual_is_expert(slot):
    """At reset the VecEnv and the PettingZoo wrapper give the same lane observation and the
    Gymnasium wrapper the same leader_accel (its last 3 values); with both flags on
    the order is expert_action, slot_error, leader_accel. A zero residual still reproduces the
    expert bit for bit (each adapter against the plain env it wraps)."""
    scenario, seed, steps = "forest", 2, 40
    kw = dict(slot_error_obs=slot, leader_accel_obs=True)
    v = VecFormationEnv(num_envs=1, scenario=scenario, seed=seed, expert=CompositeVAPF(), **kw)
    p = ResidualParallelEnv(vapf_env.parallel_env(scenario), CompositeVAPF(), **kw)
    g = ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario=scenario).unwrapped, CompositeVAPF(), **kw)
    ref_p, ex_p = vapf_env.parallel_env(scenario), CompositeVAPF()
    ref_c, ex_c = FormationCore(scenario, num_envs=1), CompositeVAPF()
    names = ("expert_action", "slot_error", "leader_accel") if slot else ("expert_action", "leader_accel")
    assert v.layout.names[-len(names):] == names and p.layout.names == v.layout.names
    sl = v.layout.slice("leader_accel")
    n = v.num_followers
    ov = v.reset()
    op, _ = p.reset(seed=seed)
    og, _ = g.reset(seed=seed)
    ref_p.reset(seed=seed)
    ref_c.reset(seed=seed)
    base_dim = ref_p.observation_space("follower_0").shape[0]
    assert v.observation_space.shape == (base_dim + 3 * len(names),)
    assert g.observation_space.shape == (base_dim * n + 3 * n * (2 if slot else 1) + 3,)
    # the same (initial) state: the same whole lane observation in the VecEnv and PettingZoo, and
    # the same leader_accel in all three
    for i, a in enumerate(p.follower_names):
        np.testing.assert_array_equal(op[a], ov[i])
    np.testing.assert_array_equal(og[-3:], ov[0, sl])
    assert np.any(ov[:, sl] != 0)
    for k in range(steps):
        # VecEnv and Gymnasium step the same float64 expert: the same state, the same field; the
        # PettingZoo expert acts in float32, so its field is checked against its own state
        for i, a in enumerate(p.follower_names):
            assert p.observation_space(a).contains(op[a])
            np.testing.assert_array_equal(op[a][sl], leader_accels(p.core.state)[0].astype(np.float32))
        np.testing.assert_array_equal(og[-3:], ov[0, sl])
        assert v.observation_space.contains(ov[0]) and g.observation_space.contains(og)
        np.testing.assert_array_equal(ov[:, sl], np.repeat(leader_accels(v.core.state).astype(np.float32), n, 0))
        ov, _, dv, _ = v.step(np.zeros((n, 3), np.float32))
        op, *_ = p.step({a: np.zeros(3, np.float32) for a in p.follower_names})
        og, *_ = g.step(np.zeros(3 * n, np.float32))
        ref_p.step(ex_p.actions(ref_p))
        e = ex_c(ref_c.state)
        ref_c.step(e * ref_c.config.a_max, residual=np.zeros_like(e))
        assert not dv.any()
        np.testing.assert_array_equal(p.core.state.pos, ref_p.core.state.pos)
        np.testing.assert_array_equal(p.core.state.leader_pos, ref_p.core.state.leader_pos)
        np.testing.assert_array_equal(v.core.state.pos, ref_c.state.pos)
        np.testing.assert_array_equal(g.unwrapped.core.state.pos, ref_c.state.pos)


# ----------------------------------------------------------------------------- ResidualPolicy / checkpoints
def _save(tmp_path: Path, lacc: bool, config_lacc: bool | None = None, slot: bool = False):
    venv = _venv(leader_accel_obs=lacc, slot_error_obs=slot)
    pk = policy_kwargs("ppo")
    model = PPO(pk["policy"], venv, policy_kwargs=pk["policy_kwargs"], device="cpu", n_steps=16, batch_size=16)
    path = tmp_path / "residual_ppo.zip"
    model.save(str(path))
    write_config(tmp_path / "config.json", env_config=venv.config, scenario="paper", scale=venv.residual_scale,
                 algo="ppo", expert="composite", residual=True, slot_error_obs=slot,
                 leader_accel_obs=lacc if config_lacc is None else config_lacc,
                 extra={"obs_dim": int(venv.observation_space.shape[0]), "num_followers": venv.num_followers})
    return path


@pytest.mark.parametrize("slot", [False, True])
def test_checkpoint_round_trip(tmp_path, slot):
    path = _save(tmp_path, True, slot=slot)
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["leader_accel_obs"] is True and cfg.get("slot_error_obs", False) is slot
    policy = ResidualPolicy.load(path)
    assert policy.leader_accel_obs and policy.slot_error_obs is slot
    core = FormationCore("forest", num_envs=2)
    core.reset(seed=0)
    np.testing.assert_array_equal(policy(core.state), CompositeVAPF()(core.state))  # untrained: the expert
    env = vapf_env.parallel_env("paper")
    env.reset(seed=0)
    acts, ref = policy.actions(env), CompositeVAPF().actions(env)
    for a in env.possible_agents:
        np.testing.assert_array_equal(acts[a], ref[a])
    # the observation the policy builds is the VecEnv's, on a state after some steps too
    v = _venv(leader_accel_obs=True, slot_error_obs=slot)
    obs = v.reset()
    for _ in range(25):
        e = CompositeVAPF()(v.core.state)
        np.testing.assert_array_equal(policy._obs(v.core.state, e).reshape(obs.shape), obs)
        obs, *_ = v.step(np.zeros((v.num_envs, 3), np.float32))


def test_checkpoint_mismatch(tmp_path):
    # a config whose flag says the opposite of the checkpoint is refused at load (with obs_dim
    # too: it comes from the checkpoint's env, the N/K/flag check catches it)
    for lacc, config_lacc in ((True, False), (False, True)):
        for keep_dim in (True, False):
            d = tmp_path / f"bad_{lacc}_{keep_dim}"
            d.mkdir()
            bad = _save(d, lacc, config_lacc)
            if not keep_dim:
                edit_config(d, drop=("obs_dim",))
            with pytest.raises(CheckpointMismatch, match="leader_accel_obs"):
                ResidualPolicy.load(bad)
    # a non-bool field is refused
    d = tmp_path / "nonbool"
    d.mkdir()
    bad = _save(d, True)
    edit_config(d, leader_accel_obs="yes")
    with pytest.raises(ValueError, match="leader_accel_obs"):
        ResidualPolicy.load(bad)
    # at act time: a policy that would build the field for a plain checkpoint
    d = tmp_path / "plain"
    d.mkdir()
    plain = ResidualPolicy.load(_save(d, False))
    assert not plain.leader_accel_obs
    plain.leader_accel_obs = True
    core = FormationCore("paper", num_envs=1)
    core.reset(seed=0)
    with pytest.raises(CheckpointMismatch, match="leader_accel_obs=True"):
        plain(core.state)
    # a from-scratch checkpoint cannot carry the flag
    with pytest.raises(CheckpointMismatch, match="leader_accel_obs"):
        ResidualPolicy(plain.model, {"residual": False, "leader_accel_obs": True})


def test_residual_observation_checks_shapes():
    """observation.residual_observation (the lane observation of VecFormationEnv and
    ResidualPolicy) appends the fields in layout order and names a wrong shape."""
    from vapf_env.observation import residual_observation, slot_errors

    core = FormationCore("paper", num_envs=2)
    core.reset(seed=0)
    s = core.state
    obs = observe_followers(s)
    ex = CompositeVAPF()(s)
    full = residual_observation(obs, s, ex, slot_error_obs=True, leader_accel_obs=True)
    d = obs.shape[2]
    assert full.dtype == np.float32 and full.shape == obs.shape[:2] + (d + 9,)
    np.testing.assert_array_equal(full[..., d:d + 3], ex.astype(np.float32))
    np.testing.assert_array_equal(full[..., d + 3:d + 6], slot_errors(s).astype(np.float32))
    np.testing.assert_array_equal(full[..., d + 6:], np.broadcast_to(leader_accels(s).astype(np.float32)[:, None],
                                                                     (2, 3, 3)))
    with pytest.raises(ValueError, match="expert_action"):
        residual_observation(obs, s, ex[:, :2])
    with pytest.raises(ValueError, match="obs must be"):
        residual_observation(obs[0], s, ex)

