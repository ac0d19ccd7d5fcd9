"""glTF texture coordinates, vertex colours and base colour textures, without Pillow.

trimesh reads glTF geometry and scene graphs (:mod:`rayfarm.scene.mesh`), but it decodes
images with Pillow, which rayfarm does not depend on. Without it trimesh drops every
texture and with them any way to tell which of the file's materials a primitive uses.
So when a file has ``TEXCOORD_0``, ``COLOR_0`` or a ``baseColorTexture``, the reader:

1. hands trimesh a copy of the file (:func:`marked_copy`) whose materials are renamed
   to markers (``MARKER`` + index) and in which every primitive names one (a blank
   marker material for those that named none: trimesh reads ``TEXCOORD_0`` only for
   primitives with a material, and rounds a material-less one's ``COLOR_0`` to 8 bits);
2. reads each trimesh geometry's material index back from its marker
   (:func:`material_index_of`);
3. decodes each base colour image itself (:func:`base_colour_textures`, OpenImageIO,
   from a buffer view, a ``data:`` URI or a file beside the glTF).

A file with none of the three is read exactly as before, by trimesh alone. Either way the
header's accessor counts give the scene's triangles (:func:`triangle_count`), checked
against the scene limit before any buffer is read. trimesh views each accessor with
``np.frombuffer`` (strided views for interleaved buffers), so nothing is copied element
by element; the BIN chunk itself is copied once, into the marked copy.

What is kept: ``TEXCOORD_0`` with ``v`` flipped to ``1 - v`` (trimesh does it, to put
the origin at the bottom left; the OBJ convention of :mod:`rayfarm.scene.textures`);
``COLOR_0`` as linear RGB (the glTF spec's colour space; normalised integers scaled to
[0, 1], alpha dropped); ``baseColorTexture`` decoded from sRGB; ``baseColorFactor``
RGB as ``Kd``, as written (a file without the three keeps trimesh's Kd, rounded to 8 bits
per channel, as before: its content hash is unchanged). Not read, with a warning:
``texCoord`` other than 0 and ``KHR_texture_transform``. Sampler wrap modes are not
read: textures always repeat.
"""

import base64
import io
import json
import logging
import math
import pathlib
import struct
import urllib.parse

import numpy as np

from rayfarm.errors import SceneError
from rayfarm.scene.materials import missing_asset
from rayfarm.scene.parts import corner_values
from rayfarm.scene.textures import read_texture, read_texture_bytes

log = logging.getLogger(__name__)

MARKER = "\x00rayfarm-material-"
NO_MATERIAL = MARKER + "none"
GLB_MAGIC = b"glTF"
_JSON_CHUNK, _BIN_CHUNK = 0x4E4F534A, 0x004E4942
MIME_SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg", "image/webp": ".webp", "image/ktx2": ".ktx2"}


def read_header(path: pathlib.Path) -> dict:
    """The JSON header of a .gltf or .glb file, read without the binary chunk; ValueError
    or OSError when it is not one (trimesh then reports the file as it always did)."""
    with open(path, "rb") as f:
        head = f.read(20)
        if head[:4] != GLB_MAGIC:
            return json.loads(head + f.read())
        length, kind = struct.unpack_from("<II", head, 12)
        if kind != _JSON_CHUNK:
            raise ValueError("the first GLB chunk is not JSON")
        return json.loads(f.read(length))


def read_binary(path: pathlib.Path):
    """The BIN chunk of a .glb file (a memoryview of the file's bytes: the chunk is not
    copied), or None (a .gltf, or a GLB without one)."""
    data = path.read_bytes()
    if data[:4] != GLB_MAGIC or len(data) < 20:
        return None
    offset = 20 + struct.unpack_from("<I", data, 12)[0]
    if offset + 8 > len(data):
        return None
    length, kind = struct.unpack_from("<II", data, offset)
    return memoryview(data)[offset + 8 : offset + 8 + length] if kind == _BIN_CHUNK else None


# Triangles per index (or vertex) of each primitive mode: 4 TRIANGLES, 5 STRIP, 6 FAN.
_MODE_TRIANGLES = {4: lambda n: n // 3, 5: lambda n: max(n - 2, 0), 6: lambda n: max(n - 2, 0)}


def triangle_count(header: dict) -> int:
    """The triangles the accessor counts promise, every mesh counted once per node of the
    default scene that instances it: what the scene will hold, known before any buffer is
    read. 0 where the header is too malformed to say (trimesh then reports it)."""
    try:
        per_mesh = [sum(_primitive_triangles(header, p) for p in (m.get("primitives") or []))
                    for m in header.get("meshes") or []]
        return sum(per_mesh[node["mesh"]] for node in _scene_nodes(header) if "mesh" in node)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError, RecursionError):
        return 0


