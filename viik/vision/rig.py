"""The camera rig: calibrated views, as an input rather than a constant.

A rig is a list of views, each a rectified pinhole camera with its own image size,
intrinsic matrix K (pixels, origin at the top-left corner of the top-left pixel, rows
downwards) and pose ``T_base_camera`` (4x4, camera to robot base). Two frame conventions
are accepted on input:

- ``opengl``: x right, y up, the camera looks along its -z axis (MuJoCo, OpenGL);
- ``opencv``: x right, y down, z forward (ROS ``camera_info``, OpenCV calibrations).

Internally every view is kept in the OpenGL convention; the two differ by a rotation of pi
about the camera's x axis, ``T_opengl = T_opencv diag(1, -1, -1, 1)``. A pixel (u, v) of a
point with OpenGL camera coordinates (x, y, z) and depth ``-z`` is

    u = c_x + f_x x / (-z),   v = c_y - f_y y / (-z).

Resampling an image of W x H to W' x H' scales K by ``diag(W'/W, H'/H, 1)``: with the pixel
origin at a corner this maps every ray to the same place, exactly, for a pinhole camera.

Numpy only: the service needs the rig to check and project images, never the renderer.

Example:
    >>> DEFAULT_RIG.names
    ['front', 'left', 'right', 'top']
    >>> CameraRig.from_json(DEFAULT_RIG.to_json()) == DEFAULT_RIG
    True
    >>> float(DEFAULT_RIG.resampled(64, 64).views[0].intrinsics[0, 2])
    32.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = ["CameraView", "CameraRig", "RigError", "RigEnvelope", "DEFAULT_RIG", "ENVELOPE", "look_at",
           "sample_rig", "perturb_rig", "rig_from_camera_info", "WORKSPACE_CENTRE"]

Frame = Literal["opengl", "opencv"]
#: OpenCV camera axes -> OpenGL camera axes (a rotation of pi about x).
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])
#: The centre of the robot's workspace that every camera of the envelope looks towards (metres).
WORKSPACE_CENTRE = np.array([0.3, 0.0, 0.3])


class RigError(ValueError):
    """A rig that cannot be used; ``field`` names the offending part (``views[1].intrinsics``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def _eq(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=0, atol=1e-6))


@dataclass(frozen=True, eq=False)
class CameraView:
    """One calibrated, rectified pinhole view; ``extrinsics`` is ``T_base_camera`` (OpenGL axes)."""

    name: str
    width: int
    height: int
    intrinsics: np.ndarray
    extrinsics: np.ndarray

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, CameraView) and (self.name, self.width, self.height) ==
                (other.name, other.width, other.height) and _eq(self.intrinsics, other.intrinsics)
                and _eq(self.extrinsics, other.extrinsics))

    @property
    def position(self) -> np.ndarray:
        return self.extrinsics[:3, 3]

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view of the image as it is (degrees)."""
        return math.degrees(2 * math.atan(self.height / 2 / self.intrinsics[1, 1]))

    def resampled(self, width: int, height: int) -> CameraView:
        """The same camera with its image resampled to ``width`` x ``height`` (module docstring)."""
        scale = np.diag([width / self.width, height / self.height, 1.0])
        return CameraView(self.name, int(width), int(height), scale @ self.intrinsics, self.extrinsics)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) base-frame points -> pixels (N, 2) and depths (N,) along the optical axis."""
        T_inv = np.linalg.inv(self.extrinsics)
        cam = points @ T_inv[:3, :3].T + T_inv[:3, 3]
        depth = -cam[:, 2]
        safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
        K = self.intrinsics
        u = K[0, 2] + K[0, 0] * cam[:, 0] / safe
        v = K[1, 2] - K[1, 1] * cam[:, 1] / safe
        return np.stack([u, v], axis=1), depth

    def to_json(self) -> dict:
        return {"name": self.name, "width": self.width, "height": self.height,
                "intrinsics": np.round(self.intrinsics, 6).tolist(),
                "extrinsics_T_base_camera": np.round(self.extrinsics, 6).tolist(), "frame": "opengl"}


