"""Tier 1: the worker's in-memory LRU of ready-to-trace BVHs, bounded in bytes.

Values are whatever the worker's ``upload(bvh)`` returned (OpenCL device buffers
already uploaded), each with the byte size it pins. Least recently used entries go
first when a new one would pass the bound; one entry bigger than the whole bound is
not kept at all (the caller still gets it, it just is not cached).
"""

import threading
from collections import OrderedDict


class MemoryTier:
    """An LRU of ``key -> (value, nbytes)`` holding at most ``max_bytes`` in total."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._entries = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        """The value for ``key`` (now most recently used), or None."""
        with self._lock:
            item = self._entries.get(key)
            if item is None:
                return None
            self._entries.move_to_end(key)
            return item[0]

    def put(self, key, value, nbytes: int) -> bool:
        """Keep ``value``; evict LRU entries to stay within the bound. False if too big to keep."""
        nbytes = int(nbytes)
        with self._lock:
            self._drop(key)
            if nbytes > self.max_bytes:
                return False
            while self._entries and self._bytes + nbytes > self.max_bytes:
                self._drop(next(iter(self._entries)))
            self._entries[key] = (value, nbytes)
            self._bytes += nbytes
            return True

    def discard(self, key) -> None:
        """Forget ``key`` if held."""
        with self._lock:
            self._drop(key)

    def _drop(self, key) -> None:
        item = self._entries.pop(key, None)
        if item is not None:
            self._bytes -= item[1]

    def keys(self) -> list:
        """Held keys, least recently used first."""
        with self._lock:
            return list(self._entries)

    @property
    def nbytes(self) -> int:
        """Bytes held now."""
        return self._bytes
