"""The service in-process (httpx ASGI transport): happy paths, every bad-input case, cache."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import time
from dataclasses import replace

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.test_robot import reference_tcp
from viik.inference.engine import Engine, pose_matrix
from viik.inference.solve_options import SolveOptions
from viik.inference.verify import verify_configurations
from viik.robot import PANDA
from viik.robot.geometry import pose_errors
from viik.scenes import load_scene
from viik.service import Settings, create_app

POSE = {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0.0, "x": 1.0, "y": 0.0, "z": 0.0}}


def _client(engine, client_address=("127.0.0.1", 123), **settings):
    settings = {"allowed_hosts": "testserver", **settings}
    app = create_app(Settings(model_dir=engine.model_dir, threads=1, log_requests=False, **settings), engine=engine)
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app, client=client_address), base_url="http://testserver")


def call(engine, method, path, settings=None, client_address=("127.0.0.1", 123), **kwargs) -> httpx.Response:
    async def go():
        async with _client(engine, client_address, **(settings or {})) as client:
            return await client.request(method, path, **kwargs)

    return asyncio.run(go())


def body(images, **over):
    return {"images": images, "poses": [POSE], "num_solutions": 50, "seed": 1, **over}


def test_health_ready_model_metrics(engine):
    assert call(engine, "GET", "/healthz").json() == {"status": "alive"}
    assert call(engine, "GET", "/readyz").json()["status"] == "ready"
    card = call(engine, "GET", "/v1/model").json()
    assert card["model_id"] == "tiny-test-model" and [v["name"] for v in card["rig"]["views"]] == ["front", "left",
                                                                                                   "right", "top"]
    text = call(engine, "GET", "/metrics").text
    assert "viik_requests_total" in text and "viik_image_cache_hits_total" in text


def test_solve_shapes_timings_and_request_id(engine, images):
    r = call(engine, "POST", "/solve", json=body(images, num_solutions=120), headers={"X-Request-ID": "abc-1"})
    assert r.status_code == 200, r.text
    assert r.headers["x-request-id"] == "abc-1"
    data = r.json()
    assert data["model"] == "tiny-test-model"
    res = data["results"][0]
    assert np.asarray(res["configurations"]).shape == (120, 7)
    assert len(res["self_collision_score"]) == len(res["env_collision_score"]) == 120
    # raw flow samples of a random tiny model are not exact solutions: none is valid
    assert len(res["valid"]) == 120 and res["requested"] == 120 and res["found"] == sum(res["valid"]) == 0
    assert res["status"] == "partial" and "env_collision" not in res and "position_error_m" not in res
    # exact self-collision for every returned configuration, even without refine or verify
    assert len(res["self_collision"]) == 120 and all(isinstance(v, bool) for v in res["self_collision"])
    assert len(res["env_collision_probability"]) == len(res["flow_env_collision_score"]) == 120
    assert set(data["timings_ms"]) == {"decode", "encode", "sample", "refine", "score", "verify", "total"}
    assert call(engine, "POST", "/solve", json=body(images)).headers["x-request-id"]


def test_seed_makes_results_reproducible(engine, images):
    a = call(engine, "POST", "/solve", json=body(images)).json()["results"][0]["configurations"]
    b = call(engine, "POST", "/solve", json=body(images)).json()["results"][0]["configurations"]
    c = call(engine, "POST", "/solve", json=body(images, seed=2)).json()["results"][0]["configurations"]
    assert a == b and a != c


def test_image_cache_is_hit_on_the_second_request(engine, images):
    engine.cache = type(engine.cache)(8)
    first = call(engine, "POST", "/solve", json=body(images)).json()
    second = call(engine, "POST", "/solve", json=body(images)).json()
    assert first["image_cache_hit"] is False and second["image_cache_hit"] is True


def test_image_key_stands_for_the_images_until_they_are_evicted(engine, images):
    """A response names its images; that key in place of the images gives the same solutions
    (JSON and multipart), and once the cache has dropped them a clear 409 asks for the images."""
    engine.cache = type(engine.cache)(1)
    first = call(engine, "POST", "/solve", json=body(images)).json()
    key = first["image_key"]
    assert len(key) == 64
    by_key = call(engine, "POST", "/solve", json={k: v for k, v in body(images, image_key=key).items()
                                                  if k != "images"})
    assert by_key.status_code == 200, by_key.text
    assert by_key.json()["image_cache_hit"] is True and by_key.json()["image_key"] == key
    assert by_key.json()["results"][0]["configurations"] == first["results"][0]["configurations"]
    options = json.dumps({k: v for k, v in body(images, image_key=key).items() if k != "images"})
    multipart = call(engine, "POST", "/solve", files={"request": (None, options)})
    assert multipart.status_code == 200, multipart.text
    assert multipart.json()["results"][0]["configurations"] == first["results"][0]["configurations"]
    # other images take the one cache slot: the key is no longer known
    other = {name: _png(colour=(200, 30, 30)) for name in images}
    assert call(engine, "POST", "/solve", json=body(other)).status_code == 200
    gone = call(engine, "POST", "/solve", json={k: v for k, v in body(images, image_key=key).items() if k != "images"})
    assert gone.status_code == 409 and gone.json()["error"] == "image_key_unknown"
    assert gone.json()["detail"][0]["field"] == "image_key" and "send the images" in gone.json()["detail"][0]["message"]


def test_scene_key_stands_for_the_scene_it_names(engine, images):
    """A response names its scene; that key in place of the scene gives the same goals; a key
    this server does not have is a clear 409; a scene and a key together are refused."""
    scene = load_scene("env-1").model_dump(mode="json")
    request = body(images, num_solutions=30, collision_free_only=True, refine=True, verify=True)
    by_scene = call(engine, "POST", "/solve", json={**request, "scene": scene}).json()
    key = by_scene["scene_key"]
    assert len(key) == 64
    assert call(engine, "POST", "/solve", json={**request, "scene_id": "env-1"}).json()["scene_key"] == key
    assert call(engine, "POST", "/solve", json=body(images)).json()["scene_key"] is None
    by_key = call(engine, "POST", "/solve", json={**request, "scene_key": key})
    assert by_key.status_code == 200, by_key.text
    assert by_key.json()["results"][0]["configurations"] == by_scene["results"][0]["configurations"]
    assert by_key.json()["results"][0]["env_collision"] == by_scene["results"][0]["env_collision"]
    unknown = call(engine, "POST", "/solve", json={**request, "scene_key": "e" * 64})
    assert unknown.status_code == 409 and unknown.json()["error"] == "scene_key_unknown"
    assert unknown.json()["detail"][0]["field"] == "scene_key"
    both = call(engine, "POST", "/solve", json={**request, "scene_key": key, "scene_id": "env-1"})
    assert both.status_code == 422 and "scene_id and scene_key" in both.text


@pytest.mark.parametrize("request_body, message", [
    (lambda images, key: body(images, image_key=key), "not both"),
    (lambda images, key: {k: v for k, v in body(images).items() if k != "images"}, "either images or image_key"),
    (lambda images, key: {k: v for k, v in body(images, image_key="xyz").items() if k != "images"}, "image_key"),
])
def test_images_and_image_key_are_one_or_the_other(engine, images, request_body, message):
    key = call(engine, "POST", "/solve", json=body(images)).json()["image_key"]
    r = call(engine, "POST", "/solve", json=request_body(images, key))
    assert r.status_code == 422, r.text
    assert message in json.dumps(r.json()["detail"])


def test_multipart_with_image_parts_and_an_image_key_is_refused(engine, images):
    key = call(engine, "POST", "/solve", json=body(images)).json()["image_key"]
    files = {name: (f"{name}.png", base64.b64decode(data), "image/png") for name, data in images.items()}
    options = json.dumps({k: v for k, v in body(images, image_key=key).items() if k != "images"})
    r = call(engine, "POST", "/solve", files=files, data={"request": options})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "image_key"


def test_fields_leave_out_what_the_request_does_not_want_and_change_no_goal(engine, images, monkeypatch):
    """``fields`` names the per-result fields returned besides the always-returned ones; in map
    mode leaving the scores out skips scoring the closed-form goals and changes none of them."""
    from viik.inference.check_pool import CheckPool
    from viik.service.schemas import ALWAYS_RETURNED, RESULT_FIELDS
    from viik.vision.env_score import FieldScorer

    request = body(images, num_solutions=40, collision_free_only=True, refine=True, verify=True, scene_id="env-1")
    scored_here = []
    one_pose = FieldScorer.scores_at_one_pose
    monkeypatch.setattr(FieldScorer, "scores_at_one_pose", lambda self, *a: scored_here.append(1) or one_pose(self, *a))
    targets_scored = []
    target_score = type(engine).target_score
    monkeypatch.setattr(engine, "target_score", lambda *a: targets_scored.append(1) or target_score(engine, *a))
    monkeypatch.setattr(engine, "checks", CheckPool(processes=1))      # the closed-form pool in this process
    full = call(engine, "POST", "/solve", json=request).json()["results"][0]
    assert set(RESULT_FIELDS) - {"distance_to_seed"} <= set(full)
    assert {"uniform_q7", "guided_q7"} & set(full["proposal"]) and scored_here
    assert targets_scored and full["target_env_score"] is not None
    scored_here.clear()
    targets_scored.clear()
    lean = call(engine, "POST", "/solve", json={**request, "fields": []}).json()["results"][0]
    assert set(lean) == set(ALWAYS_RETURNED) and not scored_here and not targets_scored
    assert lean["configurations"] == full["configurations"] and lean["valid"] == full["valid"] and lean["found"] == 40
    some = call(engine, "POST", "/solve", json={**request, "fields": ["proposal", "env_collision"]}).json()["results"][0]
    assert set(some) == set(ALWAYS_RETURNED) | {"proposal", "env_collision"}
    assert some["proposal"] == full["proposal"] and some["env_collision"] == full["env_collision"]
    scored = call(engine, "POST", "/solve", json={**request, "fields": ["env_collision_score"]}).json()["results"][0]
    assert scored["env_collision_score"] == full["env_collision_score"]


@pytest.mark.parametrize("fields, message", [(["configuration"], "fields.0"), (["proposal", "proposal"], "twice"),
                                             ("proposal", "fields")])
def test_bad_fields_are_named(engine, images, fields, message):
    r = call(engine, "POST", "/solve", json=body(images, fields=fields))
    assert r.status_code == 422 and message in json.dumps(r.json()["detail"])


def test_refined_solutions_are_within_1mm_by_independent_fk(engine, images):
    r = call(engine, "POST", "/solve", json=body(images, num_solutions=200, refine=True)).json()["results"][0]
    q = np.asarray(r["configurations"])
    target = np.eye(4)
    target[:3, :3] = np.diag([1.0, -1.0, -1.0])  # w=0, x=1: 180 deg about x
    target[:3, 3] = POSE["position"]
    reported = np.asarray(r["position_error_m"])
    fk = np.array([np.linalg.norm(reference_tcp(qi)[:3, 3] - target[:3, 3]) for qi in q])
    within = reported <= 1e-3
    assert within.mean() > 0.9
    assert (fk[within] <= 1e-3).all()
    np.testing.assert_allclose(fk, reported, atol=1e-6)


def test_verify_with_scene_id_and_inline_scene(engine, images):
    r = call(engine, "POST", "/solve", json=body(images, refine=True, verify=True, scene_id="env-3")).json()
    res = r["results"][0]
    assert len(res["self_collision"]) == 50 and len(res["env_collision"]) == 50
    inline = load_scene("env-3").model_dump(mode="json")
    r2 = call(engine, "POST", "/solve", json=body(images, refine=True, verify=True, scene=inline)).json()
    assert r2["results"][0]["env_collision"] == res["env_collision"]
    no_scene = call(engine, "POST", "/solve", json=body(images, verify=True)).json()["results"][0]
    assert no_scene["env_collision"] is None and len(no_scene["self_collision"]) == 50


def test_verify_flags_planted_colliding_configurations():
    ready = PANDA.ready
    folded = np.array([0.0, 0.2, 0.0, -3.0, 0.0, 0.2, 0.0])          # hand in the base: self-collision
    into_table = np.array([0.0, 1.7, 0.0, -0.1, 0.0, 1.5, 0.0])       # arm through the table top
    target = reference_tcp(ready)
    v = verify_configurations(np.stack([ready, folded, into_table]), target, load_scene("env-1"), robot=PANDA)
    assert v.self_collision.tolist() == [False, True, False]
    assert v.env_collision[2] and not v.env_collision[0]
    assert v.position_error_m[0] < 1e-6 and v.position_error_m[1] > 0.1


def test_collision_free_only_returns_only_free_solutions(engine, images):
    r = call(engine, "POST", "/solve", json=body(images, num_solutions=30, collision_free_only=True, refine=True,
                                                  verify=True, scene_id="env-3")).json()["results"][0]
    assert r["requested"] == 30 and 0 < r["found"] <= 30
    assert not any(r["self_collision"]) and not any(r["env_collision"])
    # with a scene the exact checks decide: the scores only order the flow's candidates
    proposal = r["proposal"]
    assert len(proposal) == len(r["configurations"]) and set(proposal) <= {"flow", "uniform_q7", "guided_q7"}
    flow = [e for e, p in zip(r["env_collision_score"], proposal) if p == "flow"]
    assert flow == sorted(flow)
    for i, p in enumerate(proposal):   # no raw flow sample: the exact (free) label in the flag fields
        if p != "flow":
            assert r["self_collision_score"][i] == -1 and r["flow_env_collision_score"][i] == -1
    assert all(r["valid"]) and max(r["position_error_m"]) <= 1e-3


def test_collision_free_only_without_scene_uses_scores_and_exact_self(engine, images):
    r = call(engine, "POST", "/solve", json=body(images, num_solutions=30, collision_free_only=True,
                                                  refine=True)).json()["results"][0]
    assert not any(r["self_collision"]) and all(s < 0 for s in r["env_collision_score"])


def test_multiple_poses_in_order(engine, images):
    other = {"position": [0.3, -0.2, 0.5], "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}
    r = call(engine, "POST", "/solve", json=body(images, poses=[POSE, other], refine=True)).json()
    assert len(r["results"]) == 2
    q = np.asarray(r["results"][1]["configurations"])
    ok = np.asarray(r["results"][1]["position_error_m"]) < 1e-3
    errs = [np.linalg.norm(reference_tcp(qi)[:3, 3] - other["position"]) for qi in q[ok]]
    assert ok.any() and max(errs) < 1e-3


def test_multipart_form_matches_json(engine, images, rendered_views):
    files = {name: (f"{name}.png", base64.b64decode(data), "image/png") for name, data in images.items()}
    options = json.dumps({k: v for k, v in body(images).items() if k != "images"})
    r = call(engine, "POST", "/solve", files=files, data={"request": options})
    assert r.status_code == 200, r.text
    j = call(engine, "POST", "/solve", json=body(images)).json()
    assert r.json()["results"][0]["configurations"] == j["results"][0]["configurations"]


def _png(size=(128, 128), colour=(10, 20, 30)) -> str:
    buf = io.BytesIO()
    Image.new("RGB", size, colour).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def _bomb() -> str:
    # A tiny PNG whose header declares 30000 x 30000 pixels.
    buf = io.BytesIO()
    Image.new("1", (30000, 30000)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


@pytest.mark.parametrize(
    "mutate, status, field",
    [
        (lambda b: b.update(poses=[]), 422, "poses"),
        (lambda b: b.update(poses=[POSE] * 65), 422, "poses"),
        (lambda b: b.update(num_solutions=0), 422, "num_solutions"),
        (lambda b: b.update(num_solutions=10001), 422, "num_solutions"),
        (lambda b: b["poses"][0].update(orientation={"w": 0, "x": 0, "y": 0, "z": 0}), 422, "poses.0.orientation"),
        (lambda b: b["poses"][0].update(position=[0.1, "nan", 0.2]), 422, "poses.0.position"),
        (lambda b: b.update(scene_id="env-99"), 422, "scene_id"),
        (lambda b: b.update(scene={"obstacles": [{"type": "box", "size": [-1, 1, 1]}]}), 422, "scene.obstacles.0"),
        (lambda b: b.update(colour="red"), 422, "colour"),
        (lambda b: b["images"].pop("top"), 422, "images"),
        (lambda b: b["images"].update(side=b["images"]["top"]), 422, "images"),
        (lambda b: b["images"].update(front="###not-base64###"), 422, "images.front"),
        (lambda b: b["images"].update(front=base64.b64encode(b"not an image at all").decode()), 422, "images.front"),
        (lambda b: b["images"].update(front=_png((64, 64))), 422, "images.front"),
        (lambda b: b["images"].update(front=_bomb()), 422, "images.front"),
    ],
)
def test_bad_input_is_a_4xx_naming_the_field(engine, images, mutate, status, field):
    b = json.loads(json.dumps(body(images)))
    mutate(b)
    r = call(engine, "POST", "/solve", content=json.dumps(b).replace('"nan"', "NaN"),
             headers={"Content-Type": "application/json"})
    assert r.status_code == status, r.text
    data = r.json()
    assert any(d["field"].startswith(field) for d in data["detail"]), data


def test_non_unit_quaternion_is_normalised(engine, images):
    b = body(images, refine=True)
    b["poses"] = [{"position": POSE["position"], "orientation": {"w": 0.0, "x": 3.0, "y": 0.0, "z": 0.0}}]
    a = call(engine, "POST", "/solve", json=b).json()["results"][0]
    ref = call(engine, "POST", "/solve", json=body(images, refine=True)).json()["results"][0]
    assert a["configurations"] == ref["configurations"]


def test_invalid_json_unsupported_type_body_limit_and_api_key(engine, images):
    r = call(engine, "POST", "/solve", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and r.json()["error"] == "invalid_json"
    r = call(engine, "POST", "/solve", content=b"x", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415
    big = json.dumps(body(images)).encode()
    r = call(engine, "POST", "/solve", content=big, headers={"Content-Type": "application/json"},
             settings={"max_body_bytes": 2048})
    assert r.status_code == 413
    secured = {"api_key": "s3cret"}
    assert call(engine, "POST", "/solve", json=body(images), settings=secured).status_code == 401
    assert call(engine, "POST", "/solve", json=body(images), settings=secured,
                headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert call(engine, "POST", "/solve", json=body(images), settings=secured,
                headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert call(engine, "GET", "/healthz", settings=secured).status_code == 200


def test_multipart_without_request_part_is_named(engine, images):
    files = {"front": ("front.png", base64.b64decode(images["front"]), "image/png")}
    r = call(engine, "POST", "/solve", files=files)
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "request"


def test_model_hash_mismatch_is_refused(tiny_model_dir, tmp_path):
    import shutil

    from viik.inference.model_card import ModelCardError

    copy = tmp_path / "m"
    shutil.copytree(tiny_model_dir, copy)
    with open(copy / "sampler.onnx", "ab") as f:
        f.write(b"tampered")
    with pytest.raises(ModelCardError, match="sha256"):
        Engine(copy)


@pytest.mark.parametrize("threads", [1, 2])
def test_onnxruntime_threads_follow_the_setting(tiny_model_dir, threads):
    engine = Engine(tiny_model_dir, threads=threads)
    for session in (engine._encoder, engine._sampler):
        options = session.get_session_options()
        assert options.intra_op_num_threads == threads and options.inter_op_num_threads == 1


def test_temperature_controls_the_spread(engine, images):
    def spread(t):
        r = call(engine, "POST", "/solve", json=body(images, num_solutions=200, temperature=t)).json()
        return np.asarray(r["results"][0]["self_collision_score"]).std()

    assert spread(0.05) < spread(1.5)
    assert call(engine, "POST", "/solve", json=body(images, temperature=0)).status_code == 422


def test_collision_free_only_gives_up_at_once_on_an_unreachable_pose(engine, images):
    far = {"position": [3.0, 0.0, 0.5], "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}
    r = call(engine, "POST", "/solve", json=body(images, poses=[far], num_solutions=50, collision_free_only=True,
                                                  refine=True)).json()
    assert r["results"][0]["found"] == 0 and r["results"][0]["status"] == "unreachable"
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    T_far = pose_matrix(far["position"], (1.0, 0.0, 0.0, 0.0))
    [result], timings = engine.solve(code, [T_far], SolveOptions(n=50, refine=True, verify=False, seed=0,
                                                                 collision_free_only=True))
    # proved unreachable by the closed form's sweep before any sampling: no round at all
    assert len(result.configurations) == 0 and result.drawn == 0 and result.status == "unreachable"
    assert timings["sample"] == timings["refine"] == 0
    # without collision_free_only the samples come back, all invalid, and none is refined
    [result], timings = engine.solve(code, [T_far], SolveOptions(n=50, refine=True, verify=True, seed=0))
    assert len(result.configurations) == 50 and not result.valid.any() and result.status == "unreachable"
    assert timings["refine"] == 0 and (result.position_error_m > 1.0).all()


def test_a_small_map_mode_need_draws_directly_and_still_finds_an_unreachable_pose_at_once(engine, monkeypatch):
    """Map mode with a need the probe alone meets (<= the policy's ``probe_size``) draws q7 directly, with no
    sweep first; every goal is exact and free; an unreachable target still ends at once as
    unreachable (the sweep behind the direct draws finds nothing), not after every round."""
    import viik.ik.analytic_ik as closed_form
    PROBE_SIZE = engine.policy.probe_size

    scene = load_scene("env-1")
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    closed_form.clear_caches()
    sweeps = []
    sweep = closed_form._sweep
    monkeypatch.setattr(closed_form, "_sweep", lambda *a: sweeps.append(1) or sweep(*a))
    [result], _ = engine.solve(code, [T], SolveOptions(n=10, refine=True, verify=True, scene=scene, seed=3,
                                                       collision_free_only=True))
    assert result.status == "ok" and result.found == 10 and not sweeps
    verdict = verify_configurations(result.configurations, T, scene, robot=PANDA)
    assert (verdict.position_error_m < 1e-3).all() and not verdict.self_collision.any()
    assert not verdict.env_collision.any()
    far = pose_matrix([3.0, 0.0, 0.5], (1.0, 0.0, 0.0, 0.0))
    [lost], _ = engine.solve(code, [far], SolveOptions(n=PROBE_SIZE, refine=True, verify=True, scene=scene, seed=3,
                                                       collision_free_only=True))
    assert lost.status == "unreachable" and lost.found == 0 and len(lost.configurations) == 0
    assert lost.drawn == 0 and len(sweeps) == 1           # one sweep, one round
    # A deadline that stops a reachable target before its probe leaves it "deadline", not unreachable.
    [late], _ = engine.solve(code, [T], SolveOptions(n=10, refine=True, verify=True, scene=scene, seed=3,
                                                     collision_free_only=True, deadline=time.monotonic() - 1.0))
    assert late.status == "deadline" and late.found == 0


def test_target_score_is_the_hand_of_every_refined_solution(engine):
    """Link 7, the hand and the fingers are rigid with the TCP: for refined solutions their score is
    the target's, which the response states once."""
    from viik.vision.env_score import HAND_LINKS

    code = engine.encode_images(np.random.default_rng(0).integers(0, 256, (4, 3, 128, 128), dtype=np.uint8))
    T = pose_matrix([0.45, 0.1, 0.35], (0.0, 1.0, 0.0, 0.0))
    [s], _ = engine.solve(code, [T], SolveOptions(n=80, refine=True, verify=False, seed=1))
    on_target = s.position_error_m < 1e-4
    hand = engine.env_scores(code, s.configurations[on_target], links=HAND_LINKS)
    assert on_target.sum() > 40
    np.testing.assert_allclose(hand, s.target_env_score, atol=2e-3)
    assert (s.env_score >= s.arm_env_score - 1e-12).all()


def test_engine_uses_the_model_cards_robot_and_limits(tiny_model_dir, tmp_path, images):
    import shutil

    from viik.inference.model_card import ModelCardError

    copy = tmp_path / "narrow"
    shutil.copytree(tiny_model_dir, copy)
    card = json.loads((copy / "model.json").read_text())
    card["robot"]["joint_lower"][0], card["robot"]["joint_upper"][0] = -0.5, 0.5
    (copy / "model.json").write_text(json.dumps(card))
    narrow = Engine(copy)
    assert narrow.robot.lower[0] == -0.5 and narrow.robot.upper[0] == 0.5
    code = narrow.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    q, _, _ = narrow.sample(code, T, 500, np.random.default_rng(0))
    assert (np.abs(q[:, 0]) <= 0.5 + 1e-9).all() and np.abs(q[:, 0]).max() > 0.3
    wide = Engine(tiny_model_dir)
    q_wide, _, _ = wide.sample(wide.encode_images(np.zeros((4, 3, 128, 128), np.uint8)), T, 500,
                               np.random.default_rng(0))
    assert np.abs(q_wide[:, 0]).max() > 0.5       # the ablation: with the URDF's limits they do leave that band
    for key, value, match in (("joint_upper", [9.0] * 7, "exceed"), ("name", "ur5", "unknown robot"),
                              ("joint_names", ["a"] * 7, "does not match")):
        bad = json.loads((tiny_model_dir / "model.json").read_text())
        bad["robot"][key] = value
        (copy / "model.json").write_text(json.dumps(bad))
        with pytest.raises(ModelCardError, match=match):
            Engine(copy)


def test_status_and_validity_of_every_solution(engine, images):
    """valid = on target (1 mm / 0.5 deg) and exactly free where checked; found counts them; status follows."""
    reachable = {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0.0, "x": 1.0, "y": 0.0, "z": 0.0}}
    far = {"position": [0.0, 0.0, 1.6], "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}}
    r = call(engine, "POST", "/solve", json=body(images, poses=[reachable, far], num_solutions=200, refine=True,
                                                  verify=True, scene_id="env-3")).json()
    near, unreachable = r["results"]
    pos, ang = np.asarray(near["position_error_m"]), np.asarray(near["angular_error_rad"])
    expected = (pos <= 1e-3) & (ang <= np.radians(0.5)) & ~np.asarray(near["self_collision"]) & \
        ~np.asarray(near["env_collision"])
    np.testing.assert_array_equal(near["valid"], expected)
    assert near["found"] == expected.sum() and 0 < near["found"] < 200 and near["status"] == "partial"
    assert unreachable["status"] == "unreachable" and unreachable["found"] == 0 and not any(unreachable["valid"])
    # collision_free_only with a scene and verify: every returned solution is valid, and n of them
    r = call(engine, "POST", "/solve", json=body(images, poses=[reachable], num_solutions=40, refine=True,
                                                  verify=True, scene_id="env-3", collision_free_only=True)).json()
    res = r["results"][0]
    assert res["status"] == "ok" and res["found"] == 40 and all(res["valid"]) and len(res["valid"]) == 40
    # the flags agree with an independent check of the returned configurations
    v = verify_configurations(np.asarray(res["configurations"]), pose_matrix(reachable["position"], (0, 1, 0, 0)),
                              load_scene("env-3"), robot=PANDA)
    assert not v.self_collision.any() and not v.env_collision.any() and (v.position_error_m <= 1e-3).all()


def test_poses_are_batched_and_answered_in_order(engine):
    """Many poses in one call go through the stages together; each result stays its own target's."""
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    q = PANDA.sample_configurations(6, 7)
    targets = list(PANDA.tcp_transform(q))
    results, _ = engine.solve(code, targets, SolveOptions(n=30, refine=True, verify=False, seed=2))
    for T, res in zip(targets, results):
        pos, _ = pose_errors(PANDA.tcp_transform(res.configurations), np.broadcast_to(T, (30, 4, 4)))
        assert (pos <= 1e-3).all() and len(res.configurations) == 30


def test_seed_configuration_orders_valid_first_then_nearest(engine, images):
    seed = [0.3, -0.5, 0.2, -2.0, 0.1, 1.8, 0.5]
    r = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=120, refine=True,
                                                    seed_configuration=seed, seed=3)).json()
    res = r["results"][0]
    q = np.asarray(res["configurations"])
    d = np.asarray(res["distance_to_seed"])
    np.testing.assert_allclose(d, np.linalg.norm(q - np.asarray(seed), axis=1), atol=1e-5)
    valid = np.asarray(res["valid"])
    assert valid.any()
    n_valid = int(valid.sum())
    assert valid[:n_valid].all() and not valid[n_valid:].any(), "valid configurations come first"
    assert (np.diff(d[:n_valid]) >= -1e-7).all() and (np.diff(d[n_valid:]) >= -1e-7).all()
    # Without a seed the same request is not in that order (the field is then absent).
    plain = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=120, refine=True, seed=3)).json()
    assert "distance_to_seed" not in plain["results"][0]
    assert sorted(map(tuple, np.round(plain["results"][0]["configurations"], 6))) == \
        sorted(map(tuple, np.round(q, 6))), "ordering changes the order only"


