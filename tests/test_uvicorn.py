"""The service as a real uvicorn process on loopback, driven by the client SDK."""

import asyncio
import json

import httpx
import numpy as np
import pytest
from viik_client import AsyncClient, Client, Pose, ViikError, load_views

from viik.robot import PANDA
from viik.server_process import ServerProcess, free_port


@pytest.fixture(scope="module")
def server(tiny_model_dir):
    with ServerProcess(env={"VIIK_MODEL_DIR": str(tiny_model_dir), "VIIK_THREADS": "1", "VIIK_API_KEY": "k3y"}) as srv:
        yield srv.url, srv


def test_client_solves_over_loopback(server, rendered_views):
    url, _ = server
    pose = Pose((0.45, 0.1, 0.35), (0.0, 1.0, 0.0, 0.0))
    with Client(url, api_key="k3y") as client:
        assert client.model().view_names == ["front", "left", "right", "top"]
        result = client.solve(load_views(rendered_views), [pose], num_solutions=1000, refine=True, verify=True,
                              scene_id="env-3", seed=5)
        res = result.results[0]
        assert len(res.configurations) == len(res.valid) == 1000 and res.requested == 1000
        assert res.found == sum(res.valid) and res.status == ("ok" if res.found == 1000 else "partial")
        assert res.valid_configurations() == res.collision_free()
        free = res.collision_free()
        ok = [i for i in range(1000) if not res.self_collision[i] and not res.env_collision[i]
              and res.position_error_m[i] <= 1e-3]
        assert free == [res.configurations[i] for i in ok] and 0 < len(free) < 1000
        predicted = [i for i in range(1000) if not res.self_collision[i] and res.env_collision_score[i] < 0]
        assert res.predicted_free() == [res.configurations[i] for i in predicted]
        with pytest.raises(ViikError) as info:
            client.solve(load_views(rendered_views), [pose], num_solutions=0)
        assert info.value.status == 422 and info.value.detail[0]["field"] == "num_solutions"
    with Client(url, api_key="wrong") as bad, pytest.raises(ViikError) as info:
        bad.model()
    assert info.value.status == 401


def test_async_client_and_access_log(server, rendered_views):
    url, srv = server

    async def go():
        async with AsyncClient(url, api_key="k3y") as client:
            assert await client.ready()
            views = {name: data + b"" for name, data in load_views(rendered_views).items()}
            views["top"] = _png(np.full((128, 128, 3), 7, np.uint8))   # an image set no earlier test sent
            pose = [Pose((0.3, 0.2, 0.5), (1.0, 0.0, 0.0, 0.0))]
            first = await client.solve(views, pose, num_solutions=10, seed=3)
            again = await client.solve(views, pose, num_solutions=10, seed=3)
            return first, again

    first, again = asyncio.run(go())
    assert len(first.results[0].configurations) == 10 and first.results[0].found == 0   # raw samples: not exact
    assert not first.image_cache_hit and again.image_cache_hit and again.image_key == first.image_key
    assert again.results[0].configurations == first.results[0].configurations
    # one JSON access-log line per request, with the stage timings of the solve
    lines = [json.loads(line) for line in srv.log().splitlines() if line.startswith("{")]
    solves = [e for e in lines if e["path"] == "/v1/solve" and e["status"] == 200]
    assert len(solves) >= 2 and all(len(e["request_id"]) == 32 and e["timings_ms"]["total"] > 0 for e in solves)


class _Recording(httpx.HTTPTransport):
    def __init__(self) -> None:
        super().__init__()
        self.bodies: list[dict] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/solve"):
            self.bodies.append(json.loads(request.read()))
        return super().handle_request(request)


def test_client_sends_images_it_sent_before_by_their_key(server, rendered_views):
    """The second solve with the same images sends their image_key instead (and gets the same
    solutions); a key the server no longer knows (409) makes the client send the images again."""
    url, _ = server
    views = {name: data + b"" for name, data in load_views(rendered_views).items()}
    views["left"] = _png(np.full((128, 128, 3), 99, np.uint8))      # a set no other test sent
    pose = [Pose((0.45, 0.1, 0.35), (0.0, 1.0, 0.0, 0.0))]
    transport = _Recording()
    with Client(url, api_key="k3y", transport=transport) as client:
        first = client.solve(views, pose, num_solutions=20, seed=4)
        again = client.solve(views, pose, num_solutions=20, seed=4)
        assert "images" in transport.bodies[0] and "image_key" not in transport.bodies[0]
        assert transport.bodies[1].get("image_key") == first.image_key and "images" not in transport.bodies[1]
        assert again.image_cache_hit and again.results[0].configurations == first.results[0].configurations
        # as if the server had restarted: it answers 409 and the client sends the images
        client._image_keys[next(iter(client._image_keys))] = "f" * 64
        third = client.solve(views, pose, num_solutions=20, seed=4)
        assert transport.bodies[2]["image_key"] == "f" * 64 and "images" in transport.bodies[3]
        assert third.results[0].configurations == first.results[0].configurations
        assert client._image_keys[next(iter(client._image_keys))] == first.image_key
        # a key the server cannot parse as one (as a server from before image_key answers: 422 on it)
        client._image_keys[next(iter(client._image_keys))] = "not-a-key"
        fourth = client.solve(views, pose, num_solutions=20, seed=4)
        assert "images" in transport.bodies[-1] and fourth.results[0].configurations == first.results[0].configurations
    with Client(url, api_key="k3y", transport=transport) as client:   # the scene by its key
        scene = {"obstacles": [{"type": "box", "size": [0.2, 0.2, 0.2], "position": [0.5, 0.3, 0.2]}]}
        first = client.solve(views, pose, num_solutions=20, seed=4, refine=True, verify=True, scene=scene)
        again = client.solve(views, pose, num_solutions=20, seed=4, refine=True, verify=True,
                             scene_key=first.scene_key)
        assert "scene" not in transport.bodies[-1] and transport.bodies[-1]["scene_key"] == first.scene_key
        assert again.results[0].env_collision == first.results[0].env_collision and again.scene_key == first.scene_key
    with Client(url, api_key="k3y", transport=(plain := _Recording()), reuse_images=False) as client:
        client.solve(views, pose, num_solutions=20, seed=4)
        client.solve(views, pose, num_solutions=20, seed=4)
        assert all("images" in b and "image_key" not in b for b in plain.bodies)


def _png(pixels: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="PNG")
    return buf.getvalue()


def test_transport_errors_are_viik_errors():
    with Client(f"http://127.0.0.1:{free_port()}", timeout=1) as client, pytest.raises(ViikError) as info:
        client.model()
    assert info.value.status == 0


def test_planner_example_plans_to_a_service_goal(server, rendered_views):
    from examples.planner.plan import plan

    url, _ = server
    result = plan(url, "env-3", [0.45, 0.1, 0.35, 0.0, 1.0, 0.0, 0.0], goals=20, seconds=10, api_key="k3y",
                  views_dir=rendered_views)
    assert result["goals_found"] > 0
    assert result["solved"] and len(result["path"]) >= 2
    assert np.allclose(result["path"][0], PANDA.ready, atol=1e-9)
