"""The step's shortcuts equal the plain code they shortcut, bit for bit.

FormationCore records in every state it builds the obstacle envelopes it computed with its
backend (carried from the previous state where the cylinders did not change: moved centres,
the same semi-axes, the same under-pass flags where nothing moves vertically), carries the
obstacle centres where nothing moves and memoises the target arrays of a repeated full reset.
A state passed through ``State.replace`` starts with an empty memo (its envelopes are then
computed by the numpy reference); the two must agree exactly. The ParallelEnv builds its dicts
from the core's StepResult; they must hold the core's values.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest

import vapf_env
from vapf_env import core as core_mod
from vapf_env import laws
from vapf_env.core import FormationCore
from vapf_env.metrics import info_metrics
from vapf_env.observation import observe_followers
from vapf_env.scenarios import Obstacle, Scenario, TargetSpec

FIELDS = tuple(f.name for f in dataclasses.fields(core_mod.State) if f.init)[:-2]  # the arrays (not target, config)
RESULT = ("reward", "terminated", "truncated", "collided", "success", "formation_error", "mu", "leader_mu")


def _same_metrics(x: dict, y: dict) -> bool:
    """Equal episode-metric dicts (NaN equals NaN)."""
    return list(x) == list(y) and all(u == v or (u != u and v != v) for u, v in zip(x.values(), y.values()))


def _lift(floor: bool = True) -> Scenario:
    """Obstacles moving up and down through the floor's under-pass limit (under_allowed flips)."""
    return Scenario(followers=((0.0, -1.0, 1.5), (-1.0, 0.5, 1.5), (1.0, 0.5, 1.5)), leader=(0.0, 0.0, 1.5),
                    target=TargetSpec(kind="line", start=(1.0, 0.0, 1.5), velocity=(0.6, 0.0, 0.0), duration=10.0),
                    obstacles=(Obstacle(center=(4.0, 0.0, 0.3), radius=0.4, height=0.5, velocity=(0.0, 0.0, 0.4)),
                               Obstacle(center=(7.0, 0.5, 3.0), radius=0.5, height=1.0, velocity=(0.0, 0.0, -0.3)),
                               Obstacle(center=(9.0, -0.5, 1.5), radius=0.3, height=3.0)),
                    horizon=12.0, floor=floor, name="lift")


CASES = [
    ("paper", 1, {}),
    ("paper", 1, {"leader": "rigid"}),
    ("paper", 1, {"leader": "conventional", "envelope": "sphere"}),
    ("moving", 1, {}),
    ("lift", 1, {}),
    ("lift", 1, {"leader": "rigid"}),
    ("lift-nofloor", 1, {}),
    ("random", 4, {}),
]


def _scenario(name):
    return {"lift": _lift(True), "lift-nofloor": _lift(False)}.get(name, name)


def _assert_same_step(fast, slow, rf, rs, t):
    """The two cores' states and the two StepResults of step ``t`` are equal bit for bit."""
    for k in FIELDS:
        assert np.array_equal(getattr(fast.state, k), getattr(slow.state, k)), (t, k)
    for k in RESULT:
        assert np.array_equal(getattr(rf, k), getattr(rs, k)), (t, k)
    for k in rf.aircraft:
        assert np.array_equal(rf.aircraft[k], rs.aircraft[k]), (t, k)


def _twin_cores(scenario, b, kw, backend, *, seed):
    """Two equal cores of ``scenario`` with B = ``b``, reset with ``seed``."""
    cores = [FormationCore(_scenario(scenario), num_envs=b, backend=backend, **kw) for _ in range(2)]
    for core in cores:
        core.reset(seed=seed)
    return cores


def _fresh_field(state, inflate):
    c = state.config
    return laws.obstacle_field(state.obstacle_center, state.obstacle_radius, state.obstacle_height,
                               state.obstacle_active, r_drone=c.r_drone, floor=c.floor, envelope=c.envelope,
                               inflate=inflate)


@pytest.mark.slow_on_numpy
@pytest.mark.parametrize("scenario,b,kw", CASES)
def test_core_fast_paths_equal_the_generic_paths(scenario, b, kw, backend):
    fast, slow = _twin_cores(scenario, b, kw, backend, seed=5)
    rng = np.random.default_rng(1)
    n = fast.num_followers
    resets = 0
    for t in range(700):
        slow.state = slow.state.replace()  # an empty envelope memo: the reference builds them
        a = rng.uniform(-1.0, 1.0, (b, n, 3)) * fast.config.a_max * (1.0 if t % 3 else 0.3)
        rf, rs = fast.step(a), slow.step(a)
        _assert_same_step(fast, slow, rf, rs, t)
        # the carried obstacle fields equal fresh builds for the new state
        for inflate in fast._inflates:
            f = fast.state.obstacle_field(inflate)
            fresh = _fresh_field(fast.state, inflate)
            assert all(np.array_equal(x, y) for x, y in zip(f, fresh)), (t, inflate)
            assert f.center is fast.state.obstacle_center
        done = rf.terminated | rf.truncated
        if done.any():
            resets += 1
            for lane in np.nonzero(done)[0]:
                assert _same_metrics(fast.episode_metrics(int(lane)), slow.episode_metrics(int(lane)))
            slow._target_memo = None  # the slow core recomputes the target arrays every reset
            fast.reset(mask=done)
            slow.reset(mask=done)
            for k in FIELDS:
                assert np.array_equal(getattr(fast.state, k), getattr(slow.state, k)), (t, k)
            for x, y in zip(fast.state.target, slow.state.target):
                assert np.array_equal(x, y)
            assert np.array_equal(fast.goal_pos, slow.goal_pos) and np.array_equal(fast.goal_time, slow.goal_time)
            assert np.array_equal(fast.error, slow.error)
    assert resets > 0


