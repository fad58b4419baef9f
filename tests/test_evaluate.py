"""viik evaluate on a tiny exported model; the metric helpers on hand-made cases."""

import json

import numpy as np
import pytest

from viik.evaluation.evaluate import diversity, evaluate_model
from viik.evaluation.protocol import held_out_workcells
from viik.metrics import free_set_figures, roc_auc


def test_diversity():
    q = np.zeros((4, 7))
    q[1, 0] = 0.004   # same 0.01 rad cell as row 0
    q[2, 0] = 0.02
    q[3, 6] = 1.0
    assert diversity(q) == 0.75


def test_roc_auc_against_pair_counting():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=200).round(1)            # ties on purpose
    labels = rng.random(200) < 0.3
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean()
    assert abs(roc_auc(scores, labels) - pairs) < 1e-12
    assert roc_auc(labels.astype(float), labels) == 1.0
    assert roc_auc(-labels.astype(float), labels) == 0.0
    assert np.isnan(roc_auc(scores, np.zeros(200, bool)))


def test_free_set_figures():
    f = free_set_figures(np.array([True, True, False, False]), np.array([True, False, False, True]))
    assert f == {"collision_all": 0.5, "collision_predicted_free": 0.5, "predicted_free_share": 0.5, "kept_free": 0.5}


def test_held_out_workcells_cover_every_family_with_and_without_walls():
    scenes = held_out_workcells(12)
    assert len(scenes) == 12
    assert {s.family for s in scenes} == {"table", "bookshelf", "bin", "cage", "kitchen", "open"}
    walls = [any(o.name == "back_wall" for o in s.obstacles) for s in scenes]
    assert any(walls) and not all(walls)


def test_evaluate_writes_json_and_markdown(tiny_model_dir, tmp_path):
    result = evaluate_model(tiny_model_dir, tmp_path, poses=2, samples=40, threads=1, scenes=["env-8"], unseen=1)
    row = result["builtin"][0]
    for key in ("auc_mean", "env_all_pct", "env_pred_free_pct", "kept_free_pct", "base_env_pct", "flow_auc_mean",
                "other_env_pred_free_pct", "blank_env_pred_free_pct", "cfo_min_returned", "encode_ms",
                "score_ms_per_1000", "refined_ok_pct"):
        assert key in row
    assert row["other_images"] != "env-8"
    assert 0 <= row["refined_ok_pct"] <= 100 and row["poses"] == 2
    stored = json.loads((tmp_path / "evaluation.json").read_text())
    assert stored["protocol"]["samples"] == 40 and len(stored["unseen"]) == 1
    text = (tmp_path / "evaluation.md").read_text()
    assert "| env-8 |" in text and "**Ablation**" in text
    # bench.image_only_margin's sweep draws the evaluation's own targets and images: at the
    # card's margin it returns what the evaluation's "cfo no scene" column counted.
    from bench.image_only_margin import main as margin_bench
    from viik.evaluation.margin_calibration import image_only_margins
    from viik.inference.engine import Engine
    from viik.scenes import load_scene

    engine = Engine(tiny_model_dir, threads=1, cache_size=0)
    card, low = image_only_margins(engine, load_scene("env-8"), [None, -0.05], poses=2, samples=40, seed=12345)
    assert card["card_margin"] and card["margin_m"] == engine.env_margin and low["margin_m"] == -0.05
    assert card["mean_returned"] == row["cfo_mean_returned"] and card["targets"] == 2
    # every target is reachable, so each empty result says what its best candidate scored
    assert all(len(r["none_shortfall_m"]) == r["none_returned"] for r in (card, low))
    out = tmp_path / "margins.json"
    assert margin_bench(["--model", str(tiny_model_dir), "--scenes", "env-8", "--unseen", "0", "--poses", "2",
                         "--samples", "40", "--margins", "-0.05", "--threads", "1", "--json", str(out)]) == 0
    stored = json.loads(out.read_text())
    assert [r["margin_m"] for r in stored["rows"]] == [engine.env_margin, -0.05]
    assert stored["rows"][0]["returned"] == card["returned"] and "--json" in stored["command"]
    assert sum(r["targets"] for r in stored["summary"]) == 4


def test_calibration_refuses_workcells_the_field_learnt_from(tmp_path):
    """A margin chosen on scenes the field was trained on would be optimistic (a second stage of
    2026-12-15 trained on the first stage's calibration workcells 960-971)."""
    from tests.conftest import SHIPPED_MODEL
    from viik.evaluation.margin_calibration import calibrate_margin
    from viik.evaluation.protocol import EvaluationError
    from viik.training.field_data import CALIBRATION_SEEDS

    card = json.loads((SHIPPED_MODEL / "model.json").read_text())
    card["scene_field"]["training"]["trained_workcells"] = [[0, CALIBRATION_SEEDS[3] + 1]]
    (tmp_path / "model.json").write_text(json.dumps(card))
    with pytest.raises(EvaluationError, match=f"calibration workcells {CALIBRATION_SEEDS[0]}..{CALIBRATION_SEEDS[3]}"):
        calibrate_margin(tmp_path)
    card["scene_field"]["training"]["trained_workcells"] = [[0, CALIBRATION_SEEDS[0]]]
    (tmp_path / "model.json").write_text(json.dumps(card))
    with pytest.raises(EvaluationError, match="0.0123 m is not on the sweep's grid"):
        calibrate_margin(tmp_path, keep_margin=0.0123)


def test_the_shipped_margin_was_chosen_on_workcells_its_field_never_saw():
    from tests.conftest import SHIPPED_MODEL
    from viik.scenes import WORKCELL_TEST_SEEDS

    card = json.loads((SHIPPED_MODEL / "model.json").read_text())
    trained = card["scene_field"]["training"]["trained_workcells"]
    calibration = [int(name.removeprefix("workcell-")) for name in card["scene_field"]["score"]["calibration"]["scenes"]]
    assert len(calibration) >= 12
    for seed in calibration + [WORKCELL_TEST_SEEDS[0]]:
        assert not any(a <= seed < b for a, b in trained), seed


def test_field_error_bench_reads_the_exact_grid_and_the_model_on_the_same_configurations(tiny_model_dir, tmp_path):
    """bench.field_error: the exact distance sampled on the service's grid is within a few mm
    of the exact distance near obstacles (a misaligned grid or spec would be centimetres off),
    every source is judged on the same FCL-labelled configurations, and the JSON says how."""
    import doctest

    import bench.field_error as field_error

    assert doctest.testmod(field_error).failed == 0
    out = tmp_path / "field-error.json"
    assert field_error.main(["--model", str(tiny_model_dir), "--scenes", "env-5", "--unseen", "0", "--poses", "3",
                             "--per-target", "60", "--threads", "1", "--json", str(out)]) == 0
    stored = json.loads(out.read_text())
    g = stored["summary"]["builtin"]
    assert [r["scene"] for r in stored["summary"]["per_scene"]] == ["env-5"]
    assert set(g["sources"]) == {"exact", "exact_grid", tiny_model_dir.name} and g["configurations"] > 100
    assert 0 < g["env_collision_pct"] < 100       # env-5's closed-form solutions: some collide
    assert g["sources"]["exact_grid"]["near_error"]["mae_mm"] < 10 < g["sources"][tiny_model_dir.name]["near_error"]["mae_mm"]
    for source in g["sources"].values():
        assert all(0 <= v <= 100 for v in source["free_kept_pct_at_collision_rate"].values())
    assert "--per-target 60" in stored["command"]
