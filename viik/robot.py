"""The Franka Emika Panda: kinematic chain, joint limits, TCP, poses.

The kinematics come from ``viik/assets/panda.urdf`` (the manufacturer's published
parameters) through pytorch-kinematics, batched and differentiable, in float32 or float64.

Frames (all in the robot base frame ``panda_link0``):

* TCP ``panda_hand_tcp``: 103.4 mm along the hand's z axis, between the fingertips, the
  frame a planner targets for grasps. ``panda_hand`` is ``panda_link8`` (the flange, 107 mm
  past joint 7) turned -45 deg about z.
* The fingers are rigid at ``FINGER_OPENING_M`` per finger (fully open, 80 mm between the
  finger pads), so the arm has exactly seven actuated joints.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch

__all__ = [
    "JOINT_NAMES",
    "LINK_NAMES",
    "TCP_LINK",
    "FINGER_OPENING_M",
    "JOINT_LOWER",
    "JOINT_UPPER",
    "Pose",
    "PandaKinematics",
    "panda",
    "normalize_joints",
    "denormalize_joints",
    "sample_configurations",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_errors",
]

URDF_PATH = Path(__file__).parent / "assets" / "panda.urdf"
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
#: Links that carry geometry, in chain order (collision and rendering use these).
LINK_NAMES = (
    "panda_link0",
    "panda_link1",
    "panda_link2",
    "panda_link3",
    "panda_link4",
    "panda_link5",
    "panda_link6",
    "panda_link7",
    "panda_hand",
    "panda_leftfinger",
    "panda_rightfinger",
)
TCP_LINK = "panda_hand_tcp"
FINGER_OPENING_M = 0.04
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


@dataclass(frozen=True)
class Pose:
    """An end-effector pose in the robot base frame.

    ``position`` is [x, y, z] in metres; the orientation is a unit quaternion with named
    fields (w-first storage is only an implementation detail of pytorch-kinematics).
    """

    position: tuple[float, float, float]
    w: float
    x: float
    y: float
    z: float

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Pose:
        """Build a pose from a 4x4 homogeneous transform."""
        q = matrix_to_quaternion(np.asarray(matrix, dtype=np.float64)[None, :3, :3])[0]
        p = matrix[:3, 3]
        return cls((float(p[0]), float(p[1]), float(p[2])), *map(float, q))

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform of this pose."""
        out = np.eye(4)
        out[:3, :3] = quaternion_to_matrix(np.array([[self.w, self.x, self.y, self.z]]))[0]
        out[:3, 3] = self.position
        return out


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of w-first quaternions (N, 4); normalises them first."""
    q = np.asarray(quaternions, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(matrices: np.ndarray) -> np.ndarray:
    """w-first unit quaternions (N, 4) with w >= 0 of rotation matrices (N, 3, 3).

    Shepperd's method: take the largest of the four squared components to stay well
    conditioned near 180 deg rotations.
    """
    m = np.asarray(matrices, dtype=np.float64)
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack(
        [
            1 + trace,
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        axis=-1,
    )
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-12)) * 2
    q = np.empty(m.shape[:-2] + (4,))
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s01, s02, s12 = m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    q[..., 0] = np.select([k == 0, k == 1, k == 2, k == 3], [s / 4, d21 / s, d02 / s, d10 / s])
    q[..., 1] = np.select([k == 0, k == 1, k == 2, k == 3], [d21 / s, s / 4, s01 / s, s02 / s])
    q[..., 2] = np.select([k == 0, k == 1, k == 2, k == 3], [d02 / s, s01 / s, s / 4, s12 / s])
    q[..., 3] = np.select([k == 0, k == 1, k == 2, k == 3], [d10 / s, s02 / s, s12 / s, s / 4])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def normalize_joints(q: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Map joint angles to [-1, 1] by the joint limits: 2 (q - lo) / (hi - lo) - 1."""
    lo, hi = _limits_like(q)
    return 2 * (q - lo) / (hi - lo) - 1