def test_seed_configuration_must_fit_the_robot(engine, images):
    r = call(engine, "POST", "/v1/solve", json=body(images, seed_configuration=[0.0] * 6))
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "seed_configuration"
    r = call(engine, "POST", "/v1/solve", json=body(images, seed_configuration=[0, 0, 0, -1.5, 0, 1.5, 9.0]))
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "seed_configuration.6"
    r = call(engine, "POST", "/v1/solve", json=body(images, seed_configuration=[0, 0, 0, "x", 0, 0, 0]))
    assert r.status_code == 422


def test_joint_limit_margin_keeps_valid_solutions_inside_the_margin(engine, images):
    from viik.robot import PANDA

    margin = 0.3
    r = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=300, refine=True, seed=5,
                                                    joint_limit_margin=margin)).json()["results"][0]
    q, valid = np.asarray(r["configurations"]), np.asarray(r["valid"])
    inside = ((q >= PANDA.lower + margin) & (q <= PANDA.upper - margin)).all(1)
    assert valid.any() and not (valid & ~inside).any()
    loose = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=300, refine=True, seed=5)).json()
    assert sum(loose["results"][0]["valid"]) > r["found"], "the margin excludes some solutions the limits allow"
    kept = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=50, refine=True, seed=5,
                                                       collision_free_only=True, joint_limit_margin=margin,
                                                       verify=True, scene_id="env-8")).json()
    q = np.asarray(kept["results"][0]["configurations"])
    assert len(q) and ((q >= PANDA.lower + margin) & (q <= PANDA.upper - margin)).all()
    assert call(engine, "POST", "/v1/solve", json=body(images, joint_limit_margin=-0.1)).status_code == 422


