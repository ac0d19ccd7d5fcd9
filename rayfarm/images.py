"""Image files with OpenImageIO: EXR (linear float or half) and PNG (sRGB 8-bit), written safely.

Neutral: the scheduler's frames (:func:`rayfarm.scheduler.output.write_frame`),
``render-still`` (:mod:`rayfarm.kernels.stillio`) and contact sheets all write through
:func:`write_images`; nothing here imports the scheduler, workers or kernels.

Formats
    ``.exr``: 32-bit float by default (so the file holds exactly the pixels computed),
    or half (``exr="half"``: :func:`to_half` rounds to nearest and clamps finite values
    beyond +-65504 rather than letting them become inf), ZIP-compressed (lossless).
    Channels R, G, B, A, or any named channels (:func:`exr_image`: ``Z``, ``N.X``,
    ``albedo.R`` ...; readers list them in their own order, so match them by name).
    Tagged with the Rec.709 primaries and D65 white (``chromaticities``) and
    ``oiio:ColorSpace`` = ``lin_rec709_scene`` (OpenImageIO 3's name for linear
    Rec.709, the Color Interop Forum id, which it also stores as ``colorInteropID``).
    ``.png``: 8-bit codes, tagged ``oiio:ColorSpace`` = ``srgb_rec709_scene`` and
    flagged unassociated, as PNG's alpha is: a frame's PNG (:func:`png_codes`) holds the
    EXR's premultiplied colour divided by alpha where 0 < alpha < 1 (a silhouette's edge
    pixels), so a viewer blending the PNG over anything shows no dark fringe; pixels
    with alpha 0 keep the background colour as it is.
    :func:`encode_srgb8` makes the codes from linear float: the
    exact sRGB transfer function (IEC 61966-2-1: 12.92 x below 0.0031308, else
    1.055 x^(1/2.4) - 0.055) after clamping to [0, 1], alpha kept linear, rounded to the
    nearest code (floor(255 v + 0.5)), no dithering, NaN as 0.
    Header attributes ``rayfarm:<key>`` carry metadata as strings (non-strings as JSON).

Safe writes (:func:`write_images`), for each file:

1. write it completely to a hidden temporary file in the target directory, so the
   final rename never crosses a filesystem;
2. flush it to disk (``fsync``);
3. open the temporary file again with OpenImageIO and read it back: width, height,
   channels (by name) and pixel type must match, and every pixel must equal what was
   written (EXR bit for bit, float or half, so half is compared with the half-rounded
   pixels; PNG code for code). A full disk shows up here even when the format library
   reported success (a truncated PNG, a short EXR);
4. only when every file of the call passed, move each onto its final name and ``fsync``
   the directory. With ``overwrite`` that is ``os.replace`` (atomic, replaces an older
   file). Without it (the default), a final name that exists is refused before anything
   is written (:func:`refuse_existing`), and the move is ``os.link`` then removing the
   temp name, which fails rather than clobber a file that appeared meanwhile; the files
   this call had already placed are then removed again, so it is still all or none.

Memory: a frame is never copied whole. The sRGB encode and the read-back run in strips
of rows (:data:`STRIP_VALUES` values each), so writing an (h, w, 4) float32 frame takes
the frame itself, its 8-bit codes (a quarter of it) and a few strips: the scheduler
writing a 16384 x 16384 frame (4 GiB) peaks at 5.1 GiB (bench/extremes/size.py). Done
whole, the float64 encode temporaries and the full read-back took ~9x the frame. A half
EXR adds its float16 copy (half the frame), made in strips too.

Any failure — an OpenImageIO error, an ``OSError`` (ENOSPC, EROFS, EACCES, ...), a short
or differing read-back — raises :class:`~rayfarm.errors.OutputError` naming the file
and the cause (the ``OSError``, when there is one, is its ``__cause__``), removes every
temporary file, and leaves the final names as they were: an older complete file stays,
and no partial file ever appears. A process killed mid-write leaves at most a hidden
``.<name>.<random>.tmp.<ext>`` file, never a final one.
"""

import errno
import json
import logging
import math
import os
import re
import uuid
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from rayfarm.errors import OutputError

log = logging.getLogger("rayfarm.images")

