"""Self-describing, hash-verified array blobs: the one byte format for shipped data.

Meshes going through Redis and BVH cache entries on disk and in Redis use this
format, so one reader checks them all. A blob is::

    MAGIC (8 bytes) | digest of the rest (32 bytes) | header length (u64 LE) | header | arrays

The header is UTF-8 JSON: ``{"kind": ..., "meta": {...}, "arrays": [{"name", "dtype",
"shape", "offset", "nbytes"}]}``. Arrays are raw little-endian bytes at 8-byte aligned
offsets after the header, so loading is one ``np.frombuffer`` per array, with no
per-element parsing. The digest covers the header and the arrays, so a flipped byte
or a truncated blob anywhere is caught before anything is trusted. No pickle.

The digest is a one-level sha256 tree: ``sha256(sha256(seg0) + sha256(seg1) + ...)``
over 2 MiB segments. Segments hash on several threads at once (hashlib releases
the GIL), which is most of what a BVH cache hit costs: one sha256 pass over a
20 MiB entry is ~20 ms on one core here, ~12 ms on two.
"""

import hashlib
import json
import os
import struct
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from rayfarm.errors import CacheIntegrityError

MAGIC = b"RFBLOB1\n"
_DIGEST_BYTES = 32
_PREFIX = len(MAGIC) + _DIGEST_BYTES + 8
_ALIGN = 8
SEGMENT_BYTES = 2 * 2**20
_pool = None
_pool_lock = threading.Lock()


def _hash_pool() -> ThreadPoolExecutor:
    """Threads for hashing segments in parallel (started once per process)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1), thread_name_prefix="blob-hash")
        return _pool


def digest(body) -> bytes:
    """The blob digest of ``body`` (bytes or memoryview): sha256 over its segments' sha256s."""
    view = memoryview(body)
    starts = range(0, max(len(view), 1), SEGMENT_BYTES)

    def seg(i):
        return hashlib.sha256(view[i : i + SEGMENT_BYTES]).digest()

    parts = list(_hash_pool().map(seg, starts)) if len(starts) > 1 else [seg(0)]
    return hashlib.sha256(b"".join(parts)).digest()


def _dtype_to_json(dtype: np.dtype):
    """A JSON-safe description of a (possibly structured) little-endian dtype."""
    if dtype.names is None:
        return dtype.newbyteorder("<").str if dtype.byteorder not in "|" else dtype.str
    formats = []
    for name in dtype.names:
        field = dtype.fields[name][0]
        if field.subdtype is not None:
            base, shape = field.subdtype
            formats.append(f"{tuple(shape)}{base.newbyteorder('<').str}")
        else:
            formats.append(_dtype_to_json(field))
    offsets = [dtype.fields[name][1] for name in dtype.names]
    return {"names": list(dtype.names), "formats": formats, "offsets": offsets, "itemsize": dtype.itemsize}


def _dtype_from_json(spec) -> np.dtype:
    """The dtype described by :func:`_dtype_to_json` (no eval of arbitrary objects);
    ValueError for anything else."""
    if isinstance(spec, str):
        return _np_dtype(spec)
    if not isinstance(spec, dict):
        raise ValueError(f"bad dtype description {str(spec)[:80]}")
    return _np_dtype(
        {
            "names": [str(n) for n in spec["names"]],
            "formats": [str(f) for f in spec["formats"]],
            "offsets": [int(o) for o in spec["offsets"]],
            "itemsize": int(spec["itemsize"]),
        }
    )


def _np_dtype(spec) -> np.dtype:
    """``np.dtype(spec)``, any failure a ValueError: numpy parses a subarray shape such as
    ``"(01,)<f4"`` with ``ast.literal_eval`` and lets its SyntaxError out (found by atheris)."""
    try:
        return np.dtype(spec)
    except Exception as exc:  # noqa: BLE001 - numpy's parser raises TypeError, ValueError, SyntaxError, ...
        raise ValueError(f"bad dtype {str(spec)[:80]!r}: {type(exc).__name__}") from None


def _little_endian(array: np.ndarray) -> np.ndarray:
    """``array`` as a C-contiguous little-endian array (a copy only when needed)."""
    array = np.ascontiguousarray(array)
    if array.dtype.names is None and array.dtype.byteorder == ">":
        array = array.astype(array.dtype.newbyteorder("<"))
    return array


def pack(kind: str, meta: dict, arrays: dict) -> bytes:
    """Serialise ``arrays`` (name -> ndarray) and JSON ``meta`` into one verified blob."""
    entries, chunks, offset = [], [], 0
    for name, array in arrays.items():
        array = _little_endian(array)
        raw = array.tobytes()
        pad = (-offset) % _ALIGN
        if pad:
            chunks.append(b"\0" * pad)
            offset += pad
        entries.append(
            {"name": name, "dtype": _dtype_to_json(array.dtype), "shape": list(array.shape), "offset": offset, "nbytes": len(raw)}
        )
        chunks.append(raw)
        offset += len(raw)
    header = json.dumps({"kind": kind, "meta": meta, "arrays": entries}, sort_keys=True).encode()
    header += b" " * ((-len(header)) % _ALIGN)  # keep arrays 8-byte aligned in the blob
    body = struct.pack("<Q", len(header)) + header + b"".join(chunks)
    return MAGIC + digest(body) + body


def unpack(blob, kind: str, what: str = "blob"):
    """Verify and decode a blob of ``kind``: returns ``(meta, arrays)``.

    Arrays are read-only views into ``blob`` (zero copy). Raises
    :class:`CacheIntegrityError` naming ``what`` on a bad magic, a digest mismatch, a
    truncation or a malformed header, and nothing else for any bytes. ``meta`` is
    whatever JSON the header holds: the caller checks its fields.
    """
    view = memoryview(blob)
    if len(view) < _PREFIX or bytes(view[: len(MAGIC)]) != MAGIC:
        raise CacheIntegrityError(f"{what}: not a rayfarm blob (bad magic or shorter than {_PREFIX} bytes)")
    expected = bytes(view[len(MAGIC) : len(MAGIC) + _DIGEST_BYTES])
    body = view[len(MAGIC) + _DIGEST_BYTES :]
    if digest(body) != expected:
        raise CacheIntegrityError(f"{what}: sha256 mismatch ({len(view)} bytes): corrupt or truncated")
    try:
        (header_len,) = struct.unpack_from("<Q", body, 0)
        header = json.loads(bytes(body[8 : 8 + header_len]))
        if not isinstance(header, dict):
            raise ValueError("the header is not a JSON object")
        if header.get("kind") != kind:
            raise ValueError(f"kind {header.get('kind')!r}, expected {kind!r}")
        data = body[8 + header_len :]
        arrays = {}
        for entry in header["arrays"]:
            start, nbytes = int(entry["offset"]), int(entry["nbytes"])
            if start < 0 or start + nbytes > len(data):
                raise ValueError(f"array {entry['name']!r} runs past the end")
            dtype = _dtype_from_json(entry["dtype"])
            arrays[entry["name"]] = np.frombuffer(data[start : start + nbytes], dtype=dtype).reshape(entry["shape"])
        return header["meta"], arrays
    except (ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError, struct.error) as exc:
        # OverflowError: an offset of 1e400 or Infinity; RecursionError: JSON nested too deep
        raise CacheIntegrityError(f"{what}: malformed header ({type(exc).__name__}: {str(exc)[:200]})") from None
