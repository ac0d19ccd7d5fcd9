"""Tier 2: BVH entries as files under the local cache directory, bounded, LRU.

Layout: ``<cache_dir>/bvh/<key>.rfbvh``, one :mod:`~rayfarm.bvh_cache.entry` blob
per file. Workers keep scene blobs the same way, in ``<cache_dir>/scenes/<hash>.rfscene``
(:mod:`rayfarm.worker.scenes`: a :class:`DiskTier` with its own folder and bound). The
default directory is ``$XDG_CACHE_HOME/rayfarm``, else ``~/.cache/rayfarm`` (the XDG
base-directory rule: an unset, empty or relative ``XDG_CACHE_HOME`` is ignored).

* **Atomic writes**: a temp file in the same directory, then ``os.replace``; a
  crashed process leaves either no entry or the whole entry, never a torn one. There
  is no fsync: after a power loss a renamed file could still hold garbage, but every
  load checks the entry's digest, so such a file is discarded and rebuilt, and not
  paying for an fsync keeps a Redis hit (which writes the local copy) fast.
* **LRU by a time we maintain**: each hit sets the file's mtime to now (atime is
  unreliable: most mounts are ``noatime``/``relatime``); eviction removes the
  oldest mtimes first until the directory is within ``max_bytes``.
* **Fast load**: one read; decoding is ``np.frombuffer`` (see entry.py). The file's
  owner and mode come with it (:meth:`DiskTier.load_owned`): a BVH entry's seal
  (:mod:`rayfarm.bvh_cache.seal`) counts only in a file nobody else may write.
* Several processes may share a directory: every file operation tolerates the
  file vanishing under it (another process evicted it).
* **Other OS errors propagate** (a directory under a regular file, no permission,
  EIO, a full disk): :class:`~rayfarm.bvh_cache.cache.BVHCache` turns the disk tier
  off on the first one, with one warning, and carries on with memory and Redis.
  :func:`check_cache_dir` is the start-up self-check that finds them before any tile.
"""

import os
import pathlib
import re
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from rayfarm.bvh_cache.seal import is_private
from rayfarm.errors import SetupError

SUFFIX = ".rfbvh"
# Workers' scene copies (rayfarm.worker.scenes) under the same cache directory; named
# here so `rayfarm cache` can list and clear them without importing the worker.
SCENE_FOLDER, SCENE_SUFFIX = "scenes", ".rfscene"
_KEY_RE = re.compile(r"^[0-9a-f]{64}$")
# Temp files older than this are a crashed writer's leftovers and are removed.
STALE_TEMP_S = 3600.0


