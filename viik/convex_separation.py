"""Exact separation of convex hulls from one another and from primitive obstacles, compiled.

The exact checks' narrow phase tests a link's convex hull before its mesh (a hull apart
proves the mesh apart). FCL's hull test costs about 5 us a pair, plus about 2.5 us to place
the two objects from Python; most of the pairs that reach it are apart (env-1's hard
targets: 89 % of link-obstacle pairs, most of the obstacles cylinders and capsules; env-5:
87 % of the self pairs). This module decides those pairs in one compiled loop.

Two convex sets A and B are disjoint exactly when the origin lies outside their Minkowski
difference D = A - B. Gilbert's algorithm (Gilbert, Johnson and Keerthi 1988, in its
simplest form) walks a point x of D towards the origin,

    s = argmin_{y in D} x . y = a*(-x) - b*(x),      x <- the point of [x, s] nearest the origin,

with a*(u) = argmax_{a in A} u . a (a hull's vertex, found by hill climbing on its vertex
graph; a primitive's support point in closed form). Once ``x . s > 0`` the plane normal to x
separates: every point of D has x . y >= x . s > 0. That verdict is then *certified*: every
vertex of each hull is projected on x, and the pair is declared apart only if

    min_{a in A} x . a  >  max_{b in B} x . b  (+ a margin of 1e-9 |x|),

which holds for the sets whatever the hill climb found. A pair that is not certified within
ITERATIONS steps (touching, overlapping, or apart by less than the walk resolved) says
nothing: FCL decides it as before. So the test can only ever clear pairs that are apart.

Primitives (:class:`viik.sdf.PrimitiveTable`'s kinds): box (half extents), sphere (radius),
cylinder and capsule (radius, half length, along their local z).

Example:
    >>> import numpy as np
    >>> cube = np.array([[x, y, z] for x in (0.0, 1) for y in (0.0, 1) for z in (0.0, 1)])
    >>> offsets, adj_offsets, adj = hull_graph([cube, cube])            # two links, one cube each
    >>> vertices = np.concatenate([cube, cube])
    >>> T = np.tile(np.eye(4), (1, 2, 1, 1)); T[0, 1, 0, 3] = 1.5      # the second cube 0.5 m away
    >>> z = np.zeros(1, np.int64)
    >>> bool(hulls_apart(vertices, offsets, adj_offsets, adj, T, z, z, z + 1)[0])
    True
    >>> T[0, 1, 0, 3] = 0.9                                              # overlapping
    >>> bool(hulls_apart(vertices, offsets, adj_offsets, adj, T, z, z, z + 1)[0])
    False
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["hull_graph", "hulls_apart", "hull_primitive_apart", "ITERATIONS"]

#: Gilbert steps before a pair is left to FCL.
ITERATIONS = 16
_MARGIN = 1e-9


def hull_graph(parts: list[np.ndarray], faces: list[np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offsets (K + 1,), adjacency offsets (V + 1,), adjacency (E,)) of K convex parts'
    vertices concatenated in order: each vertex's neighbours on its hull (global indices),
    from the hull's triangles ``faces`` (each part's own vertex indices), or, without them,
    computed with scipy's ConvexHull (every part's points must then be its hull's vertices)."""
    offsets = np.cumsum([0] + [len(p) for p in parts]).astype(np.int64)
    neighbours: list[set[int]] = [set() for _ in range(int(offsets[-1]))]
    for k, points in enumerate(parts):
        if len(points) == 0:
            continue
        if faces is not None:
            tri = np.asarray(faces[k], np.int64)
        else:
            from scipy.spatial import ConvexHull

            tri = ConvexHull(np.asarray(points, float)).simplices
        base = int(offsets[k])
        for a, b, c in tri:
            for u, v in ((a, b), (b, c), (c, a)):
                neighbours[base + u].add(base + v)
                neighbours[base + v].add(base + u)
    adj_offsets = np.cumsum([0] + [len(n) for n in neighbours]).astype(np.int64)
    adj = np.array([v for n in neighbours for v in sorted(n)], np.int64)
    return offsets, adj_offsets, adj


@njit(cache=True, nogil=True)
def _climb(vertices, adj_offsets, adj, start, ux, uy, uz):
    """The vertex (global index) maximising u . v found by steepest ascent from ``start``."""
    best = start
    value = vertices[best, 0] * ux + vertices[best, 1] * uy + vertices[best, 2] * uz
    while True:
        step = -1
        for e in range(adj_offsets[best], adj_offsets[best + 1]):
            w = adj[e]
            val = vertices[w, 0] * ux + vertices[w, 1] * uy + vertices[w, 2] * uz
            if val > value:
                value, step = val, w
        if step < 0:
            return best
        best = step


