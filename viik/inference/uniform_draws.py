"""Map mode's closed-form candidates drawn, checked in stages and scored where they are
drawn (a check worker, or this process): :func:`uniform_batch`, :func:`uniform_batches`."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from viik.collision import CollisionChecker
from viik.robot import Robot
from viik.robot.geometry import pose_errors
from viik.vision.env_score import FieldScorer

__all__ = ["UniformBatch", "uniform_batch", "uniform_batches", "STAGE_ROWS"]


#: :func:`uniform_batches` checks about this many candidates of several jobs in one call, and
#: no job's stage is larger: the deadline is looked at between calls (near contact a candidate
#: costs 35-40 us: about 40 ms).
STAGE_ROWS = 1024


#: With a deadline, a call is cut to what fits before it at this many seconds a candidate (a
#: hard target's near-contact checks, the slow end), and to no fewer than STAGE_MIN_ROWS.
STAGE_ROW_S = 50e-6


STAGE_MIN_ROWS = 32


@dataclass
class UniformBatch:
    """Map mode's no-learning candidates for one target, after the exact checks: the free ones
    (``q`` (k, dof)), their predicted scores (whole robot, arm; None without a field), pose
    errors, and how many were checked and drawn (drawn >= checked: draws outside a joint-limit
    margin are not checked)."""

    q: np.ndarray
    env_score: np.ndarray | None
    arm_env_score: np.ndarray | None
    position_error_m: np.ndarray
    angular_error_rad: np.ndarray
    checked: int
    #: Drawn from cells: per cell, how many were checked and how many of them were free.
    cell_checked: np.ndarray | None = None
    cell_free: np.ndarray | None = None
    drawn: int = 0

    def select(self, rows: np.ndarray) -> UniformBatch:
        """The batch with only the free solutions ``rows``; what was checked is unchanged."""
        def pick(values):
            return None if values is None else values[rows]
        return UniformBatch(self.q[rows], pick(self.env_score), pick(self.arm_env_score), self.position_error_m[rows],
                            self.angular_error_rad[rows], self.checked, self.cell_checked, self.cell_free, self.drawn)

    @staticmethod
    def concat(parts: list[UniformBatch]) -> UniformBatch:
        def cat(name):
            values = [getattr(p, name) for p in parts]
            return None if values[0] is None else np.concatenate(values)

        def total(name):
            values = [getattr(p, name) for p in parts]
            return None if any(v is None for v in values) else np.sum(values, axis=0)
        return UniformBatch(cat("q"), cat("env_score"), cat("arm_env_score"), cat("position_error_m"),
                            cat("angular_error_rad"), sum(p.checked for p in parts), total("cell_checked"),
                            total("cell_free"), sum(p.drawn for p in parts))


def uniform_batch(checker: CollisionChecker, robot: Robot, T: np.ndarray, m: int, seed: int, margin: float,
                  scorer: FieldScorer | None, cells: tuple | None = None, want: int | None = None,
                  deadline: float | None = None) -> UniformBatch:
    """m exact solutions of T drawn uniformly over its solution set (the robot's
    ``uniform_solutions``, else uniform seeds projected by its closed form) or, with
    ``cells`` (first, last, branch, weight; :func:`viik.ik.analytic_ik.sweep_cells`), from those
    cells by weight; those inside the joint-limit ``margin`` checked by
    :meth:`CollisionChecker.free`, and the free ones FK-checked and scored: one task of map
    mode's closed-form pool. Drawn from cells, the batch also counts per cell the draws
    checked and found free (what :class:`viik.inference.cell_posterior.CellPosterior` learns from).

    ``want``: the draws and checks stop once that many are free (a caller asks for up to m
    and pays only for the draws and checks it needs, with no second round trip where the free
    rate is a little lower than it guessed). Drawn and checked in stages: about 1.1 ``want``
    first, then each next stage sized to the shortfall at the rate seen so far,
    ``1.1 (want - free) / rate + 8``; no stage larger than STAGE_ROWS. ``deadline`` (a
    ``time.monotonic()`` instant): no stage starts after it; a batch stopped there keeps what
    it found, and one stopped before its first stage is empty (``drawn`` 0).

    Example:
        >>> from viik.collision import CollisionChecker
        >>> from viik.robot import PANDA
        >>> T = PANDA.tcp_transform(PANDA.ready[None])[0]
        >>> batch = uniform_batch(CollisionChecker(None, robot=PANDA), PANDA, T, 400, 0, 0.0, None, want=50)
        >>> bool(50 <= len(batch.q) <= batch.checked < 400)
        True
    """
    batch = uniform_batches(checker, robot, [(T, m, seed, cells, want)], margin, scorer, deadline)[0]
    return batch if batch is not None else _unstarted(robot, T, cells, scorer)


def _unstarted(robot: Robot, T: np.ndarray, cells: tuple | None, scorer: FieldScorer | None) -> UniformBatch:
    """The empty batch of a job the deadline stopped before its first stage (drawn 0; per-cell
    counts, and scores where scored, of the same layout as a batch that ran)."""
    return _Draws(robot, T, 0, 0, 0.0, cells, None).batch(scorer)


def uniform_batches(checker: CollisionChecker, robot: Robot, jobs: list[tuple], margin: float,
                    scorer: FieldScorer | None, deadline: float | None = None) -> list[UniformBatch | None]:
    """:func:`uniform_batch` for each job (T, m, seed, cells, want), the same batches, with each
    stage's FK and checks of several jobs in one call (about STAGE_ROWS candidates): several
    targets' small stages (a probe of 10 goals: about 20 draws) cost the checks' fixed part
    once, not once per target. ``deadline`` (a ``time.monotonic()`` instant, one clock for
    every process): no call starts after it; a job stopped between its stages keeps what it
    found, one that never started is None. A call is also cut to what fits before the deadline
    at STAGE_ROW_S a candidate (at least STAGE_MIN_ROWS), so that none runs far past it."""
    draws = [_Draws(robot, T, m, seed, margin, cells, want) for T, m, seed, cells, want in jobs]
    n_links = len(robot.link_names)
    started = [False] * len(draws)
    cap = STAGE_ROWS
    while True:
        active = [j for j, d in enumerate(draws) if not d.done]
        if not active:
            break
        pending, rows = [], 0
        for j in active:
            if rows >= cap:
                _check_stage(checker, robot, pending, n_links)
                pending, rows = [], 0
            if rows == 0 and deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return [d.batch(scorer) if started[k] else None for k, d in enumerate(draws)]
                cap = max(STAGE_MIN_ROWS, min(STAGE_ROWS, int(left / STAGE_ROW_S)))
            q, cell = draws[j].next_stage(cap - rows)
            started[j] = True
            if q is not None:
                pending.append((draws[j], q, cell))
                rows += len(q)
        if pending:
            _check_stage(checker, robot, pending, n_links)
    return [d.batch(scorer) for d in draws]


def _check_stage(checker: CollisionChecker, robot: Robot, pending: list, n_links: int) -> None:
    """FK and the exact checks of several jobs' stage candidates in one call, the verdicts back to each job."""
    q = np.concatenate([q for _, q, _ in pending])
    frames = robot.frames(q)
    free = checker.free(q, transforms=frames[:, :n_links])
    start = 0
    for d, q_d, cell in pending:
        rows = slice(start, start + len(q_d))
        d.checked_stage(q_d, cell, frames[rows], free[rows])
        start += len(q_d)


