"""The native SB3 VecEnv: DummyVecEnv contract, batch-vs-single equivalence, residual mode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.core import FormationCore
from vapf_env.metrics import METRIC_NAMES
from vapf_env.observation import follower_layout, observe_followers
from vapf_env.config import ResidualConfig
from vapf_env.vec_env import VecFormationEnv, residual_action

pytest.importorskip("stable_baselines3")


def _expert():
    from agents import CompositeVAPF

    return CompositeVAPF()


def test_spaces_and_lanes():
    v = VecFormationEnv(num_envs=3, scenario="paper", seed=0)
    n = v.num_followers
    assert v.num_envs == 3 * n
    d = follower_layout(n, v.config.num_obstacle_obs).dim
    assert v.observation_space.shape == (d,)
    assert v.action_space.shape == (3,) and v.action_space.dtype == np.float32
    obs = v.reset()
    assert obs.shape == (3 * n, d) and obs.dtype == np.float32
    # lane l is follower l % N of env l // N
    ref = observe_followers(v.core.state).reshape(3 * n, d)
    np.testing.assert_array_equal(obs, ref)


def test_residual_layout_extends_obs():
    v = VecFormationEnv(num_envs=2, scenario="paper", expert=_expert())
    base = follower_layout(v.num_followers, v.config.num_obstacle_obs)
    assert v.layout.names[-1] == "expert_action"
    assert v.observation_space.shape == (base.dim + 3,)
    obs = v.reset()
    e = obs[:, v.layout.slice("expert_action")]
    assert np.all(np.linalg.norm(e, axis=1) <= 1 + 1e-6)
    assert v.observation_space.contains(obs[0])


def test_timeout_autoreset_terminal_observation_and_episode_info():
    # horizon of 10 steps: every env truncates in the same step and autoresets in that step
    v = VecFormationEnv(num_envs=2, scenario="paper", seed=3, horizon=0.2)
    first = v.reset()
    act = np.zeros((v.num_envs, 3), np.float32)
    ret = np.zeros(v.num_envs)
    for k in range(9):
        obs, rew, done, infos = v.step(act)
        ret += rew
        assert not done.any()
        assert all(info["TimeLimit.truncated"] is False for info in infos)
        assert all("terminal_observation" not in info for info in infos)
    obs, rew, done, infos = v.step(act)
    ret += rew
    assert done.all()
    for lane, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        term = info["terminal_observation"]
        assert term.shape == v.observation_space.shape and term.dtype == np.float32
        assert not np.array_equal(term, obs[lane])  # obs is already the new episode's
        ep = info["episode"]
        assert set(ep) == {"r", "l", "t"}  # what SB3's VecMonitor writes, nothing else
        assert ep["l"] == 10
        assert ep["r"] == pytest.approx(ret[lane], rel=1e-5, abs=1e-5)
        assert ep["t"] >= 0
        assert set(METRIC_NAMES) <= set(info["metrics"])
    # paper has a deterministic start: the autoreset obs is the first obs again
    np.testing.assert_array_equal(obs, first)
    assert (v.core.state.step == 0).all()


def test_collision_terminates_without_timelimit_flag():
    v = VecFormationEnv(num_envs=2, scenario="paper", seed=0)
    v.reset()
    down = np.tile(np.array([0.0, 0.0, -1.0], np.float32), (v.num_envs, 1))
    for _ in range(400):
        obs, rew, done, infos = v.step(down)
        if done.any():
            break
    assert done.any(), "flying into the floor must end the episode"
    for lane in np.nonzero(done)[0]:
        assert infos[lane]["TimeLimit.truncated"] is False
        assert infos[lane]["metrics"]["collisions"] >= 1
        assert "terminal_observation" in infos[lane]


def test_batch_equals_single_lane_envs_with_autoreset():
    """B lanes (with per-env autoresets at different times) step-for-step equal B single envs."""
    b, seed = 3, 11
    rng = np.random.default_rng(0)
    v = VecFormationEnv(num_envs=b, scenario="random", seed=seed)
    singles = [VecFormationEnv(num_envs=1, scenario="random", seed=seed + i) for i in range(b)]
    n = v.num_followers
    obs = v.reset()
    sobs = [s.reset() for s in singles]
    np.testing.assert_allclose(obs, np.concatenate(sobs), atol=1e-6)
    down = np.array([0.0, 0.0, -1.0])
    resets = 0
    for k in range(250):
        act = np.clip(rng.normal(0, 0.5, (b * n, 3)) + 0.6 * down, -1, 1).astype(np.float32)
        obs, rew, done, infos = v.step(act)
        for i, s in enumerate(singles):
            o, r, d, inf = s.step(act[i * n:(i + 1) * n])
            np.testing.assert_allclose(obs[i * n:(i + 1) * n], o, atol=1e-5)
            np.testing.assert_allclose(rew[i * n:(i + 1) * n], r, atol=1e-5)
            np.testing.assert_array_equal(done[i * n:(i + 1) * n], d)
            for lane in range(n):
                big = infos[i * n + lane]
                assert big["TimeLimit.truncated"] == inf[lane]["TimeLimit.truncated"]
                if d[lane]:
                    np.testing.assert_allclose(big["terminal_observation"], inf[lane]["terminal_observation"],
                                               atol=1e-5)
        # all N lanes of one env end together
        assert (done.reshape(b, n) == done.reshape(b, n)[:, :1]).all()
        resets += int(done.reshape(b, n)[:, 0].sum())
    assert resets >= 2, "the test should cover autoresets"


def test_action_validation():
    v = VecFormationEnv(num_envs=2, scenario="paper")
    v.reset()
    good = np.zeros((v.num_envs, 3), np.float32)
    bad = good.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        v.step(bad)
    bad[1, 2] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        v.step(bad)
    with pytest.raises(ValueError, match="shape"):
        v.step(np.zeros((v.num_envs, 2), np.float32))
    with pytest.raises(ValueError, match="shape"):
        v.step(np.zeros(v.num_envs * 3, np.float32))
    v.step(good)  # still usable after rejected actions


def test_step_before_reset_and_bad_args():
    v = VecFormationEnv(num_envs=1, scenario="paper")
    with pytest.raises(RuntimeError):
        v.step(np.zeros((v.num_envs, 3), np.float32))
    with pytest.raises(ValueError):
        VecFormationEnv(num_envs=0)
    with pytest.raises(ValueError):
        VecFormationEnv(num_envs=1, expert=_expert(), scale=-1.0)
    with pytest.raises(ValueError, match="residual mode"):
        VecFormationEnv(num_envs=1, scale=0.3)
    with pytest.raises(KeyError):
        VecFormationEnv(num_envs=1, not_an_option=3)
    with pytest.raises(ValueError, match="leader"):
        VecFormationEnv(num_envs=1, scenario="paper", expert=_expert(), leader="rigid")


def test_seed_reproducible_and_returned_per_lane():
    a = VecFormationEnv(num_envs=2, scenario="random", seed=None)
    b = VecFormationEnv(num_envs=2, scenario="random", seed=None)
    assert a.seed(5) == [5, 5, 5, 6, 6, 6]
    b.seed(5)
    oa = a.reset()
    np.testing.assert_array_equal(oa, b.reset())
    # env i gets seed + i: a single env seeded 6 is env 1 of the seed-5 batch
    c = VecFormationEnv(num_envs=1, scenario="random", seed=6)
    np.testing.assert_array_equal(c.reset(), oa[3:6])
    # the seed is used once: a later reset continues the RNG streams
    assert not np.array_equal(a.reset(), oa)
    with pytest.raises(ValueError):
        a.seed(-1)


def test_vecenv_methods_and_render():
    v = VecFormationEnv(num_envs=2, scenario="paper", render_mode="rgb_array")
    v.reset()
    assert v.get_attr("residual") == [None] * v.num_envs
    assert v.get_attr("render_mode", indices=[0, 4]) == ["rgb_array", "rgb_array"]
    v.set_attr("terminate_on_success", False)
    assert v.get_attr("terminate_on_success", indices=1) == [False]
    assert v.env_method("seed", 3, indices=[0, 1]) == [v.seed(3)] * 2
    assert v.env_is_wrapped(gym.Wrapper) == [False] * v.num_envs
    with pytest.raises(IndexError):
        v.get_attr("residual", indices=[99])
    v.step(np.zeros((v.num_envs, 3), np.float32))
    frame = v.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    v.close()
    assert VecFormationEnv(num_envs=1, scenario="paper").render() is None


def test_lazy_export():
    assert vapf_env.VecFormationEnv is VecFormationEnv


def test_residual_clip_is_per_component():
    e = np.array([[0.9, -0.5, 0.0]])
    out = residual_action(e, np.array([[1.0, -5.0, 0.5]]), 0.3)
    np.testing.assert_array_equal(out, np.clip(np.array([[1.2, -0.8, 0.15]]), -1, 1))


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_zero_residual_is_expert_bit_for_bit(scenario):
    """VecEnv residual mode with a = 0 reproduces a direct core rollout of the expert exactly."""
    b, steps = 2, 300
    v = VecFormationEnv(num_envs=b, scenario=scenario, seed=4, expert=_expert())
    obs = v.reset()
    core = FormationCore(scenario, num_envs=b)
    core.reset(seed=4)
    ref_expert = _expert()
    zero = np.zeros((v.num_envs, 3), np.float32)
    n = v.num_followers
    for k in range(steps):
        e = ref_expert(core.state)
        np.testing.assert_array_equal(obs[:, v.layout.slice("expert_action")], e.reshape(b * n, 3).astype(np.float32))
        res = core.step(e * core.config.a_max)  # a zero residual: no penalty
        obs, rew, done, infos = v.step(zero)
        if done.any():
            break
        np.testing.assert_array_equal(v.core.state.pos, core.state.pos)
        np.testing.assert_array_equal(v.core.state.vel, core.state.vel)
        np.testing.assert_array_equal(rew, res.reward.reshape(-1).astype(np.float32))


def test_success_termination_can_be_disabled_for_training():
    """collinear: the expert succeeds; with terminate_on_success=False the lane runs on to the
    horizon instead of ending (and resetting) at the success step."""
    kw = dict(num_envs=1, scenario="collinear", seed=0, expert=_expert(), horizon=14.0)
    ends = {}
    for flag in (True, False):
        v = VecFormationEnv(terminate_on_success=flag, **kw)
        v.reset()
        zero = np.zeros((v.num_envs, 3), np.float32)
        for k in range(1, v.core.horizon_steps + 1):
            _, _, dones, infos = v.step(zero)
            if dones.any():
                ends[flag] = (k, infos[0]["metrics"]["success"], infos[0]["TimeLimit.truncated"])
                break
    k_on, ok_on, trunc_on = ends[True]
    k_off, ok_off, trunc_off = ends[False]
    assert ok_on and not trunc_on and k_on < 700
    assert k_off == 700 and trunc_off and ok_off  # ran to the horizon; success was recorded




def test_env_gain_overrides_reach_the_expert():
    """One source of gains: VecFormationEnv(..., k_o=...) (and so vapf-train --env k_o=...) changes
    the expert's follower actions, not only the core's leader."""
    from agents import CompositeVAPF
    from vapf_env.config import Gains

    kw = dict(num_envs=2, scenario="forest", seed=0, expert=_expert())
    plain, tuned = VecFormationEnv(**kw), VecFormationEnv(**kw, k_o=20.0, delta0=1.0, k_v=1.0)
    plain.reset()
    tuned.reset()
    zero = np.zeros((plain.num_envs, 3), np.float32)
    sl = tuned.layout.slice("expert_action")
    differ = False
    for _ in range(200):
        o_p, o_t = plain.step(zero)[0], tuned.step(zero)[0]
        want = CompositeVAPF(tuned.config.gains)(tuned.core.state).reshape(-1, 3).astype(np.float32)
        np.testing.assert_array_equal(o_t[:, sl], want)
        differ |= not np.array_equal(o_p[:, sl], o_t[:, sl])
    assert differ
    with pytest.raises(ValueError, match="k_o=5.0 \\(env 20.0\\)"):
        VecFormationEnv(num_envs=1, scenario="paper", expert=CompositeVAPF(Gains()), k_o=20.0)


def _rollout(env, steps, seed=0):
    """(obs, rewards, dones, infos without the wall time) of ``steps`` random residual steps
    (components up to ±1.5, so that the clips act)."""
    rng = np.random.default_rng(seed)
    out = [env.reset()]
    for _ in range(steps):
        obs, rew, done, infos = env.step(rng.uniform(-1.5, 1.5, (env.num_envs, 3)).astype(np.float32))
        kept = [{k: ({**v, "t": None} if k == "episode" else v) for k, v in i.items()} for i in infos]
        out.append((obs, rew, done, kept))
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("residual,success_ends", [(ResidualConfig(), True), (ResidualConfig(), False),
                                                   (ResidualConfig(fade="own", gate=0.7, scale=0.5), True),
                                                   (ResidualConfig(gate=0.0), True), (None, True), (None, False)])
def test_fused_residual_step_equals_the_numpy_functions_bit_for_bit(monkeypatch, residual, success_ends):
    """The numba adapter kernels (observation with the fade's clearances, the residual composition,
    the observations of the reset lanes only, the rewards' and dones' bookkeeping) against
    residual.apply_residual / residual_penalty / residual_observation, the full observation and the
    numpy bookkeeping, through autoresets (None: plain mode), with success ending the episodes or
    not (``terminate_on_success``)."""
    from vapf_env.backend import get_backend

    if get_backend().name != "numba":
        pytest.skip("the fused path runs on the numba backend")
    kw = dict(expert=_expert(), residual=residual) if residual is not None else {}
    make = lambda: VecFormationEnv(num_envs=6, scenario="random", seed=3, horizon=4.0,  # noqa: E731
                                   terminate_on_success=success_ends, **kw)
    fused = _rollout(make(), 300)
    monkeypatch.setattr(VecFormationEnv, "_fused", lambda self: False)
    reference = _rollout(make(), 300)
    assert sum(int(d.sum()) for _, _, d, _ in fused[1:]) > 6  # autoresets happened
    assert _same(fused, reference)


@pytest.mark.parametrize("gate,formation", [(0.7, True), (0.7, False), (0.0, True), (-1.0, False)])
def test_the_composition_kernel_equals_the_residual_functions_bit_for_bit(gate, formation):
    """vapf_env._numba.vecenv.compose against residual_action / residual_penalty of the fade
    clip(δ / gate, 0, 1) (the formation's minimum or the follower's own), with residuals beyond
    ±1, expert actions at and beyond ±1, and clearances negative, zero, infinite and NaN."""
    pytest.importorskip("numba")
    from vapf_env._numba.vecenv import compose
    from vapf_env.residual import residual_penalty

    rng = np.random.default_rng(11)
    b, n = 257, 3
    a = rng.uniform(-2.0, 2.0, (b, n, 3))
    a[0] = [[-1.0, 1.0, 0.0], [-0.0, 5.0, -5.0], [1e300, -1e300, 0.5]]
    e = rng.uniform(-1.2, 1.2, (b, n, 3))
    e[1] = [[1.0, -1.0, 0.0], [-0.0, 0.99, -0.99], [2.0, -2.0, 0.0]]
    near = rng.uniform(-0.2, 2.0, (b, n))
    near[2] = [0.0, -0.0, -1.0]
    near[3] = [np.inf, np.inf, np.inf]
    near[4] = [np.nan, 0.3, 1.0]
    near[5, 1] = np.nan
    near[6] = [np.inf, 0.1, np.inf]
    scale, a_max, weight = 0.37, 4.5, 0.21
    out = np.full((b, n, 3), np.nan), np.full((b, n, 3), np.nan), np.full((b, n), np.nan)
    compose(a, e, near, gate, formation, scale, a_max, weight, *out)
    r = np.clip(a, -1.0, 1.0)
    if gate > 0:
        d = np.broadcast_to(np.min(near, axis=1, keepdims=True), near.shape) if formation else near
        r = r * np.clip(d / gate, 0.0, 1.0)[..., None]  # (residual.fade_weights of these clearances)
    applied = residual_action(e, r, scale)
    for got, want in zip(out, (applied, applied * a_max, residual_penalty(weight, applied, e))):
        assert got.dtype == want.dtype and np.array_equal(got.view(np.int64), want.view(np.int64))

    fades = gate > 0  # a NaN clearance: NaN actions where it fades them (the formation's: every follower's)
    assert np.isnan(out[0][4, 0]).all() == fades and np.isnan(out[0][4, 1:]).all() == (fades and formation)


def test_running_lanes_share_one_read_only_info():
    import copy
    import pickle

    v = VecFormationEnv(num_envs=2, scenario="paper", seed=0, horizon=0.1)
    v.reset()
    _, _, dones, infos = v.step(np.zeros((v.num_envs, 3), np.float32))
    assert not dones.any() and all(i is infos[0] for i in infos) and infos[0] == {"TimeLimit.truncated": False}
    with pytest.raises(TypeError, match="read-only"):
        infos[0]["x"] = 1
    with pytest.raises(TypeError, match="read-only"):
        infos[0].update(x=1)
    for plain in (infos[0].copy(), dict(infos[0]), copy.copy(infos[0]), copy.deepcopy(infos[0]),
                  pickle.loads(pickle.dumps(infos[0]))):
        assert type(plain) is dict and plain == {"TimeLimit.truncated": False}
        plain["x"] = 1  # writable
    for _ in range(10):
        _, _, dones, infos = v.step(np.zeros((v.num_envs, 3), np.float32))
        if dones.any():
            break
    assert dones.all() and len({id(i) for i in infos}) == v.num_envs  # finished lanes: their own dicts
    assert all(i["TimeLimit.truncated"] and "terminal_observation" in i for i in infos)


def test_expert_observation_observes_the_expert_and_applies_the_raw_action():
    """expert_observation=True: the observation is residual mode's (the expert's action appended),
    the action and reward are plain mode's bit for bit (no composition, no residual penalty),
    through autoresets; the residual settings are refused."""
    b = 3
    plain = VecFormationEnv(num_envs=b, scenario="random", seed=5, horizon=3.0)
    seen = VecFormationEnv(num_envs=b, scenario="random", seed=5, horizon=3.0, expert=_expert(),
                           expert_observation=True)
    assert seen.residual is None and seen.expert_observation
    assert seen.layout.dim == plain.layout.dim + 3 and seen.observation_space.shape == (seen.layout.dim,)
    ref_expert = _expert()
    o_plain, o_seen = plain.reset(), seen.reset()
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(400):
        base = seen.layout.slice("expert_action")
        np.testing.assert_array_equal(np.delete(o_seen, np.arange(base.start, base.stop), axis=1), o_plain)
        e = ref_expert(seen.core.state).reshape(-1, 3).astype(np.float32)
        np.testing.assert_array_equal(o_seen[:, base], e)
        a = rng.uniform(-1, 1, (plain.num_envs, 3)).astype(np.float32)
        o_plain, r_plain, d_plain, _ = plain.step(a)
        o_seen, r_seen, d_seen, i_seen = seen.step(a)
        np.testing.assert_array_equal(r_seen, r_plain)
        np.testing.assert_array_equal(d_seen, d_plain)
        np.testing.assert_array_equal(seen.core.state.pos, plain.core.state.pos)
        ends += int(d_seen.sum())
    assert ends > 0  # autoresets happened
    with pytest.raises(ValueError, match="not in residual mode"):
        seen.set_attr("scale", 0.5)
    for kw, match in ((dict(expert_observation=True), "needs an expert"),
                      (dict(expert=_expert(), expert_observation=True, scale=0.5), "not residual mode"),
                      (dict(expert=_expert(), expert_observation=True, residual=ResidualConfig()), "not residual mode"),
                      (dict(expert=_expert(), expert_observation=1), "must be a bool")):
        with pytest.raises(ValueError, match=match):
            VecFormationEnv(num_envs=1, scenario="paper", **kw)


def test_the_observation_selection_cache_never_changes_the_observation():
    """The observation kernels keep each follower's K nearest obstacles between calls and test
    whether they still hold (vapf_env._numba.observation._observe): whatever the cache holds (no
    selection, indices out of range, repeats, a stale or reordered selection), the observation is
    the numpy reference's bit for bit, and the cache then holds the stable order's first K of each
    follower (ties between duplicated obstacles in index order, NaN clearances last)."""
    from vapf_env.backend import get_backend
    from vapf_env.laws import clearance
    from vapf_env.observation import observe_followers_numpy
    from vapf_env.scenarios import Obstacle, Scenario, TargetSpec

    if get_backend().name != "numba":
        pytest.skip("the cache is the numba kernels'")
    from vapf_env._numba.vecenv import observe_residual_into, observe_rows_into, selection_cache

    cyl = [((3.0, -1.0, 1.5), 0.3), ((3.0, 1.0, 1.5), 0.3), ((5.0, 0.0, 1.5), 0.4), ((6.5, -2.0, 1.5), 0.3)]
    obstacles = tuple(Obstacle(center=c, radius=r, height=3.0) for c, r in cyl + cyl[:3])  # 3 duplicates: ties
    scenario = Scenario(followers=((-0.5, -0.5, 2.0), (-0.5, 0.5, 2.0), (0.5, 0.0, 2.3)), leader=(0.0, 0.0, 2.0),
                        target=TargetSpec(kind="line", start=(2.0, 0.0, 2.0), velocity=(0.8, 0.0, 0.0), duration=10.0),
                        obstacles=obstacles, horizon=12.0, name="ties")
    core = FormationCore(scenario, num_envs=8)
    core.reset(seed=0)
    rng = np.random.default_rng(0)
    state = core.state
    b, n, k = state.num_envs, state.num_followers, state.config.num_obstacle_obs
    m = state.num_obstacles
    assert 0 < k < m
    rows = np.arange(b, dtype=np.int64)
    cache = selection_cache(state)
    changed = 0
    for step in range(60):
        state = core.state
        if step in (20, 21, 30):  # NaN clearances (either sign): a follower's (all NaN), an obstacle's (sorted last)
            p, c = state.pos.copy(), state.obstacle_center.copy()
            if step == 30:
                c[3, 1, 0] = -np.nan
            else:
                p[2, 1, 1] = np.nan if step == 20 else -np.nan
            state = state.replace(pos=p, obstacle_center=c)
        field = state.obstacle_field()
        _, delta, _ = clearance(state.pos, field)
        want_sel = np.argsort(np.where(field.active[:, None, :], delta, np.inf), axis=2, kind="stable")[:, :, :k]
        want = observe_followers_numpy(state)
        before = cache.copy()
        kinds = (cache, selection_cache(state), rng.integers(-2, m + 2, (b, n, k)), want_sel[:, :, ::-1].copy(),
                 np.roll(cache, 1, axis=0))
        for given in kinds:
            given = np.ascontiguousarray(given, dtype=np.int64)
            out = np.zeros((b, n, want.shape[2]), np.float32)
            observe_rows_into(state, out, rows, given)
            assert np.array_equal(out.view(np.int32), want.view(np.int32))
            assert np.array_equal(given, want_sel)
        # the residual observation: the same, the expert's action after it, and each follower's
        # smallest active clearance as residual.fade_weights takes it (a NaN propagates)
        expert = rng.uniform(-1.0, 1.0, (b, n, 3))
        out, near = np.zeros((b, n, want.shape[2] + 3), np.float32), np.full((b, n), -1.0)
        observe_residual_into(state, expert, out, near, rows, cache)
        assert np.array_equal(out[..., :-3].view(np.int32), want.view(np.int32))
        assert np.array_equal(out[..., -3:], expert.astype(np.float32))
        want_near = np.min(np.where(field.active[:, None, :], delta, np.inf), axis=2)
        assert np.array_equal(near, want_near, equal_nan=True) and np.isnan(near).any() == (step in (20, 21, 30))
        if step:
            changed += int((before != want_sel).any(axis=2).sum())
        core.step(rng.uniform(-1.0, 1.0, (b, n, 3)) * state.config.a_max)
    assert changed > 0  # the nearest obstacles changed along the way (the cache was stale there)
    with pytest.raises(ValueError, match="selection cache"):
        observe_rows_into(state, np.zeros_like(want), rows, np.zeros((b, n, k + 1), np.int64))
