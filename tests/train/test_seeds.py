"""The seed table: IQM, the two-level bootstrap interval and the grouping of runs."""

import json

import numpy as np
import pytest

from vapf_env.train.seeds import bootstrap_ci, iqm, main, score_matrix, seed_table


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm(np.arange(8.0)) == pytest.approx(np.mean([2, 3, 4, 5]))
    assert iqm([[0.0, 1.0], [1.0, 100.0]]) == pytest.approx(1.0)  # flattened; the outlier is cut
    with pytest.raises(ValueError, match="no values"):
        iqm([])


def test_bootstrap_interval_is_seeded_brackets_the_iqm_and_counts_both_sources():
    rng = np.random.default_rng(3)
    m = rng.normal(1.0, 0.3, size=(5, 100))
    lo, hi = bootstrap_ci(m, reps=500, seed=1)
    assert lo < iqm(m) < hi and hi - lo < 0.2
    assert bootstrap_ci(m, reps=500, seed=1) == (lo, hi)
    assert bootstrap_ci(np.full((3, 7), 2.5), reps=50) == (2.5, 2.5)
    one = bootstrap_ci(m[:1], reps=500)  # one run (a deterministic policy): the episodes' interval
    assert one[1] - one[0] > 0
    runs_only = np.repeat(np.array([[0.0], [1.0], [2.0], [3.0]]), 50, axis=1)  # episodes alike, runs differ
    lo, hi = bootstrap_ci(runs_only, reps=500)
    assert hi - lo > 0.5
    with pytest.raises(ValueError, match="shape"):
        bootstrap_ci(np.ones(4))
    with pytest.raises(ValueError, match="level"):
        bootstrap_ci(m, level=1.5)
    with pytest.raises(ValueError, match="reps"):
        bootstrap_ci(m, reps=0)


def _records():
    recs = []
    for run, offset in (("residual:a/s1/bc/r.zip", 0.1), ("residual:a/s2/bc/r.zip", 0.3), ("composite", 0.5)):
        for seed in range(6):
            recs.append({"scenario": "forest", "policy": run, "seed": seed, "formation_error_mean": offset + seed / 100,
                         "path_length": 20.0 + seed, "collisions": 1.0 if (run == "composite" and seed < 2) else 0.0,
                         "local_minima": 1.0 if seed == 5 else 0.0, "success": 1.0})
    return recs


def test_seed_table_groups_runs_by_pattern_and_reports_spread_and_counts():
    recs = _records()
    t = seed_table(recs, {"expert": "composite", "bc": "residual:*/bc/*"}, reps=200)["forest"]
    bc = t["bc"]
    assert bc["runs"] == 2 and bc["episodes"] == 6
    e = bc["formation_error_mean"]
    assert e["per_run"] == pytest.approx([0.125, 0.325]) and e["min"] == pytest.approx(0.125)
    assert e["median"] == pytest.approx(0.225) and e["ci"][0] <= e["iqm"] <= e["ci"][1]
    assert t["expert"]["collision_episodes"]["per_run"] == [2.0]
    assert bc["collision_episodes"]["max"] == 0 and bc["local_minima"]["per_run"] == [1.0, 1.0]
    assert score_matrix(recs, "forest", ["composite"], "success").shape == (1, 6)
    with pytest.raises(ValueError, match="matches none"):
        seed_table(recs, {"ppo": "residual:*/best/*"})
    with pytest.raises(ValueError, match="no field 'path_length'"):
        seed_table([{k: v for k, v in recs[0].items() if k != "path_length"}], {"x": "*"})


def test_main_prints_the_markdown_table(tmp_path, capsys):
    f = tmp_path / "e.json"
    f.write_text(json.dumps(_records()))
    assert main([str(f), "--group", "expert=composite", "--group", "bc=residual:*", "--reps", "50",
                 "--out", str(tmp_path / "t.json")]) == 0
    out = capsys.readouterr().out
    assert "### forest" in out and "| bc | 2 | 6 | 0.225 [0.125, 0.325] |" in out
    assert json.loads((tmp_path / "t.json").read_text())["forest"]["expert"]["runs"] == 1
    with pytest.raises(SystemExit):
        main([str(f), "--group", "no-equals-sign"])
