"""The rig as an input: parsing, frame conventions, resampling, hostile rigs, ROS camera_info."""

import json

import numpy as np
import pytest

from viik.vision.rig import (
    DEFAULT_RIG,
    ENVELOPE,
    WORKSPACE_CENTRE,
    CameraRig,
    RigError,
    look_at,
    perturb_rig,
    rig_from_camera_info,
    sample_rig,
)

_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def _view_json(**changes) -> dict:
    view = look_at("front", (1.7, 0.0, 1.0), (0.3, 0.0, 0.3), width=640, height=480).to_json()
    view.update(changes)
    return view


def test_opencv_and_opengl_frames_describe_the_same_camera():
    gl = _view_json()
    cv = _view_json(extrinsics_T_base_camera=(np.asarray(gl["extrinsics_T_base_camera"]) @ _FLIP).tolist(),
                    frame="opencv")
    a, b = CameraRig.from_json({"views": [gl]}), CameraRig.from_json({"views": [cv]})
    assert a == b
    # OpenCV's projection of a point (x right, y down, z forward) is the pixel the rig gives.
    point = np.array([[0.5, 0.2, 0.45]])
    T_cv = np.asarray(cv["extrinsics_T_base_camera"])
    p = np.linalg.inv(T_cv) @ np.append(point[0], 1)
    K = np.asarray(cv["intrinsics"])
    expected = (K @ (p[:3] / p[2]))[:2]
    assert np.allclose(a.views[0].project(point)[0][0], expected, atol=1e-9)


def test_resampling_scales_intrinsics_so_no_ray_moves():
    view = CameraRig.from_json({"views": [_view_json()]}).views[0]
    small = view.resampled(128, 128)
    points = np.random.default_rng(0).uniform([0, -0.5, 0], [0.8, 0.5, 0.8], (50, 3))
    uv, _ = view.project(points)
    uv_small, _ = small.project(points)
    # a pixel edge at u in the 640-wide image is at u * 128 / 640 in the 128-wide one
    assert np.allclose(uv_small, uv * [128 / 640, 128 / 480], atol=1e-9)


@pytest.mark.parametrize("change, field", [
    ({"intrinsics": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]}, "rig.views[0].intrinsics"),
    ({"intrinsics": [[500, 0, 320], [0, float("nan"), 240], [0, 0, 1]]}, "rig.views[0].intrinsics"),
    ({"intrinsics": [[500, 3, 320], [0, 500, 240], [0, 0, 1]]}, "rig.views[0].intrinsics"),
    ({"extrinsics_T_base_camera": (np.diag([2.0, 1, 1, 1])).tolist()}, "rig.views[0].extrinsics_T_base_camera"),
    ({"width": 20}, "rig.views[0].width"),
    ({"width": 4000}, "rig.views[0].width"),
    ({"frame": "ros"}, "rig.views[0].frame"),
    ({"name": ""}, "rig.views[0].name"),
])
def test_hostile_views_name_their_field(change, field):
    with pytest.raises(RigError) as info:
        CameraRig.from_json({"views": [_view_json(**change)]})
    assert info.value.field == field


def test_a_camera_that_does_not_look_at_the_workspace_is_refused():
    away = look_at("away", (1.7, 0.0, 1.0), (3.0, 0.0, 1.6), width=640, height=480)
    behind = json.loads(json.dumps(away.to_json()))
    with pytest.raises(RigError, match="does not look at the workspace"):
        CameraRig.from_json({"views": [behind]})


def test_view_count_and_names():
    with pytest.raises(RigError, match="between 1 and 6"):
        CameraRig.from_json({"views": [_view_json(name=f"v{i}") for i in range(7)]})
    with pytest.raises(RigError, match="distinct"):
        CameraRig.from_json({"views": [_view_json(), _view_json()]})
    with pytest.raises(RigError, match="views"):
        CameraRig.from_json({"cameras": []})


def test_the_older_card_format_still_loads():
    old = {"width": 128, "height": 128, "views": [
        {"name": "front", "position": [1.7, 0.0, 1.0], "target": [0.3, 0.0, 0.3], "up": [0, 0, 1], "fovy_deg": 60.0}]}
    assert CameraRig.from_json(old).views[0] == DEFAULT_RIG.views[0]


