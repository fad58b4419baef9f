"""Map mode's closed-form pool: the probe, the guided cells and the uniform chunks the
exact checks draw from (docs/map-mode.md); :class:`MapSearch` is the part of
:class:`viik.inference.engine.Engine` that builds them, by the engine's policy
(:mod:`viik.inference.map_policy`)."""

from __future__ import annotations

import time

import numpy as np

from viik.ik.analytic_ik import feasible_q7, sweep_cells
from viik.inference.cell_posterior import CellPosterior
from viik.inference.image_code import ImageCode
from viik.inference.map_policy import MapModePolicy
from viik.inference.prepared_scene import PreparedScene
from viik.inference.solutions import SOLUTION_ANGULAR_TOLERANCE_RAD, SOLUTION_POSITION_TOLERANCE_M, PoseSolution, _select
from viik.inference.uniform_draws import UniformBatch
from viik.scenes import Scene

__all__ = ["MapSearch"]


class MapSearch:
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
            _collect(started_screen)
            return None
        first, last, branch, weight = cells
        centre = _cell_centres(T, cells)
        if field and field_free is None:
            field_free = self._field_free(code, T, cells)
        self_free = None
        if self_screen:
            self_free, doubt, pending = started_screen if started_screen is not None else \
                self._start_self_screen(centre)
            if pending is not None:
                self_free[doubt] = pending.result()
        else:
            _collect(started_screen)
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
        centres = [_cell_centres(targets[j], cells[j]) for j in live]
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
        return self._field_free_at(code, _cell_centres(T, cells))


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
        proven = self._self_free_proven(_cell_centres(T, cells))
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


    def _probe(self, code: ImageCode, targets: list[np.ndarray], probe: list[int], n: int,
               scene: Scene | PreparedScene, rng, timings: dict, margin: float, arm_checked: np.ndarray,
               arm_free: np.ndarray, kept: list, have: list, drawn: list, accepted: list, probe_counts: dict,
               plain: dict, posterior: dict, predicted: dict, distinct, expired=None,
               screens: dict | None = None, scored: bool = True, small_direct: bool = False,
               many: bool = False, deadline: float | None = None) -> list[int]:
        """Map mode's first look at each new target: ``policy.probe_size`` uniform candidates, checked
        exactly and the free ones scored (fewer where a small need is met first); their free rate
        says whether the flow is worth running, and the free ones are kept; its per-cell results
        start the target's :class:`CellPosterior` (``posterior``). Where more than ``policy.probe_size``
        goals are needed and the image field predicts the target's solution set all but free
        (at least ``policy.probe_skip_predicted`` of it, width-weighted over its cells, the cell centres
        proven self-free; ``predicted`` keeps the per-cell predictions for the guided pool),
        the probe is the whole need instead, drawn generously over the workers and checked only
        until the need is met: one round trip where the probe and the first chunk would take
        two, its rate serving as the probe's. Where the field predicts less than
        ``policy.early_screen_below`` of the set free (a guided pool is then all but sure to follow), the
        guided pool's self screen starts in one worker before the probe runs here (``screens``:
        target -> the started screen, for :meth:`_guided_cells`). Returns the targets whose
        sweep has no feasible point inside the joint-limit margin: nothing can be found for
        them. ``expired()`` true stops before the next target's probe. With ``small_direct`` a
        target whose need is at most ``policy.probe_size`` (and no joint-limit margin) draws its probe's q7
        directly (``robot.uniform_solutions``, no cells, no sweep unless the draws find too
        little): K = 10 in-process, 6 targets a scene, alternated, summed: random 21 -> 14,
        29 -> 19, 23 -> 15 ms; hard 54 -> 50, 50 -> 33, 43 -> 34 ms; K = 64 random 38 -> 28,
        57 -> 48, 29 -> 22 ms. Nothing found at all means unreachable: it ends there. With
        ``many`` (several targets needing at most ``policy.many_probes_need`` goals each) every target is
        probed for its whole need, drawn directly, all in one task per worker (no sweep, field
        prediction or early screen here)."""
        P = self.policy
        direct = set()
        for i in probe:
            if small_direct and n - have[i] <= (P.many_probes_need if many else P.probe_size) and margin <= 0:
                direct.add(i)        # drawn directly: no cells (a later round sweeps if it needs them)
                continue
            # Drawn from the sweep's cells (the reachability test's sweep, already made here), so
            # that no worker repeats the sweep.
            plain[i] = self._uniform_cells(targets[i], margin)
        empty = [i for i in probe if self.has_sweep and i not in direct and plain[i] is None]
        probe = [i for i in probe if i not in empty]
        # Several targets with a small need each: every probe is sized first, then all go to the
        # workers in one task each (:meth:`CheckPool.submit_uniform_many`): one round trip, both
        # cores checking, where each probe would run here in turn (see policy.many_probes).
        jobs: list[tuple] = []
        for i in probe:
            if expired is not None and expired():
                break
            # policy.probe_size draws run in this process (measured: on hard targets those 64 checks here
            # cost less than a round trip to the workers), ending early where a small need is met.
            need, size = n - have[i], P.probe_size
            if many:
                # With many probes in the workers' tasks, a probe of the whole need costs no round
                # trip of its own, and a set all but free is then done in one: no field needed to
                # decide that (0.5 ms a target: the field at ~80 cell centres each). Checked only
                # until the need is met, so the slack costs nothing where the set is free.
                size = max(P.probe_size, int(min(P.round_max, P.chunk_draw_slack * P.probe_skip_slack * need +
                                                 P.round_extra)))
            elif plain.get(i) is not None and need > P.probe_size:
                t0 = time.perf_counter()
                predicted[i] = self._field_free(code, targets[i], plain[i])
                timings["score"] += time.perf_counter() - t0
                share = self.predicted_free_share(targets[i], plain[i], predicted[i])
                if share >= P.probe_skip_predicted:
                    size = int(min(P.round_max, P.chunk_draw_slack * P.probe_skip_slack * need + P.round_extra))
                elif share < P.early_screen_below and screens is not None:
                    t0 = time.perf_counter()
                    screens[i] = self._start_self_screen(_cell_centres(targets[i], plain[i]), one_worker=True)
                    timings["score"] += time.perf_counter() - t0
            if many:
                jobs.append((i, (targets[i], size, int(rng.integers(2**62)), plain.get(i), need)))
                continue
            batch = self._wait(self._uniform(code, targets[i], size, scene, rng, margin, timings, plain.get(i),
                                             want=need, scored=scored, deadline=deadline), timings)
            if batch.drawn == 0:
                continue    # the deadline came before its probe started: not probed (nor unreachable)
            self._probed(i, batch, n, direct, empty, arm_checked, arm_free, kept, have, drawn, accepted,
                         probe_counts, plain, posterior, distinct)
        if jobs:
            t0 = time.perf_counter()
            pending = self.checks.submit_uniform_many([job for _, job in jobs], scene, self.robot, margin,
                                                      self.scorer(code) if scored else None, deadline)
            timings["verify"] += time.perf_counter() - t0
            for (i, _), batch in zip(jobs, self._wait(pending, timings)):
                if batch is not None:       # None: the deadline came before its probe (not probed)
                    self._probed(i, batch, n, direct, empty, arm_checked, arm_free, kept, have, drawn, accepted,
                                 probe_counts, plain, posterior, distinct)
        return empty


    def _probed(self, i: int, batch: UniformBatch, n: int, direct: set, empty: list, arm_checked: np.ndarray,
                arm_free: np.ndarray, kept: list, have: list, drawn: list, accepted: list, probe_counts: dict,
                plain: dict, posterior: dict, distinct) -> None:
        """What target ``i``'s probe (``batch``) found, taken into the solve's state (:meth:`_probe`)."""
        if i in direct:
            plain.pop(i, None)   # later rounds take the sweep's cells
            if batch.checked == 0:
                empty.append(i)  # not even the sweep behind the direct draws found a solution
                return
        arm_checked[i][1] += batch.checked
        arm_free[i][1] += len(batch.q)
        probe_counts[i] = (len(batch.q), batch.checked)
        P = self.policy
        if P.adaptive_cells and batch.cell_checked is not None and len(batch.q) < P.probe_all_free * batch.checked:
            # Not where the set is (nearly) all free: nothing to learn, and small chunks would cost round trips.
            posterior[i] = CellPosterior(*plain[i][:3], prior=(len(batch.q) + 1) / (batch.checked + 2), policy=P)
            posterior[i].update(batch.cell_checked, batch.cell_free)
        drawn[i] += batch.checked
        accepted[i] += len(batch.q)
        batch = distinct(i, batch)
        keep = min(len(batch.q), n - have[i])
        if keep:
            kept[i].append(_select(self._uniform_part(batch), np.arange(keep)))
            have[i] += keep


class _Picked:
    """One job's batch of a :meth:`CheckPool.submit_uniform_many` task, as a pending of its own."""

    def __init__(self, pending, index: int) -> None:
        self.pending, self.index = pending, index

    def result(self) -> UniformBatch:
        return self.pending.result()[self.index]


def _collect(screen: tuple | None) -> None:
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


def _cell_centres(T: np.ndarray, cells: tuple) -> np.ndarray:
    """(C, dof): each cell's centre configuration, the sweep point midway along it (cells of
    :func:`viik.ik.analytic_ik.sweep_cells`: first, last, branch, ...), from the target's cached sweep."""
    first, last, branch = cells[:3]
    _, solutions, _ = feasible_q7(T)
    return solutions[(first + last) // 2, branch]
