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

import pytest


@pytest.fixture(autouse=True)
def _run_in_tmp_path(tmp_path, monkeypatch):
    """Every test runs in its own empty working directory: nothing a test writes by a relative path
    (a default ``runs/...`` run directory, say) lands in the checkout, and nothing already there
    (a user's own ``runs/``) changes a test's outcome. Tests reach the repository by absolute paths."""
    monkeypatch.chdir(tmp_path)
