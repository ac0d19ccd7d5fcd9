"""Frame output: one finished frame written as EXR + PNG with OpenImageIO, atomically.

``write_frame(rgba, base, metadata)`` writes two files beside each other:

``base.exr``
    Linear RGBA as 32-bit float ("float", not half, so the file holds exactly the pixels
    the farm computed), ZIP-compressed (lossless). Every ``metadata`` entry becomes a
    string attribute ``rayfarm:<key>`` in the header (non-strings as JSON), which is
    where the render settings and timings go.
``base.png``
    8-bit sRGB: colour channels go through the exact sRGB transfer function (IEC
    61966-2-1: 12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055) after clamping to
    [0, 1]; alpha is kept, linear. Values round to the nearest code (floor(255 v + 0.5)),
    with no dithering; NaN becomes 0. Colour is written as given, never divided by alpha.

Both files are first written completely to hidden temp files in the target directory,
flushed to disk, and only then renamed into place with ``os.replace``. A crash or an
error therefore never leaves a half-written ``.exr`` or ``.png``, and a failure removes
its temp files. Parent directories are created.
"""

import json
import math
import os
import re
import uuid
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from rayfarm.errors import OutputError

EXR_COMPRESSION = "zip"
METADATA_PREFIX = "rayfarm:"
_METADATA_KEY = re.compile(r"^[A-Za-z0-9_.:-]+$")


def write_frame(rgba, base_path, metadata=None) -> list:
    """Write ``base_path``.exr (linear float32) and .png (sRGB 8-bit); return both paths."""
    rgba = _check_rgba(rgba)
    base = Path(base_path)
    attributes = metadata_attributes(metadata or {})
    exr, png = base.with_name(base.name + ".exr"), base.with_name(base.name + ".png")
    try:
        base.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the output directory {base.parent}: {exc}") from exc
    temps = []
    try:
        temps.append(_temp_path(exr))
        _write_image(temps[-1], rgba, oiio.FLOAT, attributes, {"compression": EXR_COMPRESSION})
        temps.append(_temp_path(png))
        _write_image(temps[-1], encode_srgb8(rgba), oiio.UINT8, attributes, {"oiio:UnassociatedAlpha": 1})
        for temp in temps:
            _fsync_file(temp)
        os.replace(temps[0], exr)
        os.replace(temps[1], png)
    except OSError as exc:
        raise OutputError(f"cannot write {base}.exr/.png: {exc}") from exc
    finally:
        for temp in temps:
            _remove_quietly(temp)
    _fsync_dir(base.parent)
    return [exr, png]


def write_png(rgba8, path, metadata=None) -> Path:
    """Write an 8-bit RGBA/RGB array as a PNG at ``path``, atomically (contact sheets)."""
    path = Path(path)
    array = np.ascontiguousarray(rgba8, dtype=np.uint8)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise ValueError(f"expected an (h, w, 3|4) uint8 array, got shape {array.shape}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the output directory {path.parent}: {exc}") from exc
    temp = _temp_path(path)
    try:
        _write_image(temp, array, oiio.UINT8, metadata_attributes(metadata or {}), {"oiio:UnassociatedAlpha": 1})
        _fsync_file(temp)
        os.replace(temp, path)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc}") from exc
    finally:
        _remove_quietly(temp)
    return path


def encode_srgb8(rgba) -> np.ndarray:
    """Linear float RGBA to 8-bit: exact sRGB curve on RGB, alpha linear; see module doc."""
    x = np.nan_to_num(np.asarray(rgba, dtype=np.float64), nan=0.0)
    x = np.clip(x, 0.0, 1.0)
    out = x.copy()
    rgb = x[..., :3]
    out[..., :3] = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1.0 / 2.4) - 0.055)
    return np.floor(out * 255.0 + 0.5).astype(np.uint8)


def decode_srgb8(codes) -> np.ndarray:
    """8-bit sRGB RGBA to linear float64 (the exact inverse curve; alpha linear)."""
    v = np.asarray(codes, dtype=np.float64) / 255.0
    out = v.copy()
    rgb = v[..., :3]
    out[..., :3] = np.where(rgb <= 0.04045, rgb / 12.92, np.power((rgb + 0.055) / 1.055, 2.4))
    return out


