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
