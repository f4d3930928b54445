"""Correspondence of each backend (the ``backend`` fixture: numba where it is installed, and numpy)
with the numpy reference (vapf_env.laws, dynamics, geometry, metrics, observation, step): equal to
1e-10 on random states that cover every branch, identical latch codes, inside masks and collision
flags; and the numba kernels' own building blocks against their definitions."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from vapf_env import clusters, dynamics, geometry, laws, metrics, observation, scenarios
from vapf_env.backend import available_backends, use_backend
from vapf_env.config import Gains
from vapf_env.scenarios import TargetSpec, target_path_arrays

needs_numba = pytest.mark.skipif("numba" not in available_backends(), reason="numba not installed")
if "numba" in available_backends():
    from vapf_env import _numba
    from vapf_env._numba import flight, formation_fit
    from vapf_env._numba import geometry as ngeometry
    from vapf_env._numba import metrics as nmetrics

TOL = dict(rtol=1e-10, atol=1e-10)


def _field(rng, b, m, *, floor, envelope, inflate, p_active=0.8):
    c = rng.uniform(-3, 3, (b, m, 3))
    c[..., 2] = rng.uniform(0.3, 3.0, (b, m))
    r = rng.uniform(0.2, 1.0, (b, m))
    h = rng.uniform(0.3, 3.0, (b, m))
    act = rng.random((b, m)) < p_active
    return laws.obstacle_field(c, r, h, act, r_drone=0.1, floor=floor, envelope=envelope, inflate=inflate)


def _agents_near(rng, field, b, a):
    """Agents at normalised radius 0.6 .. 2.6 of a random obstacle of their lane (inside and outside)."""
    m = field.center.shape[1]
    j = rng.integers(m, size=(b, a))
    rows = np.arange(b)[:, None]
    u = rng.normal(size=(b, a, 3))
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    rho = rng.uniform(0.6, 2.6, (b, a, 1))
    ax = field.a[rows, j][..., None]
    bx = field.b[rows, j][..., None]
    p = field.center[rows, j] + rho * u * np.concatenate([ax, ax, bx], axis=2)
    return p


CASES = [(floor, env, infl) for floor in (True, False) for env in ("ellipsoid", "sphere") for infl in (0.0, 0.4)]


@pytest.mark.parametrize("floor,envelope,inflate", CASES)
@pytest.mark.parametrize("vortex", [True, False])
@pytest.mark.parametrize("gains", [Gains(), Gains(k_n=0.0)])
@pytest.mark.parametrize("keep_vertical", [False, True])
def test_avoidance_kernel_equals_numpy(floor, envelope, inflate, vortex, gains, keep_vertical, backend):
    rng = np.random.default_rng(hash((floor, envelope, inflate, vortex, gains.k_n)) % 2**32)
    b, a, m = 96, 3, 6
    field = _field(rng, b, m, floor=floor, envelope=envelope, inflate=inflate)
    p = _agents_near(rng, field, b, a)
    v = rng.normal(size=(b, a, 3)) * rng.choice([0.0, 0.01, 1.0], size=(b, a, 1))
    f = rng.normal(size=(b, a, 3)) * 3
    f[::7, :, :2] = 0.0  # no horizontal F_des: +x heading for slow drones
    # (the composite's tangent: its vertical senses kept and its heading as h/|h|, laws.law_options)
    kw = dict(floor=floor, r_drone=0.1, floor_length=0.8, vortex=vortex, min_speed=0.05, keep_vertical=keep_vertical,
              unit_heading=keep_vertical)
    seen = set()
    lean = f + rng.normal(size=(b, a, 3)) * 2  # a sense-picking force that differs from F_des
    flagged = rng.integers(0, 5, (b, a, m)).astype(np.int8)
    flagged[flagged > 0] |= laws.LATCH_ESCAPED * rng.integers(0, 2, int((flagged > 0).sum())).astype(np.int8)
    for latch, lw in ((np.zeros((b, a, m), np.int8), None), (np.zeros((b, a, m), np.int8), lean),
                      (rng.integers(0, 5, (b, a, m)).astype(np.int8), None), (flagged, lean)):
        mu1, l1, i1 = backend.avoidance(p, v, f, field, latch, gains, lean=lw, **kw)
        mu2, l2, i2 = laws.avoidance(p, v, f, field, latch, gains, lean=lw, **kw)
        np.testing.assert_allclose(mu1, mu2, **TOL)
        assert l1.dtype == l2.dtype == np.int8 and np.array_equal(l1, l2)
        assert i1.dtype == bool and np.array_equal(i1, i2)
        # mu_only: the same μ bit for bit, neither the latch nor the masks
        mu3, l3, i3 = backend.avoidance(p, v, f, field, latch, gains, lean=lw, mu_only=True, **kw)
        assert l3 is None and i3 is None and np.array_equal(mu3, mu1)
        seen |= set(np.unique(l1).tolist())
        if not vortex:
            assert l1 is latch
    assert i1.any() and (~i1).any()
    if vortex:
        assert {0, 1, 2, 3, 4} | {c | laws.LATCH_ESCAPED for c in (1, 2, 3, 4)} == seen


def test_avoidance_kernel_degenerate_and_ties(backend):
    """Centre hits (normal +z), on-axis points (horizontal tangent +y), zero F_des and velocity
    (t·F_des ties), exact zeros and the floor barrier."""
    g = Gains()
    b, m = 1, 2
    field = laws.obstacle_field(np.array([[[0.0, 0.0, 1.5], [3.0, 0.0, 1.5]]]), np.array([[0.5, 1.0]]),
                                np.array([[3.0, 0.4]]), np.array([[True, True]]), r_drone=0.1, floor=True)
    p = np.array([[[0.0, 0.0, 1.5], [0.0, 0.0, 2.0], [2.0, 0.0, 1.5], [3.0, 0.0, 0.05], [-1.0, 0.0, 1.5]]])
    slow = np.zeros((1, 5, 3))
    for v, f in ((slow, np.zeros((1, 5, 3))),
                 (slow, np.tile([1.0, 0.0, 0.0], (1, 5, 1))),
                 (np.tile([0.5, 0.0, 0.0], (1, 5, 1)), np.tile([0.0, 0.0, -1.0], (1, 5, 1))),
                 # the heading from F_des beyond the unit heading's range: subnormal, huge, infinite, NaN
                 (slow, np.tile([1e-160, -1e-161, 0.0], (1, 5, 1))), (slow, np.tile([-1e200, 1e199, 0.0], (1, 5, 1))),
                 (slow, np.tile([np.inf, 1.0, 0.0], (1, 5, 1))), (slow, np.tile([np.nan, 1.0, 0.0], (1, 5, 1))),
                 (slow, np.tile([-0.0, 0.0, 1.0], (1, 5, 1)))):
        for latch in (np.zeros((b, 5, m), np.int8), np.full((b, 5, m), 3, np.int8)):
            for unit in (False, True):
                kw = dict(floor=True, r_drone=0.1, floor_length=0.8, unit_heading=unit)
                with np.errstate(all="ignore"):
                    mu1, l1, i1 = backend.avoidance(p, v, f, field, latch, g, **kw)
                    mu2, l2, i2 = laws.avoidance(p, v, f, field, latch, g, **kw)
                np.testing.assert_allclose(mu1, mu2, **TOL)
                assert np.array_equal(l1, l2) and np.array_equal(i1, i2)


@pytest.mark.parametrize("undamped_sense", [True, False])
def test_leader_control_all_modes(undamped_sense, backend):
    rng = np.random.default_rng(3)
    b, m = 64, 5
    g = Gains(undamped_sense=undamped_sense)
    for mode in laws.LAW_MODES:
        field = _field(rng, b, m, floor=True, envelope="ellipsoid", inflate=g.r_a if mode == "rigid" else 0.0)
        p = _agents_near(rng, field, b, 1)[:, 0]
        v = rng.normal(size=(b, 3))
        t = p + rng.normal(size=(b, 3)) * 3
        latch = (rng.integers(0, 5, (b, m)) | (laws.LATCH_ESCAPED * rng.integers(0, 2, (b, m)))).astype(np.int8)
        latch[latch == laws.LATCH_ESCAPED] = 0
        # the formation errors: none, then across the feedback's dead zone and its floor
        for escape, error in ((None, None), (rng.random(b) < 0.5, None), (None, rng.random(b) * 1.5),
                              (rng.random(b) < 0.5, np.where(rng.random(b) < 0.2, g.e_f, rng.random(b) * 0.5))):
            args = (mode, p, v, t, np.zeros((b, 3)), field, latch, g)
            kw = dict(floor=True, r_drone=0.1, floor_length=0.8)
            mu1, l1, i1 = backend.leader_control(*args, escape=escape, error=error, **kw)
            keep_vertical, escapes, unit_heading = laws.law_options(mode)
            start = memory = latch
            used = field
            aim = t
            if mode == "composite":
                used, grow, labels = clusters.leader_field(field, g, clusters.leader_goal(t, np.zeros((b, 3))))
                start, memory = clusters.leader_cluster_latch(p, t, np.zeros((b, 3)), used, latch, g, trigger=escape,
                                                              grow=grow, labels=labels)
                aim, start = clusters.leader_aim(p, t, np.zeros((b, 3)), used, labels, start,
                                                 0.5 * (clusters.CLUSTER_WIDTH * g.r_a) - grow)
            elif escapes and escape is not None:
                start = laws.escape_latch(latch[:, None], escape[:, None])[0][:, 0]
            feedback = laws.formation_feedback(error, g) if mode == "composite" else None
            f_l, f_a = laws.leader_force(p, v, aim, np.zeros((b, 3)), g, with_lean=True, feedback=feedback)
            mu2, l2, i2 = laws.avoidance(p[:, None], v[:, None], f_l[:, None], used, start[:, None], g,
                                         vortex=mode != "conventional", keep_vertical=keep_vertical,
                                         unit_heading=unit_heading, lean=f_a[:, None] if undamped_sense else None,
                                         **kw)
            np.testing.assert_allclose(mu1, mu2[:, 0], **TOL)
            assert np.array_equal(l1, memory if mode == "composite" else l2[:, 0])  # (it returns its memory)
            assert np.array_equal(i1, i2[:, 0])


@pytest.mark.parametrize("n", [2, 3, 9])
def test_follower_force_kernel_equals_numpy(n, backend):
    rng = np.random.default_rng(n)
    b = 128
    p = rng.normal(size=(b, n, 3))
    p[0, 1] = p[0, 0]  # coincident drones: the _EPS guard
    v = rng.normal(size=(b, n, 3))
    pl = rng.normal(size=(b, 3)) * rng.choice([0.1, 5.0], size=(b, 1))  # capped and uncapped attraction
    vl = rng.normal(size=(b, 3))
    for g in (Gains(), Gains(attraction_max=1e9, k_v=0.0)):
        np.testing.assert_allclose(backend.follower_force(p, v, pl, vl, g), laws.follower_force(p, v, pl, vl, g),
                                   **TOL)
        f1, lean1 = backend.follower_force(p, v, pl, vl, g, with_lean=True)
        f2, lean2 = laws.follower_force(p, v, pl, vl, g, with_lean=True)
        np.testing.assert_allclose(lean1, lean2, **TOL)
        np.testing.assert_array_equal(f1, backend.follower_force(p, v, pl, vl, g))
        # the lean is F_des without its damping term
        np.testing.assert_allclose(f1 - lean1, -g.k_v * (v - vl[:, None]), rtol=1e-9, atol=1e-9)


def test_clearance_kernel_equals_numpy(backend):
    rng = np.random.default_rng(5)
    field = _field(rng, 32, 7, floor=True, envelope="ellipsoid", inflate=0.0)
    p = _agents_near(rng, field, 32, 4)
    p[0, 0] = field.center[0, 0]  # exact centre: normal +z
    d1, de1, n1 = backend.clearance(p, field)
    d2, de2, n2 = laws.clearance(p, field)
    for x, y in zip(d1 + (de1,) + n1, d2 + (de2,) + n2):
        np.testing.assert_allclose(x, y, **TOL)
    assert n1[2][0, 0, 0] == 1.0


@pytest.mark.parametrize("floor", [True, False])
def test_collisions_kernel_equals_numpy(floor, backend):
    rng = np.random.default_rng(11)
    b, n, m = 64, 4, 6
    field = _field(rng, b, m, floor=floor, envelope="ellipsoid", inflate=0.0)
    p = _agents_near(rng, field, b, n) * 0.7
    p[1, 1] = p[1, 0] + 0.05  # drone-drone hit
    p[2, 0, 2] = 0.05          # floor hit
    c = field.center
    r = rng.uniform(0.2, 1.0, (b, m))
    h = rng.uniform(0.3, 3.0, (b, m))
    kw = dict(r_drone=0.1, floor=floor)
    h1, dist1, pr1 = backend.collisions(p, c, r, h, field.active, **kw)
    h2, dist2, pr2 = geometry.collisions(p, c, r, h, field.active, **kw)
    assert np.array_equal(h1, h2) and h1.any() and (~h1).any()
    np.testing.assert_allclose(dist1, dist2, **TOL)
    assert np.array_equal(np.isinf(dist1), np.isinf(dist2))
    np.testing.assert_allclose(pr1, pr2, **TOL)
    np.testing.assert_allclose(backend.collisions(p, c[:, :0], r[:, :0], h[:, :0], field.active[:, :0], **kw)[0],
                               geometry.collisions(p, c[:, :0], r[:, :0], h[:, :0], field.active[:, :0],
                                                          **kw)[0])


def _sequential_min(dist):
    """metrics_update's reduction of a clearance (B, N, M): sequential np.minimum from [0, 0]."""
    out = np.empty(dist.shape[0])
    for bi in range(dist.shape[0]):
        mn = dist[bi, 0, 0]
        for x in dist[bi].ravel():
            mn = np.minimum(mn, x)
        out[bi] = mn
    return out


