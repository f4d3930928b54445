"""RLlib multi-agent PPO smoke test (the ``rllib`` extra; skipped where ray[rllib] is absent):
a few iterations on ``paper`` with one policy shared by the followers, and the §6 metrics arrive
in every training result."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("ray.rllib", reason='needs the rllib extra: pip install "vapf-env[rllib]"')


def test_shared_policy_ppo_trains_and_reports_the_metrics():
    from vapf_env.train.rllib import POLICY_ID, build_config, make_env, train

    env = make_env({"scenario": "paper"})
    assert sorted(env.get_agent_ids()) == ["follower_0", "follower_1", "follower_2"]
    config = build_config("paper")
    assert {config.policy_mapping_fn(a, None) for a in env.get_agent_ids()} == {POLICY_ID}
    history = train(2, scenario="paper", train_batch=1000, minibatch=250, log=None)
    assert [h["iteration"] for h in history] == [1, 2]
    assert history[-1]["env_steps"] >= 2000 > history[0]["env_steps"] >= 1000
    for h in history:
        assert h["episodes"] >= 1
        for k in ("formation_error_mean", "path_length", "collisions", "success", "local_minima"):
            assert math.isfinite(h[k]), (k, h)
        assert h["formation_error_mean"] > 0 and 0 <= h["success"] <= 1
