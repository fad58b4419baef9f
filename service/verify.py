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
import torch

from viik.collision import CollisionChecker
from viik.robot import LINK_NAMES, panda, pose_errors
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


@functools.lru_cache(maxsize=16)
def _checker(key: str, scene_json: str | None) -> CollisionChecker:
    return CollisionChecker(Scene.model_validate_json(scene_json) if scene_json else None)


def checker_for(scene: Scene | None) -> CollisionChecker:
    """A cached checker per scene (building the link BVHs costs tens of milliseconds)."""
    if scene is None:
        return _checker("none", None)
    return _checker(scene_hash(scene), scene.model_dump_json())


def checker_lock(checker: CollisionChecker) -> threading.Lock:
    """The lock that serialises the use of one checker's FCL objects."""
    with _locks_guard:
        return _locks.setdefault(id(checker), threading.Lock())


def verify_configurations(q: np.ndarray, target: np.ndarray, scene: Scene | None,
                          only: np.ndarray | None = None, frames: np.ndarray | None = None,
                          self_collision: np.ndarray | None = None) -> Verification:
    """FK errors of (N, 7) configurations against a (4, 4) target, and FCL collision flags.

    ``only`` restricts the collision checks to a subset (the others read False); errors
    are always computed for all. ``frames`` (N, L + 1, 4, 4), the links then the TCP, and
    ``self_collision`` (N,) skip the FK and the self check when the caller has them.
    """
    q = np.asarray(q, float)
    if frames is None:
        with torch.no_grad():
            T = panda(torch.float64).tcp_transform(q).numpy()
        links = None
    else:
        T, links = frames[:, len(LINK_NAMES)], frames[:, :len(LINK_NAMES)]
    pos, ang = pose_errors(T, np.broadcast_to(target, T.shape))
    idx = np.arange(len(q)) if only is None else np.flatnonzero(only)
    checker = checker_for(scene)
    self_flags = np.zeros(len(q), bool) if self_collision is None else np.asarray(self_collision, bool)
    env_flags = np.zeros(len(q), bool) if scene is not None else None
    if len(idx):
        with checker_lock(checker):
            transforms = checker.link_transforms(q[idx]) if links is None else links[idx]
            if self_collision is None:
                self_flags[idx] = checker.self_collision_from_transforms(transforms, q[idx])
            if scene is not None:
                env_flags[idx] = checker.env_collision_from_transforms(transforms)
    return Verification(pos, ang, self_flags, env_flags)
