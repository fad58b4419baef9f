"""The scene field: projection into the rig, data generation, training, conditioning the flow."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.conftest import tiny_field
from viik.collision.sdf import scene_distance
from viik.robot import PANDA
from viik.scenes import Scene, generate_workcell
from viik.training.field_data import FIELD_BOX, FieldDataSpec, generate_field_data, load_field_data, sample_query_points
from viik.vision.render import DEFAULT_RIG, render_views
from viik.vision.scene_field import GridSpec, SceneField

FOLDED = np.array([0.0, -1.5, 0.0, -2.9, 0.0, 1.5, 0.8])


def _rig_tensors(rig=DEFAULT_RIG):
    K, T = rig.arrays()
    return torch.from_numpy(K)[None], torch.from_numpy(T)[None]


def test_projection_lands_on_the_rendered_object():
    """A red ball rendered by MuJoCo is where the field's camera model projects its centre."""
    centre = [0.5, 0.3, 0.4]
    scene = Scene(obstacles=[{"type": "sphere", "radius": 0.05, "position": centre, "color": [1, 0, 0]}])
    views = render_views(scene, FOLDED, robot=PANDA)
    K, T = _rig_tensors()
    uv, inside, depth, ray = SceneField()._project(K, T, torch.tensor([[centre]], dtype=torch.float32), (128, 128))
    for k, name in enumerate(DEFAULT_RIG.names):
        red = (views[name][..., 0] > 150) & (views[name][..., 1] < 80)
        ys, xs = np.nonzero(red)
        pixel = (uv[0, k, 0].numpy() + 1) / 2 * 128
        assert inside[0, k, 0] == 1 and len(xs) > 5
        assert abs(pixel[0] - (xs.mean() + 0.5)) < 1.5 and abs(pixel[1] - (ys.mean() + 0.5)) < 1.5, name
        # the ray runs from the camera to the point, in the base frame
        direction = np.subtract(centre, DEFAULT_RIG.views[k].position)
        np.testing.assert_allclose(ray[0, k, 0].numpy(), direction / np.linalg.norm(direction), atol=1e-5)
    behind = SceneField()._project(K, T, torch.tensor([[[3.0, 0.0, 1.0]]]), (128, 128))[1]   # behind the front camera
    assert behind[0, 0, 0] == 0


def test_the_field_ignores_view_order_and_padding():
    """Pooling over views: the same views in another order, or with padded views masked off,
    give the same distances; a view that sees nothing of a point does not count it."""
    torch.manual_seed(0)
    field = tiny_field()
    images = torch.randint(0, 256, (1, 4, 3, 128, 128), dtype=torch.uint8)
    K, T = _rig_tensors()
    points = torch.rand(1, 64, 3) - torch.tensor([0.2, 0.5, 0.0])
    with torch.no_grad():
        d, n = field(images, K, T, points)
        order = torch.tensor([2, 0, 3, 1])
        d2, n2 = field(images[:, order], K[:, order], T[:, order], points)
        padded = torch.cat([images, torch.zeros_like(images[:, :2])], 1)
        K6, T6 = torch.cat([K, K[:, :2]], 1), torch.cat([T, T[:, :2]], 1)
        d3, n3 = field(padded, K6, T6, points, torch.tensor([[1, 1, 1, 1, 0, 0]], dtype=torch.float32))
    torch.testing.assert_close(d, d2, atol=1e-5, rtol=0)
    torch.testing.assert_close(d, d3, atol=1e-5, rtol=0)
    assert torch.equal(n, n2) and torch.equal(n, n3) and n.max() <= 4


def test_given_calibration_has_the_asked_size():
    from viik.training.train_field import given_calibration

    T = np.stack([v.extrinsics for v in DEFAULT_RIG.views])
    rng = np.random.default_rng(0)
    moved = np.linalg.inv(given_calibration(np.repeat(T[None], 200, 0), rng, 0.02, 1.0).astype(np.float64))
    shift = np.linalg.norm(moved[..., :3, 3] - T[None, :, :3, 3], axis=-1)
    cos = (np.einsum("svij,vij->sv", moved[..., :3, :3], T[:, :3, :3]) - 1) / 2
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert shift.max() <= 0.02 + 1e-5 and shift.mean() == pytest.approx(0.01, abs=0.002)
    assert angle.max() <= 1.0 + 1e-3 and angle.mean() == pytest.approx(0.5, abs=0.1)


