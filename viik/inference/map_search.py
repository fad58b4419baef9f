"""Map mode: ``collision_free_only`` with ``refine``, ``verify``, a scene and a closed form
(docs/map-mode.md). Its tuning constants are the engine's :class:`MapModePolicy`.

Two pools of candidates per target: the flow's samples (best predicted first) and the
closed form's draws over the target's feasible (q7, branch) set (the robot's
``uniform_solutions``), at about 1.5 us each to draw against about 45 us for a flow candidate
(sampling, refinement, scores). Closed-form candidates are drawn, checked and, the free ones,
scored in the check workers, a chunk at a time as the checks ask for them.

A probe (:func:`viik.inference.map_probe.probe_targets`) looks first: at
``policy.probe_all_free`` or more free, the closed-form pool stays uniform and the flow is not
run (a prior has nothing to save). Otherwise the closed-form pool is guided
(:meth:`Engine._guided_cells`) and its cells re-weighted by what their checks find
(:class:`CellPosterior`). The flow is tried only where that pool proves poor (under
``policy.flow_try_rate`` free), and then gets ``policy.flow_share`` of a round's need while its
checked candidates are the more often free per cost (Laplace-smoothed ``(free + 1) / (checked
+ 2)``, a flow candidate costing ``policy.flow_cost_ratio`` closed-form ones), a tenth when they
are not. Each chunk of exact checks is taken from the pool more often free so far (each pool
once first).
A kept closed-form candidate has no raw flow sample: its flow-flag fields hold -1, its exact
label, and ``proposal`` says which pool it came from. A target none of whose draws was ever
free stops (``partial``) once its whole solution set has been drawn
``policy.blocked_draws_per_rad`` densely.
"""

from __future__ import annotations

import time

import numpy as np

from viik.ik.analytic_ik import Q7_SWEEP_STEP
from viik.inference.closed_form_pool import Picked
from viik.inference.image_only_search import FlowRounds
from viik.inference.map_probe import probe_targets
from viik.inference.search_run import SearchRun
from viik.inference.solutions import _concat, _select
from viik.inference.target_state import CLOSED_FORM, FLOW, TargetState
from viik.inference.uniform_draws import UniformBatch
from viik.vision.env_score import FieldScorer

__all__ = ["MapModeSearch"]


