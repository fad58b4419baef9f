"""Two replicas behind Debian's HAProxy on loopback, with the shipped deploy/haproxy/haproxy.cfg.

The same scenarios as ``python -m bench.replicas``, shorter: hashing on the SDK's route
header keeps a planner's images on one replica (round robin does not); SIGTERM drains (not
ready, still serving, then exit); a rolling restart of both replicas and a ``kill -9`` of one
under 4-client load lose no request once the SDK's retries have run.
"""

from __future__ import annotations

import signal
import time

import httpx
import pytest
from viik_client import ROUTE_HEADER, Client, Pose

from bench.replicas import Balanced, hit_rate, kill_one, rolling_restart, workcell_images
from viik.inference import load_model_card
from viik.server_process import ServerProcess
from viik.shipped_models import DEFAULT_MODEL_DIR

NAMES = [v.name for v in load_model_card(DEFAULT_MODEL_DIR).camera_rig().views]


def test_hashing_on_the_route_header_keeps_a_planners_images_on_one_replica():
    with Balanced(2, "hash") as lb:
        hashed = hit_rate(lb, NAMES, 12)
    with Balanced(2, "roundrobin") as lb:
        robin = hit_rate(lb, NAMES, 12)
    assert hashed["sent_with_images"] == 1 and hashed["key_hit_rate"] == 1.0, hashed
    # Round robin sends the second request (by key) to the replica that never saw the images.
    assert robin["key_unknown_409"] >= 1 and robin["sent_with_images"] >= 2, robin


def test_the_sdk_sends_one_route_key_for_a_set_of_images_whether_they_travel_or_their_key_does():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append((request.headers.get(ROUTE_HEADER), b'"images"' in request.content))
        if len(seen) == 2:
            return httpx.Response(409, json={"error": "image_key_unknown", "detail": []})
        timings = dict.fromkeys(("decode", "encode", "sample", "refine", "verify", "total"), 1.0)
        return httpx.Response(200, json={"model": "m", "image_key": "k1", "results": [], "timings_ms": timings,
                                         "image_cache_hit": False})

    images = workcell_images(0, NAMES)
    with Client("http://viik.test", transport=httpx.MockTransport(handler)) as client:
        pose = [Pose(position=(0.4, 0.0, 0.4), orientation=(0.0, 1.0, 0.0, 0.0))]
        client.solve(images, pose, fields=[])
        client.solve(images, pose, fields=[])        # by key: 409, then the images again
        client.solve(workcell_images(1, NAMES), pose, fields=[])
    keys = [k for k, _ in seen]
    assert all(k and len(k) == 32 for k in keys)
    # images, then by key (409), then the images again: one route key; another set, another key
    assert [with_images for _, with_images in seen[:3]] == [True, False, True]
    assert len(set(keys[:3])) == 1 and keys[3] != keys[0]


def test_the_sdk_retries_a_balancers_502_and_a_refused_connection():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        if len(calls) == 1:
            raise httpx.ConnectError("refused", request=request)
        if len(calls) == 2:
            return httpx.Response(502, text="bad gateway")
        return httpx.Response(200, json={"status": "ready", "model": "m"})

    with Client("http://viik.test", transport=httpx.MockTransport(handler), retries=2) as client:
        response = client._request("GET", "/v1/readyz")
    assert response.status_code == 200 and len(calls) == 3
    calls.clear()
    with Client("http://viik.test", transport=httpx.MockTransport(handler), retries=1) as client:
        with pytest.raises(Exception, match="502|bad gateway"):
            client._request("GET", "/v1/readyz")


def test_sigterm_turns_readiness_off_while_requests_are_still_served_then_exits():
    env = {"VIIK_THREADS": "1", "VIIK_CHECK_PROCESSES": "1", "VIIK_DRAIN_S": "3"}
    with ServerProcess(env=env) as server:
        images = workcell_images(5, NAMES)
        pose = [Pose(position=(0.45, 0.1, 0.35), orientation=(0.0, 1.0, 0.0, 0.0))]
        with Client(server.url) as client:
            client.solve(images, pose, num_solutions=20, fields=[])
            t0 = time.monotonic()
            server.proc.send_signal(signal.SIGTERM)
            time.sleep(0.3)
            ready = httpx.get(f"{server.url}/v1/readyz")
            assert ready.status_code == 503 and ready.json()["error"] == "draining"
            result = client.solve(images, pose, num_solutions=20, fields=[])   # still served, by key
            assert len(result.results) == 1
            server.proc.wait(timeout=30)
            assert time.monotonic() - t0 >= 2.5     # it drained before it stopped accepting


def test_rolling_restart_and_kill_9_under_four_clients_lose_no_request():
    with Balanced(2, "hash") as lb:
        rolling = rolling_restart(lb, NAMES, clients=4, settle_s=1.5)
        killed = kill_one(lb, NAMES, clients=4, settle_s=1.5)
    assert rolling["failed"] == 0 and rolling["completed"] > 20, rolling
    assert [r["replica"] for r in rolling["restarts"]] == [1, 2]
    assert killed["failed"] == 0 and killed["completed"] > 20, killed
    # No 5xx reached the user: what the balancer answered for the killed replica was retried.
    assert set(killed["responses_by_status"]) <= {"200", "409", "502", "503"}


def test_the_shipped_haproxy_configuration_is_valid_as_it_stands():
    import os
    import subprocess

    from bench.replicas import CONFIG

    env = {**os.environ, "VIIK_LB_BIND": "127.0.0.1:18000", "VIIK_REPLICA_1": "127.0.0.1:18001",
           "VIIK_REPLICA_2": "127.0.0.1:18002"}
    check = subprocess.run(["haproxy", "-c", "-f", str(CONFIG)], env=env, capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
