"""Textures: image files decoded to linear float32 RGBA, and the reference sampler.

A :class:`Texture` is ``pixels``, float32 ``(h, w, 4)`` linear RGBA with row 0 the
**top** row of the image as a viewer shows it, and ``hash``, the sha256 of its shape
and bytes (what a mesh's content hash and a device cache key on). A mesh carries a
table of them (``Mesh.textures``); a material names one by ``texture_index``.

Decoding (:func:`read_texture`, OpenImageIO, no Pillow):

* 8- and 16-bit images (PNG, JPEG, TGA, BMP, TIFF, ...) hold sRGB-encoded colour: each
  code value ``c / (2^bits - 1)`` goes through the exact IEC 61966-2-1 curve
  (:func:`srgb_to_linear`, computed in float64, one table lookup per texel, then
  rounded once to float32). That is the convention of MTL ``map_Kd`` and of glTF
  ``baseColorTexture`` (which the glTF spec says is sRGB).
* Float images (EXR, HDR, float TIFF) are linear already and are kept as they are.
* Alpha is never sRGB-decoded, only scaled to [0, 1]; it is read *unassociated*
  (``oiio:UnassociatedAlpha``), so colour is the file's own, not premultiplied.
* One channel is grey (``R = G = B``); two are grey and alpha; three are RGB; with
  four or more the first three are RGB and the alpha channel is the one the file
  names (else the fourth). Missing alpha is 1.
* EXIF orientation tags are not applied (as most renderers; pixels are in file order).

Sampling (:func:`sample_texture_bilinear`, the float64 reference the kernels are to
match; docs/camera.md, "Texture coordinates"): ``(u, v)`` with ``u`` left to right and
``v`` **bottom to top**, the OBJ convention, so ``v = 0`` is the bottom row of the image.
glTF's ``TEXCOORD_0`` has ``v = 0`` at the top; it is stored as ``1 - v`` when read.
Texel ``(i, j)`` (column ``i``, row ``j`` from the top) has its centre at
``u = (i + 0.5) / w``, ``v = 1 - (j + 0.5) / h``. Lookups are bilinear between the
four nearest centres and wrap around (repeat) in both directions.
"""

import hashlib
import os
import pathlib
import tempfile
from dataclasses import dataclass

import numpy as np

from rayfarm.errors import SceneError
from rayfarm.limits import MAX_TEXTURE_TEXELS


@dataclass(frozen=True, eq=False)
class Texture:
    """One decoded image: ``name`` (as the scene file wrote it), linear float32 ``(h, w, 4)``
    ``pixels`` with row 0 at the top, and ``hash``, :func:`texture_hash` of the pixels."""

    name: str
    pixels: np.ndarray
    hash: str

    @classmethod
    def from_pixels(cls, name: str, pixels) -> "Texture":
        """A texture of float32 ``(h, w, 4)`` pixels, its hash computed here."""
        pixels = np.ascontiguousarray(pixels, dtype=np.float32)
        return cls(str(name), pixels, texture_hash(pixels))


def texture_hash(pixels: np.ndarray) -> str:
    """sha256 hex of a texture's shape and little-endian float32 bytes."""
    pixels = np.ascontiguousarray(pixels, dtype="<f4")
    h = hashlib.sha256(b"rayfarm-texture\0")
    h.update(f"{pixels.shape}\0".encode())
    h.update(pixels.tobytes())
    return h.hexdigest()


def srgb_to_linear(encoded) -> np.ndarray:
    """The IEC 61966-2-1 sRGB decoding of values in [0, 1], float64:
    ``c / 12.92`` for ``c <= 0.04045``, else ``((c + 0.055) / 1.055) ** 2.4``."""
    c = np.asarray(encoded, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _decode_table(bits: int) -> np.ndarray:
    """float32 linear value of every ``bits``-bit sRGB code (the decode is one lookup)."""
    codes = np.arange(2**bits, dtype=np.float64) / (2**bits - 1)
    return srgb_to_linear(codes).astype(np.float32)


_TABLES = {}


def _table(bits: int) -> np.ndarray:
    """The cached :func:`_decode_table` for 8 or 16 bits."""
    if bits not in _TABLES:
        _TABLES[bits] = _decode_table(bits)
    return _TABLES[bits]


def decode_pixels(raw: np.ndarray, alpha_channel: int = -1) -> np.ndarray:
    """float32 ``(h, w, 4)`` linear RGBA from an image's ``(h, w, c)`` pixels as read:
    uint8/uint16 are sRGB codes (alpha only scaled), floats are linear (see the module doc)."""
    raw = np.asarray(raw)
    if raw.ndim == 2:
        raw = raw[:, :, None]
    h, w, channels = raw.shape
    if not 0 <= alpha_channel < channels:  # the file named none: grey + alpha, or RGBA
        alpha_channel = 1 if channels == 2 else 3 if channels >= 4 else -1
    others = [c for c in range(channels) if c != alpha_channel]
    colour = others[:3] if len(others) >= 3 else others[:1] * 3  # grey: R = G = B
    out = np.ones((h, w, 4), dtype=np.float32)
    if raw.dtype in (np.uint8, np.uint16):
        bits = 8 * raw.dtype.itemsize
        out[:, :, :3] = _table(bits)[raw[:, :, colour]]
        if alpha_channel >= 0:
            out[:, :, 3] = raw[:, :, alpha_channel] / np.float64(2**bits - 1)
    else:
        out[:, :, :3] = raw[:, :, colour]
        if alpha_channel >= 0:
            out[:, :, 3] = raw[:, :, alpha_channel]
    return out


def _read_format(oiio, basetype) -> str:
    """The pixel type to read an image in: its own for 8 bits, 16 bits for any other
    integer type (sRGB codes, rescaled by OpenImageIO), float for float images (linear)."""
    if basetype == oiio.UINT8:
        return "uint8"
    if basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE):
        return "float"
    return "uint16"


