"""What runs in a check worker process: its start-up and warm-up, its caches of checkers and
scorers, and the tasks :class:`viik.inference.check_pool.CheckPool` sends it."""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from viik.collision import CollisionChecker
from viik.inference.lru import WeightedLRU
from viik.inference.uniform_draws import UniformBatch, _unstarted, uniform_batch, uniform_batches
from viik.robot import PANDA, robot_by_name
from viik.scenes import Scene
from viik.vision.env_score import FieldScorer

__all__ = ["warm_up_scene", "warm_paths"]


_WORKER_CHECKERS = 8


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
    checker = CollisionChecker(warm_up_scene(), robot=PANDA)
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
