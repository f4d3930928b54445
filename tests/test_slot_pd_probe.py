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
                                dict(kp=1.0, kd=1.0, gate=-2.0)])
def test_bad_gains_raise(kw):
    with pytest.raises(ValueError, match="SlotPD"):
        SlotPD(**kw)


def test_main_prints_both_policies(capsys):
    assert slot_pd_probe.main(["--seeds", "0", "--gate", "3"]) == 0
    out = capsys.readouterr().out
    assert out.count("composite") == 2 and out.count("slot PD") == 2
