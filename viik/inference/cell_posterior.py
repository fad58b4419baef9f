"""What the exact checks have shown about each cell of a target's solution set, and the draw
weights that follow from it.

A target's solution set is a union of 1-D self-motion curves, cut into cells of at most
0.05 rad of q7 on one branch (:func:`viik.ik.analytic_ik.sweep_cells`). Collisions are coherent
along a curve: a cell in which one draw was free is nearly always free at its other q7
values, and so, less surely, are its neighbours on the same branch. So map mode's closed-form
pool does not draw i.i.d. from a fixed prior: after each chunk of exact checks it re-weights
the cells by their posterior free rate

    r_c = (a p_c + sum_d k_d F_(c+d)) / (a + sum_d k_d N_(c+d)),   d in {-1, 0, +1},

with ``p_c`` the prior free probability of cell c (the image field and the self screen, or a
constant), ``N`` and ``F`` the draws checked and found free in each cell, ``a`` the prior's
weight in draws, and ``k_0 = 1``, ``k_(+-1) = 1/2`` for the adjacent cells of the same branch
(contiguous in q7). The next draws take cell c with probability proportional to
``width_c * r_c ** beta`` (beta: the policy's ``posterior_sharpness``). Every ``r_c`` stays above zero (``p_c`` is
floored), so a cell that a wrong prediction or an unlucky draw marks down costs checks,
never solutions.

Measured on bench.map_mode's 15 hard targets (2026-12-14, ``python -m bench.adaptive_cells``:
``Engine.solve`` in-process, 1000 verified-free goals, 4 repeats of each setting alternated in
one process): candidates checked, summed over the targets, 41 314 -> 18 942, time 794 -> 484
ms, coverage of the free (q7, branch) cells unchanged (worst target 92 -> 94 %). Without the
image field in the prior (the self screen alone) the re-weighted pool checked 24 465 in 538
ms: the learned prior still saves a fifth of the checks. With beta = 2 (``--sharpness 2``, 2
repeats) the checks were fewer still (17 235, 394 ms), but the cells the image field marks
down (0.02 after clipping) went unexplored: the worst target's coverage fell to 70 %.

Example:
    >>> first, last, branch = np.array([0, 13, 0]), np.array([12, 25, 12]), np.array([0, 0, 1])
    >>> post = CellPosterior(first, last, branch, prior=np.full(3, 0.5))
    >>> post.update(np.array([4, 4, 0]), np.array([4, 0, 0]))   # cell 0 all free, cell 1 none
    >>> r = post.rates()
    >>> bool(r[0] > r[2] == 0.5 > r[1] > 0)   # cell 2: another branch, no draws: its prior
    True
"""

from __future__ import annotations

import numpy as np

from viik.inference.map_policy import MapModePolicy

__all__ = ["CellPosterior"]

#: The weights (a, k, beta), the prior's floor and the first-chunk cap are map mode's policy
#: (:class:`viik.inference.map_policy.MapModePolicy`, ``posterior_*``), each with its reason.


class CellPosterior:
    """The posterior free rate of each cell (first, last, branch: :func:`viik.ik.analytic_ik.sweep_cells`)
    of one target, from a prior and the exact checks of earlier draws (module docstring)."""

    def __init__(self, first: np.ndarray, last: np.ndarray, branch: np.ndarray, prior: np.ndarray | float,
                 policy: MapModePolicy | None = None) -> None:
        self.policy = policy or MapModePolicy()
        self.first, self.last, self.branch = (np.asarray(a, int) for a in (first, last, branch))
        self.width = (self.last - self.first + 1).astype(float)
        n = len(self.first)
        self.checked, self.free = np.zeros(n), np.zeros(n)
        self.set_prior(prior)
        # Each cell's neighbours: the cell of the same branch that starts where it ends (+1).
        order = np.lexsort((self.first, self.branch))
        a, b = order[:-1], order[1:]
        adjacent = (self.branch[a] == self.branch[b]) & (self.first[b] == self.last[a] + 1)
        self._left, self._right = a[adjacent], b[adjacent]   # pairs (c, its next on the branch)

    def set_prior(self, prior: np.ndarray | float) -> None:
        """Replace the prior free probabilities (per cell, or one for all); the counts stay."""
        p = np.broadcast_to(np.asarray(prior, float), self.width.shape)
        floor = self.policy.posterior_prior_floor
        self.prior = np.clip(p, floor, 1 - floor)

    def update(self, checked: np.ndarray, free: np.ndarray) -> None:
        """Add per-cell counts of draws checked and found free."""
        self.checked += checked
        self.free += free

    def _smoothed(self, counts: np.ndarray) -> np.ndarray:
        out = counts.copy()
        k = self.policy.posterior_neighbour_weight
        out[self._left] += k * counts[self._right]
        out[self._right] += k * counts[self._left]
        return out

    def rates(self) -> np.ndarray:
        """``r_c`` (module docstring): each cell's posterior free rate."""
        a = self.policy.posterior_prior_weight
        return (a * self.prior + self._smoothed(self.free)) / (a + self._smoothed(self.checked))

    def weights(self) -> np.ndarray:
        """The next draws' cell weights: ``width_c * r_c ** beta``."""
        return self.width * self.rates() ** self.policy.posterior_sharpness

    def expected_rate(self) -> float:
        """The free rate the next draws should have: ``sum w r / sum w``."""
        r = self.rates()
        w = self.width * r ** self.policy.posterior_sharpness
        return float((w * r).sum() / w.sum()) if w.sum() > 0 else 0.0

    def cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(first, last, branch, weight): what :func:`viik.ik.analytic_ik.cell_solutions` draws from."""
        return self.first, self.last, self.branch, self.weights()

