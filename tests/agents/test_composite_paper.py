"""The paper's composite VAPF as published (``--policy composite-paper``) reproduces the numbers
measured before the composite expert was redesigned, exactly (docs/design.md, "Composite VAPF"),
scored as they were (``formation_radius="r_a"``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from agents import EXPERTS, CompositePaperVAPF
from train.eval import expand_policies, make_policy, rollout
from vapf_env.backend import get_backend

GOLDEN = json.loads((Path(__file__).parent / "data" / "composite_paper_table3.json").read_text())["records"]
#: the Table 3 metrics: compared for equality
TABLE3 = ("path_length", "formation_error_mean", "reconfiguration_time", "local_minima", "collisions", "success")


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and (b is None or (isinstance(b, float) and math.isnan(b)))
    return a == b


def _by_scenario():
    out: dict[str, list[dict]] = {}
    for r in GOLDEN:
        out.setdefault(r["scenario"], []).append(r)
    return sorted(out.items())


@pytest.mark.parametrize("scenario, records", _by_scenario(), ids=[s for s, _ in _by_scenario()])
def test_composite_paper_reproduces_the_published_law(scenario, records):
    """Exactly on the numba backend (the records' own); on the numpy one the N > 6 formation error is
    equal to rounding only (docs/design.md, "Two backends")."""
    # scored as they were: against the template at r_a (EnvConfig.formation_radius)
    res, _ = rollout(scenario, CompositePaperVAPF(), [r["seed"] for r in records], formation_radius="r_a")
    exact = get_backend().name == "numba" or scenario != "hexagon9"
    for want, got in zip(records, res):
        for key in TABLE3:
            if exact or not isinstance(want[key], float):
                assert _same(want[key], got[key]), (scenario, want["seed"], key, want[key], got[key])
            else:
                assert got[key] == pytest.approx(want[key], rel=1e-12), (scenario, want["seed"], key)
        for key, value in want.items():  # the rest: to rounding (the flight angles are within 1 ulp)
            if key in TABLE3 or key in ("scenario", "seed") or value is None:
                continue
            assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), (scenario, want["seed"], key)


def test_composite_paper_is_a_policy_name():
    assert isinstance(make_policy("composite-paper"), CompositePaperVAPF)
    assert EXPERTS["composite-paper"] is CompositePaperVAPF
    assert CompositePaperVAPF.leader_mode == "composite-paper"
    assert expand_policies(["composite-paper,conventional"]) == ["composite-paper", "conventional"]
    assert expand_policies(["all"]) == ["composite", "composite-paper", "conventional", "leader-follower"]
