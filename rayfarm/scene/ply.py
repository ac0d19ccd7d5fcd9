"""PLY texture coordinates, vertex colours and ``TextureFile``: what trimesh reads past.

trimesh reads PLY geometry (:mod:`rayfarm.scene.mesh`, with ``fix_texture=False`` so
its faces index the file's own vertices) and keeps the file's raw elements in
``metadata["_ply_raw"]``; the per-vertex attributes are taken from there, per corner
through those faces. trimesh itself would keep the UVs but drop the colours of a file
that has both, round float colours to 8 bits, and need Pillow for any texture.

* Texture coordinates: vertex properties ``texture_u``/``texture_v``, ``u``/``v`` or
  ``s``/``t`` (trimesh's order of preference; Blender writes ``s``/``t``), or a face
  list property ``texcoord`` of 6 values per triangle (MeshLab). ``v`` is up, as in OBJ.
* Vertex colours: ``red``/``green``/``blue`` (or ``diffuse_red``, ...). 8- and 16-bit
  integer colours are sRGB-encoded display values by convention (scanners, MeshLab and
  Blender write them so) and are decoded with the exact sRGB curve; float colours are
  taken as linear, like float images (:mod:`rayfarm.scene.textures`). Alpha is dropped.
* Texture: a header line ``comment TextureFile NAME`` (MeshLab, trimesh), relative to
  the PLY's folder. The mesh's one material is white with that texture.
"""

import dataclasses
import logging
import pathlib

import numpy as np

from rayfarm.errors import SceneError
from rayfarm.scene.materials import default_material, missing_asset
from rayfarm.scene.parts import corner_values
from rayfarm.scene.textures import TextureTable, srgb_to_linear

log = logging.getLogger(__name__)

UV_NAMES = (("texture_u", "texture_v"), ("u", "v"), ("s", "t"))
COLOUR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
MAX_HEADER_BYTES = 1 << 16


def texture_file(path: pathlib.Path):
    """The ``comment TextureFile`` name in the PLY header at ``path``, or None."""
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    for line in head.partition(b"end_header")[0].decode("latin-1").splitlines():
        parts = line.split(None, 2)
        if len(parts) == 3 and parts[0] == "comment" and parts[1].lower() == "texturefile":
            return parts[2].strip()
    return None


def _vertex_columns(element: dict, names) -> list:
    """The first set of ``names`` all present among the element's properties, as arrays."""
    properties = element.get("properties") or {}
    for group in names:
        if all(n in properties for n in group):
            return [np.asarray(element["data"][n]).reshape(-1) for n in group]  # ASCII gives (n, 1)
    return []


def _face_texcoords(path, raw: dict, n_faces: int):
    """(t, 3, 2) float32 from a ``texcoord`` face list of 6 values per triangle, or None."""
    face = raw.get("face") or {}
    if "texcoord" not in (face.get("properties") or {}):
        return None
    data = face["data"]["texcoord"]
    try:
        data = data["f1"] if getattr(data, "dtype", None) is not None and data.dtype.names else data
        texcoord = np.asarray(data, dtype=np.float64).reshape(n_faces, 3, 2)
    except (ValueError, TypeError, KeyError):
        log.warning("%s: face texcoord lists are only read for triangles (6 values each); UVs ignored", path)
        return None
    return texcoord.astype(np.float32)


def _colours(path, columns):
    """(n, 3) float64 linear colours from the red, green and blue columns (module doc), or
    None, with a warning, for a type no convention covers."""
    rgb = np.stack(columns, axis=1)
    if rgb.dtype in (np.uint8, np.uint16):
        return srgb_to_linear(rgb / float(np.iinfo(rgb.dtype).max))
    if rgb.dtype.kind != "f":
        log.warning("%s: vertex colours are %s, not uchar, ushort or float; not read", path, rgb.dtype)
        return None
    return rgb.astype(np.float64)


def _check_finite(path, what: str, values):
    """``values``, or a SceneError when they hold NaN or Inf."""
    if values is not None and not np.isfinite(values).all():
        raise SceneError(f"{path}: {what} hold NaN or Inf")
    return values


def ply_attributes(path, geometry, faces: np.ndarray) -> tuple:
    """``(uv, vertex_colour)`` per corner, float32 ``(t, 3, 2)`` and ``(t, 3, 3)`` or None,
    of a trimesh PLY geometry whose ``faces`` index the file's vertices."""
    raw = (getattr(geometry, "metadata", None) or {}).get("_ply_raw") or {}
    vertex = raw.get("vertex") or {}
    n = len(geometry.vertices)
    uv = _face_texcoords(path, raw, len(faces))
    columns = _vertex_columns(vertex, UV_NAMES)
    if uv is None and columns and len(columns[0]) == n:
        uv = corner_values(np.stack(columns, axis=1), faces)
    columns = _vertex_columns(vertex, COLOUR_NAMES)
    colours = _colours(path, columns) if columns and len(columns[0]) == n else None
    colour = None if colours is None else corner_values(colours, faces)
    return _check_finite(path, "texture coordinates", uv), _check_finite(path, "vertex colours", colour)


def ply_material(path, strict: bool) -> tuple:
    """``(material, textures)``: white, with the header's ``TextureFile`` when it reads."""
    name = texture_file(path)
    material = default_material()
    if name is None:
        return material, []
    table = TextureTable()
    try:
        index = table.index_of(pathlib.Path(path).parent / name, name)
    except SceneError as exc:
        missing_asset(f"{path}: TextureFile {exc}", "using white", strict)
        return material, []
    return dataclasses.replace(material, texture=name, texture_index=index), table.textures
