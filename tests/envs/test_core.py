"""Dynamics and geometry of the core."""

import math

import numpy as np
import pytest

from helpers import LEGACY_MODEL
from vapf_env import laws
from vapf_env.core import FormationCore
from vapf_env.dynamics import aircraft_mapping, integrate
from vapf_env.geometry import collisions, cylinder_distance, pair_distances


# ----------------------------------------------------------------------------- dynamics
def test_constant_acceleration_matches_closed_form():
    dt, k = 0.01, 50
    a = np.array([[[0.3, -0.2, 0.1]]])
    p = np.zeros((1, 1, 3))
    v = np.array([[[0.1, 0.0, 0.0]]])
    p0, v0 = p.copy(), v.copy()
    for _ in range(k):
        p, v, _ = integrate(p, v, a, dt=dt, a_max=10, v_max=100)
    t = k * dt
    np.testing.assert_allclose(v, v0 + a * t, rtol=0, atol=1e-12)
    # semi-implicit Euler: p_k = p0 + v0 t + a dt² k(k+1)/2
    np.testing.assert_allclose(p, p0 + v0 * t + a * dt * dt * k * (k + 1) / 2, rtol=0, atol=1e-12)
    # and it converges to the closed form p0 + v0 t + a t²/2 with error a t dt / 2
    np.testing.assert_allclose(p, p0 + v0 * t + 0.5 * a * t * t, atol=np.abs(a).max() * t * dt)


def test_substeps_refine_integration():
    a = np.array([[[1.0, 0.0, 0.0]]])
    p1, _, _ = integrate(np.zeros((1, 1, 3)), np.zeros((1, 1, 3)), a, dt=0.1, a_max=10, v_max=10, substeps=10)
    exact = 0.5 * 0.1**2
    p0, _, _ = integrate(np.zeros((1, 1, 3)), np.zeros((1, 1, 3)), a, dt=0.1, a_max=10, v_max=10)
    assert abs(p1[0, 0, 0] - exact) < abs(p0[0, 0, 0] - exact)


def test_acceleration_and_speed_are_norm_clipped_in_3d():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(64, 3, 3)) * 20
    v = rng.normal(size=(64, 3, 3)) * 5
    p = np.zeros_like(v)
    _, v1, mu_c = integrate(p, v, mu, dt=0.02, a_max=6.0, v_max=3.0)
    assert np.all(laws.norm(mu_c) <= 6.0 + 1e-12)
    assert np.all(laws.norm(v1) <= 3.0 + 1e-12)
    # direction is preserved by a norm clip (not a per-axis clip)
    big = laws.norm(mu) > 6
    cos = (mu * mu_c).sum(-1) / (laws.norm(mu) * laws.norm(mu_c))
    np.testing.assert_allclose(cos[big], 1.0, atol=1e-12)
    np.testing.assert_allclose(laws.norm(mu_c)[big], 6.0, atol=1e-12)
    # small vectors are untouched
    small = np.full((1, 1, 3), 0.1)
    assert np.array_equal(laws.clip_norm(small, 6.0), small)


def test_aircraft_mapping_hover_and_level_turn():
    g = 9.81
    # level flight along +x, no acceleration: lift = m g, no bank, thrust = drag
    v = np.array([[2.0, 0.0, 0.0]])
    out = aircraft_mapping(v, np.zeros((1, 3)), mass=1.0, gravity=g, drag_coeff=0.05)
    assert out["bank"][0] == pytest.approx(0.0)
    assert out["lift"][0] == pytest.approx(g)
    assert out["thrust"][0] == pytest.approx(0.05 * 4.0)
    # a lateral acceleration a_y at level flight banks by atan(a_y / g)
    out = aircraft_mapping(v, np.array([[0.0, 3.0, 0.0]]), gravity=g)
    assert out["bank"][0] == pytest.approx(math.atan(3.0 / g))
    assert out["lift"][0] == pytest.approx(math.hypot(3.0, g))
    # forward acceleration raises thrust
    out = aircraft_mapping(v, np.array([[1.5, 0.0, 0.0]]), gravity=g, drag_coeff=0.0)
    assert out["thrust"][0] == pytest.approx(1.5)
    # at rest alpha = beta = 0
    out = aircraft_mapping(np.zeros((1, 3)), np.zeros((1, 3)))
    assert out["alpha"][0] == 0.0 and out["beta"][0] == 0.0