def test_env_margin_shifts_every_predicted_score_one_for_one(engine, images):
    """The request's env_margin_m replaces the card's margin in every predicted score (and so in
    the probabilities and the hand's target score); the configurations are the same."""
    card = call(engine, "GET", "/v1/model").json()["scene_field"]["score"]
    over = {"num_solutions": 60, "refine": True, "seed": 3, "verify": True, "scene_id": "env-1"}
    base = call(engine, "POST", "/v1/solve", json=body(images, **over)).json()["results"][0]
    lower = card["margin_m"] - 0.03
    r = call(engine, "POST", "/v1/solve", json=body(images, env_margin_m=lower, **over))
    assert r.status_code == 200, r.text
    low = r.json()["results"][0]
    assert low["configurations"] == base["configurations"] and low["env_collision"] == base["env_collision"]
    shift = np.asarray(low["env_collision_score"]) - np.asarray(base["env_collision_score"])
    np.testing.assert_allclose(shift, -0.03, atol=3e-6)
    assert low["target_env_score"] == pytest.approx(base["target_env_score"] - 0.03, abs=3e-6)
    probability = 1 / (1 + np.exp(-np.asarray(low["env_collision_score"]) / card["probability_scale_m"]))
    # the scores come rounded to 1e-6 m: through the sigmoid's slope (at most 1 / (4 scale)) that
    # is up to 2.5e-5 of probability, and the probabilities are rounded to 1e-6 themselves
    np.testing.assert_allclose(low["env_collision_probability"], probability,
                               atol=0.5e-6 / (4 * card["probability_scale_m"]) + 1e-6)
    for bad in (-0.2, 0.5, "0.01", float("nan")):
        r = call(engine, "POST", "/v1/solve", content=json.dumps(body(images, env_margin_m=bad)),
                 headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["field"] == "env_margin_m", (bad, r.text)


def test_best_env_score_is_how_much_lower_the_margin_must_be(engine, images):
    """collision_free_only judged by the images, with nothing predicted free: best_env_score is
    the lowest candidate score, so a margin lower by just more than it keeps goals and one lower
    by just less keeps none (the same seed draws the same candidates until one is kept)."""
    over = {"num_solutions": 20, "refine": True, "seed": 5, "collision_free_only": True}
    data = call(engine, "POST", "/v1/solve", json=body(images, env_margin_m=0.2, **over)).json()
    empty = data["results"][0]
    assert empty["found"] == 0 and empty["status"] == "partial" and empty["best_env_score"] > 0
    code, T = engine.cached_code(data["image_key"]), pose_matrix(POSE["position"], [0.0, 1.0, 0.0, 0.0])

    def solve(margin):
        (r,), _ = engine.solve(code, [T], SolveOptions(n=20, refine=True, verify=False, seed=5,
                                                       collision_free_only=True, env_margin=margin))
        return r

    best = solve(0.2).best_env_score
    assert best == pytest.approx(empty["best_env_score"], abs=1e-6)
    below, above = solve(0.2 - best - 1e-4), solve(0.2 - best + 1e-4)
    # (``below`` stops once it has its goals: its best may be a near-tie found earlier)
    assert below.found > 0 and -1e-4 - 1e-7 <= below.best_env_score < 0
    assert above.found == 0 and above.best_env_score == pytest.approx(1e-4, abs=1e-7)
    assert (below.env_score[below.valid] < 0).all()
    # Map mode's verdict is FCL's: no such number; and ``fields`` leaves it out like the others.
    mapped = call(engine, "POST", "/v1/solve", json=body(images, verify=True, scene_id="env-1", **over)).json()
    assert mapped["results"][0]["best_env_score"] is None
    lean = call(engine, "POST", "/v1/solve", json=body(images, env_margin_m=0.2, fields=["target_env_score"], **over))
    assert "best_env_score" not in lean.json()["results"][0]


def test_map_mode_scores_its_closed_form_goals_at_the_request_margin(tiny_model_dir, images):
    """Map mode's closed-form goals are scored in the check workers, which keep each scorer by
    its token (after a scorer's first tasks only the token crosses): a request at another
    margin after many at the card's must not be scored by the kept one."""
    engine = Engine(tiny_model_dir, threads=1, cache_size=4, check_processes=2)
    engine.warm_up()
    over = {"num_solutions": 400, "refine": True, "verify": True, "collision_free_only": True, "scene_id": "env-8",
            "seed": 4}
    for margin in (None,) * 6 + (-0.03, None):
        extra = {} if margin is None else {"env_margin_m": margin}
        data = call(engine, "POST", "/v1/solve", json=body(images, **over, **extra)).json()
        res = data["results"][0]
        assert res["status"] == "ok" and {"uniform_q7", "guided_q7"} & set(res["proposal"]), res["proposal"]
        expected = engine.env_scores(engine.cached_code(data["image_key"]), np.asarray(res["configurations"]),
                                     margin=engine.env_margin if margin is None else margin)
        np.testing.assert_allclose(res["env_collision_score"], expected, atol=1e-5)


def test_env_margin_needs_a_model_with_a_scene_field(tmp_path, images):
    """A model whose environment scores are the flow's flags (no scene field) has no margin to
    set: 422 naming env_margin_m, and the same request without it is answered."""
    import warnings

    from tests.conftest import tiny_model
    from viik.export import export_model, parity_check, write_model_card
    from viik.vision.render import DEFAULT_RIG

    model = tiny_model(pathway="mbconv")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        files = export_model(model, tmp_path)
    write_model_card(tmp_path, "tiny-flag-model", files, model.config.to_dict(), DEFAULT_RIG.to_json(), {"steps": 0},
                     None, parity_check(model, tmp_path), robot=PANDA)
    flags = Engine(tmp_path, threads=1, cache_size=2)
    flags.warm_up()
    assert not flags.has_scene_field
    r = call(flags, "POST", "/v1/solve", json=body(images, env_margin_m=0.0))
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["field"] == "env_margin_m" and "no scene field" in r.json()["detail"][0]["message"]
    assert call(flags, "POST", "/v1/solve", json=body(images)).status_code == 200
    with pytest.raises(ValueError, match="env_margin"):
        T = pose_matrix([0.45, 0.1, 0.35], (0.0, 1.0, 0.0, 0.0))
        flags.solve(np.zeros((1, model.config.feature_dim), np.float32), [T], SolveOptions(n=5, refine=False,
                                                                                           verify=False, seed=0,
                                                                                           env_margin=0.0))


def test_large_responses_are_gzipped_for_remote_clients_that_accept_it(engine, images):
    import gzip

    remote = ("192.0.2.7", 40000)
    request = body(images, num_solutions=300, refine=True)
    r = call(engine, "POST", "/v1/solve", json=request, headers={"Accept-Encoding": "gzip"}, client_address=remote)
    assert r.status_code == 200 and r.headers["content-encoding"] == "gzip"
    assert int(r.headers["content-length"]) < 0.7 * len(r.content), "httpx decoded it; the wire form is smaller"
    plain = call(engine, "POST", "/v1/solve", json=request, headers={"Accept-Encoding": "identity"},
                 client_address=remote)
    assert "content-encoding" not in plain.headers
    assert plain.json()["results"] == r.json()["results"], "the same body either way"
    assert len(gzip.compress(plain.content, 1)) < 0.7 * len(plain.content)
    small = call(engine, "GET", "/v1/healthz", headers={"Accept-Encoding": "gzip"}, client_address=remote)
    assert "content-encoding" not in small.headers, "small bodies are not worth compressing"
    off = call(engine, "POST", "/v1/solve", settings={"gzip_min_bytes": 0}, json=request,
               headers={"Accept-Encoding": "gzip"}, client_address=remote)
    assert "content-encoding" not in off.headers
    # On loopback compressing only adds latency: identity, unless asked for.
    for address in (("127.0.0.1", 5), ("::1", 5)):
        local = call(engine, "POST", "/v1/solve", json=request, headers={"Accept-Encoding": "gzip"},
                     client_address=address)
        assert "content-encoding" not in local.headers, address
    forced = call(engine, "POST", "/v1/solve", settings={"gzip_loopback": True}, json=request,
                  headers={"Accept-Encoding": "gzip"})
    assert forced.headers["content-encoding"] == "gzip"


def test_head_on_the_health_routes(engine):
    for path in ("/v1/healthz", "/v1/readyz", "/healthz", "/readyz"):
        r = call(engine, "HEAD", path)
        assert r.status_code == 200 and r.content == b"", path


def test_map_mode_mixes_flow_uniform_and_guided_candidates_all_verified(engine, images, monkeypatch):
    from viik.collision import CollisionChecker

    # Never skip the flow (the probe's threshold and the closed-form pool's "poor" rate above any
    # rate, one guided chunk of 64 enough to judge it): the probe's uniform candidates, then the
    # guided pool's and the flow's.
    monkeypatch.setattr(engine, "policy", replace(engine.policy, probe_all_free=1.01))
    monkeypatch.setattr(engine, "policy", replace(engine.policy, flow_try_rate=1.01))
    monkeypatch.setattr(engine, "policy", replace(engine.policy, flow_try_after=32))
    monkeypatch.setattr(engine, "row_chunk", 64)
    monkeypatch.setattr(engine, "policy", replace(engine.policy, uniform_chunk=64))
    r = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=200, collision_free_only=True, refine=True,
                                                    verify=True, scene_id="env-8", seed=4)).json()["results"][0]
    assert r["status"] == "ok" and r["found"] == 200
    assert {"flow", "uniform_q7", "guided_q7"} == set(r["proposal"])
    q = np.asarray(r["configurations"])
    labels = CollisionChecker(load_scene("env-8"), robot=PANDA).check(q)
    assert not labels.self_collision.any() and not labels.env_collision.any()
    assert max(r["position_error_m"]) <= 1e-3 and max(r["angular_error_rad"]) <= np.radians(0.5)
    plain = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=20, refine=True)).json()["results"][0]
    assert "proposal" not in plain, "only map mode has two kinds of candidates"


