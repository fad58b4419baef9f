"""Multi-view RGB rendering of a scene with the robot, offscreen with MuJoCo.

The camera rig is part of the model: :data:`DEFAULT_RIG` has four views around the
workspace at 128x128. Camera frames follow MuJoCo/OpenGL: x right, y up, the camera looks
along its -z axis. ``extrinsics`` is the 4x4 camera-to-base transform ``T_base_camera``;
``intrinsics`` is the pinhole matrix K (pixels, origin top-left, fx = fy =
(H / 2) / tan(fovy / 2)) of the image as returned (rows top to bottom).

Robot links are MuJoCo mocap bodies placed from :mod:`viik.robot`'s FK, so the images and
the collision labels share one kinematic model. Anti-aliasing is off: renders are
byte-identical for the same inputs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from viik.collision import mesh_path  # noqa: E402
from viik.robot import LINK_NAMES, matrix_to_quaternion, panda, quaternion_to_matrix  # noqa: E402
from viik.scenes import Box, Capsule, Cylinder, Mesh, Scene, Sphere  # noqa: E402

__all__ = [
    "CameraView",
    "CameraRig",
    "DEFAULT_RIG",
    "SceneRenderer",
    "Augmentation",
    "TRAINING_AUGMENTATION",
    "render_views",
    "stack_views",
    "contact_sheet",
]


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

ROBOT_COLOUR = "0.93 0.93 0.93 1"
HAND_COLOUR = "0.25 0.25 0.28 1"


@dataclass(frozen=True)
class Augmentation:
    """Training-time jitter: camera pose and light. Zero everywhere = the nominal rig."""

    camera_position_m: float = 0.0
    camera_rotation_deg: float = 0.0
    light: float = 0.0


TRAINING_AUGMENTATION = Augmentation(camera_position_m=0.005, camera_rotation_deg=0.3, light=0.15)


def _fmt(v: Sequence[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _geom_xml(obstacle, index: int) -> tuple[str, str]:
    """(asset XML, geom XML) of one obstacle."""
    T = obstacle.transform()
    quat = matrix_to_quaternion(T[None, :3, :3])[0]
    rgba = list(obstacle.color) + ([1.0] if len(obstacle.color) == 3 else [])
    common = f'pos="{_fmt(T[:3, 3])}" quat="{_fmt(quat)}" rgba="{_fmt(rgba)}" contype="0" conaffinity="0"'
    if isinstance(obstacle, Box):
        return "", f'<geom type="box" size="{_fmt(np.asarray(obstacle.size) / 2)}" {common}/>'
    if isinstance(obstacle, Sphere):
        return "", f'<geom type="sphere" size="{obstacle.radius:.6g}" {common}/>'
    if isinstance(obstacle, (Cylinder, Capsule)):
        kind = "cylinder" if isinstance(obstacle, Cylinder) else "capsule"
        return "", f'<geom type="{kind}" size="{obstacle.radius:.6g} {obstacle.length / 2:.6g}" {common}/>'
    if isinstance(obstacle, Mesh):
        vertices, faces = obstacle.triangles()
        asset = f'<mesh name="obstacle{index}" vertex="{_fmt(vertices.ravel())}" face="{_fmt(faces.ravel())}"/>'
        return asset, f'<geom type="mesh" mesh="obstacle{index}" {common}/>'
    raise TypeError(f"unsupported obstacle type {type(obstacle).__name__}")


def build_mjcf(scene: Scene, rig: CameraRig = DEFAULT_RIG) -> str:
    """MJCF of the scene, the robot's links as mocap bodies and the rig's cameras."""
    assets, geoms = [], []
    for name in dict.fromkeys(mesh_path(link).name for link in LINK_NAMES):
        assets.append(f'<mesh name="{name[:-4]}" file="{mesh_path("panda_link0").parent / name}"/>')
    for i, obstacle in enumerate(scene.obstacles):
        asset, geom = _geom_xml(obstacle, i)
        assets.append(asset)
        geoms.append(geom)
    bodies = []
    for link in LINK_NAMES:
        colour = HAND_COLOUR if link in ("panda_hand", "panda_leftfinger", "panda_rightfinger") else ROBOT_COLOUR
        mesh = mesh_path(link).name[:-4]
        bodies.append(
            f'<body name="{link}" mocap="true"><geom type="mesh" mesh="{mesh}" rgba="{colour}" '
            f'contype="0" conaffinity="0"/></body>'
        )
    cameras = []
    for view in rig.views:
        R = view.rotation()
        cameras.append(
            f'<camera name="{view.name}" pos="{_fmt(view.position)}" '
            f'xyaxes="{_fmt(R[:, 0])} {_fmt(R[:, 1])}" fovy="{view.fovy_deg:.6g}"/>'
        )
    return f"""<mujoco model="{scene.name}">
  <visual>
    <quality offsamples="0" shadowsize="1024"/>
    <global offwidth="{rig.width}" offheight="{rig.height}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <rgba haze="0.75 0.8 0.85 1"/>
  </visual>
  <asset>{''.join(assets)}</asset>
  <worldbody>
    <light name="key" pos="0.8 0.6 2.5" dir="-0.3 -0.2 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    {''.join(geoms)}
    {''.join(bodies)}
    {''.join(cameras)}
  </worldbody>