EXR_COMPRESSION = "zip"
# Values (pixels x channels) per strip of the sRGB encode and of the read-back: 16 MiB of
# float64 temporaries, or 8 MiB of float32, whatever the frame size.
STRIP_VALUES = 1 << 21
METADATA_PREFIX = "rayfarm:"
_METADATA_KEY = re.compile(r"^[A-Za-z0-9_.:-]+$")

RGBA = ("R", "G", "B", "A")
EXR_PRECISIONS = ("float", "half")  # [output].exr and --exr; "float" is the default
DEFAULT_EXR = "float"
HALF_MAX = float(np.finfo(np.float16).max)  # 65504: the largest finite half
# Rec.709 (= sRGB) primaries and the D65 white point as CIE xy, in the order of the EXR
# ``chromaticities`` attribute: red x, y, green x, y, blue x, y, white x, y.
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
# OpenImageIO 3 names colour spaces by their Color Interop Forum ids (it reads any PNG
# as "srgb_rec709_scene"; for EXR it stores the id as the colorInteropID attribute too).
EXR_COLORSPACE = "lin_rec709_scene"
PNG_COLORSPACE = "srgb_rec709_scene"

# The numpy dtype of Image.pixels -> the pixel type stored in the file.
PIXEL_TYPES = {np.dtype(np.float32): oiio.FLOAT, np.dtype(np.float16): oiio.HALF, np.dtype(np.uint8): oiio.UINT8}
# Per file suffix: the pixel dtypes it may hold, and the attributes every such file gets.
FORMATS = {
    ".exr": ((np.dtype(np.float32), np.dtype(np.float16)),
             {"compression": EXR_COMPRESSION, "chromaticities": REC709_CHROMATICITIES,
              "oiio:ColorSpace": EXR_COLORSPACE}),
    ".png": ((np.dtype(np.uint8),), {"oiio:UnassociatedAlpha": 1, "oiio:ColorSpace": PNG_COLORSPACE}),
}


@dataclass(frozen=True)
class Image:
    """One file to write: its final path, the exact pixels it must hold, its header.

    ``pixels`` is (h, w, channels) in the file's own type: float32 or float16 for
    ``.exr``, uint8 for ``.png`` (already encoded). ``attributes`` are full header
    names -> values. ``channels`` names the channels in ``pixels``' order; empty means
    R, G, B(, A) for 3 or 4 channels, OpenImageIO's default names otherwise.
    """

    path: Path
    pixels: np.ndarray
    attributes: dict
    channels: tuple = ()


# --------------------------------------------------------------------------- building images


def exr_image(pixels, path, metadata=None, channels=RGBA, exr=DEFAULT_EXR) -> Image:
    """An EXR of linear float channels (h, w, len(channels)), stored as float32 or half.

    ``channels`` names the last axis in order: ``R, G, B, A``, or any names, e.g. ``Z``,
    ``N.X``, ``albedo.R`` (an ``A`` is the alpha channel, a ``Z`` the depth). Readers may
    list them in another order (OpenEXR stores channels sorted by name; OpenImageIO
    reads R, G, B, A first): read them by name (:func:`read_channels`).
    ``exr="half"`` stores float16 (:func:`to_half`: finite values beyond +-65504 are
    clamped, with a warning and ``rayfarm:half_clamped`` in the header).
    """
    path = Path(path)
    names = check_channel_names(channels)
    array = check_channels(pixels, len(names))
    attributes = metadata_attributes(metadata or {})
    if exr not in EXR_PRECISIONS:
        raise ValueError(f"exr must be one of {', '.join(EXR_PRECISIONS)}, not {exr!r}")
    if exr == "half":
        array, clamped = to_half(array)
        if clamped:
            log.warning("%s: %d value(s) beyond half's range clamped to +-%g", path, clamped, HALF_MAX)
            attributes[METADATA_PREFIX + "half_clamped"] = str(clamped)
    return Image(path, array, attributes, names)


def srgb_png_image(rgba, path, metadata=None) -> Image:
    """A PNG of linear premultiplied float RGBA (h, w, 4), as :func:`png_codes`."""
    return Image(Path(path), png_codes(check_rgba(rgba)), metadata_attributes(metadata or {}))


