"""Import names of the policies and programs: ``vapf_env.agents`` and ``vapf_env.train``.

The repository keeps ``agents/`` and ``train/`` beside ``vapf_env/``. Installed from a wheel they
are subpackages of ``vapf_env`` (pyproject.toml's ``package-dir`` mapping), so nothing named
``agents`` or ``train`` lands on ``sys.path`` for a user's own ``agents/`` folder or ``train.py``
to shadow (or be shadowed by). In a checkout (the repository root on ``sys.path``, or an editable
install) :func:`install` makes the same names work: ``vapf_env.agents`` and ``vapf_env.train``
import from the folders beside ``vapf_env/``, and the checkout's old top-level names ``agents`` and
``train`` become aliases of them, the very same module objects (one class ``CompositeVAPF``,
whichever name imported it). docs/design.md (Package layout) gives the import lines.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from pathlib import Path

__all__ = ["SUBPACKAGES", "checkout_root", "install"]

#: the folders beside vapf_env/ that are its subpackages
SUBPACKAGES = ("agents", "train")
_HERE = Path(__file__).resolve().parent


def checkout_root() -> Path | None:
    """The repository root when ``vapf_env`` is imported from a checkout (``agents/`` and
    ``train/`` beside it, not inside it), else None (an installed wheel)."""
    root = _HERE.parent
    if all((root / p / "__init__.py").is_file() and not (_HERE / p).exists() for p in SUBPACKAGES):
        return root
    return None


class _AliasLoader(importlib.abc.Loader):
    """Loads an old name (``agents.residual``) as the module of its new one."""

    def __init__(self, canonical: str):
        self.canonical = canonical

    def create_module(self, spec):
        module = importlib.import_module(self.canonical)
        self._spec = module.__spec__
        return module

    def exec_module(self, module) -> None:
        module.__spec__ = self._spec  # the import system set the alias's spec on the shared module

    def get_code(self, fullname):  # ``python -m agents.x`` / ``python -m train.eval`` in a checkout
        spec = importlib.util.find_spec(self.canonical)
        return spec.loader.get_code(self.canonical)


class _CheckoutFinder(importlib.abc.MetaPathFinder):
    def __init__(self, root: Path):
        self.root = root

    def find_spec(self, fullname: str, path=None, target=None):
        parts = fullname.split(".")
        if parts[0] == "vapf_env" and len(parts) == 2 and parts[1] in SUBPACKAGES:
            folder = self.root / parts[1]
            return importlib.util.spec_from_file_location(fullname, folder / "__init__.py",
                                                          submodule_search_locations=[str(folder)])
        if parts[0] in SUBPACKAGES:
            canonical = "vapf_env." + fullname
            if importlib.util.find_spec(canonical) is None:
                return None
            return importlib.util.spec_from_loader(fullname, _AliasLoader(canonical),
                                                   is_package=fullname in SUBPACKAGES)
        return None


def install() -> bool:
    """In a checkout, put the finder of the module docstring first on ``sys.meta_path`` (once);
    returns whether it is installed."""
    root = checkout_root()
    if root is None:
        return False
    if not any(isinstance(f, _CheckoutFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _CheckoutFinder(root))
    return True