def test_map_mode_returns_no_configuration_twice_even_where_flow_samples_project_alike(engine, images,
                                                                                         monkeypatch):
    """Two flow samples projected onto a narrow band can become the same configuration (the
    band's grid point, where every jitter leaves it); map mode keeps the first only, as it does
    for closed-form draws. Forced here: the flow always tried, and every refined sample's odd
    row made a copy of the row before it."""

    monkeypatch.setattr(engine, "policy", replace(engine.policy, probe_all_free=1.01))
    monkeypatch.setattr(engine, "policy", replace(engine.policy, flow_try_rate=1.01))
    monkeypatch.setattr(engine, "policy", replace(engine.policy, flow_try_after=32))
    monkeypatch.setattr(engine, "row_chunk", 64)
    monkeypatch.setattr(engine, "policy", replace(engine.policy, uniform_chunk=64))
    cheap = engine._cheap_stage

    def paired(*args, **kwargs):
        part = cheap(*args, **kwargs)
        part.configurations[1::2] = part.configurations[0:len(part.configurations) - 1:2]
        return part

    monkeypatch.setattr(engine, "_cheap_stage", paired)
    r = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=200, collision_free_only=True, refine=True,
                                                    verify=True, scene_id="env-8", seed=4)).json()["results"][0]
    q = np.asarray(r["configurations"])
    assert "flow" in r["proposal"] and r["found"] == len(q) > 0
    assert len({row.tobytes() for row in q}) == len(q), "a configuration returned twice"


