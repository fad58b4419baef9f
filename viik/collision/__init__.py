"""Exact collision checks (FCL) and what makes them fast: convex separation, signed distances,
the wrist clearance table.

The checker, the labels it gives and the sampling helpers built on it are importable from here.
"""

from viik.collision.allowed_collisions import compute_allowed_collisions
from viik.collision.checker import SELF_COLLISION_PAIRS, CollisionChecker, CollisionLabels
from viik.collision.free_configurations import free_configurations
from viik.collision.link_geometry import farthest_points
from viik.collision.self_collision import SelfCollisionChecker

__all__ = ["SELF_COLLISION_PAIRS", "CollisionChecker", "CollisionLabels", "SelfCollisionChecker",
           "compute_allowed_collisions", "farthest_points", "free_configurations"]
