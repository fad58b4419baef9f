"""Exact geometry under the scene field: signed distances, the numpy chain, link spheres, grid scores."""

import numpy as np
import pytest
import torch

from viik.collision import CollisionChecker
from viik.collision.sdf import obstacle_distance, scene_distance
from viik.robot import LINK_NAMES, PANDA, URDF_PATH
from viik.robot.chain import UrdfChain
from viik.robot.spheres import fit_sphere_model, load_sphere_model
from viik.robot.torch_kinematics import kinematics
from viik.scenes import Scene, load_scene
from viik.training.field_data import FIELD_BOX
from viik.vision.env_score import environment_scores, interpolate_grid
from viik.vision.scene_field import GridSpec, grid_points

ROTATED = {"w": 0.8535534, "x": 0.1464466, "y": 0.3535534, "z": 0.3535534}   # 45° about z then x


def _shapes():
    return Scene(obstacles=[
        {"type": "box", "size": [0.3, 0.2, 0.1], "position": [0.5, 0.1, 0.3], "orientation": ROTATED},
        {"type": "sphere", "radius": 0.08, "position": [0.3, -0.4, 0.5], "orientation": ROTATED},
        {"type": "cylinder", "radius": 0.05, "length": 0.4, "position": [-0.2, 0.5, 0.4], "orientation": ROTATED},
        {"type": "capsule", "radius": 0.04, "length": 0.3, "position": [0.6, -0.3, 0.2], "orientation": ROTATED},
    ]).obstacles


@pytest.mark.parametrize("index", range(4))
def test_signed_distance_matches_fcl(index):
    """Against FCL's own distance for points as tiny spheres: an independent implementation."""
    import fcl

    from viik.collision.link_geometry import obstacle_geometry

    obstacle = _shapes()[index]
    geom, _ = obstacle_geometry(obstacle)
    T = obstacle.transform()
    target = fcl.CollisionObject(geom, fcl.Transform(T[:3, :3], T[:3, 3]))
    rng = np.random.default_rng(index)
    points = T[:3, 3] + rng.normal(0, 0.25, (200, 3))
    ours = obstacle_distance(obstacle, points)
    outside = ours > 1e-3
    theirs = np.array([fcl.distance(fcl.CollisionObject(fcl.Sphere(1e-6), fcl.Transform(p)), target,
                                    fcl.DistanceRequest(), fcl.DistanceResult()) for p in points[outside]])
    np.testing.assert_allclose(ours[outside], theirs, atol=2e-4)
    inside = points[ours < -1e-3]
    assert len(inside) and all(fcl.collide(fcl.CollisionObject(fcl.Sphere(1e-6), fcl.Transform(p)), target,
                                           fcl.CollisionRequest(), fcl.CollisionResult()) for p in inside)


def test_scene_distance_is_the_union():
    scene = Scene(obstacles=[{"type": "sphere", "radius": 0.1, "position": [0, 0, 0]},
                             {"type": "sphere", "radius": 0.1, "position": [1, 0, 0]}])
    d = scene_distance(scene, np.array([[0.5, 0, 0], [0.95, 0, 0], [5, 0, 0]]))
    np.testing.assert_allclose(d, [0.4, -0.05, 3.9])
    assert np.isinf(scene_distance(Scene(), np.zeros((1, 3)))).all()


def test_numpy_chain_matches_pytorch_kinematics():
    q = PANDA.sample_configurations(300, 5)
    ours = UrdfChain.from_file(URDF_PATH).link_transforms(q, LINK_NAMES)
    ref = kinematics(PANDA, torch.float64).link_transforms(q).numpy()
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    with pytest.raises(KeyError, match="nowhere"):
        UrdfChain.from_file(URDF_PATH).link_transforms(q[:1], ["nowhere"])


@pytest.mark.parametrize("scoring", [False, True])
def test_spheres_cover_the_link_meshes(scoring):
    """Every point of every link's surface lies inside some sphere of that link, to within a
    few mm on samples the fit never saw: far inside the broad phase's inflation."""
    import trimesh

    from viik.collision.self_collision import BROAD_PHASE_INFLATION_M
    from viik.robot import PANDA
    from viik.robot.spheres import SCORING_SPHERE_MODEL_PATH

    model = load_sphere_model(SCORING_SPHERE_MODEL_PATH) if scoring else load_sphere_model()
    for li, name in enumerate(LINK_NAMES):
        # other samples than the fit's
        surface, _ = trimesh.sample.sample_surface(PANDA.link_mesh(name), 3000, seed=123)
        idx = np.flatnonzero(model.link == li)
        gap = (np.linalg.norm(surface[:, None] - model.centre[idx][None], axis=-1) - model.radii[idx]).min(1)
        assert gap.max() < BROAD_PHASE_INFLATION_M / 3, f"{name}: a point is {gap.max() * 1000:.1f} mm outside"


