"""Writing one still image for ``rayfarm render-still``: EXR (linear float) or PNG (sRGB).

A still names one file, so this writes just that one, with the farm's image writer
(:func:`rayfarm.images.write_images`: temp file, fsync, read back and compared, then
rename), the same EXR (float or ``--exr half``, the same colour attributes) and the same
sRGB encoding for PNG as the farm's frames, with the same ``rayfarm:*`` header keys
(:mod:`rayfarm.metadata`). An existing file is refused (an
:class:`~rayfarm.errors.OutputError`) unless ``--overwrite``: checked before rendering
(:func:`check_output_free`) and again when the file is put in place.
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


def check_output_free(path, overwrite: bool) -> None:
    """An OutputError (exit 7) if ``path`` exists and ``overwrite`` is not given."""
    from rayfarm import images

    if not overwrite:
        images.refuse_existing([path])


def write_still(rgba, path, metadata=None, exr="float", overwrite=False, channels=None) -> Path:
    """Write float32 RGBA (H, W, 4) to ``path`` (.exr float or ``exr="half"``, .png 8-bit
    sRGB), verified; ``metadata`` becomes ``rayfarm:<key>`` header attributes. An
    existing file is an OutputError unless ``overwrite``. ``channels`` names the EXR's
    channels when ``rgba`` carries the AOV passes too (:func:`rayfarm.passes.file_channels`);
    a PNG holds the first four, RGBA."""
    from rayfarm import images  # OpenImageIO is heavy: loaded only when writing

    path = check_output_path(path)
    if path.suffix.lower() == ".png":
        image = images.srgb_png_image(rgba[..., :4], path, metadata)
    else:
        image = images.exr_image(rgba, path, metadata, channels=channels or images.RGBA, exr=exr)
    return images.write_images([image], overwrite=overwrite)[0]
