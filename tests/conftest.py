"""Shared fixtures: a tiny exported model built on the fly (random weights, real graphs)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parent.parent
# VIIK_TEST_MODEL_DIR lets a candidate model stand in for the shipped one before it replaces it.
SHIPPED_MODEL = Path(os.environ.get("VIIK_TEST_MODEL_DIR", REPO / "models" / "viik-panda-default"))
TINY_CONFIG = {"blocks": 2, "hidden": 32, "latent_blocks": 1, "latent_hidden": 32, "latent_dim": 8, "feature_dim": 16,
               "pathway": "field"}
TINY_FIELD = {"width": 8, "view_features": 8, "hidden": 16, "frequencies": 2}


def tiny_field(seed: int = 0):
    from viik.vision.scene_field import SceneField, SceneFieldConfig

    torch.manual_seed(seed)
    return SceneField(SceneFieldConfig(**TINY_FIELD))


def tiny_model(seed: int = 0, **overrides):
    from viik.sampler.model import ModelConfig, VisionFlow

    torch.manual_seed(seed)
    model = VisionFlow(ModelConfig(**{**TINY_CONFIG, **overrides}))
    # Zero-initialised output layers make a new flow the identity: perturb every weight so
    # that parity and invertibility are tested on a non-trivial map.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    from viik.export import export_model, parity_check, write_model_card
    from viik.export.cli import field_card_section
    from viik.robot import PANDA
    from viik.training.field_data import FIELD_BOX
    from viik.training.train_field import GRID_STEP
    from viik.vision.render import DEFAULT_RIG
    from viik.vision.scene_field import GridSpec

    model, field = tiny_model(), tiny_field()
    spec = GridSpec.over_box(*FIELD_BOX, GRID_STEP)
    out = tmp_path_factory.mktemp("tiny-model")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        files = export_model(model, out, field, spec)
    write_model_card(out, "tiny-test-model", files, model.config.to_dict(), DEFAULT_RIG.to_json(),
                     {"steps": 0}, None, parity_check(model, out, field=field, spec=spec),
                     scene_field=field_card_section(field, spec, {"steps": 0}, 0.0), robot=PANDA)
    return out


@pytest.fixture(scope="session")
def rendered_views(tmp_path_factory) -> Path:
    """env-3 rendered by the CLI, exactly as a user would send it."""
    from viik.cli import main

    out = tmp_path_factory.mktemp("views")
    assert main(["scenes", "render", "env-3", "--out", str(out), "--seed", "1"]) == 0
    return out


@pytest.fixture(scope="module")
def engine(tiny_model_dir):
    """The tiny model's engine, warmed up (one per test module)."""
    from viik.inference import Engine

    engine = Engine(tiny_model_dir, threads=1, cache_size=8)
    engine.warm_up()
    return engine


@pytest.fixture(scope="module")
def images(rendered_views) -> dict[str, str]:
    """The rendered env-3 views as base64 text per view name."""
    import base64
    import json

    meta = json.loads((rendered_views / "views.json").read_text())
    return {name: base64.b64encode((rendered_views / f).read_bytes()).decode() for name, f in meta["views"].items()}