@needs_numba
@pytest.mark.parametrize("floor", [True, False])
def test_collisions_min_kernel_equals_collisions(floor):
    """_numba.geometry.collisions_min (step_measure's collisions, clearance reduced to the lane minimum while
    skipping pairs that cannot be it) equals _numba.geometry.collisions reduced as metrics_update reduces it,
    bit for bit: hits (also of skipped-looking pairs), pairs, and the minimum through ties, NaN, inf,
    inactive obstacles and pairs placed within ulps of the skip bound."""
    rng = np.random.default_rng(12)
    b, n, m = 256, 4, 6
    field = _field(rng, b, m, floor=floor, envelope="ellipsoid", inflate=0.0)
    p = _agents_near(rng, field, b, n) * rng.choice([0.5, 0.7, 1.0, 3.0], size=(b, 1, 1))
    c = field.center.copy()
    r = rng.uniform(0.2, 1.0, (b, m))
    h = rng.uniform(0.3, 3.0, (b, m))
    act = field.active.copy()
    rd = 0.1
    p[1, 1] = p[1, 0] + 0.05  # drone-drone hit
    p[2, 0, 2] = 0.05          # floor hit
    p[3, 2] = c[3, 1] + [r[3, 1] * 0.5, 0.0, 0.0]  # inside a cylinder, after farther pairs
    act[3, 1] = True
    act[4] = False             # no active obstacle: inf
    p[5, 1, 2] = np.nan        # NaN position
    h[6, 3] = np.nan           # NaN height (NaN vertical part only)
    act[6, 3] = True
    r[7, 2] = np.nan           # NaN radius
    act[7, 2] = True
    c[8, 0, 2] = np.inf        # an obstacle infinitely far below
    act[8, 0] = True
    # the same clearance to two obstacles (a tie: the first pair sets mn, the second must not be
    # skipped over a rounding of the bound), and drones at radial distances within ulps of the
    # skip bound q = mn + R + r_drone (+ margin) of the running minimum
    for lane in range(10, 60):
        act[lane] = True
        c[lane, :, 2] = 1.5
        h[lane] = 3.0
        p[lane, :, 2] = 1.5
        d0 = rng.uniform(0.05, 1.0)
        p[lane, 0, :2] = c[lane, 0, :2] + [r[lane, 0] + rd + d0, 0.0]
        for j in range(1, m):
            extra = d0 * (1.0 + rng.choice([0.0, 1e-16, -1e-16, 1e-7, 2e-6, -1e-12]))
            ang = rng.uniform(0, 2 * np.pi)
            rad = r[lane, j] + rd + extra
            p_j = c[lane, j, :2] + rad * np.array([np.cos(ang), np.sin(ang)])
            if j < n:
                p[lane, j, :2] = p_j
    # drones above the tops (the vertical skip bound v − r_drone > mn + margin): the first pair
    # sets mn, the others sit at heights within ulps of that bound, some also radially close
    for lane in range(60, 110):
        act[lane] = True
        c[lane, :, 2] = 1.5
        h[lane] = rng.uniform(0.5, 3.0)
        d0 = rng.uniform(0.05, 1.0) * rng.choice([1.0, 1e-3, 30.0])
        for a in range(n):
            j = a % m
            top = 1.5 + 0.5 * h[lane, j]
            extra = d0 * (1.0 + rng.choice([0.0, 1e-16, -1e-16, 1e-7, 2e-6, -1e-12, 0.5]))
            p[lane, a] = c[lane, j] + [rng.uniform(-1, 1) * r[lane, j], 0.0, 0.0]
            p[lane, a, 2] = top + rd + (d0 if a == 0 else extra)
    hit1, dist, pr1 = np.empty(b, dtype=bool), np.empty((b, n, m)), np.empty((b, n * (n - 1) // 2))
    ngeometry.collisions(p, c, r, h, act, rd, floor, dist, pr1, hit1)
    hit2, dmin, pr2 = np.empty(b, dtype=bool), np.full(b, 7.0), np.empty((b, n * (n - 1) // 2))
    unknown = np.full(b, np.inf)  # the episode's start: the exact lane minimum
    nothing = (np.empty((b, 0)), np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64))  # (no static carry)
    none = (r, h, 1.0, np.zeros((b, 0), dtype=bool)) + nothing  # (no free flags)
    ngeometry.collisions_min(p, c, r, h, act, rd, floor, unknown, dmin, pr2, hit2, none, (0, b))
    assert np.array_equal(hit1, hit2) and hit1.any() and (~hit1).any()
    assert np.array_equal(pr1, pr2, equal_nan=True)
    want = _sequential_min(dist)
    assert np.array_equal(dmin.view(np.int64), want.view(np.int64)) or np.array_equal(dmin, want, equal_nan=True)
    assert np.isnan(dmin[5]) and np.isnan(dmin[6]) and np.isnan(dmin[7]) and np.isinf(dmin[4])
    # and to the numpy definition
    hn, dn, pn = geometry.collisions(p, c, r, h, act, r_drone=rd, floor=floor)
    assert np.array_equal(hit2, hn)
    np.testing.assert_allclose(dmin, dn.min(axis=(1, 2)), **TOL)
    # M = 0: dmin untouched, hits and pairs as collisions
    dmin0 = np.full(b, 7.0)
    ngeometry.collisions_min(p, c[:, :0], r[:, :0], h[:, :0], act[:, :0], rd, floor, unknown, dmin0, pr2, hit2,
                             (r[:, :0], h[:, :0], 1.0, none[3]) + nothing, (0, b))
    ngeometry.collisions(p, c[:, :0], r[:, :0], h[:, :0], act[:, :0], rd, floor, dist[:, :, :0], pr1, hit1)
    assert np.array_equal(hit1, hit2) and (dmin0 == 7.0).all()
    # bounded by the accumulator's running minimum ``known``: the running minimum it leaves
    # (metrics_update's nmin(known, dmin)) and the hits are the exact ones, for a known minimum
    # below, at, within ulps of and above the lane's, negative (a collision before), ±0, NaN, inf
    skipped = 0
    for trial in range(6):
        scale = rng.choice([-1e-16, 0.0, 1e-16, -1e-7, 2e-6, -0.5, 0.5, 3.0], size=b)
        with np.errstate(invalid="ignore"):
            known = np.where(np.isfinite(want), want + scale * np.maximum(np.abs(want), 1e-3), rng.uniform(0, 1, b))
        pick = rng.uniform(size=b)
        known[pick < 0.05] = 0.0
        known[(pick >= 0.05) & (pick < 0.1)] = -0.0
        known[(pick >= 0.1) & (pick < 0.15)] = -rng.uniform(0.01, 0.5)
        known[(pick >= 0.15) & (pick < 0.18)] = np.nan
        known[(pick >= 0.18) & (pick < 0.22)] = np.inf
        hit3, dmin3 = np.empty(b, dtype=bool), np.empty(b)
        ngeometry.collisions_min(p, c, r, h, act, rd, floor, known, dmin3, pr2, hit3, none, (0, b))
        assert np.array_equal(hit3, hn)
        got = np.array([_nmin(k, d) for k, d in zip(known, dmin3)])
        exact = np.array([_nmin(k, d) for k, d in zip(known, want)])
        assert np.array_equal(got.view(np.int64), exact.view(np.int64)), np.flatnonzero(got.view(np.int64) != exact.view(np.int64))
        # with inside_any's free flags (the followers clear of every region skip their pairs where the
        # running minimum is below their clearance bound): the same bits
        for d0 in (1.5, 0.2, 1e-3):
            env = laws.obstacle_field(c, r, h, act, r_drone=rd, floor=floor)
            ins, free = np.empty(b, dtype=bool), np.empty((b, n), dtype=bool)
            ngeometry.inside_any(p, p[:, 0], tuple(env), d0, ins, free, ngeometry.no_carry(b), (0, b))
            hit4, dmin4 = np.empty(b, dtype=bool), np.empty(b)
            ngeometry.collisions_min(p, c, r, h, act, rd, floor, known, dmin4, pr2, hit4,
                                     (env.a, env.b, d0, free) + nothing, (0, b))
            assert np.array_equal(hit4, hn) and np.array_equal(dmin4.view(np.int64), dmin3.view(np.int64))
            skipped += int(free.sum())
            # the bound's static part carried per lane and episode (StepContext.finish's): taken in a
            # first call, read in a second, never where the episode is −1 or not the one it was taken
            # for (a stale carry of other obstacles, planted): the same bits every time
            episode = rng.integers(-1, 3, b)
            static, static_of = np.full((b, 2), np.nan), np.full(b, -1, dtype=np.int64)
            for call in range(3):
                if call == 2:  # half the lanes start a new episode, holding a planted carry of other obstacles
                    moved = rng.uniform(size=b) < 0.5
                    static[moved] = [0.0, 1e9]
                    static_of[moved] = episode[moved]
                    episode = np.where(moved, episode + 1, episode)
                hit5, dmin5 = np.empty(b, dtype=bool), np.empty(b)
                ngeometry.collisions_min(p, c, r, h, act, rd, floor, known, dmin5, pr2, hit5,
                                         (env.a, env.b, d0, free, static, static_of, episode), (0, b))
                assert np.array_equal(hit5, hn) and np.array_equal(dmin5.view(np.int64), dmin3.view(np.int64))
                assert np.array_equal(static_of, np.where(episode >= 0, episode, -1))
    assert skipped > 0


def _nmin(x: float, y: float) -> float:
    """_numba.nmin (np.minimum of two scalars, the first NaN kept) in Python."""
    if x != x:
        return x
    if y != y:
        return y
    return x if x <= y else y


def test_advance_static_centres(backend):
    """A step carries the obstacle centres only where centre + velocity·dt is the centre bit for
    bit (core.static_centres, checked at reset): not with a moving obstacle, a −0.0 or a NaN
    centre; either way the centres equal the numpy reference's."""
    from vapf_env import step
    from vapf_env.core import FormationCore, static_centres

    st = static_centres
    c = np.array([[[1.0, 2.0, 3.0]]])
    assert st(c, np.zeros((1, 1, 3)), 0.02)
    assert st(c, np.array([[[0.0, -0.0, 0.0]]]), 0.02)
    assert not st(c, np.array([[[0.0, 1e-300, 0.0]]]), 0.02)
    assert not st(c, np.zeros((1, 1, 3)), float("inf"))
    assert not st(np.array([[[1.0, -0.0, 3.0]]]), np.zeros((1, 1, 3)), 0.02)
    assert not st(np.array([[[1.0, np.nan, 3.0]]]), np.zeros((1, 1, 3)), 0.02)
    assert not FormationCore("forest", num_envs=2, backend=backend).reset(seed=0) is None
    for name, moves in (("forest", False), ("moving", True)):
        core = FormationCore(name, num_envs=2, backend=backend)
        core.reset(seed=0)
        assert core._obstacles_move == moves
    for moving in (False, True):
        core = FormationCore("forest", num_envs=3, backend=backend)
        core.reset(seed=2)
        s = core.state
        vel = s.obstacle_vel.copy()
        if moving:
            vel[:, 0] = [0.0, 0.3, 0.0]
        signed = s.obstacle_center.copy()
        signed[0, 1, 0] = -0.0
        a = np.full((3, core.num_followers, 3), 0.5)
        for center in (signed, s.obstacle_center):
            s2 = s.replace(obstacle_vel=vel, obstacle_center=center)
            move = not st(center, vel, core.config.dt)
            assert move == (moving or center is signed)
            field = s2.obstacle_field()
            got = backend.advance(core._ctx, s2, field, a, None, move)
            want = step.advance(core.config, s2, field, a, None, True)
            assert (got.obstacle_center is s2.obstacle_center) == (not move)
            assert np.array_equal(got.obstacle_center.view(np.int64), want.obstacle_center.view(np.int64))


@pytest.mark.parametrize("substeps", [1, 3])
def test_integrate_kernel_equals_numpy(substeps, backend):
    rng = np.random.default_rng(substeps)
    p, v, mu = (rng.normal(size=(50, 3, 3)) * s for s in (1.0, 3.0, 10.0))
    kw = dict(dt=0.02, a_max=6.0, v_max=2.0, substeps=substeps)
    for x, y in zip(backend.integrate(p, v, mu, **kw), dynamics.integrate(p, v, mu, **kw)):
        np.testing.assert_allclose(x, y, **TOL)
    for x, y in zip(backend.integrate(p[:, 0], v[:, 0], mu[:, 0], **kw),
                    dynamics.integrate(p[:, 0], v[:, 0], mu[:, 0], **kw)):
        np.testing.assert_allclose(x, y, **TOL)


def test_flight_kernel_equals_numpy(backend):
    rng = np.random.default_rng(2)
    v = rng.normal(size=(40, 3, 3))
    v[0, 0] = 0.0  # still: angles 0
    mu = rng.normal(size=(40, 3, 3)) * 5
    alpha, beta, speed, air = backend.flight_and_aircraft(v, mu)
    a2, b2, s2 = dynamics.flight_angles(v)
    air2 = dynamics.aircraft_mapping(v, mu)
    for x, y in ((alpha, a2), (beta, b2), (speed, s2)):
        np.testing.assert_allclose(x, y, **TOL)
    assert air.keys() == air2.keys()
    for k in air:
        np.testing.assert_allclose(air[k], air2[k], **TOL)


def test_target_state_kernel_equals_numpy(backend):
    specs = [TargetSpec(kind="static", start=(1.0, 2.0, 3.0)),
             TargetSpec(kind="line", start=(0.0, 0.0, 1.0), velocity=(1.0, 0.5, 0.0), duration=5.0),
             TargetSpec(kind="sinusoid", start=(3.0, 1.0, 1.0), velocity=(1.0, 0.0, 0.0), amplitude=(0.0, 1.0, 0.2),
                        period=8.0, duration=16.0),
             TargetSpec(kind="circle", start=(0.0, 0.0, 2.0), radius=3.0, period=-10.0, phase=0.3, duration=12.0),
             TargetSpec(kind="waypoints", start=(0.0, 0.0, 1.0), points=((2.0, 0.0, 1.0), (2.0, 0.0, 1.0),
                                                                         (2.0, 3.0, 2.0)), speed=1.2)]
    path = target_path_arrays(specs * 4)
    for t in (0.0, 0.7, 2.0, 4.99, 5.0, 9.3, 16.0, 40.0):
        tt = np.full(len(specs) * 4, t) + np.repeat([0.0, 0.01, 1.3, 3.0], len(specs))
        for x, y in zip(backend.target_state(path, tt), scenarios.target_state(path, tt)):
            np.testing.assert_allclose(x, y, **TOL)


@pytest.mark.parametrize("n", [2, 3])
def test_planar_formation_error_kernel_equals_numpy(n, backend):
    rng = np.random.default_rng(n)
    t = metrics.thomson_template(n)
    rel = t[None] + rng.normal(scale=0.3, size=(64, n, 3))
    rel[0] = 0.0
    np.testing.assert_allclose(backend.formation_error(rel, t), metrics.formation_error(rel, t), **TOL)


def test_inside_any_kernel_equals_numpy(backend):
    from vapf_env.core import FormationCore

    core = FormationCore("forest", num_envs=64)
    core.reset(seed=1)
    rng = np.random.default_rng(0)
    field = core.state.obstacle_field()
    hits = []
    for scale in (1.0, 2.0, 3.0):
        pos = _agents_near(rng, field, 64, core.num_followers + 1)
        pos = field.center[:, :1] + (pos - field.center[:, :1]) * scale
        got = backend.any_inside(pos, field, core.config.gains.delta0)
        want = laws.any_inside(pos, field, core.config.gains.delta0)
        assert np.array_equal(got, want)
        hits.append(got)
    assert np.any(hits) and not np.all(hits)


@pytest.mark.parametrize("scenario,steps,expert", [("forest", 60, "composite"), ("pocket", 400, "composite"),
                                                   ("random", 800, "composite"), ("wall", 500, "composite")])
def test_core_rollout_numba_equals_numpy(scenario, steps, expert, fast_backend):
    """A whole core + expert rollout with the backend equals the numpy one to rounding (on `random`
    seeds 358, 482, 366 and 244 through the stall escapes of the followers and the leader; in a pocket
    and at a wall through the cluster sense and the leader's aim)."""
    from agents import EXPERTS
    from vapf_env.core import FormationCore

    def run(be):
        with use_backend(be):  # the expert's backend
            ex = EXPERTS[expert]()
            core = FormationCore(scenario, num_envs=4, backend=be, leader=ex.leader_mode)
            if scenario == "random":  # lanes whose stall escapes trigger (searched over seeds 0–499)
                core.seed_lanes([358, 482, 366, 244])
                core.reset()
            else:
                core.reset(seed=2)
            out = []
            for _ in range(steps):
                res = core.step(ex(core.state) * core.config.a_max)
                out.append((core.state.pos.copy(), res.reward.copy(), ex.latch.copy(),
                            core.state.leader_latch.copy()))
        return out, core.metrics.result()

    a, ma = run(fast_backend)
    b, mb = run("numpy")
    for (p1, r1, l1, ll1), (p2, r2, l2, ll2) in zip(a, b):
        np.testing.assert_allclose(p1, p2, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(r1, r2, rtol=1e-9, atol=1e-9)
        assert np.array_equal(l1, l2) and np.array_equal(ll1, ll2)
    for k in ma:
        np.testing.assert_allclose(ma[k], mb[k], rtol=1e-9, atol=1e-9, equal_nan=True)
    if scenario == "wall":
        assert sum(ll.any() for _, _, _, ll in a) > 100  # the leader remembers a side for the wall
    if scenario == "random":
        assert ma["stall_escapes"].sum() > 0
        assert any((ll & laws.LATCH_ESCAPED).any() for _, _, _, ll in a)  # the leader escaped
        assert any((l & laws.LATCH_ESCAPED).any() for _, _, l, _ in a)  # and a follower


@pytest.mark.parametrize("floor", [True, False])
@pytest.mark.parametrize("envelope", ["ellipsoid", "sphere"])
@pytest.mark.parametrize("inflate", [0.0, 1.0])
def test_obstacle_field_kernel_equals_numpy(floor, envelope, inflate, backend):
    rng = np.random.default_rng(4)
    c = rng.uniform(-3, 3, (16, 5, 3))
    r, h = rng.uniform(0.1, 1.0, (16, 5)), rng.uniform(0.2, 4.0, (16, 5))
    act = rng.random((16, 5)) < 0.5
    kw = dict(r_drone=0.1, floor=floor, envelope=envelope, inflate=inflate)
    got = backend.obstacle_field(c, r, h, act, **kw)
    want = laws.obstacle_field(c, r, h, act, **kw)
    for x, y in zip(got, want):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x, y)  # the State memo takes either: bit for bit


def test_avoidance_kernel_propagates_nan_like_numpy(backend):
    g = Gains()
    rng = np.random.default_rng(9)
    field = _field(rng, 4, 3, floor=True, envelope="ellipsoid", inflate=0.0)
    p = _agents_near(rng, field, 4, 2) * 5.0
    v = rng.normal(size=(4, 2, 3))
    f = rng.normal(size=(4, 2, 3))
    p[0, 0, 0] = np.nan
    p[1, 0, 1] = np.inf
    v[2, 1, 0] = np.nan
    latch = np.zeros((4, 2, 3), np.int8)
    for vortex in (True, False):
        kw = dict(floor=True, r_drone=0.1, floor_length=0.8, vortex=vortex)
        with np.errstate(all="ignore"):
            mu1, l1, i1 = backend.avoidance(p, v, f, field, latch, g, **kw)
            mu2, l2, i2 = laws.avoidance(p, v, f, field, latch, g, **kw)
        assert np.array_equal(np.isnan(mu1), np.isnan(mu2))
        np.testing.assert_allclose(mu1, mu2, equal_nan=True, **TOL)
        assert np.array_equal(l1, l2) and np.array_equal(i1, i2)



def _on_shell(rng, field, b, a, rho):
    """Agents at normalised radius ``rho`` ``(b, a)`` of a random obstacle of their lane."""
    m = field.center.shape[1]
    j = rng.integers(m, size=(b, a))
    rows = np.arange(b)[:, None]
    u = rng.normal(size=(b, a, 3))
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    ax = field.a[rows, j][..., None]
    bx = field.b[rows, j][..., None]
    return field.center[rows, j] + rho[..., None] * u * np.concatenate([ax, ax, bx], axis=2)


@pytest.mark.parametrize("delta0", [1.5, pytest.param(0.3, marks=pytest.mark.slow), pytest.param(1e-3, marks=pytest.mark.slow),
                                    pytest.param(5e-4, marks=pytest.mark.slow), pytest.param(40.0, marks=pytest.mark.slow)])
def test_influence_shortcut_at_the_region_boundary(delta0, backend):
    """The numba kernels' _surely_outside skips a pair only where the exact test says outside:
    agents within a few ulps .. 1e-8 (relative) of the boundary ρ = 1 + δ0 give the numpy
    definition's inside masks, latches and μ (avoidance, the leader's controller and the core's
    influence test)."""
    from vapf_env.core import FormationCore

    rng = np.random.default_rng(int(abs(delta0) * 1e4))
    g = Gains(delta0=delta0)
    b, a, m = 256, 3, 5
    field = _field(rng, b, m, floor=True, envelope="ellipsoid", inflate=0.0)
    rel = rng.choice([-1e-8, -1e-12, -1e-15, -3e-16, 0.0, 3e-16, 1e-15, 1e-12, 1e-8], size=(b, a))
    rho = abs(1.0 + delta0) * (1.0 + rel)
    p = _on_shell(rng, field, b, a, rho)
    v = rng.normal(size=(b, a, 3))
    f = rng.normal(size=(b, a, 3)) * 3
    kw = dict(floor=True, r_drone=0.1, floor_length=0.8, min_speed=0.05)
    for vortex in (True, False):
        latch = rng.integers(0, 5, (b, a, m)).astype(np.int8)
        mu1, l1, i1 = backend.avoidance(p, v, f, field, latch, g, vortex=vortex, **kw)
        mu2, l2, i2 = laws.avoidance(p, v, f, field, latch, g, vortex=vortex, **kw)
        assert np.array_equal(i1, i2) and np.array_equal(l1, l2)
        np.testing.assert_allclose(mu1, mu2, **TOL)
    assert i1.any() == (delta0 > 1e-3) and (~i1).any()
    pl, vl = p[:, 0], v[:, 0]
    pt, vt = pl + rng.normal(size=(b, 3)), rng.normal(size=(b, 3))
    for mode in ("composite", "conventional"):
        latch = rng.integers(0, 5, (b, m)).astype(np.int8)
        got = backend.leader_control(mode, pl, vl, pt, vt, field, latch, g, **kw)
        want = laws.leader_control(mode, pl, vl, pt, vt, field, latch, g, **kw)
        assert np.array_equal(got[1], want[1]) and np.array_equal(got[2], want[2])
        np.testing.assert_allclose(got[0], want[0], **TOL)
    # the core's influence test: one agent per lane on the shell, the others far away
    core = FormationCore("forest", num_envs=b)
    core.reset(seed=2)
    f2 = core.state.obstacle_field()
    pos = _on_shell(rng, f2, b, core.num_followers + 1, np.full((b, core.num_followers + 1), 40.0))
    pos[:, rng.integers(core.num_followers + 1)] = _on_shell(rng, f2, b, 1, rho[:, :1])[:, 0]
    got = backend.any_inside(pos, f2, delta0)
    want = laws.any_inside(pos, f2, delta0)
    assert np.array_equal(got, want)
    if 1e-3 < delta0 < 10:
        assert got.any() and (~got).any()


@pytest.mark.skipif("numba" not in available_backends(), reason="numba not installed")
def test_the_leader_kernels_take_a_strided_leader_position_without_compiling_anew():
    """The leader's position reaches the kernels as a ``(B, 1, 3)`` view of a writeable
    C-contiguous array, also where it is given as a strided one (a column of the followers'
    positions): the same results, and no new overload of the leader's kernels."""
    from vapf_env._numba import clusters as nclusters
    from vapf_env._numba import laws as nlaws
    from vapf_env.backend import resolve

    backend = resolve("numba")
    rng = np.random.default_rng(3)
    b, m = 8, 5
    field = _field(rng, b, m, floor=True, envelope="ellipsoid", inflate=0.0)
    p = rng.normal(size=(b, 3, 3)) * 4
    pl, vl, pt, vt = p[:, 0], rng.normal(size=(b, 3)), rng.normal(size=(b, 3)) * 4, rng.normal(size=(b, 3))
    assert not pl.flags.c_contiguous
    kernels = (nlaws.leader_control, nclusters.cluster_latch, nclusters.leader_aim)
    kw = dict(floor=True, r_drone=0.1, floor_length=0.8, min_speed=0.05)
    latch = rng.integers(0, 5, (b, m)).astype(np.int8)
    want = backend.leader_control("composite", pl.copy(), vl, pt, vt, field, latch, Gains(), **kw)
    compiled = [len(k.overloads) for k in kernels]
    got = backend.leader_control("composite", pl, vl, pt, vt, field, latch, Gains(), **kw)
    assert [len(k.overloads) for k in kernels] == compiled
    for x, y in zip(got, want):
        assert np.array_equal(x, y)


def test_influence_shortcut_degenerate_envelopes(backend):
    """Tiny, huge and non-finite semi-axes and far-away or huge offsets take the exact test
    (or skip only where it is certain): the kernel equals the numpy definition."""
    g = Gains()
    c = np.zeros((1, 7, 3))
    a = np.array([[1e-100, 1e-160, 1e160, 1.0, np.inf, 1.0, 1.0]])  # (a zero semi-axis raises in the kernel)
    bb = np.array([[1.0, 1.0, 1.0, 1e-150, 1.0, np.inf, 1.0]])
    act = np.array([[True, True, True, True, True, True, False]])
    field = laws.ObstacleField(c, a, bb, act, np.ones((1, 7), bool))
    p = np.array([[[0.5, 0.0, 0.5], [1e155, 0.0, 0.0], [0.0, 0.0, 1e155], [3.0, 4.0, 0.0], [1e-170, 0.0, 0.0]]])
    v = np.ones((1, 5, 3))
    f = np.ones((1, 5, 3))
    kw = dict(floor=False, r_drone=0.1, floor_length=0.8)
    with np.errstate(all="ignore"):
        for vortex in (True, False):
            latch = np.zeros((1, 5, 7), np.int8)
            mu1, l1, i1 = backend.avoidance(p, v, f, field, latch, g, vortex=vortex, **kw)
            mu2, l2, i2 = laws.avoidance(p, v, f, field, latch, g, vortex=vortex, **kw)
            assert np.array_equal(i1, i2) and np.array_equal(l1, l2)
            assert np.array_equal(np.isnan(mu1), np.isnan(mu2))
            np.testing.assert_allclose(mu1, mu2, equal_nan=True, **TOL)


@needs_numba
@pytest.mark.parametrize("delta0", [1.5, 1e-3])
def test_region_free_flags_skip_only_what_the_pairs_would(delta0):
    """The influence test's per-follower flags (State.region_free) mark only followers whose every
    pair the kernels' own test places outside: avoidance and the followers' cluster kernel given the
    flags equal themselves without them bit for bit, the lane result equals any_inside's, and the
    flags are set for far followers and clear for near ones (ulps from the region boundary,
    inactive slots with degenerate semi-axes, NaN positions)."""
    from vapf_env.backend import resolve

    nb = resolve("numba")
    rng = np.random.default_rng(31)
    g = Gains(delta0=delta0)
    b, n, m = 512, 3, 6
    field = _field(rng, b, m, floor=True, envelope="ellipsoid", inflate=0.0)
    rel = rng.choice([-1e-8, -1e-15, 0.0, 1e-15, 1e-8, 1.0, 3.0], size=(b, n))
    p = _on_shell(rng, field, b, n, abs(1.0 + delta0) * (1.0 + rel))
    a = np.array(field.a)
    a[5, 2], field.active[5, 2] = 0.0, False  # an inactive slot of zero semi-axis: its L out of range
    a[6, 1], field.active[6, 1] = np.nan, False
    field = field._replace(a=a)
    p[7, 1] = np.nan
    lead = _on_shell(rng, field, b, 1, np.full((b, 1), 2.5 + delta0))[:, 0]
    hit, free = np.empty(b, dtype=bool), np.empty((b, n), dtype=bool)
    with np.errstate(all="ignore"):
        ngeometry.inside_any(p, lead, tuple(field), float(delta0), hit, free, ngeometry.no_carry(b), (0, b))
        assert np.array_equal(hit, laws.any_inside(np.concatenate([p, lead[:, None]], axis=1), field, delta0))
        assert free.any() and (~free).any() and not free[5].any() and not free[6].any() and not free[7, 1]
        # a free follower: outside every active region
        _, delta, _ = laws.clearance(p, field)
        assert (delta[free] >= delta0)[field.active[np.nonzero(free)[0]]].all()
        v = rng.normal(size=(b, n, 3))
        f = rng.normal(size=(b, n, 3)) * 3
        kw = dict(floor=True, r_drone=0.1, floor_length=0.8, min_speed=0.05)
        for vortex in (True, False):
            latch = rng.integers(0, 5, (b, n, m)).astype(np.int8)
            want = nb.avoidance(p, v, f, field, latch, g, vortex=vortex, **kw)
            got = nb.avoidance(p, v, f, field, latch, g, vortex=vortex, free=free, **kw)
            assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(want, got))
            mu = nb.avoidance(p, v, f, field, latch, g, vortex=vortex, free=free, mu_only=True, **kw)[0]
            assert np.array_equal(mu, want[0], equal_nan=True)
        memory = np.where(rng.random((b, n, m)) < 0.1, rng.integers(1, 5, (b, n, m)), 0).astype(np.int8)
        shared = np.where(rng.random((b, m)) < 0.1, rng.integers(1, 5, (b, m)), 0).astype(np.int8)
        pl, pt, vt = lead, lead + rng.normal(size=(b, 3)) * 4, rng.normal(size=(b, 3))
        want = nb.follower_cluster_latch(p, pl, pt, vt, field, memory, shared, g)
        got = nb.follower_cluster_latch(p, pl, pt, vt, field, memory, shared, g, free=free)
        assert all(np.array_equal(x, y) for x, y in zip(want, got))
    with pytest.raises(ValueError, match="free must be a bool array"):
        nb.avoidance(p, v, f, field, latch, g, free=free[:, :2], **kw)


@needs_numba
@pytest.mark.parametrize("delta0", [1.5, 0.05])
def test_inside_any_carried_margins_give_the_flags_of_the_pair_tests(delta0):
    """The influence test's carried margins (geometry.inside_any's ``carry``: an agent less than its
    margin from where it was taken is not tested again) give the flags and lane results of the pair
    tests bit for bit, along walks that cross the regions, stop at the edge of the margin toward the
    obstacle that bounds it (at its centre's height: ulps outside the test's threshold), jump, and
    through steps where the obstacles "moved" (nothing carried) and lanes the core reset (new
    obstacles, a new episode). The margins are used: many agents are certified."""
    rng = np.random.default_rng(int(47 + delta0 * 10))
    b, n, m = 256, 3, 6
    field = _field(rng, b, m, floor=True, envelope="ellipsoid", inflate=0.0)
    margin, anchor, carried = ngeometry.new_carry(b, n)
    episode = np.zeros(b, dtype=np.int64)
    p = rng.uniform(-14.0, 14.0, (b, n + 1, 3))
    p[..., 2] = rng.uniform(0.0, 4.0, (b, n + 1))
    p[3, 1] = np.nan
    certified = edge = 0
    seen = np.zeros(4, dtype=bool)  # a hit, a lane without one, a free follower, one not free
    with np.errstate(all="ignore"):
        for t in range(80):
            use = t % 13 != 6  # (t = 6, 19, ...: the obstacles "moved": the episodes given are −1)
            if t == 32:  # the core reset some lanes: new obstacles (at agents' positions) and episodes
                lanes = rng.random(b) < 0.4
                other = _field(rng, b, m, floor=True, envelope="ellipsoid", inflate=0.0)
                at = p[np.arange(b)[:, None], rng.integers(n + 1, size=(b, m))]
                other = other._replace(center=np.where(np.isfinite(at), at + rng.normal(size=at.shape), other.center))
                field = laws.ObstacleField(*(np.where(lanes.reshape((b,) + (1,) * (np.ndim(x) - 1)), y, x)
                                             for x, y in zip(field, other)))
                episode = episode + lanes
            kind = t % 5
            rows = np.arange(b)[:, None]
            d = field.center[:, None, :, :2] - p[:, :, None, :2]  # (b, n + 1, m, 2)
            h = np.sqrt((d ** 2).sum(-1)) - (field.a * (1.0 + delta0) * (1.0 + 1e-6) + 1e-6)[:, None]
            j = np.argmin(np.where(field.active[:, None], h, np.inf), axis=2)  # the nearest region sideways
            if kind == 0:  # small steps
                p = p + rng.normal(size=p.shape) * rng.choice([1e-3, 0.05, 0.3], size=(b, n + 1, 1))
            elif kind == 1:  # toward an obstacle's centre
                c = field.center[rows, rng.integers(m, size=(b, n + 1))]
                p = p + (c - p) * rng.choice([0.05, 0.2, 0.5], size=(b, n + 1, 1))
            elif kind == 2:  # up or down to the centre's height of the nearest region sideways
                p = p.copy()
                p[..., 2] = np.where(rng.random((b, n + 1)) < 0.8, field.center[rows, j, 2], p[..., 2])
            elif kind == 3:  # sideways to the edge of the carried margin, toward that region
                ok = np.isfinite(margin) & (carried == episode)[:, None]
                u = d[rows, np.arange(n + 1), j]
                u = u / np.linalg.norm(u, axis=-1, keepdims=True)
                frac = rng.choice([1.0 - 1e-12, 1.0 - 1e-6, 0.9, 1.0 + 1e-9], size=(b, n + 1, 1))
                to = p.copy()
                to[..., :2] = anchor[..., :2] + u * margin[..., None] * frac
                to[..., 2] = anchor[..., 2]
                p = np.where(ok[..., None], to, p)
                edge += int((ok & (frac[..., 0] < 1.0)).sum())
            else:  # jumps to shells near an obstacle
                p = np.where(rng.random((b, n + 1, 1)) < 0.3,
                             _on_shell(rng, field, b, n + 1, (1.0 + delta0) * (1.0 + rng.choice(
                                 [-1e-9, 0.0, 1e-9, 0.1, 1.0], size=(b, n + 1)))), p)
            f = tuple(field)
            want_hit, want_free = np.empty(b, dtype=bool), np.empty((b, n), dtype=bool)
            ngeometry.inside_any(p[:, :n], p[:, n], f, float(delta0), want_hit, want_free, ngeometry.no_carry(b),
                                 (0, b))
            dist = np.sqrt(((p - anchor) ** 2).sum(-1))
            certified += int((use & (carried == episode))[:, None].repeat(n + 1, 1)[dist < margin].sum())
            hit, free = np.empty(b, dtype=bool), np.empty((b, n), dtype=bool)
            given = episode if use else np.full(b, -1, dtype=np.int64)
            ngeometry.inside_any(p[:, :n], p[:, n], f, float(delta0), hit, free, (margin, anchor, carried, given),
                                 (0, b))
            assert np.array_equal(hit, want_hit), t
            assert np.array_equal(free, want_free), t
            assert (carried == given).all()
            seen |= [want_hit.any(), (~want_hit).any(), want_free.any(), (~want_free).any()]
    assert certified > 1000 and edge > 300, (certified, edge)
    assert seen.all()


@pytest.mark.parametrize("limit", [6.0, 1e-3, 1e200])
def test_integrate_clip_shortcut_at_the_limit(limit, backend):
    """the kernels' _integrate_one skips the root only where |x| is certainly not over the limit: norms
    within a few ulps of a_max and v_max give the numpy definition's result bit for bit."""
    rng = np.random.default_rng(5)
    k = 4000
    rel = rng.choice([-1e-12, -1e-15, -2e-16, 0.0, 2e-16, 1e-15, 1e-12], size=(k, 1))
    u = rng.normal(size=(k, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    mu = u * limit * (1.0 + rel)
    p = rng.normal(size=(k, 3))
    v0 = np.zeros((k, 3))
    kw = dict(dt=1.0, a_max=limit, v_max=limit)
    for x, y in zip(backend.integrate(p, v0, mu, **kw), dynamics.integrate(p, v0, mu, **kw)):
        assert np.array_equal(x, y)
    # the velocity clip: v + μ·h lands on the v_max shell
    kw = dict(dt=1.0, a_max=np.inf, v_max=limit)
    for x, y in zip(backend.integrate(p, mu * 0.5, mu * 0.5, **kw), dynamics.integrate(p, mu * 0.5, mu * 0.5, **kw)):
        assert np.array_equal(x, y)
    for lim in (0.0, -1.0, np.nan):
        kw = dict(dt=0.02, a_max=lim, v_max=lim)
        with np.errstate(all="ignore"):
            for x, y in zip(backend.integrate(p, v0, mu, **kw), dynamics.integrate(p, v0, mu, **kw)):
                np.testing.assert_array_equal(x, y)


def _kernel_update(acc, dt, m):
    """MetricsAccumulator.update by the numba kernel (the fused step's metric update)."""
    nmetrics.metrics_update((dt, acc.tol, acc.hold, acc.stall_speed, acc.stall_time, acc.goal_radius), tuple(m),
                            tuple(acc.arrays),
                            (0, acc.b))


@needs_numba
def test_metrics_update_kernel_equals_numpy():
    """The accumulator through collisions, stalls, formation holds, the leader's holds and re-anchors,
    and re-entries, both ways."""
    rng = np.random.default_rng(8)
    b, n, m = 16, 3, 4
    p = n * (n - 1) // 2
    kw = dict(tol=0.2, hold=0.1, stall_speed=0.05, stall_time=0.06, goal_radius=0.15)
    accs = [metrics.MetricsAccumulator(b, n, **kw) for _ in range(2)]
    pos = rng.normal(size=(b, n, 3))
    lead = rng.normal(size=(b, 3))
    t = np.zeros(b)
    for step in range(60):
        t = t + 0.02
        npos = pos + rng.normal(scale=0.05, size=pos.shape)
        nlead = lead + rng.normal(scale=0.05, size=lead.shape)
        speed = rng.uniform(0, 0.1, (b, n + 1)) * (rng.random((b, 1)) < 0.5)
        clear = rng.normal(size=(b, n, m))
        clear[rng.random((b, n, m)) < 0.3] = np.inf
        args = metrics.StepMeasures(
            time=t, pos_prev=pos, pos=npos, leader_prev=lead, leader=nlead, speed_all=speed,
            leader_far=rng.random(b) < 0.8, error=np.where(np.arange(b) % 2 == 0, 0.1, rng.uniform(0, 0.4, b)),
            inside_any=(rng.random(b) < 0.3) & (step % 30 < 8), collided=rng.random(b) < 0.05, clearance=clear,
            pairs=rng.uniform(0.1, 2, (b, p)), alpha=rng.uniform(-1, 1, (b, n)), beta=rng.uniform(-3.1, 3.1, (b, n)),
            moving=rng.random((b, n)) < 0.8, mu=rng.normal(size=(b, n, 3)), bank=rng.normal(size=(b, n)))
        _kernel_update(accs[0], 0.02, args)
        accs[1].update(0.02, args)
        if step == 30:
            mask = rng.random(b) < 0.3
            for acc in accs:
                acc.reset(mask)
        pos, lead = npos, nlead
    r1, r2 = accs[0].result(), accs[1].result()
    for k in r1:
        np.testing.assert_allclose(r1[k], r2[k], equal_nan=True, **TOL)
    assert np.isfinite(r1["reconfiguration_time"]).any() and (r1["local_minima"] > 0).any()
    assert (r1["stall_escapes"] > 0).any()
    for name in ("hold_anchor", "hold_time"):
        np.testing.assert_array_equal(getattr(accs[0], name), getattr(accs[1], name))
    assert (accs[0].hold_time > 0.02).any() and (accs[0].hold_time == 0).any()
    assert accs[0].formed_for(t).tolist() == pytest.approx(accs[1].formed_for(t).tolist(), abs=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_scaled_actions_is_the_float64_product_or_refuses(backend, dtype):
    """Backend.scaled_actions (parallel_env's one call for the followers' actions, a row each):
    μ = a · a_max exactly as numpy's float64 product, for rows of one dtype, of mixed dtypes and
    strided views, and None (the adapter's checked path) for NaN, inf, entries beyond the limit and
    rows whose length is not 3."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (3, 3)).astype(dtype)
    want = x.astype(np.float64)[None] * 6.0
    np.testing.assert_array_equal(backend.scaled_actions(tuple(x), 6.0, 1e6), want)
    mixed = (x[0], x[1].astype(np.float64), x[2].astype(np.float32))
    np.testing.assert_array_equal(backend.scaled_actions(mixed, 6.0, 1e6),
                                  np.array(mixed, dtype=np.float64)[None] * 6.0)
    wide = np.zeros((3, 6), dtype)
    wide[:, ::2] = x
    np.testing.assert_array_equal(backend.scaled_actions(tuple(wide[:, ::2]), 6.0, 1e6), want)
    for n in (1, 6):
        rows = tuple(rng.uniform(-1, 1, (n, 3)).astype(dtype))
        np.testing.assert_array_equal(backend.scaled_actions(rows, 6.0, 1e6),
                                      np.array(rows, dtype=np.float64)[None] * 6.0)
    for bad in (np.nan, np.inf, -np.inf, 2e6):
        y = x.copy()
        y[1, 2] = bad
        assert backend.scaled_actions(tuple(y), 6.0, 1e6) is None
    assert backend.scaled_actions(tuple(np.zeros((3, 2), dtype)), 6.0, 1e6) is None
    assert backend.scaled_actions((x[0], x[1], np.zeros(4, dtype)), 6.0, 1e6) is None


@needs_numba
@pytest.mark.parametrize("n", [1, 3, 6])
def test_the_accumulator_blocks_are_its_arrays(n):
    """The fused step passes the accumulator's nine blocks: the kernel's rebuild of its fields
    (_numba.metrics.metric_arrays) is every field's own memory, and a masked reset writes the fresh
    values of the reset lanes only, through the blocks."""
    import numba

    rebuild = numba.njit(lambda blocks: nmetrics.metric_arrays(blocks))
    b = 3
    acc = metrics.MetricsAccumulator(b, n, tol=0.2, hold=1.0, stall_speed=0.05, stall_time=2.0, goal_radius=0.5)
    assert len(acc.blocks) == 9
    for name, want, got in zip(metrics.MetricArrays._fields, acc.arrays, rebuild(acc.blocks)):
        assert got.__array_interface__["data"][0] == want.__array_interface__["data"][0], name
        assert (got.shape, got.dtype) == (want.shape, want.dtype), name
        assert getattr(acc, name) is want
    fresh = metrics.MetricsAccumulator(b, n, tol=0.2, hold=1.0, stall_speed=0.05, stall_time=2.0, goal_radius=0.5)
    for arr in acc.arrays:
        arr[...] = 7
    before = [arr.copy() for arr in acc.arrays]
    acc.reset(np.array([False, True, False]))
    for name, arr, new, old in zip(metrics.MetricArrays._fields, acc.arrays, fresh.arrays, before):
        np.testing.assert_array_equal(arr[1], new[1], err_msg=name)
        np.testing.assert_array_equal(arr[[0, 2]], old[[0, 2]], err_msg=name)


@needs_numba
def test_metrics_update_kernel_wraps_heading():
    from test_metrics import heading_wrap_check

    heading_wrap_check(_kernel_update)


@pytest.mark.parametrize("scenario,k", [("forest", 4), ("random", 2), ("paper", 0), ("paper", 6)])
def test_observation_kernels_equal_numpy(scenario, k, backend):
    from vapf_env.core import FormationCore

    core = FormationCore(scenario, num_envs=8, num_obstacle_obs=k)
    core.reset(seed=3)
    rng = np.random.default_rng(1)
    for step in range(40):
        core.step(rng.uniform(-1, 1, (8, core.num_followers, 3)) * core.config.a_max)
        state = core.state
        if step == 5:  # exact distance ties between neighbours
            pos = state.pos.copy()
            pos[0, 1] = pos[0, 0] + [0.5, 0.0, 0.0]
            pos[0, 2] = pos[0, 0] - [0.5, 0.0, 0.0]
            state = state.replace(pos=pos)
        fo, fo2 = backend.observe_followers(state), observation.observe_followers_numpy(state)
        lo, lo2 = backend.observe_leader(state), observation.observe_leader_numpy(state)
        assert fo.dtype == fo2.dtype == lo.dtype == lo2.dtype == np.float32
        assert fo.shape == fo2.shape and lo.shape == lo2.shape
        np.testing.assert_allclose(fo, fo2, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(lo, lo2, rtol=1e-6, atol=1e-7)
        assert np.array_equal(fo[..., -1:] != 0, fo2[..., -1:] != 0)


def _same_bits(x, y) -> bool:
    return x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x.view(np.int32), y.view(np.int32))


@pytest.mark.parametrize("scenario,k", [("forest", 4), ("random", 2), ("random", 30), ("paper", 0), ("paper", 6),
                                        ("wall", 4), ("hexagon9", 3)])
def test_observation_kernels_equal_numpy_bit_for_bit(scenario, k, backend):
    """The observations equal observe_followers_numpy / observe_leader_numpy bit for bit (the same
    divisions and roots; the K nearest obstacles selected in the stable sort's order), through
    exact δ ties between obstacles, ±0 offsets between followers, NaN positions, an infinite
    distance between followers and resets."""
    from vapf_env.core import FormationCore

    core = FormationCore(scenario, num_envs=16, num_obstacle_obs=k)
    core.reset(seed=3)
    rng = np.random.default_rng(1)
    for step in range(60):
        res = core.step(rng.uniform(-1, 1, (16, core.num_followers, 3)) * core.config.a_max)
        state = core.state
        if step % 7 == 3:  # obstacle 1 mirrors obstacle 0 about follower 0 (equal δ); ±0 coordinates
            c, p = state.obstacle_center.copy(), state.pos.copy()
            if c.shape[1] > 1:
                c[:, 1] = c[:, 0]
                c[:, 1, 1] = 2 * p[:, 0, 1] - c[:, 0, 1]
            p[0, 0, 2], p[0, 1, 2] = -0.0, 0.0
            state = state.replace(obstacle_center=c, pos=p)
        if step == 10:  # a NaN follower (its neighbours' distances are NaN: sorted after itself)
            p = state.pos.copy()
            p[1, 0, 0] = np.nan
            state = state.replace(pos=p)
        if step == 20:  # followers 0 and 1 an infinite distance apart (it ties with each one's own inf)
            p = state.pos.copy()
            p[2, 0, 0], p[2, 1, 0] = 1e308, -1e308
            state = state.replace(pos=p)
        assert _same_bits(backend.observe_followers(state), observation.observe_followers_numpy(state))
        assert _same_bits(backend.observe_leader(state), observation.observe_leader_numpy(state))
        done = res.terminated | res.truncated
        if done.any():
            core.reset(mask=done)


@pytest.mark.parametrize("scenario,leader", [("forest", "composite"), ("random", "conventional"), ("paper", "rigid"),
                                             ("paper", "agent"), ("wall", "composite")])
def test_fused_core_step_equals_numpy(scenario, leader, fast_backend):
    """FormationCore.step on the backend (the numba one fuses it into two kernels) equals the numpy
    reference step: rewards, flags, aircraft values and the episode metrics, through collisions
    and resets."""
    from vapf_env.core import FormationCore

    def run(be):
        core = FormationCore(scenario, num_envs=6, leader=leader, backend=be)
        core.reset(seed=4)
        rng = np.random.default_rng(0)
        out = []
        for k in range(150):
            a = rng.uniform(-1, 1, (6, core.num_followers, 3)) * core.config.a_max
            la = rng.uniform(-1, 1, (6, 3)) * core.config.a_max if leader == "agent" else None
            res = core.step(a, la)
            # copy now: the numpy accumulator keeps references to some result arrays, and a reset
            # writes into them
            out.append(copy.deepcopy(res))
            done = res.terminated | res.truncated
            if done.any():
                out.append([core.episode_metrics(i) for i in np.nonzero(done)[0]])
                core.reset(mask=done)
        return out

    got, want = run(fast_backend), run("numpy")
    assert len(got) == len(want)
    for g, w in zip(got, want):
        if isinstance(g, list):
            for mg, mw in zip(g, w):
                assert mg.keys() == mw.keys()
                np.testing.assert_allclose([float(x) for x in mg.values()], [float(x) for x in mw.values()],
                                           equal_nan=True, rtol=1e-9, atol=1e-9)
            continue
        for name in ("terminated", "truncated", "collided", "success"):
            assert np.array_equal(getattr(g, name), getattr(w, name)), name
        for name in ("reward", "formation_error", "mu", "leader_mu"):
            np.testing.assert_allclose(getattr(g, name), getattr(w, name), rtol=1e-9, atol=1e-9)
        assert g.aircraft.keys() == w.aircraft.keys()
        for k in g.aircraft:
            np.testing.assert_allclose(g.aircraft[k], w.aircraft[k], rtol=1e-9, atol=1e-9)


def test_clip_norm_kernel_equals_numpy(backend):
    rng = np.random.default_rng(12)
    x = rng.normal(size=(33, 4, 3)) * rng.choice([0.1, 10.0], size=(33, 4, 1))
    x[0, 0] = 0.0
    for arr in (x, x[:, 1], x[5, 2], x[:, ::2]):
        got = backend.clip_norm(arr, 2.0)
        want = laws.clip_norm(arr, 2.0)
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_allclose(got, want, **TOL)


def test_broadcast_inputs_equal_the_reference(backend):
    """Inputs of broadcast shapes (not the exact shapes the kernels index) are broadcast, not
    read as garbage: the reference's result."""
    rng = np.random.default_rng(13)
    g = Gains()
    field = _field(rng, 4, 3, floor=True, envelope="ellipsoid", inflate=0.0)
    p = _agents_near(rng, field, 4, 2)
    v = rng.normal(size=(4, 1, 3))  # broadcast over the agents
    f = rng.normal(size=(4, 2, 3))
    latch = np.zeros((4, 2, 3), np.int8)
    kw = dict(floor=True, r_drone=0.1, floor_length=0.8)
    mu1, _, _ = backend.avoidance(p, v, f, field, latch, g, **kw)
    mu2, _, _ = laws.avoidance(p, v, f, field, latch, g, **kw)
    np.testing.assert_array_equal(mu1, mu2)


# ----------------------------------------------------------------------------- ICP formation error (N > 6)
def _icp_kernel(rel, template, state):
    """The numba ICP fit (None where it declines), as the numba backend's formation_error calls it."""
    return formation_fit.icp_fit(rel, template, state)


def _icp_state_pair():
    return {}, {}


def _same_point_set(t, ra, rb):
    """Largest distance between the point sets t Raᵀ and t Rbᵀ: 0 where Ra and Rb differ by a
    symmetry of the template (then both are optimal rotations)."""
    d = np.linalg.norm((t @ ra.T)[:, None] - (t @ rb.T)[None], axis=2)
    return max(d.min(axis=1).max(), d.min(axis=0).max())


def _near_template(rng, t, rots, perms, noise):
    return np.stack([(t @ r.T)[p] for r, p in zip(rots, perms)]) + rng.normal(scale=noise, size=(len(rots),) + t.shape)


@needs_numba
@pytest.mark.parametrize("n", [7, 9, 27])
@pytest.mark.parametrize("template", ["thomson", "random"])
def test_icp_kernel_equals_reference(n, template):
    """formation_fit.icp_best (via formation_fit.icp_fit) equals metrics._icp_best_reference on
    random lanes and on lanes near the template (rotated, permuted, 1e-3 noise, turning a few
    degrees per call), over successive calls: call 0 and call 50 restart from the 32 fixed
    rotations, the others warm-start from the stored rotation. From call 1 on the near lanes are
    tracked (the stored rotation is set to the true one, as in a formation that starts on its
    template), and E is then at the noise level. (From the cold start of call 0 the ICP, the
    reference as much as the kernel, may end in a local optimum: a near-symmetric copy of the
    Thomson template or, for the asymmetric random template, another local fit; only equality
    is checked there.) The stored rotations agree: exactly for the asymmetric random template, up
    to a symmetry of the Thomson template (equal point sets R s) for that."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1000 + n + (template == "random"))
    t = metrics.thomson_template(n) if template == "thomson" else rng.normal(size=(n, 3))
    b, noise = 24, 1e-3
    near = np.arange(b) % 2 == 0
    rots = Rotation.random(int(near.sum()), random_state=n).as_matrix()
    spin = Rotation.from_rotvec(rng.normal(scale=0.05, size=(len(rots), 3))).as_matrix()
    perms = [rng.permutation(n) for _ in rots]
    s_k, s_r = _icp_state_pair()
    ss = float((t * t).sum())
    restarted = 0
    for call in range(6):
        if call == 1:  # track the near lanes from here on (the same state for both paths)
            prime = s_r["rot"].copy()
            prime[near] = rots
            s_k["rot"], s_r["rot"] = prime.copy(), prime.copy()
        if call == 3:  # skip ahead to the next restart call
            s_k["calls"] = s_r["calls"] = 50
        restarted += s_k.get("calls", 0) % 50 == 0
        rots = spin @ rots
        rel = rng.normal(size=(b, n, 3))
        rel[near] = _near_template(rng, t, rots, perms, noise)
        got = _icp_kernel(rel, t, s_k)
        want = metrics._icp_best_reference(rel, t, s_r)
        assert got is not None and s_k["calls"] == s_r["calls"]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        e = np.sqrt(np.maximum((rel * rel).sum(axis=(1, 2)) + ss - 2 * got, 0.0) / n)
        if call > 0:
            assert np.all(e[near] > 0.3 * noise) and np.all(e[near] < 4 * noise), e[near]
        assert np.all(e[~near] > 50 * noise)
        for i in range(b):
            if template == "random":
                np.testing.assert_allclose(s_k["rot"][i], s_r["rot"][i], rtol=0, atol=1e-7)
            else:
                assert _same_point_set(t, s_k["rot"][i], s_r["rot"][i]) < 1e-7
            r = s_k["rot"][i]
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(r) > 0
    assert restarted == 2


@needs_numba
@pytest.mark.parametrize("n", [9, 27])
def test_icp_kernel_batch_equals_single_lanes(n):
    """A batch of B equals B single-lane calls bit for bit (score and stored rotation), over a
    restart call, warm-started calls and the call-50 restart."""
    rng = np.random.default_rng(77 + n)
    t = metrics.thomson_template(n)
    b = 10
    rel = t[None] + rng.normal(scale=0.3, size=(b, n, 3))
    rel[::3] = rng.normal(size=(len(rel[::3]), n, 3))
    whole = {}
    lanes = [{} for _ in range(b)]
    for call in range(4):
        if call == 2:
            whole["calls"] = 50
            for s in lanes:
                s["calls"] = 50
        got = _icp_kernel(rel, t, whole)
        for i in range(b):
            one = _icp_kernel(rel[i:i + 1], t, lanes[i])
            assert one[0] == got[i]
            assert np.array_equal(lanes[i]["rot"][0], whole["rot"][i])
        rel = rel + rng.normal(scale=0.05, size=rel.shape)


@needs_numba
def test_icp_kernel_degenerate_configurations():
    """Rank-deficient correlations (all drones at the leader or at one point, on a line, in a
    plane), the exact template (E = 0) and coincident drones: equal to the reference."""
    from scipy.spatial.transform import Rotation

    n = 9
    t = metrics.thomson_template(n)
    rng = np.random.default_rng(5)
    r = Rotation.random(random_state=3).as_matrix()
    lanes = [np.zeros((n, 3)), np.tile([0.3, -0.2, 0.5], (n, 1)),
             np.outer(rng.normal(size=n), [1.0, 2.0, -0.5]), np.c_[rng.normal(size=(n, 2)), np.zeros(n)],
             (t @ r.T)[rng.permutation(n)], 0.5 * t, t[[0, 0, 1, 2, 3, 4, 5, 6, 7]], -t]
    rel = np.array(lanes)
    s_k, s_r = _icp_state_pair()
    for _ in range(2):
        got = _icp_kernel(rel, t, s_k)
        want = metrics._icp_best_reference(rel, t, s_r)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    e = metrics.formation_error(rel, t)
    assert e[4] < 1e-7 and e[5] == pytest.approx(0.5, abs=1e-9)


@needs_numba
def test_icp_kernel_declines_non_finite_offsets():
    """NaN, inf or huge offsets: the kernel declines (state untouched) and formation_error behaves as
    the numpy/scipy code always did (scipy rejects the cost matrix)."""
    t = metrics.thomson_template(9)
    for bad in (np.nan, np.inf, 1e200):
        rel = np.repeat(t[None], 3, axis=0)
        rel[1, 2, 0] = bad
        state = {"calls": 7, "rot": np.repeat(np.eye(3)[None], 3, axis=0)}
        before = copy.deepcopy(state)
        assert _icp_kernel(rel, t, state) is None
        assert state["calls"] == before["calls"] and np.array_equal(state["rot"], before["rot"])
        from vapf_env.backend import NumbaBackend

        for fe in (metrics.formation_error, NumbaBackend().formation_error):
            with np.errstate(over="ignore"), pytest.raises(ValueError):
                fe(rel, t, state=state)


def test_formation_error_n9_kernel_equals_numpy(backend):
    """formation_error for N > 6 on the backend equals the numpy/scipy reference, state included."""
    rng = np.random.default_rng(9)
    t = metrics.thomson_template(9)
    rel = t[None] + rng.normal(scale=0.2, size=(40, 9, 3))
    s_k, s_n = _icp_state_pair()
    got = [backend.formation_error(rel + k * 0.01, t, state=s_k) for k in range(3)]
    want = [metrics.formation_error(rel + k * 0.01, t, state=s_n) for k in range(3)]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert s_k["calls"] == s_n["calls"] == 3 and s_k["rot"].shape == s_n["rot"].shape == (40, 3, 3)


@needs_numba
@pytest.mark.parametrize("n", [1, 2, 5, 9, 27])
def test_assignment_kernel_is_optimal(n):
    """formation_fit._assign is an exact minimum-cost assignment (scipy's total cost), on random costs,
    on small integer costs (many ties) and where every row's minimum is in its own column."""
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(n)
    work = (np.empty(n + 1), np.empty(n + 1), np.empty(n + 1, np.int64), np.empty(n + 1, np.int64),
            np.empty(n + 1), np.empty(n + 1, np.bool_), np.empty(n, np.bool_))
    col = np.empty(n, np.int64)
    for k in range(60):
        if k % 3 == 0:
            cost = rng.random((n, n))
        elif k % 3 == 1:
            cost = rng.integers(0, 3, (n, n)).astype(float)
        else:
            cost = rng.random((n, n)) + 10.0
            cost[np.arange(n), rng.permutation(n)] = rng.random(n)
        assert formation_fit._assign(cost, n, *work, col)
        assert sorted(col.tolist()) == list(range(n))
        r, c = linear_sum_assignment(cost)
        assert cost[np.arange(n), col].sum() == pytest.approx(cost[r, c].sum(), rel=1e-12, abs=1e-12)


@needs_numba
def test_kabsch_kernel_equals_svd():
    """formation_fit._kabsch: max over proper rotations of tr(RᵀH) as metrics._kabsch_score (LAPACK
    SVD) to 1e-12 |H|, with a proper rotation attaining it, on random, reflected, scaled and
    rank-deficient H."""
    rng = np.random.default_rng(21)
    hs = [rng.normal(size=(3, 3)) * s for s in (1e-8, 1.0, 1e6) for _ in range(30)]
    hs += [np.diag([1.0, -1.0, 1.0]) @ rng.normal(size=(3, 3)) for _ in range(10)]
    u, _, vt = np.linalg.svd(rng.normal(size=(3, 3)))
    for sv in ([3, 2, 0], [3, 0, 0], [0, 0, 0], [2, 2, 2], [2, 1, 1], [1, 1e-9, 0], [1, 1e-7, 1e-8], [1, 1, 1e-14]):
        hs += [u @ np.diag(sv) @ vt, u @ np.diag(sv) @ vt @ np.diag([1.0, 1.0, -1.0])]
    w, vv, rot = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for h in hs:
        score = formation_fit._kabsch(np.ascontiguousarray(h), w, vv, rot)
        want, _ = metrics._kabsch_score(np.eye(3), h)
        scale = max(np.abs(h).max(), 1e-300)
        assert abs(score - want) <= 1e-12 * scale
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) > 0
        assert abs(np.trace(rot.T @ h) - score) <= 1e-12 * scale


@needs_numba
def test_fast_atan2_matches_math_atan2():
    """flight._atan2 (the flight angles' atan2 through atan(y/x)): the quadrants, signed zeros,
    infinities and NaN of math.atan2, and within 2 ulp of it elsewhere."""
    import math

    vals = [0.0, -0.0, 1e-300, -1e-300, 5e-324, -5e-324, 1.0, -1.0, 3.7, -2.5, 1e300, -1e300, np.inf, -np.inf,
            np.nan]
    for y in vals:
        for x in vals:
            a, b = flight._atan2(y, x), math.atan2(y, x)
            if b != b:
                assert a != a, (y, x)
            elif b == 0.0 or abs(b) in (math.pi, math.pi / 2, math.pi / 4, 3 * math.pi / 4):
                assert a == b and math.copysign(1.0, a) == math.copysign(1.0, b), (y, x, a, b)
            else:
                assert abs(a - b) <= 2 * np.spacing(abs(b)), (y, x, a, b)
    rng = np.random.default_rng(3)
    ys = rng.normal(0, 1, 5000) * 10.0 ** rng.uniform(-8, 8, 5000)
    xs = rng.normal(0, 1, 5000) * 10.0 ** rng.uniform(-8, 8, 5000)
    for y, x in zip(ys, xs):
        b = math.atan2(y, x)
        assert abs(flight._atan2(y, x) - b) <= 2 * np.spacing(abs(b)), (y, x)


@needs_numba
def test_flight3_block_passes_equal_the_scalar_atan2():
    """flight.flight3 runs its three atan2 as vectorised passes over blocks of rows, with
    math.atan2 only where a row has a zero or non-finite input: every angle equals flight._atan2
    on that row bit for bit (signed zeros included), across block boundaries and through still,
    vertical, huge, inf and NaN velocities; and _atan is math.atan to 1 ulp with its specials."""
    import math

    rng = np.random.default_rng(11)
    b, n = flight.FLIGHT_BLOCK // 3 * 2 + 5, 3  # several blocks, the last one partial
    v = rng.normal(size=(b, n, 3)) * 10.0 ** rng.uniform(-3, 3, (b, n, 1))
    mu = rng.normal(size=(b, n, 3)) * 4
    special = [(0.0, 0.0, 0.0), (0.0, 0.0, 2.0), (0.0, 0.0, -2.0), (-0.0, 0.0, 1.0), (1e-7, 0.0, 0.0),
               (-3.0, 0.0, 0.0), (-3.0, -0.0, 0.5), (1e300, 1e300, 0.0), (np.inf, 1.0, 0.0), (np.nan, 0.0, 1.0),
               (2.0, -1e-300, 0.0), (-1e-300, 5.0, -1.0)]
    for k, row in enumerate(special):
        v[k * 7 % b, k % n] = row
    mu[3, 1] = (0.0, 0.0, -9.81)  # normal = 0 at level flight: atan2(lateral, 0)
    mu[5, 2] = (np.nan, 0.0, 0.0)
    out = [np.empty((b, n)) for _ in range(6)]
    flight.flight3(v, mu, (1.0, 9.81, 0.05), tuple(out), (0, b))
    alpha, beta, speed, bank, lift, thrust = out

    def same(x, y):
        return (x != x and y != y) or (x == y and math.copysign(1.0, x) == math.copysign(1.0, y))

    for bi in range(b):
        for k in range(n):
            vx, vy, vz = v[bi, k]
            s = math.sqrt(vx * vx + vy * vy + vz * vz)
            horiz = math.sqrt(vx * vx + vy * vy)
            slow = s < 1e-6
            assert same(alpha[bi, k], 0.0 if slow else flight._atan2(vz, horiz)), (bi, k, v[bi, k])
            assert same(beta[bi, k], 0.0 if slow else flight._atan2(vy, vx)), (bi, k, v[bi, k])
            cb = vx / horiz if (horiz > 0 and not slow) else 1.0
            sb = vy / horiz if (horiz > 0 and not slow) else 0.0
            ca = 1.0 if slow else horiz / s
            sa = 0.0 if slow else vz / s
            mx, my, mz = mu[bi, k]
            along = mx * cb + my * sb
            lateral = my * cb - mx * sb
            normal = (mz + 9.81) * ca - along * sa
            assert same(bank[bi, k], flight._atan2(lateral, normal)), (bi, k)
    finite = np.isfinite(v).all(axis=2)
    np.testing.assert_array_equal(speed[finite], np.sqrt((v[finite] ** 2).sum(axis=1)))
    for x in [0.0, -0.0, 1e-310, 0.3, 0.66, 0.6600000000000001, 1.0, 2.414213562373095, 2.4142135623730954,
              1e8, 1e300, np.inf, -np.inf, np.nan] + list(rng.normal(0, 1, 2000) * 10.0 ** rng.uniform(-6, 6, 2000)):
        for y in (x, -x):
            a, want = flight._atan(y), math.atan(y)
            assert same(a, want) or abs(a - want) <= np.spacing(abs(want)), (y, a, want)


def test_normalised_is_clip_norm_then_divide(backend):
    """normalised (the numba kernel clip_norm_over, also on threads) equals the reference's
    clip_norm followed by /= limit bit for bit, through zero, huge, NaN and inf rows."""
    rng = np.random.default_rng(5)
    x = rng.normal(0, 4, (700, 3, 3))
    x[0, 0] = 0.0
    x[1, 1] = [1e300, -1e300, 3.0]
    x[2, 2] = [np.nan, 1.0, 0.0]
    x[3, 0] = [np.inf, 0.0, 0.0]
    want = laws.clip_norm(x, 6.0)
    want /= 6.0
    got = backend.normalised(x, 6.0)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    if backend.name == "numba":
        _numba.set_num_threads(2)
        try:
            got2 = backend.normalised(x, 6.0)
        finally:
            _numba.set_num_threads(None)
        assert np.array_equal(got2.view(np.int64), want.view(np.int64))
    sub = x[:, :, ::1][::2]  # a non-contiguous view takes the same kernel on a copy
    assert np.array_equal(backend.normalised(sub, 6.0).view(np.int64), want[::2].view(np.int64))
    for bad in (0.0, -1.0, np.nan, np.inf, True, "6"):
        with pytest.raises(ValueError, match="limit"):
            backend.normalised(x, bad)
    ref = laws.clip_norm(x[:5], 6)  # an int limit too
    ref /= 6
    assert np.array_equal(backend.normalised(x[:5], 6).view(np.int64), ref.view(np.int64))


def test_a_changed_kernel_source_drops_the_whole_numba_cache(tmp_path):
    """vapf_env._numba.drop_stale_cache: cached kernels of every module go when any source changes
    (a kernel carries the kernels it calls from other modules), and stay while none does."""
    nb = pytest.importorskip("vapf_env._numba")
    src, cache = tmp_path / "src", tmp_path / "src" / "__pycache__"
    src.mkdir()
    (src / "a.py").write_text("x = 1\n")
    (src / "b.py").write_text("y = 2\n")
    cache.mkdir()
    for name in ("a.f-1.py311.nbi", "a.f-1.py311.1.nbc", "b.g-3.py311.nbi"):
        (cache / name).write_text("cached")
    assert nb.drop_stale_cache(src, cache)  # no stamp yet: dropped
    assert not list(cache.glob("*.nb*"))
    (cache / "b.g-3.py311.nbi").write_text("cached")
    assert not nb.drop_stale_cache(src, cache) and (cache / "b.g-3.py311.nbi").exists()  # unchanged: kept
    (src / "a.py").write_text("x = 3\n")  # another module changed
    assert nb.drop_stale_cache(src, cache) and not (cache / "b.g-3.py311.nbi").exists()


def test_the_cache_is_warm_only_with_kernels_of_the_current_sources(tmp_path):
    """vapf_env._numba.cache_is_warm (vapf-eval announces a cold cache): False without a stamp,
    without a cached kernel, or after a source changed; True with both for the current sources."""
    nb = pytest.importorskip("vapf_env._numba")
    src, cache = tmp_path / "src", tmp_path / "src" / "__pycache__"
    src.mkdir()
    (src / "a.py").write_text("x = 1\n")
    assert not nb.cache_is_warm(src, cache)  # no cache folder
    nb.drop_stale_cache(src, cache)  # writes the stamp
    assert not nb.cache_is_warm(src, cache)  # a stamp, no kernel yet
    (cache / "a.f-1.py311.nbi").write_text("cached")
    assert nb.cache_is_warm(src, cache)
    (src / "a.py").write_text("x = 2\n")
    assert not nb.cache_is_warm(src, cache)
    nb.drop_stale_cache(src, cache)
    assert not nb.cache_is_warm(src, cache)  # the stale kernel went with the new stamp


@pytest.mark.parametrize("hold", [True, False])
def test_escape_timer_equals_its_reference(hold, backend):
    """Backend.escape_timer (the numba kernel) equals vapf_env.step.escape_timer bit for bit: the
    formation's stall timer (NaN and inf included), the hold timer beyond its grace where ``hold``,
    and the hold escapes it counts (at, just before and just after each multiple of the escape time)."""
    from vapf_env import step

    rng = np.random.default_rng(11)
    b, n = 400, 3
    dt, esc, grace = 0.04, 1.0, 3.0
    stall = rng.choice([0.0, 0.04, 0.5, 0.96, 1.0, 1.02, 2.0, 2.03, np.inf, np.nan], size=(b, n + 1))
    hold_time = grace + rng.choice([-0.04, 0.0, 0.96, 1.0, 1.0 + 1e-12, 1.02, 1.04, 2.0, 7.0, np.nan, np.inf], size=b)
    escapes = rng.integers(0, 3, b)
    c = (hold, grace, dt, esc)
    want_esc = escapes.copy()
    want = step.escape_timer(stall, hold_time, want_esc, c)
    got_esc = escapes.copy()
    got = backend.escape_timer(stall, hold_time, got_esc, c)
    assert got.dtype == np.float64 and got.shape == (b,)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(got_esc, want_esc)
    if hold:
        assert (want_esc > escapes).any()  # some lanes triggered
    if backend.name == "numba":  # the kernel writes hold_escapes: a wrong one is refused, not overrun
        with pytest.raises(ValueError, match="hold_escapes"):
            backend.escape_timer(stall, hold_time, escapes[:-1], c)
        with pytest.raises(ValueError, match="hold_escapes"):
            backend.escape_timer(stall, hold_time, escapes.astype(np.int32), c)