def png_codes(rgba) -> np.ndarray:
    """A frame's PNG codes: colour unpremultiplied (:func:`unpremultiply`), then
    :func:`encode_srgb8`; in strips of rows like the encode."""
    x = np.asarray(rgba)
    out = np.empty(x.shape, dtype=np.uint8)
    rows = strip_rows(x.shape)
    for y0 in range(0, x.shape[0], rows):
        out[y0 : y0 + rows] = encode_srgb8(unpremultiply(x[y0 : y0 + rows]))
    return out


def unpremultiply(rgba) -> np.ndarray:
    """Colour divided by alpha where 0 < alpha < 1 (a float32 copy); elsewhere as given."""
    x = np.array(rgba, dtype=np.float32)
    alpha = x[..., 3:4]
    partial = (alpha > 0.0) & (alpha < 1.0)
    with np.errstate(over="ignore"):  # colour over a tiny alpha: inf, which the encode clamps to 1
        np.divide(x[..., :3], alpha, out=x[..., :3], where=partial)
    return x


def png8_image(codes, path, metadata=None) -> Image:
    """A PNG of 8-bit codes (h, w, 3|4), written as they are (contact sheets)."""
    array = np.ascontiguousarray(codes, dtype=np.uint8)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise ValueError(f"expected an (h, w, 3|4) uint8 array, got shape {array.shape}")
    return Image(Path(path), array, metadata_attributes(metadata or {}))


def check_rgba(rgba) -> np.ndarray:
    """A C-contiguous float32 (h, w, 4) array, or ValueError."""
    return check_channels(rgba, 4)


