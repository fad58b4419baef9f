"""Multi-view RGB rendering of a scene with the robot, offscreen with MuJoCo.

The camera rig (:mod:`viik.vision.rig`) says where the views are; this module makes the pixels.

Robot links are MuJoCo mocap bodies placed from :mod:`viik.robot`'s FK, so the images and
the collision labels share one kinematic model. Anti-aliasing is off: renders are
byte-identical for the same inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from viik.robot import Robot
from viik.robot.geometry import matrix_to_quaternion, quaternion_to_matrix
from viik.scenes import Box, Capsule, Cylinder, Mesh, Scene, Sphere
from viik.vision.rig import DEFAULT_RIG, CameraRig, CameraView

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


_MARKS = {"checker": ("checker", "none"), "gradient": ("gradient", "none"), "noise": ("flat", "random"),
          "grid": ("flat", "edge")}


def _material_xml(obstacle, index: int, rgba: list[float]) -> tuple[str, str]:
    """(asset XML, geom attribute) of a textured obstacle's material; ('', '') when untextured."""
    t = obstacle.texture
    if t is None:
        return "", ""
    builtin, mark = _MARKS[t.builtin]
    c1, c2 = _fmt(rgba[:3]), _fmt(list(t.color2)[:3])
    extra = f' mark="{mark}" markrgb="{c2}" random="{t.density:.6g}"' if mark != "none" else ""
    # checker's squares come from rgb1/rgb2; flat+mark paints the marks in markrgb on rgb1.
    texture = (f'<texture name="tex{index}" type="2d" builtin="{builtin}" rgb1="{c1}" rgb2="{c2}" '
               f'width="64" height="64"{extra}/>')
    material = (f'<material name="mat{index}" texture="tex{index}" texrepeat="{t.repeat:.6g} {t.repeat:.6g}" '
                f'texuniform="true" rgba="1 1 1 {rgba[3]:.6g}"/>')
    return texture + material, f' material="mat{index}"'


def _geom_xml(obstacle, index: int) -> tuple[str, str]:
    """(asset XML, geom XML) of one obstacle."""
    T = obstacle.transform()
    quat = matrix_to_quaternion(T[None, :3, :3])[0]
    rgba = list(obstacle.color) + ([1.0] if len(obstacle.color) == 3 else [])
    material_asset, material = _material_xml(obstacle, index, rgba)
    common = (f'pos="{_fmt(T[:3, 3])}" quat="{_fmt(quat)}" rgba="{_fmt(rgba)}"{material} '
              'contype="0" conaffinity="0"')
    asset, geom = _shape_xml(obstacle, index, common)
    return (material_asset + asset if geom else ""), geom


def _shape_xml(obstacle, index: int, common: str) -> tuple[str, str]:
    if isinstance(obstacle, Box):
        return "", f'<geom type="box" size="{_fmt(np.asarray(obstacle.size) / 2)}" {common}/>'
    if isinstance(obstacle, Sphere):
        return "", f'<geom type="sphere" size="{obstacle.radius:.6g}" {common}/>'
    if isinstance(obstacle, (Cylinder, Capsule)):
        kind = "cylinder" if isinstance(obstacle, Cylinder) else "capsule"
        return "", f'<geom type="{kind}" size="{obstacle.radius:.6g} {obstacle.length / 2:.6g}" {common}/>'
    if isinstance(obstacle, Mesh):
        vertices, faces = obstacle.triangles()
        corners = vertices[faces]
        if np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1).sum() < 1e-12:
            return "", ""     # no area: nothing to draw (MuJoCo refuses it; the checks take it as it is)
        if len(vertices) < 4:
            # MuJoCo takes no mesh of fewer than 4 vertices; an unused one (a copy of the first)
            # changes nothing drawn.
            vertices = np.concatenate([vertices, np.repeat(vertices[:1], 4 - len(vertices), axis=0)])
        # Shell inertia: a flat mesh (a panel, one triangle) has no volume, and these bodies are
        # drawn, never simulated.
        asset = (f'<mesh name="obstacle{index}" inertia="shell" vertex="{_fmt(vertices.ravel())}" '
                 f'face="{_fmt(faces.ravel())}"/>')
        return asset, f'<geom type="mesh" mesh="obstacle{index}" {common}/>'
    raise TypeError(f"unsupported obstacle type {type(obstacle).__name__}")