def test_map_mode_runs_no_flow_where_the_probe_finds_the_set_all_free(engine, images):
    empty = {"name": "empty", "obstacles": []}
    r = call(engine, "POST", "/v1/solve", json=body(images, num_solutions=300, collision_free_only=True, refine=True,
                                                    verify=True, scene=empty, seed=2)).json()
    res = r["results"][0]
    assert res["status"] == "ok" and set(res["proposal"]) == {"uniform_q7"}
    assert r["timings_ms"]["sample"] == 0, "the flow was not run"
    assert all(s == -1 for s in res["self_collision_score"])    # no raw flow sample: the exact label
    assert len(set(map(tuple, np.round(res["configurations"], 6)))) == 300, "distinct solutions"


def test_map_mode_does_not_idle_rounds_waiting_for_an_untried_flow(engine, images, monkeypatch):
    """A target whose closed-form pool is poor (about 6 % of its solution set is free in env-5)
    with the flow never tried: every round must draw until the need is met. (A round-ending
    rule once counted the untried flow's prior rate as the better pool, so rounds 2-7 ended
    at once and the request came back partial or used all 8 rounds.)"""

    monkeypatch.setattr(engine, "policy", replace(engine.policy, flow_try_rate=0.0))
    import viik.inference.map_search as map_search

    rounds = []
    start = map_search.MapModeSearch.start_round

    def counting(self, *args, **kwargs):
        rounds.append(1)
        return start(self, *args, **kwargs)

    monkeypatch.setattr(map_search.MapModeSearch, "start_round", counting)
    R = np.array([[-0.528739791676485, -0.39973266943000235, 0.7487643325428047],
                  [0.5115538693882047, -0.8540179011878483, -0.09468929804713219],
                  [0.6773085496373591, 0.33296729184871476, 0.6560380409298455]])
    from viik.robot.geometry import matrix_to_quaternion

    w, x, y, z = matrix_to_quaternion(R[None])[0].tolist()
    pose = {"position": [-0.1788026718672864, -0.20645779311129359, 0.2081001148171095],
            "orientation": {"w": w, "x": x, "y": y, "z": z}}
    for seed in range(3):
        rounds.clear()
        r = call(engine, "POST", "/v1/solve", json=body(images, poses=[pose], num_solutions=300, collision_free_only=True,
                                                        refine=True, verify=True, scene_id="env-5", seed=seed)).json()
        result = r["results"][0]
        assert result["status"] == "ok" and result["found"] == 300, (seed, result["status"], result["found"])
        assert len(rounds) <= 4, (seed, len(rounds))


