"""Writing one still image for ``rayfarm render-still``: EXR (linear float) or PNG (sRGB).

The farm writes frames with :func:`rayfarm.scheduler.output.write_frame` (EXR and
PNG together); a still names one file, so this writes just that one, atomically
(temporary file, then rename), with the same sRGB encoding for PNG.
"""

import os
from pathlib import Path

import numpy as np

from rayfarm.errors import JobSpecError, OutputError

SUFFIXES = (".exr", ".png")


def check_output_path(path) -> Path:
    """The output path, if its suffix is one we write; else a JobSpecError."""
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise JobSpecError(f"output {path} must end in .exr or .png")
    return path


def write_still(rgba, path) -> Path:
    """Write float32 RGBA (H, W, 4) to ``path`` (.exr float, .png 8-bit sRGB) atomically."""
    import OpenImageIO as oiio

    from rayfarm.scheduler.output import encode_srgb8

    path = check_output_path(path)
    rgba = np.ascontiguousarray(rgba, dtype=np.float32)
    if path.suffix.lower() == ".png":
        pixels, pixel_type = encode_srgb8(rgba), oiio.UINT8
    else:
        pixels, pixel_type = rgba, oiio.FLOAT
    temp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        out = oiio.ImageOutput.create(str(temp))
        if out is None:
            raise OutputError(f"OpenImageIO cannot write {path.suffix} files: {oiio.geterror()}")
        spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], pixel_type)
        if not out.open(str(temp), spec) or not out.write_image(pixels):
            raise OutputError(f"cannot write {path}: {out.geterror()}")
        out.close()
        os.replace(temp, path)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc}") from exc
    finally:
        if temp.exists():
            temp.unlink()
    return path
