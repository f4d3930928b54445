"""Determinism, batch equivalence and lane independence of the batched core."""

import numpy as np
import pytest

import vapf_env
from vapf_env.core import FormationCore

STATE_FIELDS = ("pos", "vel", "leader_pos", "leader_vel", "target_pos", "target_vel", "obstacle_center",
                "obstacle_radius", "obstacle_height", "obstacle_active", "time", "step", "leader_latch")


def _actions(rng, b, n):
    return rng.uniform(-0.3, 0.3, size=(b, n, 3)) * 6.0


def _snapshot(core, lane=slice(None)):
    return {k: getattr(core.state, k)[lane].copy() for k in STATE_FIELDS}


@pytest.mark.parametrize("scenario", ["random", "forest"])
def test_batch_of_8_equals_8_single_lanes_bit_for_bit(scenario):
    b, steps, seed = 8, 300, 11
    batch = FormationCore(scenario, num_envs=b)
    batch.reset(seed=seed)
    singles = [FormationCore(scenario, num_envs=1) for _ in range(b)]
    for i, s in enumerate(singles):
        s.reset(seed=seed + i)
    rng = np.random.default_rng(0)
    n = batch.num_followers
    for _ in range(steps):
        a = _actions(rng, b, n)
        rb = batch.step(a)
        rs = [s.step(a[i: i + 1]) for i, s in enumerate(singles)]
        for i, s in enumerate(singles):
            for k in STATE_FIELDS:
                assert np.array_equal(getattr(batch.state, k)[i], getattr(s.state, k)[0]), (k, i)
            assert np.array_equal(rb.reward[i], rs[i].reward[0])
            assert rb.terminated[i] == rs[i].terminated[0]
            assert rb.formation_error[i] == rs[i].formation_error[0]
    for i, s in enumerate(singles):
        assert batch.episode_metrics(i) == s.episode_metrics(0) or _nan_equal(batch.episode_metrics(i),
                                                                              s.episode_metrics(0))


def _nan_equal(a, b):
    return all((x == y) or (x != x and y != y) for x, y in zip(a.values(), b.values())) and a.keys() == b.keys()


def test_resetting_one_lane_leaves_others_untouched():
    b = 4
    ref = FormationCore("random", num_envs=b)
    ref.reset(seed=5)
    core = FormationCore("random", num_envs=b)
    core.reset(seed=5)
    rng = np.random.default_rng(1)
    n = core.num_followers
    for k in range(120):
        a = _actions(rng, b, n)
        if k == 60:
            before = _snapshot(core)
            mask = np.array([False, False, True, False])
            core.reset(mask=mask)
            after = _snapshot(core)
            for f in STATE_FIELDS:
                keep = ~mask
                assert np.array_equal(before[f][keep], after[f][keep]), f
            assert core.state.step[2] == 0 and core.state.time[2] == 0.0
            assert core.state.episode_id[2] == 2 and core.state.episode_id[0] == 1
        core.step(a)
        ref.step(a)
    for f in STATE_FIELDS:
        for lane in (0, 1, 3):
            assert np.array_equal(getattr(core.state, f)[lane], getattr(ref.state, f)[lane]), f


