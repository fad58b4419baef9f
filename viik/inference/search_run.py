"""One solve call's shared state and stages: its options, random stream, timings, targets'
states, the flow's rows in bounded chunks, and the results the searches hand back.

The searches (:mod:`viik.inference.raw_search`, :mod:`viik.inference.image_only_search`,
:mod:`viik.inference.map_search`) each take a :class:`SearchRun` and fill its targets'
:class:`viik.inference.target_state.TargetState`; :meth:`SearchRun.results` turns those into
what the caller receives.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from viik.inference.image_code import ImageCode
from viik.inference.prepared_scene import PreparedScene
from viik.inference.solutions import (
    SOLUTION_ANGULAR_TOLERANCE_RAD,
    SOLUTION_POSITION_TOLERANCE_M,
    PoseSolution,
    _concat,
    _empty,
    _order_by_seed,
    _select,
)
from viik.inference.solve_options import SolveOptions
from viik.inference.target_state import TargetState

if TYPE_CHECKING:
    from viik.inference.engine import Engine

__all__ = ["SearchRun"]


class SearchRun:
    """The state one :meth:`Engine.solve` call shares between its stages."""

    def __init__(self, engine: Engine, code: ImageCode, targets: list[np.ndarray], options: SolveOptions,
                 scene: PreparedScene | None, reach: list[bool | None]) -> None:
        self.engine, self.code, self.options = engine, code, options
        self.policy = engine.policy
        self.rng = np.random.default_rng(options.seed)
        self.timings = {"sample": 0.0, "refine": 0.0, "score": 0.0, "verify": 0.0}
        #: Hashed and dumped once for every check task of the call.
        self.scene = scene
        self.exact_env = options.exact_env
        self.margin = float(options.joint_limit_margin)
        self.states = [TargetState(T, reach=r) for T, r in zip(targets, reach)]
        #: Set when the deadline or a cancel stopped the search at a batch boundary.
        self.stopped_early = False
        robot = engine.robot
        self._inner = (robot.lower + self.margin, robot.upper - self.margin)

    def expired(self) -> bool:
        """Whether the deadline has passed or the client has gone."""
        o = self.options
        return (o.deadline is not None and time.monotonic() >= o.deadline) or \
            (o.cancel is not None and o.cancel.is_set())

    def stop_if_expired(self) -> bool:
        """At a batch boundary: whether the search stops here for the deadline or a cancel
        (then marked ``stopped_early``: the targets left short get ``status = "deadline"``)."""
        if not self.expired():
            return False
        self.stopped_early = True
        return True

    def inside_margin(self, q: np.ndarray) -> np.ndarray:
        """Per configuration, whether every joint is ``joint_limit_margin`` inside its limits."""
        if self.margin <= 0:
            return np.ones(len(q), bool)
        lower, upper = self._inner
        return ((q >= lower) & (q <= upper)).all(axis=1)

    def todo(self) -> list[int]:
        """The targets still short of their need and not stopped."""
        n = self.options.n
        return [i for i, s in enumerate(self.states) if not s.stop and s.have < n]

    def flow_rows(self, todo: list[int], sizes: list[int], check: bool) -> tuple[PoseSolution, np.ndarray, list]:
        """``sizes[j]`` flow samples of target ``todo[j]``, refined where asked and reachable,
        and scored: (part, owner: each row's index into ``todo``, pending checks).

        In chunks of the engine's ``row_chunk`` rows, the deadline checked between them: no
        batch is larger than one chunk. With ``check`` every row is checked exactly, each
        chunk's checks started as soon as its rows are final, so that they run in the workers
        while this process scores.
        """
        engine, chunk = self.engine, self.engine.row_chunk
        owner = np.repeat(np.arange(len(todo)), sizes)
        T_rows = np.stack([self.states[i].T for i in todo])[owner]
        refine_rows = np.array([self.options.refine and self.states[i].reach is not False for i in todo])[owner]
        parts, pendings = [], []
        for c0 in range(0, len(owner), chunk):
            if c0 and self.stop_if_expired():
                break
            rows = slice(c0, c0 + chunk)
            pending: dict = {}

            def start(q, pending=pending):
                pending["checks"] = engine.checks.submit(q, self.scene, self.exact_env, engine.robot)

            parts.append(engine._cheap_stage(self.code, T_rows[rows], refine_rows[rows], self.rng,
                                             self.options.temperature, self.timings,
                                             on_final=start if check else None))
            pendings.append(pending)
        if not parts:
            part = _empty(engine.robot.dof)   # map mode, every target's flow share 0 this round
        else:
            part = parts[0] if len(parts) == 1 else _concat(parts)
        return part, owner[:len(part.configurations)], pendings

    def target_rows(self, part: PoseSolution, owner: np.ndarray, j: int) -> tuple[np.ndarray, PoseSolution,
                                                                                  np.ndarray]:
        """Target ``todo[j]``'s rows of a round's ``part``: (rows, its part, on target)."""
        rows = np.flatnonzero(owner == j)
        sub = _select(part, rows)
        on_target = (sub.position_error_m <= SOLUTION_POSITION_TOLERANCE_M) & \
            (sub.angular_error_rad <= SOLUTION_ANGULAR_TOLERANCE_RAD)
        return rows, sub, on_target

    def keep(self, state: TargetState, sub: PoseSolution, on_target: np.ndarray, rows: int, taken: int) -> None:
        """Keep ``sub`` for ``state``, its ``valid`` set: on target, exactly self-free, inside the
        joint-limit margin, and env-free where checked; ``rows`` flow rows drawn, ``taken`` kept."""
        state.drawn += rows
        sub.valid = on_target & ~sub.self_collision & self.inside_margin(sub.configurations)
        if sub.env_collision is not None:
            sub.valid &= ~sub.env_collision
        state.kept.append(sub)
        state.have += taken

    def results(self, direct_reach: bool) -> list[PoseSolution]:
        """Each target's result: its kept parts, ``found``, ``status`` and the per-target scores.

        ``direct_reach``: map mode drew its small needs directly (no sweep first), so a target's
        reachability is what its probe found, never inferred from an empty result.
        """
        engine, code, o = self.engine, self.code, self.options
        out = []
        for s in self.states:
            result = _concat(s.kept) if s.kept else _empty(engine.robot.dof)
            result.requested, result.drawn = o.n, s.drawn
            result.found = int(result.valid.sum())
            # A deadline that stopped a direct probe does not make its target unreachable.
            if s.reach is False or (s.reach is None and not direct_reach and o.refine and result.found == 0 and
                                    not (result.position_error_m <= SOLUTION_POSITION_TOLERANCE_M).any()):
                result.status = "unreachable"
            elif result.found >= o.n:
                result.status = "ok"
            else:
                result.status = "deadline" if self.stopped_early and not s.stop else "partial"
            if code.grid is not None and o.target_scores:
                result.target_env_score = engine.target_score(code, s.T)
            if np.isfinite(s.best_score):     # set only where collision_free_only judged by the predictions
                result.best_env_score = s.best_score
            if not (o.refine or o.verify):
                result.position_error_m = result.angular_error_rad = None   # raw mode reports no errors
            if o.seed_configuration is not None:
                result = _order_by_seed(result, np.asarray(o.seed_configuration, float))
            out.append(result)
        return out
