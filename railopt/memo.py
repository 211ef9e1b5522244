"""Results remembered by the content of their inputs, within one process.

The refinement and the globals' fit rebuild the inverse of one record for tens of trial
properties, and the calibration checks the same records' speeds twice; the parts that
depend on the signals alone are computed once. A key is a digest of the inputs' bytes,
not their identity: a changed signal (or property) is a new key, so it is computed
afresh, never served a stale result.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable

import numpy as np


def content_key(*parts) -> bytes:
    """A digest of ``parts``: arrays (dtype, shape and bytes), numbers, strings, and
    tuples, lists or dicts of these (dicts in key order)."""
    h = hashlib.blake2b(digest_size=16)
    _feed(h, parts)
    return h.digest()


def _feed(h, obj) -> None:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"a{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    elif isinstance(obj, (tuple, list)):
        h.update(f"t{len(obj)}".encode())
        for x in obj:
            _feed(h, x)
    elif isinstance(obj, dict):
        h.update(f"d{len(obj)}".encode())
        for k in sorted(obj):
            _feed(h, k)
            _feed(h, obj[k])
    elif obj is None or isinstance(obj, (str, int, float, bool, np.generic)):
        h.update(f"{type(obj).__name__}:{obj!r}".encode())
    else:
        raise TypeError(f"no content key for {type(obj).__name__}")


class Memo:
    """A bounded least-recently-used map from content keys to results.

    Parameters
    ----------
    size : int
        Results kept; the least recently used goes first.
    """

    def __init__(self, size: int):
        self.size = size
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()  # a worker of several threads shares the module

    def get(self, key: Hashable, compute: Callable[[], object]):
        """The result stored under ``key``, or ``compute()`` stored under it (computed
        outside the lock: two threads may both compute a new key, with one result)."""
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        value = compute()
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)


def read_only(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The arrays, made read-only (a remembered result must not be changed in place)."""
    for a in arrays:
        a.flags.writeable = False
    return arrays


__all__ = ["Memo", "content_key", "read_only"]
