"""A URDF kinematic tree evaluated in numpy: batched link frames without torch.

pytorch-kinematics builds the same frames through torch and costs about 50 ms per 1000
configurations for every link of the Panda; the service scores every returned
configuration by its link spheres, so it needs the frames of all links in a few
milliseconds. Each joint contributes ``T_parent_child = T_origin(xyz, rpy) @ R_axis(q)``
(revolute) or ``T_origin`` (fixed), composed root to leaf for all N configurations at once.

Example:
    >>> from viik.robot import URDF_PATH, LINK_NAMES
    >>> chain = UrdfChain.from_file(URDF_PATH)
    >>> chain.link_transforms(np.zeros((2, 7)), LINK_NAMES).shape
    (2, 11, 4, 4)
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["UrdfChain"]


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclass(frozen=True)
class _Joint:
    name: str
    parent: str
    child: str
    origin: np.ndarray          # (4, 4)
    axis: np.ndarray | None     # (3,) unit axis for revolute joints, None for fixed


class UrdfChain:
    """Link frames of a URDF tree of revolute and fixed joints, batched in numpy."""

    def __init__(self, joints: list[_Joint], actuated: list[str], root: str) -> None:
        self.root = root
        self.actuated = actuated
        self._by_child = {j.child: j for j in joints}
        self._index = {name: i for i, name in enumerate(actuated)}

    @classmethod
    def from_file(cls, path: str | Path) -> UrdfChain:
        return cls.from_string(Path(path).read_text())

    @classmethod
    def from_string(cls, urdf: str) -> UrdfChain:
        tree = ET.fromstring(urdf)
        joints, actuated = [], []
        for j in tree.iter("joint"):
            kind = j.get("type")
            if kind not in ("revolute", "continuous", "fixed"):
                raise ValueError(f"joint {j.get('name')!r}: type {kind!r} is not supported (revolute or fixed only)")
            origin = np.eye(4)
            o = j.find("origin")
            if o is not None:
                origin[:3, :3] = _rpy_matrix(*map(float, o.get("rpy", "0 0 0").split()))
                origin[:3, 3] = list(map(float, o.get("xyz", "0 0 0").split()))
            axis = None
            if kind != "fixed":
                a = j.find("axis")
                axis = np.array(list(map(float, (a.get("xyz") if a is not None else "1 0 0").split())))
                axis /= np.linalg.norm(axis)
                actuated.append(j.get("name"))
            joints.append(_Joint(j.get("name"), j.find("parent").get("link"), j.find("child").get("link"), origin, axis))
        children = {j.child for j in joints}
        roots = {j.parent for j in joints} - children
        if len(roots) != 1:
            raise ValueError(f"URDF must have exactly one root link, found {sorted(roots)}")
        return cls(joints, actuated, roots.pop())

    def _axis_rotation(self, axis: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N, 3, 3) Rodrigues rotations about a fixed unit axis."""
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
        return np.eye(3) + s * k + (1 - c) * (k @ k)

    def link_transforms(self, q: np.ndarray, links: tuple[str, ...] | list[str]) -> np.ndarray:
        """(N, len(links), 4, 4) base-frame transforms of ``links`` for (N, dof) joint angles."""
        q = np.asarray(q, float).reshape(-1, len(self.actuated))
        n = len(q)
        frames: dict[str, np.ndarray] = {self.root: np.broadcast_to(np.eye(4), (n, 4, 4))}

        def frame(link: str) -> np.ndarray:
            if link in frames:
                return frames[link]
            joint = self._by_child.get(link)
            if joint is None:
                raise KeyError(f"link {link!r} is not in the URDF")
            parent = frame(joint.parent)
            T = parent @ joint.origin
            if joint.axis is not None:
                local = np.zeros((n, 4, 4))
                local[:, :3, :3] = self._axis_rotation(joint.axis, q[:, self._index[joint.name]])
                local[:, 3, 3] = 1
                T = T @ local
            frames[link] = T
            return T

        return np.stack([frame(link) for link in links], axis=1)
