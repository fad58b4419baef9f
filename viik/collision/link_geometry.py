"""The robot's link geometry as the exact checks use it: FCL meshes and convex hulls per link,
witness vertices, hull vertex tables, obstacle geometries, and the hulls' centroid-axis test.

Everything per robot is built on first use and shared by every checker (keyed by the robot
object's identity).
"""

from __future__ import annotations

import fcl
import numpy as np
from numba import njit

from viik.collision.convex_separation import hull_graph
from viik.robot import Robot
from viik.scenes import Box, Capsule, Cylinder, Mesh, Sphere

__all__ = ["WITNESS_POINTS", "Placements", "bvh_model", "centroid_axis_apart", "farthest_points", "link_bvhs",
           "link_hull_graph", "link_hull_vertices", "link_hulls", "link_witnesses", "obstacle_geometry", "per_robot"]

#: Witness points per link (mesh vertices, farthest-point sampled): see :mod:`viik.collision.checker`.
WITNESS_POINTS = 24


_PER_ROBOT: dict[tuple[str, int], tuple[Robot, object]] = {}


def per_robot(kind: str, robot: Robot, build):
    """``build(robot)``, made on first use per robot and ``kind`` and shared by every checker
    (keyed by identity: a robot object is never rebuilt under a checker's feet)."""
    entry = _PER_ROBOT.get((kind, id(robot)))
    if entry is None or entry[0] is not robot:
        entry = _PER_ROBOT[(kind, id(robot))] = (robot, build(robot))
    return entry[1]


def link_bvhs(robot: Robot) -> list:
    """One FCL BVH per link of ``robot``, built on first use and shared by every checker."""
    def build(robot: Robot) -> list:
        return [bvh_model(mesh.vertices, mesh.faces) for mesh in map(robot.link_mesh, robot.link_names)]
    return per_robot("bvh", robot, build)


def link_hulls(robot: Robot) -> list:
    """One FCL Convex per link: the convex hull of its mesh, built on first use and shared."""
    def build(robot: Robot) -> list:
        hulls = []
        for name in robot.link_names:
            hull = robot.link_mesh(name).convex_hull
            faces = np.asarray(hull.faces, np.int64)
            hulls.append(fcl.Convex(np.asarray(hull.vertices, float), len(faces),
                                    np.hstack([np.full((len(faces), 1), 3), faces]).ravel()))
        return hulls
    return per_robot("hull", robot, build)


