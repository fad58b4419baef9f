"""Exact collision checks spread over worker processes, one checker per scene in each.

python-fcl holds the GIL through its narrow phase, so threads cannot use a second core;
processes can. Each worker keeps an LRU of :class:`viik.collision.CollisionChecker` by scene
hash, builds a scene's BVHs once, and checks the configurations it is sent (it does the FK
itself: configurations are far smaller to send than link frames). Small batches are checked
in the caller's process: below :data:`MIN_POOL_BATCH` the hand-off costs more than it saves.

Each worker is one process with one pipe (:mod:`viik.inference.worker_process`): a worker
holds at most one task, the others wait in order, and a worker that dies is started again
and its task sent once more.

Three kinds of task: labels (self- and environment-collision flags, :meth:`CheckPool.submit`),
a free mask (:meth:`CheckPool.submit_free`, :meth:`CollisionChecker.free`'s short cuts), and
map mode's no-learning pool (:meth:`CheckPool.submit_uniform`): closed-form solutions at
uniform q7 drawn, checked and, the free ones, scored by the image field
(:class:`viik.vision.env_score.FieldScorer`) and FK-checked for their pose error, all in the
worker, so that only what is kept comes back and the serving process is free meanwhile.

Example:
    >>> pool = CheckPool(processes=1)          # one process: checks run inline
    >>> self_hit, env_hit = pool.check(np.stack([PANDA.ready, PANDA.ready]), None, env=False, robot=PANDA)
    >>> self_hit.tolist(), env_hit
    ([False, False], None)
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading

import numpy as np

from viik.inference.check_worker import (
    _WORKER_SCORERS,
    _current_cpu,
    _worker_check,
    _worker_free,
    _worker_uniform,
    _worker_uniform_many,
)
from viik.inference.lru import WeightedLRU
from viik.inference.prepared_scene import PreparedScene, _scene_of
from viik.inference.uniform_draws import UniformBatch, uniform_batch, uniform_batches
from viik.inference.worker_process import Pending, Task, WorkerProcess
from viik.robot import PANDA, Robot, robot_by_name
from viik.scenes import Scene
from viik.vision.env_score import FieldScorer

__all__ = ["CheckPool", "shared_pool",
           "MIN_POOL_BATCH", "MIN_POOL_UNIFORM"]

#: A scene's JSON longer than this goes to each worker once (:meth:`CheckPool._scene_args`).
SCENE_JSON_ONCE_BYTES = 64 * 1024

#: Batches smaller than this are checked inline.
MIN_POOL_BATCH = 256
#: Uniform draws (map mode) from this many on go to the workers; fewer (the 64-candidate probe)
#: are drawn, checked and scored here: a worker round trip costs a few milliseconds.
MIN_POOL_UNIFORM = 256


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
        self._workers: list[WorkerProcess] | None = None
        self._lock = threading.Lock()
        self._scorers_sent = WeightedLRU(4 * _WORKER_SCORERS)   # scorer token -> tasks that carried it
        self._scenes_sent = WeightedLRU(64)                      # large scene's key -> tasks that carried its JSON

    def _pool(self) -> list[WorkerProcess]:
        """The workers, started on first use (spawned: a fork of a threaded server is unsafe)."""
        with self._lock:
            if self._workers is None:
                context = mp.get_context("spawn")
                cpus = sorted(os.sched_getaffinity(0)) if self.pin and hasattr(os, "sched_getaffinity") else None
                self._workers = [WorkerProcess(context, cpus[i % len(cpus)] if cpus else None)
                                 for i in range(self.processes)]
            return self._workers

    def _start_parts(self, function, parts: list[tuple]) -> list[tuple[WorkerProcess, Task]]:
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
        return Pending(parts=self._start_parts(function, [args] * self.processes), combine=list).result()

    def warm_up(self, scene: Scene | None = None) -> None:
        """Start the workers and build the no-scene checker in each (the first request pays nothing)."""
        if self.processes > 1:
            self.check(np.tile(PANDA.ready, (MIN_POOL_BATCH * self.processes, 1)), scene, scene is not None, PANDA)

    def check(self, q: np.ndarray, scene: Scene | None, env: bool, robot: Robot,
              lock: threading.Lock | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(self-collision (m,), env collision (m,) or None) of configurations (m, dof)."""
        return self.submit(q, scene, env, robot).result()

    def submit(self, q: np.ndarray, scene: Scene | PreparedScene | None, env: bool, robot: Robot) -> Pending:
        """Start the checks and return at once; ``.result()`` waits for them. Large batches run in
        the workers meanwhile, so the caller can score while they check; small ones run here, now."""
        q = np.asarray(q, float)
        if self.processes <= 1 or len(q) < MIN_POOL_BATCH or not _known(robot):
            labels = self._here(scene if env else None, robot, lambda checker: checker.check(q, env=env))
            return Pending(done=(labels.self_collision, labels.env_collision))
        key, scene_json = self._scene_args(scene)
        rests = [(part, env) for part in np.array_split(q, self.processes)]
        parts = [(robot.name, key, scene_json, *rest) for rest in rests]
        return Pending(parts=self._start_parts(_worker_check, parts), env=env,
                        retry=self._resend(_worker_check, scene, robot.name, rests))

    def submit_free(self, q: np.ndarray, scene: Scene | PreparedScene | None, env: bool, robot: Robot,
                    min_batch: int = MIN_POOL_BATCH) -> Pending:
        """Like :meth:`submit`, but ``.result()`` is only the (m,) free mask (cheaper: each
        configuration's checks stop at its first contact). ``min_batch``: the smallest batch
        sent to the workers (smaller for configurations known to be costly to check)."""
        q = np.asarray(q, float)
        if self.processes <= 1 or len(q) < max(min_batch, 2) or not _known(robot):
            return Pending(done=self._here(scene if env else None, robot, lambda checker: checker.free(q, env=env)))
        key, scene_json = self._scene_args(scene)
        rests = [(part, env) for part in np.array_split(q, self.processes)]
        parts = [(robot.name, key, scene_json, *rest) for rest in rests]
        return Pending(parts=self._start_parts(_worker_free, parts), combine=np.concatenate,
                        retry=self._resend(_worker_free, scene, robot.name, rests))

    def submit_uniform(self, T: np.ndarray, m: int, scene: Scene | PreparedScene, robot: Robot, seed: int,
                       margin: float = 0.0,
                       scorer: FieldScorer | None = None, cells: tuple | None = None,
                       want: int | None = None, deadline: float | None = None) -> Pending:
        """Start :func:`uniform_batch` for m draws (split over the workers from
        :data:`MIN_POOL_UNIFORM` draws on, each part seeded from ``seed``, with its share of
        ``want``, each stopping at ``deadline`` between its stages); ``.result()`` is the
        :class:`UniformBatch` of them all."""
        T = np.asarray(T, float)
        if self.processes <= 1 or m < MIN_POOL_UNIFORM or not _known(robot):
            return Pending(done=self._here(scene, robot, lambda checker: uniform_batch(
                checker, robot, T, m, seed, margin, scorer, cells, want, deadline)))
        key, scene_json = self._scene_args(scene)
        sizes = [len(part) for part in np.array_split(np.arange(m), self.processes)]

        def share(total: int | None, p: int) -> int | None:
            return None if total is None else -(-total * sizes[p] // m)     # rounded up

        def args(p: int, full: bool = False) -> tuple:
            return (robot.name, *(self._scene_args(scene, full=True) if full else (key, scene_json)), T, sizes[p],
                    seed + p, margin, scorer if full else self._scorer_arg(scorer), cells, share(want, p), deadline)

        def retry(p: int) -> tuple[WorkerProcess, Task]:
            worker = self._pool()[p % self.processes]
            return worker, worker.submit(_worker_uniform, args(p, full=True))
        return Pending(parts=self._start_parts(_worker_uniform, [args(p) for p in range(len(sizes))]),
                        combine=UniformBatch.concat, retry=retry)

    def submit_uniform_many(self, jobs: list[tuple], scene: Scene | PreparedScene, robot: Robot, margin: float = 0.0,
                            scorer: FieldScorer | None = None, deadline: float | None = None) -> Pending:
        """Start :func:`uniform_batch` for several targets at once, jobs (T, m, seed, cells, want):
        each job whole in one worker, the jobs dealt to the workers by their draws (the largest
        first, each to the least loaded), one task per worker; ``.result()`` is their
        :class:`UniformBatch` es in job order (None for a job the ``deadline`` left unstarted,
        :func:`uniform_batches`). A request's many small probes (64 poses x 100 goals: about 150
        draws a target) would each cost a round trip, or run here one by one while the workers
        idle."""
        if self.processes <= 1 or len(jobs) < 2 or not _known(robot):
            return Pending(done=self._here(scene, robot, lambda checker: uniform_batches(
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

        def retry(p: int) -> tuple[WorkerProcess, Task]:
            worker = self._pool()[p % self.processes]
            return worker, worker.submit(_worker_uniform_many, args(p, full=True))

        def combine(parts: list[list[UniformBatch]]) -> list[UniformBatch]:
            out: list = [None] * len(jobs)
            for d, batches in zip(dealt, parts):
                for j, batch in zip(d, batches):
                    out[j] = batch
            return out
        return Pending(parts=self._start_parts(_worker_uniform_many, [args(p) for p in range(len(dealt))]),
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

    def _resend(self, function, scene: Scene | PreparedScene | None, robot_name: str, rests: list[tuple]):
        """``retry(p)`` for :class:`Pending`: part p (the task's arguments after the scene's,
        ``rests[p]``) sent again to the same worker with the scene's JSON."""
        def retry(p: int) -> tuple[WorkerProcess, Task]:
            worker = self._pool()[p % self.processes]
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
