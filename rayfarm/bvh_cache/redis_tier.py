"""Tier 3: BVH entries shared through Redis, and the farm-wide build lock.

An entry is one Redis hash (key name from :func:`rayfarm.queue.bvh_entry_key`) in the
farm's chunked layout (:mod:`rayfarm.queue.chunks`): field ``meta`` is JSON
``{"nbytes", "chunks"}`` and fields ``c0 .. cN`` hold the entry blob in chunks of
``chunk_bytes``, so no single Redis value or command argument grows with the mesh.
All fields are written in one MULTI/EXEC, so a reader sees the whole entry or none of it.
A missing chunk or a wrong total length is caught here; a changed byte is caught by
the entry's own digest (one hash pass over the entry, not two). The reader takes the
chunks one at a time into one buffer (``chunks.read_into``: no second copy), so one
that races a discard of the same key finds a chunk missing and counts the entry as
corrupt: one rebuild, never a torn entry traced. Entries larger than
``max_entry_bytes`` are not shared (the cap keeps one huge scene from filling the
farm's Redis); the local tiers still keep them.

The build lock (:func:`rayfarm.queue.bvh_lock_key`) is ``SET NX PX ttl`` with a
random owner token and a JSON note (who, when, estimated seconds). The builder
refreshes the TTL while it builds; refresh and release are Lua scripts that act only
if the token is still the owner's, so a builder whose lock expired never deletes
someone else's. A builder that dies stops refreshing, and the lock is gone after
at most ``lock_ttl_s``.
"""

import json
import os
import socket
import threading
import time

from rayfarm import queue
from rayfarm.errors import CacheIntegrityError
from rayfarm.queue import chunks
from rayfarm.queue.chunks import DEFAULT_CHUNK_BYTES, bulk_client

DEFAULT_MAX_ENTRY_BYTES = 256 * 2**20
DEFAULT_LOCK_TTL_S = 10.0

_REFRESH = """
local v = redis.call('GET', KEYS[1])
if v and string.sub(v, 1, string.len(ARGV[1])) == ARGV[1] then
  return redis.call('PEXPIRE', KEYS[1], ARGV[2])
end
return 0
"""
_RELEASE = """
local v = redis.call('GET', KEYS[1])
if v and string.sub(v, 1, string.len(ARGV[1])) == ARGV[1] then
  return redis.call('DEL', KEYS[1])
end
return 0
"""


class Stopped(Exception):
    """A :meth:`RedisTier.load` given up between chunks because its ``stop`` event was set."""