def check_channels(pixels, n: int) -> np.ndarray:
    """A C-contiguous float32 (h, w, n) array, or ValueError."""
    array = np.asarray(pixels)
    if array.ndim != 3 or array.shape[2] != n or array.shape[0] < 1 or array.shape[1] < 1:
        what = "RGBA " if n == 4 else ""
        raise ValueError(f"expected an (h, w, {n}) {what}array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"expected float pixels, got dtype {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float32)


def check_channel_names(channels) -> tuple:
    """``channels`` as a tuple of distinct, non-empty strings, or ValueError."""
    names = (channels,) if isinstance(channels, str) else tuple(channels)
    if not names or not all(isinstance(n, str) and n.strip() for n in names):
        raise ValueError(f"channel names must be non-empty strings, got {channels!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"channel names must be distinct, got {channels!r}")
    return names


def to_half(pixels) -> tuple:
    """(float16 copy of float32 ``pixels``, how many values were clamped).

    Each value is rounded to the nearest half (ties to even, numpy's cast, as OpenEXR
    does). A finite value beyond half's range (|v| > 65504, which would round to inf) is
    clamped to +-65504 instead: one very bright pixel must not turn into inf and poison
    filters and compositing downstream. inf and NaN stay as they are. Done in strips, so
    the temporaries stay a few strips whatever the frame size.
    """
    out = np.empty(pixels.shape, dtype=np.float16)
    clamped = 0
    rows = strip_rows(pixels.shape)
    for y0 in range(0, pixels.shape[0], rows):
        strip = pixels[y0 : y0 + rows]
        over = np.isfinite(strip) & (np.abs(strip) > HALF_MAX)
        n = int(np.count_nonzero(over))
        if n:
            strip = np.where(over, np.copysign(np.float32(HALF_MAX), strip), strip)
            clamped += n
        out[y0 : y0 + rows] = strip
    return out, clamped


def strip_rows(shape) -> int:
    """Rows of an array of ``shape`` (rows first) per strip of :data:`STRIP_VALUES` values."""
    per_row = int(np.prod(shape[1:], dtype=np.int64)) if len(shape) > 1 else 1
    return max(1, STRIP_VALUES // max(per_row, 1))


def encode_srgb8(rgba) -> np.ndarray:
    """Linear float RGBA to 8-bit: exact sRGB curve on RGB, alpha linear; see module doc.

    Encoded in strips of rows, so the temporaries stay a few strips whatever the frame
    size. float32 RGB goes through a table (:func:`_srgb_table`, the same codes as the
    float64 curve for every float32 value, checked exhaustively); other input through
    the float64 curve itself.
    """
    x = np.asarray(rgba)
    if x.ndim < 2:
        return _encode_srgb8_block(x)
    out = np.empty(x.shape, dtype=np.uint8)
    rows = strip_rows(x.shape)
    for y0 in range(0, x.shape[0], rows):
        out[y0 : y0 + rows] = _encode_srgb8_block(x[y0 : y0 + rows])
    return out


def _encode_srgb8_block(rgba) -> np.ndarray:
    """:func:`encode_srgb8` of one block."""
    x = np.asarray(rgba)
    out = np.empty(x.shape, dtype=np.uint8)
    rgb = x[..., :3]
    out[..., :3] = _srgb_codes_float32(rgb) if x.dtype == np.float32 else _srgb_code(_clip01(rgb))
    out[..., 3:] = np.floor(_clip01(x[..., 3:]) * 255.0 + 0.5)
    return out


def _clip01(x) -> np.ndarray:
    """float64 copy of ``x``, NaN as 0, clamped to [0, 1]."""
    v = np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0)
    return np.clip(v, 0.0, 1.0, out=v)


def _srgb_code(v) -> np.ndarray:
    """float64 sRGB codes of float64 values in [0, 1]: the exact curve, floor(255 e + 0.5)."""
    e = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)
    return np.floor(e * 255.0 + 0.5)


# float32 values that agree in all but their low SRGB_BUCKET_BITS bits share a table entry.
SRGB_BUCKET_BITS = 12
_FLOAT32_ONE_BITS = 0x3F800000


@lru_cache(maxsize=1)
def _srgb_table() -> tuple:
    """(code, whole) per bucket of 4096 consecutive float32 values in [0, 1] (by bit
    pattern): the sRGB code of the bucket's first value, and whether its last value has
    the same code, so that every value between has it too (the curve is monotone).

    255 of the 260,097 buckets hold a code boundary (whole is False); their values are
    computed one by one. Checked against the float64 curve for every float32 in [0, 1]
    (1.07e9 values, 0 differ) when it was written; tests/scheduler/test_large_frames.py
    checks the values around every boundary and bucket edge.
    """
    top = np.arange((_FLOAT32_ONE_BITS >> SRGB_BUCKET_BITS) + 1, dtype=np.uint32)
    first = (top << SRGB_BUCKET_BITS).view(np.float32).astype(np.float64)
    last = ((top << SRGB_BUCKET_BITS) | ((1 << SRGB_BUCKET_BITS) - 1)).view(np.float32).astype(np.float64)
    code_first, code_last = _srgb_code(first), _srgb_code(np.minimum(last, 1.0))
    return code_first.astype(np.uint8), code_first == code_last


def _srgb_codes_float32(x) -> np.ndarray:
    """uint8 sRGB codes of float32 ``x`` (NaN as 0, clamped): the table, and the float64
    curve for values in a bucket that holds a code boundary."""
    v = np.nan_to_num(np.asarray(x, dtype=np.float32), nan=0.0)
    np.clip(v, 0.0, 1.0, out=v)
    v += np.float32(0.0)  # -0.0 becomes +0.0: the bit pattern indexes the table
    bucket = v.view(np.uint32) >> SRGB_BUCKET_BITS
    codes, whole = _srgb_table()
    out = codes[bucket]
    split = ~whole[bucket]
    if split.any():
        out[split] = _srgb_code(v[split].astype(np.float64))
    return out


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


# --------------------------------------------------------------------------- writing


def write_images(images: list, overwrite: bool = False) -> list:
    """Write every image safely (see the module doc), all or none; return the final paths.

    The final names are replaced only after every temporary file is written, flushed and
    verified, so a failure on the last image leaves the first one's old file too.
    Without ``overwrite`` a final name that exists is an OutputError before anything is
    written, and one that appears meanwhile is never replaced (:func:`_place_all`).
    """
    for image in images:
        _check_format(image)  # an unknown suffix or pixel type fails before anything is written
    if not overwrite:
        refuse_existing([image.path for image in images])
    temps = []
    try:
        for image in images:
            _make_parent(image.path)
            temp = _temp_path(image.path)
            _create_temp(temp, image.path)
            temps.append(temp)
            _write_image(temp, image)
            _fsync_file(temp, image.path)
            verify_image(temp, image)
        _place_all(temps, images, overwrite)
    finally:
        for temp in temps:
            _remove_quietly(temp)
    for directory in sorted({image.path.parent for image in images}):
        _fsync_dir(directory)
    return [image.path for image in images]


def refuse_existing(paths, flag: str = "--overwrite") -> None:
    """OutputError naming those of ``paths`` that exist already (three, then a count), if any.

    Its cause is a FileExistsError (EEXIST), which the scheduler counts as permanent.
    """
    existing = [Path(p) for p in paths if os.path.lexists(p)]
    if existing:
        cause = FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(existing[0]))
        raise exists_error(existing, flag) from cause


