"""The scene field: a truncated signed distance to the obstacles, from calibrated views.

Image features are lifted into the workcell through each view's own calibration
(pixel-aligned implicit functions: Saito et al., PIFu, 2019; Yu et al., pixelNeRF, 2021)
and fused by a pooling that depends on neither the number nor the order of the views
(the multi-view recipe of pixelNeRF and IBRNet, Wang et al., 2021). For a query point X in
the base frame and a view v with intrinsics K_v and ``T_camera_base`` T_v (OpenGL axes,
:mod:`viik.vision.rig`):

    X_c = T_v X,   depth = -z_c,   (u, v) = (c_x + f_x x_c / depth, c_y - f_y y_c / depth)
    m_v(X) = [depth > 5 cm and (u, v) inside the image]                       the view sees X
    a_v(X) = silu( sum_l W_l F_l(u, v) + W_rgb I(u, v) + w_m m + w_d depth + W_dir r_v(X) )
    b_v(X) = silu( W_b a_v(X) )                                              a per-view layer

with F_l the feature maps of a small GroupNorm CNN shared by the views (three scales),
sampled bilinearly, and r_v the unit ray from the camera to X in the base frame (the view's
viewing direction). Bilinear sampling is linear, so each W_l is applied to the feature map
before sampling (a 1x1 convolution), which makes a dense grid of queries cheap. The views
that see X are pooled,

    n(X) = sum_v m_v,   mean = sum_v m_v b_v / max(n, 1),   max = max_{v: m_v = 1} b_v   (0 where n = 0)

and the distance is

    d(X) = T tanh( MLP([mean, max, min(n, 4) / 4, [n >= 1], [n >= 2], gamma(X)]) )

with gamma the position and its Fourier features (Mildenhall et al., 2020), T the
truncation. ``n(X)`` is also returned: the service counts a point seen by fewer than two
views as unobserved (one view cannot place a point along its ray). Supervision is the exact
signed distance (:mod:`viik.collision.sdf`) clipped to [-T, T]; the robot drawn in the images is not
an obstacle, and the training points include its links.

Example:
    >>> from viik.vision.rig import DEFAULT_RIG
    >>> field = SceneField(SceneFieldConfig(width=8))
    >>> images = torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8)
    >>> K, T = (torch.from_numpy(a)[None] for a in DEFAULT_RIG.arrays())
    >>> d, n = field(images, K, T, torch.zeros(1, 5, 3))
    >>> d.shape, n.shape
    (torch.Size([1, 5]), torch.Size([1, 5]))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from viik.vision.grid import FIELD_BOX, MIN_VIEWS_OBSERVED, GridSpec, grid_points

__all__ = ["SceneFieldConfig", "SceneField", "grid_points", "GridSpec", "MIN_VIEWS_OBSERVED", "warm_start"]


@dataclass(frozen=True)
class SceneFieldConfig:
    width: int = 32               # channels of the CNN's first scale (then 1.5x and 2x)
    view_features: int = 32       # per-view feature a_v
    hidden: int = 96              # point MLP width
    frequencies: int = 4          # Fourier features of the position
    truncation: float = 0.15      # metres
    image_size: int = 128         # the working resolution every view is resampled to (square)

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
    """Images (S, V, 3, H, W) uint8 + calibration + points (S, P, 3) -> distance and view count (S, P)."""

    def __init__(self, config: SceneFieldConfig = SceneFieldConfig()) -> None:
        super().__init__()
        self.config = c = config
        w1, w2, w3 = c.width, c.width * 3 // 2, c.width * 2
        self.scale1 = nn.Sequential(_ConvBlock(3, w1, 5, 2), _ConvBlock(w1, w1))                  # H/2
        self.scale2 = nn.Sequential(_ConvBlock(w1, w2, 3, 2), _Residual(w2), _Residual(w2))       # H/4
        self.scale3 = nn.Sequential(_ConvBlock(w2, w3, 3, 2), _Residual(w3), _Residual(w3))       # H/8
        f = c.view_features
        # Per-scale projections, applied before sampling (bilinear sampling is linear).
        self.project = nn.ModuleList([nn.Conv2d(ch, f, 1, bias=False) for ch in (w1, w2, w3)])
        self.project_rgb = nn.Conv2d(3, f, 1, bias=False)
        self.mask_weight = nn.Parameter(torch.zeros(f))
        self.depth_weight = nn.Parameter(torch.zeros(f))
        self.direction = nn.Linear(3, f)
        self.per_view = nn.Linear(f, f)
        pos_dim = 3 + 6 * c.frequencies
        self.mlp = nn.Sequential(nn.Linear(2 * f + 3 + pos_dim, c.hidden), nn.SiLU(),
                                 nn.Linear(c.hidden, c.hidden), nn.SiLU(), nn.Linear(c.hidden, 1))
        lo, hi = FIELD_BOX
        self.register_buffer("box_centre", torch.tensor((lo + hi) / 2, dtype=torch.float32), persistent=False)
        self.register_buffer("box_half", torch.tensor((hi - lo) / 2, dtype=torch.float32), persistent=False)

    # -- images ---------------------------------------------------------------------------
    def feature_maps(self, images: torch.Tensor) -> list[torch.Tensor]:
        """(S, V, 3, H, W) uint8 or float in [0, 255] -> projected maps, each (S*V, f, h, w)."""
        s, v = images.shape[:2]
        x = images.reshape(s * v, *images.shape[2:]).float() / 127.5 - 1.0
        f1 = self.scale1(x)
        f2 = self.scale2(f1)
        f3 = self.scale3(f2)
        return [p(f) for p, f in zip(self.project, (f1, f2, f3))] + [self.project_rgb(x)]

    # -- points ---------------------------------------------------------------------------
    def _project(self, K: torch.Tensor, T: torch.Tensor, points: torch.Tensor, size: tuple[int, int]):
        """Normalised image coordinates (S, V, P, 2), mask (S, V, P), depth (S, V, P), rays (S, V, P, 3)."""
        R, t = T[:, :, :3, :3], T[:, :, :3, 3]
        cam = torch.einsum("svij,spj->svpi", R, points) + t[:, :, None, :]
        depth = -cam[..., 2]
        safe = depth.clamp_min(1e-3)
        fx, fy = K[:, :, 0, 0, None], K[:, :, 1, 1, None]
        cx, cy = K[:, :, 0, 2, None], K[:, :, 1, 2, None]
        u = cx + fx * cam[..., 0] / safe
        v = cy - fy * cam[..., 1] / safe
        h, w = size
        uv = torch.stack([u / w * 2 - 1, v / h * 2 - 1], dim=-1)
        inside = (depth > 0.05) & (uv.abs() <= 1).all(-1)
        # Points behind a camera must not sample the image at their mirrored pixel.
        uv = torch.where(inside[..., None], uv, torch.full_like(uv, 2.0))
        # The ray from the camera to the point, in the base frame: R^T cam / |cam|.
        ray = torch.einsum("svji,svpj->svpi", R, cam)
        ray = ray / ray.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return uv, inside.to(points.dtype), depth, ray

    def _positional(self, points: torch.Tensor) -> torch.Tensor:
        x = (points - self.box_centre) / self.box_half
        freqs = 2.0 ** torch.arange(self.config.frequencies, dtype=x.dtype, device=x.device) * np.pi
        angles = (x[..., None] * freqs).flatten(-2)
        return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=-1)

    def query(self, maps: list[torch.Tensor], K: torch.Tensor, T: torch.Tensor, points: torch.Tensor,
              view_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Distances and view counts (S, P) at points (S, P, 3) from :meth:`feature_maps` of S image
        sets of V views with intrinsics K (S, V, 3, 3) and ``T_camera_base`` T (S, V, 4, 4) at the
        maps' image size; ``view_mask`` (S, V) marks the views that exist (padding otherwise)."""
        s, p = points.shape[:2]
        v = K.shape[1]
        size = (maps[-1].shape[-2], maps[-1].shape[-1])
        uv, inside, depth, ray = self._project(K, T, points, size)
        if view_mask is not None:
            inside = inside * view_mask[:, :, None]
        grid = uv.reshape(s * v, p, 1, 2)
        a = sum(nn.functional.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                for m in maps)                                               # (S*V, f, P, 1)
        a = a.reshape(s, v, -1, p).permute(0, 1, 3, 2)                       # (S, V, P, f)
        a = a + inside[..., None] * self.mask_weight + (depth[..., None] / 2.0) * self.depth_weight + \
            self.direction(ray)
        b = nn.functional.silu(self.per_view(nn.functional.silu(a)))
        seen = inside[..., None]
        n = inside.sum(1)                                                    # (S, P)
        mean = (b * seen).sum(1) / n.clamp_min(1)[..., None]
        # The max over the views that see the point (silu is >= -0.28: -1 is below any of them);
        # 0 where none does, as the mean.
        pooled = (b * seen - (1 - seen)).max(1).values * (n > 0).to(b.dtype)[..., None]
        counts = torch.stack([n.clamp(max=4) / 4, (n >= 1).to(n.dtype), (n >= 2).to(n.dtype)], dim=-1)
        out = self.mlp(torch.cat([mean, pooled, counts, self._positional(points)], dim=-1)).squeeze(-1)
        return self.config.truncation * torch.tanh(out), n

    def forward(self, images: torch.Tensor, K: torch.Tensor, T: torch.Tensor, points: torch.Tensor,
                view_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.query(self.feature_maps(images), K, T, points, view_mask)

    def grid(self, images: torch.Tensor, K: torch.Tensor, T: torch.Tensor, spec: GridSpec,
             chunk: int = 65536) -> tuple[torch.Tensor, torch.Tensor]:
        """(S, X, Y, Z) distances and view counts on the grid's nodes."""
        maps = self.feature_maps(images)
        nodes = torch.as_tensor(grid_points(spec), dtype=torch.float32)
        parts = [self.query(maps, K, T, nodes[i:i + chunk][None].expand(images.shape[0], -1, -1))
                 for i in range(0, len(nodes), chunk)]
        d = torch.cat([q[0] for q in parts], dim=1).reshape(images.shape[0], *spec.shape)
        n = torch.cat([q[1] for q in parts], dim=1).reshape(images.shape[0], *spec.shape)
        return d, n


def warm_start(field: SceneField, state: dict) -> list[str]:
    """Copy the image trunk (CNN, projections, mask and depth weights) of an older field's
    state dict into ``field``; returns the names copied. The fusion layers start fresh."""
    own = field.state_dict()
    copied = [k for k, t in state.items() if k in own and own[k].shape == t.shape and not k.startswith("mlp.")]
    field.load_state_dict({**own, **{k: state[k] for k in copied}})
    return copied
