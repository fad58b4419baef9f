"""Exact self-collision checks of robot configurations (python-fcl), the half of
:class:`viik.collision.checker.CollisionChecker` that needs no scene.

Only the robot's ``self_collision_pairs`` are checked: every link pair except the
allowed-collision list, which, as MoveIt's setup assistant does for an SRDF, excludes
adjacent links and pairs that collide in every or in no sampled configuration
(:func:`viik.collision.allowed_collisions.compute_allowed_collisions`). The stages, each
exact: the links' inflated bounding spheres; for the Panda's wrist pairs a clearance table
(:mod:`viik.collision.wrist_table`); the convex hulls on the axis through their centroids,
then by a certified separating direction (:mod:`viik.collision.convex_separation`); FCL's
narrow phase on the meshes only for the pairs left.
"""

from __future__ import annotations

import fcl
import numpy as np

from viik.collision.convex_separation import hulls_apart
from viik.collision.link_geometry import (
    Placements,
    centroid_axis_apart,
    link_bvhs,
    link_hull_graph,
    link_hull_vertices,
    link_hulls,
)
from viik.collision.wrist_table import WRIST_PAIRS, load_wrist_table
from viik.robot import Robot
from viik.robot.sphere_kernels import pairs_near, place_spheres

__all__ = ["BROAD_PHASE_INFLATION_M", "SelfCollisionChecker"]

#: Added to every sphere radius in the broad phase: the spheres cover the surface samples
#: they were fitted to, and this covers the surface between samples with room to spare.
BROAD_PHASE_INFLATION_M = 0.01


