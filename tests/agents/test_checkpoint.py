"""Loading a checkpoint runs nothing from the file: crafted zips, weights-only reads, the config
hash, atomic writes (agents/checkpoint.py)."""

from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import vapf_env  # noqa: E402
from agents.checkpoint import (CheckpointError, atomic_write_text, config_digest, read_config_hash,  # noqa: E402
                               save_checkpoint)
from agents.residual import CheckpointMismatch, ResidualPolicy, WeightsOnlyModel  # noqa: E402
from helpers import LEGACY_MODEL  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "residual_ppo.zip"
pytestmark = pytest.mark.skipif(not SHIPPED.exists(), reason="models/residual_ppo.zip not shipped")


class _Payload:
    """Unpickling this runs code: it writes ``marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('ran')",))


def _copy_run(tmp_path: Path, name="run") -> Path:
    run = tmp_path / name
    run.mkdir()
    shutil.copy(SHIPPED, run / SHIPPED.name)
    shutil.copy(SHIPPED.parent / "config.json", run / "config.json")
    return run / SHIPPED.name


def _rewrite(path: Path, replace: dict[str, bytes] | None = None, append: dict[str, bytes] | None = None) -> None:
    """Rewrite the zip at ``path`` with some entries replaced, then more entries appended (a
    name already present is appended a second time)."""
    with zipfile.ZipFile(path) as zf:
        entries = [(i.filename, zf.read(i.filename)) for i in zf.infolist()]
    with zipfile.ZipFile(path, "w") as zf, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Duplicate name"
        for name, data in entries:
            zf.writestr(name, (replace or {}).get(name, data))
        for name, data in (append or {}).items():
            zf.writestr(name, data)


def _payload_data(marker: Path) -> bytes:
    """SB3's ``data`` entry with one more field, a cloudpickled payload that ``PPO.load`` unpickles."""
    with zipfile.ZipFile(SHIPPED) as zf:
        data = json.loads(zf.read("data"))
    data["evil"] = {":type:": "<class 'object'>",
                    ":serialized:": base64.b64encode(pickle.dumps(_Payload(marker))).decode()}
    return json.dumps(data).encode()


def _actions(policy) -> np.ndarray:
    core = vapf_env.FormationCore("paper", num_envs=2, **policy.env_overrides)
    core.reset(seed=0)
    return policy(core.state)


def test_the_shipped_model_loads_its_weights_only_and_acts_as_before():
    policy = ResidualPolicy.load(SHIPPED)
    assert isinstance(policy.model, WeightsOnlyModel)
    assert policy.model.observation_space.shape == (55,) and policy.model.action_space.shape == (3,)
    from stable_baselines3 import PPO

    ref = PPO.load(str(SHIPPED), device="cpu")  # the trusted file, loaded the unsafe way for comparison
    obs = np.random.default_rng(0).standard_normal((7, 55)).astype(np.float32)
    np.testing.assert_array_equal(policy.model.predict(obs, deterministic=True)[0],
                                  ref.predict(obs, deterministic=True)[0])


def test_a_crafted_zip_with_a_second_data_entry_runs_nothing_and_is_refused(tmp_path):
    """The shipped model plus one entry: a second ``data`` (zipfile reads the last one), whose
    cloudpickled field ran its payload in ``PPO.load``."""
    marker = tmp_path / "ran"
    path = _copy_run(tmp_path)
    _rewrite(path, append={"data": _payload_data(marker)})
    with pytest.raises(CheckpointError, match=r"duplicated zip entries \['data'\]"):
        ResidualPolicy.load(path)
    assert not marker.exists()


def test_a_data_entry_with_a_payload_is_never_read(tmp_path):
    marker = tmp_path / "ran"
    path = _copy_run(tmp_path)
    _rewrite(path, replace={"data": _payload_data(marker)})
    policy = ResidualPolicy.load(path)
    assert not marker.exists()
    np.testing.assert_array_equal(_actions(policy), _actions(ResidualPolicy.load(SHIPPED)))


