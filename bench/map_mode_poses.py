"""Map mode with many poses in one request: time to K verified-free exact goals for each of P
target poses, side by side in one run.

(a) viik over HTTP through the SDK: one ``POST /v1/solve`` of all P poses with
    ``collision_free_only``, ``refine``, ``verify``, ``fields=[]``, the workcell's images and
    scene by their keys (sent once before), every target moved by a fraction of a nanometre per
    request so that no per-target cache carries over; VIIK_THREADS=2, VIIK_CHECK_PROCESSES=2,
    pinned workers, as in :mod:`bench.map_mode`.
(b) no learning, in this process: for each pose in turn, the closed form at uniformly drawn q7
    (every branch), then the same exact checks in chunks until K are free
    (:func:`bench.map_mode._closed_form_route`).

Targets: TCP poses of free uniform configurations (:func:`bench.map_mode._targets`); every
result must come back ``ok`` with K valid goals. Each shape runs ``--repeats`` times (a
different seed each, the routes interleaved); the table gives medians.

Run: ``python -m bench.map_mode_poses [--json docs/bench/map_mode_poses.json]`` (``make bench``).
"""

from __future__ import annotations

import argparse
import base64
import itertools
import json
from pathlib import Path

import numpy as np

from bench.map_mode import _closed_form_route, _png_views, _targets, _timed
from viik.collision import CollisionChecker
from viik.files import atomic_write_text
from viik.robot import PANDA
from viik.robot.geometry import matrix_to_quaternion
from viik.scenes import WORKCELL_TEST_SEEDS, generate_workcell, load_scene
from viik.server_process import ServerProcess

SHAPES = ((16, 100), (64, 100), (8, 256), (64, 10))
ROOT = Path(__file__).resolve().parent.parent


def _route_b(targets: np.ndarray, k: int, checker: CollisionChecker, rng: np.random.Generator) -> list:
    """Route (b) for every target in turn."""
    return [_closed_form_route(T, k, checker.free, rng) for T in targets]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--unseen-seed", type=int, default=WORKCELL_TEST_SEEDS[0] + 7)
    parser.add_argument("--json", default=str(ROOT / "docs" / "bench" / "map_mode_poses.json"))
    args = parser.parse_args(argv)
    from viik_client import Client, Pose

    scenes = [("env-1", load_scene("env-1")), ("env-5", load_scene("env-5")),
              (f"workcell-{args.unseen_seed} (unseen)", generate_workcell(args.unseen_seed))]
    env = {"VIIK_THREADS": "2", "VIIK_CHECK_PROCESSES": "2", "VIIK_PIN_CHECK_WORKERS": "true",
           "VIIK_LOG_REQUESTS": "false", "VIIK_API_KEY": None}
    count = itertools.count(1)
    rows = []
    with ServerProcess(args.model, env=env) as server, Client(server.url, timeout=120) as client:
        for label, scene in scenes:
            robot_q, targets = _targets(scene, max(p for p, _ in SHAPES), False, np.random.default_rng(5))
            views = {name: base64.b64decode(text) for name, text in _png_views(scene, robot_q).items()}
            checker = CollisionChecker(scene, robot=PANDA)
            keys: dict = {"scene": scene.model_dump(mode="json")}

            def solve(T_all, k, seed, keys=keys, views=views):
                shift = next(count) * 1e-10
                poses = [Pose((T[0, 3] + shift, T[1, 3], T[2, 3]),
                              tuple(matrix_to_quaternion(T[None, :3, :3])[0].tolist())) for T in T_all]
                answer = client.solve(views, poses, num_solutions=k, collision_free_only=True, refine=True,
                                      verify=True, seed=seed, fields=[], **keys)
                keys.clear()
                keys["scene_key"] = answer.scene_key
                return answer

            solve(targets[:2], 100, 0)                          # warm: images, scene and checkers
            for T in targets[:2]:
                _closed_form_route(T, 100, checker.free, np.random.default_rng(0))
            for poses, k in SHAPES:
                times: dict[str, list[float]] = {"a": [], "b": []}
                for r in range(args.repeats):
                    answer = _timed(times["a"], solve, targets[:poses], k, r)
                    assert all(res.status == "ok" and res.found == k for res in answer.results), label
                    _timed(times["b"], _route_b, targets[:poses], k, checker, np.random.default_rng(r))
                a, b = (float(np.median(times[x]) * 1000) for x in ("a", "b"))
                rows.append({"scene": label, "poses": poses, "k": k, "a_ms": round(a, 1), "b_ms": round(b, 1),
                             "b_over_a": round(b / a, 2)})
                print(f"{label:28s} {poses:3d} x {k:4d}: (a) viik HTTP {a:7.1f} ms   (b) {b:7.1f} ms   b/a {b / a:.2f}",
                      flush=True)
    atomic_write_text(Path(args.json), json.dumps({"rows": rows, "repeats": args.repeats,
                                                   "threads": "viik: VIIK_THREADS=2, 2 pinned check workers; "
                                                              "(b): one process"}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
