"""The self-collision pairs worth checking, derived as MoveIt's setup assistant derives an
SRDF's allowed-collision matrix (the robot description's ``self_collision_pairs`` are this,
frozen)."""

from __future__ import annotations

import numpy as np

from viik.collision.checker import CollisionChecker
from viik.robot import Robot

__all__ = ["compute_allowed_collisions"]


def compute_allowed_collisions(n: int = 20000, seed: int = 0, always: float = 0.95,
                               *, robot: Robot) -> list[tuple[int, int]]:
    """The self-collision pairs to check, derived as MoveIt's setup assistant does.

    Samples ``n`` uniform configurations and drops a pair when the links are adjacent in
    the chain, when they collide in at least ``always`` of the samples, or when they never
    collide. Returns the remaining (i, j) index pairs into the robot's ``link_names``.
    """
    links = robot.link_names
    all_pairs = [(i, j) for i in range(len(links)) for j in range(i + 1, len(links))]
    checker = CollisionChecker(None, self_pairs=all_pairs, robot=robot)
    transforms = checker.link_transforms(robot.sample_configurations(n, seed))
    counts = np.zeros(len(all_pairs))
    for k in range(n):
        for p, (a, b) in enumerate(all_pairs):
            counts[p] += checker._collide(checker._place(a, transforms[k, a]), checker._place(b, transforms[k, b]))
    adjacent = robot.chain.adjacent_pairs(links)
    return [pair for pair, c in zip(all_pairs, counts)
            if frozenset((links[pair[0]], links[pair[1]])) not in adjacent and 0 < c < always * n]
