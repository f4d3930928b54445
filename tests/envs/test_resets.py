"""The batched resets (issue 18): every built-in scenario's ``lanes`` draws, for each lane, the
layout the scalar ``build(rng)`` draws and leaves the lane's generator in the same state, bit for
bit, whatever the batch; and both equal the layouts recorded from the code before the batched
resets (tests/envs/data/reset_layouts.json, seeds 0-999, two consecutive episodes each)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from vapf_env import layouts
from vapf_env.core import FormationCore
from vapf_env.scenarios import REGISTRY

RECORDED = json.loads((Path(__file__).parent / "data" / "reset_layouts.json").read_text())


def _digest_lane(h, followers, leader, obs, target_row, state) -> None:
    """The recorded digest's update for one episode: obs ``(count, 8)`` = centre, radius, height,
    velocity of the active obstacles; ``target_row`` the lane's TargetPath row; ``state`` the
    generator's state after the draw."""
    for a in (followers, leader, obs):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    for a in target_row:
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    h.update(repr(state).encode())


def _layout_rows(lay: layouts.Layouts, i: int):
    act = lay.active[i]
    obs = np.concatenate([lay.center[i][act], lay.radius[i][act][:, None], lay.height[i][act][:, None],
                          lay.velocity[i][act]], axis=1)
    return lay.followers[i], lay.leader[i], obs, [x[i] for x in lay.target]


def _draw(src, rngs):
    if src.lanes is not None:
        return src.lanes(rngs)
    return layouts.from_scenarios([src.build(r) for r in rngs], src.num_followers, src.max_obstacles)


def _equal(a: layouts.Layouts, b: layouts.Layouts) -> bool:
    return (all(np.array_equal(x, y) for x, y in zip(a[:7], b[:7]))
            and all(np.array_equal(x, y) for x, y in zip(a.target, b.target)))


#: built-ins added after the digests were recorded (their batched draws are held to their scalar
#: builds by the next test)
NEWER = ("forest6", "stop")


def test_every_built_in_is_recorded_or_newer():
    assert sorted(REGISTRY) == sorted(list(RECORDED["digests"]) + list(NEWER))


@pytest.mark.parametrize("name", [n for n in REGISTRY if n not in NEWER])
def test_batched_layouts_equal_the_recorded_ones_of_the_old_code(name):
    src = REGISTRY[name]
    seeds = RECORDED["seeds"]
    rngs = [np.random.default_rng(s) for s in range(seeds)]
    episodes = []
    for _ in range(RECORDED["builds_per_seed"]):
        lay = _draw(src, rngs)
        episodes.append((lay, [r.bit_generator.state for r in rngs]))
    h = hashlib.sha256()
    for i in range(seeds):
        for lay, states in episodes:
            _digest_lane(h, *_layout_rows(lay, i), states[i])
    assert h.hexdigest() == RECORDED["digests"][name]


@pytest.mark.parametrize("name", [n for n, s in REGISTRY.items() if s.lanes is not None])
def test_batched_layouts_equal_the_scalar_builds_and_leave_the_generators_alike(name):
    src = REGISTRY[name]
    seeds = list(range(8)) if name in ("forest", "hexagon9", "forest6") else list(range(60))  # the scalar forest: ~20 ms
    a = [np.random.default_rng(s) for s in seeds]
    b = [np.random.default_rng(s) for s in seeds]
    for _ in range(2):  # the second episode continues each lane's stream
        ref = layouts.from_scenarios([src.build(r) for r in a], src.num_followers, src.max_obstacles)
        assert _equal(src.lanes(b), ref)
        assert all(x.bit_generator.state == y.bit_generator.state for x, y in zip(a, b))


@pytest.mark.parametrize("name", ["forest", "random", "wall"])
def test_a_lane_is_the_same_whatever_the_batch(name):
    src = REGISTRY[name]
    batch = src.lanes([np.random.default_rng(s) for s in (5, 900, 17, 3)])
    for i, s in enumerate((5, 900, 17, 3)):
        alone = src.lanes([np.random.default_rng(s)])
        assert _equal(layouts.Layouts(*[x[i:i + 1] for x in batch[:7]], type(batch.target)(*[x[i:i + 1] for x in batch.target])),
                      alone)