def _link_assets(robot: Robot) -> tuple[list[str], list[str]]:
    """(mesh assets, mesh name per link): a mesh file once per file, other geometry inline."""
    assets, names, files = [], [], {}
    for i, link in enumerate(robot.link_names):
        path = robot.mesh_file(link)
        g = robot.geometry[link]
        if path is not None and np.allclose(g.origin, np.eye(4)) and np.allclose(g.scale, 1):
            if path not in files:
                files[path] = f"robotmesh{len(files)}"
                assets.append(f'<mesh name="{files[path]}" file="{path}"/>')
            names.append(files[path])
        else:
            mesh = robot.link_mesh(link)
            names.append(f"robotlink{i}")
            assets.append(f'<mesh name="robotlink{i}" vertex="{_fmt(mesh.vertices.ravel())}" '
                          f'face="{_fmt(mesh.faces.ravel())}"/>')
    return assets, names


def _camera_xml(view: CameraView) -> str:
    """A MuJoCo camera with the view's pose and exact intrinsics (focal lengths and principal
    point in pixels; MuJoCo's sensor size only fixes the unit, any value gives the same image)."""
    R, K = view.extrinsics[:3, :3], view.intrinsics
    # MuJoCo takes the principal point as the image centre minus it (x and y in image pixels).
    offset = (view.width / 2 - K[0, 2], view.height / 2 - K[1, 2])
    return (f'<camera name="{view.name}" pos="{_fmt(view.position)}" xyaxes="{_fmt(R[:, 0])} {_fmt(R[:, 1])}" '
            f'resolution="{view.width} {view.height}" sensorsize="{view.width / 1000:.6g} {view.height / 1000:.6g}" '
            f'focalpixel="{K[0, 0]:.8g} {K[1, 1]:.8g}" principalpixel="{_fmt(offset)}"/>')


def build_mjcf(scene: Scene, rig: CameraRig = DEFAULT_RIG, *, robot: Robot) -> str:
    """MJCF of the scene, the robot's links as mocap bodies and the rig's cameras."""
    assets, meshes = _link_assets(robot)
    geoms = []
    for i, obstacle in enumerate(scene.obstacles):
        asset, geom = _geom_xml(obstacle, i)
        assets.append(asset)
        geoms.append(geom)
    bodies = []
    # The end effector (the TCP-rigid links past the flange link) is drawn dark, as on the real arm.
    dark = set(robot.tcp_rigid_links[1:])
    for i, (link, mesh) in enumerate(zip(robot.link_names, meshes)):
        colour = HAND_COLOUR if i in dark else ROBOT_COLOUR
        bodies.append(
            f'<body name="{link}" mocap="true"><geom type="mesh" mesh="{mesh}" rgba="{colour}" '
            f'contype="0" conaffinity="0"/></body>'
        )
    cameras = [_camera_xml(view) for view in rig.views]
    width, height = max(v.width for v in rig.views), max(v.height for v in rig.views)
    return f"""<mujoco model="{scene.name}">
  <visual>
    <quality offsamples="0" shadowsize="1024"/>
    <global offwidth="{width}" offheight="{height}"/>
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
        >>> from viik.robot import PANDA
        >>> renderer = SceneRenderer(load_scene("env-3"), robot=PANDA)
        >>> renderer.render(np.zeros(7))["front"].shape
        (128, 128, 3)
    """

    def __init__(self, scene: Scene, rig: CameraRig = DEFAULT_RIG, *, robot: Robot) -> None:
        self.scene, self.rig, self.robot = scene, rig, robot
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(scene, rig, robot=robot))
        self.data = mujoco.MjData(self.model)
        # One offscreen renderer per image size among the views.
        self._renderers = {size: mujoco.Renderer(self.model, size[1], size[0])
                           for size in {(v.width, v.height) for v in rig.views}}
        self._cam_pos = self.model.cam_pos.copy()
        self._cam_quat = self.model.cam_quat.copy()
        self._light_pos = self.model.light_pos.copy()
        self._light_diffuse = self.model.light_diffuse.copy()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()

    def _pose_robot(self, q: np.ndarray) -> None:
        T = self.robot.link_transforms(np.asarray(q, float).reshape(1, self.robot.dof))[0]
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
            renderer = self._renderers[(view.width, view.height)]
            renderer.update_scene(self.data, camera=view.name)
            out[view.name] = renderer.render().copy()
        return out


def render_views(scene: Scene, q: np.ndarray, rig: CameraRig = DEFAULT_RIG, seed: int = 0,
                 augmentation: Augmentation = Augmentation(), *, robot: Robot) -> dict[str, np.ndarray]:
    """One-shot helper: the rig's views of ``scene`` with ``robot`` at ``q``."""
    renderer = SceneRenderer(scene, rig, robot=robot)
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

