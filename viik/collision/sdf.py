"""Exact signed distance from points to a scene's obstacles (metres; < 0 inside).

The supervision of the learned scene field (:mod:`viik.vision.scene_field`): every primitive has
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

from dataclasses import dataclass

import numpy as np
from numba import njit

from viik.scenes import Box, Capsule, Cylinder, Mesh, Scene, Sphere

__all__ = ["obstacle_distance", "scene_distance", "PrimitiveTable", "part_spheres", "warm_up"]

_KIND = {Box: 0, Sphere: 1, Cylinder: 2, Capsule: 3}


def _local(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return (points - transform[:3, 3]) @ transform[:3, :3]


_MESHES: dict[int, tuple] = {}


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

        # Built once per obstacle object (a few kept): its spatial index is the costly part.
        held = _MESHES.get(id(obstacle))
        if held is None or held[0] is not obstacle:
            if len(_MESHES) >= 32:
                _MESHES.pop(next(iter(_MESHES)))
            held = _MESHES[id(obstacle)] = (obstacle, trimesh.Trimesh(*obstacle.triangles(), process=False))
        mesh = held[1]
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


@dataclass(frozen=True)
class PrimitiveTable:
    """A scene's obstacles as arrays, for the compiled distance (:meth:`distances`): per obstacle
    its kind (0 box, 1 sphere, 2 cylinder, 3 capsule, -1 mesh: no closed form here), its
    pose (rotation (O, 3, 3), position (O, 3)) and its sizes (box: half extents; sphere:
    radius; cylinder and capsule: radius, half length).

    Example:
        >>> scene = Scene(obstacles=[{"type": "sphere", "radius": 0.1, "position": [1, 0, 0]}])
        >>> table = PrimitiveTable.from_scene(scene)
        >>> [round(float(d), 3) for d in table.distances(np.array([[1.3, 0, 0]]), np.array([0]))]
        [0.2]
    """

    kind: np.ndarray
    rotation: np.ndarray
    position: np.ndarray
    size: np.ndarray

    @classmethod
    def from_scene(cls, scene: Scene | None) -> PrimitiveTable:
        obstacles = scene.obstacles if scene is not None else []
        kind = np.full(len(obstacles), -1, np.int64)
        rotation, position = np.zeros((len(obstacles), 3, 3)), np.zeros((len(obstacles), 3))
        size = np.zeros((len(obstacles), 3))
        for o, obstacle in enumerate(obstacles):
            T = obstacle.transform()
            rotation[o], position[o] = T[:3, :3], T[:3, 3]
            kind[o] = _KIND.get(type(obstacle), -1)
            if isinstance(obstacle, Box):
                size[o] = np.asarray(obstacle.size) / 2
            elif isinstance(obstacle, Sphere):
                size[o, 0] = obstacle.radius
            elif isinstance(obstacle, (Cylinder, Capsule)):
                size[o, :2] = obstacle.radius, obstacle.length / 2
        return cls(kind, rotation, position, size)

    @property
    def primitive(self) -> np.ndarray:
        """(O,) True for the obstacles with a closed-form distance."""
        return self.kind >= 0

    def box_separates(self, vertices: np.ndarray, offsets: np.ndarray, part: np.ndarray, transforms: np.ndarray,
                      which: np.ndarray, spheres: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(P,) True where box obstacle which[p] provably misses the convex set spanned by
        vertices[offsets[part[p]]:offsets[part[p] + 1]] (a part's frame), placed by
        transforms[p] (P, 4, 4): on one of the box's face axes the set's projection lies wholly
        beyond the box's (the separating-axis test, restricted to the box's three axes: a
        sufficient condition, so False says nothing). False for every other kind.

        Each part's bounding sphere about its vertices' centroid decides first (its projection
        beyond the box's on an axis: so is every vertex's), and the vertex loop stops as soon
        as no axis can separate any more: the verdicts of the whole test, in less time.
        ``spheres``: :func:`part_spheres` of the same vertices, where the caller keeps them."""
        vertices = np.ascontiguousarray(vertices, dtype=float)
        offsets = np.asarray(offsets, np.int64)
        centres, radii = part_spheres(vertices, offsets) if spheres is None else spheres
        return _box_separates(vertices, offsets, centres, radii, np.asarray(part, np.int64),
                              np.asarray(transforms, dtype=float), np.asarray(which, np.int64), self.kind,
                              self.rotation, self.position, self.size)

    def distances(self, points: np.ndarray, which: np.ndarray) -> np.ndarray:
        """(M,) signed distance of points (M, 3) to obstacles ``which`` (M,), each a primitive:
        :func:`obstacle_distance`'s formulas in one compiled loop, without its per-call cost."""
        return _primitive_distances(np.ascontiguousarray(points, dtype=float), np.asarray(which, np.int64),
                                    self.kind, self.rotation, self.position, self.size)