def test_the_response_encoder_takes_arrays_of_any_memory_layout():
    """orjson encodes only C-ordered numpy arrays: a result whose arrays are Fortran-ordered or
    strided views (as a concatenation or a transpose can leave them) still encodes, to the
    same numbers."""
    from viik.inference.engine import PoseSolution
    from viik.service.routers.solve import _encode, _result
    from viik.service.schemas import SolveOptions

    q = np.asfortranarray(np.random.default_rng(0).uniform(-1, 1, (6, 7)))
    score = np.arange(12.0)[::2]                                   # a strided view
    s = PoseSolution(q, score, score, flow_env_score=score, env_probability=score / 20,
                     position_error_m=score * 1e-4, angular_error_rad=score * 1e-4,
                     self_collision=np.zeros(6, bool), env_collision=np.zeros(6, bool))
    s.valid, s.status, s.requested, s.found = np.ones(6, bool), "ok", 6, 6
    options = SolveOptions(poses=[POSE], verify=True)
    payload = {"model": "m", "results": [_result(s, options)], "image_cache_hit": True, "image_key": "0" * 64,
               "timings_ms": {k: 0.0 for k in ("decode", "encode", "sample", "refine", "score", "verify", "total")}}
    body = json.loads(_encode(payload))
    np.testing.assert_allclose(body["results"][0]["configurations"], np.round(q, 7), atol=0)
    assert body["results"][0]["env_collision_score"] == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]


