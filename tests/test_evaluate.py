"""viik evaluate on a tiny exported model; the metric helpers on hand-made cases."""

import json

import numpy as np

from viik.evaluate import diversity, evaluate_model, iou


def test_diversity_and_iou():
    q = np.zeros((4, 7))
    q[1, 0] = 0.004   # same 0.01 rad cell as row 0
    q[2, 0] = 0.02
    q[3, 6] = 1.0
    assert diversity(q) == 0.75
    assert iou(np.array([True, True, False]), np.array([True, False, False])) == 0.5
    assert iou(np.zeros(3, bool), np.zeros(3, bool)) == 1.0


def test_evaluate_writes_json_and_markdown(tiny_model_dir, tmp_path):
    result = evaluate_model(tiny_model_dir, tmp_path, poses=2, samples=60, threads=1, scenes=["env-8"], unseen=False)
    row = result["scenes"][0]
    for key in ("position_error_mm_mean", "angular_error_deg_mean", "refined_within_1mm_0.5deg_pct",
                "self_collision_pred_free_pct", "env_collision_pred_free_pct", "base_env_collision_pct",
                "self_iou", "env_iou", "diversity_pct", "sample_ms_per_1000", "refine_ms_per_1000"):
        assert key in row
    assert 0 <= row["refined_within_1mm_0.5deg_pct"] <= 100 and row["position_error_mm_mean"] > 0
    stored = json.loads((tmp_path / "evaluation.json").read_text())
    assert stored["summary"]["protocol"]["samples_per_pose"] == 60
    assert "| env-8 |" in (tmp_path / "evaluation.md").read_text()
