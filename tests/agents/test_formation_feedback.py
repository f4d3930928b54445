"""The composite leader's formation feedback (0.6, docs/design.md#formation-feedback): the
virtual leader's attraction is scaled down while its formation is out of shape; only the
``composite`` leader reads it, and it is what brings the formation to the target together."""

from __future__ import annotations

import numpy as np
import pytest

import vapf_env.core as core_mod
from train.eval import rollout
from vapf_env import FormationCore, laws
from vapf_env.agents import CompositeVAPF
from vapf_env.config import Gains


def test_the_factor_of_the_attraction():
    g = Gains()
    e = np.array([0.0, g.e_f, g.e_f + 0.1, g.e_f + 0.2, 10.0, np.nan])
    f = laws.formation_feedback(e, g)
    assert f[0] == f[1] == 1.0  # within the dead zone: the paper's leader
    assert f[2] == pytest.approx(1.0 / (1.0 + g.k_f * 0.1)) and f[3] == pytest.approx(1.0 / (1.0 + g.k_f * 0.2))
    assert f[3] > g.f_min and f[4] == g.f_min  # never below f_min of the pull
    assert np.isnan(f[5])  # a NaN error is not hidden
    assert laws.formation_feedback(e, Gains(k_f=0.0)) is None and laws.formation_feedback(None, g) is None
    with pytest.raises(ValueError, match="f_min"):
        Gains(f_min=0.0)
    with pytest.raises(ValueError, match="k_f"):
        Gains(k_f=-1.0)


@pytest.mark.parametrize("mode", laws.LAW_MODES)
def test_only_the_composite_leader_slows_by_the_factor(mode, backend):
    """At forest's start the leader is at rest, far from every cylinder and the floor, and the
    target static: its μ is its attraction, so the feedback's μ is the factor times the μ without it."""
    on = FormationCore("forest", num_envs=4, leader=mode, backend=backend)
    off = FormationCore("forest", num_envs=4, leader=mode, backend=backend, k_f=0.0)
    on.reset(seed=0)
    off.reset(seed=0)
    pos = on.state.pos.copy()
    pos[:, 0, 0] += np.array([0.0, 0.1, 0.5, 2.0])  # out of shape by more in each lane
    mu_on, _ = core_mod.leader_acceleration(on.state.replace(pos=pos), backend=backend)
    mu_off, _ = core_mod.leader_acceleration(off.state.replace(pos=pos), backend=backend)
    if mode != "composite":
        assert np.array_equal(mu_on, mu_off)
        return
    error = core_mod.feedback_error(on.state.replace(pos=pos), mode, backend=backend)
    factor = laws.formation_feedback(error, on.config.gains)
    # (the start triangle is at r_a, E's template at the equilibrium radius: E = 0.14 m in lane 0)
    assert 1.0 > factor[0] > factor[-1] == on.config.gains.f_min and np.all(np.diff(factor) <= 0)
    np.testing.assert_allclose(mu_on, mu_off * factor[:, None], rtol=1e-12, atol=0.0)


def test_the_feedback_keeps_the_formation_and_shortens_its_path_through_the_forest():
    seeds = list(range(8))
    with_fb, _ = rollout("forest", CompositeVAPF(), seeds)
    without, _ = rollout("forest", CompositeVAPF(), seeds, k_f=0.0)
    for rows in (with_fb, without):
        assert all(r["success"] and r["collisions"] == 0 and r["local_minima"] == 0 for r in rows)
    mean = lambda rows, k: float(np.mean([r[k] for r in rows]))  # noqa: E731
    assert mean(with_fb, "formation_error_mean") < 0.85 * mean(without, "formation_error_mean")
    assert mean(with_fb, "path_length") < mean(without, "path_length")


def test_an_error_of_the_wrong_shape_and_an_unknown_mode_are_refused(backend):
    core = FormationCore("forest", num_envs=3, backend=backend)
    core.reset(seed=0)
    s = core.state
    args = ("composite", s.leader_pos, s.leader_vel, s.target_pos, s.target_vel, s.obstacle_field(), s.leader_latch,
            core.config.gains)
    with pytest.raises(ValueError, match=r"error must have shape \(3,\), got \(4,\)"):
        backend.leader_control(*args, floor=True, r_drone=0.1, floor_length=0.5, error=np.zeros(4))
    with pytest.raises(ValueError, match="feedback_error: mode must be one of"):
        core_mod.feedback_error(s, "composit")