class MapModeSearch(FlowRounds):
    """Map mode's rounds: the probe, the guided closed-form pool and the flow, side by side."""

    def __init__(self, run: SearchRun, direct: bool, many: bool) -> None:
        super().__init__(run)
        #: Small needs draw q7 directly (no sweep first); several such targets probe together.
        self.direct, self.many = direct, many
        P = self.policy
        #: A flow candidate costs policy.flow_cost_ratio closed-form ones: the flow is the better
        #: pool only when its candidates are that many times as often free.
        self.cost = np.array([P.flow_cost_ratio, 1.0])
        #: The closed-form candidates' scorer (None: the caller returns no scores, so none are computed).
        self.scorer: FieldScorer | None = self.engine.scorer(run.code) if run.options.scores else None
        self._uniform_sizes: dict[int, int] = {}
        self._started: dict = {}

    def uniform(self, s: TargetState, m: int, cells: tuple | None, want: int | None = None):
        """Start one closed-form pool task of ``m`` draws for ``s`` (:meth:`Engine._uniform`)."""
        run = self.run
        return self.engine._uniform(run.code, s.T, m, run.scene, run.rng, run.margin, run.timings, cells,
                                    want=want, scored=run.options.scores, deadline=run.options.deadline)

    # -- the round's start: probes, blocked targets, guidance ------------------------------
    def start_round(self, todo: list[int]) -> list[int]:
        run, engine, P, states = self.run, self.engine, self.policy, self.run.states
        for i in probe_targets(self, [i for i in todo if not states[i].checked.any()]):
            states[i].stop = True   # no solution inside the joint-limit margin
            if self.direct:
                states[i].reach = False   # drawn directly: not even the sweep behind the draws found one
        for i in todo:
            s = states[i]
            if self.round_index and s.accepted == 0 and s.posterior is not None and (s.posterior.checked >= (
                    P.blocked_draws_per_rad * Q7_SWEEP_STEP * s.posterior.width)).all():
                # The whole solution set drawn this densely and not one draw free (flow or
                # closed form): it is blocked, and more rounds would only repeat it (a box
                # around the robot, 1000 goals asked: 110 344 draws and 2.0 s before).
                s.stop = True
        todo = [i for i in todo if states[i].have < run.options.n and not states[i].stop]
        to_guide = []
        for i in todo:
            s = states[i]
            if s.guided is not None and s.checked[CLOSED_FORM] >= P.flow_try_after:
                free_u, checked_u = s.probe
                if (s.free[CLOSED_FORM] + 1) / (s.checked[CLOSED_FORM] + 2) < \
                        P.guide_mislead_ratio * (free_u + 1) / (checked_u + 2):
                    s.guided = None   # the predictions mislead here: back to uniform draws
                    if s.posterior is not None:
                        s.posterior.set_prior((free_u + 1) / (checked_u + 2))
            if s.guide_decided or s.probe is None:
                continue     # guided already, or its probe stopped by the deadline
            if run.expired():
                break
            if s.probe_rate() < P.probe_all_free and self.many:
                to_guide.append(i)    # below, all of them at once
            elif s.probe_rate() < P.probe_all_free:
                # Not all free: the closed-form pool is guided from now on, measured afresh.
                s.guide(engine._guided_cells(run.code, s.T, run.timings, margin=run.margin))
            else:
                s.guide_decided, s.guided = True, None
        if to_guide:
            guided = engine._guided_cells_many(run.code, [states[i].T for i in to_guide], run.timings, run.margin)
            for i, cells in zip(to_guide, guided):
                states[i].guide(cells)
        return todo

    # -- the round's sizes ------------------------------------------------------------------
    def flow_size(self, s: TargetState) -> int:
        """The flow's share of the round: none until the closed-form pool proves poor, most of
        the need while the flow is the better pool per cost, a tenth to explore once not."""
        P, shortfall = self.policy, self.run.options.n - s.have
        rates = (s.free + 1) / (s.checked + 2)
        seen = self._seen(s)
        if s.checked[FLOW] == 0:
            # Tried only once the closed-form pool (guided where the probe found collisions)
            # has shown itself poor: below policy.flow_try_rate free.
            poor = s.checked[CLOSED_FORM] > 0 and seen[CLOSED_FORM] < P.flow_try_rate
            return int(P.flow_first_share * P.round_slack * shortfall) if poor and \
                s.probe_rate() < P.probe_all_free else 0
        if rates[FLOW] >= self.cost[FLOW] * rates[CLOSED_FORM]:
            return int(min(P.round_max, P.round_slack * shortfall * P.flow_share / max(seen[FLOW], P.chunk_rate_floor)))
        return max(P.flow_explore_min, int(P.flow_explore_share * shortfall))

    def _seen(self, s: TargetState) -> np.ndarray:
        # Each pool's free share so far; before any check, 1 for the flow and the probe's for the closed form.
        return np.where(s.checked > 0, s.free / np.maximum(s.checked, 1), [1.0, s.probe_rate()])

    def closed_form_budget(self, s: TargetState) -> int:
        """Closed-form draws the round may take (drawn as the checks ask, so the whole need):
        twice the expected need plus ``policy.closed_form_base``, so that a small shortfall at a
        low rate is not left to the luck of one chunk per round."""
        P = self.policy
        shortfall = self.run.options.n - s.have
        return int(min(P.round_max, P.closed_form_base +
                       P.closed_form_slack * shortfall / max(self._seen(s)[CLOSED_FORM], P.round_rate_floor)))

    def round(self, todo: list[int]) -> None:
        run, states = self.run, self.run.states
        sizes = [self.flow_size(states[i]) for i in todo]
        self._uniform_sizes = {i: self.closed_form_budget(states[i]) for i in todo}
        self._started = {}
        if self.many:
            self._start_many(todo, sizes)
        part, owner, _ = run.flow_rows(todo, sizes, check=False)
        for j, i in enumerate(todo):
            self._take(states[i], i, part, owner, j)

    def _start_many(self, todo: list[int], sizes: list[int]) -> None:
        """Several targets with small needs: each one's first closed-form chunk of the round
        (sized as the chunks are), all in one task per worker, where the targets would each
        wait for their own chunk in turn."""
        run, P, engine = self.run, self.policy, self.engine
        jobs = []
        for j, i in enumerate(todo):
            if sizes[j] > 0:
                continue
            s = run.states[i]
            need = run.options.n - s.have
            m = s.uniform_draws(s.chunk_size(CLOSED_FORM, need, P), self._uniform_sizes[i], P)
            if m > 0:
                jobs.append((i, m, need))
        if len(jobs) < P.many_probes:
            return
        t0 = time.perf_counter()
        batched = engine.checks.submit_uniform_many(
            [(run.states[i].T, m, int(run.rng.integers(2**62)), run.states[i].pool_cells(), need)
             for i, m, need in jobs], run.scene, engine.robot, run.margin, self.scorer, run.options.deadline)
        run.timings["verify"] += time.perf_counter() - t0
        for index, (i, m, _) in enumerate(jobs):
            self._started[i] = Picked(batched, index)
            self._uniform_sizes[i] -= m

    # -- one target's candidates: exact checks from the better pool until the need is met ----
    def _take(self, s: TargetState, i: int, part, owner: np.ndarray, j: int) -> None:
        run, engine, P = self.run, self.engine, self.policy
        rows, sub, on_target = run.target_rows(part, owner, j)
        any_on_target = bool(on_target.any())
        order = self.candidates(s, sub, on_target)
        shortfall = run.options.n - s.have
        budget = self._uniform_sizes[i]
        flow_free: list[int] = []
        uniform_kept: list[UniformBatch] = []
        used = checked = n_uniform = uniform_drawn = 0
        batch = engine._wait(self._started.pop(i), run.timings) if i in self._started else None
        if batch is not None:    # None: a batched chunk the deadline left unstarted
            s.learn(batch)
            s.free[CLOSED_FORM] += len(batch.q)
            batch = s.distinct(batch)
            uniform_kept.append(batch)
            uniform_drawn += batch.drawn
            n_uniform += len(batch.q)
            checked += batch.checked
            s.checked[CLOSED_FORM] += batch.checked
        last_round = self.round_index >= engine.max_rounds - 1
        while len(flow_free) + n_uniform < shortfall:
            left = ([FLOW] if used < len(order) else []) + ([CLOSED_FORM] if budget > 0 else [])
            if not left:
                break
            if run.stop_if_expired():   # also before a target's first chunk: no target starts late
                break
            # The next chunk's pool: each once, then the one more often free so far (per cost).
            rates = s.rates(self.cost)
            unseen = [k for k in left if s.checked[k] == 0]
            k = unseen[0] if unseen else max(left, key=lambda a: rates[a])
            if k == CLOSED_FORM and s.checked[FLOW] == 0 and s.checked[CLOSED_FORM] >= P.flow_try_after \
                    and s.free[CLOSED_FORM] < P.flow_try_rate * s.checked[CLOSED_FORM] and not last_round:
                break   # the closed form's pool is poor here and the flow untried: the next round tries it
            # Best predicted first: most of the first chunk is free, so ask for little more
            # than the shortfall; later chunks grow with what the first ones showed.
            need = shortfall - len(flow_free) - n_uniform
            size = s.chunk_size(k, need, P)
            if k == FLOW:
                used, n_checked = self.check_flow_chunk(s, sub, order, used, size, flow_free)
                checked += n_checked
                continue
            # Closed-form draws: bounded by policy.uniform_chunk, not the row chunk (no flow rows),
            # drawn generously (policy.chunk_draw_slack) and checked only until the need is met
            # (staged checks in the workers): a rate a little lower than the one measured so
            # far costs no further round trip.
            m = s.uniform_draws(size, budget, P)
            batch = engine._wait(self.uniform(s, m, s.pool_cells(), want=need), run.timings)
            budget -= max(batch.drawn, 1)
            s.learn(batch)
            checked += batch.checked
            s.checked[CLOSED_FORM] += batch.checked
            s.free[CLOSED_FORM] += len(batch.q)
            batch = s.distinct(batch)
            uniform_kept.append(batch)
            uniform_drawn += batch.drawn      # what the need took of the m asked for
            n_uniform += len(batch.q)
        # The round's keepable count, estimated from the share of the checked that were free.
        found_now = len(flow_free) + n_uniform
        s.accepted += int(round((len(order) + uniform_drawn) * found_now / checked)) if checked else 0
        sub, on_target = self.flow_kept(sub, on_target, flow_free[:shortfall])
        sub.proposal = np.zeros(len(sub.configurations), np.int8)
        extra = min(n_uniform, shortfall - len(sub.configurations))
        if extra > 0:
            kind = 2 if s.guided is not None else 1
            kept_uniform = _select(engine._uniform_part(UniformBatch.concat(uniform_kept), kind), np.arange(extra))
            sub = _concat([sub, kept_uniform])
            on_target = np.concatenate([on_target, kept_uniform.valid])
        s.drawn += uniform_drawn
        if len(rows) and not any_on_target:
            s.stop = True   # refinement reached the target nowhere: more rounds cannot help
        run.keep(s, sub, on_target, len(rows), len(sub.configurations))
