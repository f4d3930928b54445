"""``vapf-bench`` keeps working: the smallest configuration and a tiny soak complete, and the
soak reports zero faults. No timing assertions (benchmarks are not timed unit tests)."""

from __future__ import annotations

import json

import numpy as np

from train import bench


def test_quick_bench_completes(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--quick", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Targets (issue 5)" in text
    data = json.loads(out.read_text())
    rows = {r["key"]: r for r in data["rows"]}
    for key in ("core/random/B=1", "core/random/B=16", "env/parallel_env paper"):
        assert len(rows[key]["rates"]) >= 3, rows[key]
        assert all(np.isfinite(rows[key]["rates"])) and rows[key]["median"] > 0
    # rows that cannot run here are reported, not crashed on
    for r in data["rows"]:
        assert r["rates"] or r["note"], r
    assert {t["name"] for t in data["targets"]} == {t[0] for t in bench.TARGETS}


def test_tiny_soak_has_zero_faults(tmp_path, capsys):
    out = tmp_path / "soak.json"
    assert bench.main(["--soak", "--soak-steps", "3000", "--soak-envs", "8", "--json", str(out)]) == 0
    soak = json.loads(out.read_text())["soak"]
    assert soak["agent_steps"] >= 3000
    assert soak["faults"] == 0, soak
    assert "soak faults: 0" in capsys.readouterr().out


def test_bench_scenario_shapes():
    scn = bench.bench_scenario(9, 32)
    assert scn.num_followers == 9 and len(scn.obstacles) == 32


def test_the_mpe2_peer_takes_the_newest_simple_spread_and_names_its_version(monkeypatch):
    """mpe2 1.2 has simple_spread_v4 and no _v3: the peer row measured nothing ("mpe2 not
    installed") before."""
    import pytest

    version = bench.peer_version("mpe2")
    if version is None:
        pytest.skip("mpe2 not installed")
    module, label = bench.simple_spread()
    assert label.startswith("simple_spread_v") and f"(mpe2 {version})" in label
    assert module.__name__ == "mpe2." + label.split()[0]
    rows = {b.key: b for b in bench.build_benches(quick=True)}
    row = rows["peer/mpe2 simple_spread"]
    assert label in row.config
    run = row.setup()
    assert run(3) == 3  # it steps
    assert f"mpe2 {version}" in rows["peer/ppo supersuit mpe2"].config
    monkeypatch.setattr(bench, "SIMPLE_SPREAD_VERSIONS", ("simple_spread_v99", "simple_spread_v0"))
    with pytest.raises(bench.NotAvailable, match=rf"mpe2 {version} is installed but has none of"):
        bench.simple_spread()


def _counted_row(log: dict, name: str, cost: float, episode: int | None = None):
    """A row's setup whose ``run(k)`` sleeps ``cost`` s an iteration and logs (its start step, k) in
    ``log[name]``; with a ``rewind`` (to step 0) and, where given, an ``episode`` length."""
    import time

    def make():
        state = {"step": 0}

        def run(k):
            log[name].append((state["step"], k))
            state["step"] += k
            time.sleep(cost * k)
            return float(k)

        def rewind():
            state["step"] = 0
        run.rewind = rewind
        if episode is not None:
            run.episode = episode
        return run
    return make


def test_paired_rows_time_the_same_steps_from_the_same_start():
    """A row with ``pair`` and its partner run the same iteration count per repeat, both rewound to
    their start after calibration: the steps they time are the same ones (counted here)."""
    log = {"a": [], "b": []}
    fast = bench.Bench("a", "", "units/s", _counted_row(log, "a", 1e-5))
    slow = bench.Bench("b", "", "units/s", _counted_row(log, "b", 4e-5), pair="a")
    bench.run_benches([fast, slow], repeats=3, min_time=0.02, log=lambda *_: None)
    assert fast.iters == slow.iters > 0
    timed_a, timed_b = log["a"][-3:], log["b"][-3:]
    assert timed_a == timed_b and timed_a[0][0] == 0  # the same (start step, count) in every repeat


def test_episode_rows_time_whole_episodes_from_the_start_in_every_repeat():
    """A row whose ``run`` has ``episode`` and ``rewind`` times whole episodes, each from the start
    state, in every repeat (as many as take about min_time): every repeat times the same steps,
    whatever the number of repeats. Its pair (same episode) is not cut to a common count."""
    log = {"a": [], "b": [], "c": []}
    a = bench.Bench("a", "", "units/s", _counted_row(log, "a", 1e-4, 40))
    b = bench.Bench("b", "", "units/s", _counted_row(log, "b", 4e-4, 40), pair="a")
    bench.run_benches([a, b], repeats=4, min_time=0.035, log=lambda *_: None)
    assert a.iters == b.iters == 40
    assert a.episodes >= 5 and 1 <= b.episodes < a.episodes  # ~0.035 s of episodes per repeat each
    for row, name in ((a, "a"), (b, "b")):
        timed = log[name][-4 * row.episodes:]
        assert timed == [(0, 40)] * (4 * row.episodes)  # whole episodes, each from the start
        assert len(row.rates) == 4 and all(r > 0 for r in row.rates)
    # a row without ``episode`` still times the next iterations on
    c = bench.Bench("c", "", "units/s", _counted_row(log, "c", 1e-4, 0))
    bench.run_benches([c], repeats=3, min_time=0.01, log=lambda *_: None)
    assert c.episodes == 0 and [s for s, _ in log["c"][-3:]] == sorted({s for s, _ in log["c"][-3:]})
    assert log["c"][-1][0] > log["c"][-3][0]


def test_the_residual_vecenv_row_steps_the_trajectories_of_its_core_row():
    """The paired rows ``vecenv/residual`` and ``core/expert`` step the same states: the VecEnv's
    episodes end at the horizon, not at success (a succeeded lane would restart its approach while
    the core row holds at the goal, and the ratio would time other physics than the adapter's).
    A scenario whose leaders reach their static goal well within its 30 s horizon."""
    from vapf_env.backend import get_backend
    from vapf_env.scenarios import Scenario, TargetSpec

    scenario = Scenario(followers=((-0.5, -0.5, 2.0), (-0.5, 0.5, 2.0), (0.5, 0.0, 2.0)), leader=(0.0, 0.0, 2.0),
                        target=TargetSpec(start=(3.0, 0.0, 2.0)), horizon=30.0, name="near")
    core_run = bench._core_bench(scenario, 4, expert=True)()
    vec_run = bench._vec_env_bench(scenario, 4, residual=True)()
    succeeded = np.zeros(4, bool)
    for _ in range(40):
        core_run(10)
        vec_run(10)
        a, b = core_run.state(), vec_run.state()
        for name in ("pos", "vel", "leader_pos", "leader_vel", "step"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (name, get_backend().name)
        reach = np.linalg.norm(a.leader_pos - a.target_pos, axis=1)
        succeeded |= reach < a.config.goal_radius
    assert succeeded.all()  # every leader reached the goal (a success) within the compared steps


def test_the_ppo_rows_leave_no_logger_folders_behind(tmp_path, monkeypatch):
    """SB3 makes a folder ``SB3-<date>`` in the temporary directory at every ``learn`` of a model
    without a logger of its own: the bench's PPO rows (one ``learn`` a repeat) left two a round."""
    import tempfile

    import pytest

    pytest.importorskip("stable_baselines3")
    from vapf_env.vec_env import VecFormationEnv

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    env = VecFormationEnv(num_envs=2, scenario="random", seed=0)
    run = bench._ppo_run(bench._ppo_model(env, 0), bench.PPO_HPARAMS["n_steps"] * env.num_envs)
    assert run(1) == bench.PPO_HPARAMS["n_steps"] * env.num_envs  # it trained a rollout
    assert run(1) == bench.PPO_HPARAMS["n_steps"] * env.num_envs
    assert [p.name for p in tmp.iterdir() if p.name.startswith("SB3-")] == []  # (torch puts its caches there)
