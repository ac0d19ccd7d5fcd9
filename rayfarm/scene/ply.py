"""PLY: our reader for binary files, and the texture coordinates, vertex colours and
``TextureFile`` of every PLY file (trimesh reads ASCII geometry and reads past these).

Binary PLY (little or big endian) is read here, without trimesh: :func:`read_header`
parses the header, then each element is a numpy view of the memory-mapped file: the
vertex element is one structured record per vertex, not copied. The common layouts
stay views into the :class:`~rayfarm.scene.parts.MeshPart`: positions that are float
x, y, z alone in the machine's order (float32, :func:`_positions`), and triangles of
machine-order int32 indices (:func:`triangulate`; read a chunk at a time by
:func:`~rayfarm.scene.parts.index_rows`); ``load_mesh`` drops them before it returns.
(So the file stays mapped for the whole load, not only its read: truncated meanwhile,
its pages are gone and the process gets SIGBUS, as during the read before.) The face element is a
fixed-size record too when every face has the same number of corners (a uchar count
and three ints, for triangles), which :meth:`_Body.faces` finds by reading the counts of
the first record and checking that every record repeats them, with no per-face loop
(650-800 MB/s on one core for 4M triangles). Files with mixed polygon sizes walk the
records one by one (:meth:`_Body._walked`, 0.4 s for a million faces; trimesh could not
read those at all). The header's face count is checked against the scene triangle
limit before any of the body is read, and a body shorter (or longer) than the header
says is a SceneError naming the sizes. Polygons are triangulated as trimesh does for
ASCII files (triangles, then quads as (0, 1, 2) and (2, 3, 0), then fans), so a mesh
reads the same in either encoding. Columns are put in the machine's byte order before
the attributes are read (trimesh's big-endian 16-bit colours were not recognised as
ushort and were dropped).

ASCII PLY goes through trimesh (:mod:`rayfarm.scene.mesh`, with ``fix_texture=False``
so its faces index the file's own vertices); its raw elements in
``metadata["_ply_raw"]`` give the attributes. trimesh itself would keep the UVs but drop
the colours of a file that has both, round float colours to 8 bits, and need Pillow for
any texture.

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
import struct

import numpy as np

from rayfarm import limits
from rayfarm.errors import SceneError
from rayfarm.scene import native
from rayfarm.scene.materials import default_material, missing_asset
from rayfarm.scene.parts import MeshPart, corner_values, index_rows
from rayfarm.scene.textures import TextureTable, srgb_to_linear

log = logging.getLogger(__name__)

UV_NAMES = (("texture_u", "texture_v"), ("u", "v"), ("s", "t"))
COLOUR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
INDEX_NAMES = ("vertex_indices", "vertex_index")  # what exporters call a face's corner list
MAX_HEADER_BYTES = 1 << 16
TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
         "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
         "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
BYTE_ORDER = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "="}
_COUNT_CODES = {"u1": "B", "i1": "b", "u2": "H", "i2": "h", "u4": "I", "i4": "i"}  # struct codes of list counts


@dataclasses.dataclass(frozen=True)
class Property:
    """One ``property`` line: a scalar, or a list with its count type."""

    name: str
    type: str  # numpy type code, no byte order
    count_type: str | None = None  # lists only


@dataclasses.dataclass(frozen=True)
class Element:
    """One ``element`` line and its properties."""

    name: str
    count: int
    properties: tuple

    def has_lists(self) -> bool:
        return any(p.count_type for p in self.properties)


@dataclasses.dataclass(frozen=True)
class Ragged:
    """A list property of mixed lengths: every record's values, one after the other."""

    values: np.ndarray
    lengths: np.ndarray  # int64, one per record

    def uniform(self):
        """(n, k) values when every record has k of them, else None."""
        if len(self.lengths) and (self.lengths == self.lengths[0]).all():
            return self.values.reshape(len(self.lengths), -1)
        return None


