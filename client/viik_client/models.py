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

    @classmethod
    def from_wxyz(cls, position, quaternion_wxyz) -> Pose:
        """From a scalar-first quaternion (w, x, y, z): Eigen's, MuJoCo's and the wire's order."""
        w, x, y, z = quaternion_wxyz
        return cls(tuple(position), (w, x, y, z))

    @classmethod
    def from_xyzw(cls, position, quaternion_xyzw) -> Pose:
        """From a ROS-style quaternion (x, y, z, w), e.g. ``geometry_msgs/Pose.orientation``."""
        x, y, z, w = quaternion_xyzw
        return cls(tuple(position), (w, x, y, z))

    @classmethod
    def from_matrix(cls, matrix) -> Pose:
        """From a 4x4 homogeneous transform (nested lists or a numpy array)."""
        m = [[float(v) for v in row] for row in matrix]
        trace = m[0][0] + m[1][1] + m[2][2]
        # Shepperd: the largest of the four squared components, for accuracy near 180 degrees
        cand = [1 + trace, 1 + m[0][0] - m[1][1] - m[2][2], 1 - m[0][0] + m[1][1] - m[2][2],
                1 - m[0][0] - m[1][1] + m[2][2]]
        k = max(range(4), key=cand.__getitem__)
        s = 2 * math.sqrt(max(cand[k], 1e-12))
        d21, d02, d10 = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]
        s01, s02, s12 = m[0][1] + m[1][0], m[0][2] + m[2][0], m[1][2] + m[2][1]
        q = [(s / 4, d21 / s, d02 / s, d10 / s), (d21 / s, s / 4, s01 / s, s02 / s),
             (d02 / s, s01 / s, s / 4, s12 / s), (d10 / s, s02 / s, s12 / s, s / 4)][k]
        sign = -1.0 if q[0] < 0 else 1.0
        return cls((m[0][3], m[1][3], m[2][3]), tuple(sign * v for v in q))


class PoseResult(BaseModel):
    model_config = ConfigDict(extra="allow")
    configurations: list[list[float]]
    #: None where the request's ``fields`` left them out.
    self_collision_score: list[float] | None = None
    env_collision_score: list[float] | None = None
    env_collision_probability: list[float] | None = None
    flow_env_collision_score: list[float] | None = None
    position_error_m: list[float] | None = None
    angular_error_rad: list[float] | None = None
    self_collision: list[bool] | None = None
    env_collision: list[bool] | None = None
    target_env_score: float | None = None
    #: collision_free_only judged from the images: the best candidate's predicted score (see the server's schema).
    best_env_score: float | None = None
    valid: list[bool] = Field(default_factory=list)
    status: str = "ok"
    requested: int
    found: int
    distance_to_seed: list[float] | None = None
    proposal: list[str] | None = None
    #: share of each configuration's arm in space fewer than two views see (None: no scene field)
    unobserved_fraction: list[float] | None = None

    def valid_configurations(self) -> list[list[float]]:
        """The configurations the service marked valid (on target, self-free, env-free where checked)."""
        return [q for q, v in zip(self.configurations, self.valid) if v]

    def predicted_free(self) -> list[list[float]]:
        """Configurations exactly free of self-collision and predicted free of the environment
        (``env_collision_score`` < 0, from the images); the flow's self score where an older
        server sends no exact ``self_collision``."""
        if self.env_collision_score is None or (self.self_collision is None and self.self_collision_score is None):
            raise ValueError("predicted_free() needs env_collision_score and self_collision (or self_collision_score): "
                             "ask for them in fields")
        exact_self = self.self_collision or [s >= 0 for s in self.self_collision_score]
        return [q for q, s, e in zip(self.configurations, exact_self, self.env_collision_score) if not s and e < 0]

    def collision_free(self, max_position_error_m: float = 1e-3,
                       max_angular_error_rad: float = math.radians(0.5)) -> list[list[float]]:
        """The service's verified-free goals: configurations marked ``valid`` in a response made
        with verify and a scene (on target, exactly free of self- and environment collision,
        inside any ``joint_limit_margin``), optionally held to tighter tolerances.

        Without a scene nothing was checked against the environment, so nothing is *verified*
        free: that is an error here (``valid_configurations()`` gives the self-free, on-target
        ones, and ``predicted_free()`` adds the prediction from the images)."""
        if self.self_collision is None or self.position_error_m is None or self.angular_error_rad is None:
            raise ValueError("collision_free() needs self_collision, position_error_m and angular_error_rad: a response "
                             "made with verify=true (and, where the request named fields, with those among them); "
                             "valid_configurations() needs only valid")
        if self.env_collision is None:
            raise ValueError("collision_free() needs a scene (scene or scene_id): without one the environment was "
                             "not checked; use valid_configurations() or predicted_free()")
        valid = self.valid or [False] * len(self.configurations)
        return [q for q, v, s, c, p, a in zip(self.configurations, valid, self.self_collision, self.env_collision,
                                              self.position_error_m, self.angular_error_rad)
                if v and not s and not c and p <= max_position_error_m and a <= max_angular_error_rad]

    def as_array(self):
        """The configurations as an (n, dof) numpy array (numpy is needed only here)."""
        import numpy as np

        return np.asarray(self.configurations, dtype=float).reshape(len(self.configurations), -1)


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
    #: Names the request's images on the server (send it as ``image_key`` instead of them); None from older servers.
    image_key: str | None = None
    #: Names the request's scene on the server (pass it as ``scene_key``); None without a scene.
    scene_key: str | None = None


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


def load_rig(path: str | Path) -> dict:
    """A rig file (``viik rig`` writes them) or a ``viik scenes render`` folder's views.json: the
    ``rig`` to send with :meth:`viik_client.Client.solve`."""
    data = json.loads(Path(path).read_text())
    return data["rig"] if "rig" in data and "views" not in data else data


def encode_images(images: dict[str, bytes]) -> dict[str, str]:
    return {name: base64.b64encode(data).decode("ascii") for name, data in images.items()}
