"""Faults around a live server: a busy port, SIGTERM in the middle of a request."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import httpx
import pytest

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


def test_a_client_that_leaves_frees_the_service(tiny_model_dir, images):
    """With one request computing at a time, a long request whose client hangs up must not make
    the next request wait for it: the engine stops at its next batch boundary."""
    env = {"VIIK_MODEL_DIR": str(tiny_model_dir), "VIIK_THREADS": "1", "VIIK_API_KEY": None,
           "VIIK_LOG_REQUESTS": "false", "VIIK_MAX_IN_FLIGHT": "1", "VIIK_MAX_REQUEST_SOLUTIONS": "640000"}
    with ServerProcess(env=env) as srv:
        # Several seconds of work uncancelled (64 poses x 10 000 verified-free goals in env-5).
        long_body = {"images": images, "poses": [POSE] * 64, "num_solutions": 10000, "collision_free_only": True,
                     "refine": True, "verify": True, "scene_id": "env-5", "deadline_ms": 30000}
        t0 = time.perf_counter()
        with pytest.raises(httpx.TimeoutException):
            httpx.post(f"{srv.url}/v1/solve", json=long_body, timeout=1.0)     # the client leaves after 1 s
        r = httpx.post(f"{srv.url}/v1/solve", json={"images": images, "poses": [POSE], "num_solutions": 10},
                       timeout=30)
        waited = time.perf_counter() - t0
        metrics = httpx.get(f"{srv.url}/metrics").text
    solutions = float(next(line.split()[-1] for line in metrics.splitlines()
                           if line.startswith("viik_solutions_total")))
    assert r.status_code == 200 and waited < 5, waited
    # the abandoned request stopped early: far fewer than its 640 000 solutions were produced
    assert solutions < 640000 * 0.5 + 10 + 16, solutions


def _children(pid: int) -> list[int]:
    out = []
    for stat in os.listdir("/proc"):
        if stat.isdigit():
            try:
                fields = open(f"/proc/{stat}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(stat))
    return out


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_check_workers_never_outlive_the_server(tiny_model_dir):
    env = {"VIIK_MODEL_DIR": str(tiny_model_dir), "VIIK_THREADS": "1", "VIIK_API_KEY": None,
           "VIIK_LOG_REQUESTS": "false", "VIIK_CHECK_PROCESSES": "2"}
    for how in (signal.SIGTERM, signal.SIGKILL):
        srv = ServerProcess(env=env).start()
        workers = _children(srv.proc.pid)
        assert len(workers) >= 2, workers            # the check pool was started by the warm-up
        os.kill(srv.proc.pid, how)
        srv.proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        srv.stop()
        assert not any(_alive(w) for w in workers), (how, [w for w in workers if _alive(w)])


def test_the_port_opens_before_the_model_loads_and_readyz_says_so():
    # The shipped model: loading and warming it up takes about a second and a half here.
    port = ServerProcess().port
    proc = subprocess.Popen([sys.executable, "-m", "viik.cli", "serve", "--port", str(port)], stderr=subprocess.PIPE,
                            text=True)
    try:
        line = proc.stderr.readline()
        assert f"listening on http://127.0.0.1:{port}" in line and "loading" in line, line
        codes, deadline = [], time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/readyz", timeout=5) as r:
                    codes.append(r.status)
                    break
            except urllib.error.HTTPError as exc:
                codes.append(exc.code)
                assert json.loads(exc.read())["error"] == "not_ready"
            time.sleep(0.02)
        assert codes[0] == 503 and codes[-1] == 200, codes
        head = urllib.request.Request(f"http://127.0.0.1:{port}/v1/healthz", method="HEAD")
        with urllib.request.urlopen(head, timeout=5) as r:
            assert r.status == 200 and r.read() == b""
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_a_model_that_fails_to_load_stops_the_server_with_its_reason(tiny_model_dir, tmp_path):
    import shutil

    from viik.inference.model_card import load_model_card, sha256_file

    broken = tmp_path / "broken"
    shutil.copytree(tiny_model_dir, broken)
    card = json.loads((broken / "model.json").read_text())
    sampler = broken / card["files"]["sampler"]["path"]
    sampler.write_bytes(b"not an onnx graph")
    card["files"]["sampler"]["sha256"] = sha256_file(sampler)   # a consistent card, a file onnxruntime refuses
    (broken / "model.json").write_text(json.dumps(card))
    load_model_card(broken)
    r = subprocess.run([sys.executable, "-m", "viik.cli", "serve", "--port", str(ServerProcess().port), "--model",
                        str(broken)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "the model did not load" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_served_connections_have_nagle_off():
    # With Nagle on, a response whose headers and body go out as two writes waited ~40 ms for
    # the client's delayed ACK (measured: gzipped 1000-solution bodies, 87 ms instead of 42).
    from viik.cli.serve_cmd import _listen_or_exit

    listener = _listen_or_exit("127.0.0.1", 0)
    try:
        client = socket.create_connection(listener.getsockname(), timeout=5)
        conn, _ = listener.accept()
        assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
        conn.close()
        client.close()
    finally:
        listener.close()


def test_headers_over_the_cap_are_refused_and_the_server_stays_up(tiny_model_dir):
    """The served parser caps a request's headers at 64 KiB (README, VIIK_MAX_CONNECTIONS'
    row): more is refused without a response body being built, and the next request is
    served. (uvicorn picks httptools where it is installed, which has no such cap: the
    server names h11.)"""
    env = {"VIIK_MODEL_DIR": str(tiny_model_dir), "VIIK_THREADS": "1", "VIIK_API_KEY": None,
           "VIIK_CHECK_PROCESSES": "1"}
    with ServerProcess(env=env) as srv:
        def get(header_bytes: int) -> bytes:
            with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as c:
                try:
                    c.sendall(b"GET /v1/healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * header_bytes +
                              b"\r\nConnection: close\r\n\r\n")
                    reply = b""
                    while chunk := c.recv(65536):
                        reply += chunk
                except (ConnectionResetError, BrokenPipeError):
                    return b"connection reset"    # refused: the server closed it mid-request
                return reply.split(b"\r\n", 1)[0]

        assert b" 200 " in get(30_000)
        refused = get(200_000)
        assert b" 200 " not in refused, refused
        assert b" 200 " in get(10)
