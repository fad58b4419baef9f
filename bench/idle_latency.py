"""The same map-mode request back to back and after the machine idled: what an idle gap costs,
and what pinning the check workers (VIIK_PIN_CHECK_WORKERS) buys.

A planner calls viik between its own computations, so a request often arrives at idle
processes. This starts two ``viik serve`` (VIIK_THREADS=2, VIIK_CHECK_PROCESSES=2; one with
VIIK_PIN_CHECK_WORKERS=true), renders env-1's views, and sends each, through the SDK (the
images by their key after the first, as a planner's client sends them), the same map-mode
request (``collision_free_only``, ``refine``, ``verify``, the scene inline, 1000 goals, one random
target of ``bench.map_mode``) ``--requests`` times in each of three ways, alternated (and
alternated between the servers): back to back, after ``--gap-s`` of sleep in the client, and
after ``--gap-s`` of CPU work in the client (numpy on one core). Each figure is the median
client-side latency, with the server's own total; then route (b) of ``bench.map_mode`` (the
closed form at uniform q7 + the same checks, in this process) for the same target, the same
three ways.

Run: ``python -m bench.idle_latency [--requests 12] [--gap-s 0.3] [--json docs/bench/idle_latency.json]``.
"""

from __future__ import annotations

import argparse
import base64
import json
import time
from pathlib import Path

import numpy as np
from viik_client import Client, Pose

from bench.map_mode import _closed_form_route, _png_views, _targets
from viik.collision import CollisionChecker
from viik.files import atomic_write_text
from viik.robot import PANDA
from viik.scenes import load_scene
from viik.server_process import ServerProcess

WAYS = ("back to back", "after a sleep", "after CPU work")
PINNING = (False, True)


def _gap(way: str, seconds: float) -> None:
    if way == "after a sleep":
        time.sleep(seconds)
    elif way == "after CPU work":
        x, t0 = np.random.default_rng(0).random((1000, 1000)), time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            x = np.sqrt(x + 1.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None)
    parser.add_argument("--requests", type=int, default=12)
    parser.add_argument("--gap-s", type=float, default=0.3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    scene = load_scene("env-1")
    robot_q, targets = _targets(scene, 1, False, np.random.default_rng(0))
    T = targets[0]
    request = {"images": {name: base64.b64decode(text) for name, text in _png_views(scene, robot_q).items()},
               "poses": [Pose.from_matrix(T)], "num_solutions": 1000, "collision_free_only": True, "refine": True,
               "verify": True, "scene": scene.model_dump(mode="json"), "seed": 0}
    servers = {}
    for pin in PINNING:
        env = {"VIIK_THREADS": "2", "VIIK_CHECK_PROCESSES": "2", "VIIK_LOG_REQUESTS": "false", "VIIK_API_KEY": None,
               "VIIK_PIN_CHECK_WORKERS": str(pin).lower()}
        servers[pin] = ServerProcess(args.model, env=env).start()
    times: dict[tuple[bool, str], list[tuple[float, float]]] = {(pin, way): [] for pin in PINNING for way in WAYS}
    try:
        # Through the SDK, as a planner calls it (the images go by their key after the first).
        clients = {pin: Client(server.url, timeout=60) for pin, server in servers.items()}
        for client in clients.values():
            for _ in range(3):
                client.solve(**request)     # warm: image code, checkers, sweep
        for i in range(args.requests):
            for pin in PINNING if i % 2 == 0 else PINNING[::-1]:
                for way in WAYS if i % 2 == 0 else WAYS[::-1]:
                    _gap(way, args.gap_s)
                    t0 = time.perf_counter()
                    result = clients[pin].solve(**request)
                    seconds = time.perf_counter() - t0
                    times[pin, way].append((1000 * seconds, result.timings_ms.total))
        for client in clients.values():
            client.close()
    finally:
        for server in servers.values():
            server.stop()
    # Route (b) of bench.map_mode for the same target, in this process, for comparison.
    checker = CollisionChecker(scene, robot=PANDA)
    b_times: dict[str, list[float]] = {way: [] for way in WAYS}
    for i in range(3):
        _closed_form_route(T, 1000, checker.free, np.random.default_rng(i))
    for i in range(args.requests):
        for way in WAYS if i % 2 == 0 else WAYS[::-1]:
            _gap(way, args.gap_s)
            t0 = time.perf_counter()
            _closed_form_route(T, 1000, checker.free, np.random.default_rng(i))
            b_times[way].append(1000 * (time.perf_counter() - t0))
    def median(pin: bool, way: str, k: int) -> float:
        return float(np.median([t[k] for t in times[pin, way]]))
    summary = {way: {"client_ms_median": median(False, way, 0), "server_ms_median": median(False, way, 1),
                     "pinned_client_ms_median": median(True, way, 0), "pinned_server_ms_median": median(True, way, 1),
                     "closed_form_ms_median": float(np.median(b_times[way]))} for way in WAYS}
    for way, row in summary.items():
        print(f"{way:16} viik: client {row['client_ms_median']:6.1f} ms (server {row['server_ms_median']:5.1f}), "
              f"workers pinned {row['pinned_client_ms_median']:6.1f} ms (server {row['pinned_server_ms_median']:5.1f})"
              f"   (b) in-process {row['closed_form_ms_median']:6.1f} ms")
    if args.json:
        atomic_write_text(Path(args.json), json.dumps({"gap_s": args.gap_s, "requests": args.requests,
                                                       "summary": summary}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
