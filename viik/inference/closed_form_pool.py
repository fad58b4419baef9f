"""Map mode's closed-form pool: the guided cells and the uniform chunks the exact checks
draw from (docs/map-mode.md); :class:`ClosedFormPool` is the part of
:class:`viik.inference.engine.Engine` that builds them, by the engine's policy
(:mod:`viik.inference.map_policy`). The search that uses them is
:mod:`viik.inference.map_search`."""

from __future__ import annotations

import time

import numpy as np

from viik.ik.analytic_ik import feasible_q7, sweep_cells
from viik.inference.image_code import ImageCode
from viik.inference.map_policy import MapModePolicy
from viik.inference.prepared_scene import PreparedScene
from viik.inference.solutions import SOLUTION_ANGULAR_TOLERANCE_RAD, SOLUTION_POSITION_TOLERANCE_M, PoseSolution
from viik.inference.uniform_draws import UniformBatch
from viik.scenes import Scene

__all__ = ["ClosedFormPool", "Picked", "collect_screen", "cell_centres"]


class ClosedFormPool:
    """Map mode's closed-form pool, for :class:`viik.inference.engine.Engine` (which provides
    ``robot``, ``checks``, ``policy``, ``has_sweep``, ``scorer`` and ``link_frames``)."""

    def _uniform_part(self, batch: UniformBatch, kind: int = 1) -> PoseSolution:
        """Kept uniform candidates (checked free and scored in the workers) as a result part.
        They have no raw flow sample: their flow-flag fields hold -1, their exact label."""
        n = len(batch.q)
        free = -np.ones(n)
        env = batch.env_score if batch.env_score is not None else free.copy()
        arm = batch.arm_env_score if batch.arm_env_score is not None else free.copy()
        part = PoseSolution(batch.q, free.copy(), env, flow_env_score=free.copy(), env_probability=self._probability(env),
                            position_error_m=batch.position_error_m, angular_error_rad=batch.angular_error_rad,
                            self_collision=np.zeros(n, bool), env_collision=np.zeros(n, bool), arm_env_score=arm)
        part.proposal = np.full(n, kind, np.int8)
        part.valid = (batch.position_error_m <= SOLUTION_POSITION_TOLERANCE_M) & \
            (batch.angular_error_rad <= SOLUTION_ANGULAR_TOLERANCE_RAD)
        return part


    def _uniform(self, code: ImageCode, T: np.ndarray, m: int, scene: Scene | PreparedScene, rng, margin: float,
                 timings: dict, cells: tuple | None = None, want: int | None = None, scored: bool = True,
                 deadline: float | None = None):
        """Start one closed-form pool task (drawn, checked and, with ``scored``, the free ones
        scored in the workers): uniform, or from :meth:`_guided_cells` when given; checked until
        ``want`` are free, no stage started after ``deadline``
        (:func:`viik.inference.uniform_draws.uniform_batch`: a task stopped before its first stage
        is empty, ``drawn`` 0)."""
        seed = int(rng.integers(2**62))
        t0 = time.perf_counter()
        pending = self.checks.submit_uniform(T, m, scene, self.robot, seed, margin,
                                             self.scorer(code) if scored else None, cells, want, deadline)
        timings["verify"] += time.perf_counter() - t0
        return pending


    def _guided_cells(self, code: ImageCode, T: np.ndarray, timings: dict, margin: float = 0.0,
                      field_free: np.ndarray | None = None, started_screen=None) -> tuple | None:
        """Map mode's guided pool for one target: the cells of its feasible (q7, branch) set
        (:func:`viik.ik.analytic_ik.sweep_cells`, at most 0.05 rad wide), each weighted by its width
        times what is known at its centre configuration before any map is used:

            w = width x (sigmoid(-arm_score / T_g) + f_g) x (1 if self-free else s_g)

        (T_g, f_g, s_g: the policy's ``guide_temperature_m``, ``guide_floor``, ``guide_self_floor``)

        where ``arm_score`` is the image field's predicted score of links 1-6 (the hand is the
        same in every solution) and self-freedom is exact (FCL; it needs no map). The floors
        keep every cell drawable, so a wrong prediction costs checks, never solutions; and
        where the guided pool proves less than half as often free as the probe's uniform
        draws, map mode goes back to uniform ones (with the cells re-weighted by the checks,
        :mod:`viik.inference.cell_posterior`, a misleading prior is mostly corrected before that). (A
        defensive mixture, 10 % of the draws uniform, was measured and not kept: 15-62 %
        slower on 7 of the 15 hard targets, in-process.) None for a robot without the Panda's
        closed-form sweep or an unreachable target. The policy's ``guide_field`` and
        ``guide_self_screen`` (ablations, :mod:`bench.prior_free_rate`) leave either factor out; ``field_free``: the field's
        factor (:meth:`_field_free`) where the probe already computed it; ``started_screen``: the
        self screen started early (:meth:`_start_self_screen`), collected here (and read even
        where the self screen is off, so that its worker is free for its next task)."""
        t0 = time.perf_counter()
        field, self_screen = self.policy.guide_field, self.policy.guide_self_screen
        cells = self._uniform_cells(T, margin)
        if cells is None:
            collect_screen(started_screen)
            return None
        first, last, branch, weight = cells
        centre = cell_centres(T, cells)
        if field and field_free is None:
            field_free = self._field_free(code, T, cells)
        self_free = None
        if self_screen:
            self_free, doubt, pending = started_screen if started_screen is not None else \
                self._start_self_screen(centre)
            if pending is not None:
                self_free[doubt] = pending.result()
        else:
            collect_screen(started_screen)
        timings["score"] += time.perf_counter() - t0
        return first, last, branch, _guide_weight(weight, field_free if field else None, self_free, self.policy)


    def _guided_cells_many(self, code: ImageCode, targets: list[np.ndarray], timings: dict, margin: float,
                           field_frees: list[np.ndarray | None]) -> list[tuple | None]:
        """:meth:`_guided_cells` (field and self screen, nothing started early) of several targets,
        the same weights, with the field evaluated and the self screen checked once for the cell
        centres of all of them (each on its own: about 4 ms a target, mostly fixed costs)."""
        t0 = time.perf_counter()
        cells = [self._uniform_cells(T, margin) for T in targets]
        live = [j for j, c in enumerate(cells) if c is not None]
        centres = [cell_centres(targets[j], cells[j]) for j in live]
        out: list[tuple | None] = [None] * len(targets)
        if not live:
            return out
        everything = np.concatenate(centres)
        splits = np.cumsum([len(c) for c in centres])[:-1]
        fields = [field_frees[j] for j in live]
        if self.scorer(code) is not None and any(f is None for f in fields):
            computed = np.split(self._field_free_at(code, everything), splits)
            fields = [f if f is not None else c for f, c in zip(fields, computed)]
        self_free, doubt, pending = self._start_self_screen(everything)
        if pending is not None:
            self_free[doubt] = pending.result()
        for j, predicted_free, free in zip(live, fields, np.split(self_free, splits)):
            first, last, branch, weight = cells[j]
            out[j] = (first, last, branch, _guide_weight(weight, predicted_free, free, self.policy))
        timings["score"] += time.perf_counter() - t0
        return out


    def _start_self_screen(self, centre: np.ndarray, one_worker: bool = False) -> tuple:
        """The guided pool's exact self screen of the cell centres, started: (proven, doubt,
        pending). The centres the checks' cheap exact stages prove self-free (about 2 us each,
        here) need no more; the rest (``doubt``) are near self-contact, where one exact check
        takes 50-100 us: over the workers however few (``pending``, None if none), or with
        ``one_worker`` to one worker off this CPU while this process goes on."""
        self_free = self._self_free_proven(centre)
        doubt = np.flatnonzero(~self_free)
        pending = self.checks.submit_free(centre[doubt], None, env=False, robot=self.robot, min_batch=2,
                                          one_worker=one_worker) if len(doubt) else None
        return self_free, doubt, pending


    def _field_free(self, code: ImageCode, T: np.ndarray, cells: tuple) -> np.ndarray | None:
        """Per cell of ``cells`` (:meth:`_uniform_cells`), the image field's predicted chance that
        its centre configuration is free of the environment, sigmoid(-arm_score /
        ``policy.guide_temperature_m``) (links 1-6: the hand is the same in every solution); None without
        a field."""
        if self.scorer(code) is None:
            return None
        return self._field_free_at(code, cell_centres(T, cells))


    def _field_free_at(self, code: ImageCode, q: np.ndarray) -> np.ndarray:
        # sigmoid(-arm_score / policy.guide_temperature_m) of configurations q (links 1-6), a scorer given.
        arm = self.scorer(code).arm_scores(self.link_frames(q)[:, :self._n_links])
        return 1 / (1 + np.exp(np.clip(arm / self.policy.guide_temperature_m, -50, 50)))


    def predicted_free_share(self, T: np.ndarray, cells: tuple, field_free: np.ndarray | None) -> float:
        """The share of a target's solution set predicted free before any map is used: the
        cells' widths w, the image field's per-cell env prediction f (:meth:`_field_free`) and
        whether the cell's centre is proven self-free by the checks' cheap exact stages s
        (the field cannot see self-collision), sum(w f s) / sum(w); 0 without a field. The
        self proof runs only where sum(w f) / sum(w) already reaches ``policy.probe_skip_predicted``."""
        if field_free is None:
            return 0.0
        width = cells[3]
        share = float((width * field_free).sum() / width.sum())
        if share < self.policy.probe_skip_predicted:
            return share
        proven = self._self_free_proven(cell_centres(T, cells))
        return float((width * field_free * proven).sum() / width.sum())


    def _self_free_proven(self, q: np.ndarray) -> np.ndarray:
        """Per configuration, whether the exact checks' cheap stages prove it free of
        self-collision (:meth:`CollisionChecker.self_free_proven`, this process; never wrong,
        False where unsure)."""
        from viik.inference.verify import checker_for, checker_lock

        checker = checker_for(None, self.robot)
        with checker_lock(checker):
            return checker.self_free_proven(q)


    def _uniform_cells(self, T: np.ndarray, margin: float = 0.0) -> tuple | None:
        """The sweep's cells weighted by width: :func:`viik.ik.analytic_ik.cell_solutions` then draws
        uniformly over the feasible (q7, branch) set (inside the joint-limit ``margin``); None
        without the Panda's sweep, or where no sweep point is feasible."""
        if not self.has_sweep:
            return None
        first, last, branch = sweep_cells(T, margin=margin)
        return (first, last, branch, (last - first + 1).astype(float)) if len(first) else None


    def _wait(self, pending, timings: dict):
        t0 = time.perf_counter()
        out = pending.result()
        timings["verify"] += time.perf_counter() - t0
        return out


