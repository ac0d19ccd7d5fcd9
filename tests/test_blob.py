"""The blob format (rayfarm/blob.py): layout, digest, refusal of damaged and retired blobs.

The digest is checked against the xxhash library called directly and against
XXH3-128's published value for the empty input, not against blob.digest itself. Blobs
in the retired RFBLOB1 format are made here the way the old writer made them (a sha256
tree over 2 MiB segments), independently of the module under test.
"""

import hashlib
import struct

import numpy as np
import pytest
import xxhash

from rayfarm import blob
from rayfarm.errors import CacheIntegrityError

KIND = "test-kind"
# XXH3-128 of b"" with the default seed, as xxHash's own sanity tests give it.
XXH3_128_EMPTY = bytes.fromhex("99aa06d3014798d86001c324468d497f")


def _arrays(n_bytes: int) -> dict:
    """A float32 array of about ``n_bytes`` and a small structured one (an odd size, to pad)."""
    rng = np.random.default_rng(7)
    structured = np.zeros(5, dtype=[("a", "<u4"), ("b", "<f4", (3,))])
    structured["a"] = np.arange(5)
    return {"big": rng.random(n_bytes // 4, dtype=np.float32), "odd": np.arange(3, dtype=np.int8),
            "rec": structured}


@pytest.fixture(scope="module")
def big():
    """A blob of ~5 MiB, the size of Sibenik's BVH entry."""
    return blob.pack(KIND, {"name": "big"}, _arrays(5 * 2**20))


def _old_format(data: bytes) -> bytes:
    """``data`` (a current blob) as rayfarm wrote it before: RFBLOB1, a 32-byte sha256
    tree digest ``sha256(sha256(seg0) + sha256(seg1) + ...)`` over 2 MiB segments."""
    body = data[len(blob.MAGIC) + blob.DIGEST_BYTES:]
    segments = [body[i:i + 2 * 2**20] for i in range(0, max(len(body), 1), 2 * 2**20)]
    digest = hashlib.sha256(b"".join(hashlib.sha256(s).digest() for s in segments)).digest()
    return b"RFBLOB1\n" + digest + body


def test_digest_is_xxh3_128_of_the_bytes():
    assert blob.digest(b"") == XXH3_128_EMPTY
    data = bytes(range(256)) * 4099
    assert blob.digest(data) == xxhash.xxh3_128(data).digest()
    assert blob.digest(memoryview(data)[17:]) == xxhash.xxh3_128(data[17:]).digest()
    assert len(blob.digest(data)) == blob.DIGEST_BYTES == 16


def test_layout_magic_digest_length_header_arrays(big):
    assert big.startswith(blob.MAGIC) and blob.MAGIC == b"RFBLOB2\n"
    stored = big[len(blob.MAGIC):len(blob.MAGIC) + blob.DIGEST_BYTES]
    assert stored == xxhash.xxh3_128(big[len(blob.MAGIC) + blob.DIGEST_BYTES:]).digest()
    (header_len,) = struct.unpack_from("<Q", big, blob.PREFIX_BYTES - 8)
    assert header_len % 8 == 0 and b'"kind": "test-kind"' in big[blob.PREFIX_BYTES:blob.PREFIX_BYTES + header_len]
    assert b"\x80\x04\x95" not in big[:blob.PREFIX_BYTES + header_len]  # no pickle protocol 4 frame


def test_round_trip_is_exact_and_zero_copy(big):
    meta, arrays = blob.unpack(big, KIND)
    want = _arrays(5 * 2**20)
    assert meta == {"name": "big"} and set(arrays) == set(want)
    for name, array in want.items():
        assert arrays[name].dtype == array.dtype and arrays[name].shape == array.shape
        assert arrays[name].tobytes() == array.tobytes()
        assert not arrays[name].flags.writeable  # a view into the blob's bytes
    start = np.frombuffer(big, np.uint8).ctypes.data + blob.PREFIX_BYTES
    assert all((a.ctypes.data - start) % 8 == 0 for a in arrays.values())  # 8-byte aligned in the blob


def _flip_positions(size: int) -> list:
    """Every field of the prefix, the header, and the first, middle and last byte of each MiB."""
    fields = [0, 7, len(blob.MAGIC), blob.PREFIX_BYTES - 9, blob.PREFIX_BYTES - 8, blob.PREFIX_BYTES - 1,
              blob.PREFIX_BYTES, blob.PREFIX_BYTES + 40]
    mib = [p for start in range(0, size, 2**20) for p in (start, start + 2**19, start + 2**20 - 1) if p < size]
    return sorted(set(fields + mib + [size - 1]))


def test_a_flipped_byte_anywhere_is_refused(big):
    data = bytearray(big)
    positions = _flip_positions(len(data))
    assert len(positions) > 20
    for pos in positions:
        for bit in (0x01, 0x80):
            data[pos] ^= bit
            with pytest.raises(CacheIntegrityError, match="digest mismatch|not a rayfarm blob"):
                blob.unpack(bytes(data), KIND, what="big")
            data[pos] ^= bit
    blob.unpack(bytes(data), KIND)  # restored: accepted again


@pytest.mark.parametrize("keep", [0, 1, 7, 8, blob.PREFIX_BYTES - 1, blob.PREFIX_BYTES, blob.PREFIX_BYTES + 1,
                                  2**20, 2 * 2**20, -4, -1])
def test_a_truncated_blob_is_refused(big, keep):
    with pytest.raises(CacheIntegrityError, match="big: (.* digest mismatch|not a rayfarm blob)"):
        blob.unpack(big[:keep], KIND, what="big")


def test_trailing_bytes_are_refused(big):
    with pytest.raises(CacheIntegrityError, match="digest mismatch"):
        blob.unpack(big + b"\0" * 8, KIND)


def test_a_blob_of_the_retired_format_is_refused_by_name(big):
    old = _old_format(big)
    with pytest.raises(CacheIntegrityError, match="big: blob format RFBLOB1 .*older rayfarm.*rebuild it"):
        blob.unpack(old, KIND, what="big")
    # ... and so is one whose old digest is garbage: the format decides, not the digest
    with pytest.raises(CacheIntegrityError, match="RFBLOB1"):
        blob.unpack(old[:8] + b"\0" * 32 + old[40:], KIND)


def test_other_kind_and_strangers_are_refused(big):
    with pytest.raises(CacheIntegrityError, match="kind 'test-kind', expected 'other'"):
        blob.unpack(big, "other")
    with pytest.raises(CacheIntegrityError, match="not a rayfarm blob"):
        blob.unpack(b"RFBLOB9\n" + big[8:], KIND)


def test_empty_arrays_round_trip():
    meta, arrays = blob.unpack(blob.pack(KIND, {}, {"none": np.zeros((0, 3), np.float32)}), KIND)
    assert meta == {} and arrays["none"].shape == (0, 3)
