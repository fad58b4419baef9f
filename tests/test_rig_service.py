"""A request's own rig: other cameras served, hostile rigs refused by name, the rig in the cache key."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from PIL import Image

from tests.test_service import POSE, call
from viik.robot import PANDA
from viik.scenes import load_scene
from viik.vision.render import render_views
from viik.vision.rig import DEFAULT_RIG, CameraRig, look_at, sample_rig


def _png(image: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


@pytest.fixture(scope="module")
def other_rig() -> CameraRig:
    """Three cameras of another size and placement, one behind the robot."""
    return sample_rig(np.random.default_rng(11), 3)


@pytest.fixture(scope="module")
def other_images(other_rig) -> dict[str, str]:
    views = render_views(load_scene("env-3"), np.array([0.0, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8]), other_rig, robot=PANDA)
    return {name: _png(image) for name, image in views.items()}


def _body(images, rig=None, **over):
    out = {"images": images, "poses": [POSE], "num_solutions": 40, "seed": 3, **over}
    if rig is not None:
        out["rig"] = rig
    return out


def test_another_rig_is_served_and_keyed_apart(engine, other_rig, other_images):
    r = call(engine, "POST", "/v1/solve", json=_body(other_images, other_rig.to_json()))
    assert r.status_code == 200, r.text
    first = r.json()
    assert len(first["results"][0]["configurations"]) == 40
    fraction = first["results"][0]["unobserved_fraction"]
    assert len(fraction) == 40 and all(0.0 <= f <= 1.0 for f in fraction)
    # the same images with the calibration in OpenCV axes are the same image set
    cv = json.loads(json.dumps(other_rig.to_json()))
    for view in cv["views"]:
        view["extrinsics_T_base_camera"] = (np.asarray(view["extrinsics_T_base_camera"]) @
                                            np.diag([1.0, -1, -1, 1])).tolist()
        view["frame"] = "opencv"
    again = call(engine, "POST", "/v1/solve", json=_body(other_images, cv)).json()
    assert again["image_key"] == first["image_key"] and again["image_cache_hit"]
    # the same images with another calibration are another image set
    moved = json.loads(json.dumps(other_rig.to_json()))
    moved["views"][0]["extrinsics_T_base_camera"][0][3] += 0.05
    third = call(engine, "POST", "/v1/solve", json=_body(other_images, moved)).json()
    assert third["image_key"] != first["image_key"] and not third["image_cache_hit"]


def test_a_request_without_a_rig_behaves_as_before(engine, images):
    plain = call(engine, "POST", "/v1/solve", json=_body(images)).json()
    explicit = call(engine, "POST", "/v1/solve", json=_body(images, DEFAULT_RIG.to_json())).json()
    assert plain["image_key"] == explicit["image_key"]
    assert plain["results"][0]["configurations"] == explicit["results"][0]["configurations"]


def _broken(rig: CameraRig, view: int, key: str, value) -> dict:
    data = json.loads(json.dumps(rig.to_json()))
    data["views"][view][key] = value
    return data


@pytest.mark.parametrize("change, field", [
    (("intrinsics", [[0, 0, 0], [0, 0, 0], [0, 0, 1]]), "rig.views[1].intrinsics"),
    (("intrinsics", [[500, 0, 60], [0, 500, 60], [0, 0, 0]]), "rig.views[1].intrinsics"),
    (("extrinsics_T_base_camera", np.diag([1.0, 1, 2, 1]).tolist()), "rig.views[1].extrinsics_T_base_camera"),
    (("extrinsics_T_base_camera", look_at("x", (1.7, 0, 1), (3, 0, 1.6)).extrinsics.tolist()),
     "rig.views[1].extrinsics_T_base_camera"),
    (("frame", "ros"), "rig.views[1].frame"),
])
def test_hostile_rigs_get_a_422_naming_the_field(engine, other_rig, other_images, change, field):
    r = call(engine, "POST", "/v1/solve", json=_body(other_images, _broken(other_rig, 1, *change)))
    assert r.status_code == 422, r.text
    assert r.json()["error"] == "invalid_rig" and r.json()["detail"][0]["field"] == field


def test_views_that_do_not_match_their_images(engine, other_rig, other_images):
    renamed = _broken(other_rig, 0, "name", "elsewhere")
    r = call(engine, "POST", "/v1/solve", json=_body(other_images, renamed))
    assert r.status_code == 422 and "elsewhere" in r.json()["detail"][0]["message"]
    resized = _broken(other_rig, 0, "width", other_rig.views[0].width + 16)
    r = call(engine, "POST", "/v1/solve", json=_body(other_images, resized))
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == f"images.{other_rig.names[0]}"
    too_many = {"views": [dict(other_rig.views[0].to_json(), name=f"v{i}") for i in range(7)]}
    r = call(engine, "POST", "/v1/solve", json=_body({f"v{i}": other_images[other_rig.names[0]] for i in range(7)},
                                                     too_many))
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "rig.views"


def test_the_model_card_shows_the_default_rig_and_envelope(engine):
    card = call(engine, "GET", "/v1/model").json()
    assert CameraRig.from_json(card["rig"]) == engine.rig
    envelope = card["scene_field"]["rig_envelope"]
    assert envelope["views"] == [2, 6] and envelope["fovy_deg"] == [40.0, 90.0]


def test_unobserved_space_is_an_obstacle_unless_asked(engine):
    """A single view sees nothing of depth: all of its space is unobserved, so every goal the
    arm reaches there is predicted colliding by default and judged by the field's guess on request."""
    one = CameraRig((DEFAULT_RIG.views[0],))
    views = render_views(load_scene("env-3"), np.zeros(7), one, robot=PANDA)
    images = {name: _png(image) for name, image in views.items()}
    default = call(engine, "POST", "/v1/solve", json=_body(images, one.to_json())).json()["results"][0]
    trusted = call(engine, "POST", "/v1/solve", json=_body(images, one.to_json(), unobserved="free")).json()
    trusted = trusted["results"][0]
    assert min(default["unobserved_fraction"]) == 1.0
    assert min(default["env_collision_score"]) > 0           # every sphere sits in "obstacle"
    assert max(trusted["env_collision_score"]) < min(default["env_collision_score"])


