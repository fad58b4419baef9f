"""The camera rig: the calibrated views a model's images must come from.

The rig is part of the model (its card stores it): :data:`DEFAULT_RIG` has four views
around the workspace at 128x128. Camera frames follow MuJoCo/OpenGL: x right, y up, the
camera looks along its -z axis. ``extrinsics`` is the 4x4 camera-to-base transform
``T_base_camera``; ``intrinsics`` is the pinhole matrix K (pixels, origin top-left,
fx = fy = (H / 2) / tan(fovy / 2)) of the image as returned (rows top to bottom).

Numpy only: the service needs the rig to check and project images, never the renderer.

Example:
    >>> DEFAULT_RIG.names
    ['front', 'left', 'right', 'top']
    >>> CameraRig.from_json(DEFAULT_RIG.to_json()) == DEFAULT_RIG
    True
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["CameraView", "CameraRig", "DEFAULT_RIG"]


@dataclass(frozen=True)
class CameraView:
    """One pinhole camera looking from ``position`` at ``target`` (base frame, metres)."""

    name: str
    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fovy_deg: float = 60.0

    def rotation(self) -> np.ndarray:
        """3x3 camera-to-base rotation; columns are the camera's x, y, z axes."""
        forward = np.subtract(self.target, self.position).astype(float)
        forward /= np.linalg.norm(forward)
        x = np.cross(forward, self.up)
        x /= np.linalg.norm(x)
        y = np.cross(x, forward)
        return np.stack([x, y, -forward], axis=1)

    def extrinsics(self) -> np.ndarray:
        """4x4 ``T_base_camera``."""
        out = np.eye(4)
        out[:3, :3] = self.rotation()
        out[:3, 3] = self.position
        return out

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        f = (height / 2) / math.tan(math.radians(self.fovy_deg) / 2)
        return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


@dataclass(frozen=True)
class CameraRig:
    views: tuple[CameraView, ...]
    width: int = 128
    height: int = 128

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def to_json(self) -> dict:
        """The rig as the model card stores it."""
        return {
            "width": self.width,
            "height": self.height,
            "views": [
                {
                    **asdict(v),
                    "intrinsics": v.intrinsics(self.width, self.height).round(6).tolist(),
                    "extrinsics_T_base_camera": v.extrinsics().round(6).tolist(),
                }
                for v in self.views
            ],
        }

    @classmethod
    def from_json(cls, data: dict) -> CameraRig:
        views = tuple(
            CameraView(v["name"], tuple(v["position"]), tuple(v["target"]), tuple(v["up"]), v["fovy_deg"])
            for v in data["views"]
        )
        return cls(views, int(data["width"]), int(data["height"]))


DEFAULT_RIG = CameraRig(
    (
        CameraView("front", (1.7, 0.0, 1.0), (0.3, 0.0, 0.3)),
        CameraView("left", (0.5, 1.5, 1.0), (0.3, 0.0, 0.35)),
        CameraView("right", (0.5, -1.5, 1.0), (0.3, 0.0, 0.35)),
        CameraView("top", (0.9, 0.0, 2.2), (0.25, 0.0, 0.2), up=(1.0, 0.0, 0.0)),
    )
)