# ----------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("envelope", ["ellipsoid", "sphere"])
def test_inflated_cylinder_surface_lies_inside_envelope(envelope):
    rng = np.random.default_rng(1)
    r, h, r_d = 0.5, 2.0, 0.1
    ri, hi = r + r_d, h / 2 + r_d
    # points on the side, the caps and the rims of the inflated cylinder
    th = rng.uniform(0, 2 * np.pi, 2000)
    z = rng.uniform(-hi, hi, 2000)
    side = np.stack([ri * np.cos(th), ri * np.sin(th), z], 1)
    rad = ri * np.sqrt(rng.uniform(0, 1, 2000))
    cap = np.stack([rad * np.cos(th), rad * np.sin(th), np.sign(z) * hi], 1)
    rim = np.stack([ri * np.cos(th), ri * np.sin(th), np.sign(z) * hi], 1)
    pts = np.concatenate([side, cap, rim]) + np.array([3.0, -1.0, 0.8])
    field = laws.obstacle_field(np.array([[[3.0, -1.0, 0.8]]]), np.array([[r]]), np.array([[h]]),
                                np.array([[True]]), r_drone=r_d, floor=False, envelope=envelope)
    c = field.center
    dx, dy, dz = (pts[:, k] - c[0, 0, k] for k in range(3))
    rho = np.sqrt((dx**2 + dy**2) / field.a[0, 0] ** 2 + dz**2 / field.b[0, 0] ** 2)
    assert rho.max() <= 1 + 1e-12
    # the rim touches the ellipsoid exactly (minimum volume); the sphere is circumscribed too
    assert rho.max() == pytest.approx(1.0, abs=1e-9)


def test_clearance_sign_and_normal():
    field = laws.obstacle_field(np.zeros((1, 1, 3)), np.array([[0.5]]), np.array([[2.0]]), np.array([[True]]),
                                r_drone=0.1, floor=False)
    a, b = field.a[0, 0], field.b[0, 0]
    pts = np.array([[[0.5 * a, 0, 0], [2 * a, 0, 0], [0, 0, 3 * b], [0, 1.5 * a, 0]]])
    _, delta, n = laws.clearance(pts, field)
    assert delta[0, 0, 0] == laws.CLEARANCE_FLOOR  # inside: clipped
    assert delta[0, 1, 0] == pytest.approx(1.0)
    assert delta[0, 2, 0] == pytest.approx(2.0)
    assert delta[0, 3, 0] == pytest.approx(0.5)
    assert n[0][0, 1, 0] == pytest.approx(1.0) and n[2][0, 2, 0] == pytest.approx(1.0)
    assert n[1][0, 3, 0] == pytest.approx(1.0)


def _brute_distance(p, c, r, h):
    # dense sampling of the solid cylinder's surface
    th = np.linspace(0, 2 * np.pi, 721)
    z = np.linspace(-h / 2, h / 2, 201)
    T, Z = np.meshgrid(th, z)
    side = np.stack([r * np.cos(T), r * np.sin(T), Z], -1).reshape(-1, 3)
    rr = np.linspace(0, r, 101)
    R, T2 = np.meshgrid(rr, th)
    caps = [np.stack([R * np.cos(T2), R * np.sin(T2), np.full_like(R, s * h / 2)], -1).reshape(-1, 3) for s in (-1, 1)]
    surf = np.concatenate([side] + caps) + c
    return np.linalg.norm(surf - p, axis=1).min()


def test_cylinder_distance_matches_brute_force():
    rng = np.random.default_rng(2)
    c, r, h = np.array([1.0, 2.0, 1.0]), 0.6, 2.0
    pts = c + rng.uniform(-2.0, 2.0, size=(40, 3))
    d = cylinder_distance(pts[None], c[None, None], np.array([[r]]), np.array([[h]]))[0, :, 0]
    for p, dist in zip(pts, d):
        brute = _brute_distance(p, c, r, h)
        inside = np.hypot(*(p - c)[:2]) < r and abs(p[2] - c[2]) < h / 2
        if inside:
            assert dist < 0 and abs(dist) == pytest.approx(brute, abs=0.02)
        else:
            assert dist == pytest.approx(brute, abs=0.02)