def test_the_sdk_sends_the_rig_and_keeps_image_keys_per_rig(engine, other_rig, other_images, tmp_path):
    """The SDK's rig reaches the server; reused image keys never mix two calibrations of the same bytes."""
    import asyncio

    import httpx
    from viik_client import AsyncClient, Pose, load_rig

    from viik.service import Settings, create_app

    (tmp_path / "rig.json").write_text(json.dumps(other_rig.to_json()))
    rig = load_rig(tmp_path / "rig.json")
    moved = json.loads(json.dumps(rig))
    moved["views"][0]["extrinsics_T_base_camera"][2][3] += 0.05
    raw = {name: base64.b64decode(text) for name, text in other_images.items()}
    app = create_app(Settings(model_dir=engine.model_dir, threads=1, log_requests=False, allowed_hosts="testserver"),
                     engine=engine)
    pose = Pose(tuple(POSE["position"]), (0.0, 1.0, 0.0, 0.0))

    async def go():
        async with AsyncClient("http://testserver", transport=httpx.ASGITransport(app=app)) as client:
            first = await client.solve(raw, [pose], 20, rig=rig, seed=1)
            again = await client.solve(raw, [pose], 20, rig=rig, seed=1)
            other = await client.solve(raw, [pose], 20, rig=moved, seed=1)
            return first, again, other

    first, again, other = asyncio.run(go())
    assert again.image_key == first.image_key and again.image_cache_hit
    assert other.image_key != first.image_key and not other.image_cache_hit
    assert len(first.results[0].unobserved_fraction) == 20


def test_a_server_rig_is_the_default_of_requests_without_one(engine, other_rig, other_images, tmp_path):
    """`viik serve --rig FILE` (VIIK_RIG): requests without a rig get it, GET /v1/model shows it,
    and a bad file stops the server with its reason."""
    from viik.inference import Engine
    from viik.vision.rig import RigError

    path = tmp_path / "rig.json"
    path.write_text(json.dumps(other_rig.to_json()))
    served = Engine(engine.model_dir, threads=1, check_processes=1)
    try:
        served.use_default_rig(path)
        served.warm_up()
        card = call(served, "GET", "/v1/model").json()
        assert CameraRig.from_json(card["rig"]) == other_rig
        plain = call(served, "POST", "/v1/solve", json=_body(other_images))
        assert plain.status_code == 200, plain.text
        sent = call(engine, "POST", "/v1/solve", json=_body(other_images, other_rig.to_json())).json()
        assert plain.json()["image_key"] == sent["image_key"]
        (tmp_path / "bad.json").write_text(json.dumps({"views": [dict(other_rig.views[0].to_json(), width=10)]}))
        with pytest.raises(RigError, match="width"):
            served.use_default_rig(tmp_path / "bad.json")
    finally:
        served.checks.close()