def test_query_points_mix_where_the_service_asks():
    scene = generate_workcell(3)
    points = sample_query_points(scene, np.random.default_rng(0), 1200, FOLDED)
    lo, hi = FIELD_BOX
    assert points.shape == (1200, 3) and (points >= lo).all() and (points <= hi).all()
    near = np.abs(scene_distance(scene, points)) < 0.06
    assert near.mean() > 0.3   # a uniform draw in the box gives far fewer


@pytest.fixture(scope="module")
def field_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("field-data")
    spec = FieldDataSpec(scenes=3, builtin_image_sets=0, image_sets=2, points=512, n_labels=300, scenes_per_shard=2,
                         processes=1)
    generate_field_data(out, spec, log=lambda *_: None)
    return out, spec


def test_field_data_is_deterministic_and_resumes(field_data, tmp_path):
    out, spec = field_data
    data = load_field_data(out)
    assert data.images.shape == (6, 6, 3, 128, 128) and data.points.shape == (6, 512, 3)
    assert ((data.n_views >= 2) & (data.n_views <= 6)).all()
    for i, n in enumerate(data.n_views):   # views past n_views are padding
        assert not data.images[i, n:].any() and data.images[i, :n].reshape(n, -1).any(axis=1).all()
        for K in data.intrinsics[i, :n]:   # every view at the working resolution, centre in the image
            assert 0 < K[0, 2] < 128 and 0 < K[1, 2] < 128
    assert len(data.scenes) == 3 and data.q.shape == (900, 7) and set(data.image_scene) == {0, 1, 2}
    scene = Scene.model_validate_json(data.scenes[1])
    exact = scene_distance(scene, data.points[2].astype(np.float64))
    np.testing.assert_allclose(data.distance[2], np.clip(exact, -0.5, 0.5), atol=2e-3)
    # a second run into a fresh directory with one shard pre-made gives identical shards
    again = tmp_path / "again"
    again.mkdir()
    (again / "shard-0000.npz").write_bytes((out / "shard-0000.npz").read_bytes())
    generate_field_data(again, spec, log=lambda *_: None)
    with np.load(out / "shard-0001.npz") as a, np.load(again / "shard-0001.npz") as b:
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="other settings"):
        generate_field_data(again, FieldDataSpec(scenes=4, builtin_image_sets=0), log=lambda *_: None)


def test_a_dataset_from_a_later_workcell_has_the_whole_datasets_shards(field_data, tmp_path):
    """`--first-scene`: the shards from that workcell on, byte for byte those of the whole
    dataset (a later stage learns from workcells the earlier ones never saw), and only them."""
    out, spec = field_data
    tail = tmp_path / "tail"
    manifest = generate_field_data(tail, spec, log=lambda *_: None, first_scene=2)
    assert sorted(p.name for p in tail.glob("shard-*.npz")) == ["shard-0001.npz"] and manifest["shards"] == 1
    with np.load(out / "shard-0001.npz") as a, np.load(tail / "shard-0001.npz") as b:
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
    assert json.loads((tail / "manifest.json").read_text())["spec"]["first_scene"] == 2
    for bad in (1, 3, -2):
        with pytest.raises(ValueError, match="first_scene"):
            generate_field_data(tmp_path / f"bad{bad}", spec, log=lambda *_: None, first_scene=bad)


