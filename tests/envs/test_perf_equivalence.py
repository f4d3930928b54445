"""Correspondence tests for the performance rewrites (issue 5): each optimised kernel equals its
plain reference bit for bit, and a batch equals its lanes run one at a time."""

from __future__ import annotations

import numpy as np
import pytest

from vapf_env import metrics


@pytest.mark.parametrize("n", [7, 9, 27])
def test_batched_icp_equals_per_lane_reference(n):
    rng = np.random.default_rng(n)
    t = metrics.thomson_template(n)
    rel = t[None] + rng.normal(scale=0.2, size=(32, n, 3))
    rel = rel[:, rng.permutation(n)]
    s_new, s_ref = {}, {}
    for _ in range(3):  # call 0 uses the 8 restarts, later calls the warm start
        got = metrics._icp_best(rel, t, s_new)
        want = metrics._icp_best_reference(rel, t, s_ref)
        assert np.array_equal(got, want)
        assert np.array_equal(s_new["rot"], s_ref["rot"])
        rel = rel + rng.normal(scale=0.05, size=rel.shape)
    whole = metrics._icp_best(rel, t, {})
    for i in range(0, 32, 5):
        assert metrics._icp_best(rel[i:i + 1], t, {})[0] == whole[i]
