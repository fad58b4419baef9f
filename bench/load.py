"""Load on loopback: closed-loop clients at 1, 4, 16 and 64, then an open-loop overload.

Each client sends ``POST /v1/solve`` (one pose, ``--solutions`` raw solutions, cached
images) back to back, waiting the Retry-After of a shed request as the SDK does; a prober
asks ``/v1/healthz`` every 50 ms throughout. Reported per
level: requests answered 2xx, shed (503), other statuses (any 5xx but 503 is a failure),
latency p50/p99 of the answered ones, and the probe's p99. The open-loop phase sends at
twice the measured capacity for ``--overload-s`` seconds regardless of answers. Everything
is bounded in time and stops by itself. The probe runs in its own process.

Run: ``python -m bench.load`` (``make load``); ``--short`` is the mode the tests run.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import time
from pathlib import Path

import numpy as np

from viik.server_process import ServerProcess

POSE = {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0.0, "x": 1.0, "y": 0.0, "z": 0.0}}


def random_views(rig_names: list[str], size: int, rng: np.random.Generator | None = None) -> dict[str, str]:
    """A random image set as base64 PNGs per view (a new cache entry for every call with a shared rng)."""
    from PIL import Image

    rng = np.random.default_rng(0) if rng is None else rng
    out = {}
    for name in rig_names:
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8)).save(buf, format="PNG")
        out[name] = base64.b64encode(buf.getvalue()).decode()
    return out


_PROBE = """
import json, sys, time, urllib.request
url, seconds, out = sys.argv[1], float(sys.argv[2]), []
end = time.monotonic() + seconds
while time.monotonic() < end:
    t0 = time.perf_counter()
    try:
        with urllib.request.urlopen(url + "/v1/healthz", timeout=5) as r:
            r.read()
        out.append(time.perf_counter() - t0)
    except Exception:
        out.append(float("inf"))
    time.sleep(0.05)
