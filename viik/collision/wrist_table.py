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
configurations in the other cells. Built by ``python -m viik.collision.wrist_table_build`` (about
two minutes) into ``viik/assets/wrist_clearance.npz``; a test re-checks cells against FCL.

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

__all__ = ["WRIST_PAIRS", "WristTable", "load_wrist_table", "WRIST_TABLE_PATH"]

#: (link5, hand), (link5, left finger), (link5, right finger) as LINK_NAMES indices.
WRIST_PAIRS = ((5, 8), (5, 9), (5, 10))
WRIST_TABLE_PATH = Path(__file__).parents[1] / "assets" / "wrist_clearance.npz"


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


@functools.cache
def load_wrist_table(path: Path = WRIST_TABLE_PATH) -> WristTable | None:
    """The shipped table, or None where it has not been built (checks then run FCL throughout)."""
    if not Path(path).exists():
        return None
    with np.load(path) as z:
        return WristTable(np.unpackbits(z["clear"])[: int(np.prod(z["shape"]))].reshape(z["shape"]).astype(bool),
                          tuple(z["lo"]), tuple(z["hi"]))
