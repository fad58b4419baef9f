"""The model card, ``model.json``: everything the service needs to use a model correctly.

It names the camera rig the images must come from, the joint order and limits, the TCP,
the pose-feature normalisation, the ONNX files with their sha256 (the service refuses a
file whose hash differs), and the training and evaluation summaries.
"""

from __future__ import annotations

import json
from pathlib import Path

from viik.dataset import sha256_file
from viik.robot import FINGER_OPENING_M, JOINT_LOWER, JOINT_NAMES, JOINT_UPPER, TCP_LINK

__all__ = ["MODEL_CARD", "write_model_card", "load_model_card", "sha256_file", "ModelCardError"]

MODEL_CARD = "model.json"


class ModelCardError(RuntimeError):
    """model.json is missing or inconsistent with the files beside it."""


def write_model_card(out_dir: Path, model_id: str, files: dict[str, Path], model_config: dict, rig: dict,
                     training: dict, evaluation: dict | None = None, parity: dict | None = None,
                     temperature: float = 1.0, scene_field: dict | None = None) -> dict:
    from viik.model import _POSITION_CENTRE, _POSITION_SCALE

    out_dir = Path(out_dir)
    card = {
        "model_id": model_id,
        "format": 1,
        "robot": {
            "name": "franka_panda",
            "joint_names": list(JOINT_NAMES),
            "joint_lower": JOINT_LOWER.tolist(),
            "joint_upper": JOINT_UPPER.tolist(),
            "tcp": {"link": TCP_LINK, "description": "panda_hand + 0.1034 m along its z axis",
                    "finger_opening_m_each": FINGER_OPENING_M},
        },
        "rig": rig,
        "normalisation": {
            "joints": "q_norm = 2 (q - lower) / (upper - lower) - 1",
            "pose_position_centre_m": list(_POSITION_CENTRE),
            "pose_position_scale_m": _POSITION_SCALE,
            "pose_input": "[x, y, z, qw, qx, qy, qz] in the robot base frame",
            "images": "uint8 RGB, (sets, views, 3, height, width) in rig view order",
        },
        "architecture": model_config,
        "files": {name: {"path": Path(p).name, "sha256": sha256_file(p)} for name, p in files.items()},
        "onnx": {"opset": 17, "flow_dim": 10, "latent_dim": model_config["latent_dim"],
                 "feature_dim": model_config["feature_dim"]},
        "sampling": {"temperature": temperature,
                     "noise": "z ~ N(0, temperature^2 I_10), eps ~ N(0, I_latent); scores < 0 = predicted free"},
        "training": training,
        "scene_field": scene_field,
        "evaluation": evaluation or {},
        "parity": parity or {},
    }
    (out_dir / MODEL_CARD).write_text(json.dumps(card, indent=1) + "\n")
    return card


def load_model_card(model_dir: Path, verify_hashes: bool = True) -> dict:
    """Read model.json and check every listed file's sha256."""
    model_dir = Path(model_dir)
    path = model_dir / MODEL_CARD
    if not path.exists():
        raise ModelCardError(f"{path}: no model card; is {model_dir} a model exported by `viik export`?")
    try:
        card = json.loads(path.read_text())
        files = card["files"]
    except (json.JSONDecodeError, KeyError) as exc:
        raise ModelCardError(f"{path}: corrupt model card ({exc})") from None
    if verify_hashes:
        for name, entry in files.items():
            f = model_dir / entry["path"]
            if not f.exists():
                raise ModelCardError(f"{f}: listed in {path} as {name!r} but missing")
            if sha256_file(f) != entry["sha256"]:
                raise ModelCardError(f"{f}: sha256 differs from {path}; the file was changed or corrupted")
    return card
