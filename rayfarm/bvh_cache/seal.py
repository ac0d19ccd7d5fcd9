"""Seals on disk entries: this machine's proof that it already checked an entry's tree.

A disk hit used to run the whole tree check (:func:`rayfarm.bvh_cache.validate.check_bvh`
with the triangles) every time, although the file was written by this very cache
right after that check passed (or after it built the tree). The check was most of a
hit: 3.8 of 4.5 ms on Sibenik. A seal lets a hit skip it for entries this machine
checked, and only for those.

A sealed entry file is the entry blob followed by :data:`SEAL_BYTES`::

    SEAL_MAGIC (8 bytes) | CHECKS_VERSION (u32 LE) | depth (u32 LE) | HMAC-SHA256 (32 bytes)

The MAC is keyed with a random secret kept beside the entries
(``<cache_dir>/bvh/.seal-key``, mode 0600) and covers :data:`CHECKS_VERSION`, the
cache key, the triangle count, the checked depth, the entry's length and the blob's
own digest (XXH3-128, which :func:`rayfarm.blob.unpack` verifies against the bytes on
every load). A hit trusts a seal only when all of these hold:

* the MAC is right: written by a rayfarm holding this directory's secret, with this
  version's rules, for this key, mesh size and bytes (by their digest);
* the file is owned by this user and writable by nobody else, and so is the secret.

Why that is enough. XXH3 is no cryptographic hash, so the MAC alone would not stop
someone who can rewrite the file from keeping its digest with other bytes; the
ownership rule does: a file that only we can write holds what we wrote (the cache
writes through ``mkstemp``, mode 0600, then ``os.replace``). Who can write as this
user is trusted anyway (docs/farm.md, "Trust boundary"). Everything the seal does not
vouch for is checked in full as before: entries from Redis, from another version or
another cache directory (other secret), entries written without a seal, files others
may write. A version whose rules change bumps :data:`CHECKS_VERSION`, which unseals
every older entry (and an entry sealed by a newer version is checked in full but not
rewritten: :meth:`Sealer.newer`). Anything that could let someone else choose the
secret's bytes (a folder others may write, a symlink or a second hard link, a foreign or
group-readable key file) or stops it being made (no hard links) turns seals off: every
hit is checked in full.
"""

import hashlib
import hmac
import logging
import os
import pathlib
import secrets
import struct
import tempfile

from rayfarm import blob

log = logging.getLogger(__name__)

SEAL_MAGIC = b"RFSEAL1\n"
_FIELDS = struct.Struct("<II")  # the checks' version (in clear: see Sealer.newer) and the depth
MAC_BYTES = 32
SEAL_BYTES = len(SEAL_MAGIC) + _FIELDS.size + MAC_BYTES
SECRET_NAME = ".seal-key"
SECRET_BYTES = 32
# What a seal vouches for: the rules of rayfarm.bvh_cache.validate. Bump it whenever a
# rule is added or changed, so that entries checked under the old rules are checked again.
CHECKS_VERSION = 1


def is_private(st) -> bool:
    """``st`` (an ``os.stat_result``) is of a file this user owns and nobody else may write."""
    geteuid = getattr(os, "geteuid", None)
    return geteuid is not None and st.st_uid == geteuid() and not st.st_mode & 0o022


