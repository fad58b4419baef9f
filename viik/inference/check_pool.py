"""Exact collision checks spread over worker processes, one checker per scene in each.

python-fcl holds the GIL through its narrow phase, so threads cannot use a second core;
processes can. Each worker keeps an LRU of :class:`viik.collision.CollisionChecker` by scene
hash, builds a scene's BVHs once, and checks the configurations it is sent (it does the FK
itself: configurations are far smaller to send than link frames). Small batches are checked
in the caller's process: below :data:`MIN_POOL_BATCH` the hand-off costs more than it saves.

Each worker is one process with one pipe, written and read by the threads that submit and
wait (no manager or feeder thread between them, as ``ProcessPoolExecutor`` has): a round trip
wakes two threads instead of five, which after an idle spell is what a round trip costs
(two parts to two workers after 0.5 s idle: 1.0 ms against 1.8 ms with the executor,
``scratch`` study 2026-12-14). A worker holds at most one task; the others wait here, in
order, so neither end of a pipe ever blocks writing while the other writes. A worker that
dies is started again and its task sent once more.

Three kinds of task: labels (self- and environment-collision flags, :meth:`CheckPool.submit`),
a free mask (:meth:`CheckPool.submit_free`, :meth:`CollisionChecker.free`'s short cuts), and
map mode's no-learning pool (:meth:`CheckPool.submit_uniform`): closed-form solutions at
uniform q7 drawn, checked and, the free ones, scored by the image field
(:class:`viik.vision.env_score.FieldScorer`) and FK-checked for their pose error, all in the
worker, so that only what is kept comes back and the serving process is free meanwhile.

Example:
    >>> pool = CheckPool(processes=1)          # one process: checks run inline
    >>> self_hit, env_hit = pool.check(np.stack([PANDA.ready, PANDA.ready]), None, env=False)
    >>> self_hit.tolist(), env_hit
    ([False, False], None)
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from viik.collision import CollisionChecker
from viik.inference.lru import WeightedLRU
from viik.robot import PANDA, Robot, robot_by_name
from viik.robot.geometry import pose_errors
from viik.scenes import Scene, scene_cache_key, scene_json
from viik.vision.env_score import FieldScorer

__all__ = ["CheckPool", "PreparedScene", "SceneCache", "UniformBatch", "uniform_batch", "uniform_batches", "shared_pool",
           "MIN_POOL_BATCH", "MIN_POOL_UNIFORM"]

#: A scene's JSON longer than this goes to each worker once (:meth:`CheckPool._scene_args`).
SCENE_JSON_ONCE_BYTES = 64 * 1024

#: Batches smaller than this are checked inline.
MIN_POOL_BATCH = 256
#: Uniform draws (map mode) from this many on go to the workers; fewer (the 64-candidate probe)
#: are drawn, checked and scored here: a worker round trip costs a few milliseconds.
MIN_POOL_UNIFORM = 256
_WORKER_CHECKERS = 8
#: :func:`uniform_batches` checks about this many candidates of several jobs in one call, and
#: no job's stage is larger: the deadline is looked at between calls (near contact a candidate
#: costs 35-40 us: about 40 ms).
STAGE_ROWS = 1024
#: With a deadline, a call is cut to what fits before it at this many seconds a candidate (a
#: hard target's near-contact checks, the slow end), and to no fewer than STAGE_MIN_ROWS.
STAGE_ROW_S = 50e-6
STAGE_MIN_ROWS = 32

_checkers = WeightedLRU(_WORKER_CHECKERS)       # bounded by weight too, once the limit is known


def _worker_init(cpu: int | None = None) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass    # the platform refuses: nothing changes
    # A worker must not outlive its parent: a server killed by a signal runs no atexit hooks,
    # so each worker watches its parent and exits when it is gone (reparented).
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="viik-parent-watch", daemon=True).start()
    warm_paths()


def warm_up_scene() -> Scene:
    """A small workcell with one obstacle of every kind, rotated, in reach of the Panda: what
    :func:`warm_paths` checks against."""
    turned = {"w": 0.9238795, "x": 0.0, "y": 0.0, "z": 0.3826834}       # 45 deg about z
    tipped = {"w": 0.9238795, "x": 0.3826834, "y": 0.0, "z": 0.0}       # 45 deg about x
    return Scene(obstacles=[
        {"type": "box", "size": [0.3, 0.2, 0.3], "position": [0.45, 0.0, 0.2], "orientation": turned},
        {"type": "sphere", "radius": 0.12, "position": [0.3, 0.35, 0.45]},
        {"type": "cylinder", "radius": 0.06, "length": 0.5, "position": [0.3, -0.35, 0.35], "orientation": tipped},
        {"type": "capsule", "radius": 0.06, "length": 0.4, "position": [-0.3, 0.3, 0.5], "orientation": turned},
        {"type": "mesh", "position": [0.5, 0.3, 0.65], "orientation": tipped,
         "vertices": [[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0, 0, 0.2]], "faces": [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]},
    ])


def warm_paths() -> None:
    """Load every compiled kernel (:func:`viik.robot.sphere_kernels.warm_up`, the distance loops'
    :func:`viik.collision.sdf.warm_up`) and run every stage of
    the exact checks once, in this process: the free mask and the labels of random
    configurations (some in contact with each obstacle kind, some with the robot itself) in
    :func:`warm_up_scene`, with and without the scene, and a batch of map mode's cell draws.
    Each process pays its first call of a code path (numba loading a kernel from its cache,
    FCL's first narrow phase of a shape pair): measured, the first map-mode request on a new
    target took up to 2-3x its later ones; after this a server's first requests do not."""
    from viik.collision import convex_separation, sdf
    from viik.ik.analytic_ik import nearest_analytic_solution, sweep_cells
    from viik.robot import sphere_kernels

    sphere_kernels.warm_up()
    sdf.warm_up()
    convex_separation.warm_up()
    checker = CollisionChecker(warm_up_scene())
    q = PANDA.sample_configurations(256, 0)
    checker.free(q)
    checker.check(q)
    checker.free(q, env=False)
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    first, last, branch = sweep_cells(T)
    uniform_batch(checker, PANDA, T, 64, 0, 0.0, None, (first, last, branch, (last - first + 1.0)))
    # A seed whose q7 has no solution for this target: the projection onto its sweep (its kernel).
    outside = PANDA.ready.copy()
    outside[6] = PANDA.upper[6] + 1.0
    nearest_analytic_solution(T, outside[None])


def _worker_main(conn, cpu: int | None) -> None:
    """A check worker: run each ``(function, args)`` it is sent and send back ``("ok", result)``
    or ``("error", exception)``, until it is sent None or its parent is gone."""
    _worker_init(cpu)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        function, args = message
        try:
            out = ("ok", function(*args))
        except Exception as exc:    # the caller raises it
            out = ("error", exc)
        try:
            conn.send(out)
        except (EOFError, OSError):
            return
        except Exception as exc:    # a result or an exception that does not pickle
            conn.send(("error", RuntimeError(f"check worker could not send its result: {exc!r}")))


def _load_sched_getcpu():
    try:
        import ctypes

        function = ctypes.CDLL(None, use_errno=True).sched_getcpu
    except (OSError, AttributeError):     # not glibc / not Linux: no ordering, nothing else changes
        return None
    function.restype = ctypes.c_int
    function.argtypes = []
    return function


_SCHED_GETCPU = _load_sched_getcpu()


def _current_cpu() -> int | None:
    """The CPU this thread runs on now (glibc's ``sched_getcpu``, about 0.3 us), or None."""
    if _SCHED_GETCPU is None:
        return None
    cpu = _SCHED_GETCPU()
    return cpu if cpu >= 0 else None


def _worker_affinity() -> tuple[int, list[int]]:
    """(pid, allowed CPUs) of the worker that runs it (tests)."""
    return os.getpid(), sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def _worker_checker(robot_name: str, key: str, scene_json: str | None) -> CollisionChecker | None:
    """This worker's checker for the scene ``key``, built from ``scene_json`` where it has none;
    None where it has none and was sent no JSON (a large scene's JSON crosses once: the caller
    sends it again, :meth:`CheckPool._scene_args`)."""
    from viik.inference.verify import CHECKER_CACHE_WEIGHT, scene_weight

    entry = (robot_name, key)
    hit = _checkers.get(entry)
    if hit is not None:
        return hit
    if scene_json is None and key != "none":
        return None
    scene = Scene.model_validate_json(scene_json) if scene_json else None
    # Bounded by weight (obstacles + mesh faces) as the serving process's cache is.
    _checkers.max_weight = CHECKER_CACHE_WEIGHT
    return _checkers.keep(entry, CollisionChecker(scene, robot=robot_by_name(robot_name)), scene_weight(scene))


def _worker_check(robot_name: str, key: str, scene_json: str | None, q: np.ndarray, env: bool):
    checker = _worker_checker(robot_name, key, scene_json)
    if checker is None:
        return None
    labels = checker.check(q, env=env)
    return labels.self_collision, labels.env_collision


def _worker_free(robot_name: str, key: str, scene_json: str | None, q: np.ndarray, env: bool) -> np.ndarray:
    checker = _worker_checker(robot_name, key, scene_json)
    return None if checker is None else checker.free(q, env=env)


@dataclass(frozen=True)
class PreparedScene:
    """A scene with what its worker tasks carry (its cache key, :func:`viik.scenes.scene_cache_key`,
    and JSON), computed once: a caller that sends many tasks for one scene (map mode's chunks)
    passes this instead of the scene (keying and dumping a workcell costs about 0.2 ms a task). The scene must not
    change while it is in use."""

    scene: Scene
    key: str
    json: str

    @staticmethod
    def of(scene: Scene | PreparedScene | None) -> PreparedScene | None:
        if scene is None or isinstance(scene, PreparedScene):
            return scene
        dumped = scene_json(scene)
        return PreparedScene(scene, scene_cache_key(scene, dumped), dumped)


class SceneCache:
    """The scenes of recent requests, prepared (:class:`PreparedScene`), by key, so that a client
    can name a scene it sent before (``scene_key``) instead of sending, and the server
    parsing, validating, dumping and hashing it again (a mesh of 80 000 faces: about 0.4 s a
    request). Bounded as the checkers' caches are, by weight (obstacles + mesh faces) and count.

    Example:
        >>> from viik.scenes import load_scene
        >>> cache = SceneCache()
        >>> prepared = cache.prepare(load_scene("env-1"))
        >>> cache.get(prepared.key) is prepared, cache.get("j" + "0" * 64)
        (True, None)
    """

    def __init__(self, entries: int = 32, weight: int | None = None) -> None:
        from viik.inference.verify import CHECKER_CACHE_WEIGHT

        self._scenes = WeightedLRU(entries, CHECKER_CACHE_WEIGHT if weight is None else weight)

    def prepare(self, scene: Scene | PreparedScene | None) -> PreparedScene | None:
        """``scene`` prepared, and kept (the cached one where the same scene was prepared before)."""
        from viik.inference.verify import scene_weight

        prepared = PreparedScene.of(scene)
        if prepared is None:
            return None
        hit = self.get(prepared.key)
        if hit is not None:
            return hit
        # (a mesh's triangles counted only for a scene not kept yet)
        return self._scenes.keep(prepared.key, prepared, scene_weight(prepared.scene))

    def get(self, key: str) -> PreparedScene | None:
        return self._scenes.get(key)


def _scene_of(scene: Scene | PreparedScene | None) -> Scene | None:
    return scene.scene if isinstance(scene, PreparedScene) else scene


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
        >>> batch = uniform_batch(CollisionChecker(None), PANDA, T, 400, 0, 0.0, None, want=50)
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


_WORKER_SCORERS = 8
_scorers = WeightedLRU(_WORKER_SCORERS)


def _worker_scorer(scorer: FieldScorer | str | None) -> FieldScorer | None | bool:
    """The scorer a task names: itself (kept by its token), the one kept under its token, or
    False where this worker has not kept it (the caller resends it)."""
    if isinstance(scorer, str):
        kept = _scorers.get(scorer)
        return False if kept is None else kept
    if scorer is not None and scorer.token:
        _scorers.put(scorer.token, scorer)
    return scorer


def _worker_uniform(robot_name: str, key: str, scene_json: str | None, T: np.ndarray, m: int, seed: int,
                    margin: float, scorer: FieldScorer | str | None, cells: tuple | None,
                    want: int | None = None, deadline: float | None = None) -> UniformBatch | None:
    """:func:`uniform_batch` in a worker. ``scorer`` is a FieldScorer (kept by its token) or the
    token of one sent before; None back when this worker has not kept it (the caller resends).
    A batch the deadline stopped before its first stage comes back empty, not None."""
    batches = _worker_uniform_many(robot_name, key, scene_json, [(T, m, seed, cells, want)], margin, scorer,
                                   deadline)
    if batches is None:
        return None
    if batches[0] is None:
        return _unstarted(robot_by_name(robot_name), T, cells, _worker_scorer(scorer))
    return batches[0]


def _worker_uniform_many(robot_name: str, key: str, scene_json: str | None, jobs: list[tuple], margin: float,
                         scorer: FieldScorer | str | None, deadline: float | None = None) -> list | None:
    """:func:`uniform_batch` for each job (T, m, seed, cells, want), in order, in a worker (several
    targets' closed-form pools in one task); None back when this worker lacks the scorer or the
    scene's JSON (the caller resends)."""
    scorer = _worker_scorer(scorer)
    if scorer is False:
        return None
    robot = robot_by_name(robot_name)
    checker = _worker_checker(robot_name, key, scene_json)
    if checker is None:
        return None
    return uniform_batches(checker, robot, jobs, margin, scorer, deadline)


class _Task:
    """One function call sent to a worker; ``tries``: how many times it was sent."""

    __slots__ = ("function", "args", "done", "status", "value", "tries")

    def __init__(self, function, args: tuple) -> None:
        self.function, self.args = function, args
        self.done, self.status, self.value, self.tries = False, None, None, 0

    def finish(self, status: str, value) -> None:
        self.status, self.value, self.done = status, value, True

    def outcome(self):
        if self.status == "ok":
            return self.value
        raise self.value


class _Worker:
    """One check process and its pipe. At most one task is in the process at a time; the
    others wait in ``waiting``, in order. The thread that wants a result reads the pipe for
    whichever task is in the process (another thread's, or its own), keeps that result on
    its task, and sends the next waiting one: no thread of this process only relays."""

    #: A task whose worker died this many times is given up (the task itself kills it).
    MAX_TRIES = 2

    def __init__(self, context, cpu: int | None) -> None:
        self._context = context
        self.cpu = cpu          # the CPU it is pinned to, or None
        self.lock = threading.Lock()
        self.busy: _Task | None = None
        self.waiting: deque[_Task] = deque()
        self.closed = False
        self._start()

    def _start(self) -> None:
        self.conn, child = self._context.Pipe()
        self.proc = self._context.Process(target=_worker_main, args=(child, self.cpu), daemon=True,
                                          name="viik-check-worker")
        self.proc.start()
        child.close()

    def submit(self, function, args: tuple) -> _Task:
        task = _Task(function, args)
        with self.lock:
            if self.closed:
                task.finish("error", RuntimeError("the check pool is closed"))
            elif self.busy is None:
                self._send(task)
            else:
                self.waiting.append(task)
        return task

    def _send(self, task: _Task) -> None:
        # Under self.lock, with no task in the process (it is reading its pipe).
        task.tries += 1
        self.busy = task
        try:
            self.conn.send((task.function, task.args))
        except (EOFError, OSError):
            pass    # the process is gone: the next read sees it and restarts it
        except Exception as exc:   # arguments that do not pickle: the caller's error
            self.busy = None
            task.finish("error", exc)

    def wait(self, task: _Task):
        """``task``'s result (its exception raised), reading the pipe as long as it takes."""
        while True:
            with self.lock:
                if task.done:
                    break
                if self.busy is None:    # a task failed to send above: start the next one
                    if not self.waiting:
                        raise RuntimeError("check task lost")   # a bug, not bad input
                    self._send(self.waiting.popleft())
                    continue
                busy = self.busy
                try:
                    status, value = self.conn.recv()
                except (EOFError, OSError):
                    status, value = self._died(busy)
                if status is not None:
                    busy.finish(status, value)
                    self.busy = None
                    if self.waiting and not self.closed:
                        self._send(self.waiting.popleft())
        return task.outcome()

    def _died(self, busy: _Task) -> tuple[str | None, object]:
        """The process died with ``busy`` in it: start a new one and send ``busy`` again, or
        give it up after MAX_TRIES (then the next waiting task goes to the new process)."""
        if self.closed:
            return "error", RuntimeError("the check pool is closed")
        self.proc.join(timeout=1.0)
        code = self.proc.exitcode
        logging.getLogger("viik").warning("a check worker exited (code %s) with a task in it: starting another", code)
        self._start()
        if busy.tries >= self.MAX_TRIES:
            return "error", RuntimeError(f"a check worker died on this task {busy.tries} times (exit code {code})")
        self.busy = None
        self._send(busy)
        return None, None

    def close(self) -> None:
        with self.lock:
            self.closed = True
            for task in self.waiting:
                task.finish("error", RuntimeError("the check pool is closed"))
            self.waiting.clear()
        # The task in the process, if any, finishes first: the stop message waits behind it.
        try:
            with self.lock:
                if self.busy is not None and not self.busy.done:
                    try:
                        status, value = self.conn.recv()
                    except (EOFError, OSError):
                        status, value = "error", RuntimeError("the check pool is closed")
                    self.busy.finish(status, value)
                    self.busy = None
                self.conn.send(None)
        except (EOFError, OSError):
            pass
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5.0)
        self.conn.close()