def test_collision_tests():
    c = np.array([[[0.0, 0.0, 1.0]]])
    r, h, act = np.array([[0.5]]), np.array([[2.0]]), np.array([[True]])
    rd = 0.1
    # just outside / just inside the sphere-swept cylinder, floor, and drone pairs
    p_free = np.array([[[0.61, 0.0, 1.0], [3.0, 0.0, 1.0], [5.0, 0.0, 1.0]]])
    assert not collisions(p_free, c, r, h, act, r_drone=rd, floor=True)[0][0]
    p_hit = np.array([[[0.59, 0.0, 1.0], [3.0, 0.0, 1.0], [5.0, 0.0, 1.0]]])
    assert collisions(p_hit, c, r, h, act, r_drone=rd, floor=True)[0][0]
    # the corner: a sphere near the rim but outside the Minkowski sum does not collide
    corner = 0.5 + 0.1 / np.sqrt(2) + 0.01
    p_corner = np.array([[[corner, 0.0, 2.0 + 0.1 / np.sqrt(2) + 0.0], [3.0, 0, 1], [5.0, 0, 1]]])
    assert not collisions(p_corner, c, r, h, act, r_drone=rd, floor=True)[0][0]
    # inactive obstacles never collide
    assert not collisions(p_hit, c, r, h, np.array([[False]]), r_drone=rd, floor=True)[0][0]
    p_floor = np.array([[[3.0, 0.0, 0.05], [5.0, 0.0, 1.0], [7.0, 0.0, 1.0]]])
    assert collisions(p_floor, c, r, h, act, r_drone=rd, floor=True)[0][0]
    assert not collisions(p_floor, c, r, h, act, r_drone=rd, floor=False)[0][0]
    p_pair = np.array([[[3.0, 0.0, 1.0], [3.19, 0.0, 1.0], [7.0, 0.0, 1.0]]])
    assert collisions(p_pair, c, r, h, act, r_drone=rd, floor=True)[0][0]
    np.testing.assert_allclose(pair_distances(p_pair)[0], [0.19, 4.0, 3.81])


def test_moving_obstacles_move_with_constant_velocity():
    from vapf_env.core import FormationCore

    core = FormationCore("moving", num_envs=1)
    core.reset(seed=0)
    c0 = core.state.obstacle_center.copy()
    vel = core.state.obstacle_vel.copy()
    for _ in range(50):
        core.step(np.zeros((1, 3, 3)))
    np.testing.assert_allclose(core.state.obstacle_center, c0 + vel * 50 * core.config.dt, atol=1e-12)
    assert np.abs(vel).sum() > 0


def test_leader_far_branch_is_conic():
    from vapf_env.config import Gains

    g = Gains()
    p_t = np.zeros((1, 3))
    for dist in (3.0, 10.0, 50.0):
        f = laws.leader_force(np.array([[dist, 0, 0]]), np.zeros((1, 3)), p_t, np.zeros((1, 3)), g)
        assert laws.norm(f)[0] == pytest.approx(g.k_t * g.d)
    f = laws.leader_force(np.array([[1.0, 0, 0]]), np.zeros((1, 3)), p_t, np.zeros((1, 3)), g)
    assert f[0, 0] == pytest.approx(-g.k_t)


def test_follower_force_equilibrium_radius():
    """SPEC §3: with the paper's gains the unobstructed equilibrium radius is about 1.13 r_a."""
    from vapf_env.config import Gains

    g = Gains()
    ang = 2 * np.pi * np.arange(3) / 3
    # radial force balance on a triangle of radius R: k_s R (R² - r_a²) = k_r / (√3 R²)
    rs = np.linspace(1.0, 1.3, 3001)
    forces = []
    for r in rs:
        p = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(3)], 1)[None]
        f = laws.follower_force(p, np.zeros_like(p), np.zeros((1, 3)), np.zeros((1, 3)), g)
        forces.append((f[0, 0] * p[0, 0]).sum() / r)
    r_eq = rs[np.argmin(np.abs(forces))]
    assert 1.10 < r_eq < 1.16


def test_removed_reward_weights_load_only_as_zero():
    """The config.json of the model shipped until 0.4 names the removed weights radial, residual_l1
    and slot with the value 0: it loads (they are dropped); a non-zero value names the key and the tag."""
    import json

    from vapf_env.config import EnvConfig, RewardWeights

    legacy = LEGACY_MODEL.parent / "config.json"
    saved = json.loads(legacy.read_text())["env_config"]
    assert {"radial", "residual_l1", "slot"} <= set(saved["reward"])
    cfg = EnvConfig.from_dict(saved)
    assert cfg.reward == RewardWeights(formation=1.0, collision=100, progress=0, effort=0.01, residual=0)
    assert EnvConfig.from_dict(cfg.to_dict()) == cfg
    for key in ("radial", "residual_l1", "slot"):
        for bad in (0.5, -1.0, "0", True):
            with pytest.raises(ValueError, match=f"RewardWeights.{key}=.*removed.*v0.1-lab"):
                RewardWeights.from_dict({key: bad})
        with pytest.raises(ValueError, match=key):
            EnvConfig.from_dict({"reward": {key: 0.1}})
    with pytest.raises(KeyError, match="unknown field"):
        RewardWeights.from_dict({"radial_l2": 0.0})
    with pytest.raises(TypeError):
        RewardWeights(radial=0.0)


