"""Faults around a live server: a busy port, SIGTERM in the middle of a request."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx

from viik.server_process import ServerProcess

POSE = {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0.0, "x": 1.0, "y": 0.0, "z": 0.0}}


def test_a_busy_port_is_reported_at_once(tiny_model_dir):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "viik.cli", "serve", "--port", str(port), "--model",
                            str(tiny_model_dir)], capture_output=True, text=True, timeout=60)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode != 0 and lines == [lines[-1]] and f"127.0.0.1:{port}" in lines[-1]
    assert time.perf_counter() - t0 < 30


def test_sigterm_mid_request_drains_and_exits(tiny_model_dir, images):
    with ServerProcess(env={"VIIK_MODEL_DIR": str(tiny_model_dir), "VIIK_THREADS": "1", "VIIK_API_KEY": None,
                            "VIIK_LOG_REQUESTS": "false", "VIIK_SHUTDOWN_TIMEOUT_S": "10"}) as srv:
        answer = {}

        def long_request():
            body = {"images": images, "poses": [POSE] * 2, "num_solutions": 10000, "collision_free_only": True,
                    "refine": True, "verify": True, "scene_id": "env-5", "deadline_ms": 3000}
            try:
                answer["response"] = httpx.post(f"{srv.url}/v1/solve", json=body, timeout=30)
            except httpx.HTTPError as exc:
                answer["error"] = exc

        worker = threading.Thread(target=long_request)
        worker.start()
        time.sleep(0.8)                          # the request is being computed
        t0 = time.perf_counter()
        os.kill(srv.proc.pid, signal.SIGTERM)
        srv.proc.wait(timeout=20)
        worker.join(timeout=30)
        exited_after = time.perf_counter() - t0
    # The request in flight was answered (within its deadline), then the server exited cleanly.
    response = answer.get("response")
    assert response is not None, answer.get("error")
    assert response.status_code == 200 and response.json()["results"][0]["status"] in ("ok", "deadline", "partial")
    # uvicorn re-raises the signal after its graceful shutdown, so the status says SIGTERM
    assert srv.proc.returncode in (0, -signal.SIGTERM) and exited_after < 15
