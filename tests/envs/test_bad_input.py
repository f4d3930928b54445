"""Bad input gets a clear error that names what is wrong."""

import json

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.config import EnvConfig, Gains
from vapf_env.core import FormationCore
from vapf_env.scenarios import Scenario


@pytest.fixture
def env():
    e = vapf_env.parallel_env("paper")
    e.reset(seed=0)
    return e


def _zeros(env):
    return {a: np.zeros(3, np.float32) for a in env.agents}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_action_names_the_agent(env, bad):
    acts = _zeros(env)
    acts["follower_1"] = np.array([0.0, bad, 0.0])
    with pytest.raises(ValueError, match="follower_1.*NaN or inf"):
        env.step(acts)


@pytest.mark.parametrize("value", [np.zeros(2), np.zeros((1, 3)), np.zeros(4), 0.5])
def test_wrong_action_shape(env, value):
    acts = _zeros(env)
    acts["follower_0"] = value
    with pytest.raises(ValueError, match=r"follower_0.*shape \(3,\)"):
        env.step(acts)


def test_uncastable_action_dtype(env):
    acts = _zeros(env)
    acts["follower_2"] = ["a", "b", "c"]
    with pytest.raises(ValueError, match="follower_2.*float"):
        env.step(acts)


def test_castable_dtypes_are_accepted(env):
    acts = {a: np.zeros(3, dtype=np.int64) for a in env.agents}
    acts["follower_0"] = [0, 0.5, 1]
    env.step(acts)


def test_missing_and_unknown_agent_keys(env):
    acts = _zeros(env)
    del acts["follower_0"]
    with pytest.raises(KeyError, match="missing.*follower_0"):
        env.step(acts)
    acts = _zeros(env)
    acts["follower_7"] = np.zeros(3)
    with pytest.raises(KeyError, match="unknown agent.*follower_7"):
        env.step(acts)
    with pytest.raises(KeyError, match="unknown agent"):
        env.action_space("drone_0")
    with pytest.raises(ValueError, match="dict"):
        env.step([np.zeros(3)] * 3)


def test_step_before_reset():
    e = vapf_env.parallel_env("paper")
    with pytest.raises(RuntimeError, match="before reset"):
        e.step({a: np.zeros(3) for a in e.possible_agents})
    core = FormationCore("paper")
    with pytest.raises(RuntimeError, match="before reset"):
        core.step(np.zeros((1, 3, 3)))
    g = gym.make("vapf_env/Formation-v0").unwrapped
    with pytest.raises(RuntimeError, match="before reset"):
        g.step(np.zeros(9, np.float32))


def test_gym_env_bad_actions():
    g = gym.make("vapf_env/Formation-v0").unwrapped
    g.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        g.step(np.zeros(8))
    a = np.zeros(9)
    a[4] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        g.step(a)


@pytest.mark.parametrize("kwargs, match", [
    (dict(dt=0.0), "dt must be > 0"),
    (dict(dt=-0.01), "dt must be > 0"),
    (dict(r_a=0.0), "r_a must be > 0"),
    (dict(r_a=-1.0), "r_a must be > 0"),
    (dict(k_s=-1.0), "k_s must be >= 0"),
    (dict(k_o=-0.1), "k_o must be >= 0"),
    (dict(a_max=0.0), "a_max must be > 0"),
    (dict(v_max=float("nan")), "v_max must be finite"),
    (dict(envelope="cube"), "envelope must be one of"),
    (dict(leader="boss"), "leader must be one of"),
    (dict(substeps=0), "substeps must be > 0"),
    (dict(reward_collision=-1.0), "collision must be >= 0"),
])
def test_invalid_config_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        vapf_env.parallel_env("paper", **kwargs)


def test_unknown_option_and_scenario():
    with pytest.raises(KeyError, match="unknown env option 'k_zz'"):
        vapf_env.parallel_env("paper", k_zz=1.0)
    with pytest.raises(KeyError, match="unknown scenario 'papr'.*paper"):
        vapf_env.parallel_env("papr")
    with pytest.raises(ValueError, match="render_mode"):
        vapf_env.parallel_env("paper", render_mode="video")


def test_too_few_followers():
    with pytest.raises(ValueError, match="N >= 2"):
        Scenario(followers=((0, 0, 1),), target=vapf_env.scenarios.TargetSpec())


def test_num_envs_and_seed_validation():
    with pytest.raises(ValueError, match="num_envs"):
        FormationCore("paper", num_envs=0)
    core = FormationCore("paper", num_envs=2)
    with pytest.raises(ValueError, match="seed"):
        core.reset(seed=-1)
    with pytest.raises(ValueError, match="mask"):
        core.reset(mask=np.ones(3, bool))