def exists_error(paths: list, flag: str = "--overwrite") -> OutputError:
    """``A already exists; pass --overwrite to replace it`` (several: three, then a count)."""
    shown = ", ".join(map(str, paths[:3])) + (f" and {len(paths) - 3} more" if len(paths) > 3 else "")
    one = len(paths) == 1
    return OutputError(f"{shown} already exist{'s' if one else ''}; pass {flag} to replace {'it' if one else 'them'}")


def verify_image(path, image: Image) -> None:
    """Read ``path`` back with OpenImageIO; OutputError unless it holds exactly ``image``."""
    pixel_type = PIXEL_TYPES[image.pixels.dtype]
    h, w, c = image.pixels.shape
    try:
        inp = _open_input(path)
    except OutputError as exc:
        raise _verify_error(image.path, path, str(exc)) from None
    try:
        spec = inp.spec()
        found = (spec.width, spec.height, spec.nchannels)
        if found != (w, h, c) or spec.format != pixel_type:
            raise _verify_error(image.path, path, f"its header says {found[0]}x{found[1]}x{found[2]} "
                                f"{spec.format}, expected {w}x{h}x{c} {pixel_type}")
        order = _channel_order(image, path, tuple(spec.channelnames))
        rows = strip_rows(image.pixels.shape)
        for y0 in range(0, h, rows):
            _verify_strip(inp, path, image, y0, min(h, y0 + rows), pixel_type, order)
    finally:
        inp.close()


def _channel_order(image: Image, path, found: tuple):
    """Where each of ``image``'s channels is in the file as read, or None when in place;
    OutputError if the names differ. (OpenEXR stores channels sorted by name and
    OpenImageIO lists R, G, B, A first, so e.g. ``Z, R, G, B, A`` reads back as
    ``R, G, B, A, Z``.)"""
    names = channel_names(image)
    if not names or found == names:
        return None
    if sorted(found) != sorted(names):
        raise _verify_error(image.path, path, f"its channels are {', '.join(found)}, expected {', '.join(names)}")
    return [found.index(name) for name in names]


def _verify_strip(inp, path, image: Image, y0: int, y1: int, pixel_type, order) -> None:
    """Rows ``y0 .. y1`` of the open file must equal ``image.pixels[y0:y1]`` (channels
    taken in ``order``, see :func:`_channel_order`); OutputError if not."""
    _, w, c = image.pixels.shape
    pixels = inp.read_scanlines(y0, y1, 0, 0, c, pixel_type)
    error = inp.geterror()
    if pixels is None or error:
        raise _verify_error(image.path, path, f"OpenImageIO could not read it back ({_one_line(error) or 'no pixels'})")
    pixels = np.asarray(pixels, dtype=image.pixels.dtype)
    expected = (y1 - y0) * w * c
    if pixels.size != expected:
        raise _verify_error(image.path, path, f"read back {pixels.size} values of rows {y0}-{y1}, expected {expected}")
    pixels = pixels.reshape(y1 - y0, w, c)
    if order is not None:
        pixels = pixels[..., order]
    if not _same_pixels(pixels, image.pixels[y0:y1]):
        raise _verify_error(image.path, path, "its pixels differ from what was written")