def test_vertically_moving_obstacles_rebuild_the_field_and_static_ones_carry_it(backend):
    core = FormationCore(_lift(True), num_envs=1, backend=backend)
    core.reset(seed=0)
    flags = set()
    for _ in range(300):
        prev = core.state.obstacle_field()
        core.step(np.zeros((1, 3, 3)))
        f = core.state.obstacle_field()
        assert f.a is not prev.a and f.under_allowed is not prev.under_allowed  # z moves: built afresh
        flags.add(tuple(f.under_allowed[0].tolist()))
    assert len(flags) > 1  # under_allowed changed during the episode
    paper = FormationCore("paper", num_envs=1, backend=backend)
    paper.reset(seed=0)
    f0 = paper.state.obstacle_field()
    paper.step(np.zeros((1, 3, 3)))
    f1 = paper.state.obstacle_field()
    assert f1.a is f0.a and f1.under_allowed is f0.under_allowed and f1.center is paper.state.obstacle_center


def test_user_built_state_agrees_with_the_core_built_one(backend):
    """transition and leader_acceleration of a state the core built (its envelopes recorded by the
    core) and of the same state through replace (envelopes from the reference) agree bit for bit."""
    core = FormationCore("paper", num_envs=1, backend=backend)
    core.reset(seed=2)
    for _ in range(5):
        core.step(np.full((1, 3, 3), 0.5))
    s = core.state
    plain = s.replace()
    a = np.full((1, 3, 3), -1.0)
    nf, muf, lmuf = core_mod.transition(s, a, backend=backend)
    ns, mus, lmus = core_mod.transition(plain, a, backend=backend)
    for k in FIELDS:
        assert np.array_equal(getattr(nf, k), getattr(ns, k)), k
    assert np.array_equal(muf, mus) and np.array_equal(lmuf, lmus)
    lf, latch_f = core_mod.leader_acceleration(s, backend=backend)
    ls, latch_s = core_mod.leader_acceleration(plain, backend=backend)
    assert np.array_equal(lf, ls) and np.array_equal(latch_f, latch_s)
    # the public function returns its own arrays
    again, _ = core_mod.leader_acceleration(s, backend=backend)
    assert again is not lf and np.array_equal(again, lf)
    with pytest.raises(ValueError, match="agent"):
        core_mod.transition(FormationCore("paper", leader="agent").state, a)


def test_repeated_full_reset_reuses_the_target_arrays_and_equals_a_fresh_core():
    core = FormationCore("paper", num_envs=1)
    core.reset(seed=0)
    first = core.state.target
    for _ in range(40):
        core.step(np.full((1, 3, 3), 3.0))
    core.reset()
    assert core.state.target is first  # same frozen TargetSpec: the memoised arrays
    fresh = FormationCore("paper", num_envs=1)
    fresh.reset(seed=0)
    for k in FIELDS:
        if k != "episode_id":
            assert np.array_equal(getattr(core.state, k), getattr(fresh.state, k)), k
    assert core.state.episode_id[0] == fresh.state.episode_id[0] + 1
    assert np.array_equal(core.goal_pos, fresh.goal_pos) and np.array_equal(core.goal_time, fresh.goal_time)


