"""The compiled sphere kernels give the numbers of the numpy expressions they replaced."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from viik.collision.checker import DISTANCE_BOUND_BOX, DISTANCE_BOUND_STEP_M, CollisionChecker
from viik.robot import PANDA
from viik.robot.sphere_kernels import bound_clear, max_penetrations, pairs_near, place_spheres, trilinear
from viik.scenes import load_scene


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    q = PANDA.sample_configurations(300, 4)
    return PANDA.frames(q)[:, :len(PANDA.link_names)]       # sliced: not C-contiguous


def test_place_spheres_is_rotation_plus_translation(frames):
    model = PANDA.sphere_model()
    got = place_spheres(frames, model.link, model.centre)
    placed = frames[:, model.link]
    R, t = placed[..., :3, :3], placed[..., :3, 3]
    np.testing.assert_allclose(got, np.einsum("nsij,sj->nsi", R, model.centre) + t, rtol=0, atol=1e-15)


def test_trilinear_equals_map_coordinates_inside_outside_and_on_the_edges():
    rng = np.random.default_rng(0)
    grid = rng.normal(size=(12, 9, 7)).astype(np.float32)
    lo, step = np.array([-0.3, -0.2, -0.1]), 0.05
    hi = lo + (np.array(grid.shape) - 1) * step
    points = rng.uniform(lo - 0.1, hi + 0.1, (20000, 3))
    points[:6] = [lo, hi, [hi[0], lo[1], lo[2]], lo - 1e-9, hi + 1e-9, (lo + hi) / 2]   # nodes and just past them
    flat = ((points.astype(np.float32) - lo.astype(np.float32)) / np.float32(step)).T
    want = map_coordinates(grid, flat, order=1, mode="constant", cval=0.15, prefilter=False).astype(np.float64)
    inside = ((flat >= 0) & (flat <= (np.array(grid.shape) - 1)[:, None])).all(0)
    got = trilinear(grid, lo, step, points, 0.15)
    np.testing.assert_array_equal(got[inside], want[inside])
    assert (got[~inside] == 0.15).all() and (~inside).sum() > 1000 and inside.sum() > 1000


def test_max_penetrations_equals_placing_reading_and_taking_the_maxima(frames):
    # The fused scorer kernel against its three steps (place_spheres, trilinear, max), on a
    # grid the robot partly leaves (the outside value) and a subset of links: equal numbers.
    model = PANDA.sphere_model()
    rng = np.random.default_rng(1)
    grid = rng.normal(0.05, 0.1, (30, 30, 20)).astype(np.float32)
    lo, step = np.array([-0.6, -0.6, -0.1]), 0.04
    idx = np.flatnonzero(model.link >= 2)
    link, local, radii = model.link[idx], model.centre[idx], model.radii[idx] + 0.01
    arm = link <= 6
    whole, arm_max = max_penetrations(frames, link, local, radii, arm, grid, lo, step, 0.15)
    centres = place_spheres(frames, link, local)
    pen = radii - trilinear(grid, lo, step, centres.reshape(-1, 3), 0.15).reshape(len(frames), -1)
    np.testing.assert_array_equal(whole, pen.max(1))
    np.testing.assert_array_equal(arm_max, pen[:, arm].max(1))
    outside = (np.abs(centres[..., :2]) > 0.6).any(-1)
    assert outside.any() and (~outside).any()
    none, _ = max_penetrations(frames[:3], link, local, radii, np.zeros(len(link), bool), grid, lo, step, 0.15)
    assert np.isneginf(max_penetrations(frames[:3], link, local, radii, np.zeros(len(link), bool), grid, lo, step,
                                        0.15)[1]).all() and np.array_equal(none, whole[:3])


def test_pairs_near_equals_every_sphere_pair(frames):
    checker = CollisionChecker(None, robot=PANDA)
    centres = checker.sphere_centres(frames)
    got = checker.self_pair_candidates(frames, centres)
    radii, link = checker._radii, checker.spheres.link
    want = np.zeros_like(got)
    for p, (a, b) in enumerate(checker.self_pairs):
        ia, ib = np.flatnonzero(link == a), np.flatnonzero(link == b)
        d2 = ((centres[:, ia, None] - centres[:, None, ib]) ** 2).sum(-1)
        want[:, p] = (d2 < (radii[ia][:, None] + radii[ib][None]) ** 2).any((1, 2))
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want.all()
    fake = np.zeros((2, 3, 3))
    fake[0, 1] = [1.0, 0, 0]
    # Enclosing spheres apart skip the sphere pairs, which would overlap.
    out = pairs_near(fake, fake, np.array([[0, 1]]), np.array([0.5]), np.array([0, 1]), np.array([0]),
                     np.array([1]), np.array([4.0]))
    assert out.tolist() == [[False], [True]]


def test_bound_clear_equals_the_grid_lookup(frames):
    checker = CollisionChecker(load_scene("env-5"), robot=PANDA)
    checker.free(PANDA.sample_configurations(1200, 0))                  # builds the bound
    grid = checker._distance_bound()
    assert grid is not None
    centres = checker.sphere_centres(frames)
    lo = DISTANCE_BOUND_BOX[0]
    idx = np.floor((centres - lo) / DISTANCE_BOUND_STEP_M).astype(int)
    inside = ((idx >= 0) & (idx < grid.shape)).all(-1)
    idx = np.where(inside[..., None], idx, 0)
    slack = np.sqrt(3) / 2 * DISTANCE_BOUND_STEP_M
    want = inside & (grid[idx[..., 0], idx[..., 1], idx[..., 2]] - slack > checker._radii)
    got = bound_clear(centres, grid, lo, DISTANCE_BOUND_STEP_M, slack, checker._radii)
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want.all()


def test_primitive_table_distances_equal_obstacle_distance():
    from viik.collision.sdf import PrimitiveTable, obstacle_distance
    from viik.scenes import Scene, generate_workcell

    rotated = {"orientation": {"w": 0.8, "x": 0.2, "y": -0.4, "z": 0.4}}
    scene = Scene(obstacles=[{"type": "box", "size": [0.3, 0.1, 0.2], "position": [0.4, 0.1, 0.3], **rotated},
                             {"type": "sphere", "radius": 0.12, "position": [0.2, -0.3, 0.5], **rotated},
                             {"type": "cylinder", "radius": 0.05, "length": 0.4, "position": [-0.2, 0.3, 0.2], **rotated},
                             {"type": "capsule", "radius": 0.07, "length": 0.3, "position": [0.0, 0.0, 0.9], **rotated}]
                  + generate_workcell(11).obstacles)
    table = PrimitiveTable.from_scene(scene)
    rng = np.random.default_rng(3)
    points = rng.uniform([-0.8, -0.8, -0.1], [0.8, 0.8, 1.2], (4000, 3))
    for o, obstacle in enumerate(scene.obstacles):
        if not table.primitive[o]:      # a mesh: obstacle_distance alone (the table has no formula for it)
            continue
        want = obstacle_distance(obstacle, points)
        got = table.distances(points, np.full(len(points), o))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        if o < 4:   # each kind's inside and outside are both sampled
            assert (want < 0).any() and (want > 0).any()


def test_box_face_axes_never_separate_a_hull_that_fcl_finds_touching_the_box():
    """Links placed at random around rotated boxes: wherever FCL says the link's convex hull
    touches the box, the face-axis test must not call them apart; and it does prune most of
    the pairs that are apart."""
    import fcl

    from viik.collision.link_geometry import link_hull_vertices, link_hulls
    from viik.collision.sdf import PrimitiveTable
    from viik.scenes import Scene

    rotated = {"orientation": {"w": 0.9, "x": 0.1, "y": 0.3, "z": -0.3}}
    scene = Scene(obstacles=[{"type": "box", "size": [0.4, 0.2, 0.3], "position": [0.4, 0.0, 0.4], **rotated},
                             {"type": "box", "size": [1.0, 1.0, 0.05], "position": [0.3, 0.0, -0.03]}])
    table = PrimitiveTable.from_scene(scene)
    vertices, offsets, _ = link_hull_vertices(PANDA)
    hulls = link_hulls(PANDA)
    frames = PANDA.frames(PANDA.sample_configurations(400, 9))[:, :len(PANDA.link_names)]
    k, link, o = np.meshgrid(np.arange(len(frames)), np.arange(1, len(PANDA.link_names)), [0, 1], indexing="ij")
    k, link, o = k.ravel(), link.ravel(), o.ravel()
    apart = table.box_separates(vertices, offsets, link, frames[k, link], o)
    request = fcl.CollisionRequest()
    touching = np.zeros(len(k), bool)
    for p in range(len(k)):
        T, box = frames[k[p], link[p]], scene.obstacles[o[p]]
        hull = fcl.CollisionObject(hulls[link[p]], fcl.Transform(T[:3, :3], T[:3, 3]))
        Tb = box.transform()
        solid = fcl.CollisionObject(fcl.Box(*box.size), fcl.Transform(Tb[:3, :3], Tb[:3, 3]))
        touching[p] = fcl.collide(hull, solid, request, fcl.CollisionResult()) > 0
    assert touching.any() and not (apart & touching).any()
    assert apart[~touching].mean() > 0.5


def test_the_centroid_axis_never_separates_hulls_that_fcl_finds_touching():
    """Every self pair of random configurations: where FCL says the two links' convex hulls
    touch, the centroid-axis test must not call them apart; it clears most that are apart."""
    import fcl

    from viik.collision.link_geometry import centroid_axis_apart, link_hulls

    checker = CollisionChecker(None, robot=PANDA)
    frames = PANDA.frames(PANDA.sample_configurations(300, 21))[:, :len(PANDA.link_names)]
    k, p = np.meshgrid(np.arange(len(frames)), np.arange(len(checker.self_pairs)), indexing="ij")
    k, p = k.ravel(), p.ravel()
    a, b = checker.self_pairs[p, 0], checker.self_pairs[p, 1]
    vertices, offsets = checker._hull_vertices, checker._hull_offsets
    apart = centroid_axis_apart(vertices, offsets, checker._hull_centroids, a, b, frames, k)
    hulls, request = link_hulls(PANDA), fcl.CollisionRequest()
    touching = np.array([fcl.collide(
        fcl.CollisionObject(hulls[a[i]], fcl.Transform(frames[k[i], a[i], :3, :3], frames[k[i], a[i], :3, 3])),
        fcl.CollisionObject(hulls[b[i]], fcl.Transform(frames[k[i], b[i], :3, :3], frames[k[i], b[i], :3, 3])),
        request, fcl.CollisionResult()) > 0 for i in range(len(k))])
    assert touching.any() and not (apart & touching).any()
    assert apart[~touching].mean() > 0.5


def test_box_face_axes_verdicts_equal_the_full_projection_of_every_vertex():
    """The compiled test (bounding sphere first, the vertex loop stopped once no axis can
    separate) against the plain expression: every vertex of the hull projected onto the
    box's three face axes, separated where one axis's interval lies beyond the box's."""
    from viik.collision.link_geometry import link_hull_vertices
    from viik.collision.sdf import PrimitiveTable
    from viik.scenes import Scene

    rotated = {"orientation": {"w": 0.9, "x": 0.1, "y": 0.3, "z": -0.3}}
    scene = Scene(obstacles=[{"type": "box", "size": [0.4, 0.2, 0.3], "position": [0.4, 0.0, 0.4], **rotated},
                             {"type": "box", "size": [1.0, 1.0, 0.05], "position": [0.3, 0.0, -0.03]},
                             {"type": "box", "size": [0.05, 0.6, 0.5], "position": [0.55, 0.2, 0.3]}])
    table = PrimitiveTable.from_scene(scene)
    vertices, offsets, _ = link_hull_vertices(PANDA)
    frames = PANDA.frames(PANDA.sample_configurations(300, 4))[:, :len(PANDA.link_names)]
    k, link, o = np.meshgrid(np.arange(len(frames)), np.arange(1, len(PANDA.link_names)), [0, 1, 2], indexing="ij")
    k, link, o = k.ravel(), link.ravel(), o.ravel()
    apart = table.box_separates(vertices, offsets, link, frames[k, link], o)
    expected = np.zeros(len(k), bool)
    for p in range(len(k)):
        T, box = frames[k[p], link[p]], scene.obstacles[o[p]]
        world = vertices[offsets[link[p]]:offsets[link[p] + 1]] @ T[:3, :3].T + T[:3, 3]
        Tb = box.transform()
        local = (world - Tb[:3, 3]) @ Tb[:3, :3]            # coordinates along the box's axes
        half = np.asarray(box.size) / 2                     # a Box's size is its full extent
        expected[p] = ((local.min(0) > half) | (local.max(0) < -half)).any()
    assert expected.any() and (~expected).any()
    np.testing.assert_array_equal(apart, expected)


