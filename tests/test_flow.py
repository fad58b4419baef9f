"""Coupling flow and VisionFlow: invertibility, log-det against autograd, shapes, seeds."""

import torch

from tests.conftest import tiny_model
from viik.robot import PANDA
from viik.sampler.dequantize import FLOW_DIM, build_targets, split_samples
from viik.sampler.flow import ConditionalFlow
from viik.sampler.model import pose_features


def _perturbed_flow(dim=10, cond=6, blocks=3, hidden=16):
    torch.manual_seed(0)
    flow = ConditionalFlow(dim, cond, blocks, hidden).double()
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return flow


def test_inverse_undoes_forward():
    flow = _perturbed_flow()
    x, c = torch.randn(64, 10, dtype=torch.float64), torch.randn(64, 6, dtype=torch.float64)
    z, _ = flow(x, c)
    assert (flow.inverse(z, c) - x).abs().max() < 1e-10
    assert (z - x).abs().max() > 0.1  # the map is not the identity


def test_log_det_matches_autograd_jacobian():
    flow = _perturbed_flow(dim=6, cond=3, blocks=2, hidden=8)
    x, c = torch.randn(4, 6, dtype=torch.float64), torch.randn(4, 3, dtype=torch.float64)
    _, logdet = flow(x, c)
    for i in range(4):
        ci = c[i : i + 1]
        J = torch.autograd.functional.jacobian(lambda v, ci=ci: flow(v[None], ci)[0][0], x[i])
        assert abs(torch.linalg.slogdet(J)[1] - logdet[i]) < 1e-9


def test_vision_flow_sample_inverts_normalising_direction():
    model = tiny_model(pathway="mbconv").eval()
    images = torch.randint(0, 256, (1, 4, 3, 128, 128), dtype=torch.uint8)
    pose = torch.tensor([[0.4, 0.1, 0.5, 0.0, 1.0, 0.0, 0.0]]).repeat(32, 1)
    eps = torch.randn(32, model.config.latent_dim)
    with torch.no_grad():
        h = model.image_feature(images)
        assert h.shape == (1, model.config.feature_dim) and h.dtype == torch.float32
        x = torch.randn(32, FLOW_DIM)
        cond = model.condition(h, pose, eps)
        z, _ = model.flow(x, cond)
        assert (model.sample(h, pose, z, eps) - x).abs().max() < 1e-4
        assert torch.isfinite(model.log_prob(x, h, pose, eps)).all()


def test_seeded_sampling_is_reproducible():
    model = tiny_model(pathway="mbconv").eval()
    images = torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8)
    pose = torch.tensor([[0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]]).repeat(8, 1)

    def draw(seed):
        g = torch.Generator().manual_seed(seed)
        z, eps = torch.randn(8, FLOW_DIM, generator=g), torch.randn(8, model.config.latent_dim, generator=g)
        with torch.no_grad():
            return model.sample(model.image_feature(images), pose, z, eps)

    assert torch.equal(draw(3), draw(3)) and not torch.equal(draw(3), draw(4))


def test_scene_code_reads_the_grid():
    """The flow's scene code must move with the obstacles, by a margin, not by round-off."""
    from viik.training.finetune import blank_grid

    model = tiny_model().eval()
    empty = torch.from_numpy(blank_grid())[None]
    wall = empty.clone()
    wall[:, :8] = -0.05          # a slab of obstacle across the back of the grid
    with torch.no_grad():
        torch.nn.init.normal_(model.encoder.project.weight)
        a, b = model.image_feature(empty), model.image_feature(wall)
    assert (a - b).abs().max() > 0.1 * a.abs().max()


def test_targets_and_split():
    q = torch.zeros(5, 7)
    x = build_targets(q, torch.tensor([True, False, True, False, True]), torch.zeros(5, dtype=torch.bool), robot=PANDA)
    assert x.shape == (5, FLOW_DIM)
    _, s_self, s_env = split_samples(x)
    assert (s_self[[0, 2, 4]] > 0.9).all() and (s_self[[1, 3]] < -0.9).all() and (s_env < -0.9).all()
    feats = pose_features(torch.tensor([[0.0, 0.0, 0.35, 1.0, 0.0, 0.0, 0.0]]))
    assert torch.allclose(feats, torch.tensor([[0.0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1]]))
