"""The tile result blob: one finished tile as it travels through Redis.

Layout (the one definition): ``MAGIC`` (4 bytes), a little-endian uint32 header
length, a JSON header ``{"v", "h", "w", "channels", "dtype", "sha256", "stats"}``,
then the zlib-compressed float32 pixels, row-major ``(h, w, 4)``.

The pixels are the tile *after* box-downsampling (output resolution). A tile
rendered to an error target (:mod:`rayfarm.kernels.adaptive`) carries a fifth
channel, each pixel's standard error estimate (``channels`` = 5). Tile edges
fall on output pixels, so downsampling per tile gives the same floats as
downsampling the whole frame, and it sends k^2 times fewer bytes. The raw size is
capped (:data:`MAX_RAW_BYTES`) and decompression never inflates past it.

Every pixel is finite: AO and albedo are in [0, 1], so a NaN or Inf is a broken
device or a bad tree, never an image. :func:`encode_tile` refuses such a tile
(:class:`NonFiniteTileError`, a failure of that tile, retried elsewhere) and
:func:`decode_tile` refuses a stored one (:class:`CacheIntegrityError`: the hash only
says the bytes are the ones written), so none is ever assembled into a frame.

A neutral module: workers encode tiles with it and the scheduler decodes them, so
neither imports the other.
"""

import hashlib
import json
import struct
import zlib

import numpy as np

from rayfarm.errors import CacheIntegrityError

MAGIC = b"RFT1"
VERSION = 1
CHANNELS = 4  # RGBA
ERROR_CHANNELS = 5  # RGBA + the per-pixel standard error of an error-target render
DTYPE = "<f4"
# 2048 x 2048 x 5 float32 (80 MiB): the job spec caps a tile at 2048^2 subpixels, so
# no valid job's downsampled tile is larger; anything bigger is refused, never inflated.
MAX_RAW_BYTES = 2048 * 2048 * ERROR_CHANNELS * 4
ZLIB_LEVEL = 1  # float noise barely compresses; level 1 is ~5x faster than 6 for ~the same size


def channels_for(target_error) -> int:
    """Channels of a tile rendered with ``target_error``: RGBA, plus the per-pixel error
    estimate when rendering to a target (one rule for the renderer, worker and assembler)."""
    return ERROR_CHANNELS if float(target_error or 0) > 0 else CHANNELS


class NonFiniteTileError(ValueError):
    """A rendered tile holds NaN or Inf pixels: the tile failed, it is not stored."""


def non_finite_summary(pixels: np.ndarray):
    """None if every value is finite, else ``"N of M pixels ... first at (row, col)"``."""
    finite = np.isfinite(pixels)
    if finite.all():
        return None
    bad = ~finite.all(axis=-1)
    row, col = np.unravel_index(int(np.argmax(bad)), bad.shape)
    return f"{int(bad.sum())} of {bad.size} pixels are NaN or Inf, the first at (row {row}, col {col})"


def encode_tile(rgba: np.ndarray, stats: dict) -> bytes:
    """The blob for one downsampled tile (float32 ``(h, w, 4)``, or ``(h, w, 5)`` with
    the error channel) and its stats.

    Raises :class:`NonFiniteTileError` when a pixel is NaN or Inf.
    """
    if rgba.ndim != 3 or rgba.shape[2] not in (CHANNELS, ERROR_CHANNELS):
        raise ValueError(f"tile must be (h, w, {CHANNELS}) or (h, w, {ERROR_CHANNELS}), got {rgba.shape}")
    pixels = np.ascontiguousarray(rgba, dtype=DTYPE)
    problem = non_finite_summary(pixels)
    if problem is not None:
        raise NonFiniteTileError(f"rendered tile rejected: {problem} (a device or BVH fault); not stored")
    raw = pixels.tobytes()
    if len(raw) > MAX_RAW_BYTES:
        raise ValueError(f"tile of {len(raw)} bytes exceeds the {MAX_RAW_BYTES}-byte cap")
    header = {
        "v": VERSION,
        "h": int(rgba.shape[0]),
        "w": int(rgba.shape[1]),
        "channels": int(rgba.shape[2]),
        "dtype": DTYPE,
        "sha256": hashlib.sha256(raw).hexdigest(),
        "stats": stats,
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zlib.compress(raw, ZLIB_LEVEL)


def _read_header(blob: bytes):
    """(header, header length) of a tile blob, its sizes checked before any arithmetic.

    The header is only as trustworthy as whoever wrote the Redis key: ``h`` and ``w``
    must be positive integers and ``channels`` 4 or 5 (a string ``h`` once made
    ``h * w * 4`` a gigabyte string), ``sha256`` a string, and a header nested past
    the JSON parser's recursion limit is unreadable, not a crash.
    """
    (head_len,) = struct.unpack("<I", blob[4:8])
    try:
        header = json.loads(blob[8 : 8 + head_len])
    except (ValueError, RecursionError) as exc:
        raise CacheIntegrityError(f"tile result header is unreadable: {str(exc)[:200]}") from None
    if not isinstance(header, dict):
        raise CacheIntegrityError(f"tile result header is a JSON {type(header).__name__}, not an object")
    for key in ("h", "w", "channels"):
        value = header.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise CacheIntegrityError(f"tile result header: {key} = {str(value)[:40]!r} is not a positive integer")
    if header["channels"] not in (CHANNELS, ERROR_CHANNELS):
        raise CacheIntegrityError(f"tile result has {header['channels']!r} channels, "
                                  f"not {CHANNELS} or {ERROR_CHANNELS}")
    if not isinstance(header.get("sha256"), str):
        raise CacheIntegrityError("tile result header has no sha256")
    return header, head_len


def decode_tile(blob: bytes):
    """(float32 ``(h, w, 4)``, header) from a blob; CacheIntegrityError if it is damaged
    or holds a NaN or Inf pixel.

    Any bytes at all give one of those two outcomes, never another exception (the
    header is checked field by field, :func:`_read_header`).
    """
    if blob is None or blob[:4] != MAGIC or len(blob) < 8:
        raise CacheIntegrityError("tile result is missing or not a rayfarm tile blob")
    header, head_len = _read_header(blob)
    expected = header["h"] * header["w"] * header["channels"] * 4
    if expected > MAX_RAW_BYTES:
        raise CacheIntegrityError(f"tile result claims {expected} bytes, over the cap")
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(blob[8 + head_len :], expected + 1)
    except zlib.error as exc:
        raise CacheIntegrityError(f"tile result does not decompress: {exc}") from exc
    if len(raw) != expected or hashlib.sha256(raw).hexdigest() != header["sha256"]:
        raise CacheIntegrityError("tile result failed its hash check")
    pixels = np.frombuffer(raw, dtype=DTYPE).reshape(header["h"], header["w"], header["channels"])
    problem = non_finite_summary(pixels)
    if problem is not None:
        raise CacheIntegrityError(f"tile result rejected: {problem}")
    return pixels.astype(np.float32, copy=False), header