@njit(cache=True, nogil=True)
def _hull_extent(vertices, lo, hi, ux, uy, uz, want_max):
    """max (or min) of u . v over vertices[lo:hi]: the certificate's full projection."""
    out = -np.inf if want_max else np.inf
    for v in range(lo, hi):
        val = vertices[v, 0] * ux + vertices[v, 1] * uy + vertices[v, 2] * uz
        if want_max:
            out = max(out, val)
        else:
            out = min(out, val)
    return out


@njit(cache=True, nogil=True)
def _to_local(T, x0, x1, x2):
    """R^T x for the rotation of T (a direction into the link's frame)."""
    return (T[0, 0] * x0 + T[1, 0] * x1 + T[2, 0] * x2,
            T[0, 1] * x0 + T[1, 1] * x1 + T[2, 1] * x2,
            T[0, 2] * x0 + T[1, 2] * x1 + T[2, 2] * x2)


@njit(cache=True, nogil=True)
def _to_world(T, v0, v1, v2):
    return (T[0, 0] * v0 + T[0, 1] * v1 + T[0, 2] * v2 + T[0, 3],
            T[1, 0] * v0 + T[1, 1] * v1 + T[1, 2] * v2 + T[1, 3],
            T[2, 0] * v0 + T[2, 1] * v1 + T[2, 2] * v2 + T[2, 3])


@njit(cache=True, nogil=True)
def _primitive_support(kind, R, p, size, x0, x1, x2):
    """argmax over the primitive of x . o (world), and that maximum."""
    norm = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    o0, o1, o2 = p[0], p[1], p[2]
    if kind == 0:
        for i in range(3):
            d = x0 * R[0, i] + x1 * R[1, i] + x2 * R[2, i]
            s = size[i] if d >= 0 else -size[i]
            o0 += s * R[0, i]
            o1 += s * R[1, i]
            o2 += s * R[2, i]
    else:
        if kind == 2 or kind == 3:       # along the axis: the end the direction points to
            d = x0 * R[0, 2] + x1 * R[1, 2] + x2 * R[2, 2]
            s = size[1] if d >= 0 else -size[1]
            o0 += s * R[0, 2]
            o1 += s * R[1, 2]
            o2 += s * R[2, 2]
        r = size[0]
        if kind == 2:                    # a cylinder's rim: the direction's part across the axis
            d = x0 * R[0, 2] + x1 * R[1, 2] + x2 * R[2, 2]
            q0, q1, q2 = x0 - d * R[0, 2], x1 - d * R[1, 2], x2 - d * R[2, 2]
            qn = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            if qn > 1e-12 * max(norm, 1e-300):
                o0 += r * q0 / qn
                o1 += r * q1 / qn
                o2 += r * q2 / qn
        elif norm > 0:                   # sphere, capsule: round in every direction
            o0 += r * x0 / norm
            o1 += r * x1 / norm
            o2 += r * x2 / norm
    return o0, o1, o2, x0 * o0 + x1 * o1 + x2 * o2


@njit(cache=True, nogil=True)
def hull_primitive_apart(vertices, offsets, adj_offsets, adj, centroids, transforms, config, link,
                         obstacle, kind, rotation, position, size):
    """(P,) True where the convex hull of link[p] (vertices[offsets[l]:offsets[l + 1]], its
    frame) placed by transforms[config[p], link[p]] is certified apart from primitive obstacle
    obstacle[p] (kind, rotation, position, size: :class:`viik.sdf.PrimitiveTable`); False says
    nothing (a mesh obstacle, kind -1, is always False)."""
    out = np.zeros(config.shape[0], np.bool_)
    for p in range(config.shape[0]):
        o = obstacle[p]
        k = kind[o]
        if k < 0:
            continue
        li = link[p]
        lo, hi = offsets[li], offsets[li + 1]
        if hi <= lo:
            continue
        T = transforms[config[p], li]
        R, pos, sz = rotation[o], position[o], size[o]
        c0, c1, c2 = _to_world(T, centroids[li, 0], centroids[li, 1], centroids[li, 2])
        x0, x1, x2 = c0 - pos[0], c1 - pos[1], c2 - pos[2]
        start = lo
        for _ in range(ITERATIONS):
            xx = x0 * x0 + x1 * x1 + x2 * x2
            if xx < 1e-24:
                break
            u0, u1, u2 = _to_local(T, -x0, -x1, -x2)
            start = _climb(vertices, adj_offsets, adj, start, u0, u1, u2)
            a0, a1, a2 = _to_world(T, vertices[start, 0], vertices[start, 1], vertices[start, 2])
            b0, b1, b2, b_max = _primitive_support(k, R, pos, sz, x0, x1, x2)
            s0, s1, s2 = a0 - b0, a1 - b1, a2 - b2
            if x0 * s0 + x1 * s1 + x2 * s2 > 0:
                # Certify on all of the hull's vertices (the primitive's maximum is exact).
                v0, v1, v2 = _to_local(T, x0, x1, x2)
                shift = x0 * T[0, 3] + x1 * T[1, 3] + x2 * T[2, 3]
                a_min = _hull_extent(vertices, lo, hi, v0, v1, v2, False) + shift
                out[p] = a_min > b_max + _MARGIN * np.sqrt(xx)
                break
            # Gilbert's step: the point of segment [x, s] nearest the origin.
            d0, d1, d2 = s0 - x0, s1 - x1, s2 - x2
            dd = d0 * d0 + d1 * d1 + d2 * d2
            if dd < 1e-30:
                break
            t = min(max(-(x0 * d0 + x1 * d1 + x2 * d2) / dd, 0.0), 1.0)
            x0, x1, x2 = x0 + t * d0, x1 + t * d1, x2 + t * d2
    return out