def test_frozen_sphere_models_are_what_the_fit_gives():
    from viik.robot.spheres import SCORING_SPHERE_MODEL_PATH

    for fitted, frozen in ((fit_sphere_model(PANDA), load_sphere_model()),
                           (fit_sphere_model(PANDA, multiplier=2, minimax=True),
                            load_sphere_model(SCORING_SPHERE_MODEL_PATH))):
        np.testing.assert_allclose(fitted.radii, frozen.radii, atol=1e-4)
        np.testing.assert_allclose(fitted.centre, frozen.centre, atol=1e-4)
    # the scoring model is the tighter one: about 1.5 cm less on the arm's big links
    coarse, fine = load_sphere_model(), load_sphere_model(SCORING_SPHERE_MODEL_PATH)
    assert fine.radii[np.isin(fine.link, (1, 2, 3, 4))].mean() < coarse.radii[np.isin(coarse.link, (1, 2, 3, 4))].mean() - 0.01


def test_broad_phase_keeps_checks_exact_with_rotated_primitives():
    """The sphere broad phase prunes FCL calls, never their verdicts: compare with all pairs."""
    from viik.collision.checker import ENV_LINKS, SELF_COLLISION_PAIRS

    scene = Scene(obstacles=_shapes())
    checker = CollisionChecker(scene, robot=PANDA)
    q = PANDA.sample_configurations(600, 11)
    T = checker.link_transforms(q)
    env = checker.env_collision_from_transforms(T)
    selfc = checker.self_collision_from_transforms(T)
    brute_env = np.array([any(checker._collide(checker._place(li, T[k, li]), o) for li in ENV_LINKS
                              for o in checker._obstacles) for k in range(len(q))])
    brute_self = np.array([any(checker._collide(checker._place(a, T[k, a]), checker._place(b, T[k, b]))
                               for a, b in SELF_COLLISION_PAIRS) for k in range(len(q))])
    assert env.any() and selfc.any()
    np.testing.assert_array_equal(env, brute_env)
    np.testing.assert_array_equal(selfc, brute_self)


def test_rotated_sphere_collides_like_an_unrotated_one():
    q = PANDA.sample_configurations(2000, 2)
    rates = []
    for orientation in ({"w": 1, "x": 0, "y": 0, "z": 0}, {"w": 0.9238795, "x": 0, "y": 0, "z": 0.3826834}):
        scene = Scene(obstacles=[{"type": "sphere", "radius": 0.2, "position": [0.4, 0.0, 0.4],
                                  "orientation": orientation}])
        rates.append(CollisionChecker(scene, robot=PANDA).check(q).env_collision)
    np.testing.assert_array_equal(*rates)


def test_interpolation_is_exact_for_linear_fields():
    spec = GridSpec((-1.0, -1.0, 0.0), 0.1, (21, 21, 11))
    nodes = grid_points(spec)
    grid = (0.3 * nodes[:, 0] - 0.2 * nodes[:, 1] + 0.5 * nodes[:, 2]).reshape(spec.shape)
    p = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 1], (500, 3))
    np.testing.assert_allclose(interpolate_grid(grid, spec, p), 0.3 * p[:, 0] - 0.2 * p[:, 1] + 0.5 * p[:, 2],
                               atol=1e-6)
    assert interpolate_grid(grid, spec, np.array([[5.0, 0, 0]]), outside=0.15)[0] == 0.15


def test_scores_from_the_exact_grid_rank_fcl_collisions():
    """The sphere score on the exact distance grid: the ceiling the learned field aims at."""
    from viik.metrics import roc_auc

    scene = load_scene("env-1")
    spec = GridSpec.over_box(*FIELD_BOX, 0.05)
    grid = np.clip(scene_distance(scene, grid_points(spec)), -0.15, 0.15).reshape(spec.shape)
    q = PANDA.sample_configurations(1500, 3)
    scores = environment_scores(grid, spec, q, robot=PANDA)
    env = CollisionChecker(scene, robot=PANDA).check(q).env_collision
    assert roc_auc(scores, env) > 0.98
    assert env[scores < 0].mean() < 0.01 and (scores < 0)[~env].mean() > 0.7


