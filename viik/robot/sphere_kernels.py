"""Compiled loops over sphere models: placing spheres, testing them against each other and
against grids, and reading grids at points.

Every exact check and every predicted score starts from the same few steps per
configuration: place each link's spheres in the world (c = R_l c_local + t_l), then test
them against each other, against a distance bound grid, or read a distance field at them.
Written as numpy expressions these steps allocate (N, S, 3) temporaries several times and
cost about 9 us per configuration on this project's 2-core machine; as one numba loop
each, they touch every number once. The numbers are the numpy ones: the same formulas in
the same precision (tested against the numpy expressions, and the verdicts against
all-pairs FCL, in tests/test_collision.py).

Example:
    >>> import numpy as np
    >>> T = np.tile(np.eye(4), (1, 2, 1, 1)); T[0, 1, :3, 3] = [0.0, 0.0, 1.0]
    >>> place_spheres(T, np.array([0, 1]), np.zeros((2, 3)))[0].tolist()
    [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["place_spheres", "bound_clear", "pairs_near", "box_touches", "trilinear", "max_penetrations",
           "warm_up"]


@njit(cache=True, nogil=True)
def place_spheres(transforms: np.ndarray, link: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(N, S, 3) world centres c = R_l c_local + t_l of spheres on links ``link`` (S,) with
    link-frame centres ``local`` (S, 3), from (N, L, 4, 4) link transforms."""
    n, s = transforms.shape[0], link.shape[0]
    out = np.empty((n, s, 3))
    for k in range(n):
        for j in range(s):
            T = transforms[k, link[j]]
            x, y, z = local[j, 0], local[j, 1], local[j, 2]
            for r in range(3):
                out[k, j, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]
    return out


@njit(cache=True, nogil=True)
def bound_clear(centres: np.ndarray, grid: np.ndarray, lo: np.ndarray, step: float, slack: float,
                radii: np.ndarray) -> np.ndarray:
    """(N, S) True where sphere j's centre lies in a cell of the distance bound ``grid`` whose
    value, less ``slack``, exceeds radii[j]: by the 1-Lipschitz bound the sphere then touches
    nothing. False outside the grid."""
    n, s = centres.shape[0], centres.shape[1]
    nx, ny, nz = grid.shape
    out = np.zeros((n, s), np.bool_)
    for k in range(n):
        for j in range(s):
            i = int(np.floor((centres[k, j, 0] - lo[0]) / step))
            m = int(np.floor((centres[k, j, 1] - lo[1]) / step))
            o = int(np.floor((centres[k, j, 2] - lo[2]) / step))
            if 0 <= i < nx and 0 <= m < ny and 0 <= o < nz:
                out[k, j] = grid[i, m, o] - slack > radii[j]
    return out


