"""Opt-in kernel threads (vapf_env._numba.set_num_threads): every thread count gives the same
bits, and the thread settings reject bad values."""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np
import pytest

from vapf_env.backend import available_backends
from vapf_env.core import FormationCore
from vapf_env.observation import observe_followers

pytestmark = pytest.mark.skipif("numba" not in available_backends(), reason="threads need the numba kernels")
if "numba" in available_backends():
    import vapf_env._numba as kernels

B = kernels.PARALLEL_MIN_LANES + 37  # over the threshold, and not a multiple of any chunk count


@pytest.fixture
def restore_threads():
    yield
    kernels.set_num_threads(None)


def _rollout(scenario: str, threads: int, steps: int = 60, b: int = B):
    from agents import CompositeVAPF

    kernels.set_num_threads(threads)
    core = FormationCore(scenario, num_envs=b, backend="numba")
    core.reset(seed=7)
    pol = CompositeVAPF()
    rows = []
    for _ in range(steps):
        res = core.step(pol(core.state) * core.config.a_max)
        s = core.state
        rows.append((s.pos, s.vel, s.leader_pos, s.leader_vel, s.leader_latch, res.reward, res.formation_error,
                     res.terminated, res.truncated, res.aircraft["bank"], observe_followers(s)))
    metrics = core.metrics.result()
    return rows, metrics


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["random", "hexagon9"])
def test_threads_give_the_same_bits(scenario, restore_threads):
    """random: obstacles, vortex latches, success/termination; hexagon9: N = 9, the ICP error."""
    steps = 60 if scenario == "random" else 25
    ref_rows, ref_metrics = _rollout(scenario, 1, steps)
    for nt in (2, 3):
        rows, metrics = _rollout(scenario, nt, steps)
        for k, (a, b) in enumerate(zip(ref_rows, rows)):
            for x, y in zip(a, b):
                assert np.array_equal(x, y, equal_nan=True), (scenario, nt, k)
        for key in ref_metrics:
            assert np.array_equal(ref_metrics[key], metrics[key], equal_nan=True), (scenario, nt, key)


def test_every_parallel_kernel_is_registered():
    """Each ``K_par`` is the registered parallel form of ``K`` (what :func:`launch` calls)."""
    import importlib

    found = {}
    for mod in ("laws", "geometry", "integration", "flight", "formation_fit", "targets", "metrics", "observation",
                "step", "clusters"):
        m = importlib.import_module(f"vapf_env._numba.{mod}")
        found.update({getattr(m, name[:-4]): getattr(m, name) for name in dir(m) if name.endswith("_par")})
    names = {k.__name__ for k in found}
    assert {"avoidance", "follower_force", "leader_control", "finish", "advance", "icp_best",
            "observe_followers"} <= names
    assert found == kernels.PARALLEL


def test_batched_picks_serial_below_the_threshold(restore_threads):
    """launch(K, B, ...) runs K on all B lanes, (0, B), where B is below the threshold, the count is
    1 or K has no parallel form; else K's parallel form on the thread count."""
    calls = []

    def kernel(*args):
        calls.append(args)

    kernels.set_num_threads(2)
    assert kernels.threads_for(kernels.PARALLEL_MIN_LANES - 1) == 1
    assert kernels.threads_for(kernels.PARALLEL_MIN_LANES) == kernels.get_num_threads()
    kernels.launch(kernel, 10, "x", 1)
    kernels.launch(kernel, 10**6, "y")  # no parallel form: serial
    assert calls == [("x", 1, (0, 10)), ("y", (0, 10**6))]
    kernels.set_num_threads(1)
    kernels.launch(kernel, 10**6, "z")
    assert calls[-1] == ("z", (0, 10**6))


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_set_num_threads_rejects(bad, restore_threads):
    with pytest.raises(ValueError, match="positive integer"):
        kernels.set_num_threads(bad)


@pytest.mark.parametrize("raw", ["abc", "0", "-1"])
def test_env_threads_rejects(raw, monkeypatch, restore_threads):
    monkeypatch.setenv("VAPF_NUM_THREADS", raw)
    kernels.set_num_threads(None)
    with pytest.raises(ValueError, match="VAPF_NUM_THREADS"):
        kernels.get_num_threads()


def test_env_threads_default(monkeypatch, restore_threads):
    monkeypatch.delenv("VAPF_NUM_THREADS", raising=False)
    kernels.set_num_threads(None)
    assert kernels.get_num_threads() == 1
    monkeypatch.setenv("VAPF_NUM_THREADS", "3")
    kernels.set_num_threads(None)
    assert kernels.get_num_threads() == (3 if kernels._layer_ok() else 1)  # 1: numba's layer not usable


@pytest.mark.parametrize("user", [None, "123"])
def test_spin_setting_is_not_left_in_the_environment(user, monkeypatch, restore_threads):
    """vapf_env._numba sets GOMP_SPINCOUNT only while numba loads its OpenMP runtime, and never over a
    value the user set."""
    if user is None:
        monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)
    else:
        monkeypatch.setenv("GOMP_SPINCOUNT", user)
    seen = []
    real = kernels._probe_par

    def probe(out, nt):
        seen.append(os.environ.get("GOMP_SPINCOUNT"))
        return real(out, nt)

    monkeypatch.setattr(kernels, "_probe_par", probe)
    monkeypatch.setitem(kernels._threads, "layer_ok", None)  # check the layer again
    kernels.set_num_threads(2)
    assert seen == [str(kernels.GOMP_SPINCOUNT) if user is None else user]
    assert os.environ.get("GOMP_SPINCOUNT") == user


def _child_threads(q):
    q.put((kernels.get_num_threads(), _rollout("paper", kernels.get_num_threads(), steps=3, b=B)[1]["path_length"]))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_forked_child_runs_on_one_thread(restore_threads):
    """numba's GNU OpenMP layer aborts in a forked child of a process that used it: a child runs
    the kernels on one thread (and gets the parent's numbers)."""
    kernels.set_num_threads(2)
    parent = _rollout("paper", 2, steps=3)[1]["path_length"]
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    proc = ctx.Process(target=_child_threads, args=(q,))
    proc.start()
    n, child = q.get(timeout=120)
    proc.join(timeout=60)
    assert proc.exitcode == 0
    assert n == 1
    assert np.array_equal(parent, child)


def test_thread_count_restores_the_setting(restore_threads):
    kernels.set_num_threads(None)
    before = kernels.get_num_threads()
    with kernels.thread_count(3) as got:
        assert got == kernels.get_num_threads() == (3 if kernels._layer_ok() else 1)
    assert kernels.get_num_threads() == before and kernels._threads["explicit"] is False
    kernels.set_num_threads(2)
    with pytest.raises(RuntimeError):
        with kernels.thread_count(1):
            raise RuntimeError("inside")
    assert kernels.get_num_threads() == (2 if kernels._layer_ok() else 1)
