"""Bad, hostile or huge input gets a 4xx in the documented shape, never a 5xx or a wrong 200;
every request's work is bounded (budget, deadline, client gone, load shedding)."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import threading
import time
from dataclasses import replace

import httpx
import numpy as np
import pytest
from PIL import Image
from viik_client import Client, ViikError

from tests.test_service import POSE, body, call
from viik.ik.analytic_ik import feasible_q7
from viik.inference.solutions import PROPOSALS
from viik.inference.solve_options import SolveOptions
from viik.robot import PANDA
from viik.robot.geometry import pose_matrix
from viik.scenes.scene import MAX_MESH_FACES, Scene, load_scene
from viik.service.deps import Gate
from viik.service.errors import ServiceError
from viik.service.settings import Settings, SettingsError, load_settings, unknown_variables


def _png(pixels: np.ndarray, mode: str | None = None, exif_orientation: int | None = None) -> str:
    img = Image.fromarray(pixels) if mode is None else Image.fromarray(pixels).convert(mode)
    buf = io.BytesIO()
    kwargs = {}
    if exif_orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = exif_orientation
        kwargs["exif"] = exif
        img.save(buf, format="JPEG", **kwargs)
    else:
        img.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def _assert_error(r: httpx.Response, status: int, field: str | None = None, error: str | None = None) -> dict:
    assert r.status_code == status, r.text
    data = r.json()
    assert set(data) == {"error", "detail"} and isinstance(data["detail"], list)
    if error is not None:
        assert data["error"] == error
    if field is not None:
        assert any(d["field"].startswith(field) for d in data["detail"]), data
    return data


@pytest.mark.parametrize(("over", "field"), [({"refine": "yes"}, "refine"), ({"num_solutions": "1000"}, "num_solutions"),
                                             ({"verify": 1}, "verify"), ({"seed": 1.5}, "seed")])
def test_no_type_coercion(engine, images, over, field):
    _assert_error(call(engine, "POST", "/v1/solve", json=body(images, **over)), 422, field)


def test_duplicate_keys_and_parts_are_rejected(engine, images):
    raw = json.dumps(body(images))[:-1] + ', "num_solutions": 5}'
    _assert_error(call(engine, "POST", "/v1/solve", content=raw, headers={"content-type": "application/json"}),
                  422, "num_solutions")
    files = [(name, (f"{name}.png", base64.b64decode(data), "image/png")) for name, data in images.items()]
    files.append(("front", ("again.png", base64.b64decode(images["front"]), "image/png")))
    r = call(engine, "POST", "/v1/solve", files=files, data={"request": json.dumps({"poses": [POSE]})})
    _assert_error(r, 422, "front")


def test_duplicate_keys_are_found_past_a_mesh_and_deep_nesting_is_a_clear_error(engine, images):
    """The duplicate-key check reads arrays of numbers as one value each (a mesh's vertices and
    faces): a repeated key beside or after them is still found, brackets inside a string change
    nothing, and a body nested past the parser's depth is a 400, not a 500."""
    mesh = {"type": "mesh", "name": "[1, 2] [[3]]", "vertices": [[0.5, 0.0, 0.3], [0.6, 0.0, 0.3], [0.5, 0.1, 0.3]],
            "faces": [[0, 1, 2]]}
    ok = json.dumps(body(images, scene={"obstacles": [mesh]}))
    assert call(engine, "POST", "/v1/solve", content=ok, headers={"content-type": "application/json"}).status_code == 200
    twice = ok.replace('"faces": [[0, 1, 2]]', '"faces": [[0, 1, 2]], "faces": [[0, 2, 1]]')
    _assert_error(call(engine, "POST", "/v1/solve", content=twice, headers={"content-type": "application/json"}),
                  422, "faces")
    later = ok.replace('"faces": [[0, 1, 2]]}', '"faces": [[0, 1, 2]], "type": "mesh"}')
    _assert_error(call(engine, "POST", "/v1/solve", content=later, headers={"content-type": "application/json"}),
                  422, "type")
    for deep in ('{"a": ' * 50000 + '1' + '}' * 50000, '[' * 100000 + ']' * 100000,
                 '{"poses": ' + '[' * 100000 + ']' * 100000 + '}'):
        r = call(engine, "POST", "/v1/solve", content=deep, headers={"content-type": "application/json"})
        assert 400 <= r.status_code < 500 and r.json()["error"] in ("invalid_json", "invalid_request"), r.text


