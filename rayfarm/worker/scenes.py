"""Scene blobs for one worker: the memory limit, then the disk copy, else Redis.

:meth:`SceneSource.fetch` gives the blobs a prepare needs, in order, each verified:

1. **The manifests** (small) from Redis (:mod:`rayfarm.queue.scenes`): the bytes and
   triangles of every mesh the worker is about to prepare.
2. **The memory limit**, before any chunk is read: the estimated peak of preparing
   them, each blob's bytes plus :data:`~rayfarm.limits.WORKER_BYTES_PER_TRIANGLE` a
   triangle (measured: docs/farm.md, "Scene size"), must fit the memory available to
   this process now (:func:`available_memory_bytes`: MemAvailable, or the room left
   under the container's cgroup limit when that is smaller). A scene over it is a
   :class:`~rayfarm.errors.TooSmallError` naming the estimate and the limit, before the
   kernel's OOM killer could kill the worker: by the failure policy (``unfit``) the tile
   goes back uncounted and this worker leaves the job, so a bigger worker renders it;
   with no live worker left for it, the job fails with that message.
3. **The disk copy**, ``<cache_dir>/scenes/<hash>.rfscene`` (a
   :class:`~rayfarm.bvh_cache.disk_tier.DiskTier` of its own, bounded, LRU), checked
   chunk by chunk against the manifest before use. A copy that does not match is
   logged, deleted and fetched again. Hits are counted (``scene_hits_disk``).
4. **Redis**, chunk by chunk into one buffer (``scene_fetches_redis``), then kept on
   disk for the next job that uses the scene: written by the process's disk writer
   while the prepare goes on (:meth:`SceneSource.flush` waits for it).

Like the BVH cache's disk tier, the scene copies are a speed-up and never fail a tile:
the first OS error (a full or read-only disk) is logged once and the worker carries
on fetching from Redis. Without a ``cache_dir`` (the queue tests) nothing is kept.
"""

import logging
import pathlib
import threading

from rayfarm.bvh_cache.disk_tier import background_writer
from rayfarm.errors import CacheIntegrityError, TooSmallError
from rayfarm.limits import WORKER_BYTES_PER_TRIANGLE

log = logging.getLogger("rayfarm.worker")

DEFAULT_DISK_BYTES = 16 * 2**30  # scene copies kept per cache directory, least recently used go first
_CGROUP = pathlib.Path("/sys/fs/cgroup")
# Per cgroup hierarchy (v2, v1): its folder, the controller's name in /proc/self/cgroup,
# the limit and usage files, and the memory.stat line of page cache the kernel may drop.
_CGROUP_FILES = (
    (_CGROUP, "", "memory.max", "memory.current", "inactive_file"),
    (_CGROUP / "memory", "memory", "memory.limit_in_bytes", "memory.usage_in_bytes", "total_inactive_file"),
)


def peak_bytes(manifest) -> int:
    """Estimated peak memory of preparing one scene: its blob plus the per-triangle cost."""
    return manifest.nbytes + WORKER_BYTES_PER_TRIANGLE * manifest.triangles


def _meminfo_available():
    """MemAvailable from /proc/meminfo in bytes, or None where there is none."""
    try:
        for line in pathlib.Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_room():
    """Bytes left under this process's cgroup memory limits (v2 and v1), or None without one."""
    rooms = [room for room in map(_room_under, _CGROUP_FILES) if room is not None]
    return min(rooms) if rooms else None


def _room_under(files):
    """Limit minus usage in one cgroup hierarchy, the page cache it may drop counted as free."""
    base, controller, limit_name, usage_name, inactive_name = files
    folder = _own_cgroup(base, controller, limit_name)
    try:
        limit = (folder / limit_name).read_text().strip()
        if limit == "max" or int(limit) >= 2**60:  # v1 says "no limit" with a huge number
            return None
        used = int((folder / usage_name).read_text())
        stat = dict(line.split() for line in (folder / "memory.stat").read_text().splitlines())
        return int(limit) - used + int(stat.get(inactive_name, 0))
    except (OSError, ValueError):
        return None


def _own_cgroup(base, controller: str, limit_name: str):
    """This process's cgroup folder under ``base`` (from /proc/self/cgroup), else ``base``
    itself: a container sees its own cgroup at the root."""
    try:
        lines = pathlib.Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return base
    for line in lines:
        _, controllers, path = (line.split(":", 2) + ["", ""])[:3]
        if controllers == controller or controller in controllers.split(","):
            folder = base / path.lstrip("/")
            if (folder / limit_name).exists():
                return folder
    return base


