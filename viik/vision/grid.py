"""The regular grid on which a workcell's distance field is evaluated and cached.

Numpy only: the service reads the cached grid (:mod:`viik.vision.env_score`) without torch.

Example:
    >>> spec = GridSpec.over_box(np.array([0.0, 0.0, 0.0]), np.array([0.1, 0.1, 0.05]), 0.05)
    >>> spec.shape, grid_points(spec).shape
    ((3, 3, 2), (18, 3))
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GridSpec", "grid_points", "MIN_VIEWS_OBSERVED", "FIELD_BOX"]

#: Grid nodes seen by fewer views than this are unobserved: one view cannot place a point on its ray.
MIN_VIEWS_OBSERVED = 2

#: The axis-aligned box (base frame, metres) the scene field covers: every link sphere of
#: every configuration of the Panda lies inside it.
FIELD_BOX = (np.array([-1.05, -1.05, -0.10]), np.array([1.05, 1.05, 1.40]))


@dataclass(frozen=True)
class GridSpec:
    """Grid nodes lo + i * step for i = 0..shape-1 along each axis (metres)."""

    lo: tuple[float, float, float]
    step: float
    shape: tuple[int, int, int]

    @classmethod
    def over_box(cls, lo: np.ndarray, hi: np.ndarray, step: float) -> GridSpec:
        shape = tuple(int(round((top - bottom) / step)) + 1 for bottom, top in zip(lo, hi))
        return cls(tuple(float(v) for v in lo), float(step), shape)

    def to_json(self) -> dict:
        return {"lo": list(self.lo), "step": self.step, "shape": list(self.shape)}

    @classmethod
    def from_json(cls, data: dict) -> GridSpec:
        return cls(tuple(data["lo"]), float(data["step"]), tuple(data["shape"]))


def grid_points(spec: GridSpec) -> np.ndarray:
    """(X*Y*Z, 3) node positions of the grid, x slowest, z fastest (C order of (X, Y, Z))."""
    axes = [spec.lo[i] + spec.step * np.arange(spec.shape[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