def test_huge_finite_numbers(engine, images):
    big = {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0.0, "x": 1e200, "y": 1e200, "z": 0.0}}
    r = call(engine, "POST", "/v1/solve", json=body(images, poses=[big], refine=True, verify=True))
    assert r.status_code == 200
    far = {"position": [1e308, 0.0, 0.0], "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}
    _assert_error(call(engine, "POST", "/v1/solve", json=body(images, poses=[far])), 422, "poses.0.position")
    edge = {"position": [999.0, 0.0, 0.0], "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}
    r = call(engine, "POST", "/v1/solve", json=body(images, poses=[edge], refine=True, verify=True))
    res = r.json()["results"][0]
    assert r.status_code == 200 and res["status"] == "unreachable" and np.isfinite(res["position_error_m"]).all()


@pytest.mark.parametrize(("obstacle", "field"), [
    ({"type": "box", "size": [1e100, 1.0, 1.0]}, "scene.obstacles.0.box.size"),
    ({"type": "sphere", "radius": 0.1, "position": [1e9, 0.0, 0.0]}, "scene.obstacles.0.sphere.position"),
    ({"type": "mesh", "vertices": [[0, 0, 0], [2, 0, 0], [0, 2, 0]], "faces": [[0, 1, 2]], "scale": 99.0},
     "scene.obstacles.0.mesh"),
])
def test_scene_limits(engine, images, obstacle, field):
    scene = {"name": "bad", "obstacles": [obstacle]}
    _assert_error(call(engine, "POST", "/v1/solve", json=body(images, scene=scene, verify=True)), 422, field)


def test_mesh_face_limit():
    faces = [[0, 1, 2]] * (MAX_MESH_FACES + 1)
    with pytest.raises(ValueError, match="at most"):
        Scene.model_validate({"obstacles": [{"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                                             "faces": faces}]})


def test_images_are_decoded_exactly_or_rejected(engine, images):
    grey16 = np.full((128, 128), 40000, np.uint16)
    buf = io.BytesIO()
    Image.fromarray(grey16).save(buf, format="PNG")
    sixteen = base64.b64encode(buf.getvalue()).decode()
    _assert_error(call(engine, "POST", "/v1/solve", json=body({**images, "front": sixteen})), 422, "images.front")
    rotated = _png(np.zeros((128, 128, 3), np.uint8), exif_orientation=6)
    _assert_error(call(engine, "POST", "/v1/solve", json=body({**images, "left": rotated})), 422, "images.left")
    palette = _png(np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8), mode="P")
    assert call(engine, "POST", "/v1/solve", json=body({**images, "top": palette})).status_code == 200


def test_base64_text_in_multipart_never_hits_the_json_cache(engine, images):
    assert call(engine, "POST", "/v1/solve", json=body(images)).status_code == 200       # cached as JSON images
    # the same base64 text, now as the bytes of multipart file parts: not a PNG, so a 422, cache or not
    files = [(name, (f"{name}.png", text.encode(), "image/png")) for name, text in images.items()]
    r = call(engine, "POST", "/v1/solve", files=files, data={"request": json.dumps({"poses": [POSE], "num_solutions": 5})})
    _assert_error(r, 422, "images.", "invalid_image")


def test_unknown_routes_and_methods_have_the_error_shape(engine):
    _assert_error(call(engine, "GET", "/nope"), 404, "path", "not_found")
    _assert_error(call(engine, "GET", "/v1/solve"), 405, "method", "method_not_allowed")
    r = call(engine, "POST", "/solve/", json={})
    _assert_error(r, 404, "path")      # no redirect to the slash-less route


def test_host_is_checked(engine):
    r = call(engine, "GET", "/v1/healthz", headers={"host": "evil.example"})
    _assert_error(r, 400, "Host", "bad_host")
    assert call(engine, "GET", "/v1/healthz", settings={"allowed_hosts": "*"},
                headers={"host": "evil.example"}).status_code == 200


def test_budget_and_deadline_limits(engine, images):
    poses = [POSE] * 30
    data = _assert_error(call(engine, "POST", "/v1/solve", json=body(images, poses=poses, num_solutions=1000)),
                         422, "num_solutions", "over_budget")
    assert "30 poses x 1000" in data["detail"][0]["message"]
    _assert_error(call(engine, "POST", "/v1/solve", json=body(images, deadline_ms=10**9)), 422, "deadline_ms")


def test_deadline_and_cancel_stop_at_a_batch_boundary(engine, images):
    r = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=500, collision_free_only=True, refine=True,
                                                     verify=True, scene_id="env-3", deadline_ms=1))
    assert r.status_code == 200 and r.json()["results"][0]["status"] == "deadline"
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    T = pose_matrix(POSE["position"], (0.0, 1.0, 0.0, 0.0))
    gone = threading.Event()
    gone.set()
    t0 = time.perf_counter()
    [res], _ = engine.solve(code, [T], SolveOptions(n=5000, refine=True, verify=True, seed=0, collision_free_only=True,
                                                    cancel=gone))
    assert res.status == "deadline" and len(res.configurations) == 0 and time.perf_counter() - t0 < 1.0


def test_gate_sheds_with_retry_after():
    gate = Gate(in_flight=1, queue=1)
    gate.enter()
    gate.enter()
    with pytest.raises(ServiceError) as info:
        gate.enter()                 # a third request, before its body is read
    gate.leave()
    gate.enter()                     # room again
    assert info.value.status == 503 and info.value.headers["Retry-After"] == "1"

    async def compute_is_serialised():
        order = []

        async def job(name):
            async with gate.admit():
                order.append(f"{name}+")
                await asyncio.sleep(0.01)
                order.append(f"{name}-")

        await asyncio.gather(job("a"), job("b"))
        return order

    assert asyncio.run(compute_is_serialised()) == ["a+", "a-", "b+", "b-"]


def test_sdk_retries_a_shed_request_after_retry_after():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(time.monotonic())
        if len(calls) < 3:
            return httpx.Response(503, json={"error": "overloaded", "detail": []}, headers={"Retry-After": "0"})
        return httpx.Response(200, json={"model_id": "m", "rig": {"views": []}, "robot": {}})

    with Client("http://viik.invalid", transport=httpx.MockTransport(handler)) as client:
        assert client.model().model_id == "m" and len(calls) == 3
    calls.clear()
    with Client("http://viik.invalid", transport=httpx.MockTransport(handler), retries=1) as client, \
            pytest.raises(ViikError) as info:
        client.model()
    assert info.value.status == 503 and len(calls) == 2


def test_settings_fail_in_one_line_and_misspellings_are_reported(monkeypatch):
    with pytest.raises(SettingsError, match=r"^VIIK_API_KEY: .*empty"):
        load_settings(api_key="  ")
    monkeypatch.setenv("VIIK_THREADS", "many")
    with pytest.raises(SettingsError, match=r"^VIIK_THREADS: "):
        load_settings()
    assert unknown_variables({"VIIK_MAX_ROUND": "3", "VIIK_MAX_ROUNDS": "3"}) == ["VIIK_MAX_ROUND"]
    assert Settings(threads=1).host_allowed("[::1]:8000") and not Settings(threads=1).host_allowed("example.com")


def test_a_stalled_body_times_out_with_408(tiny_model_dir, engine):
    """A client that announces more than it sends (or stops sending) gets 408, not a held worker."""
    from viik.service import create_app

    app = create_app(Settings(model_dir=tiny_model_dir, threads=1, log_requests=False, body_timeout_s=0.3,
                              allowed_hosts="testserver"), engine=engine)
    sent = []

    async def go():
        first = True

        async def receive():
            nonlocal first
            if first:
                first = False
                return {"type": "http.request", "body": b'{"poses": [', "more_body": True}
            await asyncio.sleep(3600)      # never sends the rest

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": "/v1/solve", "raw_path": b"/v1/solve", "query_string": b"",
                 "root_path": "", "headers": [(b"host", b"testserver"), (b"content-type", b"application/json"),
                                              (b"content-length", b"100000")],
                 "client": ("127.0.0.1", 1), "server": ("testserver", 80)}
        await asyncio.wait_for(app(scope, receive, send), 5)

    t0 = time.perf_counter()
    asyncio.run(go())
    start = next(m for m in sent if m["type"] == "http.response.start")
    payload = json.loads(b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body"))
    assert start["status"] == 408 and payload["error"] == "body_timeout" and time.perf_counter() - t0 < 3


def test_checker_cache_is_bounded_by_weight(monkeypatch):
    from viik.inference import verify
    from viik.inference.lru import WeightedLRU

    monkeypatch.setattr(verify, "_cache", WeightedLRU(verify.CHECKER_CACHE_ENTRIES, 25_000))
    mesh = {"type": "mesh", "vertices": [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], "faces": [[0, 1, 2]] * 5_000}
    scenes = [Scene.model_validate({"name": f"s{i}", "obstacles": [dict(mesh, position=[0.5 + i * 0.01, 0, 0])]})
              for i in range(12)]
    for scene in scenes:
        verify.checker_for(scene, PANDA)
    assert verify._cache.weight <= 25_000
    assert len(verify._cache) <= 5 and verify.checker_for(scenes[-1], PANDA) is verify.checker_for(scenes[-1], PANDA)


def test_serve_with_a_bad_setting_exits_with_one_line():
    import os
    import subprocess
    import sys

    env = {**os.environ, "VIIK_THREADS": "many", "VIIK_THREDS": "2"}
    r = subprocess.run([sys.executable, "-m", "viik.cli", "serve", "--port", "1"], env=env, capture_output=True,
                       text=True, timeout=60)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode != 0 and lines == [lines[-1]] and lines[-1].startswith("error: VIIK_THREADS: ")


def test_map_mode_deadline_bounds_a_request_of_many_poses(engine, images):
    """64 poses x 2000 verified goals in env-5 would take seconds: with a 300 ms deadline the
    answer comes within it plus one batch, every pose marked ``deadline`` or ``ok``."""
    from viik.collision import free_configurations
    from viik.robot import PANDA

    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    targets = list(PANDA.tcp_transform(free_configurations(load_scene("env-5"), 64, 9, robot=PANDA)))
    t0 = time.perf_counter()
    results, _ = engine.solve(code, targets, SolveOptions(n=2000, refine=True, verify=True, scene=load_scene("env-5"),
                                                          seed=0, collision_free_only=True,
                                                          deadline=time.monotonic() + 0.3))
    assert time.perf_counter() - t0 < 0.3 + 0.5
    assert {r.status for r in results} <= {"deadline", "ok"} and "deadline" in {r.status for r in results}
    assert all(r.valid.all() for r in results if len(r.configurations))


def test_map_mode_deadline_reaches_every_closed_form_task_of_one_pose(engine, images, monkeypatch):
    """One pose, map mode: every closed-form task (the probe here, the chunks in the workers)
    is given the request's deadline, so none runs on past it (each stops between its stages:
    tests/test_check_pool.py); a slab through the robot's base blocks every solution, and the
    request ends ``deadline`` or ``partial``, with nothing returned as valid."""
    from viik.robot import PANDA
    from viik.scenes import Scene

    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    slab = Scene(obstacles=[{"type": "box", "size": [2.0, 2.0, 0.06], "position": [0.0, 0.0, 0.33]}])
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    T[0, 3] += 1e-9                     # a target new to the engine's caches
    seen = []
    submit = engine.checks.submit_uniform

    def spy(*args, **kwargs):
        seen.append(kwargs.get("deadline", args[9] if len(args) > 9 else None))
        return submit(*args, **kwargs)

    monkeypatch.setattr(engine.checks, "submit_uniform", spy)
    deadline = time.monotonic() + 0.05
    [res], _ = engine.solve(code, [T], SolveOptions(n=2000, refine=True, verify=True, scene=slab, seed=0,
                                                    collision_free_only=True, deadline=deadline))
    assert len(seen) >= 2 and all(d == deadline for d in seen), seen
    assert res.status in ("deadline", "partial") and res.found == 0 and not res.valid.any()


def test_map_mode_stops_at_once_where_no_solution_is_inside_the_margin(engine, images):
    """A target whose whole solution set lies within 0.4 rad of some joint limit: map mode with
    that margin draws nothing for it (the sweep's cells inside the margin are empty) instead of
    spending its rounds, and says partial."""
    from viik.ik.analytic_ik import feasible_q7
    from viik.robot import PANDA

    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    margin = 0.4
    for q in PANDA.sample_configurations(400, 17):
        T = PANDA.tcp_transform(q[None])[0]
        _, solutions, valid = feasible_q7(T)
        inside = ((solutions >= PANDA.lower + margin) & (solutions <= PANDA.upper - margin)).all(-1)
        if valid.any() and not (valid & inside).any():
            break
    else:
        pytest.fail("no target without solutions inside the margin among 400")
    t0 = time.perf_counter()
    [res], _ = engine.solve(code, [T], SolveOptions(n=500, refine=True, verify=True, scene=load_scene("env-1"), seed=0,
                                                    collision_free_only=True, joint_limit_margin=margin))
    assert res.status == "partial" and res.found == 0 and res.drawn == 0
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("adaptive", [True, False])
def test_map_mode_recovers_from_misleading_guidance(engine, images, monkeypatch, adaptive):
    """Guidance that avoids the only free cells (every weight but the floors inverted) costs
    checks, never goals. With the cells re-weighted by the exact checks (the default), the
    draws follow what the checks find, not the prediction: fewer of them than uniform draws
    would need. Without (the policy's ``adaptive_cells`` off), map mode sees the guided pool far less often
    free than the probe's uniform draws and goes back to them."""
    import viik.inference.engine as engine_module
    from viik.collision import CollisionChecker

    scene = load_scene("env-1")
    checker = CollisionChecker(scene, robot=PANDA)
    T, solutions, valid = _target_with_colliding_stretches(scene, checker)
    real = engine_module.Engine._guided_cells

    def misleading(self, code, T, timings, **kwargs):
        first, last, branch, _ = real(self, code, T, timings, **kwargs)
        _, solutions, _ = feasible_q7(T)
        # every sweep point of a cell checked: weight only the cells with no free point at all
        free = np.array([checker.free(solutions[a:b + 1, k]).any() for a, b, k in zip(first, last, branch)])
        assert free.any() and (~free).any()
        return first, last, branch, np.where(free, 1e-9, 1.0)

    monkeypatch.setattr(engine_module.Engine, "_guided_cells", misleading)
    monkeypatch.setattr(engine, "policy", replace(engine.policy, adaptive_cells=adaptive))
    monkeypatch.setattr(engine, "policy", replace(engine.policy, probe_all_free=1.01))
    monkeypatch.setattr(engine, "policy", replace(engine.policy, flow_try_rate=0.0))       # no flow to fall back on
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    [res], _ = engine.solve(code, [T], SolveOptions(n=300, refine=True, verify=True, scene=scene, seed=0,
                                                    collision_free_only=True))
    assert res.status == "ok" and res.valid.all()
    kinds = [PROPOSALS[k] for k in res.proposal]
    if adaptive:
        # measured: 405 draws for a set 62 % free (uniform draws: about 480); 6581 without
        uniform_need = 300 / checker.free(solutions[valid][::5]).mean()
        assert res.drawn < uniform_need, (res.drawn, uniform_need)
    else:
        assert kinds.count("uniform_q7") > engine.policy.probe_size, "uniform draws beyond the probe's"


def test_map_mode_returns_no_configuration_twice(engine, images, monkeypatch):
    """Two closed-form draws can be the same configuration (a narrow band's grid point, where
    every jitter leaves the band). Drawn here as every solution twice: map mode keeps one of
    each, still finds every goal, and no two returned configurations are equal."""
    import viik.ik.analytic_ik as analytic_ik
    from viik.collision import free_configurations
    from viik.robot import PANDA

    real = analytic_ik.cell_solutions

    def twice(T, m, rng, *cells, return_cells=False):
        q, cell = real(T, (m + 1) // 2, rng, *cells, return_cells=True)
        q, cell = np.repeat(q, 2, axis=0)[:m], np.repeat(cell, 2)[:m]
        return (q, cell) if return_cells else q

    monkeypatch.setattr(analytic_ik, "cell_solutions", twice)
    scene = load_scene("env-1")
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    T = PANDA.tcp_transform(free_configurations(scene, 1, 3, robot=PANDA))[0]
    [res], _ = engine.solve(code, [T], SolveOptions(n=200, refine=True, verify=True, scene=scene, seed=0,
                                                    collision_free_only=True))
    assert res.status == "ok" and res.valid.all()
    assert len(np.unique(res.configurations, axis=0)) == len(res.configurations) == 200


def test_map_mode_checks_only_what_the_need_takes(engine, monkeypatch):
    """Closed-form tasks are checked only until their need is met: a nearly free target's 10
    goals cost one probe of about 19 checks, not 64; 300 goals cost at most the probe and one
    chunk (drawn generously, checked to the need: no third task); a partly free target still gets
    every goal exact and verified free."""
    import viik.inference.engine as engine_module
    from viik.collision import CollisionChecker, free_configurations
    from viik.robot import PANDA

    scene = load_scene("env-1")
    checker = CollisionChecker(scene, robot=PANDA)
    shares = []
    for T in PANDA.tcp_transform(free_configurations(scene, 60, 4, robot=PANDA)):
        _, solutions, valid = feasible_q7(T)
        shares.append((checker.free(solutions[valid][::3]).mean(), T))
    free_T = max(shares, key=lambda s: s[0])[1]
    partly_T = next(T for share, T in shares if 0.2 < share < 0.6)
    tasks = []
    real = engine_module.Engine._uniform

    def spy(self, code, T, m, *args, **kwargs):
        pending = real(self, code, T, m, *args, **kwargs)
        tasks.append((m, pending.result().checked, kwargs.get("want")))
        return pending

    monkeypatch.setattr(engine_module.Engine, "_uniform", spy)
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    for T, n in ((free_T, 10), (free_T, 300), (partly_T, 300)):
        tasks.clear()
        [res], _ = engine.solve(code, [T], SolveOptions(n=n, refine=True, verify=True, scene=scene, seed=0,
                                                        collision_free_only=True))
        assert res.status == "ok" and res.found == n and res.valid.all()
        labels = checker.check(res.configurations)
        assert not labels.self_collision.any() and not labels.env_collision.any()
        assert res.position_error_m.max() <= 1e-3
        assert all(want is not None for _, _, want in tasks)
        if T is free_T and n == 10:
            assert len(tasks) == 1 and tasks[0][1] < engine.policy.probe_size, tasks
        elif T is free_T:
            # the probe and one chunk
            assert len(tasks) <= 2 and tasks[-1][1] < tasks[-1][0], tasks


def test_map_mode_survives_a_field_that_predicts_every_cell_free(engine, monkeypatch):
    """A field that calls a partly free target all free leaves the guided pool uniform: that
    costs checks, never goals. Every goal still comes back exact and verified free."""
    import viik.inference.engine as engine_module
    from viik.collision import CollisionChecker

    scene = load_scene("env-1")
    checker = CollisionChecker(scene, robot=PANDA)
    T, solutions, valid = _target_with_colliding_stretches(scene, checker)
    monkeypatch.setattr(engine_module.Engine, "_field_free_at", lambda self, code, q: np.ones(len(q)))
    monkeypatch.setattr(engine_module.Engine, "_self_free_proven", lambda self, q: np.ones(len(q), bool))
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    [res], _ = engine.solve(code, [T], SolveOptions(n=300, refine=True, verify=True, scene=scene, seed=0,
                                                    collision_free_only=True))
    assert res.status == "ok" and res.found == 300 and res.valid.all()
    labels = checker.check(res.configurations)
    assert not labels.self_collision.any() and not labels.env_collision.any()
    assert res.position_error_m.max() <= 1e-3


def _target_with_colliding_stretches(scene, checker):
    """(T, sweep solutions, valid) of the first of ``scene``'s free-configuration TCP targets
    (seed 4) whose solution set (every fifth sweep point) is 20-70 % free."""
    from viik.collision import free_configurations
    from viik.ik.analytic_ik import feasible_q7
    from viik.robot import PANDA

    for T in PANDA.tcp_transform(free_configurations(scene, 40, 4, robot=PANDA)):
        _, solutions, valid = feasible_q7(T)
        if 0.2 < checker.free(solutions[valid][::5]).mean() < 0.7:
            return T, solutions, valid
    raise AssertionError("no target with colliding stretches")


def test_map_mode_reads_every_worker_result_it_starts(tiny_model_dir, monkeypatch):
    """The guided pool's self screen of the cell centres goes to the workers (here every centre:
    none proven self-free by the cheap stages); every task's result is read, so that no worker
    is left holding a result nobody reads (its next task would wait for that), with or without
    a guided pool."""
    import viik.inference.engine as engine_module
    import viik.inference.worker_process as worker_process
    from viik.collision import CollisionChecker
    from viik.inference import Engine

    scene = load_scene("env-1")
    checker = CollisionChecker(scene, robot=PANDA)
    T, _, _ = _target_with_colliding_stretches(scene, checker)
    engine = Engine(tiny_model_dir, threads=1, cache_size=8, check_processes=2)
    engine.warm_up()
    monkeypatch.setattr(engine_module.Engine, "_self_free_proven", lambda self, q: np.zeros(len(q), bool))
    guided, queued = [], []
    real_guided = engine_module.Engine._guided_cells

    def guide(self, code, T, timings, **kwargs):
        out = real_guided(self, code, T, timings, **kwargs)
        guided.append(out)
        return out

    real_submit = worker_process.WorkerProcess.submit

    def submit(self, function, args):
        task = real_submit(self, function, args)
        queued.append(self.busy is not task)      # behind a task whose result nobody read yet
        return task

    monkeypatch.setattr(engine_module.Engine, "_guided_cells", guide)
    monkeypatch.setattr(worker_process.WorkerProcess, "submit", submit)
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    workers = engine.checks._pool()
    for all_free in (False, True):
        guided.clear()
        queued.clear()
        monkeypatch.setattr(engine, "policy", replace(engine.policy, probe_all_free=0.0 if all_free else 1.01))
        [res], _ = engine.solve(code, [T], SolveOptions(n=300, refine=True, verify=True, scene=scene, seed=0,
                                                        collision_free_only=True))
        assert res.status == "ok" and res.found == 300 and res.valid.all()
        labels = checker.check(res.configurations)
        assert not labels.self_collision.any() and not labels.env_collision.any()
        assert all(w.busy is None and not w.waiting for w in workers), "every worker's result read"
        assert queued and not any(queued), "every task went to its worker at once"
        assert (guided == []) if all_free else (len(guided) > 0 and guided[0] is not None), guided