def read_texture(path, name=None) -> Texture:
    """The image file at ``path`` as a :class:`Texture` (``name`` defaults to the file name).

    A file that is missing, unreadable, not an image, over MAX_TEXTURE_TEXELS or holding
    NaN/Inf is a :class:`SceneError` naming it; callers decide whether that is fatal
    (:func:`rayfarm.scene.materials.missing_asset`).
    """
    import OpenImageIO as oiio

    path = pathlib.Path(path)
    try:
        found = path.is_file()
    except (OSError, ValueError):  # ValueError: a name with a NUL byte (found by fuzzing)
        found = False
    if not found:
        raise SceneError(f"{path}: texture not found")
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # the file's colour, not premultiplied
    image = oiio.ImageInput.open(str(path), config)
    if image is None:
        raise SceneError(f"{path}: cannot read texture: {oiio.geterror()[:200] or 'not an image'}")
    try:
        spec = image.spec()
        if spec.width * spec.height > MAX_TEXTURE_TEXELS:
            raise SceneError(f"{path}: texture is {spec.width}x{spec.height}, over the "
                             f"{MAX_TEXTURE_TEXELS} MAX_TEXTURE_TEXELS cap")
        raw = image.read_image(0, 0, 0, spec.nchannels, _read_format(oiio, spec.format.basetype))
        alpha = spec.alpha_channel
    finally:
        image.close()
    if raw is None:
        raise SceneError(f"{path}: cannot decode texture: {oiio.geterror()[:200] or 'truncated?'}")
    pixels = decode_pixels(raw, alpha)
    if not np.isfinite(pixels).all():
        raise SceneError(f"{path}: texture holds NaN or Inf")
    return Texture.from_pixels(name if name is not None else path.name, pixels)


def read_texture_bytes(data: bytes, suffix: str, name: str) -> Texture:
    """An image held in memory (a glTF buffer view or data URI) as a :class:`Texture`.
    OpenImageIO's Python binding reads files only, so it goes through a temporary file."""
    with tempfile.TemporaryDirectory(prefix="rayfarm-texture-") as folder:
        path = pathlib.Path(folder) / f"image{suffix}"
        path.write_bytes(data)
        try:
            return read_texture(path, name)
        except SceneError as exc:
            raise SceneError(str(exc).replace(str(path), name)) from None


class TextureTable:
    """The textures of one scene file, each distinct image file read and stored once."""

    def __init__(self):
        self.textures = []
        self._by_path = {}

    def index_of(self, path, name: str) -> int:
        """Index of the texture at ``path`` (read on first use); SceneError if unreadable."""
        key = os.path.abspath(path)  # no filesystem call: a bad name fails in read_texture
        if key not in self._by_path:
            texture = read_texture(path, name)
            self._by_path[key] = len(self.textures)
            self.textures.append(texture)
        return self._by_path[key]


# ----------------------------------------------------------------- the reference sampler


def texel_coordinates(uv, shape) -> tuple:
    """Continuous texel coordinates ``(x, y)`` of ``uv`` (float64), where texel ``(i, j)``'s
    centre is ``(i, j)`` exactly: ``x = u w - 0.5``, ``y = (1 - v) h - 0.5`` (row 0 at the top)."""
    uv = np.asarray(uv, dtype=np.float64)
    h, w = shape
    return uv[..., 0] * w - 0.5, (1.0 - uv[..., 1]) * h - 0.5


def sample_texture_bilinear(texture, uv) -> np.ndarray:
    """float64 RGBA of ``texture`` (a :class:`Texture` or an ``(h, w, 4)`` array) at ``uv``
    (``(..., 2)``, v up): bilinear between the four nearest texel centres, repeat wrap.
    Returns ``uv.shape[:-1] + (4,)``."""
    pixels = np.asarray(getattr(texture, "pixels", texture), dtype=np.float64)
    h, w = pixels.shape[:2]
    x, y = texel_coordinates(uv, (h, w))
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    i0, j0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
    i1, j1 = (i0 + 1) % w, (j0 + 1) % h
    top = pixels[j0, i0] * (1.0 - fx) + pixels[j0, i1] * fx
    bottom = pixels[j1, i0] * (1.0 - fx) + pixels[j1, i1] * fx
    return top * (1.0 - fy) + bottom * fy
