"""Poses and rotations: the one place for quaternion, matrix and 7-vector conversions.

Conventions (DESIGN.md): positions in metres in the robot base frame; quaternions are
unit, stored w-first (w, x, y, z) where an array is needed and with named fields on the
wire; a pose 7-vector is ``[x, y, z, qw, qx, qy, qz]``; transforms are 4x4 homogeneous.

Example:
    >>> T = pose_matrix([0.4, 0.0, 0.4], [0.0, 1.0, 0.0, 0.0])
    >>> pose7(T).round(3).tolist()
    [0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]
    >>> Pose.from_matrix(T).orientation.w
    0.0
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "Finite",
    "Orientation",
    "Pose",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_matrix",
    "pose_matrices",
    "pose7",
    "pose_errors",
]

#: A float that must be finite (NaN and +-inf are rejected with a message naming the field).
Finite = Annotated[float, Field(allow_inf_nan=False)]
#: A target coordinate (metres): bounded so that every error and distance derived from it stays finite.
MAX_TARGET_M = 1000.0
TargetCoordinate = Annotated[float, Field(ge=-MAX_TARGET_M, le=MAX_TARGET_M, allow_inf_nan=False)]


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of w-first quaternions (N, 4); normalises them first.

    The components are scaled by their largest magnitude before the norm is taken, so a
    quaternion with huge finite components does not overflow to inf.
    """
    q = np.asarray(quaternions, dtype=np.float64)
    q = q / np.max(np.abs(q), axis=-1, keepdims=True)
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


def pose_matrix(position, wxyz) -> np.ndarray:
    """The 4x4 transform of a position [x, y, z] and a w-first quaternion (normalised)."""
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(np.asarray(wxyz, float)[None])[0]
    out[:3, 3] = position
    return out


def pose_matrices(poses) -> np.ndarray:
    """(N, 4, 4) transforms of N :class:`Pose` s, the rotations from one vectorised
    :func:`quaternion_to_matrix` (the same numbers as :meth:`Pose.matrix` one by one; 64 poses
    one by one cost a request's parse about 2 ms).

    Example:
        >>> a = Pose(position=(0.1, 0.2, 0.3), orientation=Orientation(w=0.0, x=1.0, y=0.0, z=0.0))
        >>> b = Pose(position=(0.0, 0.0, 0.5), orientation=Orientation(w=1.0, x=0.0, y=0.0, z=0.2))
        >>> bool(np.array_equal(pose_matrices([a, b]), np.stack([a.matrix(), b.matrix()])))
        True
    """
    out = np.zeros((len(poses), 4, 4))
    if not len(poses):
        return out
    out[:, :3, :3] = quaternion_to_matrix(np.array([p.orientation.as_wxyz() for p in poses], float))
    out[:, :3, 3] = [p.position for p in poses]
    out[:, 3, 3] = 1.0
    return out


def pose7(T: np.ndarray) -> np.ndarray:
    """``[x, y, z, qw, qx, qy, qz]`` of a transform (4, 4), or (N, 7) of transforms (N, 4, 4)."""
    T = np.asarray(T, float)
    flat = T.reshape(-1, 4, 4)
    out = np.concatenate([flat[:, :3, 3], matrix_to_quaternion(flat[:, :3, :3])], axis=1)
    return out[0] if T.ndim == 2 else out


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


class Orientation(BaseModel):
    """Unit quaternion with named fields; non-unit ones are normalised, zero ones rejected."""

    model_config = ConfigDict(extra="forbid")
    w: Finite
    x: Finite
    y: Finite
    z: Finite

    @model_validator(mode="after")
    def _normalise(self) -> Orientation:
        try:
            norm = math.sqrt(self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z)
        except OverflowError:
            norm = math.inf
        if math.isinf(norm):   # squares of components near 1e154 overflow; hypot scales internally
            norm = math.hypot(self.w, self.x, self.y, self.z)
        if not norm > 1e-9:
            raise ValueError("quaternion must not be zero")
        self.w, self.x, self.y, self.z = self.w / norm, self.x / norm, self.y / norm, self.z / norm
        return self

    def as_wxyz(self) -> np.ndarray:
        return np.array([self.w, self.x, self.y, self.z])


class Pose(BaseModel):
    """An end-effector (TCP) pose in the robot base frame: the wire type of a target.

    ``position`` is [x, y, z] in metres; ``orientation`` a unit quaternion with named fields.
    """

    model_config = ConfigDict(extra="forbid")
    position: tuple[TargetCoordinate, TargetCoordinate, TargetCoordinate] = Field(
        description="[x, y, z] in metres, robot base frame (|value| <= 1000)")
    orientation: Orientation

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Pose:
        """The pose of a 4x4 homogeneous transform."""
        p = pose7(matrix)
        return cls(position=tuple(map(float, p[:3])),
                   orientation=Orientation(w=float(p[3]), x=float(p[4]), y=float(p[5]), z=float(p[6])))

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform of this pose."""
        return pose_matrix(self.position, self.orientation.as_wxyz())
