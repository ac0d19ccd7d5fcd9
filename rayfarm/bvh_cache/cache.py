"""The BVH cache: build each (geometry, builder, parameters) once anywhere in the farm.

``BVHCache.get(triangles, builder, bins, upload)`` returns a ready-to-trace BVH and a
:class:`CacheEvent` saying where it came from. Tiers, fastest first:

1. **memory** (:mod:`.memory_tier`): what ``upload(bvh)`` returned (device buffers
   already on the OpenCL device), LRU, bounded in bytes;
2. **disk** (:mod:`.disk_tier`): ``--cache-dir``, bounded, LRU, atomic writes;
3. **redis** (:mod:`.redis_tier`): shared by every worker of the farm, chunked,
   capped, optional (``shared_tier=False`` or no client).

A miss everywhere builds, at most once per key across the farm: the first worker
takes the Redis build lock and builds; the others poll for its result
(``"waited"``). A waiter builds locally anyway when waiting would clearly take
longer than building (:func:`should_build_locally`): once it has waited
``WAIT_FACTOR`` times its own estimated build time plus ``WAIT_GRACE_S`` (the
holder is slow, stuck, or dead and its lock not yet expired). Results found in a slower tier are copied into the faster ones.

Every entry read from disk or Redis is checked before use: its digest (corruption,
truncation) and then every node of its tree and each leaf against its triangle
(:mod:`.validate`: the hash does not stop a forged entry with a matching hash). A
corrupt, truncated or unsound entry is logged as a warning with its key, discarded
from that tier and counted (``corrupt_discarded``), and the next tier (or a build)
supplies the BVH; a bad entry is never traced. The memory tier holds only what was
checked or built here. A fresh build gets the same check (with its triangles) before
it is shared or written.

**Seals** (:mod:`.seal`). The disk copy this cache writes of an entry it checked carries
a seal after the blob: a MAC under a secret kept beside the entries, over the checks'
version, the key, the mesh size, the checked depth and the blob's digest. A disk hit on a
sealed file that only this user may write skips the tree check the seal stands for (it
was most of a hit); the digest and the header are still checked. Every other entry is
checked in full as above, and a private disk entry that passes is written back sealed.

The disk tier is a speed-up, never a reason for a tile to fail: the first OS error
it raises (``--cache-dir`` under a regular file, no permission, EIO, a full disk)
is logged once with the directory and the error, and the cache carries on without
it (memory and Redis still work). Workers can find such a directory before any tile
with :func:`rayfarm.bvh_cache.disk_tier.check_cache_dir`.

The key (:func:`bvh_key`) is the sha256 of the triangle bytes, the builder name,
its parameters as canonical JSON, and the layout version: change any of them and
the key changes; two jobs with the same scene and settings share one.

**Early fetch** (:meth:`BVHCache.prefetch`, issue 15 "Time to first tile"). A worker
that knows an entry's key before it has the triangles (the farm learns which key each
scene and build setting gave) starts that entry's read on a thread while the scene
blob is decoded: the disk or Redis read and everything :func:`open_entry` checks
(digest, header, arrays). ``get(..., early=...)`` then takes the bytes and
does the rest as always: the key from the triangles (an early entry under any other
key is not used), the header against the mesh, the tree and each leaf against its
triangle. A damaged entry is logged, discarded and counted exactly as without it; an
error of the transfer itself (Redis unreachable) is raised by ``get``, where the same
read would have raised it. ``close`` stops a transfer nobody took (between Redis
chunks) and waits for its thread.
"""

import dataclasses
import hashlib
import json
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from rayfarm.bvh_cache.disk_tier import DiskTier, background_writer
from rayfarm.bvh_cache.entry import encode_entry, finish_entry, open_entry
from rayfarm.bvh_cache.layout import LAYOUT_VERSION, TRIANGLE_BYTES
from rayfarm.bvh_cache.memory_tier import MemoryTier
from rayfarm.bvh_cache.redis_tier import DEFAULT_LOCK_TTL_S, RedisTier, Stopped
from rayfarm.bvh_cache.seal import Sealer, split as split_seal
from rayfarm.bvh_cache.validate import check_and_record
from rayfarm.errors import CacheIntegrityError

