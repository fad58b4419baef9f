"""The committed default model: it loads, its hashes match, and it answers a real request."""

import json

import numpy as np
import pytest

from tests.conftest import SHIPPED_MODEL
from tests.test_robot import reference_tcp
from viik.export import load_model_card
from viik.inference.solve_options import SolveOptions
from viik.robot import PANDA

pytestmark = pytest.mark.skipif(not (SHIPPED_MODEL / "model.json").exists(), reason="no shipped model yet")


def test_card_and_hashes():
    card = load_model_card(SHIPPED_MODEL).to_json()
    assert card["model_id"] == "viik-panda-default"
    assert card["training"]["steps"] > 0 and card["evaluation"]
    assert card["architecture"]["pathway"] == "field" and card["scene_field"]["score"]["calibration"]
    for entry in card["files"].values():
        assert (SHIPPED_MODEL / entry["path"]).stat().st_size < 50 * 1024 * 1024


def test_rendered_request_gets_1000_refined_solutions(rendered_views):
    from viik.inference.engine import Engine, pose_matrix
    from viik.service.images import cache_key, decode_views

    engine = Engine(SHIPPED_MODEL, threads=1)
    meta = json.loads((rendered_views / "views.json").read_text())
    files = {n: (rendered_views / f).read_bytes() for n, f in meta["views"].items()}
    h, _ = engine.encode(decode_views(files, engine.rig), cache_key(files, engine.rig, base64_encoded=False))
    q_goal = np.array([0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5])
    T = reference_tcp(q_goal)
    position = T[:3, 3]
    from viik.robot import matrix_to_quaternion

    target = pose_matrix(position, matrix_to_quaternion(T[None, :3, :3])[0])
    [result], _ = engine.solve(h, [target], SolveOptions(n=1000, refine=True, verify=True, seed=0))
    assert len(result.configurations) == 1000
    fk_error = np.array([np.linalg.norm(reference_tcp(q)[:3, 3] - position) for q in result.configurations])
    assert (fk_error <= 1e-3).mean() >= 0.95


# -- ablations on the shipped image pathway: each fails when the images are ignored ------

@pytest.fixture(scope="module")
def shipped():
    from viik.inference.engine import Engine

    return Engine(SHIPPED_MODEL, threads=2, cache_size=0)


@pytest.fixture(scope="module")
def codes(shipped):
    """Image codes of env-1, env-5 and env-1 with its obstacles removed (table only)."""
    from viik.scenes import Scene, load_scene
    from viik.vision.render import render_views, stack_views

    q_robot = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    scenes = {"env-1": load_scene("env-1"), "env-5": load_scene("env-5")}
    scenes["blank"] = Scene(obstacles=[o for o in scenes["env-1"].obstacles if o.name == "table"])
    out = {}
    for name, scene in scenes.items():
        views = render_views(scene, q_robot, shipped.rig, seed=7, robot=PANDA)
        out[name] = shipped.encode_images(stack_views(views, shipped.rig))
    return out, scenes


def test_shipped_field_puts_obstacles_where_they_are(shipped, codes):
    """Grid nodes inside env-1's obstacles read near or inside in the field from env-1's images, and
    far from them in the field from the table-only images: a blind pathway cannot do both."""
    from viik.collision.sdf import scene_distance
    from viik.vision.scene_field import grid_points

    code, scenes = codes
    nodes = grid_points(shipped.field_spec)
    exact = scene_distance(scenes["env-1"], nodes)
    inside = (exact < -0.02) & (nodes[:, 2] > 0.02)          # obstacles, not the table top
    free = exact > 0.12
    # the field's own prediction (the scores treat what fewer than two views see as obstacle)
    own, blank = code["env-1"].predicted_grid.reshape(-1), code["blank"].predicted_grid.reshape(-1)
    assert inside.sum() > 100
    assert (own[inside] < 0.05).mean() > 0.8
    assert (blank[inside] < 0.05).mean() < 0.2
    assert (own[free] > 0.05).mean() > 0.9


