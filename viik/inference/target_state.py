"""One target pose's state during a solve: what was kept, drawn and checked, per pool.

Every search (:mod:`viik.inference.raw_search`, :mod:`viik.inference.image_only_search`,
:mod:`viik.inference.map_search`) keeps one :class:`TargetState` per target pose of a call.
Map mode has two pools of candidates, indexed 0 (the flow's samples) and 1 (the closed
form's draws); the other searches use pool 0 only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from viik.inference.cell_posterior import CellPosterior
from viik.inference.map_policy import MapModePolicy
from viik.inference.solutions import PoseSolution
from viik.inference.uniform_draws import UniformBatch

__all__ = ["TargetState", "FLOW", "CLOSED_FORM"]

#: The pools' indices into :attr:`TargetState.checked` and :attr:`TargetState.free`.
FLOW, CLOSED_FORM = 0, 1


@dataclass(eq=False)
class TargetState:
    """The search state of one target pose ``T`` (4, 4).

    >>> s = TargetState(np.eye(4))
    >>> s.fresh_rows(np.zeros((2, 7))).tolist()    # the second row repeats the first
    [0]
    >>> s.fresh_rows(np.ones((1, 7))) is None       # all new
    True
    """

    T: np.ndarray
    #: The closed form's reachability verdict; None where not tested (or no test).
    reach: bool | None = None
    #: The result parts kept so far, in order.
    kept: list[PoseSolution] = field(default_factory=list)
    #: Configurations kept so far (the returned count).
    have: int = 0
    #: Candidates drawn so far (flow samples and closed-form draws).
    drawn: int = 0
    #: Candidates estimated keepable so far (the acceptance rate's numerator).
    accepted: int = 0
    #: ``collision_free_only`` by prediction: the lowest predicted score of an eligible candidate.
    best_score: float = np.inf
    #: No further round can help this target.
    stop: bool = False
    #: Per pool (0 flow, 1 closed form): candidates checked exactly and found free.
    checked: np.ndarray = field(default_factory=lambda: np.zeros(2))
    free: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: Map mode: the probe's (free, checked), None before it.
    probe: tuple[int, int] | None = None
    #: Map mode: whether the closed-form pool's guidance was decided, and its cells (None: uniform).
    guide_decided: bool = False
    guided: tuple | None = None
    #: Map mode: the sweep's cells weighted by width (the uniform pool), where drawn from cells.
    plain: tuple | None = None
    #: Map mode: the cells re-weighted by their exact checks (:class:`CellPosterior`).
    posterior: CellPosterior | None = None
    #: The bytes of every configuration found free so far (no goal is returned twice).
    found: set[bytes] = field(default_factory=set)

    def probe_rate(self) -> float:
        """The probe's free share; 1 before any probe (as if all free)."""
        free, checked = self.probe or (1, 1)
        return free / max(checked, 1)

    def pool_cells(self) -> tuple | None:
        """The cells the closed-form pool's next draws come from (None: uniform, no cells)."""
        return self.posterior.cells() if self.posterior is not None else (self.guided or self.plain)

    def rates(self, cost: np.ndarray) -> np.ndarray:
        """Each pool's Laplace-smoothed free rate per cost, ``(free + 1) / (checked + 2) / cost``."""
        return (self.free + 1) / (self.checked + 2) / cost

    def learn(self, batch: UniformBatch) -> None:
        """Re-weight the cells by what a closed-form batch's exact checks found."""
        if self.posterior is not None and batch.cell_checked is not None:
            self.posterior.update(batch.cell_checked, batch.cell_free)

    def fresh_rows(self, q: np.ndarray) -> np.ndarray | None:
        """Rows of q (k, dof) not found before (now marked found); None: all of them.

        Two draws, or two flow samples projected onto a narrow band, can give the same
        configuration (the band's grid point, where every jitter leaves the band): the
        second is dropped, so that no goal is returned twice.
        """
        q = np.ascontiguousarray(q)
        # Each row's bytes as one bytes object (a void view's tolist), the common case (no
        # repeat at all) decided by set operations.
        keys = q.view(np.dtype((np.void, q.dtype.itemsize * q.shape[1]))).ravel().tolist() if q.size else []
        fresh = set(keys)
        if len(fresh) == len(keys) and self.found.isdisjoint(fresh):
            self.found |= fresh
            return None
        rows = []
        for r, key in enumerate(keys):
            if key not in self.found:
                self.found.add(key)
                rows.append(r)
        return np.array(rows, int)

    def distinct(self, batch: UniformBatch) -> UniformBatch:
        """``batch`` without the configurations found before."""
        rows = self.fresh_rows(batch.q)
        return batch if rows is None else batch.select(rows)

    def chunk_size(self, pool: int, need: int, policy: MapModePolicy) -> int:
        """Candidates of ``pool`` the next chunk of exact checks takes for ``need`` more free ones:
        the need over the pool's free rate so far (the posterior's expected rate for
        re-weighted closed-form draws), times ``policy.need_slack``."""
        rate = self.free[pool] / self.checked[pool] if self.checked[pool] else policy.unseen_rate
        if pool == CLOSED_FORM and self.posterior is not None:
            rate = self.posterior.expected_rate()   # what the re-weighted draws should give
        return max(policy.min_chunk, int(policy.need_slack * need / max(rate, policy.chunk_rate_floor)))

    def uniform_draws(self, size: int, budget: int, policy: MapModePolicy) -> int:
        """Closed-form draws of the next chunk of ``size`` checks, within ``budget``."""
        return min(budget, policy.uniform_chunk, int(policy.chunk_draw_slack * size))

    def guide(self, cells: tuple | None) -> None:
        """Guide the closed-form pool by ``cells`` from now on (None: uniform), measured afresh."""
        self.guide_decided, self.guided = True, cells
        if cells is not None:
            self.checked[CLOSED_FORM] = self.free[CLOSED_FORM] = 0
            if self.posterior is not None:
                self.posterior.set_prior(cells[3] / self.posterior.width)
