"""`viik evaluate-rigs`: its protocol on the tiny model (figures are the shipped model's, in docs/rig.md)."""

import json

import numpy as np

from viik.evaluation.rig_evaluation import CONDITIONS, colour_response, evaluate_rigs, evaluation_workcells, markdown_table


def test_colour_response_is_a_gain_and_a_gamma():
    image = np.full((4, 4, 3), 128, np.uint8)
    out = colour_response(image, np.random.default_rng(0)).astype(float)
    assert out.shape == image.shape and not np.allclose(out[..., 0], out[..., 1])
    assert ((out >= 255 * (0.8 * 128 / 255) ** 1.25 - 1) & (out <= 255 * min(1, 1.25 * 128 / 255) ** 0.8 + 1)).all()


def test_mesh_workcells_have_meshes():
    assert all(any(o.type == "mesh" for o in s.obstacles) for s in evaluation_workcells(3, meshes=True))


def test_the_protocol_counts_goals_and_their_fcl_verdicts(tiny_model_dir, tmp_path):
    conditions = tuple(c for c in CONDITIONS if c.name in ("random 2-view rigs", "calibration error 5 cm / 2 deg"))
    result = evaluate_rigs(tiny_model_dir, tmp_path, scenes=1, targets=2, samples=20, conditions=conditions,
                           threads=1, log=lambda *_: None)
    for name, entry in result["conditions"].items():
        (row,) = entry["workcells"]
        assert row["targets"] == 2 and 0 <= row["colliding_goals"] <= row["goals"] <= 40
        assert row["views"] == (2 if "2-view" in name else 4)
        assert 0 <= entry["summary"]["at_least_half_pct"] <= 100
    assert json.loads((tmp_path / "rigs.json").read_text())["conditions"].keys() == result["conditions"].keys()
    assert "| random 2-view rigs |" in markdown_table(result)
