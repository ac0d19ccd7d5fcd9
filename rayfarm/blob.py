"""Self-describing, hash-verified array blobs: the one byte format for shipped data.

Meshes going through Redis and BVH cache entries on disk and in Redis use this
format, so one reader checks them all. A blob is::

    MAGIC (8 bytes) | digest of the rest (16 bytes) | header length (u64 LE) | header | arrays

The header is UTF-8 JSON: ``{"kind": ..., "meta": {...}, "arrays": [{"name", "dtype",
"shape", "offset", "nbytes"}]}``. Arrays are raw little-endian bytes at 8-byte aligned
offsets after the header, so loading is one ``np.frombuffer`` per array, with no
per-element parsing. The digest covers the header and the arrays, so a flipped byte
or a truncated blob anywhere is caught before anything is trusted. No pickle.

The magic names the format, and the format fixes the digest: ``RFBLOB2`` is
XXH3-128 (the ``xxhash`` library) over everything after the digest. The digest is a
check for accidental damage (a torn or truncated write, bit rot, a short transfer),
not for tampering: whoever can write a cache tier or Redis can write a matching
digest under any algorithm, so a cryptographic hash here bought nothing. What a
blob is *for* is named by sha256 elsewhere (a BVH entry's cache key hashes the
triangles, builder and parameters; a scene blob is stored under the sha256 of its
bytes), and what it holds is checked field by field by its reader
(:func:`rayfarm.bvh_cache.validate.check_bvh`, ``Mesh.from_blob``). XXH3 runs at
memory speed on one core: 13-34 GB/s on the real BVH entries here, against 1.4-2.3
GB/s for sha256 (one thread or the old tree on two) and 3-5 GB/s for BLAKE3
(docs/BENCHMARKS.md, "BVH cache"); sha256 was most of a cache hit.

Blobs of a retired format (:data:`RETIRED_MAGICS`: ``RFBLOB1``, a sha256 tree over 2
MiB segments) are refused with a :class:`CacheIntegrityError` that says so, never
read under the wrong digest: the cache discards them and builds anew.
"""

import json
import struct

import numpy as np
import xxhash

from rayfarm.errors import CacheIntegrityError

MAGIC = b"RFBLOB2\n"
# Formats this version no longer reads, and what their digest was (for the message).
RETIRED_MAGICS = {b"RFBLOB1\n": "a sha256 tree digest"}
DIGEST_NAME = "xxh3-128"
DIGEST_BYTES = 16
PREFIX_BYTES = len(MAGIC) + DIGEST_BYTES + 8  # magic, digest, header length: then the header
_ALIGN = 8


def digest(body) -> bytes:
    """The blob digest of ``body`` (bytes or memoryview, everything after the digest):
    XXH3-128, canonical (big-endian) bytes."""
    return xxhash.xxh3_128_digest(body)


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


def _raw_bytes(array: np.ndarray) -> np.ndarray:
    """A C-contiguous little-endian array's bytes as a flat uint8 view (no copy; also for
    structured dtypes, which memoryview cannot cast)."""
    return array.reshape(-1).view(np.uint8)


def pack(kind: str, meta: dict, arrays: dict) -> bytes:
    """Serialise ``arrays`` (name -> ndarray) and JSON ``meta`` into one verified blob.

    The digest is taken piece by piece and the blob is joined once from views of the
    arrays: the only copy of the arrays made is the blob itself. (Copying each array,
    joining them and prefixing the header held up to three blob-sized copies at once:
    about 120 B a triangle in the submitter, issue 15 "Memory".)
    """
    entries, pieces, offset = [], [], 0
    for name, array in arrays.items():
        array = _little_endian(array)
        raw = _raw_bytes(array)
        pad = (-offset) % _ALIGN
        if pad:
            pieces.append(b"\0" * pad)
            offset += pad
        entries.append(
            {"name": name, "dtype": _dtype_to_json(array.dtype), "shape": list(array.shape), "offset": offset, "nbytes": len(raw)}
        )
        pieces.append(raw)
        offset += len(raw)
    header = json.dumps({"kind": kind, "meta": meta, "arrays": entries}, sort_keys=True).encode()
    header += b" " * ((-len(header)) % _ALIGN)  # keep arrays 8-byte aligned in the blob
    body = [struct.pack("<Q", len(header)), header, *pieces]
    h = xxhash.xxh3_128()
    for piece in body:
        h.update(piece)
    return b"".join([MAGIC, h.digest(), *body])


def unpack(blob, kind: str, what: str = "blob"):
    """Verify and decode a blob of ``kind``: returns ``(meta, arrays)``.

    Arrays are read-only views into ``blob`` (zero copy). Raises
    :class:`CacheIntegrityError` naming ``what`` on a bad magic, a digest mismatch, a
    truncation or a malformed header, and nothing else for any bytes. ``meta`` is
    whatever JSON the header holds: the caller checks its fields.
    """
    view = memoryview(blob)
    _check_magic(view, what)
    expected = bytes(view[len(MAGIC) : len(MAGIC) + DIGEST_BYTES])
    body = view[len(MAGIC) + DIGEST_BYTES :]
    if digest(body) != expected:
        raise CacheIntegrityError(f"{what}: {DIGEST_NAME} digest mismatch ({len(view)} bytes): corrupt or truncated")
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


def _check_magic(view: memoryview, what: str) -> None:
    """Refuse anything but a current-format blob long enough to hold its prefix.

    A retired format gets its own message: it is no damage, only older than this
    reader, and the fix (rebuild or resubmit) differs from a stranger's bytes.
    """
    magic = bytes(view[: len(MAGIC)])
    if magic in RETIRED_MAGICS:
        raise CacheIntegrityError(
            f"{what}: blob format {magic.strip().decode()} ({RETIRED_MAGICS[magic]}) was written by an older "
            f"rayfarm and is no longer read; rebuild it (a cache entry is rebuilt by itself, a scene is resubmitted)"
        )
    if len(view) < PREFIX_BYTES or magic != MAGIC:
        raise CacheIntegrityError(f"{what}: not a rayfarm blob (bad magic or shorter than {PREFIX_BYTES} bytes)")