def available_memory_bytes():
    """The memory this process may still take, in bytes, or None where unknown."""
    known = [m for m in (_meminfo_available(), _cgroup_room()) if m is not None]
    return min(known) if known else None


def check_fits(manifests, available) -> None:
    """TooSmallError naming the scenes' size, the estimate and the limit when their
    estimated peak is over ``available`` bytes (None: unknown, no check)."""
    need = sum(peak_bytes(m) for m in manifests)
    if available is None or need <= available:
        return
    names = ", ".join(m.scene[:12] for m in manifests)
    triangles = sum(m.triangles for m in manifests)
    nbytes = sum(m.nbytes for m in manifests)
    raise TooSmallError(
        f"scene {names}: {triangles:,} triangles in {_gib(nbytes)} need about {_gib(need)} on a worker (the blob "
        f"+ {WORKER_BYTES_PER_TRIANGLE} B a triangle, WORKER_BYTES_PER_TRIANGLE), over the {_gib(available)} "
        "this worker has available; a worker with more memory can render it, or split the scene")


def _gib(nbytes: int) -> str:
    return f"{nbytes / 2**30:.2f} GiB"


class SceneSource:
    """Verified scene blobs for one worker (see the module doc); ``count(**n)`` gets the counters."""

    def __init__(self, farm, cache_dir=None, available_memory=available_memory_bytes, count=lambda **n: None,
                 disk_bytes=DEFAULT_DISK_BYTES):
        from rayfarm.bvh_cache.disk_tier import SCENE_FOLDER, SCENE_SUFFIX, DiskTier

        self.farm = farm
        self.disk = None if cache_dir is None else DiskTier(cache_dir, disk_bytes, folder=SCENE_FOLDER,
                                                            suffix=SCENE_SUFFIX)
        self.available_memory = available_memory
        self.count = count
        self._writes, self._writes_lock = [], threading.Lock()  # disk copies on their way (flush)

    def fetch(self, scene_hashes) -> list:
        """The blobs ``scene_hashes`` (read-only memoryviews), after the memory check."""
        manifests = [self.farm.scene_manifest(h) for h in scene_hashes]
        check_fits(manifests, self.available_memory())
        return [self._one(m) for m in manifests]

    def _one(self, manifest):
        """One scene: its checked disk copy, else Redis (then kept on disk)."""
        data = self._from_disk(manifest)
        if data is not None:
            self.count(scene_hits_disk=1)
            return data
        data = self.farm.read_scene(manifest)
        self.count(scene_fetches_redis=1)
        self._keep(manifest.scene, data)
        return data

    def _keep(self, scene: str, data) -> None:
        """Write the disk copy on the process's disk writer: the prepare goes on meanwhile
        (a 4M-triangle scene's 160 MB took 0.6-1.5 s to write here; issue 15, "Time to
        first tile"). The copy holds the blob until written, as the mesh decoded from it
        does until it is on the device."""
        if self.disk is None:
            return
        with self._writes_lock:
            self._writes = [w for w in self._writes if not w.done()]
            self._writes.append(background_writer().submit(self._disk_op, "store", scene, data))

    def flush(self) -> None:
        """Wait until every disk copy started so far is written (or given up)."""
        with self._writes_lock:
            writes, self._writes = self._writes, []
        for write in writes:
            write.result()

    def _from_disk(self, manifest):
        """The disk copy if there is one and it matches the manifest; a bad one is deleted."""
        data = self._disk_op("load", manifest.scene)
        if data is None:
            return None
        try:
            manifest.verify(data, f"scene {manifest.scene[:12]} on disk")
        except CacheIntegrityError as exc:
            log.warning("%s; deleting %s and fetching the scene from Redis again", exc, self.disk.path(manifest.scene))
            self.count(scene_disk_discarded=1)
            self._disk_op("discard", manifest.scene)
            return None
        return memoryview(data)

    def _disk_op(self, name: str, *args):
        """``self.disk.<name>(*args)``, or None without a disk or once it failed (logged once).
        Called from the disk writer too: it reads ``self.disk`` once."""
        disk = self.disk
        if disk is None:
            return None
        try:
            return getattr(disk, name)(*args)
        except OSError as exc:
            log.warning("scene cache: %s in %s failed (%s); carrying on without it (scenes come from Redis)",
                        name, disk.dir, exc)
            self.disk = None
            return None