def look_at(name: str, position, target, up=(0.0, 0.0, 1.0), fovy_deg: float = 60.0, width: int = 128,
            height: int = 128, roll_deg: float = 0.0) -> CameraView:
    """A view from ``position`` looking at ``target`` with square pixels and a centred principal point.

    >>> v = look_at("front", (1.7, 0, 1), (0.3, 0, 0.3))
    >>> uv, depth = v.project(np.array([[0.3, 0.0, 0.3]]))
    >>> np.round(uv, 6).tolist()
    [[64.0, 64.0]]
    """
    forward = np.subtract(target, position).astype(float)
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    if roll_deg:
        c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
        x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, -forward], axis=1)
    T[:3, 3] = position
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return CameraView(name, int(width), int(height), K, T)


@dataclass(frozen=True)
class CameraRig:
    """An ordered set of 1 or more views with distinct names."""

    views: tuple[CameraView, ...]

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    @property
    def width(self) -> int:
        return self.views[0].width

    @property
    def height(self) -> int:
        return self.views[0].height

    def view(self, name: str) -> CameraView:
        return self.views[self.names.index(name)]

    def resampled(self, width: int, height: int) -> CameraRig:
        return CameraRig(tuple(v.resampled(width, height) for v in self.views))

    def subset(self, names: list[str]) -> CameraRig:
        return CameraRig(tuple(self.view(n) for n in names))

    def to_json(self) -> dict:
        """The rig as the model card and requests carry it (every view in OpenGL axes)."""
        return {"views": [v.to_json() for v in self.views]}

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3, 3) intrinsics and (V, 4, 4) ``T_camera_base`` (OpenGL axes), float32."""
        return (np.stack([v.intrinsics for v in self.views]).astype(np.float32),
                np.stack([np.linalg.inv(v.extrinsics) for v in self.views]).astype(np.float32))

    @classmethod
    def from_json(cls, data: dict, max_views: int = 6) -> CameraRig:
        """Parse and check a rig; raises :class:`RigError` naming the field at fault.

        Accepts the per-view format above and the older one (top-level ``width``/``height`` and
        look-at views with ``position``, ``target``, ``up``, ``fovy_deg``)."""
        if not isinstance(data, dict) or not isinstance(data.get("views"), list):
            raise RigError("rig", "must be an object with a list 'views'")
        views_json = data["views"]
        if not 1 <= len(views_json) <= max_views:
            raise RigError("rig.views", f"{len(views_json)} views; between 1 and {max_views} are served")
        views = [_parse_view(v, data, f"rig.views[{i}]") for i, v in enumerate(views_json)]
        names = [v.name for v in views]
        if len(set(names)) != len(names):
            raise RigError("rig.views", f"view names must be distinct, got {names}")
        return cls(tuple(views))


def _matrix(value, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise RigError(where, f"must be a {shape[0]}x{shape[1]} array of numbers") from None
    if m.shape != shape:
        raise RigError(where, f"must be {shape[0]}x{shape[1]}, got shape {list(m.shape)}")
    if not np.isfinite(m).all():
        raise RigError(where, "has non-finite entries")
    return m


def _parse_view(v: dict, rig: dict, where: str) -> CameraView:
    if not isinstance(v, dict):
        raise RigError(where, "must be an object")
    name = v.get("name")
    if not isinstance(name, str) or not name or len(name) > 64:
        raise RigError(f"{where}.name", "must be a non-empty string of at most 64 characters")
    width, height = v.get("width", rig.get("width")), v.get("height", rig.get("height"))
    for key, value in (("width", width), ("height", height)):
        if not isinstance(value, int) or isinstance(value, bool) or not 64 <= value <= 1920:
            raise RigError(f"{where}.{key}", f"must be an integer from 64 to 1920 pixels, got {value!r}")
    if "intrinsics" not in v and "position" in v:     # the older look-at form
        view = look_at(name, _matrix([v["position"]], (1, 3), f"{where}.position")[0],
                       _matrix([v["target"]], (1, 3), f"{where}.target")[0],
                       tuple(v.get("up", (0.0, 0.0, 1.0))), float(v.get("fovy_deg", 60.0)), width, height)
        return view
    K = _matrix(v.get("intrinsics"), (3, 3), f"{where}.intrinsics")
    T = _matrix(v.get("extrinsics_T_base_camera"), (4, 4), f"{where}.extrinsics_T_base_camera")
    frame = v.get("frame", "opengl")
    if frame not in ("opengl", "opencv"):
        raise RigError(f"{where}.frame", f"must be 'opengl' or 'opencv', got {frame!r}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(np.linalg.det(K)) < 1e-9 or not _eq(K[2], np.array([0, 0, 1.0])) \
            or K[1, 0] != 0:
        raise RigError(f"{where}.intrinsics", "must be a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                       "with fx, fy > 0")
    if abs(K[0, 1]) > 1e-6 * K[0, 0]:
        raise RigError(f"{where}.intrinsics", "has skew: send rectified images, whose camera matrix has none "
                       "(ROS camera_info's projection matrix P)")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0.999 or not _eq(T[3], np.array([0, 0, 0, 1.0])):
        raise RigError(f"{where}.extrinsics_T_base_camera", "rotation part must be orthonormal with determinant +1 "
                       "and the last row [0, 0, 0, 1]")
    if frame == "opencv":
        T = T @ _FLIP
    view = CameraView(name, width, height, K, T)
    (u, w), depth = view.project(WORKSPACE_CENTRE[None])[0][0], view.project(WORKSPACE_CENTRE[None])[1][0]
    if depth <= 0.05 or not (0 <= u <= width and 0 <= w <= height):
        raise RigError(f"{where}.extrinsics_T_base_camera",
                       f"the camera does not look at the workspace: its centre {WORKSPACE_CENTRE.tolist()} is "
                       + ("behind the camera" if depth <= 0.05 else f"outside the image (pixel {u:.0f}, {w:.0f})"))
    return view


def rig_from_camera_info(info: dict, T_base_camera, name: str = "camera", frame: Frame = "opencv") -> CameraView:
    """A view from a ROS ``camera_info`` (YAML as loaded: ``image_width``, ``image_height``,
    ``camera_matrix.data`` or ``K``; for a rectified image ``projection_matrix`` / ``P``) and a pose.

    The rectified camera is ``P[:3, :3]`` where a projection matrix is given, else K.

    >>> info = {"image_width": 640, "image_height": 480,
    ...         "camera_matrix": {"rows": 3, "cols": 3, "data": [500, 0, 320, 0, 500, 240, 0, 0, 1]}}
    >>> T = look_at("c", (1.7, 0, 1), (0.3, 0, 0.3)).extrinsics @ np.diag([1, -1, -1, 1])
    >>> float(rig_from_camera_info(info, T).intrinsics[0, 0])
    500.0
    """
    def flat(key_yaml: str, key_msg: str):
        entry = info.get(key_yaml, info.get(key_msg))
        return None if entry is None else np.asarray(entry["data"] if isinstance(entry, dict) else entry, float)

    P, K = flat("projection_matrix", "P"), flat("camera_matrix", "K")
    if P is not None and P.size == 12 and np.any(P):
        K = P.reshape(3, 4)[:, :3]
    if K is None or K.size != 9:
        raise RigError("camera_info", "needs camera_matrix (K) or projection_matrix (P)")
    width, height = info.get("image_width", info.get("width")), info.get("image_height", info.get("height"))
    view = {"name": name, "width": width, "height": height, "intrinsics": K.reshape(3, 3).tolist(),
            "extrinsics_T_base_camera": np.asarray(T_base_camera, float).tolist(), "frame": frame}
    return _parse_view(view, {}, "camera_info")


@dataclass(frozen=True)
class RigEnvelope:
    """The rigs a model is trained for: where cameras stand, where they look, their optics."""

    views: tuple[int, int] = (2, 6)
    distance_m: tuple[float, float] = (1.2, 2.5)
    elevation_deg: tuple[float, float] = (5.0, 85.0)
    look_at_within_m: float = 0.3
    roll_deg: float = 10.0
    fovy_deg: tuple[float, float] = (40.0, 90.0)
    resolutions: tuple[tuple[int, int], ...] = ((128, 128), (160, 120), (192, 144), (224, 168), (256, 192),
                                                (320, 240), (640, 480))
    calibration_error: tuple[float, float] = (0.02, 1.0)     # metres, degrees
    centre: tuple[float, float, float] = (0.3, 0.0, 0.3)
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"views": list(self.views), "camera_distance_m": list(self.distance_m), "azimuth_deg": [-180, 180],
                "elevation_deg": list(self.elevation_deg), "look_at_within_m": self.look_at_within_m,
                "roll_deg": [-self.roll_deg, self.roll_deg], "fovy_deg": list(self.fovy_deg),
                "workspace_centre": list(self.centre), "resolutions": [list(r) for r in self.resolutions],
                "calibration_error": {"position_m": self.calibration_error[0],
                                      "rotation_deg": self.calibration_error[1]},
                "images": "rectified pinhole images; resampled to the field's working resolution"}


ENVELOPE = RigEnvelope()


def sample_rig(rng: np.random.Generator, n_views: int | None = None, envelope: RigEnvelope = ENVELOPE) -> CameraRig:
    """A random rig inside ``envelope``: azimuths spread around the cell (a random rotation of
    evenly spaced ones, jittered), elevations, distances, targets, rolls, fields of view and
    one resolution for the rig, drawn uniformly in the envelope's ranges.

    >>> rig = sample_rig(np.random.default_rng(0), 3)
    >>> len(rig.views), CameraRig.from_json(rig.to_json()) == rig
    (3, True)
    """
    e = envelope
    n = int(n_views or rng.integers(e.views[0], e.views[1] + 1))
    centre = np.asarray(e.centre)
    base = rng.uniform(-math.pi, math.pi)
    # One camera model for the whole rig, as a team usually buys them.
    width, height = e.resolutions[int(rng.integers(len(e.resolutions)))]
    views = []
    for i in range(n):
        azimuth = base + 2 * math.pi * i / n + rng.uniform(-0.5, 0.5) * 2 * math.pi / n
        elevation = math.radians(rng.uniform(*e.elevation_deg))
        r = rng.uniform(*e.distance_m)
        position = centre + r * np.array([math.cos(elevation) * math.cos(azimuth),
                                          math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
        offset = rng.normal(size=3)
        target = centre + offset / np.linalg.norm(offset) * e.look_at_within_m * rng.uniform() ** (1 / 3)
        # Near the zenith "up" is ill-defined: use the direction away from the robot instead.
        up = (0.0, 0.0, 1.0) if elevation < math.radians(80) else (-math.cos(azimuth), -math.sin(azimuth), 0.0)
        view = look_at(f"cam{i}", position, target, up, rng.uniform(*e.fovy_deg), width, height,
                       rng.uniform(-e.roll_deg, e.roll_deg))
        # A camera too close to its target with a narrow lens can leave the centre outside; keep it in view.
        uv, depth = view.project(centre[None])
        if depth[0] > 0.05 and 0 <= uv[0, 0] <= width and 0 <= uv[0, 1] <= height:
            views.append(view)
        else:
            views.append(look_at(f"cam{i}", position, centre, up, rng.uniform(*e.fovy_deg), width, height))
    return CameraRig(tuple(views))


def perturb_rig(rig: CameraRig, rng: np.random.Generator, position_m: float, rotation_deg: float) -> CameraRig:
    """Each camera's pose moved by a random translation of length ``position_m`` and turned by
    ``rotation_deg`` about a random axis: a calibration error of that size."""
    out = []
    for v in rig.views:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        step = rng.normal(size=3)
        step /= np.linalg.norm(step)
        a = math.radians(rotation_deg)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
        T = v.extrinsics.copy()
        T[:3, :3] = R @ T[:3, :3]
        T[:3, 3] += position_m * step
        out.append(CameraView(v.name, v.width, v.height, v.intrinsics, T))
    return CameraRig(tuple(out))


DEFAULT_RIG = CameraRig((
    look_at("front", (1.7, 0.0, 1.0), (0.3, 0.0, 0.3)),
    look_at("left", (0.5, 1.5, 1.0), (0.3, 0.0, 0.35)),
    look_at("right", (0.5, -1.5, 1.0), (0.3, 0.0, 0.35)),
    look_at("top", (0.9, 0.0, 2.2), (0.25, 0.0, 0.2), up=(1.0, 0.0, 0.0)),
))