def test_random_rigs_stay_in_their_envelope():
    rng = np.random.default_rng(1)
    for _ in range(50):
        rig = sample_rig(rng)
        assert ENVELOPE.views[0] <= len(rig.views) <= ENVELOPE.views[1]
        for view in rig.views:
            distance = np.linalg.norm(view.position - WORKSPACE_CENTRE)
            # the look-at point moves by up to 0.3 m, so the distance to the centre is that of
            # the envelope within a small slack
            assert 1.2 - 1e-9 <= distance <= 2.5 + 1e-9
            assert ENVELOPE.fovy_deg[0] - 1e-6 <= view.fovy_deg <= ENVELOPE.fovy_deg[1] + 1e-6
            uv, depth = view.project(WORKSPACE_CENTRE[None])
            assert depth[0] > 0 and 0 <= uv[0, 0] <= view.width and 0 <= uv[0, 1] <= view.height
        assert CameraRig.from_json(rig.to_json()) == rig


def test_perturbation_has_the_asked_size():
    rig = perturb_rig(DEFAULT_RIG, np.random.default_rng(0), 0.02, 1.0)
    for a, b in zip(DEFAULT_RIG.views, rig.views):
        assert np.linalg.norm(a.position - b.position) == pytest.approx(0.02)
        cos = (np.trace(a.extrinsics[:3, :3].T @ b.extrinsics[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) == pytest.approx(1.0, abs=1e-6)


def test_ros_camera_info_with_a_projection_matrix():
    T_opengl = look_at("c", (0.5, 1.5, 1.0), (0.3, 0.0, 0.35)).extrinsics
    info = {"image_width": 640, "image_height": 480,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [510, 0, 318, 0, 512, 244, 0, 0, 1]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [500, 0, 320, 0, 0, 500, 240, 0, 0, 0, 1, 0]}}
    view = rig_from_camera_info(info, T_opengl @ _FLIP, "left")
    assert view.intrinsics[0, 0] == 500 and view.intrinsics[1, 2] == 240     # the rectified camera
    assert np.allclose(view.extrinsics, T_opengl)
    with pytest.raises(RigError, match="camera_matrix"):
        rig_from_camera_info({"image_width": 640, "image_height": 480}, T_opengl @ _FLIP)


def test_viik_rig_builds_a_rig_from_camera_info_and_scenes_render_uses_it(tmp_path):
    """`viik rig` twice (two cameras from ROS camera_info YAML and an optical-frame pose), then
    `viik scenes render --rig`: views of the calibrated sizes, and views.json carries the rig."""
    from PIL import Image

    from viik.cli import main
    from viik.robot.geometry import matrix_to_quaternion

    info = tmp_path / "camera_info.yaml"
    info.write_text("image_width: 320\nimage_height: 240\ncamera_name: cam\n"
                    "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [260, 0, 161, 0, 260, 119, 0, 0, 1]\n"
                    "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
                    "  data: [0, 0, 0, 0, 0]\n")
    rig_file = tmp_path / "rig.json"
    for name, position in (("east", (0.4, -1.6, 1.0)), ("west", (0.4, 1.6, 1.0))):
        T = look_at(name, position, (0.3, 0.0, 0.3)).extrinsics @ _FLIP      # the optical (OpenCV) frame
        q = matrix_to_quaternion(T[None, :3, :3])[0]
        assert main(["rig", "--out", str(rig_file), "--name", name, "--camera-info", str(info), "--pose",
                     *map(str, T[:3, 3]), *map(str, q)]) == 0
    rig = CameraRig.from_json(json.loads(rig_file.read_text()))
    assert rig.names == ["east", "west"] and rig.views[0].intrinsics[0, 2] == 161
    np.testing.assert_allclose(rig.views[1].position, (0.4, 1.6, 1.0), atol=1e-9)
    out = tmp_path / "views"
    assert main(["scenes", "render", "env-1", "--rig", str(rig_file), "--out", str(out)]) == 0
    assert Image.open(out / "east.png").size == (320, 240)
    assert CameraRig.from_json(json.loads((out / "views.json").read_text())["rig"]) == rig
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"views": [dict(rig.views[0].to_json(), frame="ros")]}))
    with pytest.raises(SystemExit, match="frame"):
        main(["scenes", "render", "env-1", "--rig", str(bad), "--out", str(out)])