def _reference_dicts(core, res, names):
    """The adapter's dicts as written before the fast paths (per agent, from the StepResult)."""
    fo = observe_followers(core.state)[0]
    obs = {a: fo[i] for i, a in enumerate(names)}
    rewards = {a: float(res.reward[0, i]) for i, a in enumerate(names)}
    air = {k: v[0].tolist() for k, v in res.aircraft.items()}
    infos = {}
    for i, a in enumerate(names):
        infos[a] = {k: v[i] for k, v in air.items()}
        infos[a].update(formation_error=float(res.formation_error[0]), collided=bool(res.collided[0]))
    return obs, rewards, infos


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_parallel_env_dicts_hold_the_core_values(scenario):
    env = vapf_env.parallel_env(scenario)
    ref = FormationCore(scenario, num_envs=1)
    env.reset(seed=3)
    ref.reset(seed=3)
    names = env.follower_names
    rng = np.random.default_rng(4)
    pool = (rng.uniform(-1, 1, (8, len(names), 3)) + [0.2, 0.0, -0.5]).astype(np.float32)  # sinks: episodes end
    episodes = 0
    for t in range(400):
        # a pool of 8 actions cycled (as vapf-bench does)
        acts = {a: pool[t % 8][i] for i, a in enumerate(env.agents)}
        obs, rewards, terms, truncs, infos = env.step(acts)
        res = ref.step(np.asarray([acts[a] for a in names], dtype=np.float64)[None] * ref.config.a_max)
        r_obs, r_rew, r_inf = _reference_dicts(ref, res, names)
        assert list(obs) == names and list(rewards) == names and list(infos) == names
        for a in names:
            assert obs[a].dtype == np.float32 and np.array_equal(obs[a], r_obs[a])
            assert type(rewards[a]) is float and rewards[a] == r_rew[a]
            ep = infos[a].pop("metrics", None)
            assert infos[a] == r_inf[a] and list(infos[a]) == list(r_inf[a])
            assert all(type(v) is float for k, v in infos[a].items() if k != "collided")
            assert type(infos[a]["collided"]) is bool
            assert terms[a] is bool(res.terminated[0]) and truncs[a] is bool(res.truncated[0])
            if ep is not None:
                assert _same_metrics(ep, info_metrics(ref.episode_metrics(0)))  # NaN as None
        if not env.agents:
            episodes += 1
            env.reset()
            ref.reset()
    assert episodes > 0


def test_action_fast_path_edge_cases():
    env = vapf_env.parallel_env("paper")
    env.reset(seed=0)
    # finite entries whose sum overflows: a false alarm of the one-sum check, still accepted (and
    # brought to the same direction: μ = a_max along (1, 1, 0) / its largest component)
    big = {a: np.array([1e308, 1e308, 0.0]) for a in env.agents}
    assert np.array_equal(env._follower_accel(big), np.array([[[1.0, 1.0, 0.0]] * 3]) * env.config.a_max)
    # any Mapping, lists of floats
    env.step(collections.OrderedDict((a, [0.1, -0.2, 0.3]) for a in env.agents))
    acts = {a: np.zeros(3) for a in env.agents}
    acts["follower_2"] = np.array([0.0, 0.0, np.nan])
    with pytest.raises(ValueError, match="follower_2.*NaN or inf"):
        env.step(acts)
    acts = {a: np.zeros(3) for a in env.agents}
    acts["follower_1"] = np.array([np.inf, -np.inf, 0.0])
    with pytest.raises(ValueError, match="follower_1.*NaN or inf"):
        env.step(acts)
    acts = {a: np.zeros(3) for a in env.agents}
    acts["drone"] = np.zeros(3)
    with pytest.raises(KeyError, match="unknown agent.*drone"):
        env.step(acts)
    # the actions are not modified by step
    acts = {a: np.full(3, 0.5, np.float32) for a in env.agents}
    env.step(acts)
    assert all(np.array_equal(v, np.full(3, 0.5, np.float32)) for v in acts.values())


@pytest.mark.slow_on_numpy
@pytest.mark.parametrize("scenario,b,kw", CASES + [("hexagon9", 1, {}), ("paper", 1, {"leader": "agent"}),
                                                   ("paper", 300, {})])
def test_step_observe_equals_step_then_observe(scenario, b, kw, backend):
    """FormationCore.step_observe (one fused kernel call on the numba backend for a planar template
    below PARALLEL_MIN_LANES lanes; else step, then observe_followers) equals step followed by
    observe_followers bit for bit: states, results, observations, envelopes, metrics; and states
    handed out before are not changed by later steps."""
    fast, slow = _twin_cores(scenario, b, kw, backend, seed=3)
    rng = np.random.default_rng(2)
    n = fast.num_followers
    agent = fast.config.leader == "agent"
    kept = []
    for t in range(60 if b > 1 else 400):
        a = rng.uniform(-1.0, 1.0, (b, n, 3)) * fast.config.a_max * (1.0 if t % 3 else 0.3)
        la = rng.uniform(-1.0, 1.0, (b, 3)) * fast.config.a_max if agent else None
        rf, obs = fast.step_observe(a, la)
        rs = slow.step(a, la)
        assert np.array_equal(obs, slow.observe_followers()) and obs.dtype == np.float32, t
        _assert_same_step(fast, slow, rf, rs, t)
        for inflate in fast._inflates:
            f, g = fast.state.obstacle_field(inflate), slow.state.obstacle_field(inflate)
            assert all(np.array_equal(x, y) for x, y in zip(f, g)), (t, inflate)
        assert np.array_equal(fast.error, slow.error)
        if t % 50 == 0:
            kept.append((fast.state, {k: getattr(fast.state, k).copy() for k in FIELDS}, obs, obs.copy()))
        done = rf.terminated | rf.truncated
        if done.any():
            for lane in np.nonzero(done)[0]:
                assert _same_metrics(fast.episode_metrics(int(lane)), slow.episode_metrics(int(lane)))
            fast.reset(mask=done)
            slow.reset(mask=done)
    for state, arrays, obs, copy in kept:  # nothing handed out was written again
        assert all(np.array_equal(getattr(state, k), v) for k, v in arrays.items())
        assert np.array_equal(obs, copy)


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_gym_env_holds_the_core_values(scenario):
    """The Gymnasium env (its step and observations fused where the process backend is the core's,
    its infos from the StepResult's blocks) returns what a plain core step and observation give."""
    from vapf_env.gym_env import FormationEnv

    env = FormationEnv(scenario)
    ref = FormationCore(scenario, num_envs=1)
    env.reset(seed=5)
    ref.reset(seed=5)
    names = env.names
    rng = np.random.default_rng(6)
    pool = (rng.uniform(-1, 1, (8, 3 * len(names))) + np.tile([0.2, 0.0, -0.5], len(names))).astype(np.float32)
    episodes = 0
    for t in range(300):
        obs, reward, term, trunc, info = env.step(pool[t % 8])
        res = ref.step(pool[t % 8].astype(np.float64).reshape(1, -1, 3) * ref.config.a_max)
        r_obs, _, r_inf = _reference_dicts(ref, res, names)
        assert obs.dtype == np.float32 and np.array_equal(obs, np.concatenate([r_obs[a] for a in names]))
        assert type(reward) is float and reward == float(res.reward[0].mean())
        assert term is bool(res.terminated[0]) and trunc is bool(res.truncated[0])
        for a in names:
            ep = info["followers"][a].pop("metrics", None)
            assert info["followers"][a] == r_inf[a]
            if ep is not None:
                assert _same_metrics(ep, info_metrics(ref.episode_metrics(0)))
        if term or trunc:
            episodes += 1
            env.reset()
            ref.reset()
    assert episodes > 0