print(json.dumps(out))
"""


class _Prober:
    """``/v1/healthz`` every 50 ms from a separate process, so the load generator's own event
    loop does not delay the probe it measures."""

    def __init__(self, url: str, seconds: float) -> None:
        import subprocess
        import sys

        self._proc = subprocess.Popen([sys.executable, "-c", _PROBE, url, str(seconds)], stdout=subprocess.PIPE,
                                      text=True)

    def p99_ms(self) -> float | None:
        out, _ = self._proc.communicate(timeout=120)
        values = json.loads(out or "[]")
        return float(np.percentile(np.array(values) * 1000, 99)) if values else None


async def _closed_loop(client, payload: bytes, clients: int, seconds: float) -> dict:
    statuses: dict[int, int] = {}
    latencies: list[float] = []
    deadline = time.monotonic() + seconds

    async def worker():
        while time.monotonic() < deadline:
            t0 = time.perf_counter()
            retry_after = 0.0
            try:
                r = await client.post("/v1/solve", content=payload, headers={"content-type": "application/json"},
                                      timeout=60)
                status = r.status_code
                retry_after = float(r.headers.get("retry-after", "0") or 0)
            except Exception as exc:   # no answer: recorded by the exception's name
                status = type(exc).__name__
            statuses[status] = statuses.get(status, 0) + 1
            if status == 200:
                latencies.append(time.perf_counter() - t0)
            elif status == 503:
                await asyncio.sleep(retry_after)   # as the SDK does

    await asyncio.gather(*(worker() for _ in range(clients)))
    return _row(statuses, latencies, seconds)


async def _open_loop(client, payload: bytes, rate: float, seconds: float) -> dict:
    statuses: dict[int, int] = {}
    latencies: list[float] = []

    async def one():
        t0 = time.perf_counter()
        try:
            r = await client.post("/v1/solve", content=payload, headers={"content-type": "application/json"},
                                  timeout=60)
            status = r.status_code
        except Exception as exc:
            status = type(exc).__name__
        statuses[status] = statuses.get(status, 0) + 1
        if status == 200:
            latencies.append(time.perf_counter() - t0)

    tasks, start = [], time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        tasks.append(asyncio.create_task(one()))
        k += 1
        await asyncio.sleep(max(0.0, start + k / rate - time.monotonic()))
    await asyncio.gather(*tasks)
    return _row(statuses, latencies, seconds)


def _row(statuses: dict, latencies: list[float], seconds: float) -> dict:
    ok = statuses.get(200, 0)
    lat = np.array(latencies) * 1000 if latencies else np.array([np.nan])
    return {"answered": ok, "shed_503": statuses.get(503, 0),
            "other": {str(k): v for k, v in statuses.items() if k not in (200, 503)},
            "throughput_rps": ok / seconds, "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99))}


async def _run(url: str, payload: bytes, levels: list[int], seconds: float, overload_s: float) -> dict:
    import httpx

    limits = httpx.Limits(max_connections=200, max_keepalive_connections=200)
    async with httpx.AsyncClient(base_url=url, limits=limits) as client:
        r = await client.post("/v1/solve", content=payload, headers={"content-type": "application/json"})
        r.raise_for_status()            # warm: the image code is cached from here on
        report = {"levels": {}}
        for clients in levels:
            prober = _Prober(url, seconds)
            row = await _closed_loop(client, payload, clients, seconds)
            row["healthz_p99_ms"] = prober.p99_ms()
            report["levels"][str(clients)] = row
            print(f"{clients:3d} clients: {row}", flush=True)
        capacity = max(r["throughput_rps"] for r in report["levels"].values())
        prober = _Prober(url, overload_s)
        row = await _open_loop(client, payload, 2 * max(capacity, 1.0), overload_s)
        row["rate_rps"] = 2 * max(capacity, 1.0)
        row["healthz_p99_ms"] = prober.p99_ms()
        report["overload"] = row
        print(f"open loop at {row['rate_rps']:.1f} requests/s: {row}", flush=True)
        # How far past its deadline a long request runs (2 poses x 10 000 verified-free goals).
        long = json.loads(payload)
        long.update(poses=long["poses"] * 2, num_solutions=10000, collision_free_only=True, refine=True, verify=True,
                    scene_id="env-5")
        report["deadline_overrun_ms"] = {}
        for deadline_ms in (100, 300, 1000):
            long["deadline_ms"] = deadline_ms
            t0 = time.perf_counter()
            r = await client.post("/v1/solve", json=long, timeout=120)
            elapsed = 1000 * (time.perf_counter() - t0)
            statuses = [res["status"] for res in r.json()["results"]] if r.status_code == 200 else [r.status_code]
            report["deadline_overrun_ms"][str(deadline_ms)] = {"elapsed_ms": round(elapsed, 1),
                                                               "overrun_ms": round(elapsed - deadline_ms, 1),
                                                               "statuses": statuses}
        print(f"deadline overrun: {report['deadline_overrun_ms']}", flush=True)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None)
    parser.add_argument("--solutions", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=10.0, help="per closed-loop level")
    parser.add_argument("--overload-s", type=float, default=10.0)
    parser.add_argument("--short", action="store_true", help="1 and 8 clients, 2 s each (the test's mode)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    levels = [1, 8] if args.short else [1, 4, 16, 64]
    seconds = 2.0 if args.short else args.seconds
    overload_s = 2.0 if args.short else args.overload_s
    env = {"VIIK_THREADS": "2", "VIIK_LOG_REQUESTS": "false", "VIIK_API_KEY": None}
    with ServerProcess(args.model, env=env) as server:
        import urllib.request

        with urllib.request.urlopen(f"{server.url}/v1/model", timeout=10) as r:
            card = json.load(r)
        names = [v["name"] for v in card["rig"]["views"]]
        payload = json.dumps({"images": random_views(names, card["rig"]["views"][0]["width"]), "poses": [POSE],
                              "num_solutions": args.solutions, "seed": 0}).encode()
        report = asyncio.run(_run(server.url, payload, levels, seconds, overload_s))
    report["settings"] = {"solutions": args.solutions, "seconds": seconds, "overload_s": overload_s,
                          "threads": 2, "max_in_flight": 2, "max_queue": 8}
    failures = sum(sum(int(v) for k, v in row["other"].items()) for row in
                   list(report["levels"].values()) + [report["overload"]])
    report["failures"] = failures
    print(f"5xx other than 503, or no answer: {failures}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
