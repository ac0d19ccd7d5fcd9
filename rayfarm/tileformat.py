"""The tile result blob: one finished tile as it travels through Redis.

Layout (the one definition): ``MAGIC`` (4 bytes), a little-endian uint32 header
length, a JSON header ``{"v", "h", "w", "channels", "names", "dtype", "sha256",
"stats"}``, then the zlib-compressed float32 pixels, row-major ``(h, w, channels)``.

The pixels are the tile *after* downsampling (output resolution; each channel by its
rule, :func:`rayfarm.passes.downsample`). ``names`` are the channels' names
(:func:`rayfarm.passes.channel_names`): ``R G B A``; ``error`` for a tile rendered to
an error target (:mod:`rayfarm.kernels.adaptive`), each pixel's standard error
estimate; then the AOV passes' channels (``Z``, ``N.X`` ...). A header without
``names`` (an older worker's) holds RGBA, or RGBA and the error with 5 channels. Tile
edges fall on output pixels, so downsampling per tile gives the same floats as
downsampling the whole frame, and it sends k^2 times fewer bytes. The raw size is
capped (:data:`MAX_RAW_BYTES`) and decompression never inflates past it.

Every value is finite, except +inf in the channels whose misses are +inf (``Z``,
:data:`rayfarm.passes.INF_ALLOWED`): AO and albedo are in [0, 1], so a NaN or Inf is
a broken device or a bad tree, never an image. :func:`encode_tile` refuses such a tile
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

from rayfarm import passes
from rayfarm.errors import CacheIntegrityError

MAGIC = b"RFT1"
VERSION = 1
CHANNELS = 4  # RGBA
ERROR_CHANNELS = 5  # RGBA + the per-pixel standard error of an error-target render
DTYPE = "<f4"
MAX_CHANNELS = passes.MAX_CHANNELS  # RGBA, the error and every pass
MAX_NAME_CHARS = 32  # a channel name in a header
# 2048 x 2048 x MAX_CHANNELS float32 (272 MiB): the job spec caps a tile at 2048^2
# subpixels, so no valid job's downsampled tile is larger; anything bigger is refused,
# never inflated.
MAX_RAW_BYTES = 2048 * 2048 * MAX_CHANNELS * 4
ZLIB_LEVEL = 1  # float noise barely compresses; level 1 is ~5x faster than 6 for ~the same size


def channels_for(target_error, pass_names=()) -> int:
    """Channels of a tile rendered with ``target_error`` and the AOV passes ``pass_names``:
    RGBA, the per-pixel error estimate when rendering to a target, then the passes'
    channels (one rule for the renderer, worker and assembler)."""
    return len(passes.channel_names(pass_names, target_error))


def default_names(channels: int) -> tuple:
    """The channel names of a header without ``names``: RGBA, or RGBA and the error."""
    return passes.channel_names((), 1.0 if channels == ERROR_CHANNELS else 0.0)


class NonFiniteTileError(ValueError):
    """A rendered tile holds NaN or Inf pixels: the tile failed, it is not stored."""


def non_finite_summary(pixels: np.ndarray, names=None):
    """None if every value is one its channel may hold (finite; +inf in ``Z``), else
    ``"N of M pixels ... first at (row, col)"``."""
    bad = passes.bad_values(pixels, names)
    if not bad.any():
        return None
    row, col = np.unravel_index(int(np.argmax(bad)), bad.shape)
    return f"{int(bad.sum())} of {bad.size} pixels are NaN or Inf, the first at (row {row}, col {col})"


def encode_tile(rgba: np.ndarray, stats: dict, names=None) -> bytes:
    """The blob for one downsampled tile (float32 ``(h, w, C)``) whose channels are
    ``names`` (default: RGBA, or RGBA and the error channel with 5) and its stats.

    Raises :class:`NonFiniteTileError` when a pixel is NaN or Inf (+inf only in ``Z``).
    """
    names = tuple(names) if names is not None else default_names(rgba.shape[-1]) if rgba.ndim == 3 else ()
    if rgba.ndim != 3 or rgba.shape[2] != len(names) or not CHANNELS <= len(names) <= MAX_CHANNELS:
        raise ValueError(f"tile must be (h, w, C) with the channels {' '.join(names) or 'R G B A'}, got {rgba.shape}")
    pixels = np.ascontiguousarray(rgba, dtype=DTYPE)
    problem = non_finite_summary(pixels, names)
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
        "names": list(names),
        "dtype": DTYPE,
        "sha256": hashlib.sha256(raw).hexdigest(),
        "stats": stats,
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zlib.compress(raw, ZLIB_LEVEL)


def _read_header(blob: bytes):
    """(header, header length) of a tile blob, its sizes checked before any arithmetic.

    The header is only as trustworthy as whoever wrote the Redis key: ``h`` and ``w``
    must be positive integers and ``channels`` 4 to MAX_CHANNELS (a string ``h`` once
    made ``h * w * 4`` a gigabyte string), ``names`` (when there) that many short
    strings, ``sha256`` a string, and a header nested past the JSON parser's recursion
    limit is unreadable, not a crash. Returns the header with ``names`` filled in.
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
    if not CHANNELS <= header["channels"] <= MAX_CHANNELS:
        raise CacheIntegrityError(f"tile result has {header['channels']!r} channels, "
                                  f"not {CHANNELS} to {MAX_CHANNELS}")
    header["names"] = _header_names(header)
    if not isinstance(header.get("sha256"), str):
        raise CacheIntegrityError("tile result header has no sha256")
    return header, head_len


def _header_names(header: dict) -> list:
    """The header's channel names, checked: one short string per channel, each once."""
    names = header.get("names")
    if names is None:
        return list(default_names(header["channels"]))
    if (not isinstance(names, list) or len(names) != header["channels"]
            or not all(isinstance(n, str) and 0 < len(n) <= MAX_NAME_CHARS for n in names)
            or len(set(names)) != len(names)):
        raise CacheIntegrityError(f"tile result header: names = {str(names)[:80]} are not "
                                  f"{header['channels']} distinct channel names")
    return names


def decode_tile(blob: bytes):
    """(float32 ``(h, w, C)``, header) from a blob; CacheIntegrityError if it is damaged
    or holds a NaN or Inf pixel (+inf only in ``Z``). ``header["names"]`` are the channels.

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
    problem = non_finite_summary(pixels, header["names"])
    if problem is not None:
        raise CacheIntegrityError(f"tile result rejected: {problem}")
    return pixels.astype(np.float32, copy=False), header