log = logging.getLogger(__name__)

TIERS = ("memory", "disk", "redis", "built", "waited")
DEFAULT_MEMORY_BYTES = 2 * 2**30
DEFAULT_DISK_BYTES = 8 * 2**30
POLL_S = 0.02  # how often a waiter looks for the builder's result
WAIT_FACTOR = 2.0  # give up waiting after this many of our own build estimates ...
# ... plus this: a fresh holder also compiles its OpenCL build program and prepares
# its input before the timed build starts (measured: a 15k-triangle job's second
# worker gave up after 44 ms while the first was still starting, and built too).
WAIT_GRACE_S = 1.0
# Seconds per triangle for each builder on one 2-core machine, before the cache has
# timed a build of its own (build_bvh on Sibenik / Conference, quiet machine: sweep
# 1.2, binned 1.6, median 0.5 us). Only used to decide how long waiting for another
# worker's build beats building here.
DEFAULT_SECONDS_PER_TRIANGLE = {"sweep": 1.2e-6, "binned": 1.6e-6, "median": 0.5e-6}


def key_params(builder: str, bins: int) -> dict:
    """The parameters that change ``builder``'s tree: only these are in the key."""
    from rayfarm.bvh_cache.builders import BUILDERS

    spec = BUILDERS.get(builder)
    if spec is None:
        raise ValueError(f"unknown BVH builder {builder!r}; choose one of {', '.join(BUILDERS)}")
    return spec.params(bins)


def bvh_key(triangles, builder: str, params: dict, layout_version: int = LAYOUT_VERSION) -> str:
    """sha256 hex of triangle bytes + builder + canonical JSON params + layout version."""
    tris = np.ascontiguousarray(triangles, dtype="<f4")
    h = hashlib.sha256()
    h.update(b"rayfarm-bvh-key\0")
    h.update(f"{tris.shape}\0".encode())
    h.update(tris.tobytes())
    h.update(b"\0" + builder.encode() + b"\0")
    h.update(json.dumps(params, sort_keys=True, separators=(",", ":")).encode())
    h.update(f"\0layout={int(layout_version)}".encode())
    return h.hexdigest()


@dataclass(frozen=True)
class CacheEvent:
    """What one ``get`` did: the tier that answered and the seconds it spent."""

    tier: str  # one of TIERS
    key: str
    seconds: float  # from the call to ready-to-trace
    build_seconds: float = 0.0
    wait_seconds: float = 0.0
    discarded: tuple = ()  # tiers where a corrupt entry was found and dropped

    def counters(self) -> dict:
        """This event as counter increments (the names of :meth:`BVHCache.counters`)."""
        out = {"builds": 1 if self.tier == "built" else 0, "build_seconds": self.build_seconds,
               "wait_seconds": self.wait_seconds, "corrupt_discarded": len(self.discarded)}
        for tier in ("memory", "disk", "redis", "waited"):
            out[f"hits_{tier}"] = 1 if self.tier == tier else 0
        return out


def should_build_locally(waited_s: float, local_estimate_s: float, poll_s: float = POLL_S,
                         wait_factor: float = WAIT_FACTOR, grace_s: float = WAIT_GRACE_S) -> bool:
    """Whether a waiter should stop waiting for another worker's build and build itself.

    Building wins clearly once we have waited ``wait_factor`` times what our own
    build would take (at least one poll) plus the holder's start-up ``grace_s``:
    the holder started before we began waiting, so by then it is much slower than
    us, stuck, or dead with its lock not yet expired. Before that, waiting costs at
    most the rest of its build plus a transfer, and keeps the farm at one build per
    key, tiny meshes included.
    """
    return waited_s >= wait_factor * max(local_estimate_s, poll_s) + grace_s