def _same_pixels(found: np.ndarray, written: np.ndarray) -> bool:
    """Bit-identical (floats, float32 or half: NaN matches NaN whatever its payload)."""
    if written.dtype.kind == "f":
        bits = np.dtype(f"u{written.dtype.itemsize}")
        same = found.view(bits) == written.view(bits)
        return bool(np.all(same | (np.isnan(found) & np.isnan(written))))
    return bool(np.array_equal(found, written))


def channel_names(image: Image) -> tuple:
    """The names ``image``'s channels are written with; () leaves OpenImageIO's defaults."""
    c = image.pixels.shape[2]
    return tuple(image.channels) or (RGBA[:c] if c in (3, 4) else ())


def _verify_error(final: Path, temp, cause: str) -> OutputError:
    """The OutputError for a failed read-back, with the free space when the disk looks full."""
    hint = _disk_hint(Path(temp).parent)
    return OutputError(f"cannot write {final}: the written file failed its check: {cause}{hint}")


def _free_bytes(directory: Path):
    """Bytes free to unprivileged users on ``directory``'s filesystem, or None."""
    try:
        st = os.statvfs(directory)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _format_of(path: Path) -> tuple:
    """(allowed pixel dtypes, attributes every such file gets) for the file's suffix, or OutputError."""
    fmt = FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise OutputError(f"cannot write {path}: only {', '.join(FORMATS)} files are written")
    return fmt


def _check_format(image: Image) -> None:
    """OutputError unless the file's suffix is one we write and its pixels a type it holds."""
    dtypes, _ = _format_of(image.path)
    if image.pixels.dtype not in dtypes:
        raise OutputError(f"cannot write {image.path}: {image.path.suffix} files hold "
                          f"{' or '.join(map(str, dtypes))} pixels, not {image.pixels.dtype}")


def _make_parent(path: Path) -> None:
    """Create the output directory (and its parents)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        blocked = " (a file is where a directory must be)" if exc.errno in (errno.EEXIST, errno.ENOTDIR) else ""
        raise OutputError(f"cannot create the output directory {path.parent}{blocked}: {exc}") from exc


def _temp_path(final: Path) -> Path:
    """A hidden, unique temp name in the same directory, keeping the extension for OIIO.

    The stem is shortened so that the temp name stays within the 255-byte name limit
    whenever the final name does.
    """
    return final.with_name(f".{final.stem[:200]}.{uuid.uuid4().hex[:12]}.tmp{final.suffix}")


def _write_image(path: Path, image: Image) -> None:
    """Write one image file with OpenImageIO; any failure becomes an ``OutputError``."""
    _, extra = _format_of(image.path)
    h, w, c = image.pixels.shape
    spec = oiio.ImageSpec(w, h, c, PIXEL_TYPES[image.pixels.dtype])
    names = channel_names(image)
    if names:
        spec.channelnames = names
    if "A" in names:
        spec.alpha_channel = names.index("A")
    if "Z" in names:
        spec.z_channel = names.index("Z")
    for name, value in {**extra, **image.attributes}.items():
        _set_attribute(spec, name, value)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OutputError(f"OpenImageIO cannot write {path.suffix} files: {_one_line(oiio.geterror())}")
    if not out.open(str(path), spec):
        raise _oiio_error(image.path, f"OpenImageIO could not open {path} for writing", out.geterror())
    written = out.write_image(image.pixels)
    error = out.geterror() if not written else ""
    closed = out.close()  # always close, so the file handle is released before cleanup
    if not written:
        raise _oiio_error(image.path, f"OpenImageIO failed writing {path.name}", error)
    if not closed:
        raise _oiio_error(image.path, f"OpenImageIO failed closing {path.name}", out.geterror())


def _set_attribute(spec, name: str, value) -> None:
    """One header attribute; a tuple of floats (``chromaticities``) as ``float[n]``."""
    if isinstance(value, tuple):
        spec.attribute(name, oiio.TypeDesc(f"float[{len(value)}]"), value)
    else:
        spec.attribute(name, value)


def _oiio_error(final: Path, what: str, error: str) -> OutputError:
    """``cannot write FINAL: WHAT: ERROR`` as one line, with a hint when the disk is full."""
    return OutputError(f"cannot write {final}: {what}: {_one_line(error)}{_disk_hint(final.parent)}")


def _one_line(text: str) -> str:
    """OpenImageIO's multi-line error text as one line."""
    return "; ".join(line.strip() for line in str(text).splitlines() if line.strip())