def test_no_dependency_runs_in_the_thread_pool(engine, images, monkeypatch):
    """FastAPI runs a plain ``def`` endpoint or dependency in its thread pool: a thread hop each
    (measured: the sync API-key check and its settings dependency, 1.0 ms of every solve
    request). They only read state, so they are ``async``: a model-card request makes no thread
    hop, and a solve whose images are cached makes one, the solve itself."""
    import anyio.to_thread

    hops = []
    run_sync = anyio.to_thread.run_sync

    async def counted(function, *args, **kwargs):
        function_ = getattr(function, "func", function)           # run_in_threadpool sends a partial
        hops.append(getattr(function_, "__name__", repr(function_)))
        return await run_sync(function, *args, **kwargs)

    monkeypatch.setattr(anyio.to_thread, "run_sync", counted)
    auth = {"Authorization": "Bearer s3cret"}
    settings = {"api_key": "s3cret"}
    assert call(engine, "GET", "/v1/model", settings=settings, headers=auth).status_code == 200
    assert hops == []
    key = call(engine, "POST", "/v1/solve", settings=settings, headers=auth, json=body(images)).json()["image_key"]
    hops.clear()
    r = call(engine, "POST", "/v1/solve", settings=settings, headers=auth,
             json={k: v for k, v in body(images, image_key=key).items() if k != "images"})
    assert r.status_code == 200 and hops == ["_solve"]


