"""Exact verification of configurations: FK pose error and FCL self/env collision.

FCL collision objects are stateful (``setTransform``), so a checker serves one thread at a
time: each scene's checker carries its own lock (:func:`checker_lock`), requests for
different scenes never wait on each other, and large batches go to the check pool's worker
processes (:mod:`viik.inference.check_pool`), each with its own checkers.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from viik.collision import CollisionChecker
from viik.inference.lru import WeightedLRU
from viik.robot import Robot
from viik.robot.geometry import pose_errors
from viik.scenes import Mesh, Scene, scene_cache_key

__all__ = ["Verification", "verify_configurations", "checker_for", "checker_lock", "scene_weight"]

#: Checkers are cached by scene hash, bounded by weight (obstacles plus mesh faces, what their
#: FCL models hold), not by count: 20 distinct 6 MB meshes must not pin gigabytes.
CHECKER_CACHE_WEIGHT = 1_000_000
CHECKER_CACHE_ENTRIES = 32

_cache = WeightedLRU(CHECKER_CACHE_ENTRIES, CHECKER_CACHE_WEIGHT)


@dataclass
class Verification:
    position_error_m: np.ndarray
    angular_error_rad: np.ndarray
    self_collision: np.ndarray
    env_collision: np.ndarray | None


def scene_weight(scene: Scene | None) -> int:
    """What a scene's FCL models hold, as the caches weigh it: obstacles plus mesh faces."""
    if scene is None:
        return 1
    return len(scene.obstacles) + sum(len(o.triangles()[1]) for o in scene.obstacles if isinstance(o, Mesh))


def checker_for(scene: Scene | None, robot: Robot, scene_key: str | None = None) -> CollisionChecker:
    """A cached checker per scene and robot (building the link BVHs costs tens of milliseconds).
    ``scene_key``: the scene's :func:`viik.scenes.scene_cache_key`, where the caller has it."""
    key = (scene_key or (scene_cache_key(scene) if scene is not None else "none"), id(robot))
    hit = _cache.get(key)
    if hit is not None:
        return hit
    checker = CollisionChecker(scene, robot=robot)
    checker.lock = threading.Lock()
    return _cache.keep(key, checker, scene_weight(scene))


def checker_lock(checker: CollisionChecker) -> threading.Lock:
    """The lock that serialises the use of one checker's FCL objects."""
    lock = getattr(checker, "lock", None)
    if lock is None:
        lock = checker.lock = threading.Lock()
    return lock


def verify_configurations(q: np.ndarray, target: np.ndarray, scene: Scene | None,
                          only: np.ndarray | None = None, frames: np.ndarray | None = None,
                          self_collision: np.ndarray | None = None, *, robot: Robot) -> Verification:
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
