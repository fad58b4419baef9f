"""The learning-rate schedule every trainer here uses: linear warm-up, then cosine decay.

    lr(t) = peak (t + 1) / W                                         t < W
    lr(t) = floor + (peak - floor) (1 + cos(pi min(1, (t - W) / (T - W)))) / 2

(Loshchilov & Hutter, SGDR, 2017, without restarts; Goyal et al., 2017, for the warm-up.)

Example:
    >>> round(warmup_cosine(0, 1e-3, 1e-5, 100, 1000), 6), warmup_cosine(1000, 1e-3, 1e-5, 100, 1000)
    (1e-05, 1e-05)
"""

from __future__ import annotations

import math

__all__ = ["warmup_cosine"]


def warmup_cosine(step: int, peak: float, floor: float, warmup_steps: int, total_steps: int) -> float:
    """The rate at ``step`` (see the module docstring)."""
    if step < warmup_steps:
        return peak * (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return floor + 0.5 * (peak - floor) * (1 + math.cos(math.pi * progress))
