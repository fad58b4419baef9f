"""The scene field: a truncated signed distance to the obstacles, predicted from the images.

The rig is calibrated, so image features can be lifted into the workcell (pixel-aligned
implicit functions: Saito et al., PIFu, 2019; Yu et al., pixelNeRF, 2021). For a query
point X in the base frame and every view v with intrinsics K_v and ``T_base_camera`` T_v:

    X_c = T_v^-1 X,   depth = -z_c (OpenGL cameras look along -z),
    (u, v) = (c_x + f_x x_c / depth, c_y - f_y y_c / depth)          pixels, rows downwards
    a_v(X) = silu( sum_l W_l F_l(u, v) + W_rgb I(u, v) + w_m m + w_d depth + b_v )

with F_l the feature maps of a small GroupNorm CNN shared by the views (three scales) and
sampled bilinearly, I the pixel colour, m = 1 when X projects inside the image in front of
the camera. Because bilinear sampling is linear, each W_l is applied to the feature map
before sampling (a 1x1 convolution), which makes a dense grid of queries cheap. Then

    d(X) = T tanh( MLP([a_1(X), ..., a_V(X), gamma(X)]) )

with gamma the position and its Fourier features (Mildenhall et al., 2020), T the
truncation. Supervision is the exact signed distance (:mod:`viik.sdf`) clipped to [-T, T];
the robot drawn in the images is not an obstacle, and the training points include its
links. The service evaluates d once per image set on a regular grid over
:data:`viik.field_data.FIELD_BOX` (cached with the image feature) and scores configurations
by their link spheres against it (:mod:`viik.env_score`).

Example:
    >>> from viik.rig import DEFAULT_RIG
    >>> field = SceneField(DEFAULT_RIG, SceneFieldConfig(width=8))
    >>> images = torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8)
    >>> field(images, torch.zeros(1, 5, 3)).shape
    torch.Size([1, 5])
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from viik.grid import GridSpec, grid_points
from viik.rig import CameraRig

__all__ = ["SceneFieldConfig", "SceneField", "grid_points", "GridSpec"]


@dataclass(frozen=True)
class SceneFieldConfig:
    width: int = 32               # channels of the CNN's first scale (then 1.5x and 2x)
    view_features: int = 32       # per-view feature a_v
    hidden: int = 96              # point MLP width
    frequencies: int = 4          # Fourier features of the position
    truncation: float = 0.15      # metres

    def to_dict(self) -> dict:
        return asdict(self)


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 8), channels)


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> None:
        super().__init__(nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False), _norm(c_out), nn.SiLU())


class _Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_ConvBlock(channels, channels), nn.Conv2d(channels, channels, 3, 1, 1, bias=False),
                                  _norm(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.silu(x + self.body(x))


class SceneField(nn.Module):
    """Images (S, V, 3, H, W) uint8 + points (S, P, 3) -> truncated signed distance (S, P)."""

    def __init__(self, rig: CameraRig, config: SceneFieldConfig = SceneFieldConfig()) -> None:
        super().__init__()
        self.config = c = config
        self.rig_json = rig.to_json()
        w1, w2, w3 = c.width, c.width * 3 // 2, c.width * 2
        self.scale1 = nn.Sequential(_ConvBlock(3, w1, 5, 2), _ConvBlock(w1, w1))                  # H/2
        self.scale2 = nn.Sequential(_ConvBlock(w1, w2, 3, 2), _Residual(w2), _Residual(w2))       # H/4
        self.scale3 = nn.Sequential(_ConvBlock(w2, w3, 3, 2), _Residual(w3), _Residual(w3))       # H/8
        f = c.view_features
        # Per-scale projections, applied before sampling (bilinear sampling is linear).
        self.project = nn.ModuleList([nn.Conv2d(ch, f, 1, bias=False) for ch in (w1, w2, w3)])
        self.project_rgb = nn.Conv2d(3, f, 1, bias=False)
        self.view_bias = nn.Parameter(torch.zeros(len(rig.views), f))
        self.mask_weight = nn.Parameter(torch.zeros(f))
        self.depth_weight = nn.Parameter(torch.zeros(f))
        pos_dim = 3 + 6 * c.frequencies
        self.mlp = nn.Sequential(nn.Linear(len(rig.views) * f + pos_dim, c.hidden), nn.SiLU(),
                                 nn.Linear(c.hidden, c.hidden), nn.SiLU(), nn.Linear(c.hidden, 1))
        views = rig.views
        K = np.stack([v.intrinsics(rig.width, rig.height) for v in views])
        T_inv = np.stack([np.linalg.inv(v.extrinsics()) for v in views])
        self.register_buffer("K", torch.tensor(K, dtype=torch.float32), persistent=False)
        self.register_buffer("T_camera_base", torch.tensor(T_inv, dtype=torch.float32), persistent=False)
        from viik.field_data import FIELD_BOX

        lo, hi = FIELD_BOX
        self.register_buffer("box_centre", torch.tensor((lo + hi) / 2, dtype=torch.float32), persistent=False)
        self.register_buffer("box_half", torch.tensor((hi - lo) / 2, dtype=torch.float32), persistent=False)
        self.image_size = (rig.height, rig.width)

    # -- images ---------------------------------------------------------------------------
    def feature_maps(self, images: torch.Tensor) -> list[torch.Tensor]:
        """(S, V, 3, H, W) uint8 -> projected maps, each (S*V, f, h, w): three scales + colour."""
        s, v = images.shape[:2]
        x = images.reshape(s * v, *images.shape[2:]).float() / 127.5 - 1.0
        f1 = self.scale1(x)
        f2 = self.scale2(f1)
        f3 = self.scale3(f2)
        return [p(f) for p, f in zip(self.project, (f1, f2, f3))] + [self.project_rgb(x)]

    # -- points ---------------------------------------------------------------------------
    def _project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(S, P, 3) -> normalised image coordinates (S, V, P, 2), mask (S, V, P), depth (S, V, P)."""
        R, t = self.T_camera_base[:, :3, :3], self.T_camera_base[:, :3, 3]
        cam = torch.einsum("vij,spj->svpi", R, points) + t[None, :, None, :]
        depth = -cam[..., 2]
        safe = depth.clamp_min(1e-3)
        fx, fy = self.K[:, 0, 0][None, :, None], self.K[:, 1, 1][None, :, None]
        cx, cy = self.K[:, 0, 2][None, :, None], self.K[:, 1, 2][None, :, None]
        u = cx + fx * cam[..., 0] / safe
        v = cy - fy * cam[..., 1] / safe
        h, w = self.image_size
        uv = torch.stack([u / w * 2 - 1, v / h * 2 - 1], dim=-1)
        inside = (depth > 0.05) & (uv.abs() <= 1).all(-1)
        # Points behind a camera must not sample the image at their mirrored pixel.
        uv = torch.where(inside[..., None], uv, torch.full_like(uv, 2.0))
        return uv, inside.to(points.dtype), depth

    def _positional(self, points: torch.Tensor) -> torch.Tensor:
        x = (points - self.box_centre) / self.box_half
        freqs = 2.0 ** torch.arange(self.config.frequencies, dtype=x.dtype, device=x.device) * np.pi
        angles = (x[..., None] * freqs).flatten(-2)
        return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=-1)

    def query(self, maps: list[torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        """Distances (S, P) at points (S, P, 3) from :meth:`feature_maps` of S image sets."""
        s, p = points.shape[:2]
        v = len(self.rig_json["views"])
        uv, inside, depth = self._project(points)
        grid = uv.reshape(s * v, p, 1, 2)
        a = sum(nn.functional.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                for m in maps)                                               # (S*V, f, P, 1)
        a = a.reshape(s, v, -1, p).permute(0, 3, 1, 2)                       # (S, P, V, f)
        a = a + inside.permute(0, 2, 1)[..., None] * self.mask_weight + \
            (depth.permute(0, 2, 1)[..., None] / 2.0) * self.depth_weight + self.view_bias
        a = nn.functional.silu(a).reshape(s, p, -1)
        out = self.mlp(torch.cat([a, self._positional(points)], dim=-1)).squeeze(-1)
        return self.config.truncation * torch.tanh(out)

    def forward(self, images: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return self.query(self.feature_maps(images), points)

    def grid(self, images: torch.Tensor, spec: GridSpec, chunk: int = 65536) -> torch.Tensor:
        """(S, X, Y, Z) distances on the grid's nodes."""
        maps = self.feature_maps(images)
        nodes = torch.as_tensor(grid_points(spec), dtype=torch.float32)
        parts = [self.query(maps, nodes[i:i + chunk][None].expand(images.shape[0], -1, -1))
                 for i in range(0, len(nodes), chunk)]
        return torch.cat(parts, dim=1).reshape(images.shape[0], *spec.shape)
