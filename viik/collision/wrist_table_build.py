"""Building the wrist clearance table (:mod:`viik.collision.wrist_table`) with FCL: a tool, run once.

``python -m viik.collision.wrist_table_build`` (about two minutes) writes
``viik/assets/wrist_clearance.npz``. Apart from :mod:`viik.collision.wrist_table` because it needs the
collision checker, which itself reads the table.
"""

from __future__ import annotations

import numpy as np

from viik.collision.checker import CollisionChecker
from viik.collision.wrist_table import WRIST_PAIRS, WRIST_TABLE_PATH, WristTable
from viik.robot import JOINT_LOWER, JOINT_UPPER, LINK_NAMES, PANDA

__all__ = ["build_wrist_table"]


def _axis_radius(points: np.ndarray, transform: np.ndarray) -> float:
    """Largest distance of points (base frame) from the z axis of ``transform``."""
    local = (points - transform[:3, 3]) @ transform[:3, :3]
    return float(np.linalg.norm(local[:, :2], axis=1).max())


def build_wrist_table(cells: tuple[int, int] = (151, 232), log=print) -> WristTable:
    """Tabulate the clearance of :data:`WRIST_PAIRS` (see the module docstring)."""
    import fcl

    checker = CollisionChecker(None, robot=PANDA)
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
            mesh = PANDA.link_mesh(LINK_NAMES[link])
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


if __name__ == "__main__":
    table = build_wrist_table()
    np.savez_compressed(WRIST_TABLE_PATH, clear=np.packbits(table.clear_cells.ravel()),
                        shape=np.array(table.clear_cells.shape), lo=np.array(table.lo), hi=np.array(table.hi))
    print(f"wrote {WRIST_TABLE_PATH}")