def default_cache_dir() -> pathlib.Path:
    """``$XDG_CACHE_HOME/rayfarm`` if set to an absolute path, else ``~/.cache/rayfarm``."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = pathlib.Path(xdg) if xdg and os.path.isabs(xdg) else pathlib.Path.home() / ".cache"
    return base / "rayfarm"


PROBE_BYTES = b"rayfarm cache-dir probe\n" * 16


def check_cache_dir(cache_dir=None) -> pathlib.Path:
    """Make sure the disk tier can work in ``cache_dir`` (default: :func:`default_cache_dir`).

    Creates ``<cache_dir>/bvh``, writes a probe file there, fsyncs it, reads it back,
    compares and deletes it. Returns that directory; raises
    :class:`~rayfarm.errors.SetupError` naming the path, the step and the OS error
    when any step fails (a parent that is a regular file, no permission, a read-only
    or full file system, an I/O error).
    """
    root = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = root / "bvh"
    probe = folder / f".probe-{os.getpid()}-{os.urandom(4).hex()}.tmp"
    step = "create"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        step = "write"
        with open(probe, "wb") as f:
            f.write(PROBE_BYTES)
            f.flush()
            os.fsync(f.fileno())
        step = "read back"
        if probe.read_bytes() != PROBE_BYTES:
            raise OSError(f"read back {probe} differs from what was written")
        step = "delete"
        probe.unlink()
    except OSError as exc:
        _unlink_quietly(probe)
        raise SetupError(f"the BVH cache directory {folder} is not usable ({step} failed: {exc}); "
                         "pass --cache-dir DIR on a writable disk") from None
    return folder


def check_key(key: str) -> str:
    """A cache key is 64 lowercase hex digits (it becomes a file name)."""
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise ValueError(f"not a cache key (64 hex digits): {key!r}")
    return key


class DiskTier:
    """Entry files in ``cache_dir/folder`` (BVH entries by default), at most ``max_bytes`` in total."""

    def __init__(self, cache_dir=None, max_bytes: int = 4 * 2**30, clock=time.time, folder="bvh", suffix=SUFFIX):
        self.root = pathlib.Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.dir = self.root / folder
        self.suffix = suffix
        self.max_bytes = int(max_bytes)
        self.clock = clock

    def path(self, key: str) -> pathlib.Path:
        """Where ``key``'s entry lives."""
        return self.dir / (check_key(key) + self.suffix)

    def load(self, key: str):
        """The entry's bytes (and mark it used now), or None if absent."""
        found = self.load_owned(key)
        return None if found is None else found[0]

    def load_owned(self, key: str):
        """``(bytes, private)`` of the entry (and mark it used now), or None if absent.

        ``private``: the file read is this user's and nobody else may write it
        (:func:`rayfarm.bvh_cache.seal.is_private` of the very file read, by its
        descriptor, so a file swapped in meanwhile cannot pass for it).
        """
        path = self.path(key)
        try:
            with open(path, "rb") as f:
                st = os.fstat(f.fileno())
                data = f.read()
        except FileNotFoundError:
            return None
        self._touch(path)
        return data, is_private(st)

    def _touch(self, path) -> None:
        """Mark the entry used now: best effort (a read-only directory keeps its old order)."""
        now = self.clock()
        try:
            os.utime(path, (now, now))
        except OSError:
            pass

    def store(self, key: str, data: bytes, trailer: bytes = b"") -> bool:
        """Write the entry (``data`` then ``trailer``, e.g. a seal) atomically, then evict to
        the bound. False if larger than the bound. The file is mode 0600 (``mkstemp``)."""
        if len(data) + len(trailer) > self.max_bytes:
            return False
        self.dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:16]}.", suffix=".tmp", dir=self.dir)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.write(trailer)
            os.replace(tmp, self.path(key))
        except BaseException:
            _unlink(pathlib.Path(tmp))
            raise
        self._touch(self.path(key))
        self.evict(keep=key)
        return True

    def discard(self, key: str) -> None:
        """Remove ``key``'s entry if present."""
        _unlink(self.path(key))

    def entries(self) -> list:
        """``(key, bytes, last_used)`` for every entry, least recently used first."""
        out = []
        if not self.dir.is_dir():
            return out
        for path in self.dir.iterdir():
            if path.suffix != self.suffix or not _KEY_RE.match(path.stem):
                continue
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            out.append((path.stem, st.st_size, st.st_mtime))
        out.sort(key=lambda e: (e[2], e[0]))
        return out

    def keys(self) -> list:
        """Keys held on disk, least recently used first."""
        return [k for k, _, _ in self.entries()]

    def nbytes(self) -> int:
        """Bytes held on disk."""
        return sum(size for _, size, _ in self.entries())

    def evict(self, keep: str = None) -> list:
        """Remove least recently used entries (never ``keep``) until within the bound."""
        self._remove_stale_temps()
        entries = self.entries()
        total = sum(size for _, size, _ in entries)
        removed = []
        for key, size, _ in entries:
            if total <= self.max_bytes:
                break
            if key == keep:
                continue
            _unlink(self.path(key))
            total -= size
            removed.append(key)
        return removed

    def _remove_stale_temps(self) -> None:
        if not self.dir.is_dir():
            return
        cutoff = time.time() - STALE_TEMP_S
        for path in self.dir.glob(".*.tmp"):
            try:
                if path.stat().st_mtime < cutoff:
                    _unlink(path)
            except FileNotFoundError:
                pass

    def clear(self) -> int:
        """Remove every entry; return how many."""
        keys = self.keys()
        for key in keys:
            _unlink(self.path(key))
        return len(keys)


_writer = None
_writer_lock = threading.Lock()


def background_writer() -> ThreadPoolExecutor:
    """The process's one background disk writer, for BVH entries and scene copies alike
    (started once: a thread start is not free; one at a time: they share the disk)."""
    global _writer
    with _writer_lock:
        if _writer is None:
            _writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rayfarm-disk")
        return _writer


def _unlink(path: pathlib.Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _unlink_quietly(path: pathlib.Path) -> None:
    """Remove ``path`` if it can be removed at all (cleanup after a failure)."""
    try:
        path.unlink()
    except OSError:
        pass
