"""Shared test configuration. The folders mirror the package: ``envs/`` (vapf_env), ``agents/``
(agents) and ``train/`` (the command-line programs). ``helpers.py`` beside this file holds small
helpers imported as ``from helpers import ...`` (this folder is on ``sys.path``)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