class Sealer:
    """Seals and checks seals for the entries of one folder (its secret lives there)."""

    def __init__(self, folder):
        self.folder = pathlib.Path(folder)
        self._secret = None
        self.off_reason = None  # why seals are off here, once they are

    def usable(self) -> bool:
        """Whether seals work here (the secret could be read or made)."""
        return self._get_secret() is not None

    def seal(self, key: str, data, n_triangles: int, depth: int):
        """The seal bytes to append to ``data`` (the entry blob), or None when seals are off."""
        secret = self._get_secret()
        if secret is None:
            return None
        mac = self._mac(secret, key, data, n_triangles, depth)
        return SEAL_MAGIC + _FIELDS.pack(CHECKS_VERSION, depth) + mac

    def sealed_depth(self, key: str, data, seal, n_triangles: int):
        """The depth a valid seal vouches for, else None (no seal, seals off, a wrong MAC).

        Only call it for a file :func:`is_private` said yes to; the blob's digest is
        checked by whoever unpacks ``data``.
        """
        fields = _fields(seal)
        secret = None if fields is None else self._get_secret()
        if secret is None or fields[0] != CHECKS_VERSION:
            return None
        depth = fields[1]
        mac = self._mac(secret, key, data, n_triangles, depth)
        return depth if hmac.compare_digest(mac, bytes(seal[-MAC_BYTES:])) else None

    @staticmethod
    def newer(seal) -> bool:
        """Whether ``seal`` was made under newer rules than this version's: a newer rayfarm
        sharing the directory wrote it. Such an entry is checked in full but not written
        back, so that two versions at work on one directory do not rewrite each other's
        entries on every hit."""
        fields = _fields(seal)
        return fields is not None and fields[0] > CHECKS_VERSION

    @staticmethod
    def _mac(secret: bytes, key: str, data, n_triangles: int, depth: int) -> bytes:
        digest = bytes(memoryview(data)[len(blob.MAGIC) : len(blob.MAGIC) + blob.DIGEST_BYTES])
        message = b"".join([b"rayfarm-seal\0", struct.pack("<IQIQ", CHECKS_VERSION, int(n_triangles), int(depth),
                                                               len(data)), key.encode("ascii"), b"\0", digest])
        return hmac.digest(secret, message, hashlib.sha256)

    def _get_secret(self):
        if self._secret is None and self.off_reason is None:
            try:
                _check_folder(self.folder)
                self._secret = _load_or_create_secret(self.folder / SECRET_NAME)
            except (OSError, ValueError) as exc:
                self.off_reason = str(exc)
                log.info("BVH cache: disk entries are not sealed in %s (%s); every disk hit is checked in full",
                         self.folder, exc)
        return self._secret


def _fields(seal):
    """``(checks version, depth)`` of a well-formed seal, else None."""
    if seal is None or len(seal) != SEAL_BYTES or not seal.startswith(SEAL_MAGIC):
        return None
    return _FIELDS.unpack_from(seal, len(SEAL_MAGIC))


def split(raw):
    """``(entry bytes, seal or None)`` of a disk file's bytes (a memoryview slice, no copy)."""
    view = memoryview(raw)
    tail = len(view) - SEAL_BYTES
    if tail > 0 and view[tail : tail + len(SEAL_MAGIC)] == SEAL_MAGIC:
        return view[:tail], bytes(view[tail:])
    return raw, None


def _check_folder(folder: pathlib.Path) -> None:
    """Seals only in a folder this user owns and nobody else may write: whoever could
    add files there could put a link to a file of known bytes where the secret goes."""
    folder.mkdir(parents=True, exist_ok=True)
    st = os.stat(folder)
    if not is_private(st):
        raise ValueError(f"the folder is not private to this user (mode {st.st_mode & 0o777:o})")


def _load_or_create_secret(path: pathlib.Path) -> bytes:
    """The folder's secret; made once, atomically (a temp file, written and fsynced, then
    hard-linked into place, so two processes starting together agree on one). A secret
    of the wrong length (a crash before the data reached the disk) is made anew."""
    for _ in range(2):
        try:
            return _read_secret(path)
        except FileNotFoundError:
            pass
        except _ShortSecret:
            os.unlink(path)
        _create_secret(path)
    return _read_secret(path)


class _ShortSecret(ValueError):
    """A private secret file that does not hold SECRET_BYTES bytes."""


def _create_secret(path: pathlib.Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=SECRET_NAME + ".", suffix=".tmp", dir=path.parent)  # mode 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(secrets.token_bytes(SECRET_BYTES))
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass  # another process made it first: use theirs
    finally:
        os.unlink(tmp)


def _read_secret(path: pathlib.Path) -> bytes:
    """The secret, from a regular file (no symlink followed) with one link, this user's
    and readable by nobody else. (A process that reads it in the instant another links it
    into place sees two links: it works without seals, which costs speed only.)"""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        secret = f.read(SECRET_BYTES + 1)
    if not is_private(st) or st.st_mode & 0o044 or st.st_nlink != 1:
        raise ValueError(f"{path} is not private to this user (mode {st.st_mode & 0o777:o}, {st.st_nlink} links)")
    if len(secret) != SECRET_BYTES:
        raise _ShortSecret(f"{path} holds {len(secret)} bytes, not {SECRET_BYTES}")
    return secret