def test_shipped_scores_rank_exact_collisions_and_need_the_right_images(shipped, codes):
    from viik.collision import CollisionChecker
    from viik.metrics import roc_auc
    from viik.robot import PANDA

    code, scenes = codes
    q = PANDA.sample_configurations(1500, 21)
    env = CollisionChecker(scenes["env-1"], robot=PANDA).check(q).env_collision
    own = shipped.env_scores(code["env-1"], q)
    other = shipped.env_scores(code["env-5"], q)
    blank = shipped.env_scores(code["blank"], q)
    assert roc_auc(own, env) > 0.93
    assert roc_auc(own, env) > roc_auc(other, env) + 0.1 and roc_auc(own, env) > roc_auc(blank, env) + 0.1
    # the predicted-free share changes when the obstacles are removed
    assert (blank < 0).mean() > (own < 0).mean() + 0.15
    assert env[own < 0].mean() < 0.5 * env[blank < 0].mean()


def test_shipped_flow_condition_depends_on_the_scene(shipped, codes):
    """The flow's image feature (its condition, from the scene field's grid) differs between
    scenes and between a real and a blank image set by a margin against its size. (How much the
    samples move with it is measured by ``viik evaluate``, not asserted: see the README.)"""
    code, _ = codes
    h1, h5, hb = (code[k].feature[0] for k in ("env-1", "env-5", "blank"))
    size = np.linalg.norm(h1)
    assert np.linalg.norm(h1 - h5) > 0.05 * size and np.linalg.norm(h1 - hb) > 0.05 * size


def test_shipped_field_guides_map_mode_to_free_goals(shipped, codes):
    """Map mode's guided pool (closed-form cells weighted by the field's arm score and exact
    self-collision) on env-1 targets whose solution sets are 10-50 % free: with env-1's images it
    finds free goals more often than with the self-collision screen alone, and than with the
    table-only images' field. A constant or ignored field would tie them."""
    from dataclasses import replace

    from viik.collision import CollisionChecker
    from viik.ik.analytic_ik import cell_solutions

    code, scenes = codes
    checker = CollisionChecker(scenes["env-1"], robot=PANDA)
    targets = _partly_free_targets(scenes["env-1"], checker, 200)
    rates = {"own": [], "self only": [], "blank images": []}
    default = shipped.policy
    policies = {"own": default, "self only": replace(default, guide_field=False), "blank images": default}
    for T in targets:
        for name, policy in policies.items():
            shipped.policy = policy
            try:
                cells = shipped._guided_cells(code["blank" if name == "blank images" else "env-1"], T, {"score": 0.0})
            finally:
                shipped.policy = default
            q = cell_solutions(T, 1000, np.random.default_rng(0), *cells)
            rates[name].append(checker.free(q).mean())
    own, self_only, blank = (float(np.mean(v)) for v in rates.values())
    assert own > self_only + 0.1, rates
    assert own > blank + 0.1, rates


def test_shipped_field_saves_checks_in_map_mode_with_the_checks_re_weighting(shipped, codes):
    """What the user waits for: map mode (1000 verified-free goals, the cells re-weighted by
    the exact checks) on env-5 targets whose solution sets are 10-50 % free checks fewer
    candidates with env-5's own images than with the field left out (the self screen alone)
    and than with the table-only images' field. Measured with the 2026-12-15 single-rig field:
    6798 against 10 236 and 10 282 over the six targets (its first-stage field: 6767); an
    ignored or constant field would tie them."""
    from viik.collision import CollisionChecker

    code, scenes = codes
    env5 = scenes["env-5"]
    targets = _partly_free_targets(env5, CollisionChecker(env5, robot=PANDA), 300)
    from dataclasses import replace

    default = shipped.policy
    checked = {}
    for name, image, field in (("own", "env-5", True), ("self only", "env-5", False), ("blank images", "blank", True)):
        shipped.policy = replace(default, guide_field=field)
        try:
            results = [shipped.solve(code[image], [T], SolveOptions(n=1000, refine=True, verify=True, scene=env5,
                                                                    seed=0,
                                                                    collision_free_only=True))[0][0] for T in targets]
        finally:
            shipped.policy = default
        assert all(r.status == "ok" and r.valid.all() for r in results)
        checked[name] = sum(r.drawn for r in results)
    assert checked["own"] < 0.9 * checked["self only"], checked
    assert checked["own"] < 0.9 * checked["blank images"], checked


