"""Soak: the server's memory over minutes of distinct images, scenes and paths.

A client loops for ``--minutes``: a solve with a fresh random image set (a new cache entry
each time), a solve with a fresh random scene and ``verify`` (a new checker each time), a
request to a fresh unknown path (a new URL each time) and an unauthenticated request. The
server's resident memory (``VmRSS``) is sampled every 5 s. Reported: RSS after the first
minute (warm: caches full) and at the end, and the growth between them; every 5xx is
counted. Caches are bounded by entries or weight and metrics by route template, so RSS
should stay flat.

Run: ``python -m bench.soak [--minutes 5] [--json docs/bench/soak.json]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench.load import POSE, random_views
from viik.server_process import ServerProcess


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _scene(rng: np.random.Generator) -> dict:
    boxes = [{"type": "box", "position": rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.0]).round(4).tolist(),
              "size": rng.uniform(0.05, 0.3, 3).round(4).tolist()} for _ in range(int(rng.integers(1, 6)))]
    return {"name": f"soak-{int(rng.integers(1 << 30))}", "obstacles": boxes}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None)
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    import httpx

    rng = np.random.default_rng(0)
    env = {"VIIK_THREADS": "2", "VIIK_LOG_REQUESTS": "false", "VIIK_API_KEY": "soak-key"}
    samples, statuses, requests = [], {}, 0
    with ServerProcess(args.model, env=env) as server, \
            httpx.Client(base_url=server.url, timeout=60, headers={"Authorization": "Bearer soak-key"}) as http:
        card = http.get("/v1/model").json()
        names, size = [v["name"] for v in card["rig"]["views"]], card["rig"]["width"]
        fixed = random_views(names, size, rng)
        start = last_sample = time.monotonic()
        samples.append((0.0, _rss_mb(server.proc.pid)))
        while time.monotonic() - start < 60 * args.minutes:
            calls = [
                ("POST", "/v1/solve", {"images": random_views(names, size, rng), "poses": [POSE], "num_solutions": 50}),
                ("POST", "/v1/solve", {"images": fixed, "poses": [POSE], "num_solutions": 50, "refine": True,
                                       "verify": True, "scene": _scene(rng)}),
                ("GET", f"/v1/no-such-{int(rng.integers(1 << 40))}", None),
            ]
            for method, path, body in calls:
                r = http.request(method, path, json=body)
                statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                requests += 1
            r = httpx.get(f"{server.url}/v1/model", timeout=10)          # no key: 401
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            requests += 1
            if time.monotonic() - last_sample >= 5:
                last_sample = time.monotonic()
                samples.append((round(last_sample - start, 1), _rss_mb(server.proc.pid)))
        samples.append((round(time.monotonic() - start, 1), _rss_mb(server.proc.pid)))
    warm = next((rss for t, rss in samples if t >= 60), samples[-1][1])
    end = samples[-1][1]
    report = {"minutes": args.minutes, "requests": requests, "statuses": {str(k): v for k, v in statuses.items()},
              "rss_start_mb": samples[0][1], "rss_after_1_min_mb": warm, "rss_end_mb": end,
              "growth_after_warm_pct": 100 * (end - warm) / warm, "samples": samples,
              "server_errors": sum(v for k, v in statuses.items() if k >= 500)}
    print(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0 if report["server_errors"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
