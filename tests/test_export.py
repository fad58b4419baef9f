"""ONNX export: parity with torch, dynamic batch, model card hashes, CLI on a checkpoint."""

import json
import warnings

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.conftest import tiny_field, tiny_model
from viik.export import export_model, load_model_card, parity_check
from viik.export.cli import export_checkpoint


@pytest.mark.parametrize("pathway", ["field", "mbconv"])
def test_parity_within_1e4(tmp_path, pathway):
    from viik.training.field_data import FIELD_BOX
    from viik.vision.scene_field import GridSpec

    model = tiny_model(seed=3, pathway=pathway)
    field = tiny_field(seed=3) if pathway == "field" else None
    spec = GridSpec.over_box(*FIELD_BOX, 0.05) if field else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_model(model, tmp_path, field, spec)
    parity = parity_check(model, tmp_path, batch=200, field=field, spec=spec)
    assert parity["encoder_max_abs_diff"] <= 1e-4 and parity["sampler_max_abs_diff"] <= 1e-4


def test_field_model_without_its_field_is_refused(tmp_path):
    with pytest.raises(ValueError, match="scene field"):
        export_model(tiny_model(), tmp_path)


def test_dynamic_batch(tiny_model_dir):
    card = load_model_card(tiny_model_dir).to_json()
    sampler = ort.InferenceSession(str(tiny_model_dir / card["files"]["sampler"]["path"]))
    encoder = ort.InferenceSession(str(tiny_model_dir / card["files"]["encoder"]["path"]))
    from viik.vision.rig import DEFAULT_RIG

    # any number of image sets and of views: three sets of two views, then one of five
    K, T = DEFAULT_RIG.arrays()
    for sets, views in ((3, 2), (1, 5)):
        pick = np.arange(views) % 4
        outputs = encoder.run(None, {"images": np.zeros((sets, views, 3, 128, 128), np.uint8),
                                     "intrinsics": np.repeat(K[pick][None], sets, 0),
                                     "T_camera_base": np.repeat(T[pick][None], sets, 0)})
        assert outputs[0].shape == (sets, card["onnx"]["feature_dim"]) and outputs[2].max() <= views
    h = outputs[0]
    for n in (1, 17, 1000):
        out = sampler.run(None, {"image_feature": h[:1], "pose": np.tile([[0.4, 0, 0.4, 0, 1, 0, 0]], (n, 1)).astype(
            np.float32), "z": np.zeros((n, 10), np.float32), "eps": np.zeros((n, card["onnx"]["latent_dim"]),
                                                                               np.float32)})
        assert out[0].shape == (n, 7) and out[1].shape == (n,) and out[2].shape == (n,)


def test_model_card_contents(tiny_model_dir):
    card = load_model_card(tiny_model_dir).to_json()
    for key in ("model_id", "rig", "normalisation", "robot", "architecture", "files", "training", "parity"):
        assert card[key] or key == "parity"
    assert card["robot"]["tcp"]["link"] == "panda_hand_tcp" and len(card["robot"]["joint_names"]) == 7
    assert len(card["rig"]["views"]) == 4 and card["rig"]["views"][0]["intrinsics"][0][2] == 64
    assert all(len(f["sha256"]) == 64 for f in card["files"].values())


def test_export_checkpoint_cli_and_bad_checkpoints(tmp_path):
    from viik.cli import main
    from viik.training.train import CheckpointError
    from viik.vision.render import DEFAULT_RIG

    model = tiny_model(pathway="mbconv")
    ckpt = tmp_path / "checkpoint.pt"
    torch.save({"model": model.state_dict(), "model_config": model.config.to_dict(), "step": 7, "wall_seconds": 60.0,
                "rig": DEFAULT_RIG.to_json(), "train_config": {"batch": 8}}, ckpt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "m")]) == 0
    card = json.loads((tmp_path / "m" / "model.json").read_text())
    assert card["training"]["steps"] == 7 and card["model_id"] == "m"
    other = dict(model.config.to_dict(), hidden=64)
    torch.save({"model": model.state_dict(), "model_config": other, "step": 1, "wall_seconds": 1.0}, tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="x.pt"):
        export_checkpoint(tmp_path / "x.pt", tmp_path / "n")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(SystemExit, match="junk.pt"):
        main(["export", "--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "o")])