def test_unknown_entries_and_non_tensor_weights_are_refused(tmp_path):
    marker = tmp_path / "ran"
    path = _copy_run(tmp_path, "extra")
    _rewrite(path, append={"payload.pth": pickle.dumps(_Payload(marker))})
    with pytest.raises(CheckpointError, match=r"unexpected zip entries \['payload.pth'\]"):
        ResidualPolicy.load(path)
    path = _copy_run(tmp_path, "weights")
    _rewrite(path, replace={"policy.pth": pickle.dumps(_Payload(marker))})
    with pytest.raises(CheckpointError, match="policy.pth is not a weights-only"):
        ResidualPolicy.load(path)
    assert not marker.exists()
    bad = tmp_path / "weights" / "not_a_zip.zip"
    bad.write_bytes(b"PK but not really")
    with pytest.raises(CheckpointError, match="not a checkpoint zip"):
        ResidualPolicy.load(bad)


def test_weights_that_do_not_fit_the_config_are_refused(tmp_path):
    """The model shipped until 0.4 (no config hash in its zip, so that its config can be edited)
    with a network its weights do not fit."""
    legacy = LEGACY_MODEL
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(legacy, run / legacy.name)
    shutil.copy(legacy.parent / "config.json", run / "config.json")
    path = run / legacy.name
    cfg = json.loads((path.parent / "config.json").read_text())
    cfg["args"]["net_arch"] = [64, 64]
    (path.parent / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointMismatch, match="do not fit the network"):
        ResidualPolicy.load(path)


def test_a_checkpoint_carries_its_config_hash_and_another_config_is_refused(tmp_path):
    src = ResidualPolicy.load(SHIPPED)
    run = tmp_path / "run"
    run.mkdir()
    cfg = json.loads((SHIPPED.parent / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(cfg))
    save_checkpoint(_SB3Like(src.model.policy), run / "m.zip", cfg)
    assert read_config_hash(run / "m.zip") == config_digest(cfg)
    np.testing.assert_array_equal(_actions(ResidualPolicy.load(run / "m.zip")), _actions(src))
    # results recorded later do not change the identity; another option does
    (run / "config.json").write_text(json.dumps(dict(cfg, train_seconds=1.0, timesteps_done=5)))
    ResidualPolicy.load(run / "m.zip")
    cfg["args"]["learning_rate"] = 1e-3  # e.g. a re-run into the same directory stopped before its model
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointMismatch, match="belongs with another run"):
        ResidualPolicy.load(run / "m.zip")


class _SB3Like:
    """``save(file)`` as SB3's algorithms have it, for a bare policy (the test needs no training)."""

    def __init__(self, policy):
        self.policy = policy

    def save(self, buf):
        import io

        import torch

        raw = io.BytesIO()
        torch.save(self.policy.state_dict(), raw)
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("data", "{}")
            zf.writestr("policy.pth", raw.getvalue())


def test_atomic_write_keeps_the_old_file_when_the_rename_fails(tmp_path, monkeypatch):
    path = tmp_path / "eval.json"
    atomic_write_text(path, "old")

    def broken(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["eval.json"]  # no temporary left behind


def test_a_checkpoint_from_before_the_formation_feedback_needs_an_env_without_it():
    """A model trained before 0.6 (tests/agents/data/shipped_v0.2: its gains have no k_f) is read
    as trained with k_f = 0, says so in ``env_overrides``, and a default env (k_f = 3) is refused
    naming k_f. The shipped model (trained on 0.6.1) runs in the default env."""
    assert ResidualPolicy.load(SHIPPED).env_overrides == {"leader": "composite"}
    policy = ResidualPolicy.load(LEGACY_MODEL)
    assert policy.env_overrides == {"leader": "composite", "k_f": 0.0}
    fresh = vapf_env.FormationCore("paper", num_envs=1, leader=policy.leader_mode)
    fresh.reset(seed=0)
    with pytest.raises(CheckpointMismatch, match="k_f=0.0"):
        policy(fresh.state)
    assert np.isfinite(_actions(policy)).all()  # (its own env)