def test_map_mode_stops_on_a_blocked_solution_set_once_it_is_covered(engine):
    """A reachable target whose whole solution set collides (a box around the robot): once every
    cell has been drawn the policy's ``blocked_draws_per_rad`` densely with nothing free, map mode stops
    (partial, nothing found) instead of spending every round. A target with a sliver of free
    solutions is not stopped by it: it still finds them."""
    from viik.scenes import Scene

    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    boxed = Scene(obstacles=[{"type": "box", "size": [5.0, 5.0, 5.0]}])
    [blocked], _ = engine.solve(code, [T], SolveOptions(n=1000, refine=True, verify=True, scene=boxed, seed=0,
                                                        collision_free_only=True))
    assert blocked.status == "partial" and blocked.found == 0
    saved = engine.policy
    try:
        engine.policy = replace(saved, blocked_draws_per_rad=float("inf"))   # the rule off: every round is spent
        [spent], _ = engine.solve(code, [T], SolveOptions(n=1000, refine=True, verify=True, scene=boxed, seed=0,
                                                          collision_free_only=True))
    finally:
        engine.policy = saved
    assert spent.status == "partial" and spent.drawn > 2 * blocked.drawn
    # About 6 % of this env-5 target's set is free, and 8000 goals take more than one round; with
    # the density bar at 0 the rule is judged at every round, and it must not end a search that
    # has found anything.
    R = np.array([[-0.528739791676485, -0.39973266943000235, 0.7487643325428047],
                  [0.5115538693882047, -0.8540179011878483, -0.09468929804713219],
                  [0.6773085496373591, 0.33296729184871476, 0.6560380409298455]])
    sparse_T = np.eye(4)
    sparse_T[:3, :3], sparse_T[:3, 3] = R, [-0.1788026718672864, -0.20645779311129359, 0.2081001148171095]
    env5 = load_scene("env-5")
    engine.policy = replace(saved, blocked_draws_per_rad=0.0)
    try:
        [some], _ = engine.solve(code, [sparse_T], SolveOptions(n=8000, refine=True, verify=True, scene=env5, seed=0,
                                                                collision_free_only=True))
    finally:
        engine.policy = saved
    assert some.status == "ok" and some.found == 8000
    verdict = verify_configurations(some.configurations, sparse_T, env5, robot=PANDA)
    assert not (verdict.env_collision | verdict.self_collision).any()


def test_map_mode_probes_many_poses_in_one_task_per_worker(tiny_model_dir, monkeypatch):
    """A request of several poses with a small need each (n <= the policy's ``many_probes_need``) probes them
    all in one task per worker, each for its whole need drawn directly: one call,
    every pose's job in it, and every goal returned still exact, verified free by an
    independent check, distinct, each pose ``ok``; an unreachable pose among them is still
    ``unreachable`` (no sweep first: its probe finds nothing). The single-target path is left
    for one pose."""
    from viik.collision import free_configurations

    engine = Engine(tiny_model_dir, threads=1, check_processes=2)
    calls = []
    original = engine.checks.submit_uniform_many

    def spy(jobs, *args, **kwargs):
        calls.append(len(jobs))
        return original(jobs, *args, **kwargs)

    monkeypatch.setattr(engine.checks, "submit_uniform_many", spy)
    scene = load_scene("env-1")
    targets = list(PANDA.tcp_transform(free_configurations(scene, 6, 17, robot=PANDA)))
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.5]                               # 3 m away: out of reach
    code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
    n = 100
    assert n <= engine.policy.many_probes_need
    results, _ = engine.solve(code, targets + [far], SolveOptions(n=n, refine=True, verify=True, scene=scene, seed=3,
                                                                  collision_free_only=True))
    assert calls[:1] == [7], "the seven probes in one call (later rounds' chunks may make more)"
    assert results[-1].status == "unreachable" and results[-1].found == 0
    for T, r in zip(targets, results):
        assert r.status == "ok" and r.found == n and r.valid.all()
        verdict = verify_configurations(r.configurations, T, scene, robot=PANDA)
        assert not (verdict.env_collision | verdict.self_collision).any()
        assert verdict.position_error_m.max() <= 1e-3 and verdict.angular_error_rad.max() <= np.radians(0.5)
        assert len(set(map(tuple, np.round(r.configurations, 9)))) == n
    calls.clear()
    small, _ = engine.solve(code, targets[:3], SolveOptions(n=10, refine=True, verify=True, scene=scene, seed=4,
                                                            collision_free_only=True))
    assert calls[:1] == [3] and all(r.status == "ok" and r.found == 10 for r in small)
    calls.clear()
    [one], _ = engine.solve(code, targets[:1], SolveOptions(n=n, refine=True, verify=True, scene=scene, seed=3,
                                                            collision_free_only=True))
    assert calls == [] and one.status == "ok"
    # A deadline that comes while the workers probe: the probes it leaves unstarted are not
    # taken for targets without solutions; every pose is ok or deadline, every goal valid.
    many = list(PANDA.tcp_transform(free_configurations(load_scene("env-5"), 48, 5, robot=PANDA)))
    cut, _ = engine.solve(code, many, SolveOptions(n=256, refine=True, verify=True, scene=load_scene("env-5"), seed=5,
                                                   collision_free_only=True, deadline=time.monotonic() + 0.01))
    assert {r.status for r in cut} <= {"ok", "deadline"} and "deadline" in {r.status for r in cut}
    assert all(r.valid.all() for r in cut if len(r.configurations))


def test_guiding_several_targets_at_once_weighs_their_cells_as_one_by_one(engine):
    """_guided_cells_many (one field evaluation and one self screen for every target's cell
    centres) gives each target the cells and weights _guided_cells gives it alone."""
    from viik.collision import free_configurations

    scene = load_scene("env-5")
    targets = list(PANDA.tcp_transform(free_configurations(scene, 4, 23, robot=PANDA)))
    code = engine.encode_images(np.full((4, 3, 128, 128), 90, np.uint8))
    assert engine.scorer(code) is not None
    together = engine._guided_cells_many(code, targets, {"score": 0.0}, 0.0)
    for T, cells in zip(targets, together):
        alone = engine._guided_cells(code, T, {"score": 0.0})
        assert cells is not None and len(cells) == len(alone) == 4
        for a, b in zip(cells, alone):
            np.testing.assert_allclose(a, b, rtol=1e-12)
    weights = np.concatenate([c[3] for c in together])
    assert weights.min() < 0.5 * weights.max(), "the field and the screen weigh the cells unevenly"
