"""Exact separation of convex hulls from one another and from primitive obstacles, compiled.

The exact checks' narrow phase tests a link's convex hull before its mesh (a hull apart
proves the mesh apart). FCL's hull test costs about 5 us a pair, plus about 2.5 us to place
the two objects from Python; most of the pairs that reach it are apart (env-1's hard
targets: 89 % of link-obstacle pairs, most of the obstacles cylinders and capsules; env-5:
87 % of the self pairs). This module decides those pairs in one compiled loop.

Two convex sets A and B are disjoint exactly when the origin lies outside their Minkowski
difference D = A - B. GJK (Gilbert, Johnson and Keerthi 1988) walks a simplex of points of
D towards the origin,

    s = argmin_{y in D} x . y = a*(-x) - b*(x),      x <- the point of conv(simplex + s) nearest the origin,

keeping only the face of the simplex that holds x (the closest-point regions of a segment,
triangle and tetrahedron: Ericson, Real-Time Collision Detection, 5.1.5-5.1.6), with
a*(u) = argmax_{a in A} u . a (a hull's vertex, found by hill climbing on its vertex graph;
a primitive's support point in closed form). Once ``x . s > 0`` the plane normal to x
separates: every point of D has x . y >= x . s > 0. That verdict is then *certified*: every
vertex of each hull is projected on x, and the pair is declared apart only if

    min_{a in A} x . a  >  max_{b in B} x . b  (+ a margin of 1e-9 |x|),

which holds for the sets whatever the hill climb or the simplex found. A pair that is not
certified within ITERATIONS steps (touching, overlapping, or apart by less than the walk
resolves) says nothing: FCL decides it as before. So the test can only ever clear pairs
that are apart. Measured against FCL's hull test on the pairs that reach it (uniform
configurations, env-1, env-5 and rotated primitives of every kind): no pair it calls apart
touches, and it calls apart every pair FCL finds apart, at 1.0-1.8 us a pair against
4.7-7.5 us for FCL with the objects placed.

Primitives (:class:`viik.collision.sdf.PrimitiveTable`'s kinds): box (half extents), sphere (radius),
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

__all__ = ["hull_graph", "hulls_apart", "hull_primitive_apart", "warm_up", "ITERATIONS"]

#: GJK steps before a pair is left to FCL.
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
def _keep(W, i, j, k, n):
    """Rewrite W[:n] as rows i, j, k (the first n of them)."""
    rows = (i, j, k)
    tmp = np.empty((3, 3))
    for r in range(n):
        tmp[r] = W[rows[r]]
    for r in range(n):
        W[r] = tmp[r]


@njit(cache=True, nogil=True)
def _edge_dots(ab0, ab1, ab2, ac0, ac1, ac2, p):
    """(-ab . p, -ac . p): where the origin lies along the two edges from a, seen from vertex p."""
    return -(ab0 * p[0] + ab1 * p[1] + ab2 * p[2]), -(ac0 * p[0] + ac1 * p[1] + ac2 * p[2])


@njit(cache=True, nogil=True)
def _triangle(W, ia, ib, ic):
    """The point of triangle W[ia] W[ib] W[ic] nearest the origin (Ericson, Real-Time Collision
    Detection, 5.1.5): (x0, x1, x2, the rows kept, how many)."""
    a, b, c = W[ia], W[ib], W[ic]
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    ac0, ac1, ac2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    d1, d2 = _edge_dots(ab0, ab1, ab2, ac0, ac1, ac2, a)
    if d1 <= 0 and d2 <= 0:
        return a[0], a[1], a[2], ia, ia, ia, 1
    d3, d4 = _edge_dots(ab0, ab1, ab2, ac0, ac1, ac2, b)
    if d3 >= 0 and d4 <= d3:
        return b[0], b[1], b[2], ib, ib, ib, 1
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        v = d1 / (d1 - d3)
        return a[0] + v * ab0, a[1] + v * ab1, a[2] + v * ab2, ia, ib, ib, 2
    d5, d6 = _edge_dots(ab0, ab1, ab2, ac0, ac1, ac2, c)
    if d6 >= 0 and d5 <= d6:
        return c[0], c[1], c[2], ic, ic, ic, 1
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        w = d2 / (d2 - d6)
        return a[0] + w * ac0, a[1] + w * ac1, a[2] + w * ac2, ia, ic, ic, 2
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return b[0] + w * (c[0] - b[0]), b[1] + w * (c[1] - b[1]), b[2] + w * (c[2] - b[2]), ib, ic, ic, 2
    denom = va + vb + vc
    if denom == 0:
        return a[0], a[1], a[2], ia, ia, ia, 1
    v, w = vb / denom, vc / denom
    return (a[0] + ab0 * v + ac0 * w, a[1] + ab1 * v + ac1 * w, a[2] + ab2 * v + ac2 * w, ia, ib, ic, 3)


@njit(cache=True, nogil=True)
def _outside(W, ia, ib, ic, id_):
    """Whether the origin and W[id_] lie on opposite sides of the plane of W[ia] W[ib] W[ic]."""
    a = W[ia]
    ab0, ab1, ab2 = W[ib, 0] - a[0], W[ib, 1] - a[1], W[ib, 2] - a[2]
    ac0, ac1, ac2 = W[ic, 0] - a[0], W[ic, 1] - a[1], W[ic, 2] - a[2]
    n0, n1, n2 = ab1 * ac2 - ab2 * ac1, ab2 * ac0 - ab0 * ac2, ab0 * ac1 - ab1 * ac0
    sp = -(a[0] * n0 + a[1] * n1 + a[2] * n2)
    sd = (W[id_, 0] - a[0]) * n0 + (W[id_, 1] - a[1]) * n1 + (W[id_, 2] - a[2]) * n2
    return sp * sd < 0


@njit(cache=True, nogil=True)
def _reduce(W, n):
    """The point of the simplex W[:n] (1-4 points) nearest the origin, W cut to the smallest
    face holding it: (x0, x1, x2, n); n = 4 means the origin is inside the tetrahedron."""
    if n == 1:
        return W[0, 0], W[0, 1], W[0, 2], 1
    if n == 2:
        ab0, ab1, ab2 = W[1, 0] - W[0, 0], W[1, 1] - W[0, 1], W[1, 2] - W[0, 2]
        ll = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
        t = -(W[0, 0] * ab0 + W[0, 1] * ab1 + W[0, 2] * ab2) / ll if ll > 0 else 0.0
        if t <= 0:
            return W[0, 0], W[0, 1], W[0, 2], 1
        if t >= 1:
            W[0] = W[1]
            return W[0, 0], W[0, 1], W[0, 2], 1
        return W[0, 0] + t * ab0, W[0, 1] + t * ab1, W[0, 2] + t * ab2, 2
    if n == 3:
        x0, x1, x2, i, j, k, m = _triangle(W, 0, 1, 2)
        _keep(W, i, j, k, m)
        return x0, x1, x2, m
    # n == 4: the faces the origin lies outside of; none: it is inside.
    best = np.inf
    b0 = b1 = b2 = 0.0
    bi = bj = bk = bm = 0
    faces = ((0, 1, 2, 3), (0, 2, 3, 1), (0, 3, 1, 2), (1, 3, 2, 0))
    for f in faces:
        if _outside(W, f[0], f[1], f[2], f[3]):
            x0, x1, x2, i, j, k, m = _triangle(W, f[0], f[1], f[2])
            dd = x0 * x0 + x1 * x1 + x2 * x2
            if dd < best:
                best, b0, b1, b2, bi, bj, bk, bm = dd, x0, x1, x2, i, j, k, m
    if best == np.inf:
        return 0.0, 0.0, 0.0, 4
    _keep(W, bi, bj, bk, bm)
    return b0, b1, b2, bm


@njit(cache=True, nogil=True)
def _advance(W, n, x0, x1, x2, xx, s0, s1, s2):
    """GJK's step: s joins the simplex W[:n] and x becomes the simplex's point nearest the
    origin, (x0, x1, x2, n); n = 0 ends the walk: no progress (touching, or apart by less than
    the walk resolves) or the origin inside (the sets overlap)."""
    if xx - (x0 * s0 + x1 * s1 + x2 * s2) <= 1e-12 * xx:
        return x0, x1, x2, 0
    W[n, 0], W[n, 1], W[n, 2] = s0, s1, s2
    x0, x1, x2, n = _reduce(W, n + 1)
    return x0, x1, x2, 0 if n == 4 else n


@njit(cache=True, nogil=True)
def hull_primitive_apart(vertices, offsets, adj_offsets, adj, centroids, transforms, config, link,
                         obstacle, kind, rotation, position, size):
    """(P,) True where the convex hull of link[p] (vertices[offsets[l]:offsets[l + 1]], its
    frame) placed by transforms[config[p], link[p]] is certified apart from primitive obstacle
    obstacle[p] (kind, rotation, position, size: :class:`viik.collision.sdf.PrimitiveTable`); False says
    nothing (a mesh obstacle, kind -1, is always False)."""
    out = np.zeros(config.shape[0], np.bool_)
    W = np.empty((4, 3))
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
        W[0, 0], W[0, 1], W[0, 2] = x0, x1, x2
        n = 1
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
            x0, x1, x2, n = _advance(W, n, x0, x1, x2, xx, s0, s1, s2)
            if n == 0:
                break
    return out


@njit(cache=True, nogil=True)
def hulls_apart(vertices, offsets, adj_offsets, adj, transforms, config, first, second):
    """(P,) True where the convex hulls of links first[p] and second[p] of configuration
    config[p] (transforms (N, L, 4, 4)) are certified apart; False says nothing."""
    out = np.zeros(config.shape[0], np.bool_)
    W = np.empty((4, 3))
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
        W[0, 0], W[0, 1], W[0, 2] = x0, x1, x2
        n = 1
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
            x0, x1, x2, n = _advance(W, n, x0, x1, x2, xx, s0, s1, s2)
            if n == 0:
                break
    return out


def warm_up() -> None:
    """Compile both loops (or load them from numba's cache) for the argument types the checks
    pass, link frames contiguous and sliced from a larger array, so that no request pays."""
    cube = np.array([[x, y, z] for x in (0.0, 1) for y in (0.0, 1) for z in (0.0, 1)])
    offsets, adj_offsets, adj = hull_graph([cube, cube])
    vertices, centroids = np.concatenate([cube, cube]), np.full((2, 3), 0.5)
    z = np.zeros(1, np.int64)
    kind, rotation, position, size = np.zeros(1, np.int64), np.eye(3)[None], np.ones((1, 3)) * 3, np.ones((1, 3))
    frames = np.tile(np.eye(4), (2, 3, 1, 1))     # two configurations: frames[:, :2] is then not contiguous
    for transforms in (frames, frames[:, :2]):
        hulls_apart(vertices, offsets, adj_offsets, adj, transforms, z, z, z + 1)
        hull_primitive_apart(vertices, offsets, adj_offsets, adj, centroids, transforms, z, z, z, kind, rotation,
                             position, size)
