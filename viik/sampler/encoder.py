"""Image encoder: a multi-view image set -> one image feature ``h``.

ViIK (DESIGN.md §1, step 1): sequential MBConv blocks (EfficientNet's inverted bottleneck:
1x1 expansion, 3x3 depthwise convolution, squeeze-and-excitation, 1x1 projection; Tan & Le,
2019) with stride-2 downsampling, then a Linear layer. Each view passes through the same
convolutional trunk; the per-view vectors are concatenated in rig order (so the feature
knows which camera saw what) and projected to ``h``. ``h`` depends on the images only, so
the service computes it once per image set and caches it.

No batch normalisation: a training batch holds a single image set, and the exported
encoder must behave the same for one set as for many.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["MBConv", "SqueezeExcite", "ImageEncoder"]


class SqueezeExcite(nn.Module):
    """Channel gating s = sigmoid(W2 silu(W1 mean_hw(x))), x <- x * s (Hu et al., 2018)."""

    def __init__(self, channels: int, reduced: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(channels, reduced, 1)
        self.expand = nn.Conv2d(reduced, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x.mean(dim=(2, 3), keepdim=True)
        return x * torch.sigmoid(self.expand(nn.functional.silu(self.reduce(s))))


class MBConv(nn.Module):
    """Inverted-bottleneck block (B, C_in, H, W) -> (B, C_out, H / stride, W / stride)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, expand: int = 4) -> None:
        super().__init__()
        hidden = c_in * expand
        self.expand = nn.Conv2d(c_in, hidden, 1)
        self.depthwise = nn.Conv2d(hidden, hidden, 3, stride, 1, groups=hidden)
        self.se = SqueezeExcite(hidden, max(4, c_in // 4))
        self.project = nn.Conv2d(hidden, c_out, 1)
        self.residual = stride == 1 and c_in == c_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = nn.functional.silu(self.expand(x))
        h = nn.functional.silu(self.depthwise(h))
        h = self.project(self.se(h))
        return x + h if self.residual else h


class ImageEncoder(nn.Module):
    """(S, V, 3, H, W) uint8 image sets -> (S, feature_dim) features.

    Args:
        views: number of views in the rig (V).
        feature_dim: size of ``h``.
        widths: channels of the stem and of each stride-2 MBConv stage.

    Example:
        >>> enc = ImageEncoder(views=4)
        >>> enc(torch.zeros(1, 4, 3, 128, 128, dtype=torch.uint8)).shape
        torch.Size([1, 128])
    """

    def __init__(self, views: int = 4, feature_dim: int = 128, widths: tuple[int, ...] = (16, 24, 40, 64, 96)) -> None:
        super().__init__()
        self.views = views
        # A 4x4 stride-4 "patchify" stem: the full-resolution stages dominate the CPU cost
        # of a stride-2 stem, and 128 px views keep enough detail at 32x32 after it.
        self.stem = nn.Conv2d(3, widths[0], 4, 4, 0)
        stages = []
        for c_in, c_out in zip(widths[:-1], widths[1:]):
            stages += [MBConv(c_in, c_out, stride=2), MBConv(c_out, c_out, stride=1)]
        self.stages = nn.Sequential(*stages)
        self.project = nn.Linear(views * widths[-1], feature_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        s, v = images.shape[:2]
        x = images.reshape(s * v, *images.shape[2:]).float() / 127.5 - 1.0
        x = self.stages(nn.functional.silu(self.stem(x)))
        x = x.mean(dim=(2, 3)).reshape(s, -1)
        return self.project(x)
