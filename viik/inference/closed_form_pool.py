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

__all__ = ["ClosedFormPool", "Picked", "cell_centres"]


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


    def _guided_cells(self, code: ImageCode, T: np.ndarray, timings: dict, margin: float = 0.0) -> tuple | None:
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
        :mod:`viik.inference.cell_posterior`, a misleading prior is mostly corrected before that). None
        for a robot without the Panda's closed-form sweep or an unreachable target. The policy's
        ``guide_field`` and ``guide_self_screen`` leave either factor out (``bench.heuristics``)."""
        return self._guided_cells_many(code, [T], timings, margin)[0]


    def _guided_cells_many(self, code: ImageCode, targets: list[np.ndarray], timings: dict,
                           margin: float) -> list[tuple | None]:
        """:meth:`_guided_cells` of several targets, with the field evaluated and the self screen
        checked once for the cell centres of all of them (each on its own: about 4 ms a target,
        mostly fixed costs)."""
        t0 = time.perf_counter()
        cells = [self._uniform_cells(T, margin) for T in targets]
        live = [j for j, c in enumerate(cells) if c is not None]
        out: list[tuple | None] = [None] * len(targets)
        if not live:
            return out
        centres = [cell_centres(targets[j], cells[j]) for j in live]
        everything = np.concatenate(centres)
        splits = np.cumsum([len(c) for c in centres])[:-1]
        fields: list = [None] * len(live)
        if self.policy.guide_field and self.scorer(code) is not None:
            fields = np.split(self._field_free_at(code, everything), splits)
        frees: list = [None] * len(live)
        if self.policy.guide_self_screen:
            self_free = self._self_free_proven(everything)
            doubt = np.flatnonzero(~self_free)
            if len(doubt):
                # Centres near self-contact (one exact check 50-100 us): over the workers however few.
                self_free[doubt] = self.checks.submit_free(everything[doubt], None, env=False, robot=self.robot,
                                                           min_batch=2).result()
            frees = np.split(self_free, splits)
        for j, predicted_free, free in zip(live, fields, frees):
            first, last, branch, weight = cells[j]
            out[j] = (first, last, branch, _guide_weight(weight, predicted_free, free, self.policy))
        timings["score"] += time.perf_counter() - t0
        return out


    def _field_free_at(self, code: ImageCode, q: np.ndarray) -> np.ndarray:
        # sigmoid(-arm_score / policy.guide_temperature_m) of configurations q (links 1-6), a scorer given.
        arm = self.scorer(code).arm_scores(self.link_frames(q)[:, :self._n_links])
        return 1 / (1 + np.exp(np.clip(arm / self.policy.guide_temperature_m, -50, 50)))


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
