"""examples/reward_of_a_crash.py: the shaped return of a policy over first episodes, from the env's
own rewards (docs/residual-learning.md, "From scratch")."""

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

ROOT = Path(__file__).resolve().parents[2]


def _example():
    spec = importlib.util.spec_from_file_location("reward_of_a_crash", ROOT / "examples" / "reward_of_a_crash.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_dive_crashes_and_pays_the_collision_weight(capsys):
    ex = _example()
    dive = ex.first_episodes("dive", "random", [0, 1, 2], 1.0, {})
    assert dive["episodes"] == 3 and dive["collided"] == 1.0 and dive["length"] < 100
    heavy = ex.first_episodes("dive", "random", [0, 1, 2], 1.0, {"reward_collision": 100.0})
    assert heavy["length"] == dive["length"]  # the same flight: only the collision step's reward differs
    assert heavy["return"] == pytest.approx(dive["return"] - 90.0)  # undiscounted (gamma 1): one collision step
    assert heavy["discounted"] == heavy["return"]
    calm = ex.first_episodes("composite", "collinear", [0], 0.99, {})
    assert calm["collided"] == 0.0 and calm["discounted"] > calm["return"]  # negative rewards, discounted less
    with pytest.raises(ValueError, match="consecutive"):
        ex.first_episodes("dive", "random", [0, 2], 0.99, {})
    assert ex.main(["--seeds", "0-1", "--policy", "dive"]) == 0
    assert "dive" in capsys.readouterr().out
    for bad, word in ((["--policy", "nobody"], "unknown policy"), (["--scenario", "nowhere"], "nowhere"),
                      (["--seeds", "0,2"], "consecutive"), (["--env", "k_o=-1"], "k_o"), (["--gamma", "0"], "gamma")):
        with pytest.raises(SystemExit):
            ex.main(["--seeds", "0-1", *bad])
        assert word in capsys.readouterr().err, bad