def _primitive_triangles(header: dict, primitive: dict) -> int:
    """Triangles of one primitive, from its index accessor's count (or its positions')."""
    accessor = primitive.get("indices", (primitive.get("attributes") or {}).get("POSITION"))
    if accessor is None:
        return 0
    count = int(header["accessors"][accessor]["count"])
    return _MODE_TRIANGLES.get(int(primitive.get("mode", 4)), lambda n: 0)(count)


def _scene_nodes(header: dict) -> list:
    """Every node reachable from the default scene's roots (glTF nodes form trees)."""
    scenes = header.get("scenes") or []
    roots = scenes[int(header.get("scene", 0))].get("nodes", []) if scenes else range(len(header.get("nodes") or []))
    nodes, todo, seen = [], list(roots), set()
    while todo:
        i = int(todo.pop())
        if i in seen:
            continue
        seen.add(i)
        nodes.append(header["nodes"][i])
        todo.extend(header["nodes"][i].get("children", []))
    return nodes


def _base_colour_texture(material: dict):
    """A material's ``pbrMetallicRoughness.baseColorTexture`` dict, or None."""
    pbr = material.get("pbrMetallicRoughness") if isinstance(material, dict) else None
    texture = pbr.get("baseColorTexture") if isinstance(pbr, dict) else None
    return texture if isinstance(texture, dict) else None


def _primitives(header: dict):
    """Every primitive dict of every mesh."""
    for mesh in header.get("meshes") or []:
        for primitive in (mesh.get("primitives") or []) if isinstance(mesh, dict) else []:
            if isinstance(primitive, dict):
                yield primitive


def needs_attributes(header: dict) -> bool:
    """Whether any primitive has TEXCOORD_0 or COLOR_0, or any material a base colour texture."""
    if any(_base_colour_texture(m) for m in header.get("materials") or []):
        return True
    return any({"TEXCOORD_0", "COLOR_0"} & set(p.get("attributes") or {}) for p in _primitives(header))


def marked_copy(header: dict, binary) -> tuple:
    """``(file object, file type)`` of the file with marker material names (module doc, 1)."""
    header = json.loads(json.dumps(header))  # a deep copy of plain JSON
    materials = header.setdefault("materials", [])
    for i, material in enumerate(materials):
        material["name"] = f"{MARKER}{i}"
    blank = None
    for primitive in _primitives(header):
        if "material" not in primitive:
            if blank is None:
                blank = len(materials)
                materials.append({"name": NO_MATERIAL})
            primitive["material"] = blank
    text = json.dumps(header).encode()
    if binary is None:
        return io.BytesIO(text), "gltf"
    text += b" " * (-len(text) % 4)
    pad = b"\0" * (-len(binary) % 4)
    size = 12 + 8 + len(text) + 8 + len(binary) + len(pad)
    # One join: the binary chunk is copied once (BytesIO shares a bytes object's buffer).
    return io.BytesIO(b"".join([GLB_MAGIC, struct.pack("<II", 2, size), struct.pack("<II", len(text), _JSON_CHUNK),
                                text, struct.pack("<II", len(binary) + len(pad), _BIN_CHUNK), binary, pad])), "glb"


def material_index_of(geometry) -> int:
    """The file's material index a geometry of :func:`marked_copy` uses; -1 for none."""
    name = str(getattr(getattr(getattr(geometry, "visual", None), "material", None), "name", "") or "")
    if not name.startswith(MARKER) or name == NO_MATERIAL:
        return -1
    return int(name[len(MARKER):])


def base_colour_factor(header: dict, index: int, fallback: tuple) -> tuple:
    """Material ``index``'s ``baseColorFactor`` RGB as the file wrote it (linear floats; the
    spec's default is white), or ``fallback`` when it is not 3 or 4 finite numbers."""
    pbr = header["materials"][index].get("pbrMetallicRoughness") or {}
    factor = pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0]) if isinstance(pbr, dict) else None
    try:
        rgb = tuple(float(c) for c in factor[:3])
    except (TypeError, ValueError, KeyError):
        return fallback
    return rgb if len(rgb) == 3 and all(map(math.isfinite, rgb)) else fallback


def material_name(header: dict, index: int, fallback: str) -> str:
    """The file's own name of material ``index`` (before the marker), else ``fallback``."""
    name = header["materials"][index].get("name")
    return name if isinstance(name, str) and name else fallback


def geometry_attributes(geometry, faces: np.ndarray) -> tuple:
    """``(uv, vertex_colour)`` per corner of one trimesh geometry of :func:`marked_copy`,
    float32 ``(t, 3, 2)`` and ``(t, 3, 3)``, each None when the primitive has none."""
    visual = geometry.visual
    uv = getattr(visual, "uv", None)
    uv = None if uv is None or len(uv) != len(geometry.vertices) else corner_values(uv, faces)
    colours = (getattr(visual, "vertex_attributes", None) or {}).get("color")
    if colours is not None and len(colours) == len(geometry.vertices):
        colours = np.asarray(colours)
        scale = float(np.iinfo(colours.dtype).max) if colours.dtype.kind in "ui" else 1.0
        colours = corner_values(colours[:, :3] / scale, faces)
    else:
        colours = None
    return uv, colours


