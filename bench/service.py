"""Service latency on loopback: p50/p95 of POST /solve (1 pose, 1000 solutions) and throughput.

Starts ``viik serve`` as a subprocess (VIIK_THREADS=2), renders env-3 with ``viik scenes
render``, warms the image-feature cache, then times through the SDK (``viik_client.Client``,
the images sent with every request, ``reuse_images=False``, as a client without image keys
would): raw (cached features), refine, refine + verify against the built-in scene, and 4
concurrent clients on raw requests.

Run: ``make bench`` or ``python -m bench.service [--model DIR] [--requests 40]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from viik_client import Client, Pose, ViikError, load_views

from viik.server_process import ServerProcess

POSE = Pose.from_wxyz([0.45, 0.1, 0.35], [0.0, 1.0, 0.0, 0.0])


def _views(scene: str) -> dict[str, bytes]:
    from viik.cli import main

    with tempfile.TemporaryDirectory(prefix="viik-bench-views-") as tmp:
        main(["scenes", "render", scene, "--out", tmp, "--seed", "7"])
        return load_views(tmp)


def _time(client: Client, request: dict, n: int) -> tuple[np.ndarray, list[dict]]:
    latencies, timings = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        result = client.solve(**request)
        latencies.append(time.perf_counter() - t0)
        timings.append(result.timings_ms.model_dump())
    return np.array(latencies) * 1000, timings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default=None)
    parser.add_argument("--scene", default="env-3")
    parser.add_argument("--requests", type=int, default=40)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    server = ServerProcess(args.model, env={"VIIK_THREADS": str(args.threads), "VIIK_LOG_REQUESTS": "false"}).start()
    url = server.url
    try:
        with Client(url, timeout=60, reuse_images=False) as client:
            base = {"images": _views(args.scene), "poses": [POSE], "num_solutions": 1000, "seed": 0}
            modes = {
                "raw": base,
                "refine": {**base, "refine": True},
                "refine+verify": {**base, "refine": True, "verify": True, "scene_id": args.scene},
            }
            rows = {}
            for name, request in modes.items():
                _time(client, request, 3)  # warm: cache filled, code paths loaded
                lat, timings = _time(client, request, args.requests)
                rows[name] = {"p50_ms": float(np.percentile(lat, 50)), "p95_ms": float(np.percentile(lat, 95)),
                              "server_ms_median": {k: float(np.median([t[k] for t in timings])) for k in timings[0]}}
            done, errors = [], []

            def worker():
                with Client(url, timeout=60, reuse_images=False, retries=0) as c:
                    for _ in range(args.requests // 2):
                        try:
                            c.solve(**modes["raw"])
                            done.append(1)
                        except ViikError:
                            errors.append(1)

            t0 = time.perf_counter()
            threads = [threading.Thread(target=worker) for _ in range(4)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            elapsed = time.perf_counter() - t0
            rows["4_clients_raw"] = {"requests": len(done), "errors": len(errors),
                                     "requests_per_second": len(done) / elapsed,
                                     "solutions_per_second": 1000 * len(done) / elapsed}
    finally:
        server.stop()
    print(f"POST /solve, 1 pose, 1000 solutions, {args.scene}, VIIK_THREADS={args.threads}, loopback, SDK:")
    for name in modes:
        r = rows[name]
        parts = ", ".join(f"{k} {v:.1f}" for k, v in r["server_ms_median"].items())
        print(f"  {name:14} p50 {r['p50_ms']:6.1f} ms  p95 {r['p95_ms']:6.1f} ms   (server median: {parts})")
    t = rows["4_clients_raw"]
    print(f"  4 clients, raw: {t['requests_per_second']:.1f} requests/s ({t['solutions_per_second']:.0f} solutions/s), "
          f"{t['errors']} errors")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
