"""Dataset generation (resumable, deterministic, checked) and training (resumable, guarded)."""

import json
import shutil

import numpy as np
import pytest
import torch

from tests.conftest import TINY_CONFIG
from viik.sampler.model import VisionFlow
from viik.scenes import load_scene
from viik.training.dataset import DatasetError, DatasetSpec, generate_dataset, load_dataset
from viik.training.train import CheckpointError, FlowTask, TrainConfig, load_checkpoint, train

MBCONV_CONFIG = {**TINY_CONFIG, "pathway": "mbconv"}


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    spec = DatasetSpec([load_scene("env-1"), load_scene("env-5")], configs_per_scene=1200, image_sets_per_scene=2,
                       shard_size=500, seed=3, processes=1)
    generate_dataset(out, spec)
    return out, spec


def test_manifest_and_shapes(tiny_dataset):
    out, _ = tiny_dataset
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["scenes"]) == {"env-1", "env-5"}
    assert manifest["scenes"]["env-1"]["configs"] == 1200
    assert 0 < manifest["scenes"]["env-5"]["env_rate"] < 1
    data = load_dataset(out)
    assert data.q[0].shape == (1200, 7) and data.pose[0].shape == (1200, 7)
    assert data.images[1].shape == (2, 4, 3, 128, 128) and data.images[1].dtype == np.uint8


def test_resume_after_kill_is_identical(tiny_dataset, tmp_path):
    out, spec = tiny_dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "labels" / "env-5-001.npz").unlink()            # a shard lost to the kill
    (copy / "images" / "env-5.npz").unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (copy / "labels").iterdir()}
    generate_dataset(copy, spec)
    for name in ("env-5-001.npz", "env-1-000.npz"):
        assert (copy / "labels" / name).read_bytes() == (out / "labels" / name).read_bytes()
    assert (copy / "labels" / "env-1-000.npz").stat().st_mtime_ns == before["env-1-000.npz"]  # not redone


def test_corrupt_and_missing_shards_are_named(tiny_dataset, tmp_path):
    out, _ = tiny_dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "labels" / "env-1-000.npz").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="env-1-000.npz"):
        load_dataset(copy)
    (copy / "labels" / "env-1-000.npz").unlink()
    with pytest.raises(DatasetError, match="env-1-000.npz"):
        load_dataset(copy)
    with pytest.raises(DatasetError, match="manifest"):
        load_dataset(tmp_path / "nowhere")


def test_train_resume_and_bad_checkpoint(tiny_dataset, tmp_path):
    out, _ = tiny_dataset
    cfg = TrainConfig(data=str(out), out=str(tmp_path / "run"), minutes=5, total_steps=6, batch=64, threads=1,
                      validate_every=3, warmup_steps=2, model=MBCONV_CONFIG)
    first = train(cfg, log=lambda *_: None)
    assert first["step"] == 6 and first["last"]["val_nll"] == first["last"]["val_nll"]  # finite, not NaN
    model, ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["step"] == 6 and len(ckpt["history"]) == 2
    cfg.total_steps = 9
    second = train(cfg, log=lambda *_: None)
    assert second["step"] == 9
    _, again = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert not torch.equal(again["model"]["flow.couplings.0.net1.0.weight"], ckpt["model"]["flow.couplings.0.net1.0.weight"])
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")


def test_training_lowers_the_loss(tiny_dataset, tmp_path):
    out, _ = tiny_dataset
    cfg = TrainConfig(data=str(out), out=str(tmp_path / "run"), minutes=5, total_steps=120, batch=128, threads=1,
                      validate_every=60, warmup_steps=10, lr=3e-3, model=MBCONV_CONFIG)
    summary = train(cfg, log=lambda *_: None)
    model, ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert summary["step"] == 120
    # Held out, against the same network untrained (same seed, same validation noise).
    task = FlowTask(cfg, load_dataset(out), model.config)
    torch.manual_seed(cfg.seed)
    untrained = task.validate(VisionFlow(model.config), 0)["val_nll"]
    assert task.validate(model, 120)["val_nll"] < untrained - 0.05, (untrained, ckpt["history"])
