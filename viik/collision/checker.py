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

Self-collision checks only the robot's ``self_collision_pairs``: every link pair except the
allowed-collision list, which, as MoveIt's setup assistant does for an SRDF, excludes
adjacent links and pairs that collide in every or in no sampled configuration (see
:func:`compute_allowed_collisions`). The robot's static links (the Panda's ``panda_link0``,
bolted to the table) are excluded from environment checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import fcl
import numpy as np
import trimesh
from numba import njit

from viik.collision.convex_separation import hull_graph, hull_primitive_apart, hulls_apart
from viik.collision.sdf import PrimitiveTable, part_spheres
from viik.collision.wrist_table import load_wrist_table
from viik.robot import PANDA, Robot
from viik.robot.sphere_kernels import bound_clear, box_touches, pairs_near, place_spheres
from viik.scenes import Box, Capsule, Cylinder, Mesh, Scene, Sphere

__all__ = [
    "SELF_COLLISION_PAIRS",
    "CollisionChecker",
    "CollisionLabels",
    "compute_allowed_collisions",
    "farthest_points",
    "free_configurations",
    "mesh_path",
]

#: The Panda's self-collision pairs (link index pairs into its link_names); see viik.robot.
SELF_COLLISION_PAIRS: tuple[tuple[int, int], ...] = PANDA.self_collision_pairs
ENV_LINKS = PANDA.env_links

#: Witness points per link (mesh vertices, farthest-point sampled), and how deep inside an
#: obstacle one must lie to count (metres): far above FCL's numerical tolerance, so a witness
#: never reports a contact FCL would not.
WITNESS_POINTS = 24
WITNESS_DEPTH_M = 1e-5

#: The scene's distance bound (:meth:`CollisionChecker._distance_bound`): a grid of exact
#: distances to the nearest primitive obstacle, clipped at DISTANCE_BOUND_CLIP_M, over the
#: robot's reach at DISTANCE_BOUND_STEP_M; built once a checker has checked this many
#: configurations (a scene seen once does not pay for it).
DISTANCE_BOUND_AFTER = 1000
DISTANCE_BOUND_STEP_M = 0.05
DISTANCE_BOUND_CLIP_M = 0.2
DISTANCE_BOUND_BOX = (np.array([-1.2, -1.2, -0.4]), np.array([1.2, 1.2, 1.5]))

#: Added to every sphere radius in the broad phase: the spheres cover the surface samples
#: they were fitted to, and this covers the surface between samples with room to spare.
BROAD_PHASE_INFLATION_M = 0.01
def mesh_path(link: str, robot: Robot = PANDA) -> Path:
    """Path of a link's mesh file (the Panda's: inside the installed rtb-data package)."""
    return robot.mesh_file(link)


def link_mesh(link: str, robot: Robot = PANDA) -> trimesh.Trimesh:
    """The link's triangle mesh in the link frame (metres)."""
    return robot.link_mesh(link)


_PER_ROBOT: dict[tuple[str, int], tuple[Robot, object]] = {}


def _per_robot(kind: str, robot: Robot, build):
    """``build(robot)``, made on first use per robot and ``kind`` and shared by every checker
    (keyed by identity: a robot object is never rebuilt under a checker's feet)."""
    entry = _PER_ROBOT.get((kind, id(robot)))
    if entry is None or entry[0] is not robot:
        entry = _PER_ROBOT[(kind, id(robot))] = (robot, build(robot))
    return entry[1]


def _link_geometries(robot: Robot) -> list:
    """One FCL BVH per link of ``robot``, built on first use and shared by every checker."""
    def build(robot: Robot) -> list:
        return [_bvh(mesh.vertices, mesh.faces) for mesh in map(robot.link_mesh, robot.link_names)]
    return _per_robot("bvh", robot, build)


def _link_hulls(robot: Robot) -> list:
    """One FCL Convex per link: the convex hull of its mesh, built on first use and shared."""
    def build(robot: Robot) -> list:
        hulls = []
        for name in robot.link_names:
            hull = robot.link_mesh(name).convex_hull
            faces = np.asarray(hull.faces, np.int64)
            hulls.append(fcl.Convex(np.asarray(hull.vertices, float), len(faces),
                                    np.hstack([np.full((len(faces), 1), 3), faces]).ravel()))
        return hulls
    return _per_robot("hull", robot, build)


