"""Map mode, side by side: time to K verified-free exact goals for one target pose and a scene.

Three routes, on the same targets and the same FCL collision checker (its free-mask path,
:meth:`viik.collision.CollisionChecker.free`, for every route):

(a) viik over HTTP, through the SDK (``viik_client.Client.solve``) as a planner calls it:
    ``POST /v1/solve`` with ``collision_free_only``, ``refine``, ``verify``, the scene and
    ``fields=[]`` (the goals and their validity, what the other routes return too; the
    workcell's images and scene sent once before, then by their ``image_key`` (as the SDK
    does) and ``scene_key`` (as a planner in a static workcell would); the
    target moved by a fraction of a nanometre per request, so that no per-target cache of the
    server's carries over between repeats); (a full) the same with every field of the
    response (the scores, errors, flags and proposals);
    VIIK_THREADS=2, VIIK_CHECK_PROCESSES=2, VIIK_PIN_CHECK_WORKERS=true (the machine is the
    benchmark's; the routes' own two check workers are pinned the same way).
(b) no learning: the Panda's closed-form IK at uniformly drawn q7, every branch, then the
    exact checks in random order until K are free (checked in chunks, as viik does), in
    one process; (b2) the same with the checks over the same two worker processes viik
    uses, to separate what the prior buys from what the parallel checks buy.
(b3) the strongest no-learning route here: (b2) with viik's exact self-collision screen, i.e.
    closed-form solutions drawn from the sweep's cells (at most 0.05 rad of q7 on one branch)
    weighted by whether the cell's centre configuration self-collides (exact, FCL; it needs no
    map), and re-weighted after each chunk by what its exact checks found
    (:mod:`viik.inference.cell_posterior`), the screen and the checks on two processes: what viik's
    guided pool does without the image field.
(c) TRAC-IK (pytracik: Speed, 5 ms, eps 1e-3, one random seed per solution) + the same
    exact checks, one thread, until K are free.

Coverage: a target's free solution set is a union of 1-D self-motion curves (q7 x branch).
A dense closed-form sweep (q7 every 0.004 rad, all 8 branches) checked by FCL gives the
reference free cells (q7 bins of 0.1 rad x branches); coverage is the share of those cells
the K = 1000 goals of a route fall in.

Each route runs ``--repeats`` times per target and K (default 3, interleaved, a different seed each
time); the tables give the per-target median, then the median over targets.

Run: ``python -m bench.map_mode [--targets 5] [--repeats 3] [--json docs/benchmarks.json]`` (``make bench``).
"""

from __future__ import annotations

import argparse
import base64
import gc
import io
import itertools
import json
import time
from pathlib import Path

import numpy as np

from viik.collision import CollisionChecker, free_configurations
from viik.files import atomic_write_text
from viik.ik.analytic_ik import cell_solutions, clear_caches, feasible_q7, sweep_cells
from viik.ik.closed_form import analytic_ik
from viik.inference.cell_posterior import CellPosterior
from viik.inference.check_pool import CheckPool
from viik.inference.map_policy import MapModePolicy
from viik.robot import PANDA, URDF_PATH
from viik.robot.geometry import matrix_to_quaternion
from viik.scenes import WORKCELL_TEST_SEEDS, Scene, generate_workcell, load_scene
from viik.server_process import ServerProcess

KS = (10, 100, 1000)
Q7_BIN = 0.1
ROOT = Path(__file__).resolve().parent.parent


def _png_views(scene: Scene, q: np.ndarray) -> dict[str, str]:
    from PIL import Image

    from viik.vision.render import SceneRenderer

    renderer = SceneRenderer(scene, robot=PANDA)
    try:
        views = renderer.render(q)
    finally:
        renderer.close()
    out = {}
    for name, pixels in views.items():
        buf = io.BytesIO()
        Image.fromarray(pixels).save(buf, format="PNG")
        out[name] = base64.b64encode(buf.getvalue()).decode()
    return out


