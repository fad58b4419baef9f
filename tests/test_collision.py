"""Hand-built collision cases: known colliding and known free, for self and environment."""

import numpy as np

from viik.collision import SELF_COLLISION_PAIRS, CollisionChecker, compute_allowed_collisions
from viik.robot import PANDA
from viik.scenes import Box, Scene, Sphere

READY = PANDA.ready  # the Panda's "ready" pose
# Elbow folded so that the hand swings back into the base and shoulder (links 0-2).
FOLDED = np.array([0.0, 0.2, 0.0, -3.0, 0.0, 0.2, 0.0])


def test_ready_pose_is_free_of_self_collision():
    labels = CollisionChecker(robot=PANDA).check(READY[None])
    assert not labels.self_collision[0]
    assert labels.env_collision is None


def test_folded_arm_self_collides():
    assert CollisionChecker(robot=PANDA).check(FOLDED[None]).self_collision[0]


def test_self_free_proofs_are_never_wrong_and_prove_most_free_configurations():
    """The cheap self-collision proof (no narrow phase) never calls a colliding configuration
    free, and proves most of the free ones free (map mode's probe skip relies on both)."""
    checker = CollisionChecker(None, robot=PANDA)
    q = PANDA.sample_configurations(3000, 21)
    colliding = checker.check(q, env=False).self_collision
    proven = checker.self_free_proven(q)
    assert colliding.sum() > 50 and not (proven & colliding).any()
    assert proven[~colliding].mean() > 0.6


def test_box_around_the_hand_collides_and_far_box_does_not():
    checker = CollisionChecker(Scene(obstacles=[Box(size=(0.1, 0.1, 0.1), position=(0.0, 0.0, 0.0))]), robot=PANDA)
    # The ready pose's TCP is at (0.307, 0, 0.487), between the open fingers; the hand body
    # spans z 0.52 .. 0.62 above it.
    near = Scene(obstacles=[Sphere(radius=0.03, position=(0.307, 0.0, 0.56))])
    between_fingers = Scene(obstacles=[Sphere(radius=0.01, position=(0.307, 0.0, 0.487))])
    assert not CollisionChecker(between_fingers, robot=PANDA).check(READY[None]).env_collision[0]
    far = Scene(obstacles=[Sphere(radius=0.03, position=(-0.6, 0.6, 1.2))])
    assert CollisionChecker(near, robot=PANDA).check(READY[None]).env_collision[0]
    assert not CollisionChecker(far, robot=PANDA).check(READY[None]).env_collision[0]
    # A box overlapping only the fixed base link is ignored: link0 never moves.
    assert not checker.check(READY[None]).env_collision[0]


def test_table_plane_catches_configurations_below_it():
    table = Scene(obstacles=[Box(size=(2.0, 2.0, 0.05), position=(0.0, 0.0, -0.025))])
    down = READY.copy()
    down[1] = 1.7   # shoulder pitched fully forward: the hand goes below the table top
    down[3] = -0.1
    labels = CollisionChecker(table, robot=PANDA).check(np.stack([READY, down]))
    assert labels.env_collision.tolist() == [False, True]


def test_env_distance_is_positive_when_free_and_zero_in_contact():
    scene = Scene(obstacles=[Sphere(radius=0.05, position=(0.307, 0.3, 0.56))])
    checker = CollisionChecker(scene, robot=PANDA)
    d_free = checker.env_distance_from_transforms(checker.link_transforms(READY[None]))[0]
    assert 0.0 < d_free < 0.3
    touching = Scene(obstacles=[Sphere(radius=0.05, position=(0.307, 0.0, 0.56))])
    c2 = CollisionChecker(touching, robot=PANDA)
    assert c2.env_distance_from_transforms(c2.link_transforms(READY[None]))[0] == 0.0


def test_parallel_labels_equal_serial_labels():
    rng = np.random.default_rng(0)
    from viik.robot import PANDA

    q = PANDA.sample_configurations(600, rng)
    scene = Scene(obstacles=[Box(size=(0.4, 0.4, 0.4), position=(0.5, 0.0, 0.3))])
    serial = CollisionChecker(scene, robot=PANDA).check(q)
    from viik.inference.check_pool import CheckPool

    pool = CheckPool(processes=2)
    try:
        self_flags, env_flags = pool.check(q, scene, env=True, robot=PANDA)
    finally:
        pool.close()
    assert (serial.self_collision == self_flags).all()
    assert (serial.env_collision == env_flags).all()
    assert 0 < serial.env_collision.mean() < 1


def test_allowed_collision_list_is_reproduced_on_fewer_samples():
    # Fewer samples can only miss rare pairs, never invent one the frozen list lacks.
    derived = set(compute_allowed_collisions(n=300, seed=0, robot=PANDA))
    assert derived <= set(SELF_COLLISION_PAIRS)
    assert len(derived) >= len(SELF_COLLISION_PAIRS) // 2
