"""Uniformly drawn collision-free configurations: the one rejection loop behind every
"random collision-free target" (evaluation, benchmarks, examples, tests)."""

from __future__ import annotations

import numpy as np

from viik.collision.checker import CollisionChecker
from viik.robot import Robot
from viik.scenes import Scene

__all__ = ["free_configurations"]


def free_configurations(scene: Scene | None, n: int, rng: np.random.Generator | int, *, robot: Robot,
                        accept=None, max_draws: int = 1_000_000) -> np.ndarray:
    """(n, dof) uniformly drawn configurations free of self- and (with a scene) environment collision.

    The one rejection loop behind every "random collision-free target" (evaluation,
    benchmarks, examples). ``accept``, given (q (m, dof), TCP transforms (m, 4, 4)), may
    demand more (e.g. a TCP above the table). Raises ValueError after ``max_draws`` draws.

    Example:
        >>> from viik.robot import PANDA
        >>> q = free_configurations(None, 3, 0, robot=PANDA)
        >>> q.shape
        (3, 7)
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    checker = CollisionChecker(scene, robot=robot)
    chosen, have, drawn = [], 0, 0
    while have < n:
        if drawn >= max_draws:
            raise ValueError(f"only {have} of {n} free configurations in {drawn} draws")
        m = max(4 * (n - have), 16)
        q = robot.sample_configurations(m, rng)
        drawn += m
        labels = checker.check(q)
        keep = ~labels.self_collision
        if labels.env_collision is not None:
            keep &= ~labels.env_collision
        if accept is not None:
            keep &= np.asarray(accept(q, robot.tcp_transform(q)), bool)
        chosen.append(q[keep])
        have += int(keep.sum())
    return np.concatenate(chosen)[:n]