@njit(cache=True, nogil=True)
def _primitive_distances(points, which, kind, rotation, position, size):
    out = np.empty(points.shape[0])
    for t in range(points.shape[0]):
        o = which[t]
        R = rotation[o]
        dx, dy, dz = points[t, 0] - position[o, 0], points[t, 1] - position[o, 1], points[t, 2] - position[o, 2]
        # p_local = R^T (p - t), as (p - t) @ R in obstacle_distance
        x = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        y = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        z = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        k = kind[o]
        if k == 0:
            qx, qy, qz = abs(x) - size[o, 0], abs(y) - size[o, 1], abs(z) - size[o, 2]
            ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
            out[t] = np.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, qy, qz), 0.0)
        elif k == 1:
            out[t] = np.sqrt(x * x + y * y + z * z) - size[o, 0]
        elif k == 2:
            wa, wb = np.sqrt(x * x + y * y) - size[o, 0], abs(z) - size[o, 1]
            oa, ob = max(wa, 0.0), max(wb, 0.0)
            out[t] = np.sqrt(oa * oa + ob * ob) + min(max(wa, wb), 0.0)
        elif k == 3:
            zc = z - min(max(z, -size[o, 1]), size[o, 1])
            out[t] = np.sqrt(x * x + y * y + zc * zc) - size[o, 0]
        else:
            out[t] = np.nan
    return out


def part_spheres(vertices: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each part's vertex centroid (K, 3) and the radius (K,) of the sphere about it that holds
    all of vertices[offsets[k]:offsets[k + 1]] (padded against rounding).

    Example:
        >>> centres, radii = part_spheres(np.array([[0.0, 0, 0], [2, 0, 0], [5, 5, 5]]), np.array([0, 2, 3]))
        >>> centres.tolist(), bool(abs(radii[0] - 1) < 1e-6 and radii[1] < 1e-6)
        ([[1.0, 0.0, 0.0], [5.0, 5.0, 5.0]], True)
    """
    centres = np.zeros((len(offsets) - 1, 3))
    radii = np.zeros(len(offsets) - 1)
    for j in range(len(offsets) - 1):
        v = vertices[offsets[j]:offsets[j + 1]]
        if len(v):
            centres[j] = v.mean(0)
            radii[j] = np.sqrt(((v - centres[j]) ** 2).sum(1)).max() * (1 + 1e-9) + 1e-12
    return centres, radii


@njit(cache=True, nogil=True)
def _box_separates(vertices, offsets, centres, radii, part, transforms, which, kind, rotation, position, size):
    out = np.zeros(part.shape[0], np.bool_)
    u = np.empty((3, 3))
    shift = np.empty(3)
    lo = np.empty(3)
    hi = np.empty(3)
    for p in range(part.shape[0]):
        o = which[p]
        if kind[o] != 0:
            continue
        T, R, j = transforms[p], rotation[o], part[p]
        # The box's axes in the part's frame (u[a] = T_R^T R_a) and the offset of the part's
        # origin along them: a vertex's coordinate on axis a is v . u[a] + shift[a].
        for a in range(3):
            for r in range(3):
                u[a, r] = T[0, r] * R[0, a] + T[1, r] * R[1, a] + T[2, r] * R[2, a]
            shift[a] = (T[0, 3] - position[o, 0]) * R[0, a] + (T[1, 3] - position[o, 1]) * R[1, a] + \
                (T[2, 3] - position[o, 2]) * R[2, a]
        # The part's bounding sphere: beyond the box's slab on an axis, so is every vertex.
        done = False
        for a in range(3):
            c = centres[j, 0] * u[a, 0] + centres[j, 1] * u[a, 1] + centres[j, 2] * u[a, 2] + shift[a]
            if c - radii[j] > size[o, a] or c + radii[j] < -size[o, a]:
                out[p] = True
                done = True
                break
        if done:
            continue
        lo[:] = np.inf
        hi[:] = -np.inf
        open_axes = 3
        for v in range(offsets[j], offsets[j + 1]):
            x, y, z = vertices[v, 0], vertices[v, 1], vertices[v, 2]
            for a in range(3):
                if lo[a] <= size[o, a] and hi[a] >= -size[o, a]:
                    continue          # this axis can no longer separate
                c = x * u[a, 0] + y * u[a, 1] + z * u[a, 2] + shift[a]
                lo[a] = min(lo[a], c)
                hi[a] = max(hi[a], c)
                if lo[a] <= size[o, a] and hi[a] >= -size[o, a]:
                    open_axes -= 1
            if open_axes == 0:
                break                 # no axis separates: False, as the whole loop would say
        if open_axes > 0:
            for a in range(3):
                if lo[a] > size[o, a] or hi[a] < -size[o, a]:
                    out[p] = True
                    break
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the primitive tables' loops, as
    :func:`viik.robot.sphere_kernels.warm_up` does the sphere kernels: no request pays for it."""
    from viik.scenes import Scene

    table = PrimitiveTable.from_scene(Scene(obstacles=[{"type": "box", "size": [0.1, 0.1, 0.1]}]))
    table.distances(np.zeros((1, 3)), np.zeros(1, np.int64))
    table.box_separates(np.zeros((1, 3)), np.array([0, 1]), np.zeros(1, np.int64), np.eye(4)[None],
                        np.zeros(1, np.int64))