def test_a_lower_quantile_predicts_nearer_obstacles(field_data, tmp_path):
    """The pinball loss at tau = 0.2 against the median's (tau = 0.5) from the same start and
    draws predicts lower distances (the median's loss is the weighted L1: pinball's doctest)."""
    from viik.training.train_field import FieldTrainConfig, load_field_checkpoint, train_field

    out, _ = field_data
    data = load_field_data(out)
    points = torch.from_numpy(data.points[:2].astype(np.float32))
    means = {}
    for tau in (0.5, 0.2):
        cfg = FieldTrainConfig(data=str(out), out=str(tmp_path / f"q{tau}"), total_steps=40, sets=2, points=256,
                               threads=1, validate_every=1000, val_scenes=1, warmup_steps=5, lr=3e-3, quantile=tau,
                               model={"width": 8, "view_features": 8, "hidden": 32, "frequencies": 2})
        train_field(cfg, log=lambda *_: None)
        model, _ = load_field_checkpoint(tmp_path / f"q{tau}" / "field-checkpoint.pt")
        from viik.training.train_field import true_rig

        with torch.no_grad():
            means[tau] = float(np.mean([model(*true_rig(data, i), points[i:i + 1])[0].mean() for i in range(2)]))
    assert means[0.2] < means[0.5] - 0.005, means
    with pytest.raises(ValueError, match="quantile"):
        train_field(FieldTrainConfig(data=str(out), out=str(tmp_path / "bad"), total_steps=1, quantile=1.0),
                    log=lambda *_: None)