def test_parallel_env_observes_with_the_process_backend_after_a_switch():
    """The ParallelEnv's observations come from the process-wide backend (observation.observe_followers):
    fused with the step where that is the core's backend, else computed after it; both agree."""
    from vapf_env.backend import available_backends, use_backend

    if "numba" not in available_backends():
        pytest.skip("numba not installed")
    with use_backend("numba"):
        env = vapf_env.parallel_env("paper")
        ref = vapf_env.parallel_env("paper")
    env.reset(seed=1)
    ref.reset(seed=1)
    rng = np.random.default_rng(0)
    for t in range(40):
        acts = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents}
        with use_backend("numba" if t % 2 else "numpy"):
            obs = env.step(acts)[0]
        with use_backend("numba"):
            want = ref.step(acts)[0]
        for a in want:
            np.testing.assert_allclose(obs[a], want[a], rtol=1e-6, atol=1e-6)
            if t % 2:
                assert np.array_equal(obs[a], want[a])


@pytest.mark.parametrize("b", [1, 3])
def test_fixed_scenario_full_resets_from_the_start_memo_equal_the_written_ones(b):
    """A fixed scenario's full reset writes the arrays of its first one again (FormationCore._start_memo,
    copied: no start state shares these arrays with another), after partial resets too; the start
    states handed out earlier are not changed; and every start equals a fresh core's."""
    core = FormationCore("paper", num_envs=b)
    core.reset(seed=0)
    fresh = FormationCore("paper", num_envs=b)
    fresh.reset(seed=0)
    starts = []
    rng = np.random.default_rng(0)
    for episode in range(6):
        s = core.state
        starts.append((s, {k: getattr(s, k).copy() for k in FIELDS}))
        for k in FIELDS:
            if k != "episode_id":
                assert np.array_equal(getattr(s, k), getattr(fresh.state, k)), (episode, k)
        for x, y in zip(s.obstacle_field(), fresh.state.obstacle_field()):
            assert np.array_equal(x, y)
        assert s.obstacle_field().center is s.obstacle_center
        assert core._obstacles_move == fresh._obstacles_move and core._obstacles_rise == fresh._obstacles_rise
        assert np.array_equal(core.error, fresh.error)
        for _ in range(30):
            core.step(rng.uniform(-1, 1, (b, 3, 3)) * core.config.a_max)
        if episode % 2 and b > 1:
            core.reset(mask=np.arange(b) == 0)  # a partial reset between (it writes from the layouts)
        core.reset()
        assert np.array_equal(core.state.episode_id, s.episode_id + (1 if not (episode % 2 and b > 1) else
                                                                      np.array([2] + [1] * (b - 1))))
    for s, arrays in starts:
        for k, v in arrays.items():
            assert np.array_equal(getattr(s, k), v), k
    states = [s for s, _ in starts]
    for k in FIELDS:  # no start shares an array (but the target's, of the older target memo)
        if k not in ("target_pos", "target_vel"):
            assert len({id(getattr(s, k)) for s in states}) == len(states), k


