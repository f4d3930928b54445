"""Small helpers shared by the tests."""

from __future__ import annotations

import json
from pathlib import Path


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