def _write(tmp_path, data, name="s.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data) if name.endswith(".json") else data)
    return p


GOOD = {"followers": [[0, 0, 1], [1, 0, 1], [0, 1, 1]], "target": {"kind": "static", "start": [5, 0, 1]},
        "obstacles": [{"center": [2, 0, 1], "radius": 0.3, "height": 2.0}]}


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("target"), "target"),
    (lambda d: d.update(followers=[[0, 0]]), r"followers\[0\]"),
    (lambda d: d["obstacles"][0].update(radius=-1), r"obstacles\[0\].radius"),
    (lambda d: d["obstacles"][0].pop("height"), r"obstacles\[0\].*height"),
    (lambda d: d["obstacles"][0].update(colour="red"), r"obstacles\[0\].*colour"),
    (lambda d: d["target"].update(kind="spiral"), "target.kind"),
    (lambda d: d.update(dt="fast"), "dt"),
    (lambda d: d.update(horizon=0), "horizon"),
    (lambda d: d.update(floor="yes"), "floor"),
    (lambda d: d.update(wind=3), "wind"),
])
def test_malformed_scenario_file_names_file_and_field(tmp_path, mutate, field):
    data = json.loads(json.dumps(GOOD))
    mutate(data)
    p = _write(tmp_path, data)
    with pytest.raises(ValueError, match=field) as info:
        Scenario.from_file(p)
    assert str(p) in str(info.value)


def test_unparseable_yaml(tmp_path):
    p = _write(tmp_path, "followers: [[0, 0, 1]\n  target: {", "bad.yaml")
    with pytest.raises(ValueError, match="bad.yaml.*cannot parse"):
        Scenario.from_file(p)


def test_gains_reject_negative():
    with pytest.raises(ValueError, match="k_r"):
        Gains(k_r=-1)
    with pytest.raises(KeyError, match="unknown field"):
        EnvConfig.from_dict({"a_max": 6, "speed": 3})


def test_avoidance_rejects_a_lean_of_the_wrong_shape():
    from vapf_env import laws

    field = laws.obstacle_field(np.zeros((1, 1, 3)), np.ones((1, 1)), np.ones((1, 1)), np.ones((1, 1), bool),
                                r_drone=0.1, floor=False)
    p = np.ones((1, 2, 3))
    with pytest.raises(ValueError, match="lean"):
        laws.avoidance(p, p, p, field, np.zeros((1, 2, 1), np.int8), Gains(), floor=False, r_drone=0.1,
                       floor_length=0.5, lean=np.ones((1, 3, 3)))


# ----------------------------------------------------------------------------- huge and tiny finite actions
HUGE = [(1e308, 0.0, 0.0), (-1e308, 0.0, 0.0), (1e200, -1e200, 1e200), (1e308, -1e308, 5.0)]
UNIT = [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (1.0, -1.0, 1.0), (1.0, -1.0, 5e-308)]


def _adapters():
    """(name, make, step(env, action (3,) for every follower) -> the core)."""
    def pz(env, a):
        env.step({n: np.asarray(a) for n in env.agents})
        return env.core

    def gy(env, a):
        env.step(np.tile(a, 3))
        return env.unwrapped.core

    def vec(env, a):
        env.step(np.tile(a, (env.num_envs, 1)))
        return env.core

    def vector(env, a):
        env.step(np.tile(a, (env.num_envs, 3)))
        return env.core

    return [("parallel", lambda: vapf_env.parallel_env("paper"), pz, lambda e: e.reset(seed=0)),
            ("gymnasium", lambda: gym.make("vapf_env/Formation-v0", scenario="paper"), gy, lambda e: e.reset(seed=0)),
            ("sb3-vecenv", lambda: vapf_env.VecFormationEnv(num_envs=1, scenario="paper", seed=0), vec,
             lambda e: e.reset()),
            ("gym-vector", lambda: vapf_env.FormationVectorEnv(num_envs=2, scenario="paper"), vector,
             lambda e: e.reset(seed=0))]


@pytest.mark.parametrize("name, make, step, reset", _adapters(), ids=[a[0] for a in _adapters()])
def test_any_finite_action_is_accepted_and_acts_as_its_direction(name, make, step, reset):
    """Documented: any finite action is accepted, μ = a · a_max norm-clipped to a_max. ±1e308
    overflowed to a NaN state, 1e200 overflowed the norm to a zero thrust."""
    for huge, unit in zip(HUGE, UNIT):
        env, ref = make(), make()
        reset(env), reset(ref)
        for _ in range(3):
            core, rcore = step(env, np.array(huge)), step(ref, np.array(unit))
        s, r = core.state, rcore.state
        assert np.all(np.isfinite(s.pos)) and np.all(np.isfinite(s.vel)), (name, huge)
        np.testing.assert_allclose(s.vel, r.vel, rtol=1e-12, atol=1e-12, err_msg=f"{name} {huge}")
        assert np.abs(s.vel[0, 0]).max() > 0.1  # the thrust was not lost


