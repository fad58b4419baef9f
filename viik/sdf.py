"""Exact signed distance from points to a scene's obstacles (metres; < 0 inside).

The supervision of the learned scene field (:mod:`viik.scene_field`): every primitive has
a closed-form distance in its own frame (Quilez's formulas), evaluated for all points at
once; meshes use trimesh's signed distance. The scene's distance is the minimum over its
obstacles, so overlapping obstacles are handled as their union (exact outside, a bound
inside).

    box (half extents h):       q = |p| - h;  d = |max(q, 0)| + min(max_i q_i, 0)
    sphere (radius r):          d = |p| - r
    cylinder (r, half len l):   w = (|p_xy| - r, |p_z| - l);  d = |max(w, 0)| + min(max(w), 0)
    capsule (r, half len l):    d = |p - (0, 0, clamp(p_z, -l, l))| - r

Example:
    >>> from viik.scenes import Scene
    >>> scene = Scene(obstacles=[{"type": "sphere", "radius": 0.1, "position": [1, 0, 0]}])
    >>> [round(float(d), 3) for d in scene_distance(scene, np.array([[1.0, 0, 0], [1.3, 0, 0]]))]
    [-0.1, 0.2]
"""

from __future__ import annotations

import numpy as np

from viik.scenes import Box, Capsule, Cylinder, Mesh, Scene, Sphere

__all__ = ["obstacle_distance", "scene_distance"]


def _local(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return (points - transform[:3, 3]) @ transform[:3, :3]


def obstacle_distance(obstacle, points: np.ndarray) -> np.ndarray:
    """(N,) signed distance of (N, 3) base-frame points to one obstacle."""
    p = _local(np.asarray(points, float), obstacle.transform())
    if isinstance(obstacle, Box):
        q = np.abs(p) - np.asarray(obstacle.size) / 2
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    if isinstance(obstacle, Sphere):
        return np.linalg.norm(p, axis=-1) - obstacle.radius
    if isinstance(obstacle, Cylinder):
        w = np.stack([np.linalg.norm(p[:, :2], axis=-1) - obstacle.radius, np.abs(p[:, 2]) - obstacle.length / 2], -1)
        return np.linalg.norm(np.maximum(w, 0), axis=-1) + np.minimum(w.max(-1), 0)
    if isinstance(obstacle, Capsule):
        half = obstacle.length / 2
        axis_point = np.zeros_like(p)
        axis_point[:, 2] = np.clip(p[:, 2], -half, half)
        return np.linalg.norm(p - axis_point, axis=-1) - obstacle.radius
    if isinstance(obstacle, Mesh):
        import trimesh

        vertices, faces = obstacle.triangles()
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        # trimesh counts inside as positive; ours is the usual convention (inside < 0).
        return -trimesh.proximity.signed_distance(mesh, p)
    raise TypeError(f"unsupported obstacle type {type(obstacle).__name__}")


def scene_distance(scene: Scene, points: np.ndarray, chunk: int = 200_000) -> np.ndarray:
    """(N,) signed distance of (N, 3) points to the nearest obstacle (inf with none)."""
    points = np.asarray(points, float).reshape(-1, 3)
    out = np.full(len(points), np.inf)
    for start in range(0, len(points), chunk):
        part = points[start:start + chunk]
        for obstacle in scene.obstacles:
            out[start:start + chunk] = np.minimum(out[start:start + chunk], obstacle_distance(obstacle, part))
    return out