# --------------------------------------------------------------------------- images


def _buffer(header: dict, index: int, path: pathlib.Path, binary) -> bytes:
    """Buffer ``index``: the GLB chunk, a ``data:`` URI or a file beside ``path``."""
    buffer = header["buffers"][index]
    if "uri" not in buffer:
        if binary is None:
            raise SceneError(f"{path}: buffer {index} has no uri and the file has no binary chunk")
        return binary
    return _uri_bytes(buffer["uri"], path)


def _uri_bytes(uri: str, path: pathlib.Path) -> bytes:
    """The bytes a glTF URI names: a base64 ``data:`` URI or a relative file."""
    if uri.startswith("data:"):
        meta, _, payload = uri.partition(",")
        return base64.b64decode(payload) if meta.endswith(";base64") else urllib.parse.unquote_to_bytes(payload)
    file = path.parent / urllib.parse.unquote(uri)
    if not file.is_file():
        raise SceneError(f"{file}: not found")
    return file.read_bytes()


def _image_texture(header: dict, source: int, path: pathlib.Path, binary):
    """Image ``source`` of the file as a Texture (SceneError naming it if unreadable)."""
    image = header["images"][source]
    name = image.get("name") or image.get("uri", "")[:80] or f"image{source}"
    if "uri" in image and not image["uri"].startswith("data:"):
        return read_texture(path.parent / urllib.parse.unquote(image["uri"]), name)
    if "uri" in image:
        data, mime = _uri_bytes(image["uri"], path), image["uri"][5:].partition(";")[0]
    else:
        view = header["bufferViews"][image["bufferView"]]
        start = int(view.get("byteOffset", 0))
        data = _buffer(header, int(view["buffer"]), path, binary)[start : start + int(view["byteLength"])]
        mime = image.get("mimeType", "")
    return read_texture_bytes(data, MIME_SUFFIXES.get(mime, ".png"), f"{path.name}:{name}")


def _texture_source(path, i: int, header: dict, reference: dict):
    """The image index material ``i``'s base colour texture uses, or None (with a
    warning) when it uses something not read."""
    if int(reference.get("texCoord", 0)) != 0:
        log.warning("%s: material %d's baseColorTexture uses TEXCOORD_%s, which is not read; using "
                    "baseColorFactor", path, i, reference.get("texCoord"))
        return None
    if "KHR_texture_transform" in (reference.get("extensions") or {}):
        log.warning("%s: material %d's KHR_texture_transform is not applied", path, i)
    source = header["textures"][int(reference["index"])].get("source")
    if source is None:
        log.warning("%s: material %d's base colour texture has no PNG/JPEG source (an extension?); "
                    "using baseColorFactor", path, i)
    return source


FALLBACK = "using its baseColorFactor"
_MALFORMED = (KeyError, IndexError, TypeError, ValueError, AttributeError)


def _decoded(header: dict, source, path, binary, what: str, strict: bool):
    """Image ``source`` decoded, or None after :func:`missing_asset` (``what`` names the
    material) when it cannot be read or its description is malformed."""
    try:
        return _image_texture(header, int(source), path, binary)
    except SceneError as exc:
        missing_asset(f"{path}: {what}: {exc}", FALLBACK, strict)
    except _MALFORMED as exc:
        missing_asset(f"{path}: {what}: image {str(source)[:20]} is malformed ({type(exc).__name__}: "
                      f"{str(exc)[:80]})", FALLBACK, strict)
    return None


def base_colour_textures(header: dict, path: pathlib.Path, binary, strict: bool) -> tuple:
    """``({material index: texture index}, textures)``: each material's base colour image
    decoded once per image; one that cannot be read warns (or, ``strict``, raises)."""
    by_material, by_source, textures = {}, {}, []
    for i, material in enumerate(header.get("materials") or []):
        reference = _base_colour_texture(material)
        try:
            source = None if reference is None else _texture_source(path, i, header, reference)
        except _MALFORMED as exc:
            log.warning("%s: material %d's baseColorTexture is malformed (%s); %s", path, i, type(exc).__name__,
                        FALLBACK)
            continue
        if source is None:
            continue
        if source not in by_source:
            texture = _decoded(header, source, path, binary, f"material {i}: baseColorTexture", strict)
            by_source[source] = -1 if texture is None else len(textures)
            textures += [] if texture is None else [texture]
        if by_source[source] >= 0:
            by_material[i] = by_source[source]
    return by_material, textures