def test_the_centroid_axis_verdicts_equal_the_full_projection_of_both_hulls():
    """The compiled test (the smaller hull projected whole, the other until the intervals
    overlap) against the plain expression: both hulls' vertices projected onto the axis through
    their centroids, apart where the two intervals are disjoint."""
    from viik.collision.link_geometry import centroid_axis_apart

    checker = CollisionChecker(None, robot=PANDA)
    frames = PANDA.frames(PANDA.sample_configurations(200, 5))[:, :len(PANDA.link_names)]
    k, p = np.meshgrid(np.arange(len(frames)), np.arange(len(checker.self_pairs)), indexing="ij")
    k, p = k.ravel(), p.ravel()
    a, b = checker.self_pairs[p, 0], checker.self_pairs[p, 1]
    vertices, offsets, centroids = checker._hull_vertices, checker._hull_offsets, checker._hull_centroids
    apart = centroid_axis_apart(vertices, offsets, centroids, a, b, frames, k)

    def world(link, T):
        return vertices[offsets[link]:offsets[link + 1]] @ T[:3, :3].T + T[:3, 3]
    expected = np.zeros(len(k), bool)
    for i in range(len(k)):
        Ta, Tb = frames[k[i], a[i]], frames[k[i], b[i]]
        axis = (Ta[:3, :3] @ centroids[a[i]] + Ta[:3, 3]) - (Tb[:3, :3] @ centroids[b[i]] + Tb[:3, 3])
        pa, pb = world(a[i], Ta) @ axis, world(b[i], Tb) @ axis
        expected[i] = pa.min() > pb.max() or pb.min() > pa.max()
    assert expected.any() and (~expected).any()
    np.testing.assert_array_equal(apart, expected)