class RedisTier:
    """Chunked, verified BVH entries and the build lock in one Redis database."""

    def __init__(self, client, chunk_bytes=DEFAULT_CHUNK_BYTES, max_entry_bytes=DEFAULT_MAX_ENTRY_BYTES,
                 lock_ttl_s=DEFAULT_LOCK_TTL_S):
        self.r = client
        self.bulk = bulk_client(client)  # chunk reads only; everything else uses ``client``
        self.chunk_bytes = int(chunk_bytes)
        self.max_entry_bytes = int(max_entry_bytes)
        self.lock_ttl_s = float(lock_ttl_s)
        self._refresh = client.register_script(_REFRESH)
        self._release = client.register_script(_RELEASE)

    # entries ------------------------------------------------------------------

    def store(self, key: str, data: bytes, only_if_absent: bool = False) -> bool:
        """Publish an entry in one transaction. False if over the cap (or present and only_if_absent)."""
        if len(data) > self.max_entry_bytes:
            return False
        name = queue.bvh_entry_key(key)
        if only_if_absent and self.r.exists(name):
            return False
        pieces = chunks.split(data, self.chunk_bytes)
        meta = {"nbytes": len(data), "chunks": len(pieces)}
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(name)
        pipe.hset(name, chunks.META_FIELD, queue.encode(meta))
        for i, piece in enumerate(pieces):
            pipe.hset(name, chunks.chunk_field(i), piece)
        pipe.execute()
        return True

    def load(self, key: str, stop=None):
        """The entry's bytes (one bytearray), or None if absent; CacheIntegrityError naming
        the bad chunk. ``stop`` (a threading.Event) set while the chunks come raises
        :class:`Stopped` before the next one (an early read nobody wants any more)."""
        name = queue.bvh_entry_key(key)
        raw_meta = self.r.hget(name, chunks.META_FIELD)
        if raw_meta is None:
            return None
        try:
            meta = queue.decode(raw_meta)
            n, nbytes = int(meta["chunks"]), int(meta["nbytes"])
        except (ValueError, KeyError, TypeError):
            raise CacheIntegrityError(f"Redis BVH entry {key[:16]}: unreadable meta") from None
        check = None if stop is None else lambda index, chunk: _raise_if_set(stop)
        return chunks.read_into(self.bulk, name, nbytes, n, f"Redis BVH entry {key[:16]}", check=check)

    def discard(self, key: str) -> None:
        """Delete an entry (a corrupt one, or on ``cache clear``)."""
        self.r.delete(queue.bvh_entry_key(key))

    def entries(self) -> list:
        """``(key, bytes)`` for every shared entry."""
        out = []
        prefix_len = len(queue.bvh_entry_key(""))
        for name in self.r.scan_iter(match=queue.bvh_entry_pattern(), count=500):
            name = queue.text(name)
            meta = queue.decode(self.r.hget(name, chunks.META_FIELD) or b"null") or {}
            out.append((name[prefix_len:], int(meta.get("nbytes", 0))))
        return sorted(out)

    def keys(self) -> list:
        """Keys shared in Redis."""
        return [k for k, _ in self.entries()]

    def clear(self) -> int:
        """Delete every shared entry; return how many."""
        keys = self.keys()
        for key in keys:
            self.discard(key)
        return len(keys)

    # the build lock -------------------------------------------------------------

    def try_lock(self, key: str, estimate_s: float = None):
        """Take the build lock for ``key``: the owner token, or None if someone holds it."""
        token = f"{socket.gethostname()}:{os.getpid()}:{os.urandom(8).hex()}"
        note = {"owner": token, "since": time.time(), "estimate_s": estimate_s}
        ok = self.r.set(queue.bvh_lock_key(key), f"{token}|{json.dumps(note)}", nx=True,
                        px=max(int(self.lock_ttl_s * 1000), 1))
        return token if ok else None

    def lock_note(self, key: str):
        """The current holder's note ``{"owner", "since", "estimate_s"}``, or None if unlocked."""
        raw = queue.text(self.r.get(queue.bvh_lock_key(key)))
        if raw is None:
            return None
        try:
            return json.loads(raw.split("|", 1)[1])
        except (IndexError, ValueError):
            return {}

    def refresh(self, key: str, token: str) -> bool:
        """Extend the lock's TTL if ``token`` still owns it."""
        return bool(self._refresh(keys=[queue.bvh_lock_key(key)], args=[token + "|", int(self.lock_ttl_s * 1000)]))

    def release(self, key: str, token: str) -> bool:
        """Drop the lock if ``token`` still owns it."""
        return bool(self._release(keys=[queue.bvh_lock_key(key)], args=[token + "|"]))

    def keep_alive(self, key: str, token: str) -> "LockRefresher":
        """A context manager refreshing the lock every ``ttl / 3`` while the body runs."""
        return LockRefresher(self, key, token)


def _raise_if_set(stop) -> None:
    if stop.is_set():
        raise Stopped()


class LockRefresher:
    """Background refresh of one build lock; stops when the ``with`` body ends."""

    def __init__(self, tier: RedisTier, key: str, token: str):
        self.tier, self.key, self.token = tier, key, token
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"bvh-lock-{key[:8]}", daemon=True)

    def _run(self) -> None:
        period = self.tier.lock_ttl_s / 3.0
        while not self._stop.wait(period):
            try:
                if not self.tier.refresh(self.key, self.token):
                    return  # lost it (expired); the build goes on, the result is still published
            except Exception:  # a Redis hiccup must not kill the build; the TTL bounds the damage
                continue

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        return False
