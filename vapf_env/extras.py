"""Optional dependencies, by the ``pip install "vapf-env[EXTRA]"`` extra that installs them.

:func:`require_extra` imports a module of an extra or raises ``ImportError`` with the install
line, at the point where a feature first needs it (before any work is done), instead of a bare
``ModuleNotFoundError`` from deep inside.
"""

from __future__ import annotations

import importlib
import os
import sys
import warnings
from types import ModuleType

__all__ = ["EXTRAS", "require_extra", "install_hint", "PerformanceWarning", "warn_torch_threads"]

#: the extras of pyproject.toml and what each one is for
EXTRAS = {
    "train": "stable-baselines3, torch, tensorboard: VecFormationEnv, vapf-train, residual checkpoints",
    "plot": "matplotlib: vapf-eval --plot, vapf-train's learning curve, render()",
    "bench": "mpe2, VMAS, SuperSuit: the peers of vapf-bench",
    "sweep": "Ray Tune (and the train extra, for training trials): vapf-sweep",
    "rllib": "Ray RLlib (pins gymnasium==1.2.2): examples/rllib_ppo.py, multi-agent PPO over the PettingZoo env",
    "dev": "the test suite (train + plot + sweep + hypothesis, SuperSuit, TorchRL)",
}


def install_hint(extra: str) -> str:
    return f'pip install "vapf-env[{extra}]"'


def require_extra(module: str, extra: str, who: str) -> ModuleType:
    """Import ``module`` (e.g. ``"stable_baselines3"``), or raise ``ImportError`` saying that
    ``who`` needs it and which extra installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{who} needs {module.split('.')[0]}, which is not installed ({exc}); install it with: "
                          f"{install_hint(extra)}") from exc


class PerformanceWarning(UserWarning):
    """A setting that is known to make a run much slower than it needs to be."""


_warned_torch_threads = False
#: environment variables by which a user chooses torch's (OpenMP's) thread count
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "TORCH_NUM_THREADS")


def warn_torch_threads(who: str) -> bool:
    """Once per process: warn (:class:`PerformanceWarning`) when torch is imported and runs more
    than one intra-op thread that the user did not choose (none of :data:`THREAD_ENV_VARS` set).
    With SB3's small networks over this env, one torch thread was as fast as two on idle cores
    and 9-18x faster with one other busy process (docs/performance.md#torch-threads). Returns
    whether it warned."""
    global _warned_torch_threads
    torch = sys.modules.get("torch")
    if _warned_torch_threads or torch is None or any(v in os.environ for v in THREAD_ENV_VARS):
        return False
    try:
        n = int(torch.get_num_threads())
    except Exception:  # noqa: BLE001 - a partly imported or stubbed torch
        return False
    if n <= 1:
        return False
    _warned_torch_threads = True
    warnings.warn(f"{who}: torch runs {n} intra-op threads. With SB3-sized networks over this env one thread "
                  "was as fast on idle cores and 9-18x faster when another process used a core "
                  "(docs/performance.md#torch-threads); call torch.set_num_threads(1) before training (vapf-train "
                  "does), or set OMP_NUM_THREADS to choose a count and silence this warning.",
                  PerformanceWarning, stacklevel=3)
    return True
