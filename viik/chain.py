"""A URDF kinematic tree evaluated in numpy: batched link frames without torch.

pytorch-kinematics builds the same frames through torch and costs about 50 ms per 1000
configurations for every link of the Panda; the service scores every returned
configuration by its link spheres, so it needs the frames of all links in a few
milliseconds. Each joint contributes ``T_parent_child = T_origin(xyz, rpy) @ R_axis(q)``
(revolute) or ``T_origin`` (fixed), composed root to leaf for all N configurations at once.

The geometric Jacobian of a link follows from the same frames: for each revolute joint i on
its path with world axis a_i through p_i, column i is [a_i x (p - p_i); a_i].

Example:
    >>> from viik.robot import URDF_PATH, LINK_NAMES
    >>> chain = UrdfChain.from_file(URDF_PATH)
    >>> chain.link_transforms(np.zeros((2, 7)), LINK_NAMES).shape
    (2, 11, 4, 4)
    >>> T, J = chain.jacobian(np.zeros((1, 7)), "panda_hand_tcp")
    >>> J.shape
    (1, 6, 7)
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["UrdfChain", "parse_origin"]


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF's fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def parse_origin(element) -> np.ndarray:
    """The 4x4 transform of a URDF ``<origin xyz rpy>`` element (identity when absent)."""
    origin = np.eye(4)
    if element is not None:
        origin[:3, :3] = _rpy_matrix(*map(float, element.get("rpy", "0 0 0").split()))
        origin[:3, 3] = list(map(float, element.get("xyz", "0 0 0").split()))
    return origin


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
        self._joints = {j.name: j for j in joints}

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
            origin = parse_origin(j.find("origin"))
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

    # -- structure -------------------------------------------------------------------
    def joints_to(self, link: str) -> list[str]:
        """Names of the joints from the root to ``link``, root first."""
        out = []
        while link != self.root:
            joint = self._by_child.get(link)
            if joint is None:
                raise KeyError(f"link {link!r} is not in the URDF")
            out.append(joint.name)
            link = joint.parent
        return out[::-1]

    def descendants_of_joint(self, joint: str) -> list[str]:
        """The links moved by ``joint`` (its child and everything below it)."""
        start = self._joints[joint].child
        out, stack = [], [start]
        while stack:
            link = stack.pop()
            out.append(link)
            stack += [j.child for j in self._by_child.values() if j.parent == link]
        return out

    def adjacent_pairs(self, links: tuple[str, ...] | list[str]) -> set[frozenset[str]]:
        """Pairs of ``links`` joined by one joint, or by fixed joints through links not in ``links``
        (MoveIt's "adjacent" rule: such links always touch at the joint)."""
        members = set(links)
        out = set()
        for link in links:
            # Walk up past links without geometry and fixed joints to the nearest member.
            current, moved = link, 0
            while current != self.root:
                joint = self._by_child[current]
                moved += joint.axis is not None
                current = joint.parent
                if current in members:
                    if moved <= 1:
                        out.add(frozenset((link, current)))
                    break
        return out

    def jacobian(self, q: np.ndarray, link: str) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 4) transforms of ``link`` and its (N, 6, dof) geometric Jacobians, rows [v; omega]."""
        q = np.asarray(q, float).reshape(-1, len(self.actuated))
        path = self.joints_to(link)
        n = len(q)
        T = np.broadcast_to(np.eye(4), (n, 4, 4))
        axes, points, columns = [], [], []
        for name in path:
            joint = self._joints[name]
            T = T @ joint.origin
            if joint.axis is not None:
                axes.append(T[:, :3, :3] @ joint.axis)
                points.append(T[:, :3, 3])
                columns.append(self._index[name])
                local = np.zeros((n, 4, 4))
                local[:, :3, :3] = self._axis_rotation(joint.axis, q[:, self._index[name]])
                local[:, 3, 3] = 1
                T = T @ local
        J = np.zeros((n, 6, len(self.actuated)))
        for a, p, c in zip(axes, points, columns):
            J[:, :3, c] = np.cross(a, T[:, :3, 3] - p)
            J[:, 3:, c] = a
        return T, J