def _default_make_bvh(**fields):
    from rayfarm.bvh_cache.builders import FlatBVH

    return FlatBVH(**fields)


def _default_build(triangles, builder, bins):
    from rayfarm.bvh_cache.builders import build_bvh

    return build_bvh(triangles, builder, bins)


def _sharing(bvh, data: bytes):
    """``bvh`` with its arrays replaced by views of its own entry bytes ``data``: the
    same numbers, one copy instead of two while the entry waits for its disk write
    (68 B a triangle less; issue 15, "Memory"). A BVH that is not a FlatBVH (the
    tests' fakes) is returned as it is."""
    from rayfarm import blob
    from rayfarm.bvh_cache.entry import BLOB_KIND

    if not dataclasses.is_dataclass(bvh) or not hasattr(bvh, "tri_order"):
        return bvh
    _, arrays = blob.unpack(data, BLOB_KIND, what="BVH entry just encoded")
    return dataclasses.replace(bvh, nodes=arrays["nodes"], tri_order=arrays["tri_order"])


@dataclass(frozen=True)
class OpenedEntry:
    """Entry bytes read from ``tier`` whose digest and arrays checked out (:func:`open_entry`)."""

    tier: str  # "disk" or "redis"
    data: object  # the entry's bytes: the arrays are views of them
    opened: tuple  # open_entry's (meta, nodes, tri_order)
    private: bool = False  # a disk file only this user may write (seal.is_private)
    seal: object = None  # the seal found after a disk entry's blob, if any


