"""VisionFlow: the ViIK model p(x | p, I) (DESIGN.md §1).

Generative direction, for one image set I and target poses p:

1. h = E(I)                                   image feature, images only (cacheable)
2. mu, log_sigma = MLP([f(p), h]);  z0 = mu + sigma * eps,  eps ~ N(0, I_L)
3. z1 = G_psi^-1(z0; f(p))                    conditional latent flow
4. x = F_theta^-1(z; [f(p), z1]),  z ~ N(0, T^2 I_10)

with f(p) the pose features: the position and the nine entries of the rotation matrix
(continuous, unlike a quaternion's double cover). The reference implementation alternates
the main flow's condition between p and z1 block by block; at CPU sizes every block sees
both, so that the pose reaches each coupling (documented deviation).

Loss (ViIK's NLL): -log p(x | p, I) = 0.5 |F_theta(x)|^2 - log|det dF_theta/dx| + const.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from viik.inference.pose_normalisation import POSITION_CENTRE_M, POSITION_SCALE_M
from viik.sampler.dequantize import flow_dim
from viik.sampler.encoder import ImageEncoder
from viik.sampler.flow import ConditionalFlow

__all__ = ["ModelConfig", "VisionFlow", "SceneCode", "pose_features", "POSE_FEATURES"]

POSE_FEATURES = 12


@dataclass(frozen=True)
class ModelConfig:
    views: int = 4
    image_size: int = 128
    feature_dim: int = 128
    latent_dim: int = 32
    latent_blocks: int = 2
    latent_hidden: int = 128
    blocks: int = 8
    hidden: int = 192
    subnet_layers: int = 2
    clamp: float = 2.0
    flag_noise: float = 0.01
    pad_noise: float = 2.0
    #: "mbconv": h from the paper's MBConv image encoder; "field": h from the scene
    #: field's distance grid (:class:`SceneCode`), which carries the workcell's geometry.
    pathway: str = "mbconv"
    grid_shape: tuple[int, int, int] = (43, 43, 31)
    #: The robot description (:func:`viik.robot.robot_by_name`) and its joint count: the flow
    #: has dof + 3 dimensions.
    robot: str = "franka_panda"
    dof: int = 7

    def to_dict(self) -> dict:
        return asdict(self)


def _quat_to_rotation(qwxyz: torch.Tensor) -> torch.Tensor:
    q = qwxyz / qwxyz.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=-1)


def pose_features(pose: torch.Tensor) -> torch.Tensor:
    """(B, 7) [x, y, z, qw, qx, qy, qz] -> (B, 12): scaled position + rotation matrix rows."""
    centre = torch.tensor(POSITION_CENTRE_M, dtype=pose.dtype, device=pose.device)
    return torch.cat([(pose[:, :3] - centre) / POSITION_SCALE_M, _quat_to_rotation(pose[:, 3:])], dim=-1)


class SceneCode(nn.Module):
    """(S, X, Y, Z) distance grid (metres) -> (S, F) scene code h for the flow.

    The grid is turned into a soft "within ``band`` of an obstacle" occupancy,
    o = sigmoid((band - d) / 0.02), average-pooled by ``pool`` in every axis and projected
    linearly: a fixed-size summary of where the obstacles are, in the base frame.
    """

    def __init__(self, grid_shape: tuple[int, int, int], feature_dim: int, pool: int = 4, band: float = 0.05) -> None:
        super().__init__()
        self.pool, self.band = pool, band
        pooled = 1
        for n in grid_shape:
            pooled *= -(-n // pool)
        self.project = nn.Linear(pooled, feature_dim)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        occupancy = torch.sigmoid((self.band - grid) / 0.02)[:, None]
        pooled = nn.functional.avg_pool3d(occupancy, self.pool, self.pool, ceil_mode=True)
        return self.project(pooled.flatten(1))


class VisionFlow(nn.Module):
    """Image encoder + fusion + latent flow + main coupling flow.

    Example:
        >>> model = VisionFlow(ModelConfig(blocks=2, hidden=32))
        >>> h = model.image_feature(torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8))
        >>> pose = torch.tensor([[0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]])
        >>> x = model.sample(h, pose, torch.randn(1, 10), torch.randn(1, 32))   # (1, 10)
    """

    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        c = config
        if c.pathway == "field":
            self.encoder = SceneCode(tuple(c.grid_shape), c.feature_dim)
        elif c.pathway == "mbconv":
            self.encoder = ImageEncoder(c.views, c.feature_dim)
        else:
            raise ValueError(f"unknown image pathway {c.pathway!r}: 'mbconv' or 'field'")
        self.fusion = nn.Sequential(
            nn.Linear(POSE_FEATURES + c.feature_dim, 256), nn.SiLU(), nn.Linear(256, 2 * c.latent_dim)
        )
        self.latent_flow = ConditionalFlow(c.latent_dim, POSE_FEATURES, c.latent_blocks, c.latent_hidden,
                                           c.clamp, seed=1)
        self.flow = ConditionalFlow(flow_dim(c.dof), POSE_FEATURES + c.latent_dim, c.blocks, c.hidden, c.clamp,
                                    c.subnet_layers, seed=0)

    def image_feature(self, images: torch.Tensor) -> torch.Tensor:
        """(S, V, 3, H, W) uint8 images ("mbconv") or (S, X, Y, Z) distance grids ("field") -> (S, feature_dim)."""
        return self.encoder(images)

    def condition(self, h: torch.Tensor, pose: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Main-flow condition (B, 12 + L) from h (1 or B, F), poses (B, 7), eps (B, L)."""
        f = pose_features(pose)
        mu, log_sigma = self.fusion(torch.cat([f, h.expand(f.shape[0], -1)], dim=-1)).chunk(2, dim=-1)
        z0 = mu + torch.exp(log_sigma.clamp(-7, 2)) * eps
        z1 = self.latent_flow.inverse(z0, f)
        return torch.cat([f, z1], dim=-1)

    def log_prob(self, x: torch.Tensor, h: torch.Tensor, pose: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """log p(x | p, I) (B,) of flow targets x (B, dof + 3), up to the reparameterisation noise."""
        z, logdet = self.flow(x, self.condition(h, pose, eps))
        return -0.5 * (z * z).sum(-1) - 0.5 * flow_dim(self.config.dof) * torch.log(torch.tensor(2 * torch.pi)) + logdet

    def sample(self, h: torch.Tensor, pose: torch.Tensor, z: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Flow outputs x (B, dof + 3) for noise z (B, dof + 3) (already scaled by the temperature)."""
        return self.flow.inverse(z, self.condition(h, pose, eps))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
