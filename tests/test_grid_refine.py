"""The grid refiner: identity at the start, its data, its training, and its place in encoder.onnx."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from tests.conftest import tiny_field, tiny_model
from viik.field_data import FIELD_BOX
from viik.grid import GridSpec, grid_points
from viik.grid_refine import (GridRefiner, GridRefinerConfig, RefineTrainConfig, build_refine_data,
                              load_refine_data, load_refiner_checkpoint, refine_validation, train_grid_refiner)
from viik.scenes import Scene
from viik.sdf import scene_distance
from viik.train_field import GRID_STEP

SPEC = GridSpec.over_box(*FIELD_BOX, GRID_STEP)


def _perturbed(refiner: GridRefiner, seed: int = 0) -> GridRefiner:
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in refiner.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return refiner.eval()


def test_a_new_refiner_is_the_identity_on_any_grid_shape():
    refiner = GridRefiner(GridRefinerConfig(width=4)).eval()
    grid = 0.2 * torch.rand(2, 11, 9, 6) - 0.05
    with torch.no_grad():
        out = refiner(grid)
    assert out.shape == grid.shape
    torch.testing.assert_close(out, grid.clamp(-0.15, 0.15))     # clipped to the truncation
    with torch.no_grad():
        moved = _perturbed(refiner)(grid)
    assert moved.shape == grid.shape and (moved - grid.clamp(-0.15, 0.15)).abs().max() > 1e-3


@pytest.fixture(scope="module")
def refine_data(field_data, tmp_path_factory):
    from viik.render import DEFAULT_RIG

    root, _ = field_data
    field = tiny_field(seed=5).eval()
    ckpt = tmp_path_factory.mktemp("field") / "field-checkpoint.pt"
    torch.save({"model": field.state_dict(), "model_config": field.config.to_dict(), "rig": DEFAULT_RIG.to_json()},
               ckpt)
    out = tmp_path_factory.mktemp("grids")
    assert build_refine_data(root, ckpt, out, SPEC, threads=1, log=lambda *_: None) == 2
    return root, field, out


def test_refine_data_is_the_fields_grid_and_the_exact_distance_and_resumes(refine_data):
    from viik.field_data import load_field_data

    root, field, out = refine_data
    data, fdata = load_refine_data(out), load_field_data(root)
    assert data.predicted.shape == (6, *SPEC.shape) and data.exact.shape == (3, *SPEC.shape)
    np.testing.assert_array_equal(data.image_scene, fdata.image_scene)
    with torch.no_grad():
        grid = field.grid(torch.from_numpy(fdata.images[3:4]), SPEC)[0].numpy()
    np.testing.assert_allclose(data.predicted[3], grid, atol=2e-3)               # float16
    scene = Scene.model_validate_json(data.scenes[2])
    exact = np.clip(scene_distance(scene, grid_points(SPEC)), -0.15, 0.15).reshape(SPEC.shape)
    np.testing.assert_allclose(data.exact[2], exact, atol=2e-3)
    assert data.spec == SPEC
    assert build_refine_data(root, out / "missing.pt", out, SPEC, log=lambda *_: None) == 0   # all shards done


def test_training_learns_a_systematic_error_and_resumes(refine_data, tmp_path):
    """The field's grids shifted by -3 cm with noise: the refiner must take most of it back
    on the held-out workcell, and a resumed run continues the same schedule."""
    _, _, out = refine_data
    data = load_refine_data(out)
    rng = np.random.default_rng(0)
    biased = tmp_path / "biased"
    biased.mkdir()
    predicted = np.clip(data.exact[data.image_scene] - 0.03 + rng.normal(0, 0.003, data.predicted.shape), -0.15, 0.15)
    np.savez(biased / "grids-0000.npz", predicted=predicted.astype(np.float16), exact=data.exact,
             image_scene=data.image_scene, scenes=np.array(data.scenes), spec=json.dumps(SPEC.to_json()))
    cfg = RefineTrainConfig(data=str(biased), out=str(tmp_path / "run"), total_steps=40, batch=2, crop=(16, 16, 16),
                            lr=1e-2, warmup_steps=2, threads=1, validate_every=20, val_scenes=1, model={"width": 4})
    assert train_grid_refiner(cfg, log=lambda *_: None)["step"] == 40
    model, ckpt = load_refiner_checkpoint(tmp_path / "run" / "refiner-checkpoint.pt")
    last = ckpt["history"][-1]
    assert last["field_mae_mm"] > 25 and last["refined_mae_mm"] < 0.5 * last["field_mae_mm"], last
    assert refine_validation(model, load_refine_data(biased), np.array([4, 5])) == pytest.approx(
        {k: v for k, v in last.items() if k.endswith("mae_mm")}, rel=1e-4)         # workcell 2 validated
    cfg.total_steps = 50
    assert train_grid_refiner(cfg, log=lambda *_: None)["step"] == 50
    # the CLI trains the same thing
    r = subprocess.run([sys.executable, "-m", "viik.cli", "field", "refine-train", "--data", str(biased), "--out",
                        str(tmp_path / "cli"), "--total-steps", "3", "--batch", "2", "--threads", "1",
                        "--val-scenes", "1", "--model", '{"width": 4}'], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert load_refiner_checkpoint(tmp_path / "cli" / "refiner-checkpoint.pt")[1]["step"] == 3


def test_encoder_scores_the_refined_grid_and_conditions_the_flow_on_the_fields(tmp_path):
    import onnxruntime as ort

    from viik.export import export_model, parity_check

    model, field = tiny_model(), tiny_field(seed=3)
    refiner = _perturbed(GridRefiner(GridRefinerConfig(width=4)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_model(model, tmp_path / "plain", field, SPEC)
        export_model(model, tmp_path / "refined", field, SPEC, refiner)
    assert max(parity_check(model, tmp_path / "refined", field=field, spec=SPEC, refiner=refiner).values()) < 1e-4
    images = np.random.default_rng(0).integers(0, 256, (1, 4, 3, 128, 128), dtype=np.uint8)
    plain = ort.InferenceSession(str(tmp_path / "plain" / "encoder.onnx")).run(None, {"images": images})
    refined = ort.InferenceSession(str(tmp_path / "refined" / "encoder.onnx")).run(None, {"images": images})
    np.testing.assert_allclose(refined[0], plain[0], atol=1e-5)       # the flow's code: the field's own grid
    with torch.no_grad():
        expected = refiner(torch.from_numpy(plain[1])).numpy()
    np.testing.assert_allclose(refined[1], expected, atol=1e-4)
    assert np.abs(refined[1] - plain[1]).max() > 1e-3


def test_a_refiner_needs_a_field_model(tmp_path):
    from viik.export import export_model

    with pytest.raises(ValueError, match="refiner needs a 'field' model"):
        export_model(tiny_model(pathway="mbconv"), tmp_path, refiner=GridRefiner(GridRefinerConfig(width=4)))
