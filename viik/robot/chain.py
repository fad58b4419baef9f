"""A URDF kinematic tree evaluated without torch: batched link frames in one compiled loop.

pytorch-kinematics builds the same frames through torch and costs about 50 ms per 1000
configurations for every link of the Panda; the service checks and scores every candidate
by its link frames, so it needs them in well under a millisecond per 1000. Each joint
contributes ``T_parent_child = T_origin(xyz, rpy) @ R_axis(q)`` (revolute) or ``T_origin``
(fixed), composed root to leaf (numba; 0.55 ms per 1000 configurations for the Panda's 12
frames on this project's machine, 2.4 ms as batched numpy products).

The geometric Jacobian of a link follows from the same frames: for each revolute joint i on
its path with world axis a_i through p_i, column i is [a_i x (p - p_i); a_i].

Example:
    >>> from viik.robot.panda import URDF_PATH, LINK_NAMES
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
from numba import njit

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
    """Link frames of a URDF tree of revolute and fixed joints, batched."""

    def __init__(self, joints: list[_Joint], actuated: list[str], root: str) -> None:
        self.root = root
        self.actuated = actuated
        self._by_child = {j.child: j for j in joints}
        self._index = {name: i for i, name in enumerate(actuated)}
        self._joints = {j.name: j for j in joints}
        self._programs: dict[tuple[str, ...], tuple[np.ndarray, ...]] = {}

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
        """(N, len(links), 4, 4) base-frame transforms of ``links`` for (N, dof) joint angles.

        The joints from the root to ``links`` are laid out once per link tuple
        (:meth:`_program`) and composed by one compiled loop, :func:`_compose`."""
        q = np.ascontiguousarray(np.asarray(q, float).reshape(-1, len(self.actuated)))
        return _compose(q, *self._program(tuple(links)))

    def _program(self, links: tuple[str, ...]) -> tuple[np.ndarray, ...]:
        """The joints on the paths to ``links``, parents first: per step its parent's slot (0
        is the root), its origin (4, 4), its unit axis and actuated index (-1: fixed), and the
        slot of each requested link."""
        cached = self._programs.get(links)
        if cached is not None:
            return cached
        slot = {self.root: 0}
        parent, origin, axis, index = [], [], [], []

        def place(link: str) -> int:
            if link in slot:
                return slot[link]
            joint = self._by_child.get(link)
            if joint is None:
                raise KeyError(f"link {link!r} is not in the URDF")
            parent_slot = place(joint.parent)
            parent.append(parent_slot)
            origin.append(joint.origin)
            axis.append(joint.axis if joint.axis is not None else np.zeros(3))
            index.append(self._index[joint.name] if joint.axis is not None else -1)
            slot[link] = len(parent)
            return slot[link]

        outputs = np.array([place(link) for link in links], np.int64)
        program = (np.array(parent, np.int64), np.array(origin, float).reshape(-1, 4, 4),
                   np.array(axis, float).reshape(-1, 3), np.array(index, np.int64), outputs)
        self._programs[links] = program
        return program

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


@njit(cache=True, nogil=True)
def _compose(q: np.ndarray, parent: np.ndarray, origin: np.ndarray, axis: np.ndarray, index: np.ndarray,
             outputs: np.ndarray) -> np.ndarray:
    """(N, len(outputs), 4, 4) frames: per configuration, step s's frame is its parent's frame
    @ origin[s] @ R(axis[s], q[index[s]]) (Rodrigues, R = I + sin q K + (1 - cos q) K^2 with K
    the axis' cross-product matrix; no rotation where index[s] is -1)."""
    n, steps = q.shape[0], parent.shape[0]
    out = np.empty((n, outputs.shape[0], 4, 4))
    frames = np.zeros((steps + 1, 4, 4))
    T = np.empty((4, 4))
    R = np.empty((3, 3))
    for k in range(n):
        for r in range(4):
            for c in range(4):
                frames[0, r, c] = 1.0 if r == c else 0.0
        for s in range(steps):
            P = frames[parent[s]]
            for r in range(4):
                for c in range(4):
                    T[r, c] = P[r, 0] * origin[s, 0, c] + P[r, 1] * origin[s, 1, c] + \
                        P[r, 2] * origin[s, 2, c] + P[r, 3] * origin[s, 3, c]
            F = frames[s + 1]
            if index[s] < 0:
                F[:, :] = T
                continue
            x, y, z = axis[s, 0], axis[s, 1], axis[s, 2]
            sn, v = np.sin(q[k, index[s]]), 1.0 - np.cos(q[k, index[s]])
            R[0, 0], R[0, 1], R[0, 2] = 1.0 - v * (y * y + z * z), -sn * z + v * x * y, sn * y + v * x * z
            R[1, 0], R[1, 1], R[1, 2] = sn * z + v * x * y, 1.0 - v * (x * x + z * z), -sn * x + v * y * z
            R[2, 0], R[2, 1], R[2, 2] = -sn * y + v * x * z, sn * x + v * y * z, 1.0 - v * (x * x + y * y)
            for r in range(4):
                for c in range(3):
                    F[r, c] = T[r, 0] * R[0, c] + T[r, 1] * R[1, c] + T[r, 2] * R[2, c]
                F[r, 3] = T[r, 3]
        for o in range(outputs.shape[0]):
            out[k, o] = frames[outputs[o]]
    return out
