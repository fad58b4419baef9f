"""Conditional coupling flows: the main flow F_theta and the latent flow G_psi.

GLOW-style conditional affine coupling (Kingma & Dhariwal, 2018; Ardizzone et al., 2019,
as used by IKFlow and ViIK): the input is split into halves (u1, u2) and, with a condition
c,

    v2 = u2 * exp(s1(u1, c)) + t1(u1, c)
    v1 = u1 * exp(s2(v2, c)) + t2(v2, c)

so both halves change in one block; log|det| = sum(s1) + sum(s2). Scales are soft-clamped,
s = k tanh(s_raw / k), which bounds exp(s) and keeps training stable. Blocks are separated
by fixed (seeded) permutations. ``forward`` is the normalising direction x -> z (training,
likelihood); ``inverse`` is the generative direction z -> x (sampling).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["AffineCoupling", "ConditionalFlow"]


def _mlp(n_in: int, hidden: int, n_out: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.SiLU()]
        width = hidden
    last = nn.Linear(width, n_out)
    # Zero-initialised output: every block starts as the identity, which keeps the
    # initial log-likelihood finite and the early gradients well scaled.
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*mods, last)


class AffineCoupling(nn.Module):
    """One GLOW coupling block on (B, dim) with condition (B, cond_dim)."""

    def __init__(self, dim: int, cond_dim: int, hidden: int, clamp: float = 2.0, layers: int = 2) -> None:
        super().__init__()
        self.d1 = dim // 2
        self.d2 = dim - self.d1
        self.clamp = clamp
        self.net1 = _mlp(self.d1 + cond_dim, hidden, 2 * self.d2, layers)
        self.net2 = _mlp(self.d2 + cond_dim, hidden, 2 * self.d1, layers)

    def _scale_shift(self, net: nn.Module, u: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s, t = net(torch.cat([u, c], dim=-1)).chunk(2, dim=-1)
        return self.clamp * torch.tanh(s / self.clamp), t

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u1, u2 = x[:, : self.d1], x[:, self.d1 :]
        s1, t1 = self._scale_shift(self.net1, u1, c)
        v2 = u2 * torch.exp(s1) + t1
        s2, t2 = self._scale_shift(self.net2, v2, c)
        v1 = u1 * torch.exp(s2) + t2
        return torch.cat([v1, v2], dim=-1), s1.sum(-1) + s2.sum(-1)

    def inverse(self, z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        v1, v2 = z[:, : self.d1], z[:, self.d1 :]
        s2, t2 = self._scale_shift(self.net2, v2, c)
        u1 = (v1 - t2) * torch.exp(-s2)
        s1, t1 = self._scale_shift(self.net1, u1, c)
        u2 = (v2 - t1) * torch.exp(-s1)
        return torch.cat([u1, u2], dim=-1)


class ConditionalFlow(nn.Module):
    """A stack of :class:`AffineCoupling` blocks with fixed permutations between them.

    Args:
        dim: data dimension D.
        cond_dim: condition dimension C.
        blocks: number of coupling blocks.
        hidden: width of each subnet.
        seed: seeds the permutations (part of the architecture, saved in the state dict).

    Example:
        >>> flow = ConditionalFlow(dim=10, cond_dim=12, blocks=4, hidden=64)
        >>> x, c = torch.randn(8, 10), torch.randn(8, 12)
        >>> z, logdet = flow(x, c)
        >>> torch.allclose(flow.inverse(z, c), x, atol=1e-5)
        True
    """

    def __init__(self, dim: int, cond_dim: int, blocks: int, hidden: int, clamp: float = 2.0,
                 layers: int = 2, seed: int = 0) -> None:
        super().__init__()
        self.dim = dim
        self.couplings = nn.ModuleList(AffineCoupling(dim, cond_dim, hidden, clamp, layers) for _ in range(blocks))
        gen = torch.Generator().manual_seed(seed)
        perms = torch.stack([torch.randperm(dim, generator=gen) for _ in range(blocks)])
        self.register_buffer("perms", perms)
        self.register_buffer("inverse_perms", torch.argsort(perms, dim=1))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalising direction: x (B, D) -> z (B, D), log|det dz/dx| (B,)."""
        logdet = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        for k, block in enumerate(self.couplings):
            x, ld = block(x[:, self.perms[k]], c)
            logdet = logdet + ld
        return x, logdet

    def inverse(self, z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Generative direction: z (B, D) -> x (B, D)."""
        for k in reversed(range(len(self.couplings))):
            z = self.couplings[k].inverse(z, c)[:, self.inverse_perms[k]]
        return z