@dataclasses.dataclass(frozen=True)
class Header:
    """A parsed PLY header: format, elements in file order, where the body starts."""

    format: str  # "ascii", "binary_little_endian" or "binary_big_endian"
    elements: tuple
    body_offset: int

    def element(self, name: str):
        return next((e for e in self.elements if e.name == name), None)


def read_header(path):
    """The header of the PLY file at ``path``, or None when it is not one this module
    parses (trimesh then reads the file, and reports a malformed one its own way)."""
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    end = head.find(b"end_header")
    newline = head.find(b"\n", end)
    if not head.startswith(b"ply") or end < 0 or newline < 0:
        return None
    try:
        return _parse_header(head[:end].decode("latin-1").splitlines(), newline + 1)
    except (ValueError, KeyError, IndexError):
        return None


def _parse_header(lines, body_offset: int):
    """:class:`Header` from the header's lines (before ``end_header``)."""
    fmt, elements = None, []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(Element(words[1], int(words[2]), ()))
        elif words[0] == "property" and words[1] == "list":
            elements[-1] = dataclasses.replace(elements[-1], properties=elements[-1].properties + (
                Property(words[4], TYPES[words[3]], TYPES[words[2]]),))
        elif words[0] == "property":
            elements[-1] = dataclasses.replace(elements[-1], properties=elements[-1].properties + (
                Property(words[2], TYPES[words[1]]),))
        else:
            raise ValueError(f"unknown header line {line[:40]!r}")
    if fmt not in BYTE_ORDER or any(e.count < 0 for e in elements):
        raise ValueError(f"format {fmt!r}")
    return Header(fmt, tuple(elements), body_offset)


def check_size(path, header) -> None:
    """The scene triangle limit on the header's face count (each face is at least one
    triangle), before the body is read."""
    face = header.element("face") if header is not None else None
    if face is not None:
        limits.check_scene_triangles(face.count, str(path))


def read_binary(path, header: Header, strict: bool = False):
    """A binary PLY file as a :class:`~rayfarm.scene.parts.MeshPart`, or None when its
    layout is one this reader does not take (trimesh then reads it)."""
    path = pathlib.Path(path)
    vertex_element, face_element = header.element("vertex"), header.element("face")
    if not _readable(vertex_element, face_element):
        return None
    body = _Body(path, header)
    vertices = faces = None
    for element in header.elements:
        if element is vertex_element:
            vertices = body.fixed(element)
        elif element is face_element:
            faces = body.faces(element)
        elif element.has_lists():
            if vertices is None or faces is None:
                return None  # cannot skip it to reach ours
            break
        else:
            body.fixed(element)
    else:
        body.check_end()
    return _mesh_part(path, vertices, faces, face_element, strict)


def _readable(vertex: Element, face: Element) -> bool:
    """Whether this reader takes the file: vertices of scalars with x, y and z, a face
    corner list, integer list counts, no property named twice."""
    if vertex is None or face is None or vertex.has_lists() or _index_property(face) is None:
        return False
    names = [p.name for p in vertex.properties]
    return ({"x", "y", "z"} <= set(names) and len(set(names)) == len(names)
            and len({p.name for p in face.properties}) == len(face.properties)
            and all(p.count_type in _COUNT_CODES for p in face.properties if p.count_type))


def _index_property(face: Element):
    """The face element's corner list: its only list, or the one named as exporters name it."""
    lists = [p for p in face.properties if p.count_type]
    if len(lists) == 1:
        return lists[0]
    return next((p for p in lists if p.name in INDEX_NAMES), None)


