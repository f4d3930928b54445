"""The edge-on teacher (agents.residual.EdgeOnTeacher) and the residual fade scope."""

from __future__ import annotations

import dataclasses
import itertools
import types

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents import CompositeVAPF  # noqa: E402
from helpers import moved_core  # noqa: E402
from agents.residual import CheckpointMismatch, EdgeOnTeacher, ResidualPolicy  # noqa: E402
from train.eval import make_policy, rollout  # noqa: E402
from train.train import parse_args  # noqa: E402
from vapf_env import laws  # noqa: E402
from vapf_env.metrics import formation_radius
from vapf_env.observation import follower_layout, observe_followers  # noqa: E402
from vapf_env.config import ResidualConfig  # noqa: E402
from vapf_env.residual import fade_weights, shape_residual  # noqa: E402
from vapf_env.vec_env import VecFormationEnv  # noqa: E402


def _moved_state(scenario="forest", seeds=(0, 1, 2), steps=150):
    return moved_core(scenario, seeds, steps).state


def test_slots_are_edge_on_and_the_assignment_is_the_cheapest():
    state = _moved_state()
    t = EdgeOnTeacher()
    slots = t.slots(state)
    radius = formation_radius(3, state.config)  # the scored template's (the law's equilibrium radius)
    assert radius > 1.1 * state.config.gains.r_a
    np.testing.assert_allclose(np.linalg.norm(slots, axis=2), radius, atol=1e-12)
    v = state.leader_vel.copy()
    v[:, 2] = 0
    assert (np.linalg.norm(v, axis=1) > t.v_min).all()  # the leaders are moving: the plane holds v
    lateral = np.stack([-v[:, 1], v[:, 0], np.zeros(len(v))], 1) / np.linalg.norm(v, axis=1, keepdims=True)
    np.testing.assert_allclose((slots * lateral[:, None]).sum(2), 0.0, atol=1e-12)  # width 0 seen from ahead
    # apex 0: one slot ahead of the leader at its height
    ahead = (slots * (v / np.linalg.norm(v, axis=1, keepdims=True))[:, None]).sum(2)
    np.testing.assert_allclose(ahead.max(1), radius, atol=1e-12)
    # the assignment minimises the summed squared distance over every permutation
    rel = state.pos - state.leader_pos[:, None]
    best = ((rel - slots) ** 2).sum((1, 2))
    for p in itertools.permutations(range(3)):
        assert (best <= ((rel - slots[:, list(p)]) ** 2).sum((1, 2)) + 1e-12).all()


def test_accel_is_centroid_pd_plus_zero_mean_slot_pd_and_zero_at_the_edge_on_formation():
    state = _moved_state()
    t = EdgeOnTeacher(ks=7.0, ksd=4.0, kc=8.0, kcd=6.0)
    rel = state.pos - state.leader_pos[:, None]
    m = 7.0 * (t.slots(state) - rel) + 4.0 * (state.leader_vel[:, None] - state.vel)
    common = 8.0 * (state.leader_pos - state.pos.mean(1)) + 6.0 * (state.leader_vel - state.vel.mean(1))
    np.testing.assert_allclose(t.accel(state), common[:, None] + m - m.mean(1, keepdims=True), atol=1e-12)
    assert np.abs(t.raw_residual(state)).max() > 0.1  # a horizontal formation is far from edge-on
    # followers on their edge-on slots, moving with the leader: no correction
    at = dataclasses.replace(state, pos=state.leader_pos[:, None] + t.slots(state),
                             vel=np.repeat(state.leader_vel[:, None], 3, axis=1))
    np.testing.assert_allclose(t.accel(at), 0.0, atol=1e-12)
    # a leader at rest: only the centroid part acts (the heading of a still leader is noise)
    still = dataclasses.replace(state, leader_vel=np.zeros_like(state.leader_vel))
    centroid = 8.0 * (still.leader_pos - still.pos.mean(1)) + 6.0 * (still.leader_vel - still.vel.mean(1))
    np.testing.assert_allclose(t.accel(still), np.broadcast_to(centroid[:, None], still.pos.shape), atol=1e-12)


def test_residual_fades_by_the_formation_clearance_and_acts_as_expert_plus_residual():
    state = _moved_state()
    gate = 4.0
    t = EdgeOnTeacher(residual=ResidualConfig(gate=gate))
    field = state.obstacle_field()
    _, delta, _ = laws.clearance(state.pos, field)
    nearest = np.min(np.where(field.active[:, None, :], delta, np.inf), axis=2).min(1)  # (B,)
    assert (nearest < gate).any()
    np.testing.assert_allclose(t.shaped_residual(state),
                               t.raw_residual(state) * np.clip(nearest / gate, 0, 1)[:, None, None], atol=1e-15)
    assert EdgeOnTeacher().residual == ResidualConfig(scale=0.8, gate=1.5, fade="formation")  # the defaults
    np.testing.assert_array_equal(t(state), np.clip(CompositeVAPF()(state) + 0.8 * t.shaped_residual(state), -1, 1))
    for bad in (dict(ks=-1), dict(ksd=np.inf), dict(apex=np.nan), dict(v_min=-0.1), dict(kc=-1)):
        with pytest.raises(ValueError, match="EdgeOnTeacher"):
            EdgeOnTeacher(**bad)
    for bad in (dict(scale=0), dict(fade="x"), dict(gate=np.nan), dict(gate=-1), dict(scale="0.8")):
        with pytest.raises(ValueError, match="ResidualConfig"):
            ResidualConfig(**bad)
    with pytest.raises(ValueError, match="N <= 3"):
        EdgeOnTeacher().slots(_moved_state("hexagon9", seeds=(0,), steps=1))


