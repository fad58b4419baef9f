"""What the encoder makes of an image set (:class:`ImageCode`) and the cache of them
(:class:`FeatureCache`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from viik.inference.lru import WeightedLRU

__all__ = ["ImageCode", "FeatureCache"]


def _nbytes(value) -> int:
    if isinstance(value, np.ndarray):
        return value.nbytes
    arrays = (getattr(value, name, None) for name in ("feature", "grid", "observed", "predicted_grid"))
    return sum(a.nbytes for a in arrays if a is not None)


class FeatureCache(WeightedLRU):
    """Image codes by key (:class:`viik.inference.lru.WeightedLRU`), bounded both by entries (``size``)
    and by the bytes of the arrays they hold (``max_bytes``).

    Example:
        >>> cache = FeatureCache(size=8, max_bytes=1000)
        >>> for k in "abc":
        ...     _ = cache.put(k, np.zeros(100, np.float32))    # 400 bytes each
        >>> len(cache), cache.get("a") is None, cache.nbytes
        (2, True, 800)
    """

    def __init__(self, size: int, max_bytes: int = 256 * 1024 * 1024) -> None:
        super().__init__(size, max_bytes)

    def put(self, key: str, value, weight: float | None = None) -> bool:
        return super().put(key, value, _nbytes(value) if weight is None else weight)

    @property
    def nbytes(self) -> int:
        return int(self.weight)


@dataclass(frozen=True)
class ImageCode:
    """What the encoder makes of one image set: the flow's feature (1, F) and the distance grid
    (X, Y, Z) or None; ``serial`` tells image codes apart (the workers cache scorers by it)."""

    feature: np.ndarray
    grid: np.ndarray | None = None
    serial: int = field(default_factory=lambda: next(_CODE_SERIALS), compare=False)
    #: (X, Y, Z) bool: grid nodes seen by at least two views (None: the model says nothing of it).
    #: ``grid`` scores unobserved nodes as obstacle (``unobserved="occupied"``, the default);
    #: ``predicted_grid`` is the field's own guess there, for ``unobserved="free"``.
    observed: np.ndarray | None = None
    predicted_grid: np.ndarray | None = None
    #: The clearance (m) the predicted scores demand of every link sphere, where one request
    #: asks for its own (``Engine.solve(env_margin=...)``); None: the model card's margin.
    env_margin: float | None = None


_CODE_SERIALS = itertools.count()
