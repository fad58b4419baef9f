"""The committed default model: it loads, its hashes match, and it answers a real request."""

import json

import numpy as np
import pytest

from export import load_model_card
from tests.conftest import SHIPPED_MODEL
from tests.test_robot import reference_tcp

pytestmark = pytest.mark.skipif(not (SHIPPED_MODEL / "model.json").exists(), reason="no shipped model yet")


def test_card_and_hashes():
    card = load_model_card(SHIPPED_MODEL)
    assert card["model_id"] == "viik-panda-default"
    assert card["training"]["steps"] > 0 and card["evaluation"]
    for entry in card["files"].values():
        assert (SHIPPED_MODEL / entry["path"]).stat().st_size < 50 * 1024 * 1024


def test_rendered_request_gets_1000_refined_solutions(rendered_views):
    from service.engine import Engine, pose_matrix
    from service.images import cache_key, decode_views

    engine = Engine(SHIPPED_MODEL, threads=1)
    meta = json.loads((rendered_views / "views.json").read_text())
    files = {n: (rendered_views / f).read_bytes() for n, f in meta["views"].items()}
    h, _ = engine.encode(decode_views(files, engine.rig), cache_key(files, engine.rig, base64_encoded=False))
    q_goal = np.array([0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5])
    T = reference_tcp(q_goal)
    position = T[:3, 3]
    from viik.robot import matrix_to_quaternion

    target = pose_matrix(position, matrix_to_quaternion(T[None, :3, :3])[0])
    [result], _ = engine.solve(h, [target], 1000, refine=True, verify=True, scene=None, seed=0)
    assert len(result.configurations) == 1000
    fk_error = np.array([np.linalg.norm(reference_tcp(q)[:3, 3] - position) for q in result.configurations])
    assert (fk_error <= 1e-3).mean() >= 0.95
