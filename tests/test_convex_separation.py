"""The certified separating direction (viik.collision.convex_separation) never calls touching hulls
apart, and calls apart nearly every near pair that FCL's hull test finds apart."""

import fcl
import numpy as np
import pytest

from tests.test_scene_geometry import _shapes
from viik.collision import CollisionChecker
from viik.collision.convex_separation import hull_graph, hull_primitive_apart, hulls_apart
from viik.robot import PANDA
from viik.scenes import Scene, load_scene


def _fcl_hulls_touch(checker, a, Ta, b=None, Tb=None, obstacle=None) -> bool:
    hull_a = checker._hull_objects[a]
    hull_a.setTransform(fcl.Transform(Ta[:3, :3], Ta[:3, 3]))
    if obstacle is None:
        hull_b = checker._hull_objects[b]
        hull_b.setTransform(fcl.Transform(Tb[:3, :3], Tb[:3, 3]))
        return checker._collide(hull_a, hull_b)
    return checker._collide(hull_a, obstacle)


def test_self_pairs_near_contact_are_certified_apart_only_where_fcl_finds_them_apart():
    """Self pairs whose inflated spheres overlap (the pairs that reach the hull test), from
    uniform configurations: every pair certified apart is apart for FCL, and at least 97 % of
    the pairs FCL finds apart are certified (measured: all of them)."""
    checker = CollisionChecker(None, robot=PANDA)
    q = PANDA.sample_configurations(4000, 3)
    T = checker.link_transforms(q)
    k, p = np.nonzero(checker.self_pair_candidates(T))
    a, b = checker.self_pairs[p, 0], checker.self_pairs[p, 1]
    mine = hulls_apart(checker._hull_vertices, checker._hull_offsets, checker._hull_adj_offsets, checker._hull_adj,
                       T, k, a, b)
    touch = np.array([_fcl_hulls_touch(checker, a[i], T[k[i], a[i]], b[i], T[k[i], b[i]]) for i in range(len(k))])
    assert len(k) > 1000 and touch.any() and (~touch).any()
    assert not (mine & touch).any(), "a touching pair called apart"
    assert (mine & ~touch).sum() >= 0.97 * (~touch).sum(), ((mine & ~touch).sum(), (~touch).sum())


@pytest.mark.parametrize("scene_name", ["rotated", "env-5"])
def test_link_primitive_pairs_are_certified_apart_only_where_fcl_finds_them_apart(scene_name):
    """Link-obstacle pairs that pass the sphere broad phase, with rotated primitives of every
    kind and env-5: every pair certified apart is apart for FCL, for every kind of primitive,
    and nearly every apart one is certified (measured: all of them)."""
    scene = Scene(obstacles=_shapes()) if scene_name == "rotated" else load_scene(scene_name)
    checker = CollisionChecker(scene, robot=PANDA)
    q = PANDA.sample_configurations(4000, 5)
    T = checker.link_transforms(q)
    k, li, o = np.nonzero(checker._env_candidates(T))
    links = checker._env_links_array[li]
    prim = checker._primitives
    mine = hull_primitive_apart(checker._hull_vertices, checker._hull_offsets, checker._hull_adj_offsets,
                                checker._hull_adj, checker._hull_centroids, T, k, links, o, prim.kind, prim.rotation,
                                prim.position, prim.size)
    touch = np.array([_fcl_hulls_touch(checker, links[i], T[k[i], links[i]], obstacle=checker._obstacles[o[i]])
                      for i in range(len(k))])
    assert not (mine & touch).any(), "a touching pair called apart"
    kinds = prim.kind[o]
    for kind in np.unique(kinds):
        apart = ~touch & (kinds == kind)
        assert apart.sum() > 20 and touch[kinds == kind].any(), (kind, apart.sum())
        assert (mine & apart).sum() >= 0.97 * apart.sum(), (kind, (mine & apart).sum(), apart.sum())
    if scene_name == "rotated":
        assert set(np.unique(kinds)) == {0, 1, 2, 3}, "every kind of primitive tried"


def test_the_checker_gives_the_same_verdicts_with_and_without_it():
    """Free masks and labels with the separation on and off, env-5 and rotated primitives."""
    for scene in (load_scene("env-5"), Scene(obstacles=_shapes())):
        q = PANDA.sample_configurations(3000, 9)
        out = {}
        for on in (True, False):
            checker = CollisionChecker(scene, convex_separation=on, robot=PANDA)
            labels = checker.check(q)
            out[on] = (checker.free(q), checker.free(q, env=False), labels.self_collision, labels.env_collision)
        for with_it, without in zip(out[True], out[False]):
            np.testing.assert_array_equal(with_it, without)
        assert out[True][2].any() and out[True][3].any() and out[True][0].any()


def test_hull_graph_links_each_vertex_to_its_hull_neighbours():
    """A cube's corners: three neighbours each (its triangulated faces add the face diagonals)."""
    cube = np.array([[x, y, z] for x in (0.0, 1) for y in (0.0, 1) for z in (0.0, 1)])
    offsets, adj_offsets, adj = hull_graph([cube])
    assert offsets.tolist() == [0, 8]
    degree = np.diff(adj_offsets)
    assert (degree >= 3).all() and (degree <= 6).all()
    for v in range(8):
        neighbours = cube[adj[adj_offsets[v]:adj_offsets[v + 1]]]
        edges = np.abs(neighbours - cube[v]).sum(1)
        assert (edges == 1).sum() == 3, (v, neighbours)      # the cube's own three edges


def test_warm_up_compiles_every_variant_the_checks_call():
    """After the workers' warm-up, map mode's checks (free masks on frames sliced from FK's,
    labels, self-only masks) compile nothing more: no request pays for numba."""
    import viik.collision.convex_separation as convex_separation
    from viik.inference.check_worker import warm_paths
    from viik.inference.uniform_draws import uniform_batch

    warm_paths()
    count = {name: len(getattr(convex_separation, name).signatures) for name in ("hulls_apart", "hull_primitive_apart")}
    checker = CollisionChecker(load_scene("env-5"), robot=PANDA)
    q = PANDA.sample_configurations(500, 2)
    frames = PANDA.frames(q)
    checker.free(q, transforms=frames[:, :len(PANDA.link_names)])
    checker.free(q)
    checker.check(q)
    checker.free(q, env=False)
    checker.self_free_proven(q)
    T = PANDA.tcp_transform(q[:1])[0]
    uniform_batch(checker, PANDA, T, 300, 0, 0.0, None)
    assert {name: len(getattr(convex_separation, name).signatures) for name in count} == count