def test_block_step_result_reads_and_is_assigned_like_a_step_result():
    """The fused step's BlockStepResult: its per-drone and flag arrays are rows of its blocks (a write
    into one reaches the block), an assignment replaces a field, and dataclasses.replace, deepcopy
    and pickle keep what it holds."""
    import copy
    import dataclasses
    import pickle

    from vapf_env.step import BlockStepResult, StepResult

    d = np.arange(18.0).reshape(6, 1, 3)
    flags = np.array([[True], [False], [True], [False]])
    res = BlockStepResult(d, flags, np.zeros(1), np.zeros((1, 3, 3)), np.zeros((1, 3)))
    assert isinstance(res, StepResult)
    assert np.array_equal(res.reward, d[0]) and np.array_equal(res.aircraft["thrust"], d[5])
    assert [res.collided[0], res.success[0], res.terminated[0], res.truncated[0]] == [True, False, True, False]
    res.reward[0, 1] = -1.0
    assert d[0, 0, 1] == -1.0
    res.terminated = np.array([False])
    assert not res.terminated[0] and flags[2, 0]  # replaced, the block unchanged
    again = dataclasses.replace(res, truncated=np.array([True]))
    assert again.truncated[0] and not again.terminated[0] and np.array_equal(again.reward, res.reward)
    for other in (copy.deepcopy(res), pickle.loads(pickle.dumps(res))):
        assert np.array_equal(other.reward, res.reward) and not other.terminated[0]
        assert np.array_equal(other.aircraft["alpha"], d[1])
    with pytest.raises(TypeError, match="unexpected keyword"):
        BlockStepResult(d, flags, np.zeros(1), np.zeros((1, 3, 3)), np.zeros((1, 3)), speed=1)


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
@pytest.mark.parametrize("kw", [{}, {"leader": "conventional"}, {"leader": "agent"}, {"k_f": 0.0}])
def test_direct_fused_step_equals_the_dispatched_one_and_falls_back(kw):
    """The fused B = 1 step runs through the compiled overload without numba's dispatcher
    (vapf_env._numba.direct.DirectCall) once the state is the one the last step made; actions
    that are not plain float64 arrays (Fortran-ordered, strided, read-only) are given to it as
    plain copies (no replay of the last call's arguments, and no new compilation: numba would
    compile the fused kernel anew for each layout); a state built by the user (a Fortran-ordered
    position) and a reset go through the dispatcher. Every step equals a twin core's that always
    dispatches, bit for bit."""
    from vapf_env._numba import fused

    fast, slow = _twin_cores("paper", 1, kw, "numba", seed=5)
    agent = fast.config.leader == "agent"
    slow._ctx._direct._unavailable = True  # the twin: the dispatcher at every step
    rng = np.random.default_rng(4)
    plain = lambda: rng.uniform(-1.0, 1.0, (1, 3, 3)) * fast.config.a_max  # noqa: E731
    strided = np.zeros((1, 3, 6))
    readonly = plain()
    readonly.setflags(write=False)
    odd = {3: np.asfortranarray(plain()), 4: strided[:, :, ::2], 5: readonly}
    dispatched = []  # per step: 1 where it went through the dispatcher, 0 where it took the entry point
    for t in range(40):
        a = odd.get(t)
        a = plain() if a is None else a
        if t == 25:  # a state the user built: its arrays are not the ones the last step made
            for core in (fast, slow):
                core.state = core.state.replace(pos=np.asfortranarray(core.state.pos), vel=core.state.vel.copy())
        if t == 32:
            fast.reset(seed=9)
            slow.reset(seed=9)
        la = rng.uniform(-1.0, 1.0, (1, 3)) * fast.config.a_max if agent else None
        before = fast._ctx._direct.dispatched
        rf, of = fast.step_observe(a, la)
        rs, os_ = slow.step_observe(a, la)
        assert np.array_equal(of, os_), t
        _assert_same_step(fast, slow, rf, rs, t)
        dispatched.append(fast._ctx._direct.dispatched - before)
        if t == 1:
            compiled = len(fused.step_observe.overloads)
    assert len(fused.step_observe.overloads) == compiled  # the odd actions and state compiled nothing
    assert slow._ctx._direct.dispatched >= 40 and not slow._ctx._direct.active
    # the first step after a reset (its state is not the last step's) and the next (the kept arrays
    # validated) are dispatched, then the entry point; the odd actions' plain copies take the
    # entry point; the user's state (t = 25) has new envelopes (computed for it), validated at the
    # next step
    assert dispatched[:3] == [1, 1, 0]
    assert dispatched[3:7] == [0, 0, 0, 0]
    assert dispatched[24:28] == [0, 1, 1, 0]
    assert dispatched[31:33] == [0, 1] and dispatched[33] in (0, 1) and not any(dispatched[34:])
    assert sum(dispatched) <= 9


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
def test_odd_arrays_compile_no_new_kernels_and_step_as_plain_ones():
    """Actions and states that are not writeable C-contiguous float64 arrays (Fortran-ordered,
    strided, read-only, float32, a list) step the batched core and observe through the kernels
    already compiled for plain arrays, on copies: the same bits as a twin core given plain copies.
    (numba compiles a kernel anew for each layout, writeability and dtype of an argument: tens of
    seconds for the step kernels, at a user's first such call.)"""
    from vapf_env._numba import observation, step

    odd_core, plain_core = _twin_cores("random", 3, {}, "numba", seed=2)
    rng = np.random.default_rng(7)
    kernels = (step.advance, step.finish, observation.observe_followers)

    def odd_forms(a):
        strided = np.zeros((3, 3, 6))
        strided[:, :, ::2] = a
        readonly = a.copy()
        readonly.setflags(write=False)
        return np.asfortranarray(a), strided[:, :, ::2], readonly, a.astype(np.float32), a.tolist()

    compiled = None
    for t in range(12):
        a = rng.uniform(-1.0, 1.0, (3, 3, 3)) * odd_core.config.a_max
        odd = odd_forms(a)[t % 5] if t >= 2 else a
        if t == 6:  # a state built by the user: Fortran-ordered and read-only arrays
            ro = plain_core.state.vel.copy()
            ro.setflags(write=False)
            odd_core.state = plain_core.state.replace(pos=np.asfortranarray(plain_core.state.pos), vel=ro)
        rf, rs = odd_core.step(odd), plain_core.step(np.array(odd, dtype=np.float64))  # (the same values)
        assert np.array_equal(observe_followers(odd_core.state), observe_followers(plain_core.state)), t
        _assert_same_step(odd_core, plain_core, rf, rs, t)
        if t == 1:
            compiled = [len(k.overloads) for k in kernels]
    assert [len(k.overloads) for k in kernels] == compiled


