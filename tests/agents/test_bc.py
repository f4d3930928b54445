"""DAgger behaviour cloning of the edge-on teacher, the ObsSelect extractor and the residual fade."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch as th  # noqa: E402
from stable_baselines3 import PPO, SAC  # noqa: E402

from agents import CompositeVAPF  # noqa: E402
from helpers import moved_core  # noqa: E402
from vapf_env.config import ResidualConfig  # noqa: E402
from agents.residual import EdgeOnTeacher, ObsSelect, ResidualPolicy, behaviour_clone, policy_kwargs  # noqa: E402
from train.eval import expand_policies, make_policy  # noqa: E402
from train.train import main, parse_args  # noqa: E402
from vapf_env import laws  # noqa: E402
from vapf_env.observation import OBSTACLE_FEATURES, follower_layout  # noqa: E402
from vapf_env.vec_env import VecFormationEnv  # noqa: E402

TINY = ["--env", "horizon=2.0", "--eval-scenarios", "paper", "--eval-seeds", "0", "--no-progress"]
POLICY_OBS = "own_velocity,leader_rel_position,leader_rel_velocity,others,obstacles.0.clearance,obstacles.0.mask"


_moved_core = moved_core


# ----------------------------------------------------------------------------- teacher
def test_vapf_eval_knows_the_teacher():
    assert expand_policies(["composite,teacher:edge-on"]) == ["composite", "teacher:edge-on"]
    assert isinstance(make_policy("teacher:edge-on"), EdgeOnTeacher)
    with pytest.raises(ValueError, match="teacher:NAME"):
        expand_policies(["teacher:nope"])
    with pytest.raises(ValueError, match="teacher:NAME"):
        expand_policies(["teacher:centroid"])  # removed after v0.1-lab


# ----------------------------------------------------------------------------- observation parts
def test_layout_indices_resolve_fields_and_obstacle_features():
    layout = follower_layout(3, 4)
    assert layout.indices(["leader_rel_position"]) == list(range(3, 6))
    ob = layout.slice("obstacles").start
    assert layout.indices(["obstacles.0.clearance", "obstacles.1.mask"]) == [
        ob + OBSTACLE_FEATURES.index("clearance"), ob + 7 + OBSTACLE_FEATURES.index("mask")]
    for bad, msg in ((["nope"], "no field"), (["obstacles.4.dx"], "obstacle index"),
                     (["obstacles.0.colour"], "feature"), (["a.b"], "field name"),
                     (["others", "others"], "twice")):
        with pytest.raises(KeyError, match=msg):
            layout.indices(bad)


def test_obs_select_sees_only_its_entries():
    from gymnasium import spaces

    space = spaces.Box(-np.inf, np.inf, (6,), np.float32)
    ext = ObsSelect(space, [4, 1])
    x = th.arange(12, dtype=th.float32).reshape(2, 6)
    assert ext.features_dim == 2
    assert th.equal(ext(x), th.tensor([[4.0, 1.0], [10.0, 7.0]]))
    for bad in ([], [6], [-1], [1.5], [True]):
        with pytest.raises(ValueError, match="ObsSelect"):
            ObsSelect(space, bad)


# ----------------------------------------------------------------------------- behaviour cloning
def _venv(**kw):
    return VecFormationEnv(num_envs=4, scenario="forest", seed=3, expert=CompositeVAPF(), scale=0.5, **kw)


def _bc_model(venv):
    pk = policy_kwargs("ppo", obs_indices=venv.layout.indices(POLICY_OBS.split(",")))
    th.manual_seed(0)
    return PPO(pk["policy"], venv, n_steps=16, batch_size=64, seed=0, device="cpu", policy_kwargs=pk["policy_kwargs"])


@pytest.mark.slow
def test_behaviour_clone_fits_the_teacher():
    venv = _venv()
    idx = venv.layout.indices(POLICY_OBS.split(","))
    pk = policy_kwargs("ppo", obs_indices=idx)
    th.manual_seed(0)
    model = PPO(pk["policy"], venv, n_steps=16, batch_size=64, seed=0, device="cpu",
                policy_kwargs=pk["policy_kwargs"])
    teacher = EdgeOnTeacher(residual=ResidualConfig(scale=0.5))

    def label_error():
        """RMS of (policy mean − teacher) on fresh states of another seed."""
        other = _venv()
        other.seed(99)
        obs = other.reset()
        errs = []
        for _ in range(60):
            lab = teacher.raw_residual(other.core.state).reshape(-1, 3)
            act = model.policy.predict(obs, deterministic=True)[0]
            errs.append(act - lab)
            obs = other.step(act)[0]
        return float(np.sqrt(np.mean(np.square(errs))))

    before = label_error()
    # 400 steps a round: the last one's returns (γ = 0.99) leave 200 steps for the critic. Three
    # DAgger rounds: on the cluster-sense expert two left loss/teacher_rms² at 0.24 (measured;
    # 0.14 after three), the side a cluster is passed on being outside these observations.
    hist = behaviour_clone(model, venv, teacher, 4 * 3 * 1200, rounds=3, epochs=15, batch_size=512, seed=0)
    assert [h["round"] for h in hist] == [0, 1, 2] and hist[-1]["samples"] == 4 * 3 * 1200
    assert hist[-1]["loss"] < 0.2 * hist[-1]["teacher_rms"] ** 2 and np.isfinite(hist[-1]["value_loss"])
    after = label_error()
    assert after < 0.5 * before, (before, after)


def test_behaviour_clone_checks_its_inputs():
    venv = _venv()
    model = _bc_model(venv)
    teacher = EdgeOnTeacher(residual=ResidualConfig(scale=0.5))
    with pytest.raises(ValueError, match="residual config"):
        behaviour_clone(model, venv, EdgeOnTeacher(residual=ResidualConfig(scale=0.3)), 100)
    with pytest.raises(ValueError, match="rounds"):
        behaviour_clone(model, venv, teacher, 100, rounds=0)
    with pytest.raises(ValueError, match="lane_steps"):
        behaviour_clone(model, venv, teacher, 5, rounds=2)
    plain = VecFormationEnv(num_envs=2, scenario="forest", seed=0)
    with pytest.raises(ValueError, match="residual mode"):
        behaviour_clone(PPO("MlpPolicy", plain, n_steps=8, batch_size=16, device="cpu"), plain, teacher, 100)
    with pytest.raises(TypeError, match="PPO"):
        behaviour_clone(SAC("MlpPolicy", venv, device="cpu"), venv, teacher, 100)


def test_train_with_bc_teacher_and_policy_obs(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["--timesteps", "512", "--num-envs", "2", "--n-steps", "64", "--batch-size", "128",
                 "--n-epochs", "1", "--eval-freq", "256", "--run-dir", str(run), "--seed", "1", "--scale", "0.5",
                 "--bc-teacher", "edge-on", "--bc-steps", "600", "--bc-rounds", "2", "--bc-epochs", "2",
                 "--policy-obs", POLICY_OBS, *TINY]) == 0
    assert "BC" in capsys.readouterr().out
    hist = json.loads((run / "eval.json").read_text())
    assert [h["phase"] for h in hist[:3]] == ["expert", "bc", "rl"]
    assert hist[0]["timesteps"] == hist[1]["timesteps"] == 0
    assert (run / "eval.csv").read_text().startswith("timesteps,phase,scenario")
    cfg = json.loads((run / "config.json").read_text())
    assert len(cfg["bc"]["rounds"]) == 2 and "EdgeOnTeacher" in cfg["bc"]["teacher"]
    assert len(cfg["policy_obs_indices"]) == 3 + 3 + 3 + 12 + 2
    policy = ResidualPolicy.load(run / "residual_ppo.zip")
    assert isinstance(policy.model.policy.features_extractor, ObsSelect)
    # the networks see only the selected parts: changing any other entry leaves the action as it is
    obs = np.random.default_rng(0).standard_normal((5, policy.model.observation_space.shape[0])).astype(np.float32)
    keep = set(cfg["policy_obs_indices"])
    other = obs.copy()
    other[:, [i for i in range(obs.shape[1]) if i not in keep]] += 3.0
    np.testing.assert_array_equal(policy.model.predict(obs, deterministic=True)[0],
                                  policy.model.predict(other, deterministic=True)[0])


def test_train_bc_argument_errors():
    for bad in (["--bc-teacher", "edge-on", "--algo", "sac"], ["--bc-teacher", "edge-on", "--no-residual"],
                ["--bc-teacher", "edge-on", "--bc-steps", "0"], ["--bc-teacher", "nope"],
                ["--bc-teacher", "centroid"], ["--bc-teacher", "edge-on", "--teacher-kc", "-1"],
                ["--bc-teacher", "edge-on", "--scale", "0"]):
        with pytest.raises(SystemExit):
            parse_args(bad)
    with pytest.raises(SystemExit, match="policy-obs"):
        main(["--timesteps", "64", "--num-envs", "1", "--policy-obs", "nope", "--eval-freq", "0", *TINY])


# ----------------------------------------------------------------------------- residual shape
def test_residual_shape_same_in_all_adapters_and_zero_is_expert():
    """With a gate, the same lane residuals move the same state the same way in the VecEnv, the
    PettingZoo wrapper and the Gymnasium wrapper, and a zero residual is still the expert."""
    import gymnasium as gym

    import vapf_env
    from vapf_env.residual import apply_residual, fade_weights
    from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv

    cfg = ResidualConfig(scale=0.5, gate=1.0, fade="formation")
    venv = VecFormationEnv(num_envs=1, scenario="forest", seed=5, expert=CompositeVAPF(), residual=cfg)
    penv = ResidualParallelEnv(vapf_env.parallel_env("forest"), CompositeVAPF(), cfg)
    genv = ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="forest"), CompositeVAPF(), cfg)
    venv.reset()
    penv.reset(seed=5)
    genv.reset(seed=5)
    names = penv.follower_names
    rng = np.random.default_rng(1)
    faded = False
    for k in range(300):
        a = rng.uniform(-1, 1, (3, 3)).astype(np.float32)
        faded |= bool((fade_weights(cfg, venv.core.state) < 1).any())
        # the PettingZoo expert acts in float32, so that adapter is checked on its own state
        p_want = apply_residual(cfg, penv._expert[None], a[None], penv.core.state)[0]
        venv.step(a)
        _, _, _, _, p_info = penv.step({n: a[i] for i, n in enumerate(names)})
        genv.step(a.reshape(-1))
        np.testing.assert_array_equal(genv.unwrapped.core.state.pos, venv.core.state.pos)
        np.testing.assert_array_equal(np.stack([p_info[n]["applied_action"] for n in names]),
                                      p_want.astype(np.float32))
    assert faded  # the episode passed cylinders, so the gate acted
    # a zero residual is the expert, bit for bit, with or without the gate
    ref = VecFormationEnv(num_envs=2, scenario="forest", seed=7, expert=CompositeVAPF(), residual=cfg.replace(gate=0.0))
    shaped = VecFormationEnv(num_envs=2, scenario="forest", seed=7, expert=CompositeVAPF(), residual=cfg)
    ref.reset()
    shaped.reset()
    zero = np.zeros((6, 3), np.float32)
    for _ in range(200):
        o1 = ref.step(zero)[0]
        o2 = shaped.step(zero)[0]
        np.testing.assert_array_equal(o1, o2)
    with pytest.raises(ValueError, match="residual mode"):
        VecFormationEnv(num_envs=1, scenario="forest", residual=cfg)


def test_compare_per_seed(tmp_path, capsys):
    from train.compare import compare, main as compare_main

    recs = [{"scenario": "forest", "policy": p, "seed": s, "formation_error_mean": e}
            for p, vals in (("a", [0.4, 0.3, 1.0]), ("b", [0.2, 0.3, 1.2])) for s, e in enumerate(vals)]
    recs.append({"scenario": "forest", "policy": "b", "seed": 9, "formation_error_mean": 0.1})  # only b ran it
    t = compare(recs, "a", "b")["forest"]
    assert t["seeds"] == 3 and t["mean_a"] == pytest.approx(1.7 / 3) and t["mean_b"] == pytest.approx(1.7 / 3)
    assert t["median_ratio"] == pytest.approx(1.0) and t["share_lower"] == pytest.approx(1 / 3)
    assert (t["high_a"], t["high_b"]) == (1, 1)
    with pytest.raises(ValueError, match="not in the records"):
        compare(recs, "a", "c")
    with pytest.raises(ValueError, match="no field"):
        compare([{"policy": "a"}], "a", "b")
    path = tmp_path / "r.json"
    path.write_text(json.dumps(recs))
    assert compare_main([str(path), "a", "b"]) == 0
    assert "median per-seed ratio 1.00" in capsys.readouterr().out


def test_behaviour_clone_is_deterministic_and_its_critic_phase_leaves_the_actor():
    """Same seeds, same clone bit for bit; the value fit (last) moves only the critic."""
    def run(value_epochs):
        venv = _venv()
        pk = policy_kwargs("ppo", obs_indices=venv.layout.indices(POLICY_OBS.split(",")))
        model = PPO(pk["policy"], venv, n_steps=16, batch_size=64, seed=0, device="cpu", gamma=0.9,
                    policy_kwargs=pk["policy_kwargs"])
        hist = behaviour_clone(model, venv, EdgeOnTeacher(residual=ResidualConfig(scale=0.5)), 12 * 100, rounds=1, epochs=3,
                               batch_size=256, seed=0, value_epochs=value_epochs)
        obs = np.random.default_rng(3).standard_normal((7, venv.observation_space.shape[0])).astype(np.float32)
        x = th.as_tensor(obs)
        with th.no_grad():
            return (hist, model.policy.get_distribution(x).distribution.mean.numpy(),
                    model.policy.predict_values(x).numpy())

    h1, mean1, v1 = run(5)
    h2, mean2, v2 = run(5)
    h0, mean0, v0 = run(0)
    assert h1 == h2
    np.testing.assert_array_equal(mean1, mean2)
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(mean1, mean0)  # the critic phase did not touch the actor
    assert "value_loss" in h1[-1] and "value_loss" not in h0[-1] and not np.array_equal(v1, v0)


def test_shaped_wrappers_pass_the_api_checkers():
    import gymnasium as gym
    from pettingzoo.test import parallel_api_test
    from stable_baselines3.common.env_checker import check_env

    import vapf_env
    from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv

    cfg = ResidualConfig(scale=0.5, gate=1.0, fade="own")
    parallel_api_test(ResidualParallelEnv(vapf_env.parallel_env("forest"), CompositeVAPF(), cfg), num_cycles=200)
    check_env(ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="forest").unwrapped, CompositeVAPF(), cfg))
