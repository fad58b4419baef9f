"""Exact collision checking of robot configurations with python-fcl.

Each link's triangle mesh (the robot description's; for the Panda rtb-data's meshes, MIT
licence, loaded by trimesh) is an
FCL BVH model. A configuration is checked in stages, each exact (it never changes FCL's
verdict) and each only for what the ones before left open:

1. a vectorised broad phase over all N configurations at once: bounding spheres of the
   links (fixed in the link frame) against each other, and against the environment first
   through the scene's distance bound (a grid of exact distances to the nearest primitive
   obstacle, built once a checker has seen DISTANCE_BOUND_AFTER configurations: a sphere
   whose cell clears its radius touches nothing), then against the obstacles' world
   axis-aligned boxes and their exact signed distances;
2. for link-primitive pairs that survive, witness points: 24 of the link mesh's own
   vertices (farthest-point sampled) tested against the obstacle's exact signed distance
   (:mod:`viik.collision.sdf`). A vertex inside the obstacle is a point of a triangle inside it, so FCL's
   narrow phase would report that contact: the pair is decided without calling it. Most
   deeply colliding configurations are decided here (a test checks that the witnesses decide
   a good share and never claim a contact FCL does not see);
3. for the pairs still open, each link's convex hull (an FCL ``Convex``, one GJK call, about
   5 us against 10-60 us for the mesh near a contact): the mesh lies inside its hull, so a
   hull clear of the obstacle (or of the other link's hull) proves the pair free. Near
   misses, the costly part of verifying a free configuration, end here;
4. an exact FCL narrow phase on the meshes only for the pairs whose hulls touch, link
   objects placed with ``setTransform`` and pairs checked one by one (python-fcl's
   broad-phase managers call back into Python per pair and are slower).

:meth:`CollisionChecker.free` answers only "free or not" (what map mode and the baselines
need): environment witnesses first, then self-collision, then the environment narrow phase,
each only for the configurations not yet decided.

Self-collision (:class:`viik.collision.self_collision.SelfCollisionChecker`, which this
checker extends) checks only the robot's ``self_collision_pairs``. The robot's static links
(the Panda's ``panda_link0``, bolted to the table) are excluded from environment checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np

from viik.collision.convex_separation import hull_primitive_apart
from viik.collision.link_geometry import Placements, link_hull_vertices, link_witnesses, obstacle_geometry, per_robot
from viik.collision.sdf import PrimitiveTable, part_spheres
from viik.collision.self_collision import SelfCollisionChecker
from viik.robot import PANDA, Robot
from viik.robot.sphere_kernels import bound_clear, box_touches
from viik.scenes import Mesh, Scene

__all__ = ["SELF_COLLISION_PAIRS", "CollisionChecker", "CollisionLabels"]

#: The Panda's self-collision pairs (link index pairs into its link_names); see viik.robot.
SELF_COLLISION_PAIRS: tuple[tuple[int, int], ...] = PANDA.self_collision_pairs
ENV_LINKS = PANDA.env_links

#: How deep inside an obstacle a witness vertex must lie to count (metres): far above FCL's
#: numerical tolerance, so a witness never reports a contact FCL would not.
WITNESS_DEPTH_M = 1e-5

#: The scene's distance bound (:meth:`CollisionChecker._distance_bound`): a grid of exact
#: distances to the nearest primitive obstacle, clipped at DISTANCE_BOUND_CLIP_M, over the
#: robot's reach at DISTANCE_BOUND_STEP_M; built once a checker has checked this many
#: configurations (a scene seen once does not pay for it).
DISTANCE_BOUND_AFTER = 1000
DISTANCE_BOUND_STEP_M = 0.05
DISTANCE_BOUND_CLIP_M = 0.2
DISTANCE_BOUND_BOX = (np.array([-1.2, -1.2, -0.4]), np.array([1.2, 1.2, 1.5]))


@dataclass
class CollisionLabels:
    """Per-configuration collision flags: ``self_collision`` (N,), ``env_collision`` (N,)."""

    self_collision: np.ndarray
    env_collision: np.ndarray | None


class CollisionChecker(SelfCollisionChecker):
    """Self- and environment-collision checks for batches of configurations.

    Example:
        >>> from viik.scenes import load_scene
        >>> from viik.robot import PANDA
        >>> checker = CollisionChecker(load_scene("env-1"), robot=PANDA)
        >>> labels = checker.check(np.zeros((3, 7)))
    """

    def __init__(self, scene: Scene | None = None, self_pairs=None, *, robot: Robot,
                 convex_separation: bool = True) -> None:
        super().__init__(robot, self_pairs, convex_separation)
        self._witnesses = link_witnesses(robot)
        self._hull_spheres = per_robot("hull-spheres", robot, lambda r: part_spheres(*link_hull_vertices(r)[:2]))
        self.scene = scene
        self._obstacles, lo, hi = [], [], []
        for obstacle in scene.obstacles if scene is not None else []:
            geom, corners = obstacle_geometry(obstacle)
            T = obstacle.transform()
            self._obstacles.append(fcl.CollisionObject(geom, fcl.Transform(T[:3, :3], T[:3, 3])))
            world = corners @ T[:3, :3].T + T[:3, 3]
            lo.append(world.min(0))
            hi.append(world.max(0))
        self._aabb_lo, self._aabb_hi = np.array(lo).reshape(-1, 3), np.array(hi).reshape(-1, 3)
        self._primitives = PrimitiveTable.from_scene(scene)
        # The obstacles viik.collision.convex_separation decides (every kind but a mesh), by identity.
        self._primitive_objects = {obj for obj, kind in zip(self._obstacles, self._primitives.kind) if kind >= 0}
        self._bound_grid: np.ndarray | None = None
        self._configurations_checked = 0
        self.env_links = robot.env_links
        self._env_links_array = np.array(self.env_links, np.int64)
        env_spheres = np.flatnonzero(np.isin(self.spheres.link, self.env_links))
        self._env_spheres = env_spheres
        self._env_sphere_link = np.searchsorted(np.array(self.env_links), self.spheres.link[env_spheres])
        # Two-level broad phase: one sphere per link enclosing its inflated spheres, tested first
        # (N x links x obstacles), then the link's own spheres only where that one touches.
        per_link = [np.flatnonzero(self.spheres.link == li) for li in self.env_links]
        width = max((len(idx) for idx in per_link), default=0)
        self._link_spheres = np.zeros((len(per_link), max(width, 1)), int)
        self._link_sphere_mask = np.zeros((len(per_link), max(width, 1)), bool)
        self._link_centre = np.zeros((len(per_link), 3))
        self._link_radius = np.zeros(len(per_link))
        for j, idx in enumerate(per_link):
            if len(idx) == 0:
                continue
            self._link_spheres[j, :len(idx)] = idx
            self._link_sphere_mask[j, :len(idx)] = True
            centre = self.spheres.centre[idx].mean(0)
            self._link_centre[j] = centre
            self._link_radius[j] = (np.linalg.norm(self.spheres.centre[idx] - centre, axis=1) + self._radii[idx]).max()

    def _obstacle_collides(self, link: int, placed: fcl.Transform, obstacle: fcl.CollisionObject) -> bool:
        """Exact verdict of ``link`` at ``placed`` against ``obstacle``: the link's hull first where
        :mod:`viik.collision.convex_separation` did not try it (a mesh obstacle, or separation
        off), the mesh only where the hull touches."""
        if not self.convex_separation or obstacle not in self._primitive_objects:
            hull = self._hull_objects[link]
            hull.setTransform(placed)
            if not self._collide(hull, obstacle):
                return False
        mesh = self._link_objects[link]
        mesh.setTransform(placed)
        return self._collide(mesh, obstacle)

    def _convex_prune(self, transforms: np.ndarray, near: np.ndarray, rows: np.ndarray) -> None:
        """Clear the link-obstacle pairs of ``near`` (N, L', O) of configurations ``rows`` whose
        link hull a certified separating direction proves apart from its primitive obstacle
        (:func:`viik.collision.convex_separation.hull_primitive_apart`: about 1 us against 5 for FCL's
        hull test with the link placed; every primitive kind; a mesh obstacle is left to FCL)."""
        if not self.convex_separation or not len(rows):
            return
        sub = near[rows]
        k, li, o = np.unravel_index(np.flatnonzero(sub), sub.shape)
        if not len(k):
            return
        links = self._env_links_array[li]
        prim = self._primitives
        apart = hull_primitive_apart(self._hull_vertices, self._hull_offsets, self._hull_adj_offsets, self._hull_adj,
                                     self._hull_centroids, np.asarray(transforms, dtype=float),
                                     np.ascontiguousarray(rows[k]), np.ascontiguousarray(links), np.ascontiguousarray(o),
                                     prim.kind, prim.rotation, prim.position, prim.size)
        near[rows[k[apart]], li[apart], o[apart]] = False

    def _distance_bound(self) -> np.ndarray | None:
        """The scene's distance bound grid, built on first need after DISTANCE_BOUND_AFTER
        configurations; None before, and for scenes with a mesh obstacle (no cheap exact distance).

        Node (i, j, k) holds min(exact distance from its cell's centre to the nearest obstacle,
        DISTANCE_BOUND_CLIP_M); only nodes within the clip of an obstacle's world box are
        evaluated, by the compiled primitive distances (:meth:`viik.collision.sdf.PrimitiveTable.distances`,
        the formulas of :func:`viik.collision.sdf.obstacle_distance`: the same grid, 2.2-4.2 ms for env-1,
        -2 and -5 where the numpy ones took 9.5-15.8). Distance is 1-Lipschitz, so every point
        of the cell is at least the node's value minus half the cell's diagonal from every
        obstacle: a sphere whose centre's cell clears its radius by that much touches none.
        """
        if self._bound_grid is not None or self._configurations_checked < DISTANCE_BOUND_AFTER:
            return self._bound_grid
        if any(isinstance(o, Mesh) for o in self.scene.obstacles):
            return None
        lo, hi = DISTANCE_BOUND_BOX
        step, clip = DISTANCE_BOUND_STEP_M, DISTANCE_BOUND_CLIP_M
        shape = np.ceil((hi - lo) / step).astype(int)
        grid = np.full(shape, clip, np.float32)
        for o, (a_lo, a_hi) in enumerate(zip(self._aabb_lo, self._aabb_hi)):
            i0 = np.clip(np.floor((a_lo - clip - lo) / step).astype(int), 0, shape)
            i1 = np.clip(np.ceil((a_hi + clip - lo) / step).astype(int), 0, shape)
            if (i1 <= i0).any():
                continue
            axes = [lo[d] + (np.arange(i0[d], i1[d]) + 0.5) * step for d in range(3)]
            nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            block = self._primitives.distances(nodes, np.full(len(nodes), o, np.int64)).reshape(i1 - i0)
            view = grid[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
            np.minimum(view, np.minimum(block, clip).astype(np.float32), out=view)
        self._bound_grid = grid
        return grid

    def _clear_spheres(self, centres: np.ndarray) -> np.ndarray | None:
        """(N, S) True where an inflated sphere provably touches no obstacle (the distance
        bound), or None while there is no bound."""
        grid = self._distance_bound()
        if grid is None:
            return None
        slack = np.sqrt(3) / 2 * DISTANCE_BOUND_STEP_M
        return bound_clear(np.asarray(centres, dtype=float), grid, DISTANCE_BOUND_BOX[0],
                           DISTANCE_BOUND_STEP_M, slack, self._radii)

    def _env_candidates(self, transforms: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """(N, L', O) mask: an inflated sphere of link env_links[l] reaches obstacle o.

        First against the obstacle's world AABB, then, for primitives, against its exact
        signed distance (:mod:`viik.collision.sdf`): a sphere that covers part of a link and stays
        farther than its radius from the obstacle proves that part clear.
        """

        n = len(transforms)
        out = np.zeros((n, len(self.env_links), len(self._obstacles)), bool)
        if not self._obstacles:
            return out
        c = self.sphere_centres(transforms) if centres is None else centres
        self._configurations_checked += n
        # Level 0: spheres the scene's distance bound clears touch nothing (and links whose
        # spheres all are); level 1: each open link's enclosing sphere against each obstacle's
        # world AABB; level 2: that link's open spheres against that AABB (one compiled loop).
        clear = self._clear_spheres(c)
        if clear is None:
            clear = np.zeros(c.shape[:2], bool)
        k, li, o, sph = box_touches(np.asarray(transforms, dtype=float), np.asarray(c, dtype=float), clear,
                                    self._env_links_array, self._link_spheres, self._link_sphere_mask,
                                    self._link_centre, self._link_radius, self._aabb_lo, self._aabb_hi, self._radii)
        if len(k) == 0:
            return out
        # Level 3: the exact signed distance of primitive obstacles at those spheres' centres
        # (a mesh obstacle has no closed form: its touches stand).
        prim = self._primitives.primitive[o]
        reach = ~prim
        reach[prim] = self._primitives.distances(c[k[prim], sph[prim]], o[prim]) < self._radii[sph[prim]]
        out[k[reach], li[reach], o[reach]] = True
        return out

    def _witness_hits(self, transforms: np.ndarray, near: np.ndarray) -> np.ndarray:
        """(N,) configurations proved in contact by a witness vertex inside a primitive obstacle,
        among the (N, L', O) candidate pairs ``near``; the proved rows of ``near`` are cleared."""
        out = np.zeros(len(transforms), bool)
        k, li, o = np.unravel_index(np.flatnonzero(near), near.shape)   # far cheaper than a 3-D nonzero
        prim = self._primitives.primitive[o]        # a triangle soup has no inside
        k, li, o = k[prim], li[prim], o[prim]
        if len(k):
            links = self._env_links_array[li]
            T = transforms[k, links]                                                    # (P, 4, 4)
            points = self._witnesses[links] @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]
            width = points.shape[1]
            d = self._primitives.distances(points.reshape(-1, 3), np.repeat(o, width)).reshape(len(k), width)
            out[k[(d < -WITNESS_DEPTH_M).any(1)]] = True
        near[out] = False
        return out

    def _box_prune(self, transforms: np.ndarray, near: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Clear the candidate pairs of ``near`` (N, L', O) (of configurations ``rows`` only, when
        given) whose box obstacle a face axis of the box separates from the link's convex hull
        (exact: the hull holds the mesh): about 1 us a pair, where FCL's hull test costs about
        6 (most near box pairs in env-5)."""
        if rows is not None:
            sub = near[rows]
            self._box_prune(transforms[rows], sub)
            near[rows] = sub
            return
        k, li, o = np.unravel_index(np.flatnonzero(near), near.shape)
        boxes = self._primitives.kind[o] == 0
        if not boxes.any():
            return
        k, li, o = k[boxes], li[boxes], o[boxes]
        links = self._env_links_array[li]
        apart = self._primitives.box_separates(self._hull_vertices, self._hull_offsets, links, transforms[k, links], o,
                                               self._hull_spheres)
        near[k[apart], li[apart], o[apart]] = False

    def _env_narrow(self, transforms: np.ndarray, near: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """(len(rows),) FCL verdicts of the candidate pairs ``near`` (N, L', O) of configurations ``rows``."""
        out = np.zeros(len(rows), dtype=bool)
        for j, k in enumerate(rows):
            placed = Placements(transforms[k])
            for li, o in zip(*np.nonzero(near[k])):
                link = self.env_links[li]
                if self._obstacle_collides(link, placed[link], self._obstacles[o]):
                    out[j] = True
                    break
        return out

    def env_collision_from_transforms(self, transforms: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """(N,) environment-collision flags from (N, L, 4, 4) link transforms."""
        out = np.zeros(len(transforms), dtype=bool)
        if not self._obstacles:
            return out
        near = self._env_candidates(transforms, centres)
        out |= self._witness_hits(transforms, near)
        self._box_prune(transforms, near)
        rows = np.flatnonzero(near.any((1, 2)))
        self._convex_prune(transforms, near, rows)
        rows = rows[near[rows].any((1, 2))]
        out[rows] = self._env_narrow(transforms, near, rows)
        return out

    def env_distance_from_transforms(self, transforms: np.ndarray) -> np.ndarray:
        """(N,) minimum link-obstacle distance in metres (0 where in contact; inf if no obstacles).

        An exact FCL distance query per link-obstacle pair: about ten times the cost of a
        collision check, so it is opt-in.
        """
        out = np.full(len(transforms), np.inf)
        request = fcl.DistanceRequest()
        for k in range(len(transforms)):
            for link in self.env_links:
                obj = self._place(link, transforms[k, link])
                for obstacle in self._obstacles:
                    d = fcl.distance(obj, obstacle, request, fcl.DistanceResult())
                    out[k] = min(out[k], max(d, 0.0))
        return out

    def check(self, q: np.ndarray, env: bool = True) -> CollisionLabels:
        """Self- and (with a scene, unless ``env`` is False) environment-collision flags of (N, dof)
        configurations (radians); FK and the sphere centres are computed once for both."""
        q = np.asarray(q, float)
        transforms = self.link_transforms(q)
        centres = self.sphere_centres(transforms)
        env_flags = self.env_collision_from_transforms(transforms, centres) if env and self.scene is not None else None
        return CollisionLabels(self.self_collision_from_transforms(transforms, q, centres), env_flags)

    def free(self, q: np.ndarray, env: bool = True, transforms: np.ndarray | None = None) -> np.ndarray:
        """(N,) True where a configuration is free of self- and (with a scene, unless ``env`` is
        False) environment collision: the same verdict as :meth:`check`, cheaper.

        Each stage runs only on the configurations not yet decided: the environment's broad
        phase and witness points (most colliding ones end there), then self-collision, then
        the environment's FCL narrow phase. ``transforms`` (N, L, 4, 4), the link frames when
        the caller has them, skips FK.

        Example:
            >>> from viik.robot import PANDA
            >>> CollisionChecker(None, robot=PANDA).free(PANDA.ready[None]).tolist()
            [True]
        """
        q = np.asarray(q, float)
        transforms = self.link_transforms(q) if transforms is None else transforms
        centres = self.sphere_centres(transforms)
        with_env = env and self.scene is not None and bool(self._obstacles)
        near = self._env_candidates(transforms, centres) if with_env else None
        out = ~self._witness_hits(transforms, near) if with_env else np.ones(len(q), bool)
        rows = np.flatnonzero(out)
        out[rows] = ~self.self_collision_from_transforms(transforms[rows], q[rows], centres[rows])
        if with_env:
            rows = np.flatnonzero(out & near.any((1, 2)))
            self._box_prune(transforms, near, rows)
            rows = rows[near[rows].any((1, 2))]
            self._convex_prune(transforms, near, rows)
            rows = rows[near[rows].any((1, 2))]
            out[rows] = ~self._env_narrow(transforms, near, rows)
        return out