def _create_temp(path: Path, final: Path) -> None:
    """Create the (empty) temp file ourselves first, so that a read-only, unwritable or
    full directory fails with its real ``OSError`` (OpenImageIO reports only text)."""
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    except OSError as exc:
        raise OutputError(f"cannot write {final}: creating {path.name} failed: {exc}") from exc


def _disk_hint(directory: Path) -> str:
    """``; the filesystem has N bytes free (disk full?)`` when little is free, else ``""``."""
    free = _free_bytes(directory)
    if free is not None and free < 4 * 2**20:
        return f"; the filesystem has {free} bytes free (disk full?)"
    return ""


def _fsync_file(path: Path, final: Path) -> None:
    """Flush a written file to disk, so the rename never exposes an empty file after a crash."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise OutputError(f"cannot write {final}: flushing {path.name} failed: {exc}") from exc


def _place_all(temps: list, images: list, overwrite: bool) -> None:
    """Give each verified temp file its final name: :func:`_replace` with ``overwrite``,
    else :func:`_link_new`. A name taken meanwhile stops it, and the files this call had
    already placed are removed again (they did not exist before it): still all or none."""
    placed = []
    try:
        for temp, image in zip(temps, images):
            (_replace if overwrite else _link_new)(temp, image.path)
            placed.append(image.path)
    except OutputError:
        if not overwrite:
            for path in placed:
                _remove_quietly(path)
        raise


# What link(2) fails with where a filesystem has no hard links (FAT, exFAT, some network
# and FUSE mounts).
NO_HARD_LINK_ERRNOS = frozenset({errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS})


def _link_new(temp: Path, final: Path) -> None:
    """Give a verified temp file its final name only while that name is free.

    ``os.link`` is atomic and fails with EEXIST rather than replace (``os.replace``
    would clobber a file that appeared since the check); the temp name is removed by the
    caller. Where the filesystem has no hard links, a check then ``os.replace`` stands
    in: a file appearing between the two is replaced, the one window left there.
    """
    try:
        os.link(temp, final)
        return
    except FileExistsError as exc:
        raise exists_error([final]) from exc
    except OSError as exc:
        if exc.errno not in NO_HARD_LINK_ERRNOS:
            raise OutputError(f"cannot write {final}: linking {temp.name} into place failed: {exc}") from exc
    refuse_existing([final])
    _replace(temp, final)


def _replace(temp: Path, final: Path) -> None:
    """Rename a verified temp file onto its final name (atomic within the directory)."""
    try:
        os.replace(temp, final)
    except OSError as exc:
        raise OutputError(f"cannot write {final}: renaming {temp.name} into place failed: {exc}") from exc


def _fsync_dir(directory: Path) -> None:
    """Persist the renames in ``directory`` (best effort: not every filesystem allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError as exc:
        log.warning("cannot open %s to flush its renames: %s", directory, exc)
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        log.warning("flushing the renames in %s failed: %s", directory, exc)
    finally:
        os.close(fd)


def _remove_quietly(path: Path) -> None:
    """Delete a temp file if it is still there."""
    try:
        os.unlink(path)
    except OSError:  # already gone (renamed), or never created: the original error matters
        pass


# --------------------------------------------------------------------------- reading


def read_exr(path) -> np.ndarray:
    """Pixels of an image file as float32 (h, w, channels), exactly as stored for float EXR."""
    return _read_image(path, oiio.FLOAT, np.float32)


def read_channels(path) -> dict:
    """Every channel of an image file by name: name -> float32 (h, w), as stored (a
    half reads back exactly as float), whatever order the file lists them in."""
    inp = _open_input(path)
    try:
        names = tuple(inp.spec().channelnames)
    finally:
        inp.close()
    pixels = read_exr(path)
    return {name: pixels[..., i] for i, name in enumerate(names)}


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


def _open_input(path):
    """An ImageInput that reports PNG alpha unassociated (as stored), or ``OutputError``."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise OutputError(f"OpenImageIO cannot read {path}: {_one_line(oiio.geterror())}")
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
