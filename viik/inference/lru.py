"""The one bounded cache: least-recently-used, limited by entries and by total weight.

Every cache of the runtime is one of these: image codes (weight: their bytes), prepared
scenes and collision checkers (weight: obstacles plus mesh faces, what their FCL models
hold), a check worker's checkers and scorers, and the pool's record of what it has sent.
Bounding by weight as well as by count matters where entries differ in size by orders of
magnitude: twenty 6 MB meshes must not pin gigabytes because the count allows 32.

After every insertion the least recent entries go while more than ``entries`` are kept or
their weights sum to more than ``max_weight``; the newest always stays unless it alone
weighs more than ``max_weight`` (then it is not kept at all). Thread-safe; ``lock`` (an RLock)
is exposed for read-modify-write sequences of several calls.

Example:
    >>> cache = WeightedLRU(entries=8, max_weight=1000)
    >>> for k in "abc":
    ...     _ = cache.put(k, k.upper(), weight=400)
    >>> len(cache), cache.get("a"), cache.get("c"), cache.weight
    (2, None, 'C', 800)
    >>> cache.keep("c", "other", weight=1)       # kept already: the kept value wins
    'C'
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable, Iterator
from typing import Any

__all__ = ["WeightedLRU"]


class WeightedLRU:
    """A thread-safe LRU bounded by ``entries`` and by ``max_weight`` (module docstring)."""

    def __init__(self, entries: int, max_weight: float = float("inf")) -> None:
        self.entries, self.max_weight = entries, max_weight
        self._items: OrderedDict[Hashable, tuple[Any, float]] = OrderedDict()
        self.weight: float = 0
        self.lock = threading.RLock()

    def get(self, key: Hashable, default: Any = None) -> Any:
        """The value under ``key``, marked the most recent; ``default`` if none."""
        with self.lock:
            hit = self._items.get(key)
            if hit is None:
                return default
            self._items.move_to_end(key)
            return hit[0]

    def put(self, key: Hashable, value: Any, weight: float = 1) -> bool:
        """Keep ``value`` under ``key`` (replacing what was there), then evict; whether it was kept."""
        with self.lock:
            self.pop(key)
            if self.entries <= 0 or weight > self.max_weight:
                return False
            self._items[key] = (value, weight)
            self.weight += weight
            self._evict()
            return True

    def keep(self, key: Hashable, value: Any, weight: float = 1) -> Any:
        """The value already under ``key`` (another thread built it first), else ``value``, kept."""
        with self.lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                return hit[0]
            self.put(key, value, weight)
            return value

    def pop(self, key: Hashable, default: Any = None) -> Any:
        with self.lock:
            hit = self._items.pop(key, None)
            if hit is None:
                return default
            self.weight -= hit[1]
            return hit[0]

    def _evict(self) -> None:
        while len(self._items) > 1 and (len(self._items) > self.entries or self.weight > self.max_weight):
            _, (_, weight) = self._items.popitem(last=False)
            self.weight -= weight

    def clear(self) -> None:
        with self.lock:
            self._items.clear()
            self.weight = 0

    def __contains__(self, key: Hashable) -> bool:
        with self.lock:
            return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def keys(self) -> Iterator[Hashable]:
        with self.lock:
            return iter(list(self._items))