def _rollout_parallel(env, seed, steps, policy_seed=0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(policy_seed)
    traj = [env.state()]
    rews = []
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
        acts = {a: rng.uniform(-0.2, 0.2, 3).astype(np.float32) for a in env.agents}
        obs, r, *_ = env.step(acts)
        traj.append(env.state())
        rews.append(sorted(r.items()))
    return np.array(traj), rews


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_500_steps_bit_for_bit(scenario):
    t1, r1 = _rollout_parallel(vapf_env.parallel_env(scenario), 3, 500)
    t2, r2 = _rollout_parallel(vapf_env.parallel_env(scenario), 3, 500)
    assert np.array_equal(t1, t2)
    assert r1 == r2


def test_different_seeds_differ_on_random_scenarios():
    t1, _ = _rollout_parallel(vapf_env.parallel_env("random"), 3, 5)
    t2, _ = _rollout_parallel(vapf_env.parallel_env("random"), 4, 5)
    assert not np.array_equal(t1, t2)


def test_two_envs_in_one_process_do_not_interfere():
    alone, _ = _rollout_parallel(vapf_env.parallel_env("random"), 7, 200)
    e1, e2 = vapf_env.parallel_env("random"), vapf_env.parallel_env("random")
    e1.reset(seed=7)
    e2.reset(seed=8)
    rng1, rng2 = np.random.default_rng(0), np.random.default_rng(99)
    traj = [e1.state()]
    for _ in range(200):
        if not e1.agents:
            e1.reset()
        if not e2.agents:
            e2.reset()
        e2.step({a: rng2.uniform(-1, 1, 3) for a in e2.agents})
        e1.step({a: rng1.uniform(-0.2, 0.2, 3).astype(np.float32) for a in e1.agents})
        traj.append(e1.state())
    assert np.array_equal(np.array(traj), alone)


def test_no_global_rng_is_used():
    np.random.seed(0)
    t1, _ = _rollout_parallel(vapf_env.parallel_env("random"), 2, 50)
    np.random.seed(12345)
    t2, _ = _rollout_parallel(vapf_env.parallel_env("random"), 2, 50)
    assert np.array_equal(t1, t2)


def _pz_run(env, rng, steps):
    out = []
    for _ in range(steps):
        if not env.agents:
            env.reset()
        obs, rew, term, trunc, info = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
        out.append((env.state().tobytes(), sorted((a, o.tobytes(), rew[a], term[a], trunc[a]) for a, o in obs.items()),
                    repr(sorted(info.items()))))
    return out


def _gym_run(env, rng, steps):
    out = []
    for _ in range(steps):
        obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append((obs.tobytes(), rew, term, trunc, repr(sorted(info.items()))))
        if term or trunc:
            env.reset()
    return out


def _vec_run(env, rng, steps):
    out = []
    for _ in range(steps):
        action = rng.uniform(-1, 1, (env.num_envs,) + env.action_space.shape).astype(np.float32)
        obs, rew, done, infos = env.step(action)
        for info in infos:  # SB3's episode record: its "t" is wall-clock time
            if "episode" in info:
                info["episode"] = {k: v for k, v in info["episode"].items() if k != "t"}
        out.append((obs.tobytes(), rew.tobytes(), done.tobytes(), repr(infos)))
    return out


def _gym_vector_run(env, rng, steps):
    out = []
    for _ in range(steps):
        obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append((obs.tobytes(), rew.tobytes(), term.tobytes(), trunc.tobytes(), repr(info)))
    return out


def _make_env(kind):
    from vapf_env.gym_env import FormationEnv
    from vapf_env.vec_env import VecFormationEnv

    if kind in ("parallel_env", "residual_parallel"):
        env = vapf_env.parallel_env("random", horizon=1.0)
        if kind == "residual_parallel":  # a wrapper with an expert of its own
            from vapf_env.agents import CompositeVAPF
            from vapf_env.wrappers import ResidualParallelEnv

            env = ResidualParallelEnv(env, CompositeVAPF())
        env.reset(seed=5)
        return env, _pz_run
    if kind == "vector_env":
        from vapf_env.vector_env import FormationVectorEnv

        env = FormationVectorEnv(num_envs=3, scenario="random", horizon=1.0)
        env.reset(seed=5)
        return env, _gym_vector_run
    if kind == "gym":
        env = FormationEnv("random", horizon=1.0)
        env.reset(seed=5)
        return env, _gym_run
    if kind == "vecenv":
        env = VecFormationEnv(num_envs=3, scenario="random", seed=5, horizon=1.0)
    else:  # residual mode: the expert's cluster memory and latches travel with it
        from vapf_env.agents import CompositeVAPF

        env = VecFormationEnv(num_envs=2, scenario="forest", seed=5, horizon=1.0, expert=CompositeVAPF())
    env.reset()
    return env, _vec_run


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
@pytest.mark.parametrize("kind", ["parallel_env", "residual_parallel", "gym", "vector_env", "vecenv", "residual"])
def test_a_copied_or_unpickled_env_continues_bit_for_bit(backend, kind, how):
    """copy.deepcopy and pickle of an env mid-episode (the backend pickles as its name: the copy
    gets the process's instance) give an env that continues exactly as the original, across
    episode ends, and does not share its state."""
    import copy
    import pickle

    from vapf_env.backend import use_backend

    with use_backend(backend):
        env, run = _make_env(kind)
        run(env, np.random.default_rng(0), 30)  # mid-episode, and the B = 1 step's plan made
        twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
        assert twin.core.backend is env.core.backend
        if twin.core._fused is not None:  # the copy's fused step is its own context's, not the original's
            assert twin.core._fused.__self__ is twin.core._ctx is not env.core._ctx
        ahead = run(env, np.random.default_rng(1), 70)  # 70 steps of 50 (horizon 1 s): an episode end
        assert run(twin, np.random.default_rng(1), 70) == ahead
        assert run(env, np.random.default_rng(2), 5) == run(twin, np.random.default_rng(2), 5)
