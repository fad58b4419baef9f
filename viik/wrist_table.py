"""A precomputed clearance table for the wrist's self-collision pairs, exact by a bound.

Link 5 against the hand and fingers is the pair the sphere broad phase cannot prune: the
two are always close, so it would send more than half of all configurations to FCL's
narrow phase. Their relative pose depends on q6 and q7 only,

    T_5_hand(q6, q7) = T_5_6(q6) T_6_7(q7) T_7_hand,

so the clearance can be tabulated once over a (q6, q7) grid. A cell is marked *clear* when
the FCL distance at its centre exceeds the largest displacement any hand point can make
relative to link 5 within the cell: with half-widths h6, h7 and r_i the largest distance of
a hand or finger point from joint i's axis,

    |dp| <= h6 r6 + h7 r7                       (rotation by a <= h about an axis moves a
                                                  point at radius r by at most a r)

so no configuration in a clear cell can bring the pair into contact, and FCL runs only for
configurations in the other cells. Built by ``python -m viik.wrist_table`` (about two
minutes) into ``viik/assets/wrist_clearance.npz``; a test re-checks cells against FCL.

Example:
    >>> table = load_wrist_table()
    >>> bool(table.clear(np.array([[0.0, 0.0, 0.0, -1.5, 0.0, 1.8, 0.8]]))[0])
    True
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viik.robot import JOINT_LOWER, JOINT_UPPER

__all__ = ["WRIST_PAIRS", "WristTable", "build_wrist_table", "load_wrist_table", "WRIST_TABLE_PATH"]

#: (link5, hand), (link5, left finger), (link5, right finger) as LINK_NAMES indices.
WRIST_PAIRS = ((5, 8), (5, 9), (5, 10))
WRIST_TABLE_PATH = Path(__file__).parent / "assets" / "wrist_clearance.npz"


@dataclass(frozen=True)
class WristTable:
    """``clear_cells`` (n6, n7) bool over q6 in [lo6, hi6], q7 in [lo7, hi7], equal cells."""

    clear_cells: np.ndarray
    lo: tuple[float, float]
    hi: tuple[float, float]

    def clear(self, q: np.ndarray) -> np.ndarray:
        """(N,) True where the wrist pairs certainly do not collide, for (N, 7) configurations."""
        n6, n7 = self.clear_cells.shape
        i = np.floor((q[:, 5] - self.lo[0]) / (self.hi[0] - self.lo[0]) * n6).astype(np.int64)
        j = np.floor((q[:, 6] - self.lo[1]) / (self.hi[1] - self.lo[1]) * n7).astype(np.int64)
        inside = (i >= 0) & (i < n6) & (j >= 0) & (j < n7)
        out = np.zeros(len(q), bool)
        out[inside] = self.clear_cells[i[inside], j[inside]]
        return out


def _axis_radius(points: np.ndarray, transform: np.ndarray) -> float:
    """Largest distance of points (base frame) from the z axis of ``transform``."""
    local = (points - transform[:3, 3]) @ transform[:3, :3]
    return float(np.linalg.norm(local[:, :2], axis=1).max())


def build_wrist_table(cells: tuple[int, int] = (151, 232), log=print) -> WristTable:
    """Tabulate the clearance of :data:`WRIST_PAIRS` (see the module docstring)."""
    import fcl

    from viik.collision import CollisionChecker, link_mesh
    from viik.robot import LINK_NAMES

    checker = CollisionChecker(None)
    lo, hi = (JOINT_LOWER[5], JOINT_LOWER[6]), (JOINT_UPPER[5], JOINT_UPPER[6])
    n6, n7 = cells
    h6, h7 = (hi[0] - lo[0]) / n6 / 2, (hi[1] - lo[1]) / n7 / 2
    q6 = lo[0] + (2 * np.arange(n6) + 1) * h6
    q7 = lo[1] + (2 * np.arange(n7) + 1) * h7
    grid = np.zeros((n6 * n7, 7))
    grid[:, 3] = -1.5      # any q1..q5: the pair's relative pose does not depend on them
    grid[:, 5] = np.repeat(q6, n7)
    grid[:, 6] = np.tile(q7, n6)
    T = checker.link_transforms(grid)
    # Radii about the joint axes (frames of link 6 and link 7), over every hand and finger vertex,
    # at the configuration where they are largest (they do not depend on q6, q7 for r7; r6 does
    # through q7, so take the maximum over the grid's q7 values at q6's first row).
    r6 = r7 = 0.0
    for k in range(0, n7):
        for link in (8, 9, 10):
            mesh = link_mesh(LINK_NAMES[link])
            points = mesh.vertices @ T[k, link, :3, :3].T + T[k, link, :3, 3]
            r6 = max(r6, _axis_radius(points, T[k, 6]))
            r7 = max(r7, _axis_radius(points, T[k, 7]))
    bound = h6 * r6 + h7 * r7 + 1e-4
    request = fcl.DistanceRequest()
    clearance = np.full(len(grid), np.inf)
    for k in range(len(grid)):
        base = checker._place(5, T[k, 5])
        for _, link in WRIST_PAIRS:
            d = fcl.distance(base, checker._place(link, T[k, link]), request, fcl.DistanceResult())
            clearance[k] = min(clearance[k], d)
        if k % 5000 == 4999:
            log(f"{k + 1}/{len(grid)} cells")
    clear = (clearance > bound).reshape(n6, n7)
    log(f"bound {1000 * bound:.2f} mm (r6 {r6:.3f} m, r7 {r7:.3f} m); {100 * clear.mean():.1f} % of cells clear")
    return WristTable(clear, (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))


@functools.cache
def load_wrist_table(path: Path = WRIST_TABLE_PATH) -> WristTable | None:
    """The shipped table, or None where it has not been built (checks then run FCL throughout)."""
    if not Path(path).exists():
        return None
    with np.load(path) as z:
        return WristTable(np.unpackbits(z["clear"])[: int(np.prod(z["shape"]))].reshape(z["shape"]).astype(bool),
                          tuple(z["lo"]), tuple(z["hi"]))


if __name__ == "__main__":
    table = build_wrist_table()
    np.savez_compressed(WRIST_TABLE_PATH, clear=np.packbits(table.clear_cells.ravel()),
                        shape=np.array(table.clear_cells.shape), lo=np.array(table.lo), hi=np.array(table.hi))
    print(f"wrote {WRIST_TABLE_PATH}")
