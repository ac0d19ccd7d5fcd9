"""Frame output: one finished frame written as EXR + PNG, safely, with :mod:`rayfarm.images`.

``write_frame(rgba, base, metadata, output)`` writes two files beside each other:

``base.exr``
    Linear RGBA, ZIP-compressed (lossless): 32-bit float, or half with the job's
    ``[output] exr = "half"`` (finite values beyond +-65504 clamped, with a warning and
    ``rayfarm:half_clamped`` in the header). Tagged Rec.709 primaries, D65 white
    (``chromaticities``) and ``oiio:ColorSpace`` ``lin_rec709_scene``. Every ``metadata``
    entry becomes a string attribute ``rayfarm:<key>`` in the header (non-strings as
    JSON): the keys of :mod:`rayfarm.metadata`, the render settings and timings.
``base.png``
    8-bit sRGB (:func:`rayfarm.images.png_codes`: unpremultiplied, as PNG's alpha is), alpha linear,
    ``oiio:ColorSpace`` ``srgb_rec709_scene``, with the same ``rayfarm:*`` attributes.

Existing files are not replaced unless ``output["overwrite"]``: :func:`refuse_existing_frames`
refuses a job whose frames exist before anything is rendered, and at write time a file
that appeared meanwhile is never clobbered (:func:`rayfarm.images.write_images`), an
:class:`~rayfarm.errors.OutputError` naming it either way.

Both are written to hidden temp files in the target directory, flushed, read back and
compared with what was written, and only then renamed into place
(:func:`rayfarm.images.write_images`). A full disk, a read-only or unwritable directory
or a short read-back raises :class:`~rayfarm.errors.OutputError` and leaves neither a
temp file nor a partial ``.exr``/``.png``: older files of the frame stay as they were.
The scheduler records a frame as written only after this returns.

The image helpers that used to live here are re-exported from :mod:`rayfarm.images`.
"""

import logging
from pathlib import Path

from rayfarm.errors import OutputError
from rayfarm.images import (
    DEFAULT_EXR, EXR_COMPRESSION, METADATA_PREFIX, RGBA, decode_srgb8, encode_srgb8, exr_image, metadata_attributes,
    png8_image, read_attributes, read_exr, read_png, refuse_existing, srgb_png_image, write_images,
)

log = logging.getLogger("rayfarm.scheduler.output")

# How a user lets a job replace existing frames (the flag of render and submit, or the spec).
JOB_OVERWRITE = "--overwrite (or set [output] overwrite = true)"

__all__ = [  # write_frame and write_png, and the image helpers callers import from here
    "EXR_COMPRESSION", "METADATA_PREFIX", "decode_srgb8", "encode_srgb8", "existing_frames", "frame_paths",
    "frame_written_by", "metadata_attributes", "read_attributes", "read_exr", "read_png", "refuse_existing_frames",
    "write_frame", "write_png",
]


def frame_paths(base_path) -> tuple:
    """(``base``.exr, ``base``.png) for a frame's base path (no extension)."""
    base = Path(base_path)
    return base.with_name(base.name + ".exr"), base.with_name(base.name + ".png")


def write_frame(rgba, base_path, metadata=None, output=None) -> list:
    """Write ``base_path``.exr (linear float32 or half) and .png (sRGB 8-bit), verified;
    return both paths. ``output`` holds the job's ``[output]`` options (``exr``,
    ``overwrite``; defaults float and no overwrite) and ``channels``, the names of
    ``rgba``'s channels (default R G B A; with AOV passes, :func:`rayfarm.passes.file_channels`):
    the EXR holds them all, the PNG the beauty RGBA only. An existing file is an OutputError."""
    exr, png = frame_paths(base_path)
    metadata = metadata or {}
    output = output or {}
    channels = tuple(output.get("channels") or RGBA)
    images = [exr_image(rgba, exr, metadata, channels=channels, exr=output.get("exr", DEFAULT_EXR)),
              srgb_png_image(rgba[..., :4], png, metadata)]
    if not output.get("overwrite"):
        refuse_existing([exr, png], JOB_OVERWRITE)
    return write_images(images, overwrite=bool(output.get("overwrite")))


def existing_frames(job) -> list:
    """The files of ``job``'s frames (EXR and PNG, under its output root) that exist."""
    paths = [path for frame in job.frames for path in frame_paths(job.output_base(frame))]
    return [path for path in paths if path.exists() or path.is_symlink()]


def refuse_existing_frames(job) -> None:
    """OutputError naming the job's frame files that exist, unless it may overwrite them."""
    if not job.output_options["overwrite"]:
        refuse_existing(existing_frames(job), JOB_OVERWRITE)


def frame_written_by(base_path, job_id: str) -> bool:
    """Whether the frame's files at ``base_path`` that exist (at least one) were all
    written by ``job_id`` (their ``rayfarm:job``); False for a file that cannot be read."""
    existing = [path for path in frame_paths(base_path) if path.exists()]
    try:
        return bool(existing) and all(read_attributes(path).get("job") == job_id for path in existing)
    except OutputError as exc:
        log.warning("cannot tell who wrote %s: %s", base_path, exc)
        return False


def write_png(rgba8, path, metadata=None) -> Path:
    """Write an 8-bit RGBA/RGB array as a PNG at ``path``, verified and atomic (contact
    sheets: remade from the frames on every render, so an older sheet is replaced)."""
    return write_images([png8_image(rgba8, path, metadata)], overwrite=True)[0]