class EarlyFetch:
    """One entry's disk or Redis read, on its own thread, started before its triangles are
    here (see the module docstring). A context manager: leaving it calls :meth:`close`."""

    def __init__(self, cache, key: str):
        self.key = key
        self.seconds = 0.0  # the read's wall time on its thread (it overlaps the scene fetch)
        self._cache, self._clock = cache, cache.clock
        self._stop = threading.Event()
        self._found, self._error, self._discarded, self._taken = None, None, [], False
        self._thread = threading.Thread(target=self._run, name=f"bvh-early-{key[:8]}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        start = self._clock()
        try:
            self._found = self._cache._read_opened(self.key, self._discarded, self._stop)
        except Stopped:
            pass
        except BaseException as exc:  # raised again by take, on the thread that needs the entry
            self._error = exc
        self.seconds = self._clock() - start

    def take(self, key: str):
        """``(OpenedEntry or None, tiers where a damaged entry was dropped)`` for ``key``, once:
        waits for the read and raises its error. Another key, or a second take, gets
        ``(None, ())``: that get looks in the tiers itself."""
        if key != self.key or self._taken:
            return None, ()
        self._taken = True
        self._thread.join()
        error, self._error = self._error, None
        if error is not None:
            raise error
        found, self._found = self._found, None
        return found, tuple(self._discarded)

    def close(self) -> None:
        """Stop a read nobody took, wait for the thread, drop what it read."""
        self._stop.set()
        self._thread.join()
        self._found = self._error = None

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()
        return False


@dataclass
class _Counters:
    values: dict = field(default_factory=lambda: {
        "builds": 0, "hits_memory": 0, "hits_disk": 0, "hits_redis": 0, "hits_waited": 0,
        "build_seconds": 0.0, "wait_seconds": 0.0, "corrupt_discarded": 0})

    def add(self, event: CacheEvent) -> None:
        for name, value in event.counters().items():
            self.values[name] += value


class BVHCache:
    """The three-tier BVH cache of one worker (see the module docstring).

    ``redis_client`` enables the shared tier unless ``shared_tier`` is False.
    ``clock`` and ``sleep`` are injected so waiting and timeouts are testable
    without sleeping; ``build`` and ``make_bvh`` default to the real builders.
    """

    def __init__(self, memory_bytes=DEFAULT_MEMORY_BYTES, cache_dir=None, redis_client=None, shared_tier=True,
                 clock=time.monotonic, sleep=time.sleep, disk_bytes=DEFAULT_DISK_BYTES,
                 lock_ttl_s=DEFAULT_LOCK_TTL_S, redis_max_entry_bytes=None, redis_chunk_bytes=None,
                 poll_s=POLL_S, wait_factor=WAIT_FACTOR, wait_grace_s=WAIT_GRACE_S, estimate_build_seconds=None,
                 build=None, make_bvh=None, redis=None):
        redis_client = redis_client if redis_client is not None else redis  # ``redis=``: the worker's spelling
        self.memory = MemoryTier(memory_bytes)
        self.disk = DiskTier(cache_dir, disk_bytes)
        self.sealer = Sealer(self.disk.dir)
        self.redis = None
        if redis_client is not None and shared_tier:
            kwargs = {"lock_ttl_s": lock_ttl_s}
            if redis_max_entry_bytes is not None:
                kwargs["max_entry_bytes"] = redis_max_entry_bytes
            if redis_chunk_bytes is not None:
                kwargs["chunk_bytes"] = redis_chunk_bytes
            self.redis = RedisTier(redis_client, **kwargs)
        self.clock, self.sleep = clock, sleep
        self.poll_s, self.wait_factor, self.wait_grace_s = float(poll_s), float(wait_factor), float(wait_grace_s)
        self._estimate = estimate_build_seconds
        self._build = build or _default_build
        self._make_bvh = make_bvh or _default_make_bvh
        self._seconds_per_triangle = dict(DEFAULT_SECONDS_PER_TRIANGLE)
        self._counters = _Counters()
        self._futures, self._pending, self._writes_lock = [], {}, threading.Lock()
        self.disk_error = None  # the OSError that turned the disk tier off, if one did

    # public -------------------------------------------------------------------

    def get(self, triangles, builder="sweep", bins=32, upload=None, key=None, upload_key=None, early=None):
        """``(value, CacheEvent)``: the BVH for these triangles and settings, ready to trace.

        ``value`` is ``upload(bvh)`` when ``upload`` is given (what the memory tier
        keeps), else the FlatBVH. ``key`` may be passed when already known (it
        saves hashing the triangles again). ``upload_key`` names whatever else the
        uploaded value depends on: device buffers that hold per-triangle colours
        depend on the materials, which the BVH key does not cover, so pass e.g. the
        mesh's ``content_hash()``; the memory tier then keys on both. ``early`` is a
        :meth:`prefetch` of this key: what it read is checked and used first; when it
        read nothing usable the tiers are read as without it (under another key it is
        not used).
        """
        start = self.clock()
        tris = np.ascontiguousarray(triangles, dtype=np.float32)
        key = key or bvh_key(tris, builder, key_params(builder, bins))
        memory_key = (key, upload_key)
        value = self.memory.get(memory_key)
        if value is not None:
            return value, self._record(CacheEvent("memory", key, self.clock() - start))
        discarded = []
        bvh, data, tier = self._from_early(key, tris, discarded, early)
        build_s = wait_s = 0.0
        if bvh is None:
            tier, bvh = "disk", self._from_disk(key, tris, discarded)
        if bvh is None:
            bvh, data, tier, build_s, wait_s = self._from_farm(key, tris, builder, bins, discarded)
        if tier != "disk":
            self._store_disk(key, bvh, data)
        value = upload(bvh) if upload is not None else bvh
        self.memory.put(memory_key, value, self._resident_bytes(bvh, len(tris)))
        event = CacheEvent(tier, key, self.clock() - start, build_s, wait_s, tuple(discarded))
        return value, self._record(event)

    def prefetch(self, key: str):
        """An :class:`EarlyFetch` of ``key``'s entry (a context manager; pass it to
        :meth:`get` as ``early``), or None when memory holds that key or its disk copy is
        being written here (``get`` finds it without a read)."""
        with self._writes_lock:
            pending = key in self._pending
        if pending or any(held == key for held, _ in self.memory.keys()):
            return None
        return EarlyFetch(self, key)

    def held_keys(self) -> list:
        """Every key this worker holds in memory or on disk (for tile affinity)."""
        by_tier = self.held_keys_by_tier()
        return sorted(set(by_tier["memory"]) | set(by_tier["disk"]))

    def held_keys_by_tier(self) -> dict:
        """``{"memory": [...], "disk": [...]}``, a disk write still on its way counted as on
        disk. Nothing waits for it: a worker's heartbeat lists these keys right after
        extending its leases, and a large entry's write (GBs at 50M triangles) must not
        hold up the next beat past the leases."""
        with self._writes_lock:
            pending = set(self._pending)
        disk = self._disk("list", self.disk.keys) or []
        return {"memory": sorted({key for key, _ in self.memory.keys()}), "disk": sorted(set(disk) | pending)}

    def counters(self) -> dict:
        """Builds, hits per tier, build and wait seconds, corrupt entries dropped (since start)."""
        return dict(self._counters.values)

    def estimate_build_seconds(self, n_triangles: int, builder: str) -> float:
        """How long building would take here: injected, else learned from our own builds."""
        if self._estimate is not None:
            return float(self._estimate(n_triangles, builder))
        return self._seconds_per_triangle.get(builder, 4e-6) * n_triangles

    # tiers --------------------------------------------------------------------

    def _record(self, event: CacheEvent) -> CacheEvent:
        self._counters.add(event)
        return event

    @staticmethod
    def _resident_bytes(bvh, n_triangles: int) -> int:
        """Bytes a ready BVH pins: nodes, leaf order and the packed triangle buffer."""
        return int(bvh.nodes.nbytes + np.asarray(bvh.tri_order).nbytes + n_triangles * TRIANGLE_BYTES)

    def _decode(self, data, key, tris, tier, discarded):
        """Decode and check an entry from ``tier``; a bad one is logged, dropped and reported as None."""
        opened = self._open(data, key, tier, discarded)
        return None if opened is None else self._finish(OpenedEntry(tier, data, opened), key, tris, discarded)

    def _open(self, data, key, tier, discarded):
        """:func:`open_entry` of bytes from ``tier``, or None for a damaged entry (dropped)."""
        try:
            return open_entry(data, key)
        except CacheIntegrityError as exc:
            self._reject(key, tier, exc, discarded)
            return None

    def _finish(self, found: OpenedEntry, key, tris, discarded):
        """The BVH of an opened entry checked against the mesh, or None (dropped).

        A disk entry with a valid seal skips the tree check the seal stands for; a
        private disk entry checked in full is written again with a seal, for the next hit.
        """
        depth = self._sealed_depth(found, key, len(tris))
        try:
            bvh = finish_entry(found.opened, key, len(tris), self._make_bvh, triangles=tris, sealed_depth=depth)
        except CacheIntegrityError as exc:
            self._reject(key, found.tier, exc, discarded)
            return None
        if (found.tier == "disk" and found.private and depth is None and not self.sealer.newer(found.seal)
                and self.sealer.usable()):
            self._store_disk(key, bvh, found.data)
        return bvh

    def _sealed_depth(self, found: OpenedEntry, key, n_triangles: int):
        """The depth a disk entry's valid seal vouches for, else None (check it in full)."""
        if found.tier != "disk" or not found.private:
            return None
        return self.sealer.sealed_depth(key, found.data, found.seal, n_triangles)

    def _seal_of(self, key, bvh, data) -> bytes:
        """The seal for an entry about to be written: only for a tree checked here with its
        triangles (its CheckedTree record still covers its arrays), else none."""
        record = getattr(bvh, "checked", None)
        if record is None or not record.with_triangles:
            return b""
        depth = record.depth_of(bvh.nodes, bvh.tri_order, record.n_triangles)
        if depth is None:
            return b""
        return self.sealer.seal(key, data, record.n_triangles, depth) or b""

    def _reject(self, key, tier, exc, discarded) -> None:
        """A corrupt, truncated or unsound entry: one warning, dropped from ``tier``, counted."""
        log.warning("BVH cache: discarding corrupt %s entry %s: %s", tier, key, exc)
        discarded.append(tier)
        if tier == "disk":
            self._disk("discard", self.disk.discard, key)
        else:
            self.redis.discard(key)

    def _read_opened(self, key, discarded, stop):
        """The early read (:class:`EarlyFetch`'s thread): the entry from disk, else Redis,
        opened, as an :class:`OpenedEntry`, or None; a damaged one is dropped on the way.
        ``stop`` ends it between tiers and between Redis chunks (:class:`Stopped`)."""
        found = self._disk_entry(key, discarded)
        if found is not None:
            return found
        if self.redis is None or stop.is_set():
            return None
        data = self._load_redis(key, discarded, stop)
        opened = None if data is None else self._open(data, key, "redis", discarded)
        return None if opened is None else OpenedEntry("redis", data, opened)

    def _disk(self, what, operation, *args):
        """``operation(*args)`` on the disk tier, or None once the tier is off.

        The first OSError turns the tier off for this cache: one warning with the
        directory and the error, then memory and Redis carry on without it.
        """
        if self.disk_error is not None:
            return None
        try:
            return operation(*args)
        except OSError as exc:
            if self.disk_error is None:
                self.disk_error = exc
                log.warning("BVH cache: disk tier %s failed to %s (%s); carrying on without it "
                            "(memory and Redis still work)", self.disk.dir, what, exc)
            return None

    def _from_early(self, key, tris, discarded, early):
        """``(bvh, entry bytes, tier)`` from what an :class:`EarlyFetch` read, checked against
        the mesh, else ``(None, None, None)``. Its bytes are dropped on the way out when
        they are not used: a rebuild after a bad entry does not hold them."""
        found, dropped = early.take(key) if early is not None else (None, ())
        discarded.extend(dropped)
        bvh = None if found is None else self._finish(found, key, tris, discarded)
        return (bvh, found.data, found.tier) if bvh is not None else (None, None, None)

    def _from_disk(self, key, tris, discarded):
        with self._writes_lock:
            pending = self._pending.get(key)  # written by us a moment ago, still on its way
        if pending is not None:
            return pending[0]  # checked or built here: no need to check it again
        found = self._disk_entry(key, discarded)
        return None if found is None else self._finish(found, key, tris, discarded)

    def _disk_entry(self, key, discarded):
        """The disk entry, opened, as an :class:`OpenedEntry` (its seal split off), or None
        (absent, the tier off, or damaged: dropped)."""
        found = self._disk("read", self.disk.load_owned, key)
        if found is None:
            return None
        raw, private = found
        data, seal = split_seal(raw)
        opened = self._open(data, key, "disk", discarded)
        return None if opened is None else OpenedEntry("disk", data, opened, private, seal)

    def _store_disk(self, key, bvh, data: bytes) -> None:
        """Keep the entry bytes on disk, in the background (see :meth:`flush`).

        The BVH is ready to trace before its disk copy exists: writing a few MiB costs
        about as much as the rest of a Redis hit, and nothing waits on it.
        """
        if self.disk_error is not None:
            return
        item = (bvh, data)
        with self._writes_lock:
            self._pending[key] = item  # used by _from_disk until the file exists
            self._futures.append(background_writer().submit(self._write_disk, key, item))

    def _write_disk(self, key, item) -> None:
        """A full or read-only disk costs speed, not correctness (see :meth:`_disk`)."""
        try:
            if self._disk("write", self.disk.store, key, item[1], self._seal_of(key, *item)) is False:
                log.info("BVH cache: entry %s is larger than the disk bound; not kept on disk", key)
        finally:
            with self._writes_lock:
                if self._pending.get(key) is item:
                    del self._pending[key]

    def flush(self) -> None:
        """Wait until every disk write started so far has finished."""
        with self._writes_lock:
            futures, self._futures = self._futures, []
        for future in futures:
            future.result()

    def _load_redis(self, key, discarded, stop=None):
        """The shared tier's entry bytes, or None (absent, or a missing or short chunk: dropped)."""
        try:
            return self.redis.load(key, stop=stop)
        except CacheIntegrityError as exc:
            self._reject(key, "redis", exc, discarded)
            return None

    def _from_redis(self, key, tris, discarded):
        """``(bvh, entry bytes)`` from the shared tier, or ``(None, None)``."""
        data = self._load_redis(key, discarded)
        bvh = None if data is None else self._decode(data, key, tris, "redis", discarded)
        return (bvh, data) if bvh is not None else (None, None)

    def _build_timed(self, key, tris, builder, bins):
        """Build, learn the rate, and encode the entry once: ``(bvh, entry bytes)``."""
        bvh = self._build(tris, builder, bins)
        if bvh.build_seconds > 0 and len(tris) >= 1000:  # tiny builds say nothing about the rate
            self._seconds_per_triangle[builder] = bvh.build_seconds / len(tris)
        data = encode_entry(key, bvh, len(tris))
        bvh = _sharing(bvh, data)
        if hasattr(bvh, "checked"):  # a FlatBVH: checked like a hit before it is shared or sealed
            bvh.checked = check_and_record(bvh.nodes, bvh.tri_order, len(tris), tris, what=f"BVH built for {key[:16]}")
        return bvh, data

    def _publish(self, key, data, only_if_absent=False) -> None:
        if not self.redis.store(key, data, only_if_absent=only_if_absent):
            if not only_if_absent:
                log.info("BVH cache: entry %s is over the Redis size cap; not shared", key)

    def _from_farm(self, key, tris, builder, bins, discarded):
        """Redis, else one build across the farm: ``(bvh, entry bytes, tier, build_s, wait_s)``."""
        n = len(tris)
        if self.redis is None:
            t0 = self.clock()
            bvh, data = self._build_timed(key, tris, builder, bins)
            return bvh, data, "built", self.clock() - t0, 0.0
        bvh, data = self._from_redis(key, tris, discarded)
        if bvh is not None:
            return bvh, data, "redis", 0.0, 0.0
        local_estimate = self.estimate_build_seconds(n, builder)
        wait_start, polled = self.clock(), False
        while True:
            token = self.redis.try_lock(key, estimate_s=local_estimate)
            if token is not None:
                return self._build_under_lock(key, tris, builder, bins, token, wait_start, polled, discarded)
            bvh, data = self._from_redis(key, tris, discarded)
            waited = self.clock() - wait_start
            if bvh is not None:
                return bvh, data, "waited", 0.0, waited
            if should_build_locally(waited, local_estimate, self.poll_s, self.wait_factor, self.wait_grace_s):
                log.info("BVH cache: waited %.2fs for %s; building locally (estimate %.2fs)",
                         waited, key, local_estimate)
                t0 = self.clock()
                bvh, data = self._build_timed(key, tris, builder, bins)
                self._publish(key, data, only_if_absent=True)
                return bvh, data, "built", self.clock() - t0, waited
            self.sleep(self.poll_s)
            polled = True

    def _build_under_lock(self, key, tris, builder, bins, token, wait_start, polled, discarded):
        """We hold the lock: check Redis once more (a build may have just landed), else build."""
        waited = self.clock() - wait_start if polled else 0.0
        try:
            bvh, data = self._from_redis(key, tris, discarded)
            if bvh is not None:
                return bvh, data, ("waited" if polled else "redis"), 0.0, waited
            t0 = self.clock()
            with self.redis.keep_alive(key, token):
                bvh, data = self._build_timed(key, tris, builder, bins)
            build_s = self.clock() - t0
            self._publish(key, data)
            return bvh, data, "built", build_s, waited
        finally:
            self.redis.release(key, token)
