"""PaddingFlow dequantisation of the flow's training targets (Meng et al., 2024).

The flow models x = (q, x_sc, x_c) in R^(dof + 2) where q are joint angles scaled to [-1, 1] and
the collision flags are -1 (free) / +1 (colliding). Discrete flags and the
one-dimensional IK solution manifolds give a degenerate density; PaddingFlow fixes both:

    x_flag <- x_flag + a * n,        n ~ N(0, 1)      (a about 0.01)
    x_pad   = b * m,                 m ~ N(0, 1)      (b about 2), appended as the last dimension

so the flow has ``flow_dim(dof) = dof + 3`` dimensions (10 for the Panda's 7 joints).

At sampling time the padding output is dropped and the flag outputs are the predicted
collision scores (< 0 means predicted free).
"""

from __future__ import annotations

import torch

from viik.robot import PANDA, Robot

__all__ = ["FLOW_DIM", "flow_dim", "build_targets", "split_samples"]


def flow_dim(dof: int) -> int:
    """Dimensions of the flow for a robot with ``dof`` joints: joints, two flags, one pad."""
    return dof + 3


FLOW_DIM = flow_dim(PANDA.dof)


def build_targets(q: torch.Tensor, self_flag: torch.Tensor, env_flag: torch.Tensor, flag_noise: float = 0.01,
                  pad_noise: float = 2.0, generator: torch.Generator | None = None,
                  *, robot: Robot) -> torch.Tensor:
    """(B, dof + 3) flow targets from joint angles (B, dof) radians and boolean flags (B,)."""
    flags = torch.stack([self_flag, env_flag], dim=-1).to(q.dtype) * 2 - 1
    flags = flags + flag_noise * torch.randn(flags.shape, generator=generator, dtype=q.dtype)
    pad = pad_noise * torch.randn((q.shape[0], 1), generator=generator, dtype=q.dtype)
    return torch.cat([robot.normalize(q), flags, pad], dim=-1)


def split_samples(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flow outputs (B, dof + 3) -> normalised joints (B, dof), self score (B,), env score (B,)."""
    dof = x.shape[1] - 3
    return x[:, :dof], x[:, dof], x[:, dof + 1]