def link_hull_vertices(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The links' convex-hull vertices, concatenated (V, 3), each link's slice offsets (L + 1,)
    and each hull's vertex centroid (L, 3), built on first use and shared by every checker."""
    def build(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        parts = [np.asarray(robot.link_mesh(name).convex_hull.vertices, float) for name in robot.link_names]
        centroids = np.array([v.mean(0) if len(v) else np.zeros(3) for v in parts]).reshape(-1, 3)
        return np.concatenate(parts), np.cumsum([0] + [len(v) for v in parts]).astype(np.int64), centroids
    return per_robot("hull-vertices", robot, build)


def link_hull_graph(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Each link's hull vertices' neighbours on the hull (:func:`viik.collision.convex_separation.hull_graph`,
    indices into :func:`link_hull_vertices`' array), built on first use and shared."""
    def build(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
        hulls = [robot.link_mesh(name).convex_hull for name in robot.link_names]
        offsets, adj_offsets, adj = hull_graph([np.asarray(h.vertices, float) for h in hulls],
                                               [np.asarray(h.faces) for h in hulls])
        if not np.array_equal(offsets, link_hull_vertices(robot)[1]):
            raise RuntimeError("the links' hulls changed between two builds")
        return adj_offsets, adj
    return per_robot("hull-graph", robot, build)


def farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """(min(k, n), 3) of the (n, 3) ``points`` by farthest-point sampling (Gonzalez, 1985),
    starting from the point farthest from their mean: spread over the whole set.

    Example:
        >>> farthest_points(np.array([[0.0, 0, 0], [0.1, 0, 0], [1, 0, 0], [0.5, 0, 0]]), 2).tolist()
        [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    """
    points = np.asarray(points, float)
    chosen = [int(np.linalg.norm(points - points.mean(0), axis=1).argmax())]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(min(k, len(points)) - 1):
        chosen.append(int(d.argmax()))
        d = np.minimum(d, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


def link_witnesses(robot: Robot) -> np.ndarray:
    """(L, WITNESS_POINTS, 3) witness vertices per link in the link frame (a link with fewer
    vertices repeats its first), built on first use and shared by every checker."""
    def build(robot: Robot) -> np.ndarray:
        out = np.zeros((len(robot.link_names), WITNESS_POINTS, 3))
        for li, name in enumerate(robot.link_names):
            w = farthest_points(np.unique(np.asarray(robot.link_mesh(name).vertices, float), axis=0), WITNESS_POINTS)
            out[li] = np.concatenate([w, np.repeat(w[:1], WITNESS_POINTS - len(w), 0)])
        return out
    return per_robot("witness", robot, build)


def bvh_model(vertices: np.ndarray, faces: np.ndarray) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(faces))
    model.addSubModel(np.asarray(vertices, float), np.asarray(faces, np.int64))
    model.endModel()
    return model


def obstacle_geometry(obstacle) -> tuple[fcl.CollisionGeometry, np.ndarray]:
    """FCL geometry of an obstacle and its corner points (for the world AABB)."""
    if isinstance(obstacle, Box):
        half = np.asarray(obstacle.size) / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        return fcl.Box(*obstacle.size), corners
    if isinstance(obstacle, Sphere):
        r = obstacle.radius
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * r
        return fcl.Sphere(r), corners
    if isinstance(obstacle, (Cylinder, Capsule)):
        r, half = obstacle.radius, obstacle.length / 2
        cap = r if isinstance(obstacle, Capsule) else 0.0
        corners = np.array([[sx * r, sy * r, sz * (half + cap)] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        geom = fcl.Capsule(r, obstacle.length) if isinstance(obstacle, Capsule) else fcl.Cylinder(r, obstacle.length)
        return geom, corners
    if isinstance(obstacle, Mesh):
        vertices, faces = obstacle.triangles()
        return bvh_model(vertices, faces), vertices
    raise TypeError(f"unsupported obstacle type {type(obstacle).__name__}")


@njit(cache=True, nogil=True)
def centroid_axis_apart(vertices, offsets, centroids, first, second, transforms, config) -> np.ndarray:
    """(P,) True where the convex hulls of links first[p] and second[p] of configuration
    config[p] project onto disjoint intervals of the axis through their centroids: a
    separating axis, so the hulls do not touch (False says nothing). The hull with fewer
    vertices is projected whole, the other only until its interval overlaps: the verdicts
    of projecting both whole, in less time."""
    out = np.zeros(first.shape[0], np.bool_)
    n = np.empty(3)
    for p in range(first.shape[0]):
        Ta, Tb = transforms[config[p], first[p]], transforms[config[p], second[p]]
        for r in range(3):
            ca = Ta[r, 0] * centroids[first[p], 0] + Ta[r, 1] * centroids[first[p], 1] + \
                Ta[r, 2] * centroids[first[p], 2] + Ta[r, 3]
            cb = Tb[r, 0] * centroids[second[p], 0] + Tb[r, 1] * centroids[second[p], 1] + \
                Tb[r, 2] * centroids[second[p], 2] + Tb[r, 3]
            n[r] = ca - cb
        size_a = offsets[first[p] + 1] - offsets[first[p]]
        size_b = offsets[second[p] + 1] - offsets[second[p]]
        whole_lo, whole_hi = np.inf, -np.inf
        apart = True
        for side in range(2):
            # side 0: the smaller hull, whole; side 1: the other, until the intervals overlap
            small_is_a = size_a <= size_b
            use_a = small_is_a if side == 0 else not small_is_a
            T, link = (Ta, first[p]) if use_a else (Tb, second[p])
            # the axis in the link's frame: projections need only the local vertices
            ux = T[0, 0] * n[0] + T[1, 0] * n[1] + T[2, 0] * n[2]
            uy = T[0, 1] * n[0] + T[1, 1] * n[1] + T[2, 1] * n[2]
            uz = T[0, 2] * n[0] + T[1, 2] * n[1] + T[2, 2] * n[2]
            shift = T[0, 3] * n[0] + T[1, 3] * n[1] + T[2, 3] * n[2]
            lo, hi = np.inf, -np.inf
            for v in range(offsets[link], offsets[link + 1]):
                c = vertices[v, 0] * ux + vertices[v, 1] * uy + vertices[v, 2] * uz + shift
                lo, hi = min(lo, c), max(hi, c)
                if side == 1 and lo <= whole_hi and hi >= whole_lo:
                    apart = False     # neither ordering of the intervals can hold any more
                    break
            if side == 0:
                whole_lo, whole_hi = lo, hi
            elif apart:
                apart = lo > whole_hi or hi < whole_lo
        out[p] = apart
    return out


class Placements(dict):
    """One configuration's FCL link transforms, each built once on first use (building one
    costs about 2 us, more than a GJK test of two hulls)."""

    def __init__(self, transforms: np.ndarray) -> None:
        super().__init__()
        self._transforms = transforms

    def __missing__(self, link: int) -> fcl.Transform:
        T = self._transforms[link]
        self[link] = placed = fcl.Transform(T[:3, :3], T[:3, 3])
        return placed
