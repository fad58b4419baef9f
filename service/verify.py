"""Exact verification of configurations: FK pose error and FCL self/env collision."""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

import numpy as np
import torch

from viik.collision import CollisionChecker
from viik.robot import panda, pose_errors
from viik.scenes import Scene, scene_hash

__all__ = ["Verification", "verify_configurations", "checker_for"]

_lock = threading.Lock()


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


def verify_configurations(q: np.ndarray, target: np.ndarray, scene: Scene | None,
                          only: np.ndarray | None = None) -> Verification:
    """FK errors of (N, 7) configurations against a (4, 4) target, and FCL collision flags.

    ``only`` restricts the collision checks to a subset (the others read False); errors
    are always computed for all.
    """
    q = np.asarray(q, float)
    with torch.no_grad():
        T = panda(torch.float64).tcp_transform(q).numpy()
    pos, ang = pose_errors(T, np.broadcast_to(target, T.shape))
    idx = np.arange(len(q)) if only is None else np.flatnonzero(only)
    checker = checker_for(scene)
    self_flags = np.zeros(len(q), bool)
    env_flags = np.zeros(len(q), bool) if scene is not None else None
    if len(idx):
        # FCL collision objects are stateful (setTransform): one thread at a time per checker.
        with _lock:
            transforms = checker.link_transforms(q[idx])
            self_flags[idx] = checker.self_collision_from_transforms(transforms)
            if scene is not None:
                env_flags[idx] = checker.env_collision_from_transforms(transforms)
    return Verification(pos, ang, self_flags, env_flags)
