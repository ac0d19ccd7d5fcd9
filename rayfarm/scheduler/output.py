"""Frame output: one finished frame written as EXR + PNG, safely, with :mod:`rayfarm.images`.

``write_frame(rgba, base, metadata)`` writes two files beside each other:

``base.exr``
    Linear RGBA as 32-bit float, ZIP-compressed (lossless). Every ``metadata`` entry
    becomes a string attribute ``rayfarm:<key>`` in the header (non-strings as JSON),
    which is where the render settings and timings go.
``base.png``
    8-bit sRGB (:func:`rayfarm.images.encode_srgb8`), alpha kept linear, with the same
    header attributes.

Both are written to hidden temp files in the target directory, flushed, read back and
compared with what was written, and only then renamed into place
(:func:`rayfarm.images.write_images`). A full disk, a read-only or unwritable directory
or a short read-back raises :class:`~rayfarm.errors.OutputError` and leaves neither a
temp file nor a partial ``.exr``/``.png``: older files of the frame stay as they were.
The scheduler records a frame as written only after this returns.

The image helpers that used to live here are re-exported from :mod:`rayfarm.images`.
"""

from pathlib import Path

from rayfarm.images import (
    EXR_COMPRESSION, METADATA_PREFIX, decode_srgb8, encode_srgb8, exr_image, metadata_attributes, png8_image,
    read_attributes, read_exr, read_png, srgb_png_image, write_images,
)

__all__ = [  # write_frame and write_png, and the image helpers callers import from here
    "EXR_COMPRESSION", "METADATA_PREFIX", "decode_srgb8", "encode_srgb8", "frame_paths", "metadata_attributes",
    "read_attributes", "read_exr", "read_png", "write_frame", "write_png",
]


def frame_paths(base_path) -> tuple:
    """(``base``.exr, ``base``.png) for a frame's base path (no extension)."""
    base = Path(base_path)
    return base.with_name(base.name + ".exr"), base.with_name(base.name + ".png")


def write_frame(rgba, base_path, metadata=None) -> list:
    """Write ``base_path``.exr (linear float32) and .png (sRGB 8-bit), verified; return both paths."""
    exr, png = frame_paths(base_path)
    metadata = metadata or {}
    return write_images([exr_image(rgba, exr, metadata), srgb_png_image(rgba, png, metadata)])


def write_png(rgba8, path, metadata=None) -> Path:
    """Write an 8-bit RGBA/RGB array as a PNG at ``path``, verified and atomic (contact sheets)."""
    return write_images([png8_image(rgba8, path, metadata)])[0]
