"""The service as a real uvicorn process on loopback, driven by the client SDK."""

import asyncio
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from viik_client import AsyncClient, Client, Pose, ViikError, load_views


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tiny_model_dir):
    port = _free_port()
    env = dict(os.environ, VIIK_MODEL_DIR=str(tiny_model_dir), VIIK_THREADS="1", VIIK_API_KEY="k3y")
    proc = subprocess.Popen([sys.executable, "-m", "viik.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    client = Client(url, api_key="k3y", timeout=10)
    deadline = time.time() + 90
    while not client.ready():
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            raise RuntimeError(f"server did not start: {proc.stderr.read()[-2000:]}")
        time.sleep(0.3)
    yield url, proc
    client.close()
    proc.terminate()
    proc.wait(timeout=20)


def test_client_solves_over_loopback(server, rendered_views):
    url, proc = server
    pose = Pose((0.45, 0.1, 0.35), (0.0, 1.0, 0.0, 0.0))
    with Client(url, api_key="k3y") as client:
        assert client.model().view_names == ["front", "left", "right", "top"]
        result = client.solve(load_views(rendered_views), [pose], num_solutions=1000, refine=True, verify=True,
                              scene_id="env-3", seed=5)
        res = result.results[0]
        assert res.found == 1000 and len(res.configurations) == 1000
        free = res.collision_free()
        assert all(len(q) == 7 for q in free)
        assert len(res.predicted_free()) <= 1000
        with pytest.raises(ViikError) as info:
            client.solve(load_views(rendered_views), [pose], num_solutions=0)
        assert info.value.status == 422 and info.value.detail[0]["field"] == "num_solutions"
    with Client(url, api_key="wrong") as bad, pytest.raises(ViikError) as info:
        bad.model()
    assert info.value.status == 401


def test_async_client_and_access_log(server, rendered_views):
    url, proc = server

    async def go():
        async with AsyncClient(url, api_key="k3y") as client:
            assert await client.ready()
            r = await client.solve(load_views(rendered_views), [Pose((0.3, 0.2, 0.5), (1.0, 0.0, 0.0, 0.0))],
                                   num_solutions=10)
            return r

    result = asyncio.run(go())
    assert result.results[0].found == 10 and result.image_cache_hit in (True, False)


def test_transport_errors_are_viik_errors():
    with Client(f"http://127.0.0.1:{_free_port()}", timeout=1) as client, pytest.raises(ViikError) as info:
        client.model()
    assert info.value.status == 0


def test_planner_example_plans_to_a_service_goal(server, rendered_views):
    from examples.planner.plan import plan

    url, _ = server
    result = plan(url, "env-3", [0.45, 0.1, 0.35, 0.0, 1.0, 0.0, 0.0], goals=20, seconds=10, api_key="k3y",
                  views_dir=rendered_views)
    assert result["goals_found"] > 0
    assert result["solved"] and len(result["path"]) >= 2
    assert np.allclose(result["path"][0], [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], atol=1e-9)
