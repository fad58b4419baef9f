"""The viik CLI: scenes list/show/render, clear errors for bad arguments."""

import json

import numpy as np
import pytest
from PIL import Image

from viik.cli import main


def test_scenes_list_prints_ten_scenes_with_rates(capsys):
    assert main(["scenes", "list", "--samples", "300", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["scene"] for r in rows] == [f"env-{i}" for i in range(1, 11)]
    assert all(0.0 < r["env_collision_rate"] < 1.0 for r in rows)


def test_scenes_show_writes_one_picture(tmp_path):
    out = tmp_path / "env-3.png"
    assert main(["scenes", "show", "env-3", "--out", str(out)]) == 0
    assert Image.open(out).size == (4 * 128, 128)


def test_scenes_render_writes_views_and_index(rendered_views):
    meta = json.loads((rendered_views / "views.json").read_text())
    assert set(meta["views"]) == {"front", "left", "right", "top"}
    for file in meta["views"].values():
        assert np.asarray(Image.open(rendered_views / file)).shape == (128, 128, 3)
    assert len(meta["robot_configuration"]) == 7


@pytest.mark.parametrize("argv, message", [
    (["scenes", "show", "env-42", "--out", "x.png"], "env-42"),
    (["scenes", "render", "env-1", "--out", "d", "--config", "1 2 3"], "7 finite numbers"),
    (["scenes", "render", "env-1", "--out", "d", "--config", "0 0 0 0 0 0 0"], "outside the joint limits"),
    (["evaluate", "--model", "/nonexistent", "--out", "d"], "model.json"),
    (["field", "train", "--data", "/nonexistent", "--out", "d"], "no shard"),
    (["field", "condition", "--flow-checkpoint", "f.pt", "--field-checkpoint", "g.pt", "--data", "/nonexistent",
      "--out", "d"], "no shard"),
])
def test_bad_arguments_name_the_value(argv, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=message):
        main(argv)
