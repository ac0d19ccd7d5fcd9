"""Materials: the diffuse colour (Kd) and texture name of each surface, and the MTL reader.

Only what the renderer uses is kept: ``Kd`` and the ``map_Kd`` texture name (kept for
later; textures are not sampled yet). Other MTL statements are read past.
"""

import logging
import math
import pathlib
from dataclasses import dataclass

from rayfarm.errors import SceneError

log = logging.getLogger(__name__)

WHITE = (1.0, 1.0, 1.0)
DEFAULT_MATERIAL_NAME = "default"


@dataclass(frozen=True)
class Material:
    """A diffuse surface: ``kd`` is linear RGB in [0, 1]; ``texture`` a file name or None."""

    name: str
    kd: tuple = WHITE
    texture: str | None = None

    def to_json(self) -> dict:
        """A JSON-safe dict (for blobs and ``--json`` output)."""
        return {"name": self.name, "kd": list(self.kd), "texture": self.texture}

    @classmethod
    def from_json(cls, data: dict) -> "Material":
        """Inverse of :meth:`to_json`."""
        return cls(str(data["name"]), tuple(float(c) for c in data["kd"]), data.get("texture"))


def default_material() -> Material:
    """The material given to faces that name none: plain white."""
    return Material(DEFAULT_MATERIAL_NAME, WHITE, None)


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
    materials, name, fields = [], None, {}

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
            # Options (-s u v w, -o ..., -bm x) come first; the file name is last.
            fields["texture"] = parts[-1]
    flush()
    return materials
