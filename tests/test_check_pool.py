"""Exact checks over worker processes give the verdicts of the checks in this process."""

import numpy as np

from viik.collision import CollisionChecker
from viik.inference.check_pool import MIN_POOL_BATCH, CheckPool
from viik.robot import PANDA
from viik.scenes import load_scene


def test_pool_verdicts_equal_inline_ones():
    scene = load_scene("env-5")
    q = PANDA.sample_configurations(2 * MIN_POOL_BATCH + 7, 11)
    reference = CollisionChecker(scene).check(q)
    pool = CheckPool(processes=2)
    try:
        self_hit, env_hit = pool.check(q, scene, env=True)
        again_self, none = pool.check(q, None, env=False)          # a second scene in the same workers
    finally:
        pool.close()
    np.testing.assert_array_equal(self_hit, reference.self_collision)
    np.testing.assert_array_equal(env_hit, reference.env_collision)
    np.testing.assert_array_equal(again_self, reference.self_collision)
    assert none is None and 0 < env_hit.sum() < len(q) and self_hit.any()