def _link_hull_vertices(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The links' convex-hull vertices, concatenated (V, 3), each link's slice offsets (L + 1,)
    and each hull's vertex centroid (L, 3), built on first use and shared by every checker."""
    def build(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        parts = [np.asarray(robot.link_mesh(name).convex_hull.vertices, float) for name in robot.link_names]
        centroids = np.array([v.mean(0) if len(v) else np.zeros(3) for v in parts]).reshape(-1, 3)
        return np.concatenate(parts), np.cumsum([0] + [len(v) for v in parts]).astype(np.int64), centroids
    return _per_robot("hull-vertices", robot, build)


def _link_hull_graph(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Each link's hull vertices' neighbours on the hull (:func:`viik.collision.convex_separation.hull_graph`,
    indices into :func:`_link_hull_vertices`' array), built on first use and shared."""
    def build(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
        hulls = [robot.link_mesh(name).convex_hull for name in robot.link_names]
        offsets, adj_offsets, adj = hull_graph([np.asarray(h.vertices, float) for h in hulls],
                                               [np.asarray(h.faces) for h in hulls])
        if not np.array_equal(offsets, _link_hull_vertices(robot)[1]):
            raise RuntimeError("the links' hulls changed between two builds")
        return adj_offsets, adj
    return _per_robot("hull-graph", robot, build)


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


def _link_witnesses(robot: Robot) -> np.ndarray:
    """(L, WITNESS_POINTS, 3) witness vertices per link in the link frame (a link with fewer
    vertices repeats its first), built on first use and shared by every checker."""
    def build(robot: Robot) -> np.ndarray:
        out = np.zeros((len(robot.link_names), WITNESS_POINTS, 3))
        for li, name in enumerate(robot.link_names):
            w = farthest_points(np.unique(np.asarray(robot.link_mesh(name).vertices, float), axis=0), WITNESS_POINTS)
            out[li] = np.concatenate([w, np.repeat(w[:1], WITNESS_POINTS - len(w), 0)])
        return out
    return _per_robot("witness", robot, build)


def _bvh(vertices: np.ndarray, faces: np.ndarray) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(faces))
    model.addSubModel(np.asarray(vertices, float), np.asarray(faces, np.int64))
    model.endModel()
    return model


def _obstacle_geometry(obstacle) -> tuple[fcl.CollisionGeometry, np.ndarray]:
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
        return _bvh(vertices, faces), vertices
    raise TypeError(f"unsupported obstacle type {type(obstacle).__name__}")


@njit(cache=True, nogil=True)
def _hulls_apart(vertices, offsets, centroids, first, second, transforms, config) -> np.ndarray:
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


class _Placements(dict):
    """One configuration's FCL link transforms, each built once on first use (building one
    costs about 2 us, more than a GJK test of two hulls)."""

    def __init__(self, transforms: np.ndarray) -> None:
        super().__init__()
        self._transforms = transforms

    def __missing__(self, link: int) -> fcl.Transform:
        T = self._transforms[link]
        self[link] = placed = fcl.Transform(T[:3, :3], T[:3, 3])
        return placed


@dataclass
class CollisionLabels:
    """Per-configuration collision flags: ``self_collision`` (N,), ``env_collision`` (N,)."""

    self_collision: np.ndarray
    env_collision: np.ndarray | None


class CollisionChecker:
    """Self- and environment-collision checks for batches of configurations.

    Example:
        >>> from viik.scenes import load_scene
        >>> checker = CollisionChecker(load_scene("env-1"))
        >>> labels = checker.check(np.zeros((3, 7)))
    """

    def __init__(self, scene: Scene | None = None, self_pairs=None, robot: Robot = PANDA,
                 convex_separation: bool = True) -> None:
        self.robot = robot
        #: Hull pairs FCL would test are first tried by a certified separating direction
        #: (:mod:`viik.collision.convex_separation`); False: FCL's hull test decides every one
        #: (the verdicts are the same, tested; only the time differs).
        self.convex_separation = convex_separation
        pairs = self_pairs if self_pairs is not None else robot.self_collision_pairs
        self.self_pairs = np.array(pairs, dtype=int).reshape(-1, 2)
        # The link BVHs are built once per robot and shared; each checker only owns the
        # (stateful) collision objects placing them.
        self._link_objects = [fcl.CollisionObject(geom, fcl.Transform()) for geom in _link_geometries(robot)]
        self._hull_objects = [fcl.CollisionObject(geom, fcl.Transform()) for geom in _link_hulls(robot)]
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
        from viik.collision.wrist_table import WRIST_PAIRS

        # The wrist table is the Panda's (link indices of its description); other robots check FCL throughout.
        self._wrist_table = load_wrist_table(robot.wrist_table_path) if robot.wrist_table_path else None
        self._wrist_columns = np.array([p for p, pair in enumerate(map(tuple, self.self_pairs)) if pair in WRIST_PAIRS]
                                       if self._wrist_table is not None else [], dtype=int)
        self._request = fcl.CollisionRequest()
        self._witnesses = _link_witnesses(robot)
        self._hull_vertices, self._hull_offsets, self._hull_centroids = _link_hull_vertices(robot)
        self._hull_adj_offsets, self._hull_adj = _link_hull_graph(robot)
        self._hull_spheres = _per_robot("hull-spheres", robot, lambda r: part_spheres(*_link_hull_vertices(r)[:2]))
        self.scene = scene
        self._obstacles, lo, hi = [], [], []
        for obstacle in scene.obstacles if scene is not None else []:
            geom, corners = _obstacle_geometry(obstacle)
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

    # -- helpers ---------------------------------------------------------------------
    def link_transforms(self, q: np.ndarray) -> np.ndarray:
        """(N, L, 4, 4) float64 link transforms of (N, dof) configurations (numpy FK)."""
        return self.robot.link_transforms(q)

    def _place(self, link: int, T: np.ndarray) -> fcl.CollisionObject:
        obj = self._link_objects[link]
        obj.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
        return obj

    def _pair_collides(self, a: int, ta: fcl.Transform, b: int | None, tb: fcl.Transform | None,
                       obstacle: fcl.CollisionObject | None = None) -> bool:
        """Exact verdict of link ``a`` at ``ta`` against link ``b`` at ``tb`` or against
        ``obstacle``: the convex hulls first (clear hulls prove clear meshes), the meshes only
        where they touch. With ``convex_separation`` the hulls were tried already (every pair that
        gets here is one that :mod:`viik.collision.convex_separation` could not prove apart: its hulls
        touch, as far as measured), so FCL goes to the meshes at once."""
        if obstacle is None:
            mesh_b = self._link_objects[b]
            if not self.convex_separation:
                hull_a, hull_b = self._hull_objects[a], self._hull_objects[b]
                hull_a.setTransform(ta)
                hull_b.setTransform(tb)
                if not self._collide(hull_a, hull_b):
                    return False
            mesh_b.setTransform(tb)
        elif not self.convex_separation or obstacle not in self._primitive_objects:
            # A mesh obstacle was not tried: its hull test still saves most mesh tests.
            hull_a = self._hull_objects[a]
            hull_a.setTransform(ta)
            if not self._collide(hull_a, obstacle):
                return False
        mesh_a = self._link_objects[a]
        mesh_a.setTransform(ta)
        return self._collide(mesh_a, mesh_b if obstacle is None else obstacle)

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
            >>> CollisionChecker(None).self_free_proven(PANDA.ready[None]).tolist()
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
            placed = _Placements(transforms[k])
            for p in np.flatnonzero(near[k]):
                a, b = self.self_pairs[p]
                if self._pair_collides(a, placed[a], b, placed[b]):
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
        apart = _hulls_apart(self._hull_vertices, self._hull_offsets, self._hull_centroids, a, b, transforms, k)
        near[k[apart], p[apart]] = False
        k, p, a, b = k[~apart], p[~apart], a[~apart], b[~apart]
        if len(k) and self.convex_separation:
            apart = hulls_apart(self._hull_vertices, self._hull_offsets, self._hull_adj_offsets, self._hull_adj,
                                transforms, np.ascontiguousarray(k), np.ascontiguousarray(a), np.ascontiguousarray(b))
            near[k[apart], p[apart]] = False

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
            placed = _Placements(transforms[k])
            for li, o in zip(*np.nonzero(near[k])):
                link = self.env_links[li]
                if self._pair_collides(link, placed[link], None, None, self._obstacles[o]):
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
            >>> CollisionChecker(None).free(PANDA.ready[None]).tolist()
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


def _aabb_d2(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N, M, O) squared distances from points (N, M, 3) to boxes [lo, hi] (O, 3), one axis at a time."""
    d2 = np.zeros(points.shape[:2] + (len(lo),))
    for axis in range(3):
        x = points[:, :, axis, None]
        gap = np.maximum(lo[:, axis] - x, 0.0) + np.maximum(x - hi[:, axis], 0.0)
        d2 += gap * gap
    return d2


def free_configurations(scene: Scene | None, n: int, rng: np.random.Generator | int, robot: Robot = PANDA,
                        accept=None, max_draws: int = 1_000_000) -> np.ndarray:
    """(n, dof) uniformly drawn configurations free of self- and (with a scene) environment collision.

    The one rejection loop behind every "random collision-free target" (evaluation,
    benchmarks, examples). ``accept``, given (q (m, dof), TCP transforms (m, 4, 4)), may
    demand more (e.g. a TCP above the table). Raises ValueError after ``max_draws`` draws.

    Example:
        >>> q = free_configurations(None, 3, 0)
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


def compute_allowed_collisions(n: int = 20000, seed: int = 0, always: float = 0.95,
                               robot: Robot = PANDA) -> list[tuple[int, int]]:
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