def _partly_free_targets(scene, checker, candidates: int) -> list:
    """Up to six TCP targets of free configurations of ``scene`` whose solution sets (every
    seventh point of the closed form's sweep) are 10-50 % free; at least four."""
    from viik.collision import free_configurations
    from viik.ik.analytic_ik import feasible_q7
    from viik.robot import PANDA

    targets = []
    for T in PANDA.tcp_transform(free_configurations(scene, candidates, 3, robot=PANDA)):
        _, solutions, valid = feasible_q7(T)
        if 0.1 <= checker.free(solutions[valid][::7]).mean() <= 0.5:
            targets.append(T)
        if len(targets) == 6:
            break
    assert len(targets) >= 4
    return targets


def test_refined_samples_of_hard_poses_are_exact_and_never_repeat():
    """The shipped flow's samples, refined on poses at the workspace boundary, behind and above
    the robot (where many samples' q7 has no solution and is projected onto the sweep): every
    one within 1 mm / 0.5 deg and no configuration twice. A projection that clipped its
    sub-cell offsets at joint 7's limit returned 1121 repeats over 360 such poses."""
    from tests.test_refine import _hard_reachable_configurations
    from viik.inference.engine import Engine
    from viik.robot import PANDA

    engine = Engine(SHIPPED_MODEL, threads=2, cache_size=0)
    code = engine.encode_images(np.zeros((len(engine.rig.views), 3, engine.rig.height, engine.rig.width), np.uint8))
    targets = list(PANDA.tcp_transform(_hard_reachable_configurations(120, 102)))
    projected = 0
    for k in range(0, len(targets), 8):
        results, _ = engine.solve(code, targets[k:k + 8], SolveOptions(n=500, refine=True, verify=False, seed=k))
        for r in results:
            assert ((r.position_error_m <= 1e-3) & (r.angular_error_rad <= np.radians(0.5))).all()
            assert len({row.tobytes() for row in r.configurations}) == len(r.configurations), "a repeat"
            projected += int((np.abs(np.abs(r.configurations[:, 6]) - PANDA.upper[6]) < 0.004).sum())
    assert projected > 100, "too few samples near joint 7's limit to test the projection there"