class _Body:
    """The file after the header, memory-mapped, read element by element in order."""

    def __init__(self, path, header: Header):
        self.path, self.order = path, BYTE_ORDER[header.format]
        self.buf = np.memmap(path, dtype=np.uint8, mode="r")
        self.offset = header.body_offset

    def _view(self, dtype: np.dtype, count: int, element: Element) -> np.ndarray:
        """``count`` records of ``dtype`` at the current offset; SceneError if the file ends first."""
        need = count * dtype.itemsize
        if self.offset + need > len(self.buf):
            raise SceneError(f"{self.path}: truncated binary PLY: element {element.name!r} needs {need:,} bytes at "
                             f"offset {self.offset:,} (header: {element.count:,} records of {dtype.itemsize} bytes), "
                             f"the file has {len(self.buf) - self.offset:,}")
        records = np.frombuffer(self.buf, dtype, count, self.offset)
        self.offset += need
        return records

    def fixed(self, element: Element) -> np.ndarray:
        """The records of an element of scalar properties."""
        dtype = np.dtype([(p.name, self.order + p.type) for p in element.properties])
        return self._view(dtype, element.count, element)

    def faces(self, element: Element) -> dict:
        """``{property name: values}`` of the face element: (n, k) arrays when every face
        has the same list lengths, else :class:`Ragged` lists."""
        if element.count == 0:
            return {p.name: np.zeros((0, 3), self.order + p.type) for p in element.properties}
        dtype = self._record_dtype(element, self.offset)
        if self.offset + element.count * dtype.itemsize <= len(self.buf):
            records = np.frombuffer(self.buf, dtype, element.count, self.offset)
            if all((records[f"{p.name} count"] == records[f"{p.name} count"][0]).all()
                   for p in element.properties if p.count_type):
                self.offset += element.count * dtype.itemsize
                return {p.name: records[p.name] for p in element.properties}
        return self._walked(element)

    def _record_dtype(self, element: Element, at: int) -> np.dtype:
        """The layout of the record at ``at``, its list lengths read from the file."""
        fields = []
        for p in element.properties:
            if p.count_type:
                size = np.dtype(p.count_type).itemsize
                if at + size > len(self.buf):
                    self._truncated(element, at)
                count = int(np.frombuffer(self.buf, self.order + p.count_type, 1, at)[0])
                fields += [(f"{p.name} count", self.order + p.count_type), (p.name, self.order + p.type, (count,))]
                at += size + count * np.dtype(p.type).itemsize
            else:
                fields.append((p.name, self.order + p.type))
                at += np.dtype(p.type).itemsize
        return np.dtype(fields)

    def _walked(self, element: Element) -> dict:
        """:meth:`faces` for lists of mixed lengths: one Python step per record (the next
        record starts where this one's lists end), then one gather per property."""
        data = bytes(self.buf[self.offset:])  # plain bytes: a memmap's items are slow to index
        if [p.count_type for p in element.properties] == ["u1"]:
            return self._walked_counts(element, data)
        layout = [(p.name, np.dtype(p.type).itemsize,
                   struct.Struct(self.order + _COUNT_CODES[p.count_type]) if p.count_type else None)
                  for p in element.properties]
        starts = {name: [] for name, _, _ in layout}
        counts = {name: [] for name, _, count in layout if count}
        at = 0
        try:
            for _ in range(element.count):
                for name, size, count in layout:
                    if count is None:
                        starts[name].append(at)
                        at += size
                    else:
                        n = count.unpack_from(data, at)[0]
                        starts[name].append(at + count.size)
                        counts[name].append(n)
                        at += count.size + n * size
        except struct.error:
            self._truncated(element, self.offset + at)
        if at > len(data):
            self._truncated(element, self.offset + at)
        self.offset += at
        return {p.name: _gathered(data, self.order + p.type, starts[p.name], counts.get(p.name))
                for p in element.properties}

    def _walked_counts(self, element: Element, data: bytes) -> dict:
        """:meth:`_walked` for the usual layout, one list with a uchar count (Blender's,
        trimesh's): the loop reads only the counts (0.4 s for a million mixed faces)."""
        p = element.properties[0]
        # Each record takes a byte at least: a header promising more than the file holds
        # runs out of data (truncated), not out of memory.
        size, counts, at = np.dtype(p.type).itemsize, bytearray(min(element.count, len(data))), 0
        try:
            for i in range(element.count):
                counts[i] = data[at]
                at += 1 + data[at] * size
        except IndexError:  # past the data, or past len(data) records
            self._truncated(element, self.offset + at)
        if at > len(data):
            self._truncated(element, self.offset + at)
        self.offset += at
        lengths = np.frombuffer(counts, np.uint8).astype(np.int64)
        starts = np.cumsum(1 + lengths * size) - lengths * size  # just past each count
        return {p.name: _gathered(data, self.order + p.type, starts, lengths)}

    def _truncated(self, element: Element, at: int):
        raise SceneError(f"{self.path}: truncated binary PLY: the file ends at byte {len(self.buf):,}, inside "
                         f"element {element.name!r} ({element.count:,} records from offset {self.offset:,}; "
                         f"reading at {at:,})")

    def check_end(self) -> None:
        """Bytes after the last element mean the header's counts do not describe the body."""
        if self.offset != len(self.buf):
            raise SceneError(f"{self.path}: binary PLY has {len(self.buf) - self.offset:,} bytes after its last "
                             f"element (header counts do not match the body: corrupt file?)")