class CheckPool:
    """Self- and environment-collision checks of configuration batches over ``processes`` workers.

    ``pin``: each worker is pinned to its own CPU of the allowed set, in turn (on a machine
    given to viik: the workers never share a core and find their caches where they left them;
    ``bench.idle_latency``, a 1000-goal map-mode request after 0.3 s idle: 16.3 -> 12.5 ms,
    back to back 12.1 -> 10.0 ms). Leave it off where other work shares the CPUs: a pinned worker
    cannot move off a busy one."""

    def __init__(self, processes: int | None = None, pin: bool = False) -> None:
        self.processes = processes or min(2, os.cpu_count() or 1)
        self.pin = pin
        self._workers: list[_Worker] | None = None
        self._lock = threading.Lock()
        self._scorers_sent = WeightedLRU(4 * _WORKER_SCORERS)   # scorer token -> tasks that carried it
        self._scenes_sent = WeightedLRU(64)                      # large scene's key -> tasks that carried its JSON

    def _pool(self) -> list[_Worker]:
        """The workers, started on first use (spawned: a fork of a threaded server is unsafe)."""
        with self._lock:
            if self._workers is None:
                context = mp.get_context("spawn")
                cpus = sorted(os.sched_getaffinity(0)) if self.pin and hasattr(os, "sched_getaffinity") else None
                self._workers = [_Worker(context, cpus[i % len(cpus)] if cpus else None)
                                 for i in range(self.processes)]
            return self._workers

    def _start_parts(self, function, parts: list[tuple]) -> list[tuple[_Worker, _Task]]:
        """Part p to worker p (a part and its retry, or a scorer's first tasks, meet the same one).

        With pinned workers, the part of the worker pinned to this thread's CPU is sent last.
        A pipe write wakes its reader as if the writer were about to sleep: a worker pinned to
        the writer's CPU takes that CPU at once, and the writer, with the other worker's part
        still to send, waits until the scheduler moves it (3-5 ms of a 1000-goal request's
        12 on 4 of 5 env-1 targets, ``scratch`` timelines, 2026-12-14). Sent last, that part
        wakes its worker when the writer has nothing left to do but wait for the results
        (``Engine.solve`` in-process, 1000 goals, 8 hard targets a scene, alternated: summed
        257 -> 242, 301 -> 298, 227 -> 210 ms on env-1, env-5 and an unseen workcell).
        """
        workers = self._pool()
        order = list(range(len(parts)))
        here = _current_cpu() if self.pin and len(parts) > 1 else None
        if here is not None:
            order.sort(key=lambda p: workers[p % len(workers)].cpu == here)   # stable: the rest in order
        started = {p: (workers[p % len(workers)], workers[p % len(workers)].submit(function, parts[p])) for p in order}
        return [started[p] for p in range(len(parts))]

    def run_on_each(self, function, *args) -> list:
        """``function(*args)`` once in every worker (tests, warm-ups): their results, in worker order."""
        return _Pending(parts=self._start_parts(function, [args] * self.processes), combine=list).result()

    def warm_up(self, scene: Scene | None = None) -> None:
        """Start the workers and build the no-scene checker in each (the first request pays nothing)."""
        if self.processes > 1:
            self.check(np.tile(PANDA.ready, (MIN_POOL_BATCH * self.processes, 1)), scene, env=scene is not None)

    def check(self, q: np.ndarray, scene: Scene | None, env: bool, robot: Robot = PANDA,
              lock: threading.Lock | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(self-collision (m,), env collision (m,) or None) of configurations (m, dof)."""
        return self.submit(q, scene, env, robot).result()

    def submit(self, q: np.ndarray, scene: Scene | PreparedScene | None, env: bool, robot: Robot = PANDA) -> _Pending:
        """Start the checks and return at once; ``.result()`` waits for them. Large batches run in
        the workers meanwhile, so the caller can score while they check; small ones run here, now."""
        q = np.asarray(q, float)
        if self.processes <= 1 or len(q) < MIN_POOL_BATCH or not _known(robot):
            labels = self._here(scene if env else None, robot, lambda checker: checker.check(q, env=env))
            return _Pending(done=(labels.self_collision, labels.env_collision))
        key, scene_json = self._scene_args(scene)
        rests = [(part, env) for part in np.array_split(q, self.processes)]
        parts = [(robot.name, key, scene_json, *rest) for rest in rests]
        return _Pending(parts=self._start_parts(_worker_check, parts), env=env,
                        retry=self._resend(_worker_check, scene, robot.name, rests))

    def submit_free(self, q: np.ndarray, scene: Scene | PreparedScene | None, env: bool, robot: Robot = PANDA,
                    min_batch: int = MIN_POOL_BATCH, one_worker: bool = False) -> _Pending:
        """Like :meth:`submit`, but ``.result()`` is only the (m,) free mask (cheaper: each
        configuration's checks stop at its first contact). ``min_batch``: the smallest batch
        sent to the workers (smaller for configurations known to be costly to check).
        ``one_worker``: all of it to one worker, with pinned workers one not on this thread's
        CPU (:meth:`other_worker`), so that this thread can go on working meanwhile."""
        q = np.asarray(q, float)
        if self.processes <= 1 or len(q) < max(min_batch, 1 if one_worker else 2) or not _known(robot):
            return _Pending(done=self._here(scene if env else None, robot, lambda checker: checker.free(q, env=env)))
        key, scene_json = self._scene_args(scene)
        if one_worker:
            index = self.other_worker()
            worker = self._pool()[index]
            return _Pending(parts=[(worker, worker.submit(_worker_free, (robot.name, key, scene_json, q, env)))],
                            combine=np.concatenate,
                            retry=self._resend(_worker_free, scene, robot.name, [(q, env)], first=index))
        rests = [(part, env) for part in np.array_split(q, self.processes)]
        parts = [(robot.name, key, scene_json, *rest) for rest in rests]
        return _Pending(parts=self._start_parts(_worker_free, parts), combine=np.concatenate,
                        retry=self._resend(_worker_free, scene, robot.name, rests))

    def other_worker(self) -> int:
        """The index of a worker not pinned to this thread's CPU (the last one if none or unpinned)."""
        workers = self._pool()
        here = _current_cpu() if self.pin else None
        for index in range(len(workers) - 1, -1, -1):
            if workers[index].cpu != here:
                return index
        return len(workers) - 1

    def submit_uniform(self, T: np.ndarray, m: int, scene: Scene | PreparedScene, robot: Robot, seed: int,
                       margin: float = 0.0,
                       scorer: FieldScorer | None = None, cells: tuple | None = None,
                       want: int | None = None, deadline: float | None = None) -> _Pending:
        """Start :func:`uniform_batch` for m draws (split over the workers from
        :data:`MIN_POOL_UNIFORM` draws on, each part seeded from ``seed``, with its share of
        ``want``, each stopping at ``deadline`` between its stages); ``.result()`` is the
        :class:`UniformBatch` of them all."""
        T = np.asarray(T, float)
        if self.processes <= 1 or m < MIN_POOL_UNIFORM or not _known(robot):
            return _Pending(done=self._here(scene, robot, lambda checker: uniform_batch(
                checker, robot, T, m, seed, margin, scorer, cells, want, deadline)))
        key, scene_json = self._scene_args(scene)
        sizes = [len(part) for part in np.array_split(np.arange(m), self.processes)]

        def share(total: int | None, p: int) -> int | None:
            return None if total is None else -(-total * sizes[p] // m)     # rounded up

        def args(p: int, full: bool = False) -> tuple:
            return (robot.name, *(self._scene_args(scene, full=True) if full else (key, scene_json)), T, sizes[p],
                    seed + p, margin, scorer if full else self._scorer_arg(scorer), cells, share(want, p), deadline)

        def retry(p: int) -> tuple[_Worker, _Task]:
            worker = self._pool()[p % self.processes]
            return worker, worker.submit(_worker_uniform, args(p, full=True))
        return _Pending(parts=self._start_parts(_worker_uniform, [args(p) for p in range(len(sizes))]),
                        combine=UniformBatch.concat, retry=retry)

    def submit_uniform_many(self, jobs: list[tuple], scene: Scene | PreparedScene, robot: Robot, margin: float = 0.0,
                            scorer: FieldScorer | None = None, deadline: float | None = None) -> _Pending:
        """Start :func:`uniform_batch` for several targets at once, jobs (T, m, seed, cells, want):
        each job whole in one worker, the jobs dealt to the workers by their draws (the largest
        first, each to the least loaded), one task per worker; ``.result()`` is their
        :class:`UniformBatch` es in job order (None for a job the ``deadline`` left unstarted,
        :func:`uniform_batches`). A request's many small probes (64 poses x 100 goals: about 150
        draws a target) would each cost a round trip, or run here one by one while the workers
        idle."""
        if self.processes <= 1 or len(jobs) < 2 or not _known(robot):
            return _Pending(done=self._here(scene, robot, lambda checker: uniform_batches(
                checker, robot, jobs, margin, scorer, deadline)))
        load = [0] * self.processes
        dealt: list[list[int]] = [[] for _ in range(self.processes)]
        for j in sorted(range(len(jobs)), key=lambda j: -jobs[j][1]):
            p = load.index(min(load))
            dealt[p].append(j)
            load[p] += jobs[j][1]
        dealt = [sorted(d) for d in dealt if d]
        key, scene_json = self._scene_args(scene)

        def args(p: int, full: bool = False) -> tuple:
            return (robot.name, *(self._scene_args(scene, full=True) if full else (key, scene_json)),
                    [jobs[j] for j in dealt[p]], margin, scorer if full else self._scorer_arg(scorer), deadline)

        def retry(p: int) -> tuple[_Worker, _Task]:
            worker = self._pool()[p % self.processes]
            return worker, worker.submit(_worker_uniform_many, args(p, full=True))

        def combine(parts: list[list[UniformBatch]]) -> list[UniformBatch]:
            out: list = [None] * len(jobs)
            for d, batches in zip(dealt, parts):
                for j, batch in zip(d, batches):
                    out[j] = batch
            return out
        return _Pending(parts=self._start_parts(_worker_uniform_many, [args(p) for p in range(len(dealt))]),
                        combine=combine, retry=retry)

    def _scorer_arg(self, scorer: FieldScorer | None) -> FieldScorer | str | None:
        """The scorer itself for its first few tasks (each worker keeps it by its token), its
        token after that: the grid (about 230 KB) then crosses once per worker instead of with
        every task (about 0.6 ms a round trip of two tasks)."""
        if scorer is None or not scorer.token:
            return scorer
        return scorer if self._sent_before(self._scorers_sent, scorer.token) < \
            2 * self.processes else scorer.token

    @staticmethod
    def _sent_before(table: WeightedLRU, key: str) -> int:
        """How many tasks carried ``key``'s payload before this one, counted in ``table`` (its
        most recent keys)."""
        with table.lock:
            sent = table.get(key, 0)
            table.put(key, sent + 1)
        return sent

    def _scene_args(self, scene: Scene | PreparedScene | None, full: bool = False) -> tuple[str, str | None]:
        """(key, JSON) of a scene for a worker task. A large scene's JSON (over
        SCENE_JSON_ONCE_BYTES) goes with its first few tasks only (each worker keeps the checker
        it builds by the key; one that has not gets None and answers None, and the task is sent
        again with it, :meth:`_resend`): a mesh of 80 000 faces is 4 MB of JSON, which every task
        carried (a 1000-goal map-mode request: 59 ms, against 20 ms for the same workcell without
        the mesh). ``full``: the JSON whatever was sent before."""
        prepared = PreparedScene.of(scene)
        if prepared is None:
            return "none", None
        if full or len(prepared.json) <= SCENE_JSON_ONCE_BYTES:
            return prepared.key, prepared.json
        sent = self._sent_before(self._scenes_sent, prepared.key)
        return prepared.key, prepared.json if sent < 2 * self.processes else None

    def _resend(self, function, scene: Scene | PreparedScene | None, robot_name: str, rests: list[tuple],
                first: int = 0):
        """``retry(p)`` for :class:`_Pending`: part p (the task's arguments after the scene's,
        ``rests[p]``) sent again to the same worker with the scene's JSON."""
        def retry(p: int) -> tuple[_Worker, _Task]:
            worker = self._pool()[(first + p) % self.processes]
            return worker, worker.submit(function, (robot_name, *self._scene_args(scene, full=True), *rests[p]))
        return retry

    @staticmethod
    def _here(scene: Scene | PreparedScene | None, robot: Robot, work):
        """``work(checker)`` in this process, on the serving process's shared checker for the
        scene, under its lock (a checker's FCL objects are stateful)."""
        from viik.inference.verify import checker_for, checker_lock

        key = scene.key if isinstance(scene, PreparedScene) else None
        checker = checker_for(_scene_of(scene), robot, scene_key=key)
        with checker_lock(checker):
            return work(checker)

    def close(self) -> None:
        """Stop the workers (each finishes the task in it); a later task starts fresh ones."""
        with self._lock:
            workers, self._workers = self._workers, None
        for worker in workers or []:
            worker.close()


class _Pending:
    """Checks under way in the workers (or already done inline): ``combine`` joins the parts'
    results; by default they are (self flags, env flags or None) pairs. ``retry(p)`` resubmits
    part p where it came back None."""

    def __init__(self, done=None, parts=None, env: bool = False, combine=None, retry=None) -> None:
        self._done, self._parts, self._env, self._combine, self._retry = done, parts, env, combine, retry

    def result(self):
        if self._done is None:
            results = [worker.wait(task) for worker, task in self._parts]
            # A part that came back None lacked something its worker had not kept: ``retry(p)``
            # sends it again in full.
            for p, r in enumerate(results):
                if r is None and self._retry is not None:
                    worker, task = self._retry(p)
                    results[p] = worker.wait(task)
            if self._combine is not None:
                self._done = self._combine(results)
            else:
                self._done = (np.concatenate([r[0] for r in results]),
                              np.concatenate([r[1] for r in results]) if self._env else None)
        return self._done


def _known(robot: Robot) -> bool:
    # Workers rebuild the robot by name: only shipped descriptions with the same limits can go there.
    try:
        shipped = robot_by_name(robot.name)
    except KeyError:
        return False
    return shipped.link_names == robot.link_names and shipped.self_collision_pairs == robot.self_collision_pairs


_shared: dict[tuple[int, bool], CheckPool] = {}
_shared_lock = threading.Lock()


def shared_pool(processes: int, pin: bool = False) -> CheckPool:
    """One pool per process count (and pinning) for the whole process (engines share their workers)."""
    with _shared_lock:
        if (processes, pin) not in _shared:
            _shared[processes, pin] = CheckPool(processes, pin)
        return _shared[processes, pin]