def _timed(into: list[float], call, *args, **kwargs):
    """``call(*args, **kwargs)``, its wall time appended to ``into``; with this process's garbage
    collector off meanwhile, as ``timeit`` does (a full collection of the benchmark's own heap,
    tens of milliseconds, would land on whichever route it happened to interrupt)."""
    gc.collect()
    gc.disable()
    try:
        t0 = time.perf_counter()
        out = call(*args, **kwargs)
        into.append(time.perf_counter() - t0)
    finally:
        gc.enable()
    return out


def _closed_form_route(T: np.ndarray, k: int, check, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """(k free goals, candidates checked): closed form at uniform q7, all branches, random order."""
    lo, hi = PANDA.lower[6], PANDA.upper[6]
    free, checked = [], 0
    while sum(len(f) for f in free) < k:
        m = max(64, k)
        solutions, valid = analytic_ik(np.broadcast_to(T, (m, 4, 4)), rng.uniform(lo, hi, m))
        candidates = solutions[valid]
        rng.shuffle(candidates)
        i = 0
        while sum(len(f) for f in free) < k and i < len(candidates):
            need = k - sum(len(f) for f in free)
            chunk = candidates[i:i + max(64, int(1.25 * need))]
            i += len(chunk)
            checked += len(chunk)
            free.append(chunk[check(chunk)])
    return np.concatenate(free)[:k], checked


def _screened_route(T: np.ndarray, k: int, check, self_free, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """(k free goals, candidates checked): route (b3), the sweep's cells weighted by exact
    self-collision at their centres (no map, no learning), drawn and checked in chunks, the
    cells re-weighted after each chunk by what its checks found (viik.inference.cell_posterior, with
    viik's first-chunk cap), as viik's guided pool is."""
    first, last, branch = sweep_cells(T)
    _, solutions, _ = feasible_q7(T)
    centre = solutions[(first + last) // 2, branch]
    posterior = CellPosterior(first, last, branch, np.where(self_free(centre), 1.0, MapModePolicy().guide_self_floor))
    free, checked, rate = [], 0, 0.95
    while sum(len(f) for f in free) < k and checked < 100 * k:
        need = k - sum(len(f) for f in free)
        m = max(64, int(1.05 * need / max(rate, 0.05)))
        chunk, cell = cell_solutions(T, m, rng, *posterior.cells(), return_cells=True)
        mask = check(chunk)
        checked += len(chunk)
        free.append(chunk[mask])
        posterior.update(np.bincount(cell, minlength=len(first)), np.bincount(cell[mask], minlength=len(first)))
        rate = posterior.expected_rate()
    return np.concatenate(free)[:k], checked


def _trac_ik_route(T: np.ndarray, k: int, check, solver, rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """(k free goals, IK calls, solutions checked): TRAC-IK from random seeds, each checked."""
    import pytracik

    qw, qx, qy, qz = matrix_to_quaternion(T[None, :3, :3])[0]
    free, calls, checked = [], 0, 0
    while len(free) < k and calls < 30 * k:
        batch = []
        while len(batch) < max(16, k - len(free)) and calls < 30 * k:
            calls += 1
            r = pytracik.ik(solver, rng.uniform(PANDA.lower, PANDA.upper), T[0, 3], T[1, 3], T[2, 3], qx, qy, qz, qw)
            if r[0] >= 0:
                batch.append(np.asarray(r[1:], float))
        if batch:
            q = np.array(batch)
            checked += len(q)
            free += list(q[check(q)])
    return np.array(free[:k]).reshape(-1, 7), calls, checked


def _cells(T: np.ndarray, q: np.ndarray) -> set[tuple[int, int]]:
    """(q7 bin, branch) cells of configurations solving T (branch: the closed form's, at their q7)."""
    if len(q) == 0:
        return set()
    solutions, valid = analytic_ik(np.broadcast_to(T, (len(q), 4, 4)), q[:, 6])
    dist = np.where(valid, np.abs(solutions - q[:, None]).sum(-1), np.inf)
    branch = dist.argmin(1)
    ok = dist[np.arange(len(q)), branch] < 1e-2
    bins = np.floor((q[:, 6] - PANDA.lower[6]) / Q7_BIN).astype(int)
    return set(zip(bins[ok].tolist(), branch[ok].tolist()))


def _reference_cells(T: np.ndarray, checker: CollisionChecker) -> set[tuple[int, int]]:
    q7, solutions, valid = feasible_q7(T)
    k_idx, b_idx = np.nonzero(valid)
    q = solutions[k_idx, b_idx]
    labels = checker.check(q)
    free = ~labels.self_collision & ~labels.env_collision
    bins = np.floor((q7[k_idx] - PANDA.lower[6]) / Q7_BIN).astype(int)
    return set(zip(bins[free].tolist(), b_idx[free].tolist()))


def _free_share(T: np.ndarray, checker: CollisionChecker) -> float:
    """Share of the dense closed-form sweep's solutions (all q7, all branches) that are free."""
    _, solutions, valid = feasible_q7(T)
    labels = checker.check(solutions[valid])
    return float((~labels.self_collision & ~labels.env_collision).mean())


def _targets(scene: Scene, n: int, hard: bool, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(robot configuration for the images, (n, 4, 4) targets): TCP poses of free uniform
    configurations; ``hard`` keeps those whose free share of the solution set is 2-50 %."""
    robot_q = free_configurations(scene, 1, rng, robot=PANDA)[0]
    if not hard:
        return robot_q, PANDA.tcp_transform(free_configurations(scene, n, rng, robot=PANDA))
    checker, chosen = CollisionChecker(scene, robot=PANDA), []
    while len(chosen) < n:
        for T in PANDA.tcp_transform(free_configurations(scene, 20, rng, robot=PANDA)):
            if 0.02 <= _free_share(T, checker) <= 0.5:
                chosen.append(T)
    return robot_q, np.stack(chosen[:n])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None)
    parser.add_argument("--targets", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3, help="requests / calls per route, target and K (median)")
    parser.add_argument("--unseen-seed", type=int, default=WORKCELL_TEST_SEEDS[0] + 7)
    parser.add_argument("--hard", action="store_true",
                        help="targets whose solution set is 2-50 %% free (where a prior can save checks)")
    parser.add_argument("--json", default=str(ROOT / "docs" / "benchmarks.json"))
    parser.add_argument("--figure", default=str(ROOT / "docs" / "map-mode.png"))
    args = parser.parse_args(argv)
    import pytracik
    from viik_client import Client, Pose

    solver = pytracik.TRAC_IK("panda_link0", "panda_hand_tcp", URDF_PATH.read_text(), 0.005, 1e-3,
                              pytracik.SolveType.Speed)
    scenes = [("env-1", load_scene("env-1")), ("env-5", load_scene("env-5")),
              (f"workcell-{args.unseen_seed} (unseen)", generate_workcell(args.unseen_seed))]
    # The machine is the benchmark's: viik's check workers and the routes' own are pinned, one per CPU.
    pool = CheckPool(processes=2, pin=True)
    request_count = itertools.count(1)
    rows = []
    env = {"VIIK_THREADS": "2", "VIIK_CHECK_PROCESSES": "2", "VIIK_PIN_CHECK_WORKERS": "true",
           "VIIK_LOG_REQUESTS": "false", "VIIK_API_KEY": None}
    with ServerProcess(args.model, env=env) as server, Client(server.url, timeout=120) as client:
        for label, scene in scenes:
            rng = np.random.default_rng(0)
            robot_q, targets = _targets(scene, args.targets, args.hard, rng)
            views = {name: base64.b64decode(text) for name, text in _png_views(scene, robot_q).items()}
            if args.hard:
                label = f"{label}, hard"
            checker = CollisionChecker(scene, robot=PANDA)

            def self_free(q):
                # The screen over the two check processes, as viik's guided pool runs it.
                return pool.submit_free(q, None, env=False, robot=PANDA, min_batch=64).result()

            def check_one(q, checker=checker):
                return checker.free(q)

            def check_pool(q, scene=scene):
                return pool.submit_free(q, scene, env=True, robot=PANDA).result()

            scene_json = scene.model_dump(mode="json")
            check_pool(PANDA.sample_configurations(600, 0))          # warm: the workers build this scene's checker

            scene_key: list[str | None] = [None]

            def solve(T, k, scene_json=scene_json, views=views, seed=0, fields=(), scene_key=scene_key):
                p = T[:3, 3].tolist()
                # A new target for the server every time (moved by a multiple of 0.1 nm): its
                # per-target caches (the q7 sweep and its cells, ~2 ms) do not carry over from
                # one repeat to the next, as for a planner that asks for new targets.
                p[0] += next(request_count) * 1e-10
                pose = Pose(tuple(p), tuple(matrix_to_quaternion(T[None, :3, :3])[0].tolist()))
                by = {"scene": scene_json} if scene_key[0] is None else {"scene_key": scene_key[0]}
                answer = client.solve(views, [pose], num_solutions=k, collision_free_only=True, refine=True,
                                      verify=True, seed=seed, fields=None if fields is None else list(fields), **by)
                scene_key[0] = answer.scene_key
                result = answer.results[0]
                return {"found": result.found, "status": result.status, "configurations": result.configurations,
                        "timings_ms": answer.timings_ms.model_dump()}

            # Warm every route once on this scene (image code cached, checkers built in every process).
            solve(targets[0], max(KS))
            solve(targets[0], min(KS))
            _closed_form_route(targets[0], 100, check_one, np.random.default_rng(99))
            _closed_form_route(targets[0], 100, check_pool, np.random.default_rng(99))
            for t, T in enumerate(targets):
                reference = _reference_cells(T, checker)
                for k in KS:
                    # Every route ``repeats`` times, interleaved (a different seed each time); the
                    # row holds each route's median time and the first repeat's goals.
                    times: dict[str, list[float]] = {"a": [], "a_full": [], "b": [], "b2": [], "b3": [], "c": []}
                    found_least, statuses = None, set()
                    for r in range(args.repeats):
                        rng_r = np.random.default_rng(t + 1000 * r)
                        # (a) and (a full) in turn first: the first request after the other routes'
                        # work finds the server's processes idle, a millisecond or two slower.
                        if r % 2 == 0:
                            answer = _timed(times["a"], solve, T, k, seed=r)
                            full = _timed(times["a_full"], solve, T, k, seed=r, fields=None)
                        else:
                            full = _timed(times["a_full"], solve, T, k, seed=r, fields=None)
                            answer = _timed(times["a"], solve, T, k, seed=r)
                        route_b = _timed(times["b"], _closed_form_route, T, k, check_one, rng_r)
                        rng_r = np.random.default_rng(t + 1000 * r)
                        _timed(times["b2"], _closed_form_route, T, k, check_pool, rng_r)
                        clear_caches()           # (b3) pays for its own sweep and cells, as viik does
                        route_b3 = _timed(times["b3"], _screened_route, T, k, check_pool, self_free,
                                          np.random.default_rng(t + 1000 * r))
                        route_c = _timed(times["c"], _trac_ik_route, T, k, check_one, solver,
                                         np.random.default_rng(t + 1000 * r))
                        if r == 0:
                            res, (q_b, checked_b), (q_b3, checked_b3), (q_c, calls_c, _) = \
                                answer, route_b, route_b3, route_c
                        for a in (answer, full):
                            found_least = a["found"] if found_least is None else min(a["found"], found_least)
                            statuses.add(a["status"])
                    t_viik, t_full, t_b, t_b2, t_b3, t_c = (float(np.median(times[key]))
                                                            for key in ("a", "a_full", "b", "b2", "b3", "c"))
                    row = {"scene": label, "target": t, "k": k, "free_share": _free_share(T, checker),
                           "viik_s": t_viik, "viik_full_s": t_full, "viik_found": found_least,
                           "viik_status": "ok" if statuses == {"ok"} else ",".join(sorted(statuses)),
                           "repeats": args.repeats,
                           "times_s": {key: [round(v, 5) for v in values] for key, values in times.items()},
                           "closed_form_s": t_b, "closed_form_checked": checked_b,
                           "closed_form_pool_s": t_b2, "screened_pool_s": t_b3, "screened_checked": checked_b3,
                           "trac_ik_s": t_c, "trac_ik_found": len(q_c),
                           "trac_ik_calls": calls_c, "reference_cells": len(reference),
                           "viik_server_ms": res["timings_ms"]}
                    if k == max(KS) and reference:
                        q_a = np.asarray(res["configurations"])
                        for name, q in (("viik", q_a), ("closed_form", q_b), ("screened", q_b3), ("trac_ik", q_c)):
                            row[f"{name}_coverage"] = len(_cells(T, q) & reference) / len(reference)
                    rows.append(row)
                    print(f"{label:28} target {t} K={k:5d}: viik {1000 * t_viik:7.1f} ms ({res['found']} {res['status']}),"
                          f" full response {1000 * t_full:7.1f} ms"
                          f"  closed form {1000 * t_b:7.1f} ms ({checked_b} checked), with pool {1000 * t_b2:7.1f} ms"
                          f"  screened {1000 * t_b3:7.1f} ms ({checked_b3})"
                          f"  TRAC-IK {1000 * t_c:8.1f} ms ({len(q_c)})", flush=True)
                    if k == max(KS):
                        print("    viik server ms:", {key: round(v, 1) for key, v in res["timings_ms"].items()})
    pool.close()
    summary = _summary(rows)
    atomic_write_text(Path(args.json), json.dumps({"rows": rows, "summary": summary}, indent=1) + "\n")
    _figure(summary, Path(args.figure))
    print(json.dumps(summary, indent=1))
    return 0


def _summary(rows: list[dict]) -> dict:
    out = {}
    for scene in dict.fromkeys(r["scene"] for r in rows):
        out[scene] = {}
        for k in KS:
            sel = [r for r in rows if r["scene"] == scene and r["k"] == k]
            entry = {name: float(np.median([r[f"{name}_s"] for r in sel])) * 1000
                     for name in ("viik", "viik_full", "closed_form", "closed_form_pool", "screened_pool", "trac_ik")}
            entry = {f"{name}_ms": v for name, v in entry.items()}
            entry["all_found"] = all(r["viik_found"] == k for r in sel)
            for name in ("viik", "closed_form", "screened", "trac_ik"):
                cov = [r[f"{name}_coverage"] for r in sel if f"{name}_coverage" in r]
                if cov:
                    entry[f"{name}_coverage_pct"] = 100 * float(np.mean(cov))
            out[scene][str(k)] = entry
    return out


def _figure(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(summary), figsize=(4.2 * len(summary), 3.4), sharey=True)
    for ax, (scene, entry) in zip(np.atleast_1d(axes), summary.items()):
        for name, style, label in (("viik", "o-", "(a) viik, HTTP"), ("viik_full", "o:", "(a) full response"),
                                   ("closed_form", "s--", "(b) closed form + FCL"),
                                   ("closed_form_pool", "s:", "(b2) closed form + FCL, 2 processes"),
                                   ("screened_pool", "d:", "(b3) (b2) + self-collision screen"),
                                   ("trac_ik", "^-.", "(c) TRAC-IK + FCL")):
            ax.plot(KS, [entry[str(k)][f"{name}_ms"] for k in KS], style, label=label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(scene, fontsize=9)
        ax.set_xlabel("K verified-free exact goals")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("median time per target (ms)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