@njit(cache=True, nogil=True)
def pairs_near(centres: np.ndarray, bound: np.ndarray, pair_links: np.ndarray, bound_reach: np.ndarray,
               offsets: np.ndarray, first: np.ndarray, second: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(N, P) True where some sphere of pair p's first link overlaps one of its second's.

    Pair p = (a, b) = pair_links[p] first compares the links' enclosing spheres (world
    centres ``bound`` (N, L, 3), squared reach bound_reach[p]); only where those overlap are
    its sphere pairs offsets[p]:offsets[p + 1] tested: spheres first[q] and second[q] of
    ``centres`` (N, S, 3) overlap when their squared distance is below reach[q]."""
    n, p_count = centres.shape[0], pair_links.shape[0]
    out = np.zeros((n, p_count), np.bool_)
    for k in range(n):
        for p in range(p_count):
            a, b = pair_links[p, 0], pair_links[p, 1]
            dx = bound[k, a, 0] - bound[k, b, 0]
            dy = bound[k, a, 1] - bound[k, b, 1]
            dz = bound[k, a, 2] - bound[k, b, 2]
            if dx * dx + dy * dy + dz * dz >= bound_reach[p]:
                continue
            for q in range(offsets[p], offsets[p + 1]):
                i, j = first[q], second[q]
                dx = centres[k, i, 0] - centres[k, j, 0]
                dy = centres[k, i, 1] - centres[k, j, 1]
                dz = centres[k, i, 2] - centres[k, j, 2]
                if dx * dx + dy * dy + dz * dz < reach[q]:
                    out[k, p] = True
                    break
    return out


@njit(cache=True, nogil=True)
def _box_d2(x: float, y: float, z: float, lo: np.ndarray, hi: np.ndarray) -> float:
    dx = max(lo[0] - x, 0.0, x - hi[0])
    dy = max(lo[1] - y, 0.0, y - hi[1])
    dz = max(lo[2] - z, 0.0, z - hi[2])
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def _box_touch_pass(transforms, centres, clear, links, link_spheres, link_sphere_mask, link_centre, link_radius,
                    box_lo, box_hi, radii, out_k, out_l, out_o, out_s, fill):
    count = 0
    n, n_links, n_boxes, width = centres.shape[0], links.shape[0], box_lo.shape[0], link_spheres.shape[1]
    for k in range(n):
        for li in range(n_links):
            open_link = False
            for w in range(width):
                if link_sphere_mask[li, w] and not clear[k, link_spheres[li, w]]:
                    open_link = True
                    break
            if not open_link:
                continue
            T = transforms[k, links[li]]
            cx = T[0, 0] * link_centre[li, 0] + T[0, 1] * link_centre[li, 1] + T[0, 2] * link_centre[li, 2] + T[0, 3]
            cy = T[1, 0] * link_centre[li, 0] + T[1, 1] * link_centre[li, 1] + T[1, 2] * link_centre[li, 2] + T[1, 3]
            cz = T[2, 0] * link_centre[li, 0] + T[2, 1] * link_centre[li, 1] + T[2, 2] * link_centre[li, 2] + T[2, 3]
            for o in range(n_boxes):
                if _box_d2(cx, cy, cz, box_lo[o], box_hi[o]) >= link_radius[li] * link_radius[li]:
                    continue
                for w in range(width):
                    j = link_spheres[li, w]
                    if not link_sphere_mask[li, w] or clear[k, j]:
                        continue
                    if _box_d2(centres[k, j, 0], centres[k, j, 1], centres[k, j, 2], box_lo[o], box_hi[o]) < \
                            radii[j] * radii[j]:
                        if fill:
                            out_k[count], out_l[count], out_o[count], out_s[count] = k, li, o, j
                        count += 1
    return count


@njit(cache=True, nogil=True)
def box_touches(transforms: np.ndarray, centres: np.ndarray, clear: np.ndarray, links: np.ndarray,
                link_spheres: np.ndarray, link_sphere_mask: np.ndarray, link_centre: np.ndarray,
                link_radius: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray,
                radii: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(k, li, o, sphere) of every sphere of link links[li] that reaches obstacle o's world
    box (box_lo[o], box_hi[o]) in configuration k, found in two levels: the link's
    enclosing sphere (link-frame centre link_centre[li], radius link_radius[li]) against
    the box, then its spheres (link_spheres[li], where link_sphere_mask[li]) against it.
    Spheres proved ``clear`` (N, S) are skipped, and links whose spheres all are."""
    empty = np.zeros(0, np.int64)
    count = _box_touch_pass(transforms, centres, clear, links, link_spheres, link_sphere_mask, link_centre,
                            link_radius, box_lo, box_hi, radii, empty, empty, empty, empty, False)
    out_k, out_l = np.empty(count, np.int64), np.empty(count, np.int64)
    out_o, out_s = np.empty(count, np.int64), np.empty(count, np.int64)
    _box_touch_pass(transforms, centres, clear, links, link_spheres, link_sphere_mask, link_centre, link_radius,
                    box_lo, box_hi, radii, out_k, out_l, out_o, out_s, True)
    return out_k, out_l, out_o, out_s


@njit(cache=True, nogil=True)
def _trilinear_at(grid: np.ndarray, lo32: np.ndarray, step32, x: float, y: float, z: float, outside: float) -> float:
    # Index coordinates in float32, the weights in float64 and the result rounded to float32:
    # what interpolate_grid's map_coordinates call computes.
    nx, ny, nz = grid.shape
    u = np.float64((np.float32(x) - lo32[0]) / step32)
    v = np.float64((np.float32(y) - lo32[1]) / step32)
    w = np.float64((np.float32(z) - lo32[2]) / step32)
    if not (0 <= u <= nx - 1 and 0 <= v <= ny - 1 and 0 <= w <= nz - 1):
        return outside
    i, j, k = min(int(u), nx - 2), min(int(v), ny - 2), min(int(w), nz - 2)
    fu, fv, fw = u - i, v - j, w - k
    g = grid
    c00 = np.float64(g[i, j, k]) * (1 - fu) + np.float64(g[i + 1, j, k]) * fu
    c01 = np.float64(g[i, j, k + 1]) * (1 - fu) + np.float64(g[i + 1, j, k + 1]) * fu
    c10 = np.float64(g[i, j + 1, k]) * (1 - fu) + np.float64(g[i + 1, j + 1, k]) * fu
    c11 = np.float64(g[i, j + 1, k + 1]) * (1 - fu) + np.float64(g[i + 1, j + 1, k + 1]) * fu
    c0 = c00 * (1 - fv) + c10 * fv
    c1 = c01 * (1 - fv) + c11 * fv
    return np.float64(np.float32(c0 * (1 - fw) + c1 * fw))


