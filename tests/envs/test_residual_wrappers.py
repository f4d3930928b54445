"""vapf_env.residual and ResidualConfig: one residual recipe, one penalty, no SB3 needed."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.config import ResidualConfig
from vapf_env.residual import apply_residual, residual_action, residual_penalty, resolve_residual
from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv


def test_residual_config_defaults_validation_and_round_trip():
    cfg = ResidualConfig()
    assert (cfg.scale, cfg.gate, cfg.fade) == (0.8, 1.5, "formation")  # the shipped model's recipe
    assert ResidualConfig.from_dict(cfg.to_dict()) == cfg
    assert ResidualConfig(scale=1, gate=0).to_dict() == {"scale": 1.0, "gate": 0.0, "fade": "formation"}
    for bad, field in ((dict(scale=0.0), "scale"), (dict(scale=-1), "scale"), (dict(scale=float("inf")), "scale"),
                       (dict(gate=-0.1), "gate"), (dict(gate=float("nan")), "gate"), (dict(fade="leader"), "fade"),
                       (dict(scale=True), "scale"), (dict(gate="1"), "gate")):
        with pytest.raises(ValueError, match=f"ResidualConfig.{field}"):
            ResidualConfig(**bad)
    with pytest.raises(KeyError, match="lookahead"):
        ResidualConfig.from_dict({"scale": 0.8, "lookahead": 0.4})
    with pytest.raises(Exception):
        cfg.scale = 0.3  # frozen
    assert resolve_residual(None, 0.3) == ResidualConfig(scale=0.3)
    assert resolve_residual(ResidualConfig(gate=0.0), None) == ResidualConfig(gate=0.0)
    with pytest.raises(TypeError, match="ResidualConfig"):
        resolve_residual({"scale": 0.3})


def test_residual_action_and_penalty():
    e = np.array([[0.9, -0.5, 0.0]])
    out = residual_action(e, np.array([[1.0, -5.0, 0.5]]), 0.3)
    np.testing.assert_array_equal(out, np.clip(np.array([[1.2, -0.8, 0.15]]), -1, 1))
    corr = out - e
    np.testing.assert_array_equal(residual_penalty(0.7, out, e), 0.7 * (corr * corr).sum(axis=1))
    assert residual_penalty(0.7, e, e).tolist() == [0.0]


def test_spec_call_with_scale_shorthand():
    env = vapf_env.parallel_env("paper")
    renv = ResidualParallelEnv(env, vapf_env_expert(), scale=0.3)
    assert renv.residual == ResidualConfig(scale=0.3)  # the shipped gate and fade, scale 0.3
    with pytest.raises(ValueError, match="scale"):
        ResidualParallelEnv(vapf_env.parallel_env("paper"), vapf_env_expert(), scale=0.0)


def vapf_env_expert():
    from agents import CompositeVAPF

    return CompositeVAPF()


def test_the_residual_penalty_is_the_same_in_the_three_adapters():
    """With reward_residual = w and a constant residual, every adapter's reward is the plain env's
    reward for the applied action minus w·|applied − expert|² (v0.1-lab computed it in two places,
    and an option on one side changed only one adapter)."""
    from vapf_env.vec_env import VecFormationEnv

    pytest.importorskip("stable_baselines3")
    w, cfg, seed = 0.7, ResidualConfig(scale=0.5), 3
    a = np.tile(np.array([0.6, -0.4, 0.8], np.float32), (3, 1)).astype(np.float64)  # as the VecEnv sees it
    venv = VecFormationEnv(num_envs=1, scenario="forest", seed=seed, expert=vapf_env_expert(), residual=cfg,
                           reward_residual=w)
    penv = ResidualParallelEnv(vapf_env.parallel_env("forest", reward_residual=w), vapf_env_expert(), cfg)
    genv = ResidualActionEnv(gym.make("vapf_env/Formation-v0", scenario="forest", reward_residual=w).unwrapped,
                             vapf_env_expert(), cfg)
    plain_v = vapf_env.FormationCore("forest", num_envs=1, reward_residual=w)
    plain_p = vapf_env.parallel_env("forest", reward_residual=w)
    plain_g = gym.make("vapf_env/Formation-v0", scenario="forest", reward_residual=w).unwrapped
    venv.reset()
    penv.reset(seed=seed)
    genv.reset(seed=seed)
    plain_v.reset(seed=seed)
    plain_p.reset(seed=seed)
    plain_g.reset(seed=seed)
    names = penv.follower_names
    gaps = []
    for _ in range(60):
        e_v, e_p, e_g = venv._expert_now, penv._expert[None], genv._expert
        app_v = apply_residual(cfg, e_v, a[None], venv.core.state)
        app_p = apply_residual(cfg, e_p, a[None], penv.core.state)
        app_g = apply_residual(cfg, e_g, a[None], genv.unwrapped.core.state)
        _, r_v, _, _ = venv.step(a.astype(np.float32))
        _, r_p, *_ = penv.step({n: a[i] for i, n in enumerate(names)})
        _, r_g, *_ = genv.step(a.reshape(-1))
        ref_v = plain_v.step(app_v * plain_v.config.a_max).reward[0]
        _, ref_p, *_ = plain_p.step(dict(zip(names, app_p[0])))
        ref_g = plain_g.step(app_g.reshape(-1))[1]
        pen_v, pen_p, pen_g = (residual_penalty(w, x, e)[0] for x, e in ((app_v, e_v), (app_p, e_p), (app_g, e_g)))
        np.testing.assert_array_equal(r_v, (ref_v - pen_v).astype(np.float32))
        assert [r_p[n] for n in names] == (np.array([ref_p[n] for n in names]) - pen_p).tolist()
        assert r_g == float(ref_g - pen_g.mean())
        gaps.append(float(np.mean([r_p[n] for n in names]) - r_g))
    assert pen_v.min() > 0.01  # the penalty acted
    assert max(map(abs, gaps)) < 1e-4  # PettingZoo's float32 expert: the same reward but for rounding


SB3_BLOCKED = textwrap.dedent("""
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("stable_baselines3", "torch"):
                raise ImportError(f"{name} is blocked in this test")
            return None

    sys.meta_path.insert(0, Block())
""")


def test_wrappers_teacher_and_vector_env_import_without_sb3():
    """The PettingZoo / Gymnasium residual wrappers, the Gymnasium VectorEnv and the teacher work
    in an install without stable-baselines3 and torch; only vapf_env.vec_env needs them."""
    code = SB3_BLOCKED + textwrap.dedent("""
        import gymnasium as gym
        import numpy as np
        import vapf_env
        from vapf_env.wrappers import ResidualActionEnv, ResidualParallelEnv
        from agents import CompositeVAPF
        from agents.teacher import EdgeOnTeacher

        renv = ResidualParallelEnv(vapf_env.parallel_env("paper"), CompositeVAPF(), scale=0.3)
        renv.reset(seed=0)
        renv.step({a: np.zeros(3) for a in renv.possible_agents})
        genv = ResidualActionEnv(gym.make("vapf_env/Formation-v0").unwrapped, CompositeVAPF())
        genv.reset(seed=0)
        genv.step(np.zeros(9))
        venv = gym.make_vec("vapf_env/Formation-v0", num_envs=2, vectorization_mode="vector_entry_point")
        venv.reset(seed=0)
        venv.step(np.zeros((2, 9)))
        core = vapf_env.FormationCore("paper")
        core.reset(seed=0)
        EdgeOnTeacher()(core.state)
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ("stable_baselines3", "torch"))
        assert not bad, bad
        try:
            import vapf_env.vec_env  # noqa: F401
        except ImportError:
            print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"