def test_shipped_env_margin_keeps_shelf_goals_the_card_margin_rejects(shipped):
    """env-2 is a shelf: a goal inside it puts the wrist within the card's margin (20 mm) of a board in
    every solution, so collision_free_only without a scene returns none for it. A lower
    ``env_margin`` returns goals for some of those targets, and they are exactly free (FCL):
    the field still sees the boards at the lower margin, it only demands less clearance."""
    from viik.collision import CollisionChecker, free_configurations
    from viik.robot import PANDA
    from viik.scenes import load_scene
    from viik.vision.render import render_views, stack_views

    scene = load_scene("env-2")
    code = shipped.encode_images(stack_views(render_views(scene, np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]),
                                                          shipped.rig, seed=7, robot=PANDA), shipped.rig))
    checker = CollisionChecker(scene, robot=PANDA)
    targets = PANDA.tcp_transform(free_configurations(scene, 28, 5, robot=PANDA))
    assert shipped.env_margin >= 0.02

    def solve(T, k, margin):
        (r,), _ = shipped.solve(code, [T], SolveOptions(n=100, refine=True, verify=False, seed=k,
                                                        collision_free_only=True, env_margin=margin))
        return r

    results = [solve(T, k, None) for k, T in enumerate(targets)]
    rejected = [k for k, r in enumerate(results) if len(r.configurations) == 0]
    assert 2 <= len(rejected) <= 14, rejected
    # Given up once PREDICTED_GIVE_UP_DRAWS samples kept nothing, not after all eight rounds.
    assert all(results[k].status == "partial" and results[k].drawn < 30000 for k in rejected)
    kept = [solve(targets[k], k, 0.0).configurations for k in rejected]
    assert sum(len(q) > 0 for q in kept) >= 2, [len(q) for q in kept]
    # Each empty result says how far its best candidate fell short; where that is more than the
    # card's margin a 0 mm margin gives back, the lower margin keeps none either.
    best = [results[k].best_env_score for k in rejected]
    assert all(b > 0 for b in best), best
    assert all(len(q) == 0 for q, b in zip(kept, best) if b > shipped.env_margin + 1e-6), list(zip(best, map(len, kept)))
    q = np.concatenate([q for q in kept if len(q)])
    # measured 12.7 % with the rig-conditioned field (2 % with the single-rig field it replaced,
    # docs/rig.md): in a shelf the field places the boards less precisely from any rig
    assert checker.check(q).env_collision.mean() <= 0.2


def _image_only_collisions(shipped, scene, images, rig, targets) -> tuple[int, int]:
    """(colliding, returned) image-only goals (collision_free_only, no scene) over ``targets``,
    judged by FCL against ``scene``."""
    from viik.collision import CollisionChecker

    checker = CollisionChecker(scene, robot=PANDA)
    code = shipped.encode_images(images, rig)
    colliding = returned = 0
    for k, T in enumerate(targets):
        (r,), _ = shipped.solve(code, [T], SolveOptions(n=100, refine=True, verify=False, seed=k,
                                                        collision_free_only=True))
        if len(r.configurations):
            colliding += int(checker.check(r.configurations).env_collision.sum())
            returned += len(r.configurations)
    return colliding, returned


def test_shipped_model_needs_the_images_own_calibration(shipped):
    """The rig ablation: the same images of random 4-view rigs, sent once with their own
    calibration and once with another random rig's (the same view names and sizes), in held-out
    workcells. With the wrong calibration the image-only goals collide at least twice as often,
    and by a margin: a field that ignored the calibration would tie them."""
    from viik.collision import free_configurations
    from viik.scenes import generate_workcell
    from viik.vision.render import render_views
    from viik.vision.rig import CameraRig, CameraView, sample_rig

    rng = np.random.default_rng(8)
    rates = {"own": [0, 0], "other": [0, 0]}
    for seed in (900_003, 900_007, 900_011):
        scene = generate_workcell(seed)
        q = free_configurations(scene, 9, rng, robot=PANDA)
        targets = shipped.robot.tcp_transform(q[1:])
        rig = sample_rig(rng, 4)
        wrong = sample_rig(rng, 4)
        wrong = CameraRig(tuple(CameraView(v.name, v.width, v.height, w.resampled(v.width, v.height).intrinsics,
                                           w.extrinsics) for v, w in zip(rig.views, wrong.views)))
        views = render_views(scene, q[0], rig, robot=PANDA)
        images = [views[name].transpose(2, 0, 1) for name in rig.names]
        for name, given in (("own", rig), ("other", wrong)):
            c, n = _image_only_collisions(shipped, scene, images, given, targets)
            rates[name][0] += c
            rates[name][1] += n
    own, other = (c / max(n, 1) for c, n in rates.values())
    assert rates["own"][1] >= 300 and rates["other"][1] >= 100, rates
    assert other >= 2 * own and other >= own + 0.03, rates
