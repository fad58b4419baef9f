"""A second robot, built from a small URDF: FK, collision, refinement and the flow's
dimensions run on it unchanged (nothing assumes the Panda)."""

import fcl
import numpy as np
import pytest
import torch

from tests.conftest import REPO
from viik.collision import CollisionChecker
from viik.ik.refine import refine_samples
from viik.robot import Robot
from viik.robot.geometry import pose_errors
from viik.scenes import Scene

URDF = REPO / "tests" / "assets" / "toy_arm.urdf"


@pytest.fixture(scope="module")
def toy() -> Robot:
    return Robot.from_urdf(URDF, tcp_link="tool", ready=(0.0, 0.3, 0.6))


def test_description_is_read_from_the_urdf(toy):
    assert toy.name == "toy_arm" and toy.dof == 3 and toy.joint_names == ("yaw", "shoulder", "elbow")
    np.testing.assert_allclose(toy.lower, [-3.1, -2.0, -2.6])
    np.testing.assert_allclose(toy.upper, [3.1, 2.0, 2.6])
    assert toy.link_names == ("base", "upper", "fore", "wrist")
    # adjacent links (one joint apart) are never checked; the others are
    assert toy.self_collision_pairs == ((0, 2), (0, 3), (1, 3))
    assert toy.static_links == (0,) and toy.tcp_rigid_links == (3,) and toy.arm_links == (1, 2)
    assert toy.closed_form() is None
    with pytest.raises(ValueError, match="ready pose"):
        Robot.from_urdf(URDF, tcp_link="tool", ready=(0.0, 3.0, 0.0))


def test_forward_kinematics_and_jacobian(toy):
    T = toy.tcp_transform(np.zeros((1, 3)))[0]
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.95], atol=1e-12)
    # shoulder at +90 deg about y: the forearm and wrist point along +x from z = 0.4
    T = toy.tcp_transform(np.array([[0.0, np.pi / 2, 0.0]]))[0]
    np.testing.assert_allclose(T[:3, 3], [0.55, 0, 0.4], atol=1e-12)
    q = toy.sample_configurations(4, 0)
    T, J = toy.tcp_jacobian(q)
    h = 1e-6
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        dp = (toy.tcp_transform(q + dq)[:, :3, 3] - toy.tcp_transform(q - dq)[:, :3, 3]) / (2 * h)
        np.testing.assert_allclose(J[:, :3, j], dp, atol=1e-6)


def _brute_force(toy: Robot, q: np.ndarray, obstacle=None) -> tuple[np.ndarray, np.ndarray]:
    """All-pairs FCL on the link meshes, no broad phase: the reference verdicts."""
    objects = []
    for name in toy.link_names:
        m = toy.link_mesh(name)
        bvh = fcl.BVHModel()
        bvh.beginModel(len(m.vertices), len(m.faces))
        bvh.addSubModel(m.vertices, m.faces)
        bvh.endModel()
        objects.append(fcl.CollisionObject(bvh, fcl.Transform()))
    self_hit, env_hit = np.zeros(len(q), bool), np.zeros(len(q), bool)
    for k, T in enumerate(toy.link_transforms(q)):
        for obj, Ti in zip(objects, T):
            obj.setTransform(fcl.Transform(Ti[:3, :3], Ti[:3, 3]))
        req = fcl.CollisionRequest()
        self_hit[k] = any(fcl.collide(objects[a], objects[b], req, fcl.CollisionResult())
                          for a, b in toy.self_collision_pairs)
        if obstacle is not None:
            env_hit[k] = any(fcl.collide(objects[i], obstacle, req, fcl.CollisionResult()) for i in toy.env_links)
    return self_hit, env_hit


def test_collision_matches_all_pairs_fcl(toy):
    scene = Scene.model_validate({"name": "toy", "obstacles": [
        {"type": "box", "position": [0.35, 0.0, 0.5], "size": [0.1, 0.6, 0.6]}]})
    box = fcl.CollisionObject(fcl.Box(0.1, 0.6, 0.6), fcl.Transform(np.eye(3), np.array([0.35, 0.0, 0.5])))
    # random configurations plus a shoulder x elbow grid that folds the wrist back onto the arm
    grid = np.stack(np.meshgrid([0.0, 1.0], np.linspace(-2.0, 2.0, 9), np.linspace(-2.6, 2.6, 9)), -1).reshape(-1, 3)
    q = np.concatenate([toy.sample_configurations(300, 1), grid])
    labels = CollisionChecker(scene, robot=toy).check(q)
    self_ref, env_ref = _brute_force(toy, q, box)
    np.testing.assert_array_equal(labels.self_collision, self_ref)
    np.testing.assert_array_equal(labels.env_collision, env_ref)
    # the sample exercises both verdicts of both checks
    assert 0 < self_ref.sum() < len(q) and 0 < env_ref.sum() < len(q)


def test_refinement_is_lm_alone_and_reaches_reachable_targets(toy):
    rng = np.random.default_rng(2)
    truth = toy.sample_configurations(200, rng)
    targets = toy.tcp_transform(truth)
    seeds = np.clip(truth + rng.normal(0, 0.15, truth.shape), toy.lower, toy.upper)
    result = refine_samples(seeds, targets, lm_iterations=20, robot=toy)
    pos, ang = pose_errors(toy.tcp_transform(result.q), targets)
    assert result.converged.mean() > 0.95
    assert (pos[result.converged] < 1e-4).all() and (ang[result.converged] < np.radians(0.05)).all()
    assert toy.within_limits(result.q).all()


def test_flow_dimensions_follow_the_robot(toy):
    from viik.sampler.dequantize import build_targets, flow_dim, split_samples
    from viik.sampler.model import ModelConfig, VisionFlow

    model = VisionFlow(ModelConfig(blocks=2, hidden=16, latent_blocks=1, latent_hidden=16, latent_dim=4,
                                   feature_dim=8, robot=toy.name, dof=toy.dof))
    q = torch.as_tensor(toy.sample_configurations(5, 3))
    x = build_targets(q, torch.zeros(5, dtype=torch.bool), torch.ones(5, dtype=torch.bool), robot=toy).float()
    assert x.shape == (5, flow_dim(3)) == (5, 6)
    h = model.image_feature(torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8))
    pose = torch.tensor([[0.3, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]]).expand(5, 7)
    assert model.log_prob(x, h, pose, torch.zeros(5, 4)).shape == (5,)
    q_norm, s_self, s_env = split_samples(model.sample(h, pose, torch.randn(5, 6), torch.zeros(5, 4)))
    assert q_norm.shape == (5, 3) and s_self.shape == s_env.shape == (5,)
    np.testing.assert_allclose(toy.denormalize(toy.normalize(q.numpy())), q.numpy())


def test_rendering_draws_the_toy_robot(toy):
    from viik.vision.render import SceneRenderer

    table = Scene.model_validate({"name": "table", "obstacles": [
        {"type": "box", "position": [0.0, 0.0, -0.02], "size": [1.6, 1.6, 0.04]}]})
    renderer = SceneRenderer(table, robot=toy)
    try:
        upright = renderer.render(np.zeros(3))["front"].astype(int)
        bent = renderer.render(np.array([0.0, 1.5, 0.5]))["front"].astype(int)
    finally:
        renderer.close()
    assert upright.shape == (128, 128, 3)
    assert (np.abs(upright - bent).sum(-1) > 30).sum() > 100     # the arm moved in the picture