def test_field_training_lowers_the_error_and_resumes(field_data, tmp_path):
    from viik.training.train_field import FieldTrainConfig, load_field_checkpoint, train_field

    out, _ = field_data
    cfg = FieldTrainConfig(data=str(out), out=str(tmp_path / "run"), total_steps=60, sets=2, points=256, threads=1,
                           validate_every=30, val_scenes=1, warmup_steps=5, lr=3e-3,
                           model={"width": 8, "view_features": 8, "hidden": 32, "frequencies": 2})
    summary = train_field(cfg, log=lambda *_: None)
    _, ckpt = load_field_checkpoint(tmp_path / "run" / "field-checkpoint.pt")
    assert summary["step"] == 60 and len(ckpt["history"]) == 2
    assert ckpt["history"][1]["val_l1_mm"] < ckpt["history"][0]["val_l1_mm"] + 1e-9 or \
        ckpt["history"][1]["train_loss"] < ckpt["history"][0]["train_loss"]
    assert ckpt["trained_workcells"] == [0, 1]      # workcell 2 validates
    # a resumed stage keeps what the earlier stages learnt from (the calibration's guard)
    ckpt["trained_workcells"] = [7]
    torch.save(ckpt, tmp_path / "run" / "field-checkpoint.pt")
    cfg.total_steps = 70
    assert train_field(cfg, log=lambda *_: None)["step"] == 70
    assert load_field_checkpoint(tmp_path / "run" / "field-checkpoint.pt")[1]["trained_workcells"] == [0, 1, 7]
    # `viik field validate` reports what train_field.validate computes on the validation workcells
    from viik.training.train_field import split_image_sets, validate

    path = tmp_path / "run" / "field-checkpoint.pt"
    r = subprocess.run([sys.executable, "-m", "viik.cli", "field", "validate", "--checkpoint", str(path), "--data",
                        str(out), "--val-scenes", "1", "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    reported = json.loads(r.stdout)
    model, _ = load_field_checkpoint(path)
    direct = validate(model, load_field_data(out), split_image_sets(load_field_data(out), 1)[1], max_grids=40)
    assert reported["step"] == 70 and reported["val_l1_mm"] == pytest.approx(direct["val_l1_mm"], rel=1e-4)


def test_validation_holds_out_the_calibration_workcells_in_a_larger_dataset():
    """A later stage's dataset beyond the calibration range still validates on (and never
    trains on) the calibration workcells; a dataset without them holds out its last ones."""
    from types import SimpleNamespace

    from viik.training.field_data import CALIBRATION_SEEDS
    from viik.training.train_field import split_image_sets, workcell_seeds

    def dataset(seeds):
        scenes = [json.dumps({"name": f"workcell-{s}"}, separators=(",", ":")) for s in seeds]
        scenes.append(json.dumps({"name": "env-1"}, separators=(",", ":")))
        return SimpleNamespace(scenes=np.array(scenes), image_scene=np.repeat(np.arange(len(scenes)), 2))

    big = dataset([*range(1950, 2010)])                  # calibration 1960-1999 in the middle
    train, val = split_image_sets(big, 40)
    assert workcell_seeds(big, val) == list(CALIBRATION_SEEDS)
    assert not set(workcell_seeds(big, train)) & set(CALIBRATION_SEEDS)
    assert len(train) + len(val) == len(big.image_scene) and 2 * 21 == len(train)   # 20 workcells + env-1
    small = dataset(range(10))
    train, val = split_image_sets(small, 3)
    assert workcell_seeds(small, val) == [7, 8, 9]
    assert split_image_sets(big, 0)[1].size == 0


def test_conditioning_starts_exactly_at_the_old_flow(field_data, tmp_path):
    """Warm start: the scene code is initialised to the old constant feature, so every grid
    gives the old model's likelihood before training; training then moves it."""
    from tests.conftest import tiny_model
    from viik.training.finetune import FinetuneConfig, _warm_start, blank_grid, condition_on_field
    from viik.training.train import load_checkpoint

    out, _ = field_data
    old = tiny_model(pathway="mbconv")
    torch.save({"model": old.state_dict(), "model_config": old.config.to_dict(), "step": 5, "wall_seconds": 1.0,
                "rig": DEFAULT_RIG.to_json()}, tmp_path / "flow.pt")
    field = tiny_field()
    torch.save({"model": field.state_dict(), "model_config": field.config.to_dict(),
                "step": 0, "wall_seconds": 0.0, "history": []}, tmp_path / "field.pt")
    new, _ = _warm_start(tmp_path / "flow.pt")
    x, pose = torch.randn(16, 10), torch.tensor([[0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]]).repeat(16, 1)
    eps = torch.randn(16, old.config.latent_dim)
    with torch.no_grad():
        h_old = old.image_feature(torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8))
        wall = torch.from_numpy(blank_grid())[None] - 0.1
        for grid in (torch.from_numpy(blank_grid())[None], wall):
            torch.testing.assert_close(new.log_prob(x, new.image_feature(grid), pose, eps),
                                       old.log_prob(x, h_old, pose, eps))
    cfg = FinetuneConfig(flow_checkpoint=str(tmp_path / "flow.pt"), field_checkpoint=str(tmp_path / "field.pt"),
                         data=str(out), out=str(tmp_path / "ft"), total_steps=8, batch=32, threads=1,
                         validate_every=4, warmup_steps=2, val_scenes=1)
    assert condition_on_field(cfg, log=lambda *_: None)["step"] == 8
    model, ckpt = load_checkpoint(tmp_path / "ft" / "checkpoint.pt")
    assert model.config.pathway == "field" and ckpt["step"] == 8
    assert model.encoder.project.weight.abs().max() > 0   # the scene code now reads the grid
    assert json.loads(json.dumps(ckpt["history"]))[0]["base_steps"] == 5
    # A flow already conditioned on a field continues from its weights as they are (the
    # second-stage field's fine-tune), on a schedule of its own: step 0 is exactly that flow.
    cont, _ = _warm_start(tmp_path / "ft" / "checkpoint.pt")
    for name, value in model.state_dict().items():
        torch.testing.assert_close(cont.state_dict()[name], value)
    again = FinetuneConfig(**{**cfg.__dict__, "flow_checkpoint": str(tmp_path / "ft" / "checkpoint.pt"),
                              "out": str(tmp_path / "ft2"), "total_steps": 4})
    assert condition_on_field(again, log=lambda *_: None)["step"] == 4
    history = load_checkpoint(tmp_path / "ft2" / "checkpoint.pt")[1]["history"]
    assert history[0]["base_steps"] == 8 and history[0]["base_pathway"] == "field"


def test_grid_covers_the_box():
    spec = GridSpec.over_box(*FIELD_BOX, 0.05)
    assert spec.shape == (43, 43, 31)
    assert GridSpec.from_json(spec.to_json()) == spec