class Picked:
    """One job's batch of a :meth:`CheckPool.submit_uniform_many` task, as a pending of its own."""

    def __init__(self, pending, index: int) -> None:
        self.pending, self.index = pending, index

    def result(self) -> UniformBatch:
        return self.pending.result()[self.index]


def collect_screen(screen: tuple | None) -> None:
    """Read a started self screen's result (:meth:`Engine._start_self_screen`) and drop it: a
    worker's next task is sent when its last one is read."""
    if screen is not None and screen[2] is not None:
        screen[2].result()


def _guide_weight(width: np.ndarray, field_free: np.ndarray | None, self_free: np.ndarray | None,
                  P: MapModePolicy) -> np.ndarray:
    """The guided pool's cell weights (:meth:`Engine._guided_cells`): width x (field_free +
    ``policy.guide_floor``) x (1 if self-free else ``policy.guide_self_floor``), each factor left out where None."""
    weight = width
    if field_free is not None:
        weight = weight * (field_free + P.guide_floor)
    if self_free is not None:
        weight = weight * np.where(self_free, 1.0, P.guide_self_floor)
    return weight


def cell_centres(T: np.ndarray, cells: tuple) -> np.ndarray:
    """(C, dof): each cell's centre configuration, the sweep point midway along it (cells of
    :func:`viik.ik.analytic_ik.sweep_cells`: first, last, branch, ...), from the target's cached sweep."""
    first, last, branch = cells[:3]
    _, solutions, _ = feasible_q7(T)
    return solutions[(first + last) // 2, branch]