def denormalize_joints(u: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Inverse of :func:`normalize_joints`."""
    lo, hi = _limits_like(u)
    return lo + (u + 1) * (hi - lo) / 2


def _limits_like(v):
    if isinstance(v, torch.Tensor):
        return (torch.as_tensor(JOINT_LOWER, dtype=v.dtype, device=v.device),
                torch.as_tensor(JOINT_UPPER, dtype=v.dtype, device=v.device))
    return JOINT_LOWER, JOINT_UPPER


def sample_configurations(n: int, seed: int | np.random.Generator) -> np.ndarray:
    """(n, 7) configurations drawn uniformly within the joint limits."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    return rng.uniform(JOINT_LOWER, JOINT_UPPER, size=(n, 7))


class PandaKinematics:
    """Batched forward kinematics and Jacobians of the Panda (pytorch-kinematics).

    Example:
        >>> kin = PandaKinematics(torch.float64)
        >>> T = kin.tcp_transform(torch.zeros(2, 7, dtype=torch.float64))  # (2, 4, 4)
    """

    def __init__(self, dtype: torch.dtype = torch.float32, device: str = "cpu") -> None:
        urdf = URDF_PATH.read_text()
        self.dtype = dtype
        self.device = device
        self.chain = pk.build_chain_from_urdf(urdf).to(dtype=dtype, device=device)
        self.tcp_chain = pk.build_serial_chain_from_urdf(urdf, TCP_LINK).to(dtype=dtype, device=device)
        if list(self.tcp_chain.get_joint_parameter_names()) != list(JOINT_NAMES):
            raise RuntimeError("URDF joint order does not match JOINT_NAMES")

    def _tensor(self, q) -> torch.Tensor:
        return torch.as_tensor(q, dtype=self.dtype, device=self.device).reshape(-1, 7)

    def tcp_transform(self, q) -> torch.Tensor:
        """(N, 4, 4) TCP transforms in the base frame for (N, 7) joint angles."""
        return self.tcp_chain.forward_kinematics(self._tensor(q)).get_matrix()

    def link_transforms(self, q) -> torch.Tensor:
        """(N, L, 4, 4) transforms of every link in :data:`LINK_NAMES`."""
        frames = self.chain.forward_kinematics(self._tensor(q))
        return torch.stack([frames[name].get_matrix() for name in LINK_NAMES], dim=1)

    def jacobian(self, q) -> torch.Tensor:
        """(N, 6, 7) geometric Jacobian of the TCP, rows [v; omega] in the base frame."""
        return self.tcp_chain.jacobian(self._tensor(q))

    def tcp_pose_and_jacobian(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """TCP transforms (N, 4, 4) and Jacobians (N, 6, 7) in one call."""
        q = self._tensor(q)
        return self.tcp_chain.forward_kinematics(q).get_matrix(), self.tcp_chain.jacobian(q)


@functools.lru_cache(maxsize=4)
def panda(dtype: torch.dtype = torch.float32) -> PandaKinematics:
    """A shared :class:`PandaKinematics` per dtype (building the chain parses the URDF)."""
    return PandaKinematics(dtype)


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (m) and angular error (rad) between transforms (N, 4, 4).

    The angle is that of R = R_a^T R_b, atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2): unlike
    arccos of the trace alone it stays accurate for small angles.
    """
    dp = np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=-1)
    rel = np.einsum("nji,njk->nik", T_a[:, :3, :3], T_b[:, :3, :3])
    cos = (np.trace(rel, axis1=1, axis2=2) - 1) / 2
    vee = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1)
    return dp, np.arctan2(np.linalg.norm(vee, axis=-1) / 2, cos)


# Reach of the TCP from the shoulder (joint 2 axis) at full stretch, for samplers.
SHOULDER_HEIGHT_M = 0.333
MAX_REACH_M = math.hypot(0.0825, 0.316) + math.hypot(0.0825, 0.384) + 0.088 + 0.107 + 0.1034