class _Draws:
    """One job of :func:`uniform_batches`: its draws in stages (:func:`uniform_batch`'s), each
    stage's candidates handed out by :meth:`next_stage` and their verdicts taken back by
    :meth:`checked_stage`."""

    def __init__(self, robot: Robot, T: np.ndarray, m: int, seed: int, margin: float, cells: tuple | None,
                 want: int | None) -> None:
        self.robot, self.T, self.m, self.margin, self.cells, self.want = robot, T, m, margin, cells, want
        self.rng = np.random.default_rng(seed)
        self.sampler = robot.uniform_solutions()
        self.free_q, self.free_frames, self.drawn_cells, self.drawn_free = [], [], [], []
        self.drawn = self.checked = self.have = 0
        self.size = m if want is None else int(1.1 * want) + 8
        self.done = m <= 0

    def _draw(self, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        # k more candidates (fewer outside the margin), drawn only when a stage checks them.
        cell = None
        if self.cells is not None:
            from viik.ik.analytic_ik import cell_solutions

            q, cell = cell_solutions(self.T, k, self.rng, *self.cells, return_cells=True)
        elif self.sampler is not None:
            q = self.sampler(self.T, k, self.rng)
        else:
            seeds = self.rng.uniform(self.robot.lower, self.robot.upper, (k, self.robot.dof))
            q, found = self.robot.closed_form()(self.T, seeds)
            q = q[found]
        if self.margin > 0:
            inside = ((q >= self.robot.lower + self.margin) & (q <= self.robot.upper - self.margin)).all(axis=1)
            q, cell = q[inside], None if cell is None else cell[inside]
        return q, cell

    def next_stage(self, limit: int = STAGE_ROWS) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The next stage's candidates (q, cell), at most ``limit`` (at least one), or (None,
        None) where a stage drew none (its verdicts are then already taken); ``done`` once the
        draws are over."""
        # Bounded: a stage is where a deadline is looked at (near contact a check costs
        # 35-60 us; a 5000-goal chunk's first stage was 5500 rows, 0.2-0.3 s).
        k = min(max(self.size, 1), self.m - self.drawn, max(limit, 1))
        q, cell = self._draw(k)
        self.drawn += k
        if not len(q):
            self._after_stage()
            return None, None
        return q, cell

    def checked_stage(self, q: np.ndarray, cell: np.ndarray | None, frames: np.ndarray, free: np.ndarray) -> None:
        self.free_q.append(q[free])
        self.free_frames.append(frames[free])
        self.checked += len(q)
        self.have += int(free.sum())
        if cell is not None:
            self.drawn_cells.append(cell)
            self.drawn_free.append(free)
        self._after_stage()

    def _after_stage(self) -> None:
        if self.drawn >= self.m:
            self.done = True
        elif self.want is not None:
            if self.have >= self.want:
                self.done = True
            else:
                self.size = int(1.1 * (self.want - self.have) / max(self.have / max(self.checked, 1), 0.05)) + 8

    def batch(self, scorer: FieldScorer | None) -> UniformBatch:
        robot, n_links = self.robot, len(self.robot.link_names)
        q = np.concatenate(self.free_q) if self.free_q else np.zeros((0, robot.dof))
        frames = np.concatenate(self.free_frames) if self.free_frames else np.zeros((0, n_links + 1, 4, 4))
        cell_checked = cell_free = None
        if self.cells is not None:
            n_cells = len(self.cells[0])
            cell = np.concatenate(self.drawn_cells) if self.drawn_cells else np.zeros(0, int)
            free = np.concatenate(self.drawn_free) if self.drawn_free else np.zeros(0, bool)
            cell_checked = np.bincount(cell, minlength=n_cells)
            cell_free = np.bincount(cell[free], minlength=n_cells)
        pos, ang = pose_errors(frames[:, n_links], np.broadcast_to(self.T, (len(q), 4, 4)))
        env = arm = None
        if scorer is not None:
            # All are solutions of T: the links rigid with the TCP are scored once.
            env, arm = scorer.scores_at_one_pose(frames[:, :n_links], robot.tcp_rigid_links) if len(q) else \
                (np.zeros(0), np.zeros(0))
        return UniformBatch(q, env, arm, pos, ang, self.checked, cell_checked, cell_free, self.drawn)
