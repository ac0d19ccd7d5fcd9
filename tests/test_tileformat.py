"""The tile result blob (rayfarm.tileformat): exact round trip, and no NaN or Inf pixel
is ever stored or assembled."""

import hashlib
import json
import struct
import zlib

import numpy as np
import pytest

from rayfarm.errors import CacheIntegrityError
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.tileformat import DTYPE, MAGIC, NonFiniteTileError, decode_tile, encode_tile

BAD_VALUES = [np.nan, np.inf, -np.inf]


def tile(h=6, w=5, seed=1):
    return np.random.default_rng(seed).random((h, w, 4), dtype=np.float32)


def raw_blob(pixels: np.ndarray, stats=None) -> bytes:
    """A blob written the way encode_tile writes one, without its checks (a forger's,
    or an older worker's): the header's hash matches the pixels."""
    raw = np.ascontiguousarray(pixels, dtype=DTYPE).tobytes()
    header = {"v": 1, "h": pixels.shape[0], "w": pixels.shape[1], "channels": 4, "dtype": DTYPE,
              "sha256": hashlib.sha256(raw).hexdigest(), "stats": stats or {}}
    head = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zlib.compress(raw, 1)


@pytest.mark.parametrize("value", BAD_VALUES)
@pytest.mark.parametrize("channel", [0, 3])
def test_encode_refuses_a_non_finite_pixel(value, channel):
    rgba = tile()
    back, header = decode_tile(encode_tile(rgba, {"rays": 7}))  # a finite tile round-trips exactly
    assert np.array_equal(back, rgba) and back.dtype == np.float32 and header["stats"] == {"rays": 7}
    rgba[4, 2, channel] = value
    rgba[5, 1, 1] = value
    with pytest.raises(NonFiniteTileError, match=r"2 of 30 pixels are NaN or Inf, the first at \(row 4, col 2\)"):
        encode_tile(rgba, {})


def test_a_non_finite_tile_is_a_tile_failure_for_the_worker():
    """A ValueError: the failure policy counts it against the tile (retried, then dead-lettered)."""
    from rayfarm.failure import TILE, classify

    rgba = tile()
    rgba[0, 0, 0] = np.nan
    with pytest.raises(ValueError) as caught:
        encode_tile(rgba, {})
    assert classify(caught.value) == TILE


@pytest.mark.parametrize("value", BAD_VALUES)
def test_decode_refuses_a_stored_non_finite_pixel(value):
    rgba = tile()
    rgba[1, 3, 2] = value
    blob = raw_blob(rgba)
    with pytest.raises(CacheIntegrityError, match=r"1 of 30 pixels are NaN or Inf, the first at \(row 1, col 3\)"):
        decode_tile(blob)
    assert decode_tile(raw_blob(tile()))[0].shape == (6, 5, 4)  # the same writer, finite: accepted


def test_a_stored_non_finite_tile_is_never_assembled():
    """The scheduler treats it as damaged (rendered again), the frame keeps its zeros there."""
    from rayfarm.scheduler.service import assemble_frame

    settings = RenderSettings(width=10, height=6, supersampling=1, tile=5)
    tiles = [Tile(0, 0, 5, 6), Tile(5, 0, 5, 6)]
    bad = tile(seed=2)
    bad[2, 2, 0] = np.inf
    frame, _, damaged = assemble_frame(settings, tiles, [encode_tile(tile(), {}), raw_blob(bad)])
    assert damaged == [1]
    assert np.isfinite(frame).all() and not frame[:, 5:].any()


# --------------------------------------------------------------------------- AOV channels

PASS_NAMES = ("R", "G", "B", "A", "error", "Z", "N.X", "N.Y", "N.Z", "instance")


def pass_tile(h=3, w=4, seed=3):
    """A tile with an error channel and depth, normal and instance passes; Z is +inf
    (a miss) at (0, 0)."""
    pixels = np.random.default_rng(seed).random((h, w, len(PASS_NAMES)), dtype=np.float32)
    pixels[0, 0, 5] = np.inf
    return pixels


def test_a_tile_with_passes_round_trips_with_its_channel_names():
    pixels = pass_tile()
    back, header = decode_tile(encode_tile(pixels, {"rays": 1}, PASS_NAMES))
    assert header["names"] == list(PASS_NAMES) and header["channels"] == 10
    assert np.array_equal(back, pixels)  # +inf depth included


def test_an_older_header_without_names_is_rgba_or_rgba_and_the_error():
    assert decode_tile(raw_blob(tile()))[1]["names"] == ["R", "G", "B", "A"]


@pytest.mark.parametrize("channel, value", [(5, np.nan), (5, -np.inf), (9, np.inf), (3, np.inf)])
def test_only_depth_may_be_plus_infinity(channel, value):
    pixels = pass_tile()
    pixels[2, 1, channel] = value
    with pytest.raises(NonFiniteTileError, match=r"1 of 12 pixels are NaN or Inf, the first at \(row 2, col 1\)"):
        encode_tile(pixels, {}, PASS_NAMES)


def _named_blob(pixels, names) -> bytes:
    """A blob with a forged ``names`` header (hash matching the pixels)."""
    raw = np.ascontiguousarray(pixels, dtype=DTYPE).tobytes()
    header = {"v": 1, "h": pixels.shape[0], "w": pixels.shape[1], "channels": pixels.shape[2], "names": names,
              "dtype": DTYPE, "sha256": hashlib.sha256(raw).hexdigest(), "stats": {}}
    head = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zlib.compress(raw, 1)


@pytest.mark.parametrize("names", [["R", "G", "B"], ["R", "G", "B", "B"], ["R", "G", "B", 4], "RGBA",
                                   ["R", "G", "B", "x" * 33]])
def test_header_names_must_be_one_distinct_short_name_per_channel(names):
    with pytest.raises(CacheIntegrityError, match="names"):
        decode_tile(_named_blob(tile(), names))


def test_the_assembler_places_the_passes_and_refuses_a_tile_with_other_channels():
    from rayfarm.scheduler.service import assemble_frame

    settings = RenderSettings(width=8, height=3, supersampling=1, tile=4, target_error=0.05,
                              passes=("instance", "normal", "depth"))
    tiles = [Tile(0, 0, 4, 3), Tile(4, 0, 4, 3)]
    left, right = pass_tile(seed=1), pass_tile(seed=2)
    frame, totals, damaged = assemble_frame(settings, tiles, [encode_tile(left, {}, PASS_NAMES),
                                                              encode_tile(right, {}, PASS_NAMES)])
    assert damaged == [] and frame.shape == (3, 8, 9)  # RGBA and the passes; the error is not a frame channel
    keep = [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert np.array_equal(frame[:, :4], left[..., keep]) and np.array_equal(frame[:, 4:], right[..., keep])
    assert "error_rms" in totals
    other = ("R", "G", "B", "A", "error", "Z", "P.X", "P.Y", "P.Z", "instance")  # position, not normal
    _, _, damaged = assemble_frame(settings, tiles, [encode_tile(left, {}, PASS_NAMES),
                                                     encode_tile(right, {}, other)])
    assert damaged == [1]
