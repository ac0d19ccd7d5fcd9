"""Writing one still image for ``rayfarm render-still``: EXR (linear float) or PNG (sRGB).

A still names one file, so this writes just that one, with the farm's image writer
(:func:`rayfarm.images.write_images`: temp file, fsync, read back and compared, then
rename), the same float EXR and the same sRGB encoding for PNG as the farm's frames.
"""

from pathlib import Path

from rayfarm.errors import JobSpecError

SUFFIXES = (".exr", ".png")


def check_output_path(path) -> Path:
    """The output path, if its suffix is one we write; else a JobSpecError."""
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise JobSpecError(f"output {path} must end in .exr or .png")
    return path


def write_still(rgba, path, metadata=None) -> Path:
    """Write float32 RGBA (H, W, 4) to ``path`` (.exr float, .png 8-bit sRGB), verified;
    ``metadata`` becomes ``rayfarm:<key>`` header attributes."""
    from rayfarm import images  # OpenImageIO is heavy: loaded only when writing

    path = check_output_path(path)
    build = images.srgb_png_image if path.suffix.lower() == ".png" else images.exr_image
    return images.write_images([build(rgba, path, metadata)])[0]
