"""Installed names: ``vapf_env.agents`` and ``vapf_env.train`` (pyproject's package-dir mapping),
the checkout's old names ``agents`` / ``train`` as aliases of the same modules, and a wheel that
installs no top-level ``agents`` or ``train`` (vapf_env/_layout.py, docs/design.md)."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_old_and_new_names_are_the_same_modules():
    import agents
    import agents.teacher
    import train.eval

    import vapf_env.agents
    import vapf_env.agents.teacher
    import vapf_env.train.eval

    assert agents is vapf_env.agents and agents.teacher is vapf_env.agents.teacher
    assert train.eval is vapf_env.train.eval
    assert agents.CompositeVAPF is vapf_env.agents.CompositeVAPF
    assert agents.CompositeVAPF.__module__ == "vapf_env.agents.apf"
    assert vapf_env.agents.__spec__.name == "vapf_env.agents" and train.eval.__spec__.name == "vapf_env.train.eval"


def test_an_old_name_imported_first_in_a_fresh_process_is_an_alias():
    code = ("import sys\nfrom agents.residual import ResidualPolicy\nimport vapf_env.agents.residual as r\n"
            "print(ResidualPolicy is r.ResidualPolicy, sys.modules['agents'] is sys.modules['vapf_env.agents'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.stdout.split() == ["True", "True"], out.stderr


def test_pyproject_installs_every_package_under_the_vapf_env_names():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    tool = meta["tool"]["setuptools"]
    assert tool["package-dir"] == {"vapf_env": "vapf_env", "vapf_env.agents": "agents", "vapf_env.train": "train"}
    on_disk = {"vapf_env." + ".".join(p.parent.relative_to(ROOT / "vapf_env").parts)
               for p in (ROOT / "vapf_env").rglob("__init__.py") if p.parent != ROOT / "vapf_env"}
    on_disk |= {"vapf_env", "vapf_env.agents", "vapf_env.train"}
    assert set(tool["packages"]) == on_disk, "list every package of vapf_env/ in pyproject.toml"
    assert all(v.startswith("vapf_env.train.") for v in meta["project"]["scripts"].values())


@pytest.mark.slow
def test_a_wheel_installs_no_top_level_agents_or_train(tmp_path):
    """A non-editable install into a fresh venv (no system site-packages; the dependencies come
    from this interpreter's site-packages on PYTHONPATH), run from a folder holding a user's own
    ``agents/`` and ``train.py``."""
    import shutil

    pytest.importorskip("setuptools")
    src = tmp_path / "src"  # a copy: building in place would leave build/ in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for name in ("vapf_env", "agents", "train"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-w",
                            str(wheels), str(src)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    if built.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {built.stderr[-300:]}")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = next((venv / "lib").glob("python*/site-packages"))
    wheel = next(wheels.glob("vapf_env-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--target", str(site),
                    str(wheel)], check=True, capture_output=True, timeout=300)
    assert (site / "vapf_env" / "agents" / "apf.py").is_file() and (site / "vapf_env" / "train" / "eval.py").is_file()
    assert not (site / "agents").exists() and not (site / "train").exists()
    user = tmp_path / "user"
    (user / "agents").mkdir(parents=True)
    (user / "agents" / "__init__.py").write_text("MINE = True\n")
    (user / "train.py").write_text("print('the user train.py ran')\n")
    import gymnasium
    import numpy
    import yaml

    # where this interpreter's dependencies live (not the checkout: the wheel must be what is imported)
    deps = os.pathsep.join(sorted({str(Path(m.__file__).parent.parent) for m in (numpy, gymnasium, yaml)}))
    env = {**os.environ, "PYTHONPATH": deps}
    code = ("import vapf_env, agents\nfrom vapf_env.agents import CompositeVAPF\nfrom vapf_env._layout import "
            "checkout_root\nimport vapf_env.train.eval\nprint(agents.MINE, checkout_root(), vapf_env.__file__)")
    out = subprocess.run([str(py), "-c", code], capture_output=True, text=True, timeout=120, cwd=user, env=env)
    assert out.returncode == 0, out.stderr
    mine, root, where = out.stdout.split()
    assert mine == "True" and root == "None" and where.startswith(str(site))
    out = subprocess.run([str(py), "-m", "vapf_env.train.compare", "--help"], capture_output=True, text=True,
                         timeout=120, cwd=user, env=env)
    assert "python -m vapf_env.train.compare" in out.stdout and "user train.py" not in out.stdout


def test_one_version_everywhere():
    """pyproject.toml, vapf_env.__version__ and CITATION.cff name the same version."""
    import re
    from pathlib import Path

    import vapf_env

    root = Path(__file__).resolve().parents[2]
    project = re.search(r'^version = "([^"]+)"', (root / "pyproject.toml").read_text(), re.M).group(1)
    citation = re.search(r"^version: (\S+)", (root / "CITATION.cff").read_text(), re.M).group(1)
    assert project == vapf_env.__version__ == citation
