"""Exact verification of configurations: FK pose error and FCL self/env collision.

FCL collision objects are stateful (``setTransform``), so a checker serves one thread at a
time: each scene's checker carries its own lock (:func:`checker_lock`), and requests for
different scenes never wait on each other.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

import numpy as np

from viik.collision import CollisionChecker
from viik.geometry import pose_errors
from viik.robot import PANDA, Robot
from viik.scenes import Scene, scene_hash

__all__ = ["Verification", "verify_configurations", "checker_for", "checker_lock"]

_locks: dict[int, threading.Lock] = {}
_locks_guard = threading.Lock()


@dataclass
class Verification:
    position_error_m: np.ndarray
    angular_error_rad: np.ndarray
    self_collision: np.ndarray
    env_collision: np.ndarray | None


_ROBOTS: dict[int, Robot] = {}


@functools.lru_cache(maxsize=16)
def _checker(key: str, scene_json: str | None, robot_key: int) -> CollisionChecker:
    return CollisionChecker(Scene.model_validate_json(scene_json) if scene_json else None, robot=_ROBOTS[robot_key])


def checker_for(scene: Scene | None, robot: Robot = PANDA) -> CollisionChecker:
    """A cached checker per scene and robot (building the link BVHs costs tens of milliseconds)."""
    _ROBOTS[id(robot)] = robot
    if scene is None:
        return _checker("none", None, id(robot))
    return _checker(scene_hash(scene), scene.model_dump_json(), id(robot))


def checker_lock(checker: CollisionChecker) -> threading.Lock:
    """The lock that serialises the use of one checker's FCL objects."""
    with _locks_guard:
        return _locks.setdefault(id(checker), threading.Lock())


def verify_configurations(q: np.ndarray, target: np.ndarray, scene: Scene | None,
                          only: np.ndarray | None = None, frames: np.ndarray | None = None,
                          self_collision: np.ndarray | None = None, robot: Robot = PANDA) -> Verification:
    """FK errors of (N, dof) configurations against a (4, 4) target, and FCL collision flags.

    ``only`` restricts the collision checks to a subset (the others read False); errors
    are always computed for all. ``frames`` (N, L + 1, 4, 4), the links then the TCP, and
    ``self_collision`` (N,) skip the FK and the self check when the caller has them.
    """
    q = np.asarray(q, float)
    n_links = len(robot.link_names)
    if frames is None:
        frames = robot.frames(q)
    T, links = frames[:, n_links], frames[:, :n_links]
    pos, ang = pose_errors(T, np.broadcast_to(target, T.shape))
    idx = np.arange(len(q)) if only is None else np.flatnonzero(only)
    checker = checker_for(scene, robot)
    self_flags = np.zeros(len(q), bool) if self_collision is None else np.asarray(self_collision, bool)
    env_flags = np.zeros(len(q), bool) if scene is not None else None
    if len(idx):
        with checker_lock(checker):
            transforms = links[idx]
            if self_collision is None:
                self_flags[idx] = checker.self_collision_from_transforms(transforms, q[idx])
            if scene is not None:
                env_flags[idx] = checker.env_collision_from_transforms(transforms)
    return Verification(pos, ang, self_flags, env_flags)
