"""``collision_free_only`` by rounds of flow samples: the image-only search (no map), and the
exact one for a robot without a closed form.

Each round draws ``policy.round_slack`` times the shortfall over the acceptance rate seen so
far (at most ``policy.round_max``) per target; its candidates are taken in the order of their
predicted score and, where a scene is checked, checked exactly in chunks only until the
shortfall is met: the learned prior decides what is checked first, the checks what is kept.
Without exact checks a candidate is kept when predicted env-free (the arm's score where
refined: the hand is the target's in every solution) and exactly self-free.

:class:`FlowRounds` is also the frame of map mode (:class:`viik.inference.map_search.MapModeSearch`),
which adds a second pool of candidates per round.
"""

from __future__ import annotations

import numpy as np

from viik.inference.search_run import SearchRun
from viik.inference.solutions import PoseSolution, _select
from viik.inference.target_state import FLOW, TargetState

__all__ = ["FlowRounds"]


class FlowRounds:
    """``collision_free_only`` in at most ``engine.max_rounds`` rounds of flow samples."""

    def __init__(self, run: SearchRun) -> None:
        self.run, self.engine, self.policy = run, run.engine, run.policy
        self.round_index = 0

    def search(self) -> None:
        """Rounds until every target has its n, is stopped, or the deadline came."""
        run, P = self.run, self.policy
        for round_index in range(self.engine.max_rounds):
            self.round_index = round_index
            if not run.exact_env:
                for s in run.states:
                    if s.accepted == 0 and s.drawn >= P.predicted_give_up_draws:
                        # Judged by the predictions: after this many samples none of them was
                        # predicted free (and self-free), so the flow's further rounds, drawn from
                        # the same distribution, would only repeat it (1000 goals inside a shelf:
                        # 71 250 draws and 1.5 s before, 21 250 and about 0.45 s now).
                        s.stop = True
            todo = run.todo()
            if not todo:
                break
            if run.stop_if_expired():
                break
            todo = self.start_round(todo)
            if not todo:
                break
            self.round(todo)

    def start_round(self, todo: list[int]) -> list[int]:
        """The targets this round draws for (map mode probes and guides here)."""
        return todo

    def flow_size(self, state: TargetState) -> int:
        """The round's flow samples for ``state``: a quarter more than the expected need (exact
        checks are lazy, so a surplus costs only the cheap stages)."""
        P = self.policy
        shortfall = self.run.options.n - state.have
        rate = state.accepted / state.drawn if state.drawn else 1.0
        return int(min(P.round_max, max(shortfall + P.round_extra,
                                        P.round_slack * shortfall / max(rate, P.round_rate_floor))))

    def round(self, todo: list[int]) -> None:
        """One round of flow samples for ``todo``, each target's taken best predicted first."""
        run = self.run
        sizes = [self.flow_size(run.states[i]) for i in todo]
        part, owner, _ = run.flow_rows(todo, sizes, check=False)
        for j, i in enumerate(todo):
            s = run.states[i]
            rows, sub, on_target = run.target_rows(part, owner, j)
            any_on_target = bool(on_target.any())
            order = self.candidates(s, sub, on_target)
            shortfall = run.options.n - s.have
            flow_free: list[int] = []
            used = checked = 0
            while len(flow_free) < shortfall and used < len(order):
                if run.stop_if_expired():   # also before a target's first chunk: no target starts late
                    break
                size = s.chunk_size(FLOW, shortfall - len(flow_free), self.policy)
                used, n_checked = self.check_flow_chunk(s, sub, order, used, size, flow_free)
                checked += n_checked
            # The round's keepable count, estimated from the share of the checked that were free.
            s.accepted += int(round(len(order) * len(flow_free) / checked)) if checked else 0
            sub, on_target = self.flow_kept(sub, on_target, flow_free[:shortfall])
            if run.options.on_target_needed and len(rows) and not any_on_target:
                s.stop = True   # refinement reached the target nowhere: more rounds cannot help
            run.keep(s, sub, on_target, len(rows), len(sub.configurations))

    def candidates(self, state: TargetState, sub: PoseSolution, on_target: np.ndarray) -> np.ndarray:
        """Indices into ``sub`` of the candidates that can be kept, best predicted first."""
        run, o = self.run, self.run.options
        if run.exact_env:
            possible, score = np.ones(len(sub.configurations), bool), sub.env_score
        elif o.refine and sub.arm_env_score is not None and run.code.grid is not None:
            # Refined solutions share the hand's pose (the target's): the hand is judged
            # once per target (target_env_score), the arm per solution.
            possible, score = sub.arm_env_score < 0, sub.arm_env_score
        else:
            possible, score = sub.env_score < 0, sub.env_score
        eligible = run.inside_margin(sub.configurations)
        if o.on_target_needed:
            eligible &= on_target
        possible &= eligible
        if not run.exact_env and eligible.any():
            state.best_score = min(state.best_score, float(score[eligible].min()))
        return np.flatnonzero(possible)[np.argsort(score[possible], kind="stable")]

    def check_flow_chunk(self, state: TargetState, sub: PoseSolution, order: np.ndarray, used: int, size: int,
                         flow_free: list[int]) -> tuple[int, int]:
        """Check the next ``size`` candidates of ``order`` (from ``used``, at most one row chunk)
        exactly; the free, new ones join ``flow_free``. Returns (used, checked)."""
        run, engine = self.run, self.engine
        chunk = order[used:used + min(engine.row_chunk, size)]   # a bounded batch
        pending = engine.checks.submit_free(sub.configurations[chunk], run.scene, run.exact_env, engine.robot)
        free = engine._wait(pending, run.timings)
        kept_free = chunk[free]
        new = state.fresh_rows(sub.configurations[kept_free])
        flow_free += list(kept_free if new is None else kept_free[new])
        state.checked[FLOW] += len(chunk)
        state.free[FLOW] += int(free.sum())
        return used + len(chunk), len(chunk)

    def flow_kept(self, sub: PoseSolution, on_target: np.ndarray, rows: list[int]) -> tuple[PoseSolution,
                                                                                          np.ndarray]:
        """The kept flow rows of ``sub``, free by their checks (or predictions): (part, on target)."""
        take = np.array(rows, int)
        sub = _select(sub, take)
        sub.self_collision = np.zeros(len(take), bool)
        sub.env_collision = np.zeros(len(take), bool) if self.run.exact_env else None
        return sub, on_target[take]