def test_wrist_table_never_hides_a_collision():
    """Configurations anywhere inside clear cells: FCL finds no contact of the wrist pairs, and
    self-collision verdicts with the table equal those without it."""
    from viik.collision.wrist_table import WRIST_PAIRS, load_wrist_table

    table = load_wrist_table()
    assert table is not None and 0.3 < table.clear_cells.mean() < 1.0
    checker = CollisionChecker(None, robot=PANDA)
    rng = np.random.default_rng(8)
    q = PANDA.sample_configurations(4000, rng)
    # push half of them towards the wrist's contact region (q6 small or large)
    q[::2, 5] = rng.choice([-0.0175, 3.7525], 2000) + rng.normal(0, 0.3, 2000)
    q[:, 5] = np.clip(q[:, 5], -0.0175, 3.7525)
    T = checker.link_transforms(q)
    with_table = checker.self_collision_from_transforms(T, q)
    without = checker.self_collision_from_transforms(T)
    np.testing.assert_array_equal(with_table, without)
    clear = table.clear(q)
    assert clear.any() and (~clear).any()
    for k in np.flatnonzero(clear)[:400]:
        for a, b in WRIST_PAIRS:
            assert not checker._collide(checker._place(a, T[k, a]), checker._place(b, T[k, b]))


def _with_mesh() -> Scene:
    import trimesh

    box = trimesh.creation.box((0.3, 0.25, 0.4))
    return Scene(obstacles=[
        {"type": "mesh", "vertices": box.vertices.tolist(), "faces": box.faces.tolist(), "position": [0.45, 0.1, 0.35],
         "orientation": ROTATED},
        _shapes()[3],
    ])


@pytest.mark.parametrize("scene_name", ["rotated", "mesh", "env-1", "env-5"])
@pytest.mark.parametrize("distance_bound", [False, True])
def test_free_mask_and_witnesses_give_the_verdicts_of_all_pairs(scene_name, distance_bound, monkeypatch):
    """CollisionChecker.free (the scene's distance bound, witness vertices, then self, then the
    hulls and the narrow phase) equals FCL on every pair, in the built-in scenes and with rotated
    primitives of every kind; the witnesses decide a good share of the colliding configurations
    by themselves, and the distance bound, once built, clears most links of most configurations."""
    import viik.collision.checker as collision
    from viik.collision.checker import ENV_LINKS, SELF_COLLISION_PAIRS

    monkeypatch.setattr(collision, "DISTANCE_BOUND_AFTER", 0 if distance_bound else 10**9)
    scene = {"rotated": lambda: Scene(obstacles=_shapes()), "mesh": _with_mesh}.get(scene_name,
                                                                                   lambda: load_scene(scene_name))()
    checker = CollisionChecker(scene, robot=PANDA)
    q = PANDA.sample_configurations(500, 21)
    T = checker.link_transforms(q)
    brute_env = np.array([any(checker._collide(checker._place(li, T[k, li]), o) for li in ENV_LINKS
                              for o in checker._obstacles) for k in range(len(q))])
    brute_self = np.array([any(checker._collide(checker._place(a, T[k, a]), checker._place(b, T[k, b]))
                               for a, b in SELF_COLLISION_PAIRS) for k in range(len(q))])
    assert 0 < brute_env.sum() < len(q)
    np.testing.assert_array_equal(checker.free(q), ~brute_env & ~brute_self)
    np.testing.assert_array_equal(checker.free(q, env=False), ~brute_self)
    witnessed = checker._witness_hits(T, checker._env_candidates(T))
    assert not (witnessed & ~brute_env).any()
    if scene_name != "mesh":   # a triangle soup has no inside: no witness there
        assert witnessed.sum() > 0.3 * brute_env.sum() > 0
    clear = checker._clear_spheres(checker.sphere_centres(T))
    assert (clear is not None) == (distance_bound and scene_name != "mesh")   # no cheap exact mesh distance
    if clear is not None:
        assert 0.3 < clear.mean() < 1.0
