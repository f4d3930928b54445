"""Rollout, correspondence and latch tests of the APF experts, and their one source of gains.

Behaviour the design asks for (docs/design.md) that the tuned defaults do not (yet) achieve is marked
``xfail(strict=True)`` with the measured reason, so that a fix shows up as XPASS.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import CompositePaperVAPF, CompositeVAPF, ConventionalAPF, LeaderFollower
from vapf_env import laws
from vapf_env.metrics import formation_radius
from vapf_env.config import Gains
from vapf_env.core import FormationCore
from vapf_env.scenarios import Obstacle, Scenario, TargetSpec
from train.eval import rollout


def _rollout(cls, scenario, seeds):
    res, _ = rollout(scenario, cls(), seeds)
    return res


# ----------------------------------------------------------------------------- rollouts
FIXED_OK = ["paper", "collinear", "moving"]


@pytest.mark.parametrize("scenario", FIXED_OK)
def test_composite_clean_on_fixed_scenarios(scenario):
    (r,) = _rollout(CompositeVAPF, scenario, [0])
    assert r["collisions"] == 0
    assert r["local_minima"] == 0
    assert r["success"]
    assert math.isfinite(r["separation_variation"])


def test_composite_clean_on_gap():
    (r,) = _rollout(CompositeVAPF, "gap", [0])
    assert r["collisions"] == 0 and r["local_minima"] == 0 and r["success"]


def test_composite_forest_cheap():
    res = _rollout(CompositeVAPF, "forest", list(range(8)))
    assert sum(r["collisions"] for r in res) == 0
    assert sum(r["local_minima"] for r in res) == 0
    assert np.mean([r["success"] for r in res]) >= 0.95


@pytest.mark.slow
def test_composite_issue_episode_set():
    """Issue 3's set: one episode each of paper, collinear, gap, moving and hexagon9, and 50
    forest seeds: 0 collisions and 0 local minima everywhere, success on >= 95 % of all episodes
    (all 55 succeed since the formation error is scored at the law's equilibrium radius)."""
    res = _rollout(CompositeVAPF, "forest", list(range(50)))
    assert np.mean([r["success"] for r in res]) >= 0.95
    for scenario in ("paper", "collinear", "gap", "moving", "hexagon9"):
        res += _rollout(CompositeVAPF, scenario, [0])
    assert len(res) == 55
    assert sum(r["collisions"] for r in res) == 0
    assert sum(r["local_minima"] for r in res) == 0
    assert np.mean([r["success"] for r in res]) >= 0.95
    assert all(math.isfinite(r["separation_variation"]) for r in res)


@pytest.mark.slow
def test_composite_hexagon9():
    res = _rollout(CompositeVAPF, "hexagon9", list(range(6)))
    assert sum(r["collisions"] for r in res) == 0
    assert sum(r["local_minima"] for r in res) == 0
    # scored against the template at the 9-drone equilibrium radius (1.381 r_a) the formation re-forms:
    # 5 of seeds 0-5 succeed (0-19: 19 of 20, on 0.6 seed 5 and on 0.5 seed 12 ending at the 35 s horizon
    # out of formation; scored at r_a none could, E ~ 0.4 m at rest)
    assert sum(r["success"] for r in res) >= 5


def test_hexagon9_at_rest_is_scored_against_its_equilibrium():
    """The 9-drone Coulomb equilibrium sits well outside r_a (scored against the template at r_a the
    formation at rest is far from formed); against the template at the law's equilibrium radius
    (EnvConfig.formation_radius, the default) it is formed."""
    s9 = _hex_start()
    scn = Scenario(followers=s9.followers, leader=s9.leader, target=TargetSpec(kind="static", start=s9.leader),
                   horizon=20.0, floor=False, name="hex_free")
    errors = {}
    for radius in ("r_a", "equilibrium"):
        core = FormationCore(scn, num_envs=1, leader="composite", formation_radius=radius)
        core.reset(seed=0)
        ex = CompositeVAPF()
        for _ in range(2000):  # 40 s (it has settled: 0.0399 m, 0.0354 m after 100 s)
            res = core.step(ex(core.state) * core.config.a_max)
        radii = np.linalg.norm(core.state.pos[0] - core.state.leader_pos[0], axis=1)
        assert np.all(radii > 1.25)
        errors[radius] = res.formation_error[0]
    assert errors["r_a"] > core.config.formation_tol
    assert errors["equilibrium"] < 0.05


def _hex_start():
    from vapf_env.scenarios import REGISTRY

    return REGISTRY["hexagon9"].build(np.random.default_rng(0))


@pytest.mark.parametrize("scenario", ["collinear", "gap"])
def test_conventional_gets_trapped(scenario):
    (r,) = _rollout(ConventionalAPF, scenario, [0])
    assert r["local_minima"] >= 1
    assert r["collisions"] == 0  # trapped, not a strawman that crashes


@pytest.mark.parametrize("scenario", ["paper", "collinear"])
def test_leader_follower_clean(scenario):
    (r,) = _rollout(LeaderFollower, scenario, [0])
    assert r["local_minima"] == 0
    assert r["collisions"] == 0


def test_leader_follower_forest():
    seeds = list(range(8))
    lf = _rollout(LeaderFollower, "forest", seeds)
    co = _rollout(CompositeVAPF, "forest", seeds)
    assert sum(r["local_minima"] for r in lf) == 0
    assert sum(r["collisions"] for r in lf) == 0
    assert np.mean([r["path_length"] for r in lf]) > np.mean([r["path_length"] for r in co])


@pytest.mark.slow
def test_leader_follower_forest_50_seeds():
    lf = _rollout(LeaderFollower, "forest", list(range(50)))
    co = _rollout(CompositeVAPF, "forest", list(range(50)))
    assert sum(r["local_minima"] for r in lf) == 0
    assert sum(r["collisions"] for r in lf) == 0
    assert np.mean([r["path_length"] for r in lf]) > np.mean([r["path_length"] for r in co])


def test_undamped_sense_frees_the_rigid_leader():
    """Forest seed 30: with the paper's literal sense rule (t·F_des > 0) the rigid leader, cruising
    faster than k_t·d/k_m so that its damping outweighs its pull, picks the sense that leads back
    and is then held between two cylinders; picking it from the undamped pull F_a does not."""
    (literal,), _ = rollout("forest", LeaderFollower(Gains(undamped_sense=False)), [30], undamped_sense=False)
    (fixed,) = _rollout(LeaderFollower, "forest", [30])
    assert literal["local_minima"] >= 1 and not literal["success"]
    assert fixed["local_minima"] == 0 and fixed["collisions"] == 0 and fixed["success"]


# ----------------------------------------------------------------------------- reference
def _sub(a, b):
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _nrm(a):
    return math.sqrt(_dot(a, a))


def ref_composite(pos, vel, lpos, lvel, obstacles, latch_in, g: Gains, *, r_drone, floor, floor_length,
                  envelope="ellipsoid", min_speed=0.05, keep_vertical=False):
    """One drone at a time, plain Python: returns (μ per drone, latch per drone and obstacle).
    ``keep_vertical``: the composite law's kept vertical senses (False: the paper's law)."""
    n_drones = len(pos)
    mus, latches = [], []
    for n in range(n_drones):
        p, v = pos[n], vel[n]
        rel = _sub(p, lpos)
        sq = _dot(rel, rel)
        f = [-g.k_s * rel[k] * (sq - g.r_a ** 2) for k in range(3)]
        fa = _nrm(f)
        if fa > g.attraction_max:  # the attraction's norm cap
            f = [x * g.attraction_max / fa for x in f]
        for i in range(n_drones):
            if i == n:
                continue
            dd = _sub(p, pos[i])
            r3 = _dot(dd, dd) ** 1.5
            for k in range(3):
                f[k] += g.k_r * dd[k] / r3
        lean = list(f) if g.undamped_sense else None  # the sense-picking force: F_na + F_rn
        for k in range(3):
            f[k] += -g.k_v * (v[k] - lvel[k])
        lean = lean if lean is not None else f
        # travel direction
        if _nrm(v) < min_speed:
            phi = math.atan2(f[1], f[0])
        else:
            phi = math.atan2(v[1], v[0])
        ux, uy = math.cos(phi), math.sin(phi)
        mu = list(f)
        row = []
        fmag = _nrm(f)
        for j, (c, r, h, active) in enumerate(obstacles):
            ri, hi = r + r_drone, h / 2 + r_drone
            if envelope == "ellipsoid":
                a, b = math.sqrt(1.5) * ri, math.sqrt(3.0) * hi
            else:
                a = b = math.sqrt(ri * ri + hi * hi)
            under = (c[2] - b) > 2 * r_drone if floor else True
            d = _sub(p, c)
            rho = math.sqrt((d[0] ** 2 + d[1] ** 2) / a ** 2 + d[2] ** 2 / b ** 2)
            delta = max(rho - 1.0, 1e-3)
            inside = active and delta < g.delta0
            if not inside:
                row.append(laws.LATCH_NONE)
                continue
            grad = [d[0] / a ** 2, d[1] / a ** 2, d[2] / b ** 2]
            gn = _nrm(grad)
            nhat = [x / gn for x in grad]
            rep = g.k_o * (1 / delta - 1 / g.delta0) / delta ** 2
            v_n = _dot(v, nhat)
            if v_n < 0:  # approach damping
                rep -= g.k_n * v_n
            # tangents
            hn = math.hypot(d[0], d[1])
            th = [-d[1] / hn, d[0] / hn, 0.0]
            sigma = d[0] * ux + d[1] * uy
            hh, vz = (a / b) * d[2], -(b / a) * sigma
            tn = math.hypot(hh, vz)
            tv = [hh * ux / tn, hh * uy / tn, vz / tn]
            code = latch_in[n][j]
            if code == laws.LATCH_NONE:  # entry: choose plane and sense
                offset = abs(d[0] * uy - d[1] * ux)
                c_h = a - offset
                c_v = b - abs(d[2]) if under else b - d[2]
                if c_h <= c_v:
                    code = laws.LATCH_H_NEG if _dot(th, lean) < 0 else laws.LATCH_H_POS
                else:
                    code = laws.LATCH_V_NEG if (_dot(tv, lean) < 0 and under) else laws.LATCH_V_POS
            row.append(code)
            t = th if code in (laws.LATCH_H_POS, laws.LATCH_H_NEG) else tv
            sign = -1.0 if code in (laws.LATCH_H_NEG, laws.LATCH_V_NEG) else 1.0
            if keep_vertical and code in (laws.LATCH_V_POS, laws.LATCH_V_NEG):
                sign = -1.0 if (code == laws.LATCH_V_NEG and under) else 1.0
                if sigma > 0 and d[0] * f[0] + d[1] * f[1] < 0:  # turned back before the axis: keep the sense
                    sign = -sign
            rot = fmag * g.delta0 ** 2 * (1 / delta - 1 / g.delta0) if _dot(d, f) < 0 else 0.0
            for k in range(3):
                mu[k] += rep * nhat[k] + rot * sign * t[k]
        if floor:
            df = max((p[2] - r_drone) / floor_length, 1e-3)
            if df < g.delta0:
                mu[2] += g.k_o * (1 / df - 1 / g.delta0) / df ** 2
        mus.append(mu)
        latches.append(row)
    return mus, latches


def _make_state(pos, vel, lpos, lvel, obstacles, floor=True):
    """A State of B = len(pos) lanes built from explicit arrays (obstacles shared by all lanes)."""
    b, n = len(pos), len(pos[0])
    scn = Scenario(followers=[[0.0, 3.0 * i, 1.5] for i in range(n)], target=TargetSpec(start=(5.0, 0.0, 1.5)),
                   obstacles=tuple(Obstacle(center=c, radius=r, height=h) for c, r, h, _ in obstacles),
                   floor=floor)
    core = FormationCore(scn, num_envs=b)
    core.reset(seed=0)
    return core.state.replace(pos=np.array(pos, float), vel=np.array(vel, float),
                              leader_pos=np.array(lpos, float), leader_vel=np.array(lvel, float))


def _random_lane(rng, obstacles, n=3):
    """Followers near obstacles at normalised radius ρ in [0.6, 2.6] (inside and outside δ0 = 1)."""
    pos = []
    for _ in range(n):
        c, r, h, _ = obstacles[rng.integers(len(obstacles))]
        a = math.sqrt(1.5) * (r + 0.1)
        b = math.sqrt(3.0) * (h / 2 + 0.1)
        rho = rng.uniform(0.6, 2.6)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        pos.append([c[0] + rho * a * u[0], c[1] + rho * a * u[1], max(0.3, c[2] + rho * b * u[2] * 0.5)])
    vel = rng.normal(scale=1.0, size=(n, 3))
    vel[rng.random(n) < 0.3] *= 0.01  # slow drones: F_des gives the travel direction
    lpos = np.mean(pos, axis=0) + rng.normal(scale=0.5, size=3)
    lvel = rng.normal(scale=0.5, size=3)
    return pos, vel.tolist(), lpos.tolist(), lvel.tolist()


OBSTACLES = [((6.0, 0.0, 1.5), 0.5, 3.0, True),   # tall: horizontal vortex, under not allowed
             ((3.0, 2.0, 2.5), 0.4, 0.6, True),   # short, high: vertical vortex, under allowed
             ((8.0, -2.0, 0.8), 0.6, 1.6, True)]  # paper-like


def _compare(state, latch_in, obstacles, gains=None, cls=CompositePaperVAPF):
    if gains is not None:  # the env's gains, which the expert takes (one source of truth)
        state = state.replace(config=state.config.replace(gains=gains))
    expert = cls()
    b, n, m = state.pos.shape[0], state.pos.shape[1], state.num_obstacles
    expert._latch = np.array(latch_in, dtype=np.int8).reshape(b, n, m)
    expert._episode = state.episode_id.copy()
    mu = expert.follower_accel(state)
    c = state.config
    codes = set()
    for lane in range(b):
        ref_mu, ref_latch = ref_composite(state.pos[lane].tolist(), state.vel[lane].tolist(),
                                          state.leader_pos[lane].tolist(), state.leader_vel[lane].tolist(),
                                          obstacles, latch_in[lane], expert.gains_for(state), r_drone=c.r_drone,
                                          floor=c.floor, floor_length=c.floor_length,
                                          keep_vertical=laws.law_options(cls.leader_mode)[0])
        np.testing.assert_allclose(mu[lane], np.array(ref_mu), rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(expert.latch[lane], np.array(ref_latch))
        codes |= set(np.array(ref_latch).ravel().tolist())
    return codes, mu


@pytest.mark.parametrize("cls", [CompositePaperVAPF])
@pytest.mark.parametrize("undamped_sense", [True, False])
def test_correspondence_random_states(undamped_sense, cls):
    rng = np.random.default_rng(7)
    lanes = [_random_lane(rng, OBSTACLES) for _ in range(64)]
    state = _make_state(*map(list, zip(*lanes)), obstacles=OBSTACLES)
    zero = [[[0] * 3 for _ in range(3)] for _ in range(64)]
    codes, _ = _compare(state, zero, OBSTACLES, Gains(undamped_sense=undamped_sense), cls)
    # every branch is exercised: outside, both planes and both senses
    assert codes >= {laws.LATCH_NONE, laws.LATCH_H_POS, laws.LATCH_H_NEG, laws.LATCH_V_POS, laws.LATCH_V_NEG}
    # a pre-set latch is kept while inside and cleared outside
    held = rng.integers(1, 5, size=(64, 3, 3)).tolist()
    _compare(state, held, OBSTACLES, Gains(undamped_sense=undamped_sense), cls)
    # normalised output: clip to a_max, norm <= 1
    act = CompositeVAPF()(state)
    assert act.shape == (64, 3, 3) and act.dtype == np.float64
    assert np.all(np.linalg.norm(act, axis=2) <= 1 + 1e-12)


def test_correspondence_tie_breaks():
    # followers and leader on the x axis, at rest: F_des is exactly along x, so t·F_des == 0
    # in front of an obstacle on the axis. Horizontal tie -> counter-clockwise, vertical -> over.
    tall = ((6.0, 0.0, 1.5), 0.5, 3.0, True)   # a < b: horizontal
    flat = ((6.0, 0.0, 1.5), 1.0, 0.4, True)   # a > b: vertical
    pos = [[5.0, 0.0, 1.5], [-1.5, 0.0, 1.5], [-3.0, 0.0, 1.5]]
    zeros = [[0.0] * 3] * 3
    for obst, want in ((tall, laws.LATCH_H_POS), (flat, laws.LATCH_V_POS)):
        x0 = obst[0][0] - (1.0 if obst is tall else 1.5)
        p = [[x0, 0.0, 1.5]] + pos[1:]
        state = _make_state([p], [zeros], [[0.0, 0.0, 1.5]], [[0.0, 0.0, 0.0]], obstacles=[obst])
        codes, _ = _compare(state, [[[0], [0], [0]]], [obst])
        expert = CompositePaperVAPF()
        expert(state)
        assert expert.latch[0, 0, 0] == want


@pytest.mark.parametrize("undamped_sense", [True, False])
def test_kept_vertical_senses_correspond_to_the_reference(undamped_sense):
    """The avoidance law with the composite's kept vertical senses, on held latches, against the plain
    reference with ``keep_vertical``."""
    rng = np.random.default_rng(11)
    lanes = [_random_lane(rng, OBSTACLES) for _ in range(64)]
    state = _make_state(*map(list, zip(*lanes)), obstacles=OBSTACLES)
    g = Gains(undamped_sense=undamped_sense)
    held = rng.integers(1, 5, size=(64, 3, 3))
    c = state.config
    f_des, lean = laws.follower_force(state.pos, state.vel, state.leader_pos, state.leader_vel, g, with_lean=True)
    mu, _, _ = laws.avoidance(state.pos, state.vel, f_des, state.obstacle_field(), held.astype(np.int8), g,
                              floor=c.floor, r_drone=c.r_drone, floor_length=c.floor_length, min_speed=c.stall_speed,
                              lean=lean if undamped_sense else None, keep_vertical=True)
    flips = 0
    for lane in range(64):
        args = (state.pos[lane].tolist(), state.vel[lane].tolist(), state.leader_pos[lane].tolist(),
                state.leader_vel[lane].tolist(), OBSTACLES, held[lane].tolist(), g)
        kw = dict(r_drone=c.r_drone, floor=c.floor, floor_length=c.floor_length)
        ref_mu, _ = ref_composite(*args, keep_vertical=True, **kw)
        np.testing.assert_allclose(mu[lane], np.array(ref_mu), rtol=1e-9, atol=1e-9)
        flips += not np.allclose(ref_composite(*args, **kw)[0], ref_mu)
    assert flips > 0  # some held vertical sense was kept against the paper's tangent


# ----------------------------------------------------------------------------- latch
@pytest.mark.parametrize("cls", [CompositePaperVAPF, CompositeVAPF])
def test_latch_held_on_trajectory(cls):
    """The paper's latch is set exactly while inside a region and held there; the composite's (its
    cluster memory) is set wherever the drone is inside, changes there at most once (a follower that
    decided before the leader takes the leader's side), and may outlast the region (the leave rule)."""
    core = FormationCore("collinear", num_envs=1, leader=cls.leader_mode)
    core.reset(seed=0)
    expert = cls()
    field_inside, codes = [], []
    for _ in range(400):
        s = core.state
        a = expert(s)
        _, delta, _ = laws.clearance(s.pos, s.obstacle_field())
        field_inside.append((delta < s.config.gains.delta0) & s.obstacle_active[:, None, :])
        codes.append(expert.latch.copy())
        res = core.step(a * s.config.a_max)
        if res.terminated[0] or res.truncated[0]:
            break
    inside = np.stack(field_inside)[:, 0]  # (T, N, M)
    latch = np.stack(codes)[:, 0]
    if cls is CompositePaperVAPF:
        np.testing.assert_array_equal(latch == 0, ~inside)
    else:
        assert (latch[inside] != 0).all()
    visits = 0
    for n in range(inside.shape[1]):
        for j in range(inside.shape[2]):
            k = 0
            while k < len(inside):
                if inside[k, n, j]:
                    e = k
                    while e < len(inside) and inside[e, n, j]:
                        e += 1
                    run = latch[k:e, n, j]
                    # the composite's follower may switch once from its own side to the leader's
                    changes = int((run[1:] != run[:-1]).sum())
                    assert changes <= (0 if cls is CompositePaperVAPF else 1), "latch changed inside the region"
                    visits += e - k > 10
                    k = e
                else:
                    k += 1
    assert visits >= 1


@pytest.mark.parametrize("cls", [CompositePaperVAPF, CompositeVAPF])
def test_latch_per_lane_reset_and_idempotent(cls):
    core = FormationCore("collinear", num_envs=2, leader=cls.leader_mode)
    core.reset(seed=0)
    expert = cls()
    for _ in range(150):  # until the followers are inside the obstacle's region
        a = expert(core.state)
        core.step(a * core.config.a_max)
    assert (expert.latch != 0).any()
    s = core.state
    first = expert(s).copy()
    np.testing.assert_array_equal(expert(s), first)  # twice on the same state: same result
    # a stale latch in lane 1 is cleared when that lane is reset mid-batch
    expert._latch[:] = np.where(expert._latch != 0, laws.LATCH_V_NEG, 0)
    stale0 = expert._latch[0].copy()
    core.reset(mask=np.array([False, True]))
    expert(core.state)
    fresh = cls()
    fresh(core.state.replace(pos=core.state.pos[1:], vel=core.state.vel[1:]) if False else core.state)
    np.testing.assert_array_equal(expert.latch[1], fresh.latch[1])
    kept = stale0 != 0
    if cls is CompositePaperVAPF:  # (the composite's followers take the leader's side again)
        assert np.all(expert.latch[0][kept & (expert.latch[0] != 0)] == laws.LATCH_V_NEG)
    # re-allocated when the shapes change
    core3 = FormationCore("gap", num_envs=3)
    core3.reset(seed=1)
    assert expert(core3.state).shape == (3, 3, 3)
    assert expert.latch.shape == (3, 3, 2)
    expert.reset()
    assert expert.latch is None


# ----------------------------------------------------------------------------- API
def test_api_parallel_env_and_leader_agent():
    import vapf_env

    for cls in (CompositeVAPF, ConventionalAPF, LeaderFollower):
        expert = cls()
        assert expert.leader_mode in ("composite", "conventional", "rigid")
        env = vapf_env.parallel_env("paper", leader=expert.leader_mode)
        env.reset(seed=0)
        for _ in range(5):
            acts = expert.actions(env)
            assert set(acts) == set(env.agents)
            assert all(v.dtype == np.float32 and v.shape == (3,) for v in acts.values())
            env.step(acts)
        env = vapf_env.parallel_env("paper", leader="agent")
        env.reset(seed=0)
        acts = expert.actions(env)
        assert "leader" in acts
        fol, lead = expert.act(env.core.state)
        assert fol.shape == (1, 3, 3) and lead.shape == (1, 3)
        assert np.all(np.linalg.norm(lead, axis=1) <= 1 + 1e-12)


def test_leader_follower_slots():
    core = FormationCore("paper", num_envs=2, leader="rigid")
    core.reset(seed=0)
    lf = LeaderFollower()
    lf(core.state)
    slots = lf.slots
    assert slots.shape == (2, 3, 3)
    # the scored template: the law's equilibrium radius (1.1439 r_a for N = 3)
    np.testing.assert_allclose(np.linalg.norm(slots, axis=2), formation_radius(3, core.config))
    assert formation_radius(3, core.config) == pytest.approx(1.1439, abs=1e-4)
    np.testing.assert_allclose(slots[..., 2], 0.0)
    # nearest matching: no other assignment of the same polygon is closer
    rel = core.state.pos[0] - core.state.leader_pos[0]
    best = ((rel - slots[0]) ** 2).sum()
    import itertools
    for perm in itertools.permutations(range(3)):
        assert best <= ((rel - slots[0][list(perm)]) ** 2).sum() + 1e-12
    # slots stay fixed during the episode
    core.step(lf(core.state) * 6)
    np.testing.assert_array_equal(lf.slots, slots)


# ----------------------------------------------------------------------------- one source of gains
def test_env_gain_overrides_reach_the_followers_and_explicit_gains_must_agree():
    """Gains have one source of truth: an expert built without gains acts with its env's, so an env
    override of k_o, δ0 or k_v changes the followers' accelerations; explicit gains that differ
    from the env's raise, naming the fields."""
    from helpers import moved_core

    state = moved_core("forest", seeds=(0, 1, 2), steps=250).state
    _, delta, _ = laws.clearance(state.pos, state.obstacle_field())
    assert (np.where(state.obstacle_active[:, None, :], delta, np.inf) < 1.0).any()  # k_o and δ0 act
    base = CompositeVAPF().follower_accel(state)
    for change in (dict(k_o=20.0), dict(delta0=1.0), dict(k_v=1.0), dict(k_o=20.0, delta0=1.0, k_v=1.0)):
        env = state.replace(config=state.config.replace(gains=state.config.gains.replace(**change)))
        mu = CompositeVAPF().follower_accel(env)
        assert np.abs(mu - base).max() > 1e-3, change
        # explicit gains equal to the env's are the same thing, bit for bit
        np.testing.assert_array_equal(CompositeVAPF(env.config.gains).follower_accel(env), mu)
        for cls in (CompositeVAPF, ConventionalAPF, LeaderFollower):
            with pytest.raises(ValueError, match="|".join(f"{k}={v!r} \\(env" for k, v in change.items())):
                cls(env.config.gains)(state)
    with pytest.raises(ValueError, match=r"k_o=20\.0 \(env 5\.0\), delta0=1\.0 \(env 1\.5\)"):
        CompositeVAPF(Gains(k_o=20.0, delta0=1.0)).follower_accel(state)
    assert repr(CompositeVAPF()) == "CompositeVAPF()"


def test_env_gain_override_reaches_leader_and_followers_in_a_rollout():
    """A gain sweep's point on ``paper``: k_o = 20, δ0 = 1 set on the env alone gave 28.06 m / 0.740 m
    in v0.1-lab (only the leader saw it); with the expert taking the env's gains, 26.79 m / 0.439 m
    (as setting both did there), scored as there (the template at r_a)."""
    (rec,), _ = rollout("paper", CompositePaperVAPF(), [0], k_o=20.0, delta0=1.0,  # (the law of v0.1-lab)
                        formation_radius="r_a")
    assert round(rec["path_length"], 2) == 26.79 and round(rec["formation_error_mean"], 3) == 0.439
    with pytest.raises(ValueError, match="k_o"):
        rollout("paper", CompositeVAPF(Gains()), [0], k_o=20.0)
    import vapf_env
    from vapf_env.wrappers import ResidualParallelEnv

    with pytest.raises(ValueError, match="k_o"):
        ResidualParallelEnv(vapf_env.parallel_env("paper", k_o=20.0), CompositeVAPF(Gains()))


@pytest.mark.parametrize("scenario", ["hexagon9", "forest6"])
def test_composite_flies_larger_formations_through_forests(scenario):
    """N = 9 and N = 6 in a forest: no collision, no stall, and the formation re-forms (success),
    scored against the template at the law's equilibrium radius."""
    res = _rollout(CompositeVAPF, scenario, list(range(4)))
    assert all(r["collisions"] == 0 and r["local_minima"] == 0 for r in res), res
    assert sum(r["success"] for r in res) >= 3


@pytest.mark.parametrize("scenario", ["pocket", "wall", "stop"])
def test_composite_leaves_concave_traps(scenario):
    """The trap families where per-cylinder senses cancel (a pocket, a wall, a target that stops
    behind either): the cluster-sense composite reaches the target, without collision or stall, where
    the paper's law stalls."""
    seeds = list(range(4))
    res = _rollout(CompositeVAPF, scenario, seeds)
    assert all(r["success"] and r["collisions"] == 0 and r["local_minima"] == 0 for r in res), res
    paper = _rollout(CompositePaperVAPF, scenario, seeds)
    assert not any(r["success"] for r in paper) and all(r["local_minima"] > 0 for r in paper)