def metadata_attributes(metadata: dict) -> dict:
    """``rayfarm:<key>`` -> string for each entry; non-strings become JSON.

    A key that already starts with ``rayfarm:`` is used as it is (not prefixed twice).
    """
    attributes = {}
    for key, value in metadata.items():
        if not isinstance(key, str) or not _METADATA_KEY.match(key):
            raise ValueError(f"metadata key {key!r} must match {_METADATA_KEY.pattern}")
        text = value if isinstance(value, str) else json.dumps(_json_safe(value), sort_keys=True)
        name = key if key.startswith(METADATA_PREFIX) else METADATA_PREFIX + key
        attributes[name] = text
    return attributes


def read_exr(path) -> np.ndarray:
    """Pixels of an image file as float32 (h, w, channels), exactly as stored for float EXR."""
    return _read_image(path, oiio.FLOAT, np.float32)


def read_png(path) -> np.ndarray:
    """Pixels of an 8-bit PNG as uint8 (h, w, channels), alpha left unassociated."""
    return _read_image(path, oiio.UINT8, np.uint8)


def read_attributes(path) -> dict:
    """The ``rayfarm:*`` header attributes of an image file, prefix removed."""
    inp = _open_input(path)
    try:
        spec = inp.spec()
        return {
            p.name[len(METADATA_PREFIX):]: p.value
            for p in spec.extra_attribs
            if p.name.startswith(METADATA_PREFIX)
        }
    finally:
        inp.close()


# --------------------------------------------------------------------------- helpers


def _check_rgba(rgba) -> np.ndarray:
    """A C-contiguous float32 (h, w, 4) array, or ValueError."""
    array = np.asarray(rgba)
    if array.ndim != 3 or array.shape[2] != 4 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"expected an (h, w, 4) RGBA array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"expected float RGBA, got dtype {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float32)


def _json_safe(value):
    """Replace non-finite floats (not valid JSON) by strings, recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    if isinstance(value, Path):
        return str(value)
    return value


def _temp_path(final: Path) -> Path:
    """A hidden, unique temp name in the same directory, keeping the extension for OIIO.

    The stem is shortened so that the temp name stays within the 255-byte name limit
    whenever the final name does.
    """
    return final.with_name(f".{final.stem[:200]}.{uuid.uuid4().hex[:12]}.tmp{final.suffix}")


def _write_image(path: Path, pixels: np.ndarray, pixel_type, attributes: dict, extra: dict) -> None:
    """Write one image with OpenImageIO; any failure becomes an ``OutputError``."""
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, pixel_type)
    spec.channelnames = ("R", "G", "B", "A")[:c] if c in (3, 4) else spec.channelnames
    if c == 4:
        spec.alpha_channel = 3
    for name, value in {**extra, **attributes}.items():
        spec.attribute(name, value)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OutputError(f"OpenImageIO cannot write {path.suffix} files: {oiio.geterror()}")
    if not out.open(str(path), spec):
        raise OutputError(f"OpenImageIO could not open {path} for writing: {out.geterror()}")
    written = out.write_image(pixels)
    error = out.geterror() if not written else ""
    closed = out.close()  # always close, so the file handle is released before cleanup
    if not written:
        raise OutputError(f"OpenImageIO failed writing {path}: {error}")
    if not closed:
        raise OutputError(f"OpenImageIO failed closing {path}: {out.geterror()}")


def _open_input(path):
    """An ImageInput that reports PNG alpha unassociated (as stored), or ``OutputError``."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise OutputError(f"OpenImageIO cannot read {path}: {oiio.geterror()}")
    return inp


def _read_image(path, pixel_type, dtype) -> np.ndarray:
    """All pixels of ``path`` as ``dtype`` (h, w, channels)."""
    inp = _open_input(path)
    try:
        pixels = inp.read_image(pixel_type)
        if pixels is None:
            raise OutputError(f"OpenImageIO failed reading {path}: {inp.geterror()}")
        spec = inp.spec()
        return np.asarray(pixels, dtype=dtype).reshape(spec.height, spec.width, spec.nchannels)
    finally:
        inp.close()


def _fsync_file(path: Path) -> None:
    """Flush a written file to disk, so the rename never exposes an empty file after a crash."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(directory: Path) -> None:
    """Persist the renames in ``directory`` (best effort: not every filesystem allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove_quietly(path: Path) -> None:
    """Delete a temp file if it is still there."""
    try:
        os.unlink(path)
    except OSError:  # already gone, or never creatable: the original error matters
        pass