</mujoco>"""


class SceneRenderer:
    """Renders one scene from every view of a rig; compile once, render many.

    Example:
        >>> from viik.scenes import load_scene
        >>> renderer = SceneRenderer(load_scene("env-3"))
        >>> renderer.render(np.zeros(7))["front"].shape
        (128, 128, 3)
    """

    def __init__(self, scene: Scene, rig: CameraRig = DEFAULT_RIG) -> None:
        self.scene, self.rig = scene, rig
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(scene, rig))
        self.data = mujoco.MjData(self.model)
        self._renderer = mujoco.Renderer(self.model, rig.height, rig.width)
        self._cam_pos = self.model.cam_pos.copy()
        self._cam_quat = self.model.cam_quat.copy()
        self._light_pos = self.model.light_pos.copy()
        self._light_diffuse = self.model.light_diffuse.copy()

    def close(self) -> None:
        self._renderer.close()

    def _pose_robot(self, q: np.ndarray) -> None:
        with torch.no_grad():
            T = panda(torch.float64).link_transforms(np.asarray(q, float).reshape(1, 7)).numpy()[0]
        self.data.mocap_pos[:] = T[:, :3, 3]
        self.data.mocap_quat[:] = matrix_to_quaternion(T[:, :3, :3])

    def _jitter(self, augmentation: Augmentation, rng: np.random.Generator) -> None:
        m = self.model
        m.cam_pos[:] = self._cam_pos + rng.normal(0, augmentation.camera_position_m, self._cam_pos.shape)
        for i in range(len(self._cam_quat)):
            axis_angle = rng.normal(0, math.radians(augmentation.camera_rotation_deg), 3)
            angle = np.linalg.norm(axis_angle)
            if angle > 0:
                dq = np.concatenate([[math.cos(angle / 2)], np.sin(angle / 2) * axis_angle / angle])
                R = quaternion_to_matrix(dq[None])[0] @ quaternion_to_matrix(self._cam_quat[i][None])[0]
                m.cam_quat[i] = matrix_to_quaternion(R[None])[0]
            else:
                m.cam_quat[i] = self._cam_quat[i]
        m.light_pos[:] = self._light_pos + rng.normal(0, 0.3 * augmentation.light, self._light_pos.shape)
        scale = 1 + rng.uniform(-augmentation.light, augmentation.light)
        m.light_diffuse[:] = np.clip(self._light_diffuse * scale, 0, 1)

    def render(self, q: np.ndarray, augmentation: Augmentation = Augmentation(), seed: int = 0) -> dict[str, np.ndarray]:
        """RGB images (H, W, 3) uint8 of every view with the robot at ``q`` (7,)."""
        self._jitter(augmentation, np.random.default_rng(seed))
        self._pose_robot(q)
        mujoco.mj_forward(self.model, self.data)
        out = {}
        for view in self.rig.views:
            self._renderer.update_scene(self.data, camera=view.name)
            out[view.name] = self._renderer.render().copy()
        return out


def render_views(scene: Scene, q: np.ndarray, rig: CameraRig = DEFAULT_RIG, seed: int = 0,
                 augmentation: Augmentation = Augmentation()) -> dict[str, np.ndarray]:
    """One-shot helper: the rig's views of ``scene`` with the robot at ``q``."""
    renderer = SceneRenderer(scene, rig)
    try:
        return renderer.render(q, augmentation, seed)
    finally:
        renderer.close()


def stack_views(views: dict[str, np.ndarray], rig: CameraRig = DEFAULT_RIG) -> np.ndarray:
    """(V, 3, H, W) uint8 in rig order: the image-set tensor the encoder takes."""
    return np.stack([views[name].transpose(2, 0, 1) for name in rig.names])


def contact_sheet(views: dict[str, np.ndarray]) -> np.ndarray:
    """All views side by side (H, V*W, 3)."""
    return np.concatenate(list(views.values()), axis=1)

