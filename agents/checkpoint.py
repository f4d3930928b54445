"""Checkpoint files of residual (and from-scratch) SB3 policies, read without unpickling.

A checkpoint is the zip that SB3's ``model.save`` writes plus one entry, ``vapf_config.sha256``:
the hash of the ``config.json`` it belongs with (:func:`config_digest`). Loading reads only two
entries: that hash and ``policy.pth``, the network weights, through ``torch.load(weights_only=True)``
(tensors only; no code runs). SB3's ``data`` entry, which ``PPO.load`` deserialises with
cloudpickle (so a crafted file runs code), is never read: the network is built from
``config.json`` (:func:`agents.residual.policy_kwargs`) and the weights are copied into it.
A zip with an entry SB3 does not write, a duplicated entry (``zipfile`` reads the last of two
entries of one name) or weights that are not a plain tensor dict is refused (docs/residual-learning.md).

Every file here is written atomically: to a temporary file in the same directory, then renamed,
so a run stopped at any moment leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

__all__ = ["CheckpointError", "ZIP_ENTRIES", "HASH_ENTRY", "MAX_WEIGHTS_BYTES", "RESULT_KEYS", "RUN_CONTROL_ARGS",
           "config_digest", "atomic_write_bytes", "atomic_write_text", "write_json", "save_checkpoint",
           "read_config_hash", "read_weights"]


class CheckpointError(ValueError):
    """A checkpoint file is malformed, unsafe, or belongs with another config.json."""


HASH_ENTRY = "vapf_config.sha256"
#: the entries a checkpoint may hold: SB3's (``model.save`` of PPO or SAC) and the config hash
ZIP_ENTRIES = frozenset({"data", "policy.pth", "policy.optimizer.pth", "actor.optimizer.pth", "critic.optimizer.pth",
                         "ent_coef_optimizer.pth", "pytorch_variables.pth", "_stable_baselines3_version",
                         "system_info.txt", HASH_ENTRY})
#: the largest ``policy.pth`` read [bytes] (the shipped model's is 0.6 MB)
MAX_WEIGHTS_BYTES = 512 * 2**20
#: config.json keys that record results (written as the run goes) and are not part of its identity
RESULT_KEYS = ("train_seconds", "timesteps_done", "best_timesteps", "best_score", "bc", "command", "resumed", "stopped",
               "checkpoint_timesteps", "checkpoint_reason")
#: ``args`` of config.json that steer the run but not what it computes
RUN_CONTROL_ARGS = ("resume", "overwrite", "progress", "torch_threads", "checkpoint_freq")


def config_digest(config: dict) -> str:
    """SHA-256 (hex) of a run's identity: ``config`` without :data:`RESULT_KEYS` and without the
    :data:`RUN_CONTROL_ARGS` in its ``args``, as canonical JSON."""
    ident = {k: v for k, v in config.items() if k not in RESULT_KEYS}
    if isinstance(ident.get("args"), dict):
        ident["args"] = {k: v for k, v in ident["args"].items() if k not in RUN_CONTROL_ARGS}
    text = json.dumps(ident, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# ----------------------------------------------------------------------------- atomic writes
def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same directory and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def write_json(path: str | Path, data: Any) -> Path:
    """``data`` as indented, key-sorted JSON, written atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str))


def save_checkpoint(model, path: str | Path, config: dict) -> Path:
    """Save the SB3 ``model`` to ``path`` (a ``.zip``) with the hash of ``config`` (the run's
    config.json), atomically."""
    buf = io.BytesIO()
    model.save(buf)
    with zipfile.ZipFile(buf, mode="a") as zf:
        zf.writestr(HASH_ENTRY, config_digest(config))
    return atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- reading
def _entries(zf: zipfile.ZipFile, path: Path) -> set[str]:
    names = zf.namelist()
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CheckpointError(f"{path}: duplicated zip entries {dup} (refused: a reader would see only the last)")
    extra = sorted(set(names) - ZIP_ENTRIES)
    if extra:
        raise CheckpointError(f"{path}: unexpected zip entries {extra}; a checkpoint holds only {sorted(ZIP_ENTRIES)}")
    if "policy.pth" not in names:
        raise CheckpointError(f"{path}: no policy.pth (the network weights) in the zip")
    return set(names)


def _open(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise CheckpointError(f"{path}: not a checkpoint zip: {exc}") from None


def read_config_hash(path: str | Path) -> str | None:
    """The config hash a checkpoint carries (None for one written before hashes)."""
    path = Path(path)
    with _open(path) as zf:
        names = _entries(zf, path)
        if HASH_ENTRY not in names:
            return None
        text = zf.read(HASH_ENTRY)[:128].decode("ascii", "replace").strip()
    return text


def read_weights(path: str | Path, device: str = "cpu") -> dict:
    """The network weights ``{name: tensor}`` of a checkpoint's ``policy.pth``, read with
    ``torch.load(weights_only=True)``; raises :class:`CheckpointError` on anything else."""
    import torch

    path = Path(path)
    with _open(path) as zf:
        _entries(zf, path)
        size = zf.getinfo("policy.pth").file_size
        if size > MAX_WEIGHTS_BYTES:
            raise CheckpointError(f"{path}: policy.pth is {size} bytes, more than MAX_WEIGHTS_BYTES={MAX_WEIGHTS_BYTES}")
        raw = zf.read("policy.pth")
    try:
        state = torch.load(io.BytesIO(raw), map_location=device, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - the weights-only unpickler refuses many ways
        raise CheckpointError(f"{path}: policy.pth is not a weights-only tensor file (refused): {exc}") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise CheckpointError(f"{path}: policy.pth must hold a dict of named tensors")
    return state