def test_distance_bound_grid_is_the_clipped_exact_distance_at_every_node():
    """Every node of the distance bound, against a brute force over every node and obstacle with
    viik.collision.sdf.obstacle_distance (the bound is built from the compiled distances, one block per
    obstacle's clipped box): rotated primitives of every kind, and env-5's 37 obstacles."""
    from viik.collision.checker import DISTANCE_BOUND_CLIP_M
    from viik.collision.sdf import obstacle_distance
    from viik.scenes import Scene

    rotated = {"orientation": {"w": 0.8, "x": 0.2, "y": -0.4, "z": 0.4}}
    mixed = Scene(obstacles=[{"type": "box", "size": [0.3, 0.1, 0.2], "position": [0.4, 0.1, 0.3], **rotated},
                             {"type": "sphere", "radius": 0.12, "position": [0.2, -0.3, 0.5], **rotated},
                             {"type": "cylinder", "radius": 0.05, "length": 0.4, "position": [-0.2, 0.3, 0.2],
                              **rotated},
                             {"type": "capsule", "radius": 0.04, "length": 0.3, "position": [0.1, 0.5, 0.6],
                              **rotated}])
    for scene in (mixed, load_scene("env-5")):
        checker = CollisionChecker(scene, robot=PANDA)
        checker._configurations_checked = 10**9          # past DISTANCE_BOUND_AFTER
        grid = checker._distance_bound()
        lo, step = DISTANCE_BOUND_BOX[0], DISTANCE_BOUND_STEP_M
        axes = [lo[d] + (np.arange(grid.shape[d]) + 0.5) * step for d in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        exact = np.min([obstacle_distance(o, nodes) for o in scene.obstacles], axis=0)
        want = np.minimum(exact, DISTANCE_BOUND_CLIP_M).astype(np.float32).reshape(grid.shape)
        np.testing.assert_allclose(grid, want, atol=1e-6)
        assert (grid < DISTANCE_BOUND_CLIP_M).mean() > 0.01
