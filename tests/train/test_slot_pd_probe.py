"""train.slot_pd_probe: the hand-written slot PD residual used as a probe of issue 4's target."""

from __future__ import annotations

import numpy as np
import pytest

from agents import CompositeVAPF
from train import slot_pd_probe
from train.slot_pd_probe import SlotPD
from vapf_env.core import FormationCore


def test_zero_gains_are_the_expert():
    core = FormationCore("forest", num_envs=3)
    core.reset(seed=4)
    probe, expert = SlotPD(0.0, 0.0), CompositeVAPF()
    for _ in range(40):
        a = probe(core.state)
        assert np.array_equal(a, expert(core.state))
        core.step(a * core.config.a_max)


def test_correction_points_at_the_slot():
    """At rest, a follower pushed off its slot gets a correction towards it, bounded by scale."""
    core = FormationCore("paper", num_envs=1)
    core.reset(seed=0)
    s = core.state
    pos = s.pos.copy()
    pos[0, 0, 2] += 0.5  # lift one follower 0.5 m
    s = s.replace(pos=pos)
    delta = SlotPD(4.0, 0.0, scale=0.3)(s) - CompositeVAPF()(s)
    assert delta[0, 0, 2] < 0  # pulled back down
    assert np.all(np.abs(delta) <= 0.3 + 1e-12)


@pytest.mark.parametrize("kw", [dict(kp=-1.0, kd=0.0), dict(kp=1.0, kd=np.nan), dict(kp=1.0, kd=1.0, scale=0.0),
                                dict(kp=1.0, kd=1.0, gate=-2.0), dict(kp=0.0, kd=0.0, ff=-1.0),
                                dict(kp=0.0, kd=0.0, ff=np.inf)])
def test_bad_gains_raise(kw):
    with pytest.raises(ValueError, match="SlotPD"):
        SlotPD(**kw)


def test_feed_forward_adds_the_leader_acceleration():
    """With only k_ff, the correction is scale·clip(k_ff·μ_l / (scale·a_max)) of the leader's
    clipped acceleration, the same for every follower (the leader accelerates at the start)."""
    from vapf_env.core import leader_acceleration
    from vapf_env.laws import clip_norm

    core = FormationCore("paper", num_envs=2)
    core.reset(seed=0)
    for _ in range(3):
        s = core.state
        mu_l = clip_norm(leader_acceleration(s)[0], s.config.a_max)
        assert np.linalg.norm(mu_l[0]) > 1.0
        want = np.clip(CompositeVAPF()(s) + 0.3 * np.clip(mu_l[:, None, :] / (0.3 * s.config.a_max), -1, 1), -1, 1)
        np.testing.assert_allclose(SlotPD(0.0, 0.0, scale=0.3, ff=1.0)(s), want, rtol=0, atol=1e-12)
        core.step(want * s.config.a_max)


def test_main_prints_both_policies(capsys):
    assert slot_pd_probe.main(["--seeds", "0", "--gate", "3"]) == 0
    out = capsys.readouterr().out
    assert out.count("composite") == 2 and out.count("slot PD") == 2
