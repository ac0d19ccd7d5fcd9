"""Contact sheet: every frame of a job as a thumbnail in one PNG grid.

Thumbnails are box-downscaled by an integer factor (the smallest that makes them at most
``thumb_width`` wide; a remainder of fewer than ``factor`` pixels at the right/bottom
edge is cropped). The averaging happens in linear light: PNG codes are decoded with the
exact sRGB curve, each factor x factor block is averaged in float64, and the mean is
encoded back, so a fine checkerboard shrinks to its true mid-grey, not a too-dark one.
The sheet is opaque RGB: alpha is ignored, so a frame's background pixels (alpha 0 by
default) show their RGB, the job's background colour, as they did when alpha was 1. Frames fill the grid row by row, with
``gap`` pixels of ``background`` around every cell, and the sheet is written atomically.
"""

import math
from pathlib import Path

import numpy as np

from rayfarm.scheduler.output import decode_srgb8, encode_srgb8, read_png, write_png

DEFAULT_COLUMNS = 8
DEFAULT_THUMB_WIDTH = 160
DEFAULT_GAP = 4
DEFAULT_BACKGROUND = (24, 24, 24)  # 8-bit sRGB codes
CONTACT_SHEET_NAME = "{name}_contact_sheet.png"


def contact_sheet_path(job) -> Path:
    """Where a job's contact sheet goes: beside its first frame's files."""
    return job.output_base(job.frames[0]).parent / CONTACT_SHEET_NAME.format(name=job.name)


def write_job_contact_sheet(job, outputs) -> Path:
    """The contact sheet of a finished job from its written files (the ``.png`` ones, by frame).

    ``outputs`` is what the frame writers returned (paths or strings, any order). Returns
    the sheet's path, or None when no PNG was written.
    """
    order = {str(job.output_base(f)) + ".png": i for i, f in enumerate(job.frames)}
    pngs = [Path(p) for p in outputs if str(p).endswith(".png")]
    pngs.sort(key=lambda p: (order.get(str(p.resolve()), len(order)), str(p)))  # by frame, not by name
    if not pngs:
        return None
    return write_contact_sheet(pngs, contact_sheet_path(job))


def write_contact_sheet(
    frame_pngs,
    out_path,
    columns=DEFAULT_COLUMNS,
    thumb_width=DEFAULT_THUMB_WIDTH,
    gap=DEFAULT_GAP,
    background=DEFAULT_BACKGROUND,
) -> Path:
    """Write a grid of downscaled ``frame_pngs`` (same size, in order) to ``out_path``."""
    paths = [Path(p) for p in frame_pngs]
    if not paths:
        raise ValueError("a contact sheet needs at least one frame")
    if columns < 1 or thumb_width < 1 or gap < 0:
        raise ValueError("columns and thumb_width must be >= 1 and gap >= 0")
    frames = [read_png(p)[..., :3] for p in paths]
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"frames differ in size: {sorted(shapes)}")
    height, width, _ = frames[0].shape
    factor = max(1, math.ceil(width / thumb_width))
    thumbs = [encode_srgb8(box_downscale(decode_srgb8(f), factor)) for f in frames]
    sheet = tile_grid(thumbs, columns, gap, background)
    return write_png(sheet, out_path)


def box_downscale(image, factor: int) -> np.ndarray:
    """float64 mean of each factor x factor block of an (h, w, c) image; edges cropped."""
    image = np.asarray(image, dtype=np.float64)
    h, w, c = image.shape
    th, tw = h // factor, w // factor
    if th < 1 or tw < 1:
        raise ValueError(f"a {w}x{h} image is smaller than the downscale factor {factor}")
    blocks = image[: th * factor, : tw * factor].reshape(th, factor, tw, factor, c)
    return blocks.mean(axis=(1, 3))


def tile_grid(thumbs, columns: int, gap: int, background) -> np.ndarray:
    """Place equal-size uint8 thumbnails row by row on a background-coloured canvas."""
    th, tw, c = thumbs[0].shape
    cols = min(columns, len(thumbs))
    rows = math.ceil(len(thumbs) / cols)
    sheet = np.empty((rows * th + (rows + 1) * gap, cols * tw + (cols + 1) * gap, c), dtype=np.uint8)
    sheet[...] = np.asarray(background, dtype=np.uint8)[:c]
    for i, thumb in enumerate(thumbs):
        r, col = divmod(i, cols)
        y, x = gap + r * (th + gap), gap + col * (tw + gap)
        sheet[y : y + th, x : x + tw] = thumb
    return sheet
