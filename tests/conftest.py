"""Shared test configuration. The folders mirror the package: ``envs/`` (vapf_env), ``agents/``
(agents) and ``train/`` (the command-line programs). ``helpers.py`` beside this file holds small
helpers imported as ``from helpers import ...`` (this folder is on ``sys.path``). The ``backend``
fixture runs a test once per available backend (:mod:`vapf_env.backend`)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from vapf_env.backend import available_backends, resolve

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(params=available_backends())
def backend(request):
    """Each backend this installation can run (numba where it is installed, numpy), for the tests
    that hold a backend equal to the numpy reference."""
    return resolve(request.param)


@pytest.fixture(params=[name for name in available_backends() if name != "numpy"])
def fast_backend(request):
    """Each backend but the numpy reference (numba where it is installed; none: the test is
    skipped), for the costly tests that compare a whole rollout with the reference's (against
    itself they would only repeat it)."""
    return resolve(request.param)


def pytest_collection_modifyitems(config, items):
    """A test marked ``slow_on_numpy`` is also ``slow`` in its numpy-backend case where a faster
    backend runs it too: the quick run (``-m "not slow"``) checks the shortcut on the fast backend,
    the full run on both."""
    if len(available_backends()) < 2:
        return
    for item in items:
        params = getattr(item, "callspec", None)
        if item.get_closest_marker("slow_on_numpy") and params is not None and params.params.get("backend") == "numpy":
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _run_in_tmp_path(tmp_path, monkeypatch):
    """Every test runs in its own empty working directory: nothing a test writes by a relative path
    (a default ``runs/...`` run directory, say) lands in the checkout, and nothing already there
    (a user's own ``runs/``) changes a test's outcome. Tests reach the repository by absolute paths.
    SB3's default logger (a model built without ``tensorboard_log``) makes a folder under
    ``SB3_LOGDIR``, else one per ``learn`` in the system's temporary directory: here, the test's."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))
