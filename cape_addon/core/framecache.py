"""A memory-capped least-recently-used cache of decoded frames (numpy only).

The live preview keys each frame by everything its result depends on (:func:`frame_key`), so a
frame played or scrubbed to again costs only the shape-key write, and a changed input (a
keyframe, the bone map, the outfit, the seed, the bundle, the fit) gives another key: nothing
is ever shown stale, and nothing has to be invalidated by hand. Old entries fall out when the
cap is reached.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np


def frame_key(*parts) -> bytes:
    """A digest of the parts a decoded frame depends on: arrays (by dtype, shape and bytes),
    and strings, numbers, tuples (by their ``repr``)."""
    h = hashlib.blake2b(digest_size=20)
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(p).encode())
        h.update(b"\x00")
    return h.digest()


class FrameCache:
    """Arrays by key, at most ``cap_bytes`` in all, least recently used out first.

    Attributes:
        hits, misses: lookups that found / did not find their key.
    """

    def __init__(self, cap_bytes: int):
        self.cap = int(cap_bytes)
        self._items: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.nbytes = 0
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: bytes) -> bool:
        """Whether ``key`` is cached (not counted as a lookup, not made recent)."""
        return key in self._items

    def get(self, key: bytes) -> np.ndarray | None:
        a = self._items.get(key)
        if a is None:
            self.misses += 1
            return None
        self._items.move_to_end(key)
        self.hits += 1
        return a

    def put(self, key: bytes, value: np.ndarray) -> None:
        """Store ``value`` (kept as given: do not change it afterwards); entries larger than the
        whole cap are not stored."""
        if key in self._items:
            self.nbytes -= self._items.pop(key).nbytes
        if value.nbytes > self.cap:
            return
        self._items[key] = value
        self.nbytes += value.nbytes
        while self.nbytes > self.cap:
            _, old = self._items.popitem(last=False)
            self.nbytes -= old.nbytes

    def resize(self, cap_bytes: int) -> None:
        self.cap = int(cap_bytes)
        while self.nbytes > self.cap and self._items:
            _, old = self._items.popitem(last=False)
            self.nbytes -= old.nbytes

    def clear(self) -> None:
        self._items.clear()
        self.nbytes = 0