def test_direct_call_type_keys_tell_what_numba_types_apart():
    """vapf_env._numba.direct.type_keys differs wherever numba's typeof does (dtype, ndim, layout,
    writeability, a tuple's length and elements) and plain_f64 accepts only writeable C-contiguous
    float64 ndarrays."""
    pytest.importorskip("numba")
    from vapf_env._numba.direct import plain_f64, type_keys

    a = np.zeros((2, 3))
    ro = a.copy()
    ro.setflags(write=False)
    variants = [a, a.astype(np.float32), np.zeros(6), np.asfortranarray(a), np.zeros((2, 6))[:, ::2], ro,
                (a,), (a, a), 1.0, 1, True, None]
    keys = [type_keys(v) for v in variants]
    assert all(keys[i] != keys[j] for i in range(len(keys)) for j in range(i))
    assert type_keys((a, (np.zeros((5, 1)), 2.0))) == type_keys((np.ones((2, 3)), (np.ones((7, 1)), 3.0)))
    assert plain_f64(a) and plain_f64(np.zeros((1, 3, 3)))
    assert not any(plain_f64(v) for v in (a.astype(np.float32), np.asfortranarray(a), np.zeros((2, 6))[:, ::2], ro,
                                           np.zeros((2, 3), dtype=np.dtype(">f8")), a.view(type("Sub", (np.ndarray,), {}))))


def test_direct_call_without_an_overload_lookup_always_dispatches():
    """Where the compiled overload cannot be looked up (another numba), DirectCall turns itself off:
    every later call goes through the dispatcher, also with the objects validated before."""
    pytest.importorskip("numba")
    from vapf_env._numba import jit
    from vapf_env._numba.direct import DirectCall

    @jit
    def twice(x, out):
        out[0] = 2.0 * x[0]

    class NoLookup:  # the kernel, without typeof_pyval and overloads
        def __call__(self, *args):
            return twice(*args)

    direct = DirectCall(twice)
    x, out = np.ones(1), np.zeros(1)
    for _ in range(3):
        direct((x, out), (x,), True)
    assert direct.dispatched == 1 and direct.active and out[0] == 2.0
    direct.kernel, direct._keys = NoLookup(), None  # the next other kept objects are looked up again, and fail
    other = np.full(1, 3.0)
    direct((other, out), (other,), True)
    assert not direct.active and out[0] == 6.0
    for y in (x, other, x):
        direct((y, out), (y,), True)
        assert out[0] == 2.0 * y[0]
    assert direct.dispatched == 5


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
@pytest.mark.parametrize("leader", ["composite", "composite-paper", "conventional", "rigid", "agent"])
def test_replayed_fused_step_equals_the_full_one_and_falls_back(leader):
    """A fused B = 1 step from the State the last one made, with the same kept inputs, replays that
    step's arguments with the new arrays (StepContext._replay_step, no argument rebuilt). Every step
    equals a twin core's that never replays, bit for bit; any changed input (a float32 or strided
    action, a new goal, formation error or metrics object, a state built by the user, a reset) takes
    the full path."""
    fast, slow = _twin_cores("paper", 1, {"leader": leader}, "numba", seed=3)
    agent = leader == "agent"
    rng = np.random.default_rng(8)
    plain = lambda: rng.uniform(-1.0, 1.0, (1, 3, 3)) * fast.config.a_max  # noqa: E731
    replayed = []
    for t in range(36):
        a = plain()
        if t == 4:
            a = a.astype(np.float32)
        if t == 6:
            a = np.zeros((1, 3, 6))[:, :, ::2] + a[0, 0, 0]
            a = np.lib.stride_tricks.as_strided(np.repeat(a, 2, axis=2), (1, 3, 3), (8 * 18, 8 * 6, 16))
        for core in (fast, slow):
            if t == 9:
                core.goal_pos = core.goal_pos.copy()
            if t == 12:
                core.error = core.error.copy()
            if t == 15:
                core.state = core.state.replace(vel=core.state.vel.copy())
            if t == 26:
                core.reset(seed=4)
        la = rng.uniform(-1.0, 1.0, (1, 3)) * fast.config.a_max if agent else None
        if agent and t == 18:
            la = la.astype(np.float32)
        before = fast._ctx.replayed
        rf, of = fast.step_observe(a, la)
        rs, os_ = slow.step_observe(a, la)
        slow._ctx._replay = None  # the twin: the full path at every step
        assert np.array_equal(of, os_), t
        _assert_same_step(fast, slow, rf, rs, t)
        replayed.append(fast._ctx.replayed - before)
    assert slow._ctx.replayed == 0
    full = [t for t, r in enumerate(replayed) if not r]
    # the first two steps (the second validates what the first left), each changed input, the step
    # after one the dispatcher ran unvouched (the user's state: its new envelopes are validated
    # there; a strided action is given to the kernel as a plain copy, so the next step replays)
    # and after a reset; the rest replays
    feedback = fast._ctx._feedback
    expect = {0, 1, 4, 6, 9, 15, 16, 26, 27} | ({12} if feedback else set()) | ({18} if agent else set())
    assert set(full) == expect, (full, sorted(expect))


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
def test_moving_obstacles_never_replay_a_fused_step():
    """Where obstacles move, the envelopes are new every step: no fused step replays the last one's
    arguments (and each equals the unfused step, test_step_observe_equals_step_then_observe)."""
    core = FormationCore("moving", num_envs=1, backend="numba")
    core.reset(seed=0)
    assert core._obstacles_move
    for _ in range(12):
        core.step_observe(np.zeros((1, 3, 3)))
    assert core._ctx.replayed == 0



