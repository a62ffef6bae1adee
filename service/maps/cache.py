"""The bytes an area's maps take, and the live-map cache: least recently used out first."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


def map_bytes(rows: int, cols: int, classes: int) -> int:
    """Bytes of one area's :class:`~service.maps.semantic_map.SemanticMap`: int32 evidence
    per class, float32 uncertainty and two uint16 hit counts per cell."""
    return rows * cols * (4 * classes + 4 + 2 + 2)


class LruBytes(Generic[K, V]):
    """A mapping that holds at most ``budget`` bytes (each value's ``size``), dropping the
    least recently used entries first. The newest entry stays even when it alone is over
    the budget (the caller is using it). Thread-safe."""

    def __init__(self, budget: int, size: Callable[[V], int]) -> None:
        if budget <= 0:
            raise ValueError(f"budget must be positive, got {budget}")
        self.budget, self._size = budget, size
        self._items: OrderedDict[K, tuple[V, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    @property
    def bytes(self) -> int:
        return self._bytes

    def get(self, key: K) -> V | None:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
            return item[0]

    def __getitem__(self, key: K) -> V:
        value = self.get(key)
        if value is None:
            raise KeyError(key)
        return value

    def __setitem__(self, key: K, value: V) -> None:
        size = self._size(value)
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            self._items[key] = (value, size)
            self._bytes += size
            while self._bytes > self.budget and len(self._items) > 1:
                _key, (_value, dropped) = self._items.popitem(last=False)
                self._bytes -= dropped

    def pop(self, key: K) -> V | None:
        with self._lock:
            item = self._items.pop(key, None)
            if item is None:
                return None
            self._bytes -= item[1]
            return item[0]

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def keys(self) -> list[K]:
        """Least recently used first."""
        with self._lock:
            return list(self._items)