def test_backend_is_chosen_once_and_kept_by_the_core():
    """The process-wide backend comes from VAPF_BACKEND (VAPF_NO_NUMBA=1 means numpy), use_backend
    changes it for a block, and a core keeps the backend it was built with."""
    import os
    import subprocess
    import sys

    from vapf_env import backend

    with backend.use_backend("numpy") as b:
        assert backend.get_backend() is b and b.name == "numpy"
        core = FormationCore("paper")
        other = FormationCore("paper", backend=backend.available_backends()[0])
    assert core.backend.name == "numpy" and other.backend.name == backend.available_backends()[0]
    assert backend.get_backend().name == backend.DEFAULT
    with pytest.raises(ValueError, match="unknown backend"):
        backend.set_backend("cuda")
    with pytest.raises(TypeError, match="backend must be"):
        FormationCore("paper", backend=3)
    probe = "import vapf_env.backend as b; print(b.get_backend().name)"
    for env, want in (({"VAPF_BACKEND": "numpy"}, "numpy"), ({"VAPF_NO_NUMBA": "1"}, "numpy"),
                      ({"VAPF_BACKEND": "Numba", "VAPF_NO_NUMBA": "1"}, "contradicts"),
                      ({"VAPF_BACKEND": "jax"}, "must be one of")):
        run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                             env={**os.environ, "VAPF_BACKEND": "", "VAPF_NO_NUMBA": "", **env})
        assert want in run.stdout + run.stderr, (env, run.stdout, run.stderr[-500:])


def test_a_state_assigned_to_the_core_is_taken_with_contiguous_arrays():
    """State.contiguous: every array a writeable, aligned, C-contiguous ndarray of its field's
    dtype (the kernels are compiled for those; any other layout, writeability or dtype would be
    compiled for anew), the same values; the core's own states are already (returned as they are);
    ``core.state = s`` takes ``s.contiguous()``."""
    from vapf_env.state import ARRAY_DTYPES

    core = FormationCore("paper", num_envs=2, backend="numpy")
    core.reset(seed=0)
    s = core.state
    assert s.contiguous() is s
    ro = s.vel.copy()
    ro.setflags(write=False)
    odd = s.replace(pos=np.asfortranarray(s.pos), vel=ro, leader_pos=s.leader_pos.astype(np.float32),
                    obstacle_radius=np.repeat(s.obstacle_radius, 2, axis=1)[:, ::2], step=s.step.astype(np.int32),
                    leader_latch=s.leader_latch.astype(np.int64))
    core.state = odd
    got = core.state
    assert got is not odd
    for name, dtype in ARRAY_DTYPES.items():
        x = getattr(got, name)
        assert type(x) is np.ndarray and x.dtype == dtype and x.flags.carray, name
        assert np.array_equal(x, getattr(odd, name)), name
        if getattr(odd, name).flags.carray and getattr(odd, name).dtype == dtype:
            assert x is getattr(odd, name), name  # (only the others are copied)
    assert got.target is odd.target and got.config is odd.config
    core.step(np.zeros((2, 3, 3)))  # and it steps


def test_a_state_assigned_to_the_core_must_fit_it():
    """``core.state = s``: a State of this core's B, N and M with finite floats, else an error
    naming what is wrong (not a failure deep in a kernel at the next step)."""
    core = FormationCore("paper", num_envs=2, backend="numpy")
    core.reset(seed=0)
    s = core.state
    with pytest.raises(TypeError, match="must be a vapf_env.State, got dict"):
        core.state = {"pos": s.pos}
    with pytest.raises(ValueError, match=r"pos must have shape \(2, 3, 3\)"):
        core.state = s.replace(pos=s.pos[:1])
    with pytest.raises(ValueError, match=r"obstacle_radius must have shape \(2, 3\)"):
        core.state = s.replace(obstacle_radius=s.obstacle_radius[:, :2])
    bad = s.vel.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="vel contains NaN or inf"):
        core.state = s.replace(vel=bad)
    assert core.state is s  # unchanged by the refused ones