@pytest.mark.parametrize("tiny", [5e-324, -5e-324, 2.2e-308, 1e-310])
def test_subnormal_actions_are_accepted(env, tiny):
    env.step({a: np.array([tiny, -tiny, tiny]) for a in env.agents})
    s = env.core.state
    assert np.all(np.isfinite(s.pos)) and np.all(np.isfinite(s.vel))


# ----------------------------------------------------------------------------- physical ranges
@pytest.mark.parametrize("kwargs, field", [
    (dict(horizon=1e300), "horizon"), (dict(dt=1e-320), "dt"), (dict(k_o=1e308), "k_o"),
    (dict(pos_scale=1e-300), "pos_scale"), (dict(a_max="6"), "a_max must be a number"),
    (dict(num_obstacle_obs=2.5), "num_obstacle_obs must be an integer"),
    (dict(max_obstacles=8.7), "max_obstacles must be an integer"), (dict(v_max=1e300), "v_max"),
    (dict(substeps=10**6), "substeps"), (dict(reward_collision=1e300), "collision"), (dict(floor="yes"), "floor"),
    (dict(attraction_max=float("nan")), "attraction_max"), (dict(r_drone=1e-300), "r_drone"),
])
def test_values_outside_their_physical_range_are_refused(kwargs, field):
    """They passed validation and then broke the simulator: an OverflowError or a numba
    TypingError at the first step, NaN observations and rewards, a silently truncated count."""
    with pytest.raises(ValueError, match=field):
        vapf_env.parallel_env("paper", **kwargs)


def test_an_integral_float_count_is_taken_and_ranges_are_recorded():
    from vapf_env.config import RANGES

    assert EnvConfig(max_obstacles=8.0).max_obstacles == 8 and type(EnvConfig(max_obstacles=8.0).max_obstacles) is int
    for cls, ranges in RANGES.items():
        fields = {f.name for f in __import__("dataclasses").fields(getattr(vapf_env.config, cls))}
        assert set(ranges) <= fields, cls


def test_set_attr_validates_as_the_constructor_does():
    from agents import CompositeVAPF

    v = vapf_env.VecFormationEnv(num_envs=2, scenario="paper", seed=0, expert=CompositeVAPF())
    v.reset()
    for name, value, word in (("residual_scale", float("nan"), "scale must be finite"),
                              ("scale", -1.0, "scale"), ("residual", 0.3, "ResidualConfig"),
                              ("terminate_on_success", "no", "bool"), ("config", EnvConfig(), "cannot be set"),
                              ("num_envs", 5, "cannot be set")):
        with pytest.raises((ValueError, TypeError), match=word):
            v.set_attr(name, value)
    v.set_attr("residual_scale", 0.5)
    assert v.residual.scale == 0.5
    obs, rew, _, _ = v.step(np.zeros((v.num_envs, 3), np.float32))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    plain = vapf_env.VecFormationEnv(num_envs=1, scenario="paper")
    with pytest.raises(ValueError, match="not in residual mode"):
        plain.set_attr("scale", 0.5)


def test_render_before_reset_returns_none_in_every_adapter():
    for make in (lambda: vapf_env.parallel_env("paper", render_mode="rgb_array"),
                 lambda: gym.make("vapf_env/Formation-v0", render_mode="rgb_array").unwrapped,
                 lambda: vapf_env.VecFormationEnv(num_envs=1, render_mode="rgb_array"),
                 lambda: vapf_env.FormationVectorEnv(num_envs=1, render_mode="rgb_array")):
        assert make().render() is None


def test_sizes_that_would_exhaust_memory_are_refused_up_front():
    from helpers import peak_memory
    from train.cli import parse_seeds
    from vapf_env.validation import MAX_NUM_ENVS

    vapf_env.VecFormationEnv(num_envs=1), vapf_env.FormationVectorEnv(num_envs=1), parse_seeds("0-1")  # imports
    with peak_memory() as mem:
        for make in (lambda: vapf_env.VecFormationEnv(num_envs=10**8),
                     lambda: vapf_env.FormationVectorEnv(num_envs=10**8),
                     lambda: vapf_env.VecFormationEnv(num_envs=2.5)):
            with pytest.raises(ValueError, match="num_envs"):
                make()
        with pytest.raises(ValueError, match="more than 100000 seeds"):
            parse_seeds("0-1000000000")
    assert mem.peak < 16 * 2**20, mem.peak  # refused before allocating: 10**8 lanes are tens of GiB
    with pytest.raises(ValueError, match="5-1"):
        parse_seeds("0-3,5-1")
    assert len(parse_seeds(f"0-{MAX_NUM_ENVS - 1}")) == MAX_NUM_ENVS


@pytest.mark.parametrize("argv", [["--soak", "--soak-steps", "nan"], ["--soak", "--soak-steps", "-5"],
                                  ["--soak", "--soak-envs", "100000000"], ["--min-time", "inf"]])
def test_bench_refuses_bad_numbers(argv, capsys):
    from train.bench import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and "vapf-bench: error: argument" in capsys.readouterr().err