def test_raw_residual_is_a_function_of_one_followers_observation():
    """What BC relies on: each follower's raw residual can be rebuilt from its own observation
    (own_velocity, leader_rel_position, leader_rel_velocity, others)."""
    state = _moved_state(steps=120)
    c = state.config
    t = EdgeOnTeacher()
    want = t.raw_residual(state)
    obs = observe_followers(state)  # (B, N, D)
    parts = follower_layout(3, c.num_obstacle_obs)
    s, vs = c.pos_scale, 2 * c.v_max
    for n in range(3):
        f = parts.split(obs[:, n].astype(np.float64))
        rel_self = f["leader_rel_position"] * s
        v_self = f["own_velocity"] * c.v_max
        v_lead = v_self - f["leader_rel_velocity"] * vs
        others = f["others"].reshape(len(obs), 2, 6)
        pos = np.concatenate([rel_self[:, None], rel_self[:, None] + others[..., :3] * s], 1)
        vel = np.concatenate([v_self[:, None], v_self[:, None] + others[..., 3:] * vs], 1)
        fake = types.SimpleNamespace(pos=pos, vel=vel, leader_pos=np.zeros((len(obs), 3)), leader_vel=v_lead,
                                     config=c, num_envs=len(obs), num_followers=3)
        np.testing.assert_allclose(t.raw_residual(fake)[:, 0], want[:, n], atol=2e-5)  # float32 observations


def test_edge_on_teacher_lowers_formation_error_on_forest_and_paper_safely():
    """The teacher as a policy (what the shipped residual imitates)."""
    for scenario, seeds in (("forest", list(range(10))), ("paper", [0])):
        comp, _ = rollout(scenario, CompositeVAPF(), seeds)
        teach, _ = rollout(scenario, EdgeOnTeacher(), seeds)
        assert all(r["collisions"] == 0 and r["success"] and r["local_minima"] == 0 for r in teach)
        e = lambda rows: np.mean([r["formation_error_mean"] for r in rows])  # noqa: E731
        p = lambda rows: np.mean([r["path_length"] for r in rows])  # noqa: E731
        assert e(teach) < 0.7 * e(comp), scenario
        assert p(teach) < 1.03 * p(comp), scenario
    assert isinstance(make_policy("teacher:edge-on"), EdgeOnTeacher)


def test_residual_fade_scope():
    state = _moved_state()
    r = np.random.default_rng(0).uniform(-1, 1, state.pos.shape)
    gate = 4.0
    own, formation = ResidualConfig(gate=gate, fade="own"), ResidualConfig(gate=gate, fade="formation")
    w_own = fade_weights(own, state)
    field = state.obstacle_field()
    _, delta, _ = laws.clearance(state.pos, field)
    nearest = np.min(np.where(field.active[:, None, :], delta, np.inf), axis=2)
    np.testing.assert_array_equal(w_own, np.clip(nearest / gate, 0, 1))
    np.testing.assert_array_equal(fade_weights(formation, state), np.broadcast_to(w_own.min(1, keepdims=True),
                                                                                  w_own.shape))
    np.testing.assert_array_equal(shape_residual(formation, r, state), r * w_own.min(1)[:, None, None])
    np.testing.assert_array_equal(shape_residual(own.replace(gate=0.0), 3 * r, state), np.clip(3 * r, -1, 1))
    venv = VecFormationEnv(num_envs=2, scenario="forest", expert=CompositeVAPF(), residual=formation)
    assert venv.residual == formation


def test_train_fade_and_teacher_shape_arguments():
    base = ["--no-progress", "--bc-teacher", "edge-on", "--scale", "0.8"]
    args = parse_args([*base, "--residual-gate", "1.5", "--residual-fade", "formation", "--teacher-ks", "6"])
    assert args.residual_fade == "formation" and args.teacher_ks == 6.0
    for bad in ([*base, "--teacher-ks", "-1"], ["--residual-fade", "nobody"], ["--residual-gate", "-1"],
                ["--scale", "0"], ["--teacher-gate", "1"],  # the teacher takes the run's residual config
                ["--no-progress", "--residual-lookahead", "0.4"],  # removed after v0.1-lab
                ["--no-progress", "--residual-common"]):
        with pytest.raises(SystemExit):
            parse_args(bad)


def test_policy_config_fade_is_checked():
    with pytest.raises(CheckpointMismatch, match="fade"):
        ResidualPolicy(None, {"residual": True, "residual_gate": 1.0, "residual_fade": "everyone"},
                       expert=CompositeVAPF())
    with pytest.raises(CheckpointMismatch, match="gate"):
        ResidualPolicy(None, {"residual": True, "residual_config": {"scale": 0.8, "gate": -1.0, "fade": "own"}},
                       expert=CompositeVAPF())
    p = ResidualPolicy(None, {"residual": True, "scale": 0.8, "residual_gate": 1.5, "residual_fade": "formation",
                              "residual_lookahead": 0.0}, expert=CompositeVAPF())
    assert p.residual == ResidualConfig(scale=0.8, gate=1.5, fade="formation")
    # a run before ResidualConfig without the fields: scale 0.3, no gate (the defaults of then)
    assert ResidualPolicy(None, {"residual": True}, expert=CompositeVAPF()).residual == ResidualConfig(
        scale=0.3, gate=0.0, fade="own")
    cfg = ResidualConfig(scale=0.5, gate=1.0, fade="own")
    assert ResidualPolicy(None, {"residual": True, "residual_config": cfg.to_dict()}).residual == cfg
    for bad in (0.4, "0.4"):
        with pytest.raises(CheckpointMismatch, match="residual_lookahead.*removed.*v0.1-lab"):
            ResidualPolicy(None, {"residual": True, "residual_gate": 1.0, "residual_lookahead": bad},
                           expert=CompositeVAPF())