def test_gym_env_action_fast_path_equals_the_checked_one(monkeypatch):
    """The Gymnasium env's float32/float64 array actions are checked and scaled in one backend call
    (Backend.scaled_actions); any other action (a list, a huge or non-finite entry) takes the
    checked path. Both give the same steps bit for bit, the reward is numpy's mean of the
    followers' rewards (those of the PettingZoo env), and bad actions raise naming the problem."""
    from vapf_env import gym_env
    from vapf_env.gym_env import FormationEnv

    checked = []  # the steps that took the checked path
    to_accel = gym_env.to_accel
    monkeypatch.setattr(gym_env, "to_accel", lambda a, m: checked.append(a) or to_accel(a, m))
    fast, slow = FormationEnv("paper"), FormationEnv("paper")
    peer = vapf_env.parallel_env("paper")
    for env in (fast, slow, peer):
        env.reset(seed=2)
    rng = np.random.default_rng(6)
    for t in range(60):
        a = rng.uniform(-1.0, 1.0, 9)
        a = a.astype(np.float32) if t % 2 else a
        if t == 7:
            a = np.full(9, 3e6)  # beyond the rescale threshold: both bring it into range
        before = len(checked)
        of, rf, tf, uf, inf = fast.step(a)
        assert len(checked) - before == (t == 7), t
        os_, rs, ts, us, ins = slow.step(a.tolist())  # a list: the checked path
        assert len(checked) - before == 1 + (t == 7), t
        _, rp, _, _, _ = peer.step({f"follower_{i}": a[3 * i:3 * i + 3] for i in range(3)})
        assert np.array_equal(of, os_) and rf == rs and (tf, uf) == (ts, us), t
        assert inf["followers"] == ins["followers"], t
        assert rf == float(np.mean(list(rp.values()))), t
        if tf or uf:
            break
    for bad, match in ((np.array([0.0] * 8 + [np.nan]), "NaN or inf"), (np.zeros(6), "shape"),
                       (np.array([np.inf] + [0.0] * 8, np.float32), "NaN or inf")):
        env = FormationEnv("paper")
        env.reset(seed=0)
        with pytest.raises(ValueError, match=match):
            env.step(bad)


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
def test_region_free_is_recorded_by_the_step_and_changes_no_action():
    """The numba step records State.region_free for the states it builds (the followers its
    influence test placed outside every region, for the config's δ0); the composite expert given a
    state with it returns the actions it returns on the same state without it (``replace``: an
    empty memo), bit for bit, step after step; a free follower is outside every active region; a
    partial reset keeps the other lanes' flags and clears the reset ones'; the numpy backend records
    none."""
    import copy

    from vapf_env.agents import CompositeVAPF

    core = FormationCore("forest", num_envs=12, backend="numba")
    core.reset(seed=4)
    d0 = core.config.gains.delta0
    assert core.state.region_free(d0) is None  # (a reset state: not tested yet)
    pol = CompositeVAPF()
    a_max = core.config.a_max
    seen = np.zeros(2, dtype=bool)
    for t in range(400):
        s = core.state
        free = s.region_free(d0)
        if t:
            assert free is not None and free.dtype == bool and free.shape == s.pos.shape[:2]
            _, delta, _ = laws.clearance(s.pos, s.obstacle_field())
            assert np.all(np.where(s.obstacle_active[:, None, :], delta, np.inf)[free] >= d0)
            seen |= (free.any(), (~free).any())
            assert s.replace().region_free(d0) is None and s.region_free(d0 + 0.5) is None
        twin = copy.deepcopy(pol)
        act = pol(s)
        assert np.array_equal(twin(s.replace()), act)
        core.step(act * a_max)
    assert seen.all()
    before = core.state.region_free(d0).copy()
    mask = np.arange(12) % 3 == 0
    core.reset(mask=mask)
    kept = core.state.region_free(d0)
    assert not kept[mask].any() and np.array_equal(kept[~mask], before[~mask])
    with pytest.raises(ValueError, match="region_free must be a bool array of shape"):
        core.state.remember_region_free(d0, np.ones((12, 2), dtype=bool))
    ref = FormationCore("forest", num_envs=2, backend="numpy")
    ref.reset(seed=4)
    ref.step(np.zeros((2, ref.num_followers, 3)))
    assert ref.state.region_free(d0) is None


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
def test_carried_margins_follow_the_obstacles_and_episodes_the_state_has():
    """The numba step context carries its influence test's margins (geometry.inside_any) only for a
    lane's episode and while its obstacles are the arrays they were taken on: through obstacles
    replaced in a State (the episode ids unchanged), moved onto the followers, enlarged, a partial
    and a full reset, every step's State.region_free equals the pair tests' flags of that state,
    the margins are used (agents certified by them), and the lanes a partial reset left keep theirs."""
    from vapf_env._numba import geometry as ngeometry
    from vapf_env.agents import CompositeVAPF

    b = 32
    core = FormationCore("forest", num_envs=b, backend="numba")
    core.reset(seed=2)
    d0 = core.config.gains.delta0
    pol = CompositeVAPF()
    a_max = core.config.a_max
    carried = 0
    for t in range(260):
        if t == 90:  # the same episodes, obstacles moved onto followers (the fields rebuilt by replace)
            s = core.state
            center = s.obstacle_center.copy()
            k = min(s.num_followers, s.num_obstacles)
            center[:, :k] = s.pos[:, :k]
            core.state = s.replace(obstacle_center=center)
        elif t == 130:  # larger cylinders, the same episodes
            core.state = core.state.replace(obstacle_radius=core.state.obstacle_radius * 3.0)
        elif t == 170:
            core.reset(mask=np.arange(b) % 3 == 1)
        elif t == 215:
            core.reset(seed=9)
        core.step(pol(core.state) * a_max)
        s = core.state
        free, hit = np.empty((b, s.num_followers), dtype=bool), np.empty(b, dtype=bool)
        ngeometry.inside_any(s.pos, s.leader_pos, tuple(s.obstacle_field()), float(d0), hit, free,
                             ngeometry.no_carry(b), (0, b))
        assert np.array_equal(s.region_free(d0), free), t
        margin, _, of = core._ctx._carry
        carried += int(((of == s.episode_id)[:, None] & np.isfinite(margin)).sum())
        if t == 170:  # the lanes not reset kept theirs (StepContext.lanes_reset)
            assert (of == s.episode_id)[np.arange(b) % 3 != 1].all()
    assert carried > 1000, carried


