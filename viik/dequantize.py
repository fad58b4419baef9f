"""PaddingFlow dequantisation of the flow's training targets (Meng et al., 2024).

The flow models x = (q, x_sc, x_c) in R^9 where q are joint angles scaled to [-1, 1] and
the collision flags are -1 (free) / +1 (colliding). Discrete flags and the
one-dimensional IK solution manifolds give a degenerate density; PaddingFlow fixes both:

    x_flag <- x_flag + a * n,        n ~ N(0, 1)      (a about 0.01)
    x_pad   = b * m,                 m ~ N(0, 1)      (b about 2), appended as dim 10

At sampling time the padding output is dropped and the flag outputs are the predicted
collision scores (< 0 means predicted free).
"""

from __future__ import annotations

import torch

from viik.robot import normalize_joints

__all__ = ["FLOW_DIM", "build_targets", "split_samples"]

FLOW_DIM = 10


def build_targets(q: torch.Tensor, self_flag: torch.Tensor, env_flag: torch.Tensor, flag_noise: float = 0.01,
                  pad_noise: float = 2.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, 10) flow targets from joint angles (B, 7) radians and boolean flags (B,)."""
    flags = torch.stack([self_flag, env_flag], dim=-1).to(q.dtype) * 2 - 1
    flags = flags + flag_noise * torch.randn(flags.shape, generator=generator, dtype=q.dtype)
    pad = pad_noise * torch.randn((q.shape[0], 1), generator=generator, dtype=q.dtype)
    return torch.cat([normalize_joints(q), flags, pad], dim=-1)


def split_samples(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flow outputs (B, 10) -> normalised joints (B, 7), self score (B,), env score (B,)."""
    return x[:, :7], x[:, 7], x[:, 8]
