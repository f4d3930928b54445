"""Optional dependencies, by the ``pip install "vapf-env[EXTRA]"`` extra that installs them.

:func:`require_extra` imports a module of an extra or raises ``ImportError`` with the install
line, at the point where a feature first needs it (before any work is done), instead of a bare
``ModuleNotFoundError`` from deep inside.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["EXTRAS", "require_extra", "install_hint"]

#: the extras of pyproject.toml and what each one is for
EXTRAS = {
    "train": "stable-baselines3, torch, tensorboard: VecFormationEnv, vapf-train, residual checkpoints",
    "plot": "matplotlib: vapf-eval --plot, vapf-train's learning curve, render()",
    "bench": "mpe2, VMAS, SuperSuit: the peers of vapf-bench",
    "dev": "the test suite (train + plot + hypothesis, SuperSuit, TorchRL)",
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
