"""Small helpers shared by the tests."""

from __future__ import annotations

import json
from pathlib import Path

#: the residual model shipped until 0.4 (its zip has no config hash; its gains have no k_f)
LEGACY_MODEL = Path(__file__).parent / "agents" / "data" / "shipped_v0.2" / "residual_ppo.zip"


def edit_config(run_dir: Path, drop: tuple = (), **changes) -> dict:
    """Rewrite ``run_dir/config.json`` without the keys in ``drop`` and with ``changes`` applied
    (a run directory's config made to disagree with its checkpoint); returns the new config."""
    path = Path(run_dir) / "config.json"
    cfg = json.loads(path.read_text())
    for key in drop:
        cfg.pop(key)
    cfg.update(changes)
    path.write_text(json.dumps(cfg))
    return cfg


def moved_core(scenario="forest", seeds=(0, 1, 2), steps=40):
    """A core run ``steps`` steps by the composite expert (the formation off its ideal, obstacles
    near)."""
    import numpy as np

    from agents import CompositeVAPF
    from vapf_env.core import FormationCore

    core = FormationCore(scenario, num_envs=len(seeds), leader="composite")
    core.seed_lanes(list(seeds))
    core.reset()
    expert = CompositeVAPF()
    for _ in range(steps):
        core.step(np.asarray(expert(core.state)) * core.config.a_max)
    return core


class Hung(AssertionError):
    """Raised by :func:`hang_guard` when the guarded block has not returned in time."""


class hang_guard:
    """Fail a block that hangs (a FIFO that blocks ``open``, a loop that never ends) with
    :class:`Hung` after ``seconds`` of wall-clock time, instead of hanging the test run.

    This is not a speed check: the margin is three orders of magnitude above what the guarded work
    takes, so a slow or busy machine cannot trip it (speed is measured by ``vapf-bench``). It uses
    ``SIGALRM`` and so guards only on the main thread of a POSIX process; elsewhere it guards
    nothing."""

    def __init__(self, seconds: float = 30.0, what: str = "the block"):
        self.seconds, self.what = seconds, what
        self._armed = False

    def __enter__(self):
        import signal
        import threading

        if hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread():
            def _fire(signum, frame):
                raise Hung(f"{self.what} did not return within {self.seconds:g} s (hung)")

            self._old = signal.signal(signal.SIGALRM, _fire)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)
            self._armed = True
        return self

    def __exit__(self, *exc):
        if self._armed:
            import signal

            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, self._old)
        return False


class peak_memory:
    """The peak of Python-tracked allocations (bytes, ``tracemalloc``) made inside the block, in
    ``.peak``: a deterministic stand-in for "refused up front" where the alternative allocates
    gigabytes (numpy arrays are tracked too)."""

    def __enter__(self):
        import tracemalloc

        self._was = tracemalloc.is_tracing()
        if not self._was:
            tracemalloc.start()
        tracemalloc.reset_peak()
        self._base = tracemalloc.get_traced_memory()[0]
        self.peak = 0
        return self

    def __exit__(self, *exc):
        import tracemalloc

        self.peak = tracemalloc.get_traced_memory()[1] - self._base
        if not self._was:
            tracemalloc.stop()
        return False
