"""Replicas behind HAProxy on loopback: routing by image key, rolling restart, ``kill -9``.

Starts ``--replicas`` ``viik serve`` processes and Debian's HAProxy in front of them with the
shipped configuration (deploy/haproxy/haproxy.cfg), then measures, side by side in one run:

* **key hit rate**: a planner's ``--requests`` requests in one workcell (the same images,
  other poses), the SDK reusing the image key, with hashing on ``X-Viik-Route-Key`` against
  round robin; and the same number from ``--clients`` planners at once, each in its own
  workcell;
* **rolling restart**: ``--clients`` SDK clients send solves back to back while each
  replica in turn gets SIGTERM (it drains: not ready, still serving), exits and comes
  back; every request must complete;
* **kill -9**: the same load while one replica is killed outright; the requests in flight
  on it fail at the balancer (502) or in transport, and the SDK's retries complete them.

Run: ``python -m bench.replicas --json docs/bench/replicas.json``. tests/test_replicas.py
runs the same scenarios shorter and asserts on them.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import platform
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from viik.server_process import ServerProcess, free_port

CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "haproxy" / "haproxy.cfg"
POSES = [(0.45, 0.1, 0.35), (0.5, -0.1, 0.3), (0.4, 0.2, 0.45), (0.55, 0.0, 0.25)]


def workcell_images(seed: int, names: list[str], size: int = 128) -> dict[str, bytes]:
    """A distinct image set (random PNGs, one per view): one workcell's cameras."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    out = {}
    for name in names:
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8)).save(buf, format="PNG")
        out[name] = buf.getvalue()
    return out


