"""Serving per onnxruntime execution provider: raw and refine + verify p50, 1000 solutions and 64 poses x 100.

For each provider list this onnxruntime offers (the CPU always; CUDA, then the CPU, where
onnxruntime-gpu and a GPU are present: the ``gpu`` image), one ``viik serve`` with
``VIIK_PROVIDERS`` set to it, side by side in one run, through the SDK on loopback, env-3's
rendered views (their image code cached after the first request, as a planner's repeated
requests have it), targets the hand poses of free configurations there. Rows: one pose
x 1000 raw; one pose x 1000 refined and verified against env-3; 64 poses x 100 raw; 64
poses x 100 refined and verified. On a machine without a GPU
only the CPU rows are measured, and the report says why.

The ONNX networks are what a GPU runs; refinement and the FCL checks stay on the CPU, so a
GPU shortens the raw rows most.

Run: ``python -m bench.gpu --json docs/bench/gpu.json`` (``--requests`` per row).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from viik.server_process import ServerProcess

CPU = "CPUExecutionProvider"
CUDA = "CUDAExecutionProvider"


def provider_lists() -> tuple[list[str], str | None]:
    """The provider lists to measure, and why there is no GPU row (None when there is one)."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    if CUDA not in available:
        return [CPU], f"this onnxruntime offers {available} (onnxruntime-gpu is the gpu image's)"
    if shutil.which("nvidia-smi") is None or subprocess.run(["nvidia-smi", "-L"], capture_output=True).returncode:
        return [CPU], "onnxruntime-gpu is installed but no NVIDIA GPU answers nvidia-smi"
    return [CPU, f"{CUDA},{CPU}"], None


def _gpu_name() -> str | None:
    if shutil.which("nvidia-smi") is None:
        return None
    r = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True)
    return r.stdout.strip() or None


def _views() -> dict[str, bytes]:
    from bench.service import _views as rendered

    return rendered("env-3")


def _poses(n: int):
    """``n`` reachable, collision-free targets in env-3: the hand poses of free configurations."""
    from viik_client import Pose

    from viik.collision import free_configurations
    from viik.robot import PANDA
    from viik.robot.geometry import matrix_to_quaternion
    from viik.scenes import load_scene

    q = free_configurations(load_scene("env-3"), n, np.random.default_rng(0), robot=PANDA)
    T = PANDA.tcp_transform(q)
    wxyz = matrix_to_quaternion(T[:, :3, :3])
    return [Pose(tuple(T[i, :3, 3].tolist()), tuple(wxyz[i].tolist())) for i in range(n)]


def measure(providers: str, views: dict[str, bytes], requests: int, threads: int) -> dict:
    """p50/p90 (ms, whole request through the SDK) of the four rows under one provider list."""
    from viik_client import Client

    rows = {"raw_1x1000": (1, 1000, False), "refine_verify_1x1000": (1, 1000, True),
            "raw_64x100": (64, 100, False), "refine_verify_64x100": (64, 100, True)}
    env = {"VIIK_PROVIDERS": providers, "VIIK_THREADS": str(threads), "VIIK_LOG_REQUESTS": "false"}
    out: dict = {"providers": providers}
    with ServerProcess(env=env) as server, Client(server.url, timeout=120) as client:
        out["served_by"] = client.model().model_extra.get("serving", {}).get("providers")
        for name, (n_poses, n, exact) in rows.items():
            poses = _poses(n_poses)
            options = dict(num_solutions=n, refine=exact, verify=exact, scene_id="env-3" if exact else None,
                           seed=0, fields=["env_collision"] if exact else [])
            client.solve(views, poses, **options)           # the image code, now cached
            latencies = []
            for _ in range(requests):
                t0 = time.perf_counter()
                client.solve(views, poses, **options)
                latencies.append(1000 * (time.perf_counter() - t0))
            out[name] = {"p50_ms": round(float(np.percentile(latencies, 50)), 1),
                         "p90_ms": round(float(np.percentile(latencies, 90)), 1), "requests": requests}
            print(json.dumps({"providers": providers, name: out[name]}), flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=20, help="timed requests per row")
    parser.add_argument("--threads", type=int, default=2, help="VIIK_THREADS of each server")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    lists, no_gpu = provider_lists()
    views = _views()
    report = {"date": time.strftime("%Y-%m-%d"),
              "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                       text=True).stdout.strip(),
              "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "gpu": _gpu_name(), "no_gpu_row": no_gpu,
              "rows": [measure(p, views, args.requests, args.threads) for p in lists]}
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
