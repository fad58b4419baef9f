"""Scene format: round trip, validation errors that name the field, built-ins, generator."""

import base64
import io
import json

import numpy as np
import pytest
import trimesh
from pydantic import ValidationError

from viik.scenes import FAMILIES, Scene, builtin_scene_ids, generate_scene, load_scene, scene_hash


def test_builtin_scenes_load_and_round_trip():
    assert builtin_scene_ids() == [f"env-{i}" for i in range(1, 11)]
    for sid in builtin_scene_ids():
        scene = load_scene(sid)
        again = Scene.model_validate_json(scene.model_dump_json())
        assert again == scene and scene_hash(again) == scene_hash(scene)
        assert scene.family in FAMILIES and scene.clutter in ("low", "medium", "high")


def test_generator_is_seeded_and_covers_every_family():
    for family in FAMILIES:
        a, b = generate_scene(family, 5, "medium"), generate_scene(family, 5, "medium")
        assert a == b
        assert generate_scene(family, 6, "medium") != a
    with pytest.raises(ValueError, match="unknown scene family"):
        generate_scene("garage", 0)


def _error(payload) -> str:
    with pytest.raises(ValidationError) as info:
        Scene.model_validate(payload)
    return str(info.value)


@pytest.mark.parametrize(
    "obstacle, where",
    [
        ({"type": "box", "size": [-0.1, 0.1, 0.1]}, "size"),
        ({"type": "sphere", "radius": float("nan")}, "radius"),
        ({"type": "sphere", "radius": 0.1, "position": [0, float("inf"), 0]}, "position"),
        ({"type": "torus", "radius": 0.1}, "torus"),
        ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": []}, "faces"),
        ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, float("nan")], [0, 1, 0]], "faces": [[0, 1, 2]]},
         "vertices"),
        ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 7]]}, "index out of range"),
        ({"type": "mesh", "data": "!!notbase64!!", "format": "stl"}, "base64"),
        ({"type": "box", "size": [0.1, 0.1, 0.1], "orientation": {"w": 0, "x": 0, "y": 0, "z": 0}}, "orientation"),
        ({"type": "box", "size": [0.1, 0.1, 0.1], "path": "/etc/passwd"}, "path"),
    ],
)
def test_invalid_obstacles_name_the_field(obstacle, where):
    assert where in _error({"obstacles": [obstacle]})


def test_mesh_from_base64_stl_and_inline_agree():
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    buffer = io.BytesIO()
    box.export(buffer, file_type="stl")
    encoded = Scene.model_validate({"obstacles": [{"type": "mesh", "format": "stl",
                                                   "data": base64.b64encode(buffer.getvalue()).decode()}]})
    v, f = encoded.obstacles[0].triangles()
    assert len(f) == 12 and np.allclose(np.abs(v).max(), 0.1)
    inline = Scene.model_validate({"obstacles": [{"type": "mesh", "vertices": box.vertices.tolist(),
                                                  "faces": box.faces.tolist()}]})
    assert len(inline.obstacles[0].triangles()[1]) == 12


def test_non_unit_quaternion_is_normalised():
    scene = Scene.model_validate({"obstacles": [{"type": "box", "size": [0.1, 0.1, 0.1],
                                                 "orientation": {"w": 2, "x": 0, "y": 0, "z": 0}}]})
    assert scene.obstacles[0].orientation.w == 1.0


def test_unknown_scene_id_is_named():
    with pytest.raises(ValueError, match="env-99"):
        load_scene("env-99")


def test_scene_json_files_are_versioned():
    for sid in builtin_scene_ids():
        assert json.loads(load_scene(sid).model_dump_json())["version"] == 1


def test_unseen_scenes_are_not_training_scenes():
    from viik.scenes import default_training_scenes, unseen_test_scenes

    train = {scene_hash(s) for s in default_training_scenes()}
    unseen = unseen_test_scenes()
    assert len(train) == 30 and len(unseen) == 5
    assert not train & {scene_hash(s) for s in unseen}
    assert {s.family for s in unseen} == set(FAMILIES)


def test_scene_json_is_pydantics_text_and_keys_do_not_change():
    """scene_json (orjson over model_dump) writes exactly what model_dump_json writes, for every
    kind of obstacle, names, colours, odd floats and meshes inline and as data: the cache keys
    (scene_cache_key) of a scene are what they were."""
    import hashlib

    from viik.scenes.scene import SCENE_CACHE_KEY_PREFIX, scene_cache_key, scene_json

    box = trimesh.creation.box((0.1, 0.2, 0.3))
    scene = Scene(obstacles=[
        {"type": "box", "size": [1e-7, 0.5, 2.0], "position": [-0.0, 1e-12, 99.999999], "name": "ünïcode \"q\""},
        {"type": "sphere", "radius": 0.1, "orientation": {"w": 0.3, "x": 0.1, "y": -0.2, "z": 0.9}, "color": [1, 0, 0, 0.5]},
        {"type": "cylinder", "radius": 0.05, "length": 0.4},
        {"type": "capsule", "radius": 0.04, "length": 0.3, "position": [1 / 3, 2 / 3, 0.1]},
        {"type": "mesh", "vertices": box.vertices.tolist(), "faces": box.faces.tolist(), "scale": 1.5},
        {"type": "mesh", "data": base64.b64encode(box.export(file_type="stl")).decode(), "format": "stl"},
    ])
    for s in (scene, load_scene("env-1"), Scene(obstacles=[])):
        assert scene_json(s) == s.model_dump_json()
        assert scene_cache_key(s) == SCENE_CACHE_KEY_PREFIX + hashlib.sha256(s.model_dump_json().encode()).hexdigest()
        assert Scene.model_validate_json(scene_json(s)) == s