@njit(cache=True, nogil=True)
def hulls_apart(vertices, offsets, adj_offsets, adj, transforms, config, first, second):
    """(P,) True where the convex hulls of links first[p] and second[p] of configuration
    config[p] (transforms (N, L, 4, 4)) are certified apart; False says nothing."""
    out = np.zeros(config.shape[0], np.bool_)
    for p in range(config.shape[0]):
        la, lb = first[p], second[p]
        lo_a, hi_a, lo_b, hi_b = offsets[la], offsets[la + 1], offsets[lb], offsets[lb + 1]
        if hi_a <= lo_a or hi_b <= lo_b:
            continue
        Ta, Tb = transforms[config[p], la], transforms[config[p], lb]
        # x starts as the difference of the two hulls' first vertices, a point of D.
        a0, a1, a2 = _to_world(Ta, vertices[lo_a, 0], vertices[lo_a, 1], vertices[lo_a, 2])
        b0, b1, b2 = _to_world(Tb, vertices[lo_b, 0], vertices[lo_b, 1], vertices[lo_b, 2])
        x0, x1, x2 = a0 - b0, a1 - b1, a2 - b2
        start_a, start_b = lo_a, lo_b
        for _ in range(ITERATIONS):
            xx = x0 * x0 + x1 * x1 + x2 * x2
            if xx < 1e-24:
                break
            u0, u1, u2 = _to_local(Ta, -x0, -x1, -x2)
            start_a = _climb(vertices, adj_offsets, adj, start_a, u0, u1, u2)
            w0, w1, w2 = _to_local(Tb, x0, x1, x2)
            start_b = _climb(vertices, adj_offsets, adj, start_b, w0, w1, w2)
            a0, a1, a2 = _to_world(Ta, vertices[start_a, 0], vertices[start_a, 1], vertices[start_a, 2])
            b0, b1, b2 = _to_world(Tb, vertices[start_b, 0], vertices[start_b, 1], vertices[start_b, 2])
            s0, s1, s2 = a0 - b0, a1 - b1, a2 - b2
            if x0 * s0 + x1 * s1 + x2 * s2 > 0:
                va0, va1, va2 = _to_local(Ta, x0, x1, x2)
                a_min = _hull_extent(vertices, lo_a, hi_a, va0, va1, va2, False) + \
                    x0 * Ta[0, 3] + x1 * Ta[1, 3] + x2 * Ta[2, 3]
                vb0, vb1, vb2 = _to_local(Tb, x0, x1, x2)
                b_max = _hull_extent(vertices, lo_b, hi_b, vb0, vb1, vb2, True) + \
                    x0 * Tb[0, 3] + x1 * Tb[1, 3] + x2 * Tb[2, 3]
                out[p] = a_min > b_max + _MARGIN * np.sqrt(xx)
                break
            d0, d1, d2 = s0 - x0, s1 - x1, s2 - x2
            dd = d0 * d0 + d1 * d1 + d2 * d2
            if dd < 1e-30:
                break
            t = min(max(-(x0 * d0 + x1 * d1 + x2 * d2) / dd, 0.0), 1.0)
            x0, x1, x2 = x0 + t * d0, x1 + t * d1, x2 + t * d2
    return out
