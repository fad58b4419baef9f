"""Rendering: shape, determinism for a seed, the robot actually drawn, jitter changes pixels."""

import numpy as np

from viik.robot import PANDA
from viik.scenes import load_scene
from viik.vision.render import DEFAULT_RIG, TRAINING_AUGMENTATION, CameraRig, SceneRenderer, stack_views

Q = np.array([0.0, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8])


def test_views_shape_and_determinism():
    renderer = SceneRenderer(load_scene("env-3"), robot=PANDA)
    a = renderer.render(Q, TRAINING_AUGMENTATION, seed=3)
    b = renderer.render(Q, TRAINING_AUGMENTATION, seed=3)
    assert list(a) == DEFAULT_RIG.names
    for name in a:
        assert a[name].shape == (128, 128, 3) and a[name].dtype == np.uint8
        assert np.array_equal(a[name], b[name])
    assert stack_views(a).shape == (4, 3, 128, 128)
    renderer.close()


def test_robot_configuration_and_jitter_change_the_image():
    renderer = SceneRenderer(load_scene("env-1"), robot=PANDA)
    base = renderer.render(Q)
    moved = renderer.render(Q + np.array([1.0, 0, 0, 0, 0, 0, 0]))
    jittered = renderer.render(Q, TRAINING_AUGMENTATION, seed=1)
    renderer.close()
    assert (base["front"] != moved["front"]).mean() > 0.01
    assert (base["front"] != jittered["front"]).mean() > 0.001
    # Without jitter the nominal rig is reproduced exactly.
    assert all(np.array_equal(base[k], SceneRenderer(load_scene("env-1"), robot=PANDA).render(Q)[k]) for k in base)


def test_rig_json_round_trip_and_intrinsics():
    rig = CameraRig.from_json(DEFAULT_RIG.to_json())
    assert rig == DEFAULT_RIG
    K = DEFAULT_RIG.views[0].intrinsics
    assert K[0, 2] == 64 and K[1, 2] == 64 and np.isclose(K[0, 0], 64 / np.tan(np.radians(30)))
    T = DEFAULT_RIG.views[0].extrinsics
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    # The camera looks along its -z axis at the target.
    look = -T[:3, 2]
    to_target = np.subtract((0.3, 0.0, 0.3), DEFAULT_RIG.views[0].position)
    np.testing.assert_allclose(look, to_target / np.linalg.norm(to_target), atol=1e-12)


def _blob_centre(image: np.ndarray) -> np.ndarray:
    red = (image[..., 0] > 150) & (image[..., 1] < 80) & (image[..., 2] < 80)
    ys, xs = np.nonzero(red)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5])


def test_any_intrinsics_render_where_the_rig_projects():
    """Off-centre principal points, fx != fy and another size: a small red ball is drawn at the
    pixel the calibration projects it to (within a pixel; the lit side biases the centroid)."""
    from viik.scenes import Scene, Sphere
    from viik.vision.rig import CameraView, look_at

    base = look_at("c", (1.5, 0.3, 0.8), (0.3, 0.0, 0.3), width=200, height=150, fovy_deg=55)
    for dx, dy, sx in [(23, -11, 1.1), (-15, 20, 0.9)]:
        K = base.intrinsics.copy()
        K[0, 2] += dx
        K[1, 2] += dy
        K[0, 0] *= sx
        view = CameraView("c", 200, 150, K, base.extrinsics)
        for point in ([0.5, -0.2, 0.6], [0.2, 0.3, 0.2]):
            scene = Scene(obstacles=[Sphere(position=point, radius=0.015, color=[1, 0, 0])])
            image = SceneRenderer(scene, CameraRig((view,)), robot=PANDA).render(Q)["c"]
            assert image.shape == (150, 200, 3)
            np.testing.assert_allclose(_blob_centre(image), view.project(np.array([point]))[0][0], atol=1.0)


def test_textures_change_the_pixels_not_the_geometry():
    from viik.collision.sdf import scene_distance
    from viik.scenes import Scene

    plain = {"type": "box", "size": [0.4, 0.4, 0.4], "position": [0.5, 0.0, 0.2], "color": [0.8, 0.2, 0.2]}
    textured = {**plain, "texture": {"builtin": "checker", "color2": [0.1, 0.1, 0.9], "repeat": 10}}
    a = SceneRenderer(Scene(obstacles=[plain]), robot=PANDA).render(Q)["front"]
    b = SceneRenderer(Scene(obstacles=[textured]), robot=PANDA).render(Q)["front"]
    assert (a != b).any(axis=-1).mean() > 0.02
    points = np.random.default_rng(0).uniform(-1, 1, (100, 3))
    assert np.array_equal(scene_distance(Scene(obstacles=[plain]), points),
                          scene_distance(Scene(obstacles=[textured]), points))


def test_flat_tiny_and_degenerate_meshes_render():
    """Every mesh a scene may hold is drawn: a panel (flat: no volume), one triangle (three
    vertices: MuJoCo wants four) and one with no area at all (nothing to draw) beside a box."""
    from viik.scenes import Scene

    panel = {"type": "mesh", "vertices": [[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0.3, 0.3, 0]],
             "faces": [[0, 1, 2], [1, 3, 2]], "position": [0.35, -0.15, 0.3], "color": [1, 0, 0]}
    triangle = {"type": "mesh", "vertices": [[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0]], "faces": [[0, 1, 2]],
                "position": [-0.5, 0.2, 0.4], "color": [0, 1, 0]}
    point = {"type": "mesh", "vertices": [[0.1, 0.1, 0.1]] * 3, "faces": [[0, 1, 2]]}
    empty = SceneRenderer(Scene(obstacles=[]), robot=PANDA).render(Q)
    views = SceneRenderer(Scene(obstacles=[panel, triangle, point]), robot=PANDA).render(Q)
    red = (views["top"][..., 0] > 150) & (views["top"][..., 1] < 80)
    assert red.sum() > 50 and not ((empty["top"][..., 0] > 150) & (empty["top"][..., 1] < 80)).any()
    assert any((views[k] != empty[k]).any() for k in views)
