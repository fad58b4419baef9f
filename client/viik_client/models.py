"""Typed request and response objects of the viik API.

Their fields are the service's (``openapi.json``): ``tests/test_sdk_contract.py`` fails when
a field exists on one side only.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Pose", "PoseResult", "Timings", "SolveResult", "ModelCard", "load_views", "encode_images"]


@dataclass(frozen=True)
class Pose:
    """A TCP target in the robot base frame: position [x, y, z] (m), quaternion (w, x, y, z).

    Checked on construction: three finite position values, four finite quaternion values, not
    all zero (the service normalises it).
    """

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        position, orientation = tuple(self.position), tuple(self.orientation)
        if len(position) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in position):
            raise ValueError(f"Pose.position must be 3 finite numbers [x, y, z], got {self.position!r}")
        if len(orientation) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in orientation):
            raise ValueError(f"Pose.orientation must be 4 finite numbers (w, x, y, z), got {self.orientation!r}")
        if not any(orientation):
            raise ValueError("Pose.orientation must not be the zero quaternion")
        object.__setattr__(self, "position", tuple(map(float, position)))
        object.__setattr__(self, "orientation", tuple(map(float, orientation)))

    def to_json(self) -> dict:
        w, x, y, z = self.orientation
        return {"position": list(self.position), "orientation": {"w": w, "x": x, "y": y, "z": z}}


class PoseResult(BaseModel):
    model_config = ConfigDict(extra="allow")
    configurations: list[list[float]]
    self_collision_score: list[float]
    env_collision_score: list[float]
    env_collision_probability: list[float] | None = None
    flow_env_collision_score: list[float] | None = None
    position_error_m: list[float] | None = None
    angular_error_rad: list[float] | None = None
    self_collision: list[bool] | None = None
    env_collision: list[bool] | None = None
    target_env_score: float | None = None
    valid: list[bool] = Field(default_factory=list)
    status: str = "ok"
    requested: int
    found: int

    def valid_configurations(self) -> list[list[float]]:
        """The configurations the service marked valid (on target, self-free, env-free where checked)."""
        return [q for q, v in zip(self.configurations, self.valid) if v]

    def predicted_free(self) -> list[list[float]]:
        """Configurations exactly free of self-collision and predicted free of the environment
        (``env_collision_score`` < 0, from the images); the flow's self score where an older
        server sends no exact ``self_collision``."""
        exact_self = self.self_collision or [s >= 0 for s in self.self_collision_score]
        return [q for q, s, e in zip(self.configurations, exact_self, self.env_collision_score) if not s and e < 0]

    def collision_free(self, max_position_error_m: float = 1e-3) -> list[list[float]]:
        """Verified collision-free configurations within the position tolerance (needs verify)."""
        if self.self_collision is None or self.position_error_m is None:
            raise ValueError("collision_free() needs a response made with verify=true")
        env = self.env_collision or [False] * len(self.configurations)
        return [q for q, s, c, p in zip(self.configurations, self.self_collision, env, self.position_error_m)
                if not s and not c and p <= max_position_error_m]


class Timings(BaseModel):
    """Milliseconds per stage of one request."""

    model_config = ConfigDict(extra="allow")
    decode: float
    encode: float
    sample: float
    refine: float
    score: float = 0.0
    verify: float
    total: float


class SolveResult(BaseModel):
    model_config = ConfigDict(extra="allow")
    model: str
    results: list[PoseResult]
    timings_ms: Timings
    image_cache_hit: bool


class ModelCard(BaseModel):
    """The served model's card (``GET /v1/model``); the sections a client reads are typed."""

    model_config = ConfigDict(extra="allow", protected_namespaces=())
    model_id: str
    rig: dict
    robot: dict
    sampling: dict = Field(default_factory=dict)

    @property
    def view_names(self) -> list[str]:
        return [v["name"] for v in self.rig["views"]]


def load_views(directory: str | Path) -> dict[str, bytes]:
    """Image bytes per view from a directory written by ``viik scenes render`` (views.json)."""
    directory = Path(directory)
    meta = json.loads((directory / "views.json").read_text())
    return {name: (directory / file).read_bytes() for name, file in meta["views"].items()}


def encode_images(images: dict[str, bytes]) -> dict[str, str]:
    return {name: base64.b64encode(data).decode("ascii") for name, data in images.items()}