class SelfCollisionChecker:
    """Self-collision checks for batches of configurations of ``robot``.

    Example:
        >>> from viik.robot import PANDA
        >>> SelfCollisionChecker(PANDA).self_free_proven(PANDA.ready[None]).tolist()
        [True]
    """

    def __init__(self, robot: Robot, self_pairs=None, convex_separation: bool = True) -> None:
        self.robot = robot
        #: Hull pairs FCL would test are first tried by a certified separating direction
        #: (:mod:`viik.collision.convex_separation`); False: FCL's hull test decides every one
        #: (the verdicts are the same, tested; only the time differs).
        self.convex_separation = convex_separation
        pairs = self_pairs if self_pairs is not None else robot.self_collision_pairs
        self.self_pairs = np.array(pairs, dtype=int).reshape(-1, 2)
        # The link BVHs are built once per robot and shared; each checker only owns the
        # (stateful) collision objects placing them.
        self._link_objects = [fcl.CollisionObject(geom, fcl.Transform()) for geom in link_bvhs(robot)]
        self._hull_objects = [fcl.CollisionObject(geom, fcl.Transform()) for geom in link_hulls(robot)]
        # Broad phase: the fitted sphere model, inflated to cover the gaps between the
        # surface samples it was fitted to (mm); a pair whose spheres are all apart cannot touch.
        self.spheres = robot.sphere_model()
        self._radii = self.spheres.radii + BROAD_PHASE_INFLATION_M
        # Per link, one sphere enclosing its inflated spheres (link frame): pairs of links whose
        # enclosing spheres are apart skip the sphere-by-sphere test.
        self._bound_centre = np.zeros((len(robot.link_names), 3))
        self._bound_radius = np.zeros(len(robot.link_names))
        self._bound_links = np.arange(len(robot.link_names), dtype=np.int64)
        for li in range(len(robot.link_names)):
            idx = np.flatnonzero(self.spheres.link == li)
            if len(idx):
                self._bound_centre[li] = self.spheres.centre[idx].mean(0)
                self._bound_radius[li] = (np.linalg.norm(self.spheres.centre[idx] - self._bound_centre[li], axis=1)
                                          + self._radii[idx]).max()
        # Per self pair (a, b): its sphere pairs, flattened for viik.robot.sphere_kernels.pairs_near
        # (pair p's are offsets[p]:offsets[p + 1]), each with its squared reach, and the squared
        # reach of the two links' enclosing spheres.
        first, second, reach, offsets = [], [], [], [0]
        for a, b in self.self_pairs:
            ia, ib = np.flatnonzero(self.spheres.link == a), np.flatnonzero(self.spheres.link == b)
            first.append(np.repeat(ia, len(ib)))
            second.append(np.tile(ib, len(ia)))
            reach.append(((self._radii[ia][:, None] + self._radii[ib][None]) ** 2).ravel())
            offsets.append(offsets[-1] + len(ia) * len(ib))
        self._pair_first = np.concatenate(first + [np.zeros(0, np.int64)]).astype(np.int64)
        self._pair_second = np.concatenate(second + [np.zeros(0, np.int64)]).astype(np.int64)
        self._pair_reach = np.concatenate(reach + [np.zeros(0)])
        self._pair_offsets = np.array(offsets, np.int64)
        self._pair_bound_reach = (self._bound_radius[self.self_pairs[:, 0]] + self._bound_radius[self.self_pairs[:, 1]]) ** 2
        # The wrist table is the Panda's (link indices of its description); other robots check FCL throughout.
        self._wrist_table = load_wrist_table(robot.wrist_table_path) if robot.wrist_table_path else None
        self._wrist_columns = np.array([p for p, pair in enumerate(map(tuple, self.self_pairs)) if pair in WRIST_PAIRS]
                                       if self._wrist_table is not None else [], dtype=int)
        self._request = fcl.CollisionRequest()
        self._hull_vertices, self._hull_offsets, self._hull_centroids = link_hull_vertices(robot)
        self._hull_adj_offsets, self._hull_adj = link_hull_graph(robot)

    # -- helpers ---------------------------------------------------------------------
    def link_transforms(self, q: np.ndarray) -> np.ndarray:
        """(N, L, 4, 4) float64 link transforms of (N, dof) configurations (numpy FK)."""
        return self.robot.link_transforms(q)

    def _place(self, link: int, T: np.ndarray) -> fcl.CollisionObject:
        obj = self._link_objects[link]
        obj.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
        return obj

    def _self_pair_collides(self, a: int, ta: fcl.Transform, b: int, tb: fcl.Transform) -> bool:
        """Exact verdict of link ``a`` at ``ta`` against link ``b`` at ``tb``: the convex hulls
        first (clear hulls prove clear meshes), the meshes only where they touch. With
        ``convex_separation`` the hulls were tried already (every pair that gets here is one that
        :mod:`viik.collision.convex_separation` could not prove apart), so FCL goes to the meshes at once."""
        if not self.convex_separation:
            hull_a, hull_b = self._hull_objects[a], self._hull_objects[b]
            hull_a.setTransform(ta)
            hull_b.setTransform(tb)
            if not self._collide(hull_a, hull_b):
                return False
        mesh_a, mesh_b = self._link_objects[a], self._link_objects[b]
        mesh_a.setTransform(ta)
        mesh_b.setTransform(tb)
        return self._collide(mesh_a, mesh_b)

    def _collide(self, a: fcl.CollisionObject, b: fcl.CollisionObject) -> bool:
        return fcl.collide(a, b, self._request, fcl.CollisionResult()) > 0

    # -- public API ------------------------------------------------------------------
    def sphere_centres(self, transforms: np.ndarray) -> np.ndarray:
        """(N, S, 3) world centres of the broad-phase spheres; pass them to the checks that follow."""
        return self.spheres.world_centres_from_transforms(transforms)

    def self_pair_candidates(self, transforms: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """(N, P) mask of the self-collision pairs whose inflated spheres overlap."""
        if not len(self.self_pairs):
            return np.zeros((len(transforms), 0), bool)
        c = self.sphere_centres(transforms) if centres is None else centres
        bound = place_spheres(np.asarray(transforms, dtype=float), self._bound_links, self._bound_centre)
        return pairs_near(np.asarray(c, dtype=float), bound, self.self_pairs.astype(np.int64),
                          self._pair_bound_reach, self._pair_offsets, self._pair_first, self._pair_second,
                          self._pair_reach)

    def self_free_proven(self, q: np.ndarray) -> np.ndarray:
        """(N,) True where the cheap exact stages alone prove a configuration free of
        self-collision (inflated spheres apart, a clear wrist-table cell, the hulls apart on
        their centroid axis); False means not proven, not colliding. No narrow phase runs:
        about 2 us a configuration, for a screen that must not cost a check's time.

        Example:
            >>> from viik.robot import PANDA
            >>> SelfCollisionChecker(PANDA).self_free_proven(PANDA.ready[None]).tolist()
            [True]
        """
        q = np.asarray(q, float)
        transforms = self.link_transforms(q)
        if len(self.self_pairs) == 0:
            return np.ones(len(q), bool)
        near = self.self_pair_candidates(transforms)
        if self._wrist_columns.size:
            near[np.ix_(self._wrist_table.clear(q), self._wrist_columns)] = False
        self._prune_self_pairs(transforms, near)
        return ~near.any(1)

    def self_collision_from_transforms(self, transforms: np.ndarray, q: np.ndarray | None = None,
                                       centres: np.ndarray | None = None) -> np.ndarray:
        """(N,) self-collision flags from (N, L, 4, 4) link transforms.

        With the configurations ``q`` (N, 7) as well, the wrist pairs of configurations in a
        clear cell of :mod:`viik.collision.wrist_table` skip the narrow phase (exact by its bound).
        ``centres`` (from :meth:`sphere_centres`) skips recomputing the sphere centres.
        """
        out = np.zeros(len(transforms), dtype=bool)
        if len(self.self_pairs) == 0:
            return out
        near = self.self_pair_candidates(transforms, centres)
        if q is not None and self._wrist_columns.size:
            clear = self._wrist_table.clear(np.asarray(q, float))
            near[np.ix_(clear, self._wrist_columns)] = False
        self._prune_self_pairs(np.asarray(transforms, dtype=float), near)
        for k in np.flatnonzero(near.any(1)):
            placed = Placements(transforms[k])
            for p in np.flatnonzero(near[k]):
                a, b = self.self_pairs[p]
                if self._self_pair_collides(a, placed[a], b, placed[b]):
                    out[k] = True
                    break
        return out

    def _prune_self_pairs(self, transforms: np.ndarray, near: np.ndarray) -> None:
        """Clear the self pairs of ``near`` (N, P) whose convex hulls are proven apart (the
        meshes inside them then are too): first on the axis through the hulls' centroids
        (about 1 us; about half of map mode's near pairs), then by a certified separating
        direction (:func:`viik.collision.convex_separation.hulls_apart`, about 2 us against 7-9 us for
        FCL's hull test and placing the two objects; every pair FCL finds apart, measured)."""
        k, p = np.nonzero(near)
        if not len(k):
            return
        a, b = self.self_pairs[p, 0], self.self_pairs[p, 1]
        apart = centroid_axis_apart(self._hull_vertices, self._hull_offsets, self._hull_centroids, a, b, transforms, k)
        near[k[apart], p[apart]] = False
        k, p, a, b = k[~apart], p[~apart], a[~apart], b[~apart]
        if len(k) and self.convex_separation:
            apart = hulls_apart(self._hull_vertices, self._hull_offsets, self._hull_adj_offsets, self._hull_adj,
                                transforms, np.ascontiguousarray(k), np.ascontiguousarray(a), np.ascontiguousarray(b))
            near[k[apart], p[apart]] = False
