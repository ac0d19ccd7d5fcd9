"""Materials: the diffuse colour (Kd) and texture of each surface, and the MTL reader.

Only what the renderer uses is kept: ``Kd``, the ``map_Kd`` texture name as written and,
once the mesh reader has decoded that file, ``texture_index`` into the mesh's texture
table (:mod:`rayfarm.scene.textures`; -1 for none). The intended albedo is
``Kd x texture(uv) x vertex colour`` (the MTL spec multiplies ``map_Kd`` by ``Kd``;
glTF multiplies ``baseColorTexture`` by ``baseColorFactor``, which becomes ``Kd``).
Other MTL statements are read past. ``map_Kd`` options (``-bm``, ``-s``, ``-o``,
``-clamp``, ...) are read past too, with one warning per file: none is applied.

A material library or texture file that is missing or unreadable is not fatal unless
``strict`` (``--strict`` on ``render``, ``submit`` and ``render-still``):
:func:`missing_asset` logs a warning naming the file and the reader falls back, to
:data:`FALLBACK_GREY` for the materials a missing library would have defined, to
``Kd`` for a missing texture. That is what other renderers do with a scene copied
without its assets.
"""

import logging
import math
import pathlib
from dataclasses import dataclass

from rayfarm.errors import SceneError

log = logging.getLogger(__name__)

WHITE = (1.0, 1.0, 1.0)
# Kd of the materials a missing material library would have defined: the default
# diffuse reflectance of Mitsuba 3 and pbrt-v4.
FALLBACK_GREY = (0.5, 0.5, 0.5)
DEFAULT_MATERIAL_NAME = "default"


@dataclass(frozen=True)
class Material:
    """A diffuse surface: ``kd`` is linear RGB in [0, 1]; ``texture`` a file name or None;
    ``texture_index`` the decoded texture in the mesh's table, -1 when there is none (no
    ``map_Kd``, or its file could not be read)."""

    name: str
    kd: tuple = WHITE
    texture: str | None = None
    texture_index: int = -1

    def to_json(self) -> dict:
        """A JSON-safe dict (for blobs and ``--json`` output); ``texture_index`` only when
        there is a texture, so untextured meshes' blobs are what they were."""
        data = {"name": self.name, "kd": list(self.kd), "texture": self.texture}
        if self.texture_index >= 0:
            data["texture_index"] = self.texture_index
        return data

    @classmethod
    def from_json(cls, data: dict) -> "Material":
        """Inverse of :meth:`to_json`."""
        index = data.get("texture_index", -1)
        if not isinstance(index, int) or isinstance(index, bool):
            raise ValueError(f"texture_index {str(index)[:40]} is not an integer")
        return cls(str(data["name"]), tuple(float(c) for c in data["kd"]), data.get("texture"), index)


def default_material() -> Material:
    """The material given to faces that name none: plain white."""
    return Material(DEFAULT_MATERIAL_NAME, WHITE, None)


# The --strict option of render, submit and render-still.
STRICT_HELP = ("a missing material library or texture is an error (exit 3); "
               "default: a warning, and grey / the material's Kd instead")


def missing_asset(message: str, fallback: str, strict: bool) -> None:
    """A material library or texture that cannot be read: a :class:`SceneError` with
    ``message`` under ``strict``, else a warning (``message``, then what is used instead)."""
    if strict:
        raise SceneError(message)
    log.warning("%s; %s (--strict makes this an error)", message, fallback)


# map_Kd options and how many arguments each takes (-o, -s, -t: 1 to 3 numbers).
MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
               "-mm": 2, "-texres": 1, "-o": 3, "-s": 3, "-t": 3}
_UP_TO_THREE = ("-o", "-s", "-t")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def parse_map(values) -> tuple:
    """``(file name or None, options named)`` of a ``map_Kd`` statement's arguments: the
    options come first, the file name (which may hold spaces) is the rest."""
    i, options = 0, []
    while i < len(values) and values[i].startswith("-") and not _is_number(values[i]):
        option = values[i]
        options.append(option)
        count = MAP_OPTIONS.get(option, 0)
        i += 1
        if option in _UP_TO_THREE:
            taken = 0
            while taken < count and i < len(values) and _is_number(values[i]):
                i, taken = i + 1, taken + 1
        else:
            i += count
    name = " ".join(values[i:])
    return (name or None), options


def _parse_kd(path, lineno, values) -> tuple:
    """``Kd r g b`` (or ``Kd v`` meaning grey) as a tuple of three finite floats."""
    if values and values[0] in ("spectral", "xyz"):
        raise SceneError(f"{path}:{lineno}: Kd {values[0]} is not supported (use Kd r g b)")
    try:
        rgb = [float(v) for v in values[:3]]
    except ValueError:
        raise SceneError(f"{path}:{lineno}: Kd needs numbers, got {' '.join(values)!r}") from None
    if len(rgb) == 1:
        rgb = rgb * 3
    if len(rgb) != 3 or not all(math.isfinite(c) for c in rgb):
        raise SceneError(f"{path}:{lineno}: Kd needs 1 or 3 finite numbers, got {' '.join(values)!r}")
    return tuple(rgb)


def read_mtl(path) -> list:
    """All materials defined in the MTL file at ``path``, in file order."""
    path = pathlib.Path(path)
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read material library: {exc.strerror or exc}") from None
    materials, name, fields, ignored = [], None, {}, {}

    def flush():
        if name is not None:
            materials.append(Material(name, fields.get("kd", WHITE), fields.get("texture")))

    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        key = parts[0]
        if key == "newmtl":
            flush()
            name, fields = (" ".join(parts[1:]) or f"unnamed{len(materials)}"), {}
        elif name is None:
            continue  # statements before the first newmtl belong to nothing
        elif key == "Kd":
            fields["kd"] = _parse_kd(path, lineno, parts[1:])
        elif key == "map_Kd" and len(parts) > 1:
            fields["texture"], options = parse_map(parts[1:])
            for option in options:
                ignored.setdefault(option, lineno)
    flush()
    if ignored:
        log.warning("%s: map_Kd options %s are not supported and were ignored (first on line %d)",
                    path, ", ".join(sorted(ignored)), min(ignored.values()))
    return materials