@pytest.mark.skipif("numba" not in vapf_env.backend.available_backends(), reason="numba not installed")
def test_one_lane_arrays_compile_no_new_kernels():
    """A broadcast of one lane is a contiguous read-only view (its dimensions are all of size 1),
    a type of its own for numba: the kernels' broadcast inputs (``vapf_env._numba.exact``) and the
    forest sampler's keep-out discs are writeable copies, so one lane (a single autoreset, B = 1
    with one obstacle) takes the kernels compiled for many."""
    from vapf_env._numba import exact, resets
    from vapf_env._numba import clusters as nclusters

    x = exact(0.5, (1, 1))
    assert x.flags.writeable and x.flags.c_contiguous and x.shape == (1, 1)
    core = FormationCore("forest", num_envs=3)
    core.reset(seed=0)  # three lanes drawn
    compiled = len(resets.sample_cylinders_pcg64.overloads)
    core.reset(mask=np.array([False, True, False]))  # one
    assert len(resets.sample_cylinders_pcg64.overloads) == compiled
    from agents import CompositeVAPF

    pol = CompositeVAPF()
    for scn in ("collinear", "paper"):  # M = 1, then M = 3 at B = 1
        one = FormationCore(scn, num_envs=1)
        one.reset(seed=0)
        for _ in range(3):
            one.step(pol(one.state) * one.config.a_max)
        if scn == "collinear":
            compiled = len(nclusters.cluster_latch.overloads)
    assert len(nclusters.cluster_latch.overloads) == compiled
