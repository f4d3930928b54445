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
