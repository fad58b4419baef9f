"""Service latency on loopback: p50/p95 of POST /solve (1 pose, 1000 solutions) and throughput.

Starts ``viik serve`` as a subprocess (VIIK_THREADS=2), renders env-3 with ``viik scenes
render``, warms the image-feature cache, then times: raw (cached features), refine,
refine + verify against the built-in scene, and 4 concurrent clients on raw requests.

Run: ``make bench`` or ``python -m bench.service [--model DIR] [--requests 40]``.
"""

from __future__ import annotations

import argparse
import base64
import json
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from viik.server_process import ServerProcess

POSE = {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0.0, "x": 1.0, "y": 0.0, "z": 0.0}}


def _views(scene: str) -> dict[str, str]:
    from viik.cli import main

    with tempfile.TemporaryDirectory(prefix="viik-bench-views-") as tmp:
        out = Path(tmp)
        main(["scenes", "render", scene, "--out", str(out), "--seed", "7"])
        meta = json.loads((out / "views.json").read_text())
        return {name: base64.b64encode((out / f).read_bytes()).decode() for name, f in meta["views"].items()}


def _time(client: httpx.Client, body: bytes, n: int) -> tuple[np.ndarray, list[dict]]:
    latencies, timings = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.post("/v1/solve", content=body, headers={"Content-Type": "application/json"})
        latencies.append(time.perf_counter() - t0)
        r.raise_for_status()
        timings.append(r.json()["timings_ms"])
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
        with httpx.Client(base_url=url, timeout=60) as client:
            images = _views(args.scene)
            base = {"images": images, "poses": [POSE], "num_solutions": 1000, "seed": 0}
            modes = {
                "raw": base,
                "refine": {**base, "refine": True},
                "refine+verify": {**base, "refine": True, "verify": True, "scene_id": args.scene},
            }
            rows = {}
            for name, body in modes.items():
                payload = json.dumps(body).encode()
                _time(client, payload, 3)  # warm: cache filled, code paths loaded
                lat, timings = _time(client, payload, args.requests)
                rows[name] = {"p50_ms": float(np.percentile(lat, 50)), "p95_ms": float(np.percentile(lat, 95)),
                              "server_ms_median": {k: float(np.median([t[k] for t in timings])) for k in timings[0]}}
            payload = json.dumps(modes["raw"]).encode()
            done, errors = [], []

            def worker():
                with httpx.Client(base_url=url, timeout=60) as c:
                    for _ in range(args.requests // 2):
                        r = c.post("/v1/solve", content=payload, headers={"Content-Type": "application/json"})
                        (done if r.status_code == 200 else errors).append(1)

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
    print(f"POST /solve, 1 pose, 1000 solutions, {args.scene}, VIIK_THREADS={args.threads}, loopback:")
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