@njit(cache=True, nogil=True)
def trilinear(grid: np.ndarray, lo: np.ndarray, step: float, points: np.ndarray, outside: float) -> np.ndarray:
    """(M,) trilinear interpolation of ``grid`` (X, Y, Z) (node (i, j, k) at lo + (i, j, k) step)
    at ``points`` (M, 3); ``outside`` for a point beyond the outermost nodes.

    The same numbers as scipy's ``map_coordinates(order=1, mode="constant")`` in float32
    index coordinates, without its per-call set-up."""
    m = points.shape[0]
    out = np.empty(m)
    lo32, step32 = lo.astype(np.float32), np.float32(step)
    for t in range(m):
        out[t] = _trilinear_at(grid, lo32, step32, points[t, 0], points[t, 1], points[t, 2], outside)
    return out


@njit(cache=True, nogil=True)
def max_penetrations(transforms: np.ndarray, link: np.ndarray, local: np.ndarray, radii: np.ndarray,
                     arm: np.ndarray, grid: np.ndarray, lo: np.ndarray, step: float,
                     outside: float) -> tuple[np.ndarray, np.ndarray]:
    """Per configuration, the largest predicted penetration r_j - D(c_j) over spheres j (on
    links ``link`` (S,), link-frame centres ``local`` (S, 3), radii (S,) with any margin
    added), and the largest over those with ``arm[j]`` (-inf where none): place_spheres, then
    trilinear at each centre, then the two maxima, in one pass with no (N, S, 3) temporary
    (the numbers of those three steps, exactly)."""
    n, s = transforms.shape[0], link.shape[0]
    whole, arm_max = np.full(n, -np.inf), np.full(n, -np.inf)
    lo32, step32 = lo.astype(np.float32), np.float32(step)
    for k in range(n):
        best, best_arm = -np.inf, -np.inf
        for j in range(s):
            T = transforms[k, link[j]]
            x, y, z = local[j, 0], local[j, 1], local[j, 2]
            cx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
            cy = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
            cz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
            pen = radii[j] - _trilinear_at(grid, lo32, step32, cx, cy, cz, outside)
            if pen > best:
                best = pen
            if arm[j] and pen > best_arm:
                best_arm = pen
        whole[k], arm_max[k] = best, best_arm
    return whole, arm_max


def warm_up() -> None:
    """Compile every kernel (or load it from numba's on-disk cache) for the argument types the
    checks and scores pass, link frames both contiguous and sliced from a larger array, so that
    no request pays for it (about 1 s to compile all, 0.1 s to load; the distance loops of
    :mod:`viik.collision.sdf` have a warm-up of their own)."""
    frames = np.tile(np.eye(4), (2, 3, 1, 1))
    link, local = np.zeros(2, np.int64), np.zeros((2, 3))
    grid, lo = np.zeros((2, 2, 2), np.float32), np.zeros(3)
    for transforms in (frames, frames[:, :2]):
        centres = place_spheres(transforms, link, local)
    bound_clear(centres, grid, lo, 0.05, 0.01, np.ones(2))
    pairs_near(centres, centres, np.zeros((1, 2), np.int64), np.ones(1), np.array([0, 1]), link[:1], link[:1],
               np.ones(1))
    trilinear(grid, lo, 0.05, local, 0.1)
    for transforms in (frames, frames[:, :2], frames[:1]):
        max_penetrations(transforms, link, local, np.ones(2), np.ones(2, np.bool_), grid, lo, 0.05, 0.1)
    for transforms in (frames, frames[:, :2]):
        box_touches(transforms, centres, np.zeros((2, 2), np.bool_), link, np.zeros((2, 1), np.int64),
                    np.ones((2, 1), np.bool_), local, np.ones(2), local, local, np.ones(2))
