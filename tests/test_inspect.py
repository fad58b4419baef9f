"""The inspector: the picture and its data, the calibration number, the route and the CLI."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from PIL import Image

from tests.test_service import call
from viik.robot import PANDA
from viik.scenes import load_scene
from viik.vision.render import render_views
from viik.vision.rig import DEFAULT_RIG, perturb_rig

Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])


@pytest.fixture(scope="module")
def env1_views():
    views = render_views(load_scene("env-1"), Q, DEFAULT_RIG, robot=PANDA)
    return [views[name].transpose(2, 0, 1) for name in DEFAULT_RIG.names]


def test_the_calibration_number_tells_a_good_calibration_from_a_bad_one(engine, env1_views):
    """The robot's projected outline follows the robot in the images with the true rig and
    joint state, and stops following it when either is off (5 cm / 2 deg, or 0.4 rad)."""
    from viik.inference.inspect import inspect_images

    code = engine.encode_images(env1_views)
    good = inspect_images(engine, code, DEFAULT_RIG, env1_views, Q).calibration_agreement
    off = perturb_rig(DEFAULT_RIG, np.random.default_rng(0), 0.05, 2.0)
    moved = inspect_images(engine, engine.encode_images(env1_views, off), off, env1_views, Q).calibration_agreement
    bent = inspect_images(engine, code, DEFAULT_RIG, env1_views, Q + 0.4).calibration_agreement
    assert good > 1.6 and good > moved + 0.6 and good > bent + 0.6, (good, moved, bent)


def test_the_picture_has_every_view_and_the_maps(engine, env1_views):
    from viik.inference.inspect import DISPLAY_WIDTH, inspect_images

    code = engine.encode_images(env1_views)
    T = engine.robot.tcp_transform(Q[None] + 0.1)[0]
    result = inspect_images(engine, code, DEFAULT_RIG, env1_views, Q, T, load_scene("env-1"), goals=4)
    assert result.picture.dtype == np.uint8 and result.picture.shape[1] >= 3 * DISPLAY_WIDTH
    assert [v["name"] for v in result.views] == DEFAULT_RIG.names
    assert 0 < len(result.goals) <= 4 and all(g["env_collision"] is not None for g in result.goals)
    assert set(result.occupancy) == {"top", "side"}
    assert Image.open(io.BytesIO(result.png())).size == result.picture.shape[1::-1]


def _b64(image: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(image.transpose(1, 2, 0)).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def test_the_route_answers_json_or_png_and_refuses_bad_input_like_solve(engine, env1_views):
    images = {name: _b64(image) for name, image in zip(DEFAULT_RIG.names, env1_views)}
    body = {"images": images, "joint_state": Q.tolist(), "scene_id": "env-1",
            "pose": {"position": [0.45, 0.1, 0.35], "orientation": {"w": 0, "x": 1, "y": 0, "z": 0}}}
    r = call(engine, "POST", "/v1/inspect", json=body)
    assert r.status_code == 200, r.text
    data = r.json()
    assert data["calibration_agreement"] > 1.6 and Image.open(io.BytesIO(base64.b64decode(data["picture_png"])))
    assert call(engine, "POST", "/v1/solve", json={"image_key": data["image_key"], "poses": [body["pose"]],
                                                    "num_solutions": 5}).status_code == 200
    png = call(engine, "POST", "/v1/inspect", json=body, headers={"Accept": "image/png"})
    assert png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
    for change, field in ((("joint_state", [0.0, 1.0]), "joint_state"),
                          (("rig", {"views": [dict(DEFAULT_RIG.views[0].to_json(), frame="ros")]}), "rig.views[0].frame"),
                          (("images", {**images, "front": _b64(np.zeros((3, 64, 64), np.uint8))}), "images.front"),
                          (("goals", 99), "goals")):
        r = call(engine, "POST", "/v1/inspect", json={**body, change[0]: change[1]})
        assert r.status_code == 422 and r.json()["detail"][0]["field"] == field, r.text


def test_viik_inspect_writes_a_picture(rendered_views, tmp_path, tiny_model_dir):
    from viik.cli import main

    out = tmp_path / "inspect.png"
    assert main(["inspect", "--images", str(rendered_views), "--model", str(tiny_model_dir), "--scene", "env-3",
                 "--pose", "0.45", "0.1", "0.35", "0", "1", "0", "0", "--out", str(out), "--json",
                 str(tmp_path / "inspect.json"), "--threads", "1"]) == 0
    assert Image.open(out).size[0] >= 320
    data = json.loads((tmp_path / "inspect.json").read_text())
    assert data["calibration_agreement"] > 1.6 and len(data["views"]) == 4
