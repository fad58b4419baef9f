"""A collision-free robot state near a preferred one: for the start of a plan, or a rendering.

A planner must start from a valid state (OMPL skips an invalid start and then finds no
path), and a scene rendered with the robot inside an obstacle is a picture no camera could
take. :func:`free_configuration` returns the preferred configuration when it is free, else
the nearest free one (joint-space L2) among deterministic samples drawn around it with a
growing spread, then uniformly — or None when none of them is free.

Example:
    >>> from viik.scenes import load_scene
    >>> from viik.collision import CollisionChecker
    >>> from viik.robot import PANDA
    >>> q = free_configuration(load_scene("env-5"), robot=PANDA)
    >>> labels = CollisionChecker(load_scene("env-5"), robot=PANDA).check(q[None])
    >>> bool(labels.self_collision[0] or labels.env_collision[0])
    False
"""

from __future__ import annotations

import numpy as np

from viik.collision import CollisionChecker
from viik.robot import Robot
from viik.scenes import Scene

__all__ = ["free_configuration", "is_free"]

#: Spreads (radians, per joint) of the rings of samples tried around the preferred state.
SPREADS = (0.05, 0.1, 0.2, 0.4, 0.8)


def is_free(scene: Scene | None, q: np.ndarray, *, robot: Robot) -> np.ndarray:
    """(n,) True where a configuration is inside the limits and free of self- and environment collision (FCL)."""
    return _free(CollisionChecker(scene, robot=robot), q, robot)


def _free(checker: CollisionChecker, q: np.ndarray, robot: Robot) -> np.ndarray:
    q = np.atleast_2d(np.asarray(q, float))
    inside = ((q >= robot.lower) & (q <= robot.upper)).all(1)
    labels = checker.check(q)
    free = inside & ~labels.self_collision
    if labels.env_collision is not None:
        free &= ~labels.env_collision
    return free


def free_configuration(scene: Scene | None, preferred: np.ndarray | None = None, *, robot: Robot,
                       samples: int = 256, seed: int = 0) -> np.ndarray | None:
    """``preferred`` (default: the robot's ready pose) if free, else the nearest free sample.

    Rings of ``samples`` Gaussian samples with the spreads of :data:`SPREADS`, each clipped
    to the limits, then ``samples`` uniform ones; the first ring with a free sample gives the
    one nearest to ``preferred``. None when no sample is free.
    """
    checker = CollisionChecker(scene, robot=robot)   # one checker for every ring
    q0 = robot.ready if preferred is None else np.asarray(preferred, float)
    if _free(checker, q0, robot)[0]:
        return q0.copy()
    rng = np.random.default_rng(seed)
    for spread in SPREADS + (None,):
        if spread is None:
            q = rng.uniform(robot.lower, robot.upper, (samples, robot.dof))
        else:
            q = np.clip(q0 + rng.normal(0, spread, (samples, robot.dof)), robot.lower, robot.upper)
        free = _free(checker, q, robot)
        if free.any():
            candidates = q[free]
            return candidates[np.argmin(np.linalg.norm(candidates - q0, axis=1))]
    return None
