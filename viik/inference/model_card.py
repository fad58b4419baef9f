"""The model card, ``model.json``: everything needed to use a model correctly, typed.

It names the robot (its description and the joint limits the model was trained with), the
camera rig the images must come from, the pose-feature normalisation, the ONNX files with
their sha256 (a file whose hash differs is refused), the sampling defaults, the scene field
and its calibrated score, and the training and evaluation summaries. The sections the
runtime reads are typed; the descriptive ones (training, evaluation, ...) are free-form.

Example:
    >>> from viik.robot import PANDA
    >>> card = ModelCard.model_validate({"model_id": "m", "robot": PANDA.to_json(),
    ...     "rig": DEFAULT_RIG.to_json(), "files": {}, "onnx": {"latent_dim": 8, "feature_dim": 16}})
    >>> card.robot_description().name, card.flow_dim
    ('franka_panda', 10)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from viik.files import atomic_write_text, sha256_file
from viik.inference.pose_normalisation import POSITION_CENTRE_M, POSITION_SCALE_M
from viik.robot import Robot, robot_by_name
from viik.vision.grid import GridSpec
from viik.vision.rig import DEFAULT_RIG, CameraRig

__all__ = ["MODEL_CARD", "ModelCard", "ModelCardError", "load_model_card", "write_model_card", "sha256_file"]

MODEL_CARD = "model.json"


class ModelCardError(RuntimeError):
    """model.json is missing or inconsistent with the files beside it."""


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow", protected_namespaces=())


class TcpCard(_Open):
    link: str
    description: str = ""


class RobotCard(_Open):
    """The robot a model drives: a shipped description by ``name``, or a URDF file in the model directory."""

    name: str
    joint_names: list[str]
    joint_lower: list[float]
    joint_upper: list[float]
    tcp: TcpCard
    urdf: str | None = Field(None, description="URDF file beside model.json (robots this package does not ship)")


class FileEntry(_Open):
    path: str
    sha256: str


class OnnxCard(_Open):
    opset: int = 17
    flow_dim: int = 10
    latent_dim: int
    feature_dim: int


class SamplingCard(_Open):
    temperature: float = 1.0


class ScoreCard(_Open):
    margin_m: float = 0.0
    probability_scale_m: float = 0.01


class SceneFieldCard(_Open):
    grid: dict[str, Any]
    truncation_m: float = 0.15
    score: ScoreCard = ScoreCard()
    spheres: dict[str, Any] | None = None
    architecture: dict[str, Any] = {}
    #: the rigs the field was trained for (:meth:`viik.vision.rig.RigEnvelope.to_json`)
    rig_envelope: dict[str, Any] | None = None


class ModelCard(_Open):
    """``model.json``, typed where the runtime reads it."""

    model_id: str
    format: int = 1
    robot: RobotCard
    rig: dict[str, Any]
    files: dict[str, FileEntry]
    onnx: OnnxCard
    sampling: SamplingCard = SamplingCard()
    scene_field: SceneFieldCard | None = None
    normalisation: dict[str, Any] = {}
    architecture: dict[str, Any] = {}
    training: dict[str, Any] = {}
    evaluation: dict[str, Any] = {}
    parity: dict[str, Any] = {}

    @property
    def flow_dim(self) -> int:
        return self.onnx.flow_dim

    def camera_rig(self) -> CameraRig:
        return CameraRig.from_json(self.rig)

    def grid_spec(self) -> GridSpec | None:
        return GridSpec.from_json(self.scene_field.grid) if self.scene_field else None

    def robot_description(self, model_dir: Path | None = None) -> Robot:
        """The :class:`~viik.robot.Robot` this model was trained for, with the card's joint limits.

        The card's joint names must be the description's; its limits (which may be tighter
        than the URDF's) are the ones the engine samples, reflects and refines within.
        """
        r = self.robot
        if r.urdf is not None:
            if model_dir is None:
                raise ModelCardError(f"model card names a URDF file {r.urdf!r}; its directory is needed")
            robot = Robot.from_urdf(Path(model_dir) / r.urdf, tcp_link=r.tcp.link, name=r.name)
        else:
            try:
                robot = robot_by_name(r.name)
            except KeyError as exc:
                raise ModelCardError(str(exc.args[0])) from None
        if list(robot.joint_names) != r.joint_names or robot.tcp_link != r.tcp.link:
            raise ModelCardError(f"model card's robot {r.name!r} (joints {r.joint_names}, TCP {r.tcp.link}) does not "
                                 f"match its description (joints {list(robot.joint_names)}, TCP {robot.tcp_link})")
        try:
            return robot.with_limits(r.joint_lower, r.joint_upper)
        except ValueError as exc:
            raise ModelCardError(str(exc)) from None

    def to_json(self) -> dict:
        return self.model_dump(mode="json")


def write_model_card(out_dir: Path, model_id: str, files: dict[str, Path], model_config: dict, rig: dict,
                     training: dict, evaluation: dict | None = None, parity: dict | None = None,
                     temperature: float = 1.0, scene_field: dict | None = None, *, robot: Robot) -> dict:
    """Write ``model.json`` for exported files; returns the card as a dict."""
    out_dir = Path(out_dir)
    dof = robot.dof
    card = {
        "model_id": model_id,
        "format": 1,
        "robot": {**robot.to_json(), "tcp": {"link": robot.tcp_link, "description": robot.description}},
        "rig": rig or DEFAULT_RIG.to_json(),
        "normalisation": {
            "joints": "q_norm = 2 (q - lower) / (upper - lower) - 1",
            "pose_position_centre_m": list(POSITION_CENTRE_M),
            "pose_position_scale_m": POSITION_SCALE_M,
            "pose_input": "[x, y, z, qw, qx, qy, qz] in the robot base frame",
            "images": "uint8 RGB, (sets, views, 3, height, width) in rig view order",
        },
        "architecture": model_config,
        "files": {name: {"path": Path(p).name, "sha256": sha256_file(p)} for name, p in files.items()},
        "onnx": {"opset": 17, "flow_dim": dof + 3, "latent_dim": model_config["latent_dim"],
                 "feature_dim": model_config["feature_dim"]},
        "sampling": {"temperature": temperature,
                     "noise": f"z ~ N(0, temperature^2 I_{dof + 3}), eps ~ N(0, I_latent); scores < 0 = predicted free"},
        "training": training,
        "scene_field": scene_field,
        "evaluation": evaluation or {},
        "parity": parity or {},
    }
    ModelCard.model_validate(card)   # what is written must load
    atomic_write_text(out_dir / MODEL_CARD, json.dumps(card, indent=1) + "\n")
    return card


def load_model_card(model_dir: Path, verify_hashes: bool = True) -> ModelCard:
    """Read and validate model.json and check every listed file's sha256."""
    model_dir = Path(model_dir)
    path = model_dir / MODEL_CARD
    if not path.exists():
        raise ModelCardError(f"{path}: no model card; is {model_dir} a model exported by `viik export`?")
    try:
        card = ModelCard.model_validate_json(path.read_bytes())
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "model.json"
        raise ModelCardError(f"{path}: corrupt model card ({where}: {first['msg']})") from None
    if verify_hashes:
        for name, entry in card.files.items():
            f = model_dir / entry.path
            if not f.exists():
                raise ModelCardError(f"{f}: listed in {path} as {name!r} but missing")
            if sha256_file(f) != entry.sha256:
                raise ModelCardError(f"{f}: sha256 differs from {path}; the file was changed or corrupted")
    return card