def _random_lanes_with(monkeypatch, seeds, **patch):
    for k, v in patch.items():
        monkeypatch.setattr(layouts, k, v)
    rngs = [np.random.default_rng(s) for s in seeds]
    return REGISTRY["random"].lanes(rngs), [r.bit_generator.state for r in rngs]


def test_undecided_tests_fall_back_to_the_reference_loop(monkeypatch):
    seeds = range(40)
    want, want_states = _random_lanes_with(monkeypatch, seeds)
    calls = []
    import vapf_env.scenarios as scenarios

    real = scenarios._random_cylinders

    def counting(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(scenarios, "_random_cylinders", counting)
    got, states = _random_lanes_with(monkeypatch, seeds, MARGIN=0.5)  # most tests undecided
    assert len(calls) > 10
    assert _equal(got, want) and states == want_states


@pytest.mark.parametrize("patch", [dict(FIRST_BLOCK=1), dict(FIRST_BLOCK=3, LANE_BLOCK=2), dict(LANE_BLOCK=1),
                                   dict(FIRST_BLOCK=1, BLOCK_GROWTH=2), dict(FIRST_BLOCK=2000)])
def test_blocks_of_candidates_and_lanes_change_nothing(monkeypatch, patch):
    seeds = range(50)
    want, want_states = _random_lanes_with(monkeypatch, seeds)
    got, states = _random_lanes_with(monkeypatch, seeds, **patch)
    assert _equal(got, want) and states == want_states


def test_the_python_sampler_equals_the_kernel():
    rngs_a = [np.random.default_rng(s) for s in range(3)]
    rngs_b = [np.random.default_rng(s) for s in range(3)]
    keep = np.broadcast_to(np.array([(0, 0, 2.5), (22.0, 0, 2.5)]), (3, 2, 3))
    args = (np.full(3, 8), np.full(3, 3.5), np.full(3, 19.0), 4.0, keep, 5.0)
    a = layouts.sample_cylinders(rngs_a, *args, reference=None, use_numba=True)
    b = layouts.sample_cylinders(rngs_b, *args, reference=None, use_numba=False)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert [r.bit_generator.state for r in rngs_a] == [r.bit_generator.state for r in rngs_b]


def test_core_resets_use_the_lanes_and_check_the_obstacle_slots():
    core = FormationCore("forest", num_envs=3)
    core.reset(seed=4)
    rngs = [np.random.default_rng(4 + i) for i in range(3)]
    lay = REGISTRY["forest"].lanes(rngs)
    assert np.array_equal(core.state.obstacle_center, lay.center)
    assert np.array_equal(core.state.pos, lay.followers)
    wide = FormationCore("forest", num_envs=2, max_obstacles=12)
    wide.reset(seed=4)
    assert np.array_equal(wide.state.obstacle_center[:, :8], lay.center[:2])
    assert not wide.state.obstacle_active[:, 8:].any()
    with pytest.raises(ValueError, match="more than max_obstacles=2"):
        FormationCore("forest", num_envs=2, max_obstacles=2).reset(seed=0)


def test_a_partial_reset_keeps_the_obstacle_motion_flags_right():
    """After a reset of some lanes only the new lanes' obstacles are checked for motion, where all
    stood still before: a moving lane makes the batch move, and a full reset rechecks all."""
    core = FormationCore("forest", num_envs=4)
    core.reset(seed=0)
    assert not core._obstacles_move and not core._obstacles_rise
    core.reset(mask=np.array([True, False, False, True]))
    assert not core._obstacles_move
    from vapf_env.scenarios import ScenarioSource

    still, moving = REGISTRY["collinear"].fixed, REGISTRY["moving"].fixed
    flip = {"moving": False}
    src = ScenarioSource("flip", lambda rng: moving if flip["moving"] else still, 3, 3, True)
    core = FormationCore(src, num_envs=3)
    core.reset(seed=0)
    assert not core._obstacles_move
    flip["moving"] = True
    core.reset(mask=np.array([False, True, False]))  # one lane now has moving cylinders
    assert core._obstacles_move and not core._obstacles_rise
    flip["moving"] = False
    core.reset()
    assert not core._obstacles_move


def test_corridor_has_slots_for_its_longest_rows():
    """Two rows of up to ceil(9 / 0.8) + 1 columns: 26 (seed 1131's 9th episode has them; 24 slots
    raised AssertionError there)."""
    rng = np.random.default_rng(1131)
    for _ in range(8):
        REGISTRY["corridor"].build(rng)
    assert len(REGISTRY["corridor"].build(rng).obstacles) == 26 == REGISTRY["corridor"].max_obstacles


def _saturation_tests():
    """The saturation test in Python and, where numba is installed, compiled."""
    out = [layouts._box_saturated]
    try:
        from vapf_env._numba.resets import box_saturated
        out.append(box_saturated)
    except ImportError:
        pass
    return out


@pytest.mark.parametrize("saturated", _saturation_tests())
def test_the_saturation_test_proves_only_covered_boxes(saturated):
    cells = np.empty((4 * layouts.SATURATION_DEPTH + 4, 5))
    below = 1.0 - layouts.MARGIN

    def sat(discs, box=(0.0, 4.0, 0.0, 2.0), r_min=0.0):
        d = np.array(discs, dtype=float).reshape(-1, 3)
        return saturated(*box, d[:, 0].copy(), d[:, 1].copy(), d[:, 2].copy(), len(d), r_min, below, cells)

    assert sat([(2, 1, 2.3)])  # one disc over the whole box (corner distance 2.236)
    assert not sat([(2, 1, 2.2)])  # the corners stick out
    assert sat([(2, 1, 2.2)], r_min=0.05)  # ... but not for a candidate of radius 0.05 or more
    assert sat([(1, 1, 1.5), (3, 1, 1.5)])  # two overlapping discs, the lens inside the box
    assert not sat([(1, 1, 1.2), (3, 1, 1.2)])  # a gap between them at the box's edges
    assert not sat([(2, 1, np.nan)]) and not sat([(2, 1, 9.0)], box=(0.0, np.nan, 0.0, 2.0))
    assert not sat(np.empty((0, 3)))
    # random disc sets: where it says covered, no point of the box is outside every disc
    rng = np.random.default_rng(0)
    proved = 0
    for _ in range(300):
        m = int(rng.integers(1, 7))
        d = np.column_stack([rng.uniform(-1, 5, m), rng.uniform(-1, 3, m), rng.uniform(0.5, 3.0, m)])
        if not sat(d):
            continue
        proved += 1
        p = rng.uniform((0, 0), (4, 2), (4000, 2))
        p = np.vstack([p, [(0, 0), (4, 0), (0, 2), (4, 2)]])
        d2 = ((p[:, None, :] - d[None, :, :2]) ** 2).sum(-1)
        assert (d2 < d[None, :, 2] ** 2 * below).any(axis=1).all()
    assert proved > 20


def _next_draws(rng):
    """What a copy of ``rng`` draws next: doubles, then a 32-bit word (a buffered half-word first)."""
    import copy

    r = copy.deepcopy(rng)
    return r.random(3).tolist(), int(r.integers(0, 2**31, dtype=np.uint32)), int(r.integers(0, 2**31, dtype=np.uint32))


def test_saturated_lanes_skip_their_tries_and_leave_the_generators_as_the_loop_does(monkeypatch):
    """A forest lane whose box is covered ends saturated: the sampler skips its generator over the
    remaining tries (PCG64's advance, keeping a buffered 32-bit half-word; other bit generators
    draw them), and the layout and generator equal the scalar loop's, on both sampler paths."""
    import vapf_env.scenarios as scenarios

    skipped = []
    real = layouts._skip_doubles
    monkeypatch.setattr(layouts, "_skip_doubles", lambda rng, n, saved: (skipped.append(n), real(rng, n, saved)))

    def make():
        rngs = [np.random.default_rng(s) for s in range(24)] + [np.random.Generator(np.random.MT19937(s)) for s in (1, 2)]
        for r in rngs[::2]:
            r.integers(0, 2**31, dtype=np.uint32)  # a buffered half-word in the state
        return rngs

    keep = np.broadcast_to(np.array(scenarios.FOREST_KEEP_OUT, dtype=float), (26, 2, 3))
    args = (np.full(26, 8), np.full(26, scenarios.FOREST_X_RANGE[0]), np.full(26, scenarios.FOREST_X_RANGE[1]),
            scenarios.FOREST_HALF_WIDTH, keep, scenarios.FOREST_MIN_GAP)
    ref_rngs = make()
    want = [scenarios._forest_cylinders(r) for r in ref_rngs]
    for use_numba in (True, False):
        skipped.clear()
        rngs = make()
        acc, nacc = layouts.sample_cylinders(rngs, *args, reference=None, r_range=scenarios.FOREST_RADIUS,
                                             h_range=scenarios.FOREST_HEIGHT, max_tries=scenarios.FOREST_TRIES,
                                             first_block=scenarios.FOREST_FIRST_BLOCK, use_numba=use_numba)
        assert [acc[i, :nacc[i]].tolist() for i in range(26)] == [[list(c) for c in w] for w in want]
        assert [_next_draws(r) for r in rngs] == [_next_draws(r) for r in ref_rngs]
        assert len(skipped) >= 10 and all(n > 0 for n in skipped)  # most lanes saturate


def _pcg64_kernels():
    return pytest.importorskip("vapf_env._numba.resets")


@pytest.mark.parametrize("seed", [0, 1, 2**63 + 5, 12345678901234567890])
def test_the_kernels_pcg64_draws_and_jumps_as_numpy(seed):
    """The PCG64 of the sampler's kernel (numpy's pcg64.h: 128-bit LCG, XSL-RR output, one step per
    double) draws what ``Generator.random`` draws, and jumps as ``PCG64.advance``."""
    resets = _pcg64_kernels()
    rng = np.random.default_rng(seed)
    rng.random(3)
    st = np.array(layouts._pcg64_words(rng.bit_generator.state), dtype=np.uint64)
    out = np.empty(5000)
    resets.pcg64_doubles(st, out)
    assert np.array_equal(out, rng.random(5000))
    for delta in (0, 1, 7, 8000, 2**40 + 3):
        resets.pcg64_advance(st, delta)
        rng.bit_generator.advance(delta)
        assert layouts._pcg64_words(rng.bit_generator.state) == tuple(int(w) for w in st)
    resets.pcg64_doubles(st, out[:10])
    assert np.array_equal(out[:10], rng.random(10))


@pytest.mark.parametrize("name", ["forest", "random", "hexagon9"])
def test_the_pcg64_sampler_equals_the_block_sampler(monkeypatch, name):
    """The kernel that draws from each lane's PCG64 itself gives the layouts and leaves the
    generators (a buffered 32-bit half-word included) as the block sampler, over two episodes."""
    _pcg64_kernels()
    src = REGISTRY[name]

    def lanes(kernels):
        monkeypatch.setattr(layouts, "_kernels", kernels)
        rngs = [np.random.default_rng(s) for s in range(40)]
        for r in rngs[::3]:
            r.integers(0, 2**31, dtype=np.uint32)
        out = [src.lanes(rngs), src.lanes(rngs)]
        return out, [_next_draws(r) for r in rngs]

    real = layouts._kernels
    want, want_next = lanes(lambda use_numba: (real(use_numba)[0], None))
    got, got_next = lanes(real)
    assert all(_equal(a, b) for a, b in zip(got, want)) and got_next == want_next