class CountingTransport(httpx.HTTPTransport):
    """An httpx transport that counts what crossed it: requests that carried images, and
    responses by status (a 409 is an image key the replica reached did not know)."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()
        self.with_images = 0
        self.statuses: dict[int, int] = {}
        self.transport_errors = 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        try:
            response = super().handle_request(request)
        except httpx.TransportError:
            with self.lock:
                self.transport_errors += 1
            raise
        with self.lock:
            if b'"images"' in request.content:
                self.with_images += 1
            self.statuses[response.status_code] = self.statuses.get(response.status_code, 0) + 1
        return response


@dataclass
class Balanced:
    """``replicas`` viik servers and HAProxy in front; a context manager.

    ``balance``: ``"hash"`` (the shipped configuration: on the SDK's route header) or
    ``"roundrobin"`` (the same configuration with that one line changed, for comparison).
    """

    replicas: int = 2
    balance: str = "hash"
    drain_s: float = 1.5
    env: dict[str, str] = field(default_factory=dict)
    model_dir: str | None = None

    def __post_init__(self) -> None:
        self.ports = [free_port() for _ in range(self.replicas)]
        self.port = free_port()
        self.stats_port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.servers: list[ServerProcess | None] = [None] * self.replicas
        self.haproxy: subprocess.Popen | None = None
        self._dir = tempfile.mkdtemp(prefix="viik-haproxy-")

    # -- replicas ------------------------------------------------------------------------
    def _server(self, i: int) -> ServerProcess:
        env = {"VIIK_THREADS": "1", "VIIK_CHECK_PROCESSES": "1", "VIIK_DRAIN_S": str(self.drain_s),
               "VIIK_LOG_REQUESTS": "false", **self.env}
        return ServerProcess(self.model_dir, env=env, port=self.ports[i])

    def start_replica(self, i: int) -> None:
        self.servers[i] = self._server(i).start()
        self.wait_state(i, "UP")

    def stop_replica(self, i: int, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> float:
        """Send ``sig`` and wait for the process to end; its seconds to exit."""
        server = self.servers[i]
        t0 = time.monotonic()
        server.proc.send_signal(sig)
        server.proc.wait(timeout=timeout_s)
        server.stop()          # its log file
        self.servers[i] = None
        return time.monotonic() - t0

    # -- balancer ------------------------------------------------------------------------
    def _config(self) -> Path:
        text = CONFIG.read_text()
        if self.balance == "roundrobin":
            text = text.replace("balance hdr(X-Viik-Route-Key)", "balance roundrobin")
        elif self.balance != "hash":
            raise ValueError(f"balance: 'hash' or 'roundrobin', not {self.balance!r}")
        servers = "".join(f'    server viik-{i + 1} "${{VIIK_REPLICA_{i + 1}}}"\n' for i in range(self.replicas))
        head, _, _ = text.partition("    server viik-1")
        text = head + servers
        # The CSV status page, for waiting until HAProxy has seen a replica come and go.
        text += f"\nfrontend stats\n    bind 127.0.0.1:{self.stats_port}\n    stats enable\n    stats uri /stats\n"
        path = Path(self._dir) / "haproxy.cfg"
        path.write_text(text)
        return path

    def states(self) -> dict[str, str]:
        """Each replica's state as HAProxy sees it (UP, DOWN, ...)."""
        with urllib.request.urlopen(f"http://127.0.0.1:{self.stats_port}/stats;csv", timeout=2) as r:
            rows = csv.DictReader(io.StringIO(r.read().decode().lstrip("# ")))
            return {row["svname"]: row["status"] for row in rows if row["pxname"] == "replicas"
                    and row["svname"].startswith("viik-")}

    def wait_state(self, i: int, state: str, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.haproxy is None or self.states().get(f"viik-{i + 1}", "").startswith(state):
                return
            time.sleep(0.1)
        raise RuntimeError(f"HAProxy never saw viik-{i + 1} {state}: {self.states()}")

    def start(self) -> Balanced:
        haproxy = shutil.which("haproxy")
        if haproxy is None:
            raise RuntimeError("haproxy not found (Debian package haproxy; `make install` installs it)")
        for i in range(self.replicas):
            self.servers[i] = self._server(i).start()
        env = {**os.environ, "VIIK_LB_BIND": f"127.0.0.1:{self.port}",
               **{f"VIIK_REPLICA_{i + 1}": f"127.0.0.1:{p}" for i, p in enumerate(self.ports)}}
        log = open(Path(self._dir) / "haproxy.log", "w")
        self.haproxy = subprocess.Popen([haproxy, "-db", "-f", str(self._config())], env=env, stdout=log,
                                        stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 20
        while True:
            try:
                if all(s.startswith("UP") for s in self.states().values()):
                    return self
            except OSError:
                pass
            if self.haproxy.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"HAProxy did not come up: {(Path(self._dir) / 'haproxy.log').read_text()[-2000:]}")
            time.sleep(0.1)

    def stop(self) -> None:
        if self.haproxy is not None:
            self.haproxy.terminate()
            self.haproxy.wait(timeout=10)
            self.haproxy = None
        for server in self.servers:
            if server is not None:
                server.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Balanced:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _client(url: str, transport: CountingTransport | None = None, retries: int = 3):
    from viik_client import Client

    return Client(url, transport=transport, retries=retries)


def _pose(k: int):
    from viik_client import Pose

    x, y, z = POSES[k % len(POSES)]
    return Pose(position=(x, y + 0.01 * (k % 7), z), orientation=(0.0, 1.0, 0.0, 0.0))


def hit_rate(lb: Balanced, names: list[str], requests: int, planners: int = 1, first_seed: int = 0) -> dict:
    """``planners`` SDK clients at once, each in its own workcell (image set), ``requests`` solves
    in all: the share of those sent by image key that reached a replica knowing the key (no
    409, no resend). Keys are per replica: one another replica issued is unknown there."""
    transports = [CountingTransport() for _ in range(planners)]

    def planner(p: int) -> None:
        images = workcell_images(first_seed + p, names)
        with _client(lb.url, transports[p]) as client:
            for k in range(p, requests, planners):
                client.solve(images, [_pose(k)], num_solutions=50, seed=k, fields=[])

    threads = [threading.Thread(target=planner, args=(p,)) for p in range(planners)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    unknown = sum(t.statuses.get(409, 0) for t in transports)
    by_key = requests - planners       # every request after a planner's first goes by key
    return {"requests": requests, "planners": planners, "sent_with_images": sum(t.with_images for t in transports),
            "key_unknown_409": unknown, "key_hit_rate": round((by_key - unknown) / by_key, 3) if by_key else None}


class Load:
    """``clients`` threads, each an SDK client with its own workcell, solving back to back
    until stopped; counts completed requests and failures (errors the SDK raised)."""

    def __init__(self, lb: Balanced, names: list[str], clients: int, first_seed: int = 100) -> None:
        self.lb, self.names, self.clients = lb, names, clients
        self.first_seed = first_seed
        self.done = 0
        self.failures: list[str] = []
        self.transports = [CountingTransport() for _ in range(clients)]
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    def _run(self, c: int) -> None:
        images = workcell_images(self.first_seed + c, self.names)
        with _client(self.lb.url, self.transports[c]) as client:
            k = 0
            while not self._stop.is_set():
                try:
                    client.solve(images, [_pose(k)], num_solutions=100, seed=k, fields=[])
                    with self._lock:
                        self.done += 1
                except Exception as exc:  # any failure the SDK gave up on is what is counted
                    with self._lock:
                        self.failures.append(f"{type(exc).__name__}: {str(exc)[:200]}")
                k += 1

    def __enter__(self) -> Load:
        self._threads = [threading.Thread(target=self._run, args=(c,), daemon=True) for c in range(self.clients)]
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=60)

    def summary(self) -> dict:
        statuses: dict[int, int] = {}
        for t in self.transports:
            for status, n in t.statuses.items():
                statuses[status] = statuses.get(status, 0) + n
        return {"completed": self.done, "failed": len(self.failures), "failures": self.failures[:5],
                "responses_by_status": {str(k): v for k, v in sorted(statuses.items())},
                "transport_errors": sum(t.transport_errors for t in self.transports)}


def rolling_restart(lb: Balanced, names: list[str], clients: int, settle_s: float) -> dict:
    """Each replica in turn: SIGTERM (drain), exit, start again, back in rotation; under load."""
    restarts = []
    with Load(lb, names, clients) as load:
        time.sleep(settle_s)
        for i in range(lb.replicas):
            exit_s = lb.stop_replica(i)
            t0 = time.monotonic()
            lb.start_replica(i)
            restarts.append({"replica": i + 1, "exit_s": round(exit_s, 2),
                             "back_in_rotation_s": round(time.monotonic() - t0, 2)})
            time.sleep(settle_s)
    return {**load.summary(), "restarts": restarts}


def kill_one(lb: Balanced, names: list[str], clients: int, settle_s: float) -> dict:
    """``kill -9`` of replica 1 under load, then it comes back."""
    with Load(lb, names, clients) as load:
        time.sleep(settle_s)
        lb.stop_replica(0, signal.SIGKILL)
        time.sleep(settle_s)
        lb.start_replica(0)
        time.sleep(settle_s)
    return load.summary()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replicas", type=int, default=2)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=100)
    parser.add_argument("--settle-s", type=float, default=3.0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    from viik.inference import load_model_card
    from viik.shipped_models import DEFAULT_MODEL_DIR

    names = [v.name for v in load_model_card(DEFAULT_MODEL_DIR).camera_rig().views]
    report: dict = {"date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
                    "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                             text=True).stdout.strip(),
                    "replicas": args.replicas, "clients": args.clients}
    for balance in ("hash", "roundrobin"):
        with Balanced(args.replicas, balance) as lb:
            report[f"one_workcell_{balance}"] = hit_rate(lb, names, args.requests)
            report[f"{args.clients}_planners_{balance}"] = hit_rate(lb, names, args.requests, args.clients,
                                                                    first_seed=1000)
        print(json.dumps({k: v for k, v in report.items() if balance in k}), flush=True)
    with Balanced(args.replicas) as lb:
        report["rolling_restart"] = rolling_restart(lb, names, args.clients, args.settle_s)
        print(json.dumps(report["rolling_restart"]), flush=True)
        report["kill_9"] = kill_one(lb, names, args.clients, args.settle_s)
        print(json.dumps(report["kill_9"]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