def _gathered(data: bytes, dtype: str, starts: list, counts):
    """The values at byte offsets ``starts`` of ``data``: one each (``counts`` None), or
    ``counts[i]`` consecutive ones each (a :class:`Ragged`). Offsets need not be aligned:
    each is read from the view of ``data`` that starts at its remainder."""
    itemsize = np.dtype(dtype).itemsize
    starts = np.asarray(starts, dtype=np.int64)
    lengths = np.ones(len(starts), np.int64) if counts is None else np.asarray(counts, dtype=np.int64)
    first = np.cumsum(lengths) - lengths
    offsets = np.repeat(starts - itemsize * first, lengths) + itemsize * np.arange(int(lengths.sum()))
    values = np.empty(len(offsets), dtype)
    for r in range(itemsize):
        at = np.flatnonzero(offsets % itemsize == r)
        view = np.frombuffer(data, dtype, (len(data) - r) // itemsize, r)
        values[at] = view[(offsets[at] - r) // itemsize]
    return values if counts is None else Ragged(values, lengths)


def _mesh_part(path, vertices: np.ndarray, faces: dict, face_element: Element, strict: bool) -> MeshPart:
    """Triangles, the one material and the attributes of a read binary file."""
    positions = _positions(vertices)
    corners = faces[_index_property(face_element).name]
    triangles = triangulate(corners)
    if len(triangles) == 0:
        raise SceneError(f"{path}: no triangles: empty mesh")
    limits.check_scene_triangles(len(triangles), str(path))
    low, high = _index_range(triangles)
    if low < 0 or high >= len(positions):
        raise SceneError(f"{path}: face index out of range ({low}..{high} for {len(positions)} vertices)")
    native = {name: _native(vertices[name]) for name in vertices.dtype.names}
    vertex = {"properties": native, "data": native}
    face = {"properties": {p.name: p for p in face_element.properties},
            "data": {name: _native(v if isinstance(v, np.ndarray) else v.uniform()) for name, v in faces.items()}}
    uv, colour = corner_attributes(path, {"vertex": vertex, "face": face}, len(positions), triangles)
    material, textures = ply_material(path, strict)
    return MeshPart(positions, triangles, np.zeros(len(triangles), np.int32), [material], uv, colour, list(textures))


def _index_range(triangles: np.ndarray) -> tuple:
    """``(min, max)`` corner index, a chunk of :func:`~rayfarm.scene.parts.index_rows` at a
    time (the file's int32 are unaligned), or by :mod:`~rayfarm.scene.native` in place."""
    lib = native.library()
    if lib is not None and native.corner_layout(triangles) is not None:
        return native.index_range(lib, triangles)
    step = 1 << 16
    lows, highs = [], []
    for i in range(0, len(triangles), step):
        block = index_rows(triangles, slice(i, i + step))
        lows.append(int(block.min()))
        highs.append(int(block.max()))
    return min(lows), max(highs)


def _positions(vertices: np.ndarray) -> np.ndarray:
    """``(v, 3)`` positions of the vertex records: float32 when the file's x, y and z are
    (float64 holds them exactly, and every use widens them so: see
    :class:`~rayfarm.scene.parts.MeshPart`), and then the records themselves, not copied,
    when they are nothing but x, y, z in the machine's order; float64 otherwise."""
    columns = [vertices[c] for c in "xyz"]
    if any(c.dtype.kind != "f" or c.dtype.itemsize != 4 for c in columns):
        return np.stack(columns, axis=1).astype(np.float64)
    native = np.dtype([(c, "=f4") for c in "xyz"])
    if vertices.dtype == native:
        return vertices.view(np.float32).reshape(-1, 3)
    positions = np.empty((len(vertices), 3), np.float32)
    for k, column in enumerate(columns):
        positions[:, k] = column
    return positions


def _native(values):
    """``values`` in the machine's byte order (a big-endian ushort is still a ushort to
    :func:`_colours`); None stays None (a list of mixed lengths)."""
    return None if values is None else values.astype(values.dtype.newbyteorder("="), copy=False)


def triangulate(corners) -> np.ndarray:
    """(t, 3) triangles of a face list (for triangles of machine-order int32 indices, the
    common layout, ``corners`` itself; int64 otherwise), in trimesh's order for PLY
    (``trimesh.geometry.triangulate_quads``): triangles, then every quad's (0, 1, 2), then
    every quad's (2, 3, 0), then the fans (0, k, k+1) of larger polygons; faces of fewer
    than 3 corners are dropped. ``corners``: an (n, k) array or a :class:`Ragged`."""
    if isinstance(corners, np.ndarray):
        if corners.shape[1] == 3 and corners.dtype == np.dtype("=i4"):
            return corners  # the records' own int32, not copied (read by parts.index_rows)
        corners = corners.astype(np.int64, copy=False)
        if corners.shape[1] == 3:
            return corners
        if corners.shape[1] == 4:
            return np.concatenate([corners[:, [0, 1, 2]], corners[:, [2, 3, 0]]])
        corners = Ragged(corners.reshape(-1), np.full(len(corners), corners.shape[1], np.int64))
    flat, sizes = corners.values.astype(np.int64, copy=False), corners.lengths
    first = np.cumsum(sizes) - sizes
    tris = flat[first[sizes == 3, None] + np.arange(3)]
    quads = flat[first[sizes == 4, None] + np.arange(4)]
    big = np.flatnonzero(sizes > 4)
    per_fan = sizes[big] - 2
    fan_face = np.repeat(big, per_fan)
    k = np.arange(len(fan_face)) - np.repeat(np.cumsum(per_fan) - per_fan, per_fan)
    base = first[fan_face]
    fans = np.stack([flat[base], flat[base + k + 1], flat[base + k + 2]], axis=1)
    return np.concatenate([tris, quads[:, [0, 1, 2]], quads[:, [2, 3, 0]], fans])


# --------------------------------------------------------------------------- attributes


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
        if data is None:  # lists of mixed lengths
            raise ValueError("not 6 values a face")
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
    """:func:`corner_attributes` of a trimesh PLY geometry (ASCII files), from the raw
    elements trimesh keeps."""
    raw = (getattr(geometry, "metadata", None) or {}).get("_ply_raw") or {}
    return corner_attributes(path, raw, len(geometry.vertices), faces)


def corner_attributes(path, raw: dict, n_vertices: int, faces: np.ndarray) -> tuple:
    """``(uv, vertex_colour)`` per corner, float32 ``(t, 3, 2)`` and ``(t, 3, 3)`` or None,
    from the raw elements (``{"vertex": {"properties", "data"}, "face": ...}``) of a file
    whose ``faces`` index its ``n_vertices`` vertices."""
    vertex = raw.get("vertex") or {}
    uv = _face_texcoords(path, raw, len(faces))
    columns = _vertex_columns(vertex, UV_NAMES)
    if uv is None and columns and len(columns[0]) == n_vertices:
        uv = corner_values(np.stack(columns, axis=1), faces)
    columns = _vertex_columns(vertex, COLOUR_NAMES)
    colours = _colours(path, columns) if columns and len(columns[0]) == n_vertices else None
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
