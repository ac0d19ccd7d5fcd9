"""Our own Wavefront OBJ reader: positions, texture coordinates, polygon faces and
``usemtl`` groups, with the ``map_Kd`` textures of the materials the faces use.

Why not trimesh for OBJ: trimesh 5.2.5 reads the McGuire Cornell boxes
(CornellBox-Original, -Mirror, -Empty-*) with the right face count but the wrong
geometry (bbox max x 0.13 instead of 1.0; see the manifest's
``trimesh_geometry_correct: false``). It misplaces the walls of CornellBox-Glossy and
-Glossy-Floor too, although the manifest marks those correct: there the bbox happens
to come out right (tests/scene/test_mesh.py). Two things in those files trip it:

* ``v<TAB>x y z`` lines: its vertex regex wants a space after ``v``, so those
  positions are silently skipped and every later index points at the wrong vertex;
* negative (relative) face indices ``f -4 -3 -2 -1``, which per the OBJ spec count
  back from the positions defined *so far*. With the tabs replaced by spaces trimesh
  is still wrong on CornellBox-Original (bbox (-0.71, 0, -0.67)..(0.23, 1.98, 0.16),
  checked with trimesh 5.2.5), so its relative-index handling is off as well.

What a file means (both readers below): tokens are split on any whitespace (tabs,
CRLF); negative indices count back from the ``v`` lines seen before the face; polygons
are fan-triangulated (0, k, k+1); every index is checked. It is used for every OBJ
file, so OBJ behaviour never depends on the library.

Three readers, one meaning:

* **The C reader** (:func:`_read_native`, C in :mod:`rayfarm.scene.native`) reads the
  layouts that exporters, generators and converters write: ``v`` and ``vt`` lines of
  decimals (with exponents too; each float()'s nearest double), polygon faces
  of ``p``, ``p/t``, ``p/t/n`` and ``p//n`` corners (negative indices too), ``usemtl``,
  ``mtllib``, the statements read past (``vn``, ``g``, ``o``, ``s``, ...), comments and
  blank lines, all in printable ASCII, a block of lines at a time (two passes: counts,
  then values; the file is never in memory whole); on the first line of anything else
  (``inf``, a hexadecimal float, a leading blank, a non-ASCII byte, an index out of range, ...)
  it returns None and the bulk reader reads the file. Where the C library is not built,
  the bulk reader reads every file.

* **The bulk reader** (:func:`_read_bulk`) reads the file once and never loops over
  lines in Python: numpy finds the line ends and classifies each line by its first
  bytes. The two layouts of big files, ``v`` lines of fixed-point decimals such as
  ``%.6f`` and ``f a b c`` triangles, are read a piece of lines at a time, each number
  from the 8-byte word its digits end in (:func:`_short_fixed_point`,
  :func:`_short_triangles`: about 0.2 s each for a 160 MB, 4M-triangle file). Other
  layouts go through ``np.fromstring``: all ``v`` lines in one call (fixed-point
  decimals as integers, then one exact division: :func:`_fixed_point`), all ``f`` lines
  in another, with the keyword turned into a 0 that marks where each face begins. Only
  the rare other statements (``usemtl``, ``mtllib``, ...) are read one by one.
* **The reference reader** (:func:`_read_reference`) tokenises line by line in Python
  (10-20 MB/s): the reader this module always had.

The bulk reader reads a file only when it can promise the reference's result; on
anything it does not know (any error, a statement after leading whitespace, a comment
at the end of a ``v`` line, a control character that ``str.splitlines`` breaks at, ...)
it stops (:class:`_NotBulk`) and the reference reads the file. So every error message
is the reference's, with its line number, and tests compare the two readers bit for
bit on every shared scene.

Texture coordinates: ``vt u [v [w]]`` (``v`` defaults to 0, ``w`` is ignored), indexed
by the second field of a face corner (``v/vt``, ``v/vt/vn``), negative indices counting
back from the ``vt`` lines so far, like positions. A corner that names none
(``v``, ``v//vn``) gets ``(0, 0)``; so do the corners of faces before the first ``vt``
line. Textures are read only for materials some face uses, each file once, relative to
the MTL's folder; a missing library or texture is a warning unless ``strict``
(:func:`rayfarm.scene.materials.missing_asset`).
"""

import dataclasses
import logging
import pathlib
import re
import warnings

import numpy as np

from rayfarm import limits
from rayfarm.errors import SceneError
from rayfarm.scene import native
from rayfarm.scene.materials import (DEFAULT_MATERIAL_NAME, FALLBACK_GREY, Material, default_material,
                                     missing_asset, read_mtl)
from rayfarm.scene.parts import MeshPart
from rayfarm.scene.textures import TextureTable

log = logging.getLogger(__name__)

# Statements of the OBJ format we read past (free-form geometry, grouping, display).
# Anything else on a non-comment line means the file is not what it claims to be.
_IGNORED = frozenset(
    "vn vp l p g o s mg maplib usemap lod shadow_obj trace_obj ctech stech bevel c_interp d_interp "
    "cstype deg bmat step curv curv2 surf parm trim hole scrv sp end con".split()
)


# Error messages quote at most this much of the file: enough to find the line, never
# a dump of whatever the file holds.
EXCERPT_CHARS = 32


def read_obj(path, strict: bool = False) -> MeshPart:
    """Parse an OBJ file into a :class:`~rayfarm.scene.parts.MeshPart`: float64 positions and corners,
    int32 material indices, materials, per-corner UVs when the file has ``vt`` lines, and
    the textures of the used materials (``strict``: a missing MTL or texture is an error)."""
    path = pathlib.Path(path)
    faces = _read_native(path)
    if faces is None:
        data = _file_bytes(path)
        try:
            faces = _read_bulk(path, data)
        except _NotBulk as why:
            log.debug("%s: read line by line (%s)", path, why)
            faces = _read_reference(path, data)
    return _mesh_part(path, faces, strict)


def _read_native(path) -> "_Faces | None":
    """The file by the C reader of :mod:`~rayfarm.scene.native`, a block of lines at a
    time (no copy of the file in memory), where it is in the layouts that exporters and
    generators write (``v``, ``vt``, polygon faces with ``p/t/n`` corners and negative
    indices, ``usemtl``, ``mtllib``, normals, groups, comments; native.c's rf_obj_read says
    exactly which); None for any other file, and where the C reader is not built (the
    bulk reader then reads it, to the same bits)."""
    lib = native.library()
    if lib is None:
        return None
    counts = native.obj_counts(lib, path)
    if counts is None:
        return None
    n_f = int(counts[native.OBJ_F])
    if n_f == 0 or int(counts[native.OBJ_CORNERS]) - 2 * n_f > limits.MAX_SCENE_TRIANGLES:
        return None  # over the limit: the bulk reader says so, after its own checks of the bytes
    read = native.obj_read(lib, path, counts)
    if read is None:
        return None
    # read-only broadcasts: no 8 bytes a face for what every face has
    sizes = np.broadcast_to(np.int64(3), n_f) if read.sizes is None else read.sizes.astype(np.int64)
    names, face_material = _usemtl_slots(read.usemtl_faces, read.usemtl_text, n_f)
    mtllibs = [name for text in read.mtllib_text for name in text.decode("ascii").split()]
    uv = None
    if read.first_uv_corner >= 0:  # a face after a vt line; row -1 is (0, 0), a corner without vt
        if not (np.abs(read.uv_table) <= np.finfo(np.float32).max).all():
            return None  # past float32: the reference names the line
        table = np.concatenate([read.uv_table, np.zeros((1, 2))]).astype(np.float32)
        uv = np.take(table, read.uv_corners, axis=0)
    return _Faces(read.positions, read.corners, sizes, face_material, names, mtllibs, uv)


def _usemtl_slots(faces_before: np.ndarray, texts: list, n_faces: int) -> tuple:
    """``(material names in first-use order, int64 slot of each face, -1 before any
    usemtl)`` of the C reader's usemtl lines (the faces before each, and its text after
    the keyword), named as the reference names them."""
    if not texts:
        return [], np.broadcast_to(np.int64(-1), n_faces)
    names, slot_of, slots = [], {}, [-1]
    for text in texts:
        name = " ".join(text.decode("ascii").split()) or DEFAULT_MATERIAL_NAME
        if name not in slot_of:
            slot_of[name] = len(names)
            names.append(name)
        slots.append(slot_of[name])
    bounds = np.concatenate([[0], faces_before, [n_faces]])
    return names, np.repeat(np.asarray(slots, np.int64), np.diff(bounds))


def _file_bytes(path: pathlib.Path) -> bytes:
    """The file's bytes. Read, not memory-mapped: a map would save a copy (0.1 s of a
    160 MB file), but a file truncated while it is read would kill the process with
    SIGBUS instead of raising a clear error."""
    return pathlib.Path(path).read_bytes()


@dataclasses.dataclass
class _Faces:
    """What each reader makes of a file, before triangulation and materials."""

    positions: np.ndarray  # float64 (n, 3), every "v" line, finite
    index: np.ndarray  # int64 (corners,): zero-based position of every face corner, checked (int32: the C reader)
    sizes: np.ndarray  # int64 (faces,): corners per face, >= 3
    face_material: np.ndarray  # int64 (faces,): slot in material_names, -1 before any usemtl
    material_names: list  # usemtl names in first-use order
    mtllibs: list  # mtllib names as written, in order
    uv: np.ndarray | None  # float32 (corners, 2) or None (no face after a "vt" line)


def _mesh_part(path, faces: _Faces, strict: bool) -> MeshPart:
    """Triangles, materials and textures of a read file."""
    materials, per_face, material_lib = _materials(path, faces, faces.face_material, strict)
    if _one_slot(faces.face_material):
        used = per_face[:1]
    else:
        used = np.flatnonzero(np.bincount(per_face, minlength=len(materials)))
    materials, textures = _textures(materials, material_lib, used, strict)
    if (faces.sizes == 3).all():  # no polygons: the corners are the triangles already
        material_index, corners = per_face, faces.index.reshape(-1, 3)
        uv = None if faces.uv is None else faces.uv.reshape(-1, 3, 2)
    else:
        slots, face_of_tri = _fan_triangulate(faces.sizes, np.cumsum(faces.sizes) - faces.sizes)
        material_index, corners = per_face[face_of_tri], faces.index[slots]
        uv = None if faces.uv is None else faces.uv[slots]
    return MeshPart(faces.positions, corners, material_index.astype(np.int32, copy=False), materials, uv, None,
                    textures)


def _check_size(path, sizes) -> None:
    """The scene triangle limit, as soon as the faces' corner counts are known."""
    limits.check_scene_triangles(int(np.sum(sizes, dtype=np.int64)) - 2 * len(sizes), str(path))


def _fan_triangulate(sizes, starts):
    """Corner slots (t, 3) of the fan (0, k, k+1) of each polygon, and the face of each."""
    per_face = sizes - 2
    face_of_tri = np.repeat(np.arange(len(sizes)), per_face)
    first_tri = np.concatenate([[0], np.cumsum(per_face)[:-1]])
    k = np.arange(len(face_of_tri)) - first_tri[face_of_tri]
    base = starts[face_of_tri]
    return np.stack([base, base + k + 1, base + k + 2], axis=1), face_of_tri


# --------------------------------------------------------------------------- bulk reader


class _NotBulk(Exception):
    """The bulk reader cannot promise the reference reader's result for this file."""


# Line kinds, from a line's first bytes.
_OTHER, _SKIP, _V, _VT, _F = 0, 1, 2, 3, 4
# One-letter statements of _IGNORED (groups, smoothing, lines, points), by first byte.
_SKIPPED_LETTER = np.zeros(256, bool)
_SKIPPED_LETTER[list(b"goslp")] = True

# Bytes str.splitlines breaks a line at besides "\n" and "\r" (and \x1f, which str.split
# splits at): the bulk reader knows lines by "\n" alone, so these go to the reference.
_ODD_CONTROLS = (b"\x0b", b"\x0c", b"\x1c", b"\x1d", b"\x1e", b"\x1f")
_UNICODE_BREAKS = ("\x85", "\u2028", "\u2029")

# Fixed-point decimals: at most 15 places, so 10**places is exact and so is the mantissa
# of any value with up to 15 significant digits (< 2**53, the fast path of Clinger 1990).
_MAX_PLACES = 15
_EXACT_MANTISSA = 2**53
_FACE_KEYWORD = bytes.maketrans(b"f/", b"0 ")  # "f" becomes the 0 that starts a face
_VERTEX_KEYWORD = bytes.maketrans(b"v", b" ")


@dataclasses.dataclass
class _Lines:
    """Where each line of the file is and what it is."""

    data: bytes  # the whole file
    ends: np.ndarray  # _offset_dtype: each line's "\n" (or the end of the file)
    kind: np.ndarray  # uint8: _OTHER, _SKIP, _V, _VT or _F

    # No array of line starts: each is one past the line before's end, and the readers
    # take only the starts they use (a 4M-triangle file's were 48 MB of fresh memory).

    @property
    def starts(self) -> np.ndarray:
        """The first byte of every line, as ``ends`` (a new array)."""
        return self.starts_of(0, len(self.ends))

    def starts_of(self, first: int, stop: int) -> np.ndarray:
        """The first byte of each of the lines ``first`` to ``stop - 1``, as ``ends``."""
        if first > 0 or stop == 0:
            return self.ends[first - 1:stop - 1] + 1
        return np.concatenate([np.zeros(1, self.ends.dtype), self.ends[:stop - 1] + 1])

    def starts_at(self, which: np.ndarray) -> np.ndarray:
        """The first byte of each line in ``which`` (line numbers, 0-based), as ``ends``."""
        return np.where(which > 0, self.ends[which - 1] + 1, 0)


def _read_bulk(path, data) -> _Faces:
    """The file read with whole-file numpy passes (module doc); :class:`_NotBulk` when it
    cannot promise the reference's result. ``data``: the file's bytes."""
    encoding = _encoding(data)
    if b"\r" in data:
        if data.count(b"\r") != data.count(b"\r\n"):
            data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")  # old Mac line ends, as splitlines
    lines = _lines(data)
    face_lines = np.flatnonzero(lines.kind == _F)
    if not len(face_lines):
        raise _NotBulk("no faces")  # the reference says so
    limits.check_scene_triangles(len(face_lines), str(path))  # at least one triangle a face
    names, used_at, slots, mtllibs = _statements(lines, encoding)
    positions = _vertex_lines(lines)
    sizes, corner_v, corner_vt = _face_lines(lines, len(face_lines))
    _check_size(path, sizes)
    before = _defined_before(lines, _V, face_lines, sizes) if (corner_v < 0).any() else 0
    index = _resolved(corner_v, before, len(positions), "position")
    uv = _bulk_uvs(lines, face_lines, sizes, corner_vt)
    return _Faces(positions, index, sizes, _face_slots(used_at, slots, face_lines), names, mtllibs, uv)


def _encoding(data) -> str:
    """The text encoding the reference would decode the file with; :class:`_NotBulk` for
    NUL bytes (the reference's error) and line breaks other than CR and LF."""
    ascii_only, plain = _byte_classes(data)
    if not plain:  # some control byte besides "\n": which, if any, is one of those
        if b"\0" in data:
            raise _NotBulk("NUL bytes")
        for control in _ODD_CONTROLS:
            if data.find(control) >= 0:
                raise _NotBulk(f"control character {control!r}")
    if ascii_only:
        return "ascii"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        if data.find(b"\x85") >= 0:  # NEL in Latin-1: a line break to str.splitlines
            raise _NotBulk("Latin-1 NEL") from None
        return "latin-1"
    if any(c in text for c in _UNICODE_BREAKS):
        raise _NotBulk("Unicode line break")
    return "utf-8"


# Whole-file passes go this many bytes (or lines) at a time: their temporaries stay in the
# cache and none is the size of the file (a 160 MB file's first pass made a 160 MB mask).
PASS_STEP = 1 << 20
LINE_STEP = 1 << 16


def _byte_classes(data) -> tuple:
    """``(every byte below 128, every byte below 32 a "\n")`` of a bytes-like object,
    PASS_STEP bytes at a time: one numpy pass where the seven searches for NUL and the
    odd controls took twice as long (they run only when the second is False)."""
    buf = np.frombuffer(data, np.uint8)
    ascii_only = plain = True
    for i in range(0, len(buf), PASS_STEP):
        chunk = buf[i:i + PASS_STEP]
        ascii_only = ascii_only and bool(chunk.max() < 128)
        plain = plain and np.count_nonzero(chunk < 32) == np.count_nonzero(chunk == ord("\n"))
    return ascii_only, plain


def _lines(data) -> _Lines:
    """Line ends and kinds, the kinds from the bytes at each line's start."""
    buf = np.frombuffer(data, np.uint8)
    steps = range(0, len(buf), PASS_STEP)
    # counted first, so that the ends are written once into their array (a list of
    # pieces and their concatenation were twice the memory, 8 bytes a line each)
    counts = [int(np.count_nonzero(buf[i:i + PASS_STEP] == ord("\n"))) for i in steps]
    unterminated = bool(data) and data[-1:] != b"\n"
    ends = np.empty(sum(counts) + unterminated, _offset_dtype(len(data)))
    at = 0
    for i, count in zip(steps, counts):
        ends[at:at + count] = np.flatnonzero(buf[i:i + PASS_STEP] == ord("\n")) + i
        at += count
    if unterminated:
        ends[-1] = len(data)
    lines = _Lines(data, ends, np.empty(len(ends), np.uint8))
    for i in range(0, len(ends), LINE_STEP):
        lines.kind[i:i + LINE_STEP] = _kinds(buf, lines.starts_of(i, min(i + LINE_STEP, len(ends))))
    return lines


def _offset_dtype(size: int):
    """The dtype of the line ends of a file of ``size`` bytes: int32 below 2 GB (half the
    fresh memory of int64, 24 MB of a 4M-triangle file), with room for the ``+ 1`` of
    a line start and the small offsets of a piece (:func:`_pieces`) without overflow."""
    return np.int32 if size < 2**31 - 2**20 else np.int64


def _kinds(buf: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The kind of each line starting at ``starts``, from its first bytes: "v " and "f "
    lines (nearly every line of a big file) in three passes, the others by
    :func:`_other_kinds`."""
    last = max(len(buf) - 1, 0)
    first, second = buf[starts], buf[np.minimum(starts + 1, last)]
    kind = np.where(first == ord("f"), np.uint8(_F), np.uint8(_V))
    other = np.flatnonzero((second != ord(" ")) | ((first != ord("f")) & (first != ord("v"))))
    if len(other):
        kind[other] = _other_kinds(buf, starts[other], first[other], second[other])
    return kind


def _other_kinds(buf: np.ndarray, starts: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The kind of each line starting at ``starts`` with bytes ``first``, ``second``."""
    last = max(len(buf) - 1, 0)
    space = _is_space(second)
    kind = np.zeros(len(starts), np.uint8)
    kind[(first == ord("f")) & space] = _F
    skip = (first == ord("#")) | (first == ord("\n")) | ((first == ord("\r")) & (second == ord("\n")))
    kind[skip | (_SKIPPED_LETTER[first] & space)] = _SKIP
    v = np.flatnonzero(first == ord("v"))  # v, vt, vn, vp: the third byte decides
    second, third = second[v], buf[np.minimum(starts[v] + 2, last)]
    kind[v[_is_space(second)]] = _V
    kind[v[(second == ord("t")) & _is_space(third)]] = _VT
    kind[v[((second == ord("n")) | (second == ord("p"))) & _is_space(third)]] = _SKIP
    return kind


def _is_space(b: np.ndarray) -> np.ndarray:
    """Bytes that end a keyword: space, tab, CR, LF (the other controls never get here)."""
    return (b == 32) | (b == 9) | (b == 13) | (b == 10)


def _statements(lines: _Lines, encoding: str) -> tuple:
    """``(usemtl names in first-use order, line of each usemtl, its slot, mtllib names)``
    from the lines that are neither geometry nor skipped, read one by one as the reference
    reads them; any other statement there is :class:`_NotBulk`."""
    names, slot_of, used_at, slots, mtllibs = [], {}, [], [], []
    for i in np.flatnonzero(lines.kind == _OTHER).tolist():
        parts = lines.data[int(lines.starts_at(i)):lines.ends[i]].decode(encoding).split()
        if not parts or parts[0][0] == "#":
            continue
        key = parts[0]
        if key == "usemtl":
            name = " ".join(parts[1:]) or DEFAULT_MATERIAL_NAME
            if name not in slot_of:
                slot_of[name] = len(names)
                names.append(name)
            used_at.append(i)
            slots.append(slot_of[name])
        elif key == "mtllib":
            mtllibs.extend(parts[1:])
        elif key not in _IGNORED:  # unknown, or v/vt/f after leading whitespace
            raise _NotBulk(f"line {i + 1}: {key[:20]!r}")
    return names, np.asarray(used_at, dtype=np.int64), slots, mtllibs


def _face_slots(used_at: np.ndarray, slots: list, face_lines: np.ndarray) -> np.ndarray:
    """Per face, the material slot in force: that of the last usemtl line before it, -1
    before any."""
    if not slots:
        return np.broadcast_to(np.int64(-1), len(face_lines))  # read-only, no 8 bytes a face
    slot = np.append(np.asarray(slots, dtype=np.int64), -1)  # [-1]: before the first usemtl
    return slot[np.searchsorted(used_at, face_lines) - 1]


def _block(lines: _Lines, kind: int) -> tuple:
    """``(bytes, line numbers)``: every line of ``kind`` joined, each ending in its "\\n"
    (one copy: consecutive lines are one slice), and their 0-based line numbers."""
    which = np.flatnonzero(lines.kind == kind)
    if not len(which):
        return b"", which
    cut = np.flatnonzero(np.diff(which) != 1) + 1
    first, last = which[np.r_[0, cut]], which[np.r_[cut - 1, len(which) - 1]]
    view, begins, ends = memoryview(lines.data), lines.starts_at(first).tolist(), (lines.ends[last] + 1).tolist()
    return b"".join([view[a:b] for a, b in zip(begins, ends)]), which


def _check_keywords(block: bytes, keyword: bytes, n: int) -> None:
    """:class:`_NotBulk` unless the keyword letter of the block's ``n`` lines is in it only
    as their keyword: the parsers below turn every one into a separator or a mark, so
    "f 1 2 3f" read as the face 1 2 30 and "v 1.0 2.0 v3.0" as 1 2 3, where the
    reference reports a bad index or coordinate."""
    if block.count(keyword) != n:
        raise _NotBulk(f"a stray {keyword.decode()!r} in the {keyword.decode()} lines")


def _numbers(text: bytes, dtype) -> np.ndarray:
    """Every whitespace-separated number of ``text``, parsed in C; :class:`_NotBulk` at
    anything else (older numpy warns there, newer raises)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            raise _NotBulk(f"not a number in {text[:40]!r}...") from None


def _vertex_lines(lines: _Lines) -> np.ndarray:
    """(n, 3) float64 positions of the ``v`` lines, finite."""
    positions = _short_fixed_point(lines)
    if positions is not None:
        return positions
    block, which = _block(lines, _V)
    if not len(which):
        return np.zeros((0, 3))
    _check_keywords(block, b"v", len(which))
    length = lines.ends[which] - lines.starts_at(which)
    start = np.cumsum(length + 1) - (length + 1)  # each line's start in the block
    positions = _fixed_point(block, start, start + length)
    if positions is None:
        positions = _leading_numbers(block.replace(b"v", b"nan"), len(which), 3)
    if not np.isfinite(positions).all():
        raise _NotBulk("a non-finite position")  # the reference names its line
    return positions


def _fixed_point(block: bytes, line_start, line_end):
    """(n, 3) float64 from ``v`` lines of exactly three decimals with the same number of
    places each (``%.6f`` and the like), or None for any other layout.

    ``m / 10**places`` with both exact (|m| < 2**53, places <= 15) is one correctly
    rounded division: the nearest double to the decimal, which is what ``float()``
    returns. ``m`` is the token without its dot, parsed as an integer, which numpy does
    about three times as fast as a float. The layout checks make each token one integer
    with one dot and ``places`` digits after it: whitespace ``places + 1`` bytes after
    each dot, more than that between dots (so no dot or token starts in between), 3 dots
    a line, and exactly as many integers as dots (so every token has its dot, and reads
    as one integer: digits, and a sign only in front)."""
    u = np.frombuffer(block, np.uint8)
    dots = np.flatnonzero(u == ord("."))
    n = len(line_start)
    if len(dots) != 3 * n:
        return None
    per_line = dots.reshape(n, 3)
    if not ((per_line[:, 0] > line_start).all() and (per_line[:, 2] < line_end).all()):
        return None
    places = _digits_after(u, int(dots[0]))
    if not 1 <= places <= _MAX_PLACES or dots[-1] + places + 1 >= len(u):
        return None
    if not ((u[dots + places + 1] <= 32).all() and (np.diff(dots) > places + 1).all()):
        return None
    if not _digits_follow(u, dots, places):
        return None
    mantissa = _numbers(block.translate(_VERTEX_KEYWORD, b"."), np.int64)
    if len(mantissa) != 3 * n or not ((mantissa < _EXACT_MANTISSA) & (mantissa > -_EXACT_MANTISSA)).all():
        return None
    values = mantissa / 10.0**places
    _negative_zeros(u, dots, mantissa, values)
    return values.reshape(n, 3)


def _digits_follow(u: np.ndarray, dots: np.ndarray, places: int) -> bool:
    """Whether the ``places`` bytes after every dot are digits. Without it "6.00" at the end
    of a line, before the next "v", passed the layout checks of a file of 4 places (the
    byte 5 after its dot is the space after that "v") and was read as 0.06."""
    after = dots[:, None] + np.arange(1, places + 1)
    return bool(((u[after] - np.uint8(ord("0"))) < 10).all())


def _digits_after(u: np.ndarray, dot: int) -> int:
    """How many digits follow the dot at ``dot``."""
    k = dot + 1
    while k < len(u) and 48 <= u[k] <= 57 and k - dot <= _MAX_PLACES + 1:
        k += 1
    return k - dot - 1


def _negative_zeros(u: np.ndarray, dots: np.ndarray, mantissa: np.ndarray, values: np.ndarray) -> None:
    """``-0.000`` is -0.0 to ``float()`` but its integer mantissa has no sign: find the
    sign before the integer digits of each zero and put it back (in place)."""
    zero = np.flatnonzero(mantissa == 0)
    if not len(zero):
        return
    p = dots[zero] - 1
    while True:  # back over the integer digits; a line starts with "v", so this stops
        digit = (u[p] - ord("0")) < 10
        if not digit.any():
            break
        p[digit] -= 1
    values[zero[u[p] == ord("-")]] = -0.0


def _leading_numbers(text: bytes, n: int, want: int) -> np.ndarray:
    """(n, want) float64: the first ``want`` numbers of each of the ``n`` lines of
    ``text`` whose keyword was replaced by ``nan`` (the mark of a line start: a NaN in
    the file is an error the reference reports). :class:`_NotBulk` when a line has fewer."""
    values = _numbers(text, np.float64)
    marks = np.flatnonzero(np.isnan(values))
    if len(marks) != n or marks[0] != 0:
        raise _NotBulk("a NaN coordinate or a stray keyword")
    if (np.diff(np.append(marks, len(values))) <= want).any():
        raise _NotBulk("a line with too few numbers")
    return values[marks[:, None] + np.arange(1, want + 1)]


def _face_lines(lines: _Lines, n: int) -> tuple:
    """``(sizes, position field, vt field)`` of the ``n`` ``f`` lines: corners per face and,
    per corner, the raw (1-based or negative) indices; vt 0 for none, or None when no
    corner names one (no "/" at all)."""
    corners = _short_triangles(lines, n)
    if corners is not None:
        return np.broadcast_to(np.int64(3), n), corners, None  # read-only, no 8 bytes a face
    block = _block(lines, _F)[0]
    _check_keywords(block, b"f", n)
    if b"/" in block:
        return _slashed_faces(block, n)
    values = _numbers(block.replace(b"f", b"0"), np.int64)
    if len(values) == 4 * n:  # all triangles, the common case: no per-face work at all
        rows = values.reshape(n, 4)
        if not rows[:, 0].any() and rows[:, 1:].all():
            return np.full(n, 3, dtype=np.int64), rows[:, 1:], None
    marks = np.flatnonzero(values == 0)  # one per face, where it starts; index 0 is an error
    if len(marks) != n or marks[0] != 0:
        raise _NotBulk("a face index 0 or a stray 'f'")
    sizes = np.diff(np.append(marks, len(values))) - 1
    if (sizes < 3).any():
        raise _NotBulk("a face with fewer than 3 corners")
    return sizes, np.delete(values, marks), None


def _slashed_faces(block: bytes, n: int) -> tuple:
    """:func:`_face_lines` for corners ``v/vt``, ``v/vt/vn`` and ``v//vn`` in any mix.

    With ``//`` written ``/0/`` (no vt) and each ``/`` a space, every field is one integer;
    a field is a corner's first (its position) when the byte before it is not ``/``,
    and its second (vt) when it follows a first."""
    if b" /" in block or b"\t/" in block:
        raise _NotBulk("a corner without a position")  # the reference's error
    if b"//" in block:
        block = block.replace(b"//", b"/0/")
    u = np.frombuffer(block, np.uint8)
    in_field = (u > 32) & (u != ord("/"))
    field_start = np.flatnonzero(in_field[1:] & ~in_field[:-1]) + 1
    if in_field[0]:
        field_start = np.r_[0, field_start]
    after_slash = u[field_start - 1] == ord("/")
    after_slash[0] = False  # the block starts with "f" (u[-1] is its last byte)
    values = _numbers(block.translate(_FACE_KEYWORD), np.int64)
    if len(values) != len(field_start):
        raise _NotBulk("a field that is not one integer")
    first = ~after_slash
    mark = first & (values == 0)
    marks = np.flatnonzero(mark)
    if len(marks) != n or marks[0] != 0:
        raise _NotBulk("a face index 0 or a stray 'f'")
    corner = np.flatnonzero(first & ~mark)
    following = np.minimum(corner + 1, len(values) - 1)
    has_vt = after_slash[following] & (corner + 1 < len(values))
    sizes = np.bincount(np.cumsum(mark)[corner] - 1, minlength=n)
    if (sizes < 3).any():
        raise _NotBulk("a face with fewer than 3 corners")
    return sizes, values[corner], np.where(has_vt, values[following], 0)


# ------------------------------------------------------------- short numbers, a word each

# The two layouts of big files, ``v`` lines of three fixed-point decimals (``%.6f``: up to 7
# digits before the dot and 8 after) and ``f a b c`` lines of indices of up to 8 digits,
# are read without np.fromstring, 2-3 times as fast: each number is the 8 bytes that end
# at its last digit, read as one little-endian 64-bit word, and its digits are combined by
# three multiplications of that word (SWAR: "Fast integer parsing", Lemire 2018; simdjson).
# The lines go PIECE_LINES at a time through a scratch buffer that stays in cache. A
# piece in any other layout (signs in faces, slashes, exponents, more digits, a stray
# token or control byte) returns None, and the whole block goes the np.fromstring way.
PIECE_LINES = 1 << 15
_PAD = 8  # spaces before and after a piece: every word a number ends in lies inside
_LOW_NIBBLES = np.uint64(0x0F0F0F0F0F0F0F0F)
_PAIRS = np.uint64(0x000000FF000000FF)  # the two-digit numbers that make the four-digit ones


def _by_pieces(lines: _Lines, kind: int, n: int, dtype, read_piece):
    """``(n, 3)`` values of the ``kind`` lines, ``read_piece(u, keywords)`` of each piece
    (:func:`_pieces`) in order, or None as soon as a piece is not in its layout."""
    out = np.empty((n, 3), dtype=dtype)
    row = 0
    for u, keywords in _pieces(lines, kind):
        values = read_piece(u, keywords)
        if values is None:
            return None
        out[row:row + len(keywords)] = values.reshape(-1, 3)
        row += len(keywords)
    return out


def _short_triangles(lines: _Lines, n: int):
    """int64 ``(n, 3)`` raw indices of the ``f`` lines when every one is ``f a b c`` of
    unsigned indices of 1 to 8 digits, else None."""
    return _by_pieces(lines, _F, n, np.int64, _piece_triangles)


def _piece_triangles(u: np.ndarray, keywords: np.ndarray):
    """:func:`_short_triangles` of one piece, whose lines start at ``keywords``, or None.
    Each line starts with its "f"; with no other "f" in the piece, the other tokens must
    be three a line, digits only (as many digits as token bytes)."""
    word = _word_bytes(u, "f", keywords)
    if word is None:
        return None
    starts, ends = _tokens(word)
    if not _three_a_line(starts, ends, keywords):
        return None
    length = ends - starts + 1
    if length.max() > 8 or _digit_count(u) != length.sum():
        return None
    return _word_digits(u, ends, length).view(np.int64)  # below 10**8: the same bits


def _short_fixed_point(lines: _Lines):
    """float64 ``(n, 3)`` of the ``v`` lines when every one is three fixed-point decimals
    of at most 7 digits before the dot and 1 to 8 after it, the same number of places in a
    piece, else None. ``m / 10**p`` with ``m`` < 10**15 and ``p`` <= 8 is the nearest
    double to the decimal, what ``float()`` gives (see :func:`_fixed_point`)."""
    n = int(np.count_nonzero(lines.kind == _V))
    if not n:
        return None
    return _by_pieces(lines, _V, n, np.float64, _piece_fixed_point)


def _piece_fixed_point(u: np.ndarray, keywords: np.ndarray):
    """:func:`_short_fixed_point` of one piece, whose lines start at ``keywords``, or None.

    Besides the "v" of each line (no other "v" in the piece), every line must hold three
    tokens ``[sign] digits . p digits``: a dot in each token (as many dots as
    tokens, each token's dot in it, ``p`` bytes before its end), a sign only in front, and
    every other byte a digit (as many digits as the tokens' bytes less dots and signs).
    The digits before the dot and the ``p`` after it are then read as one integer: from
    the word that ends at the token's last digit with the dot squeezed out (the digits
    before it moved up a byte) when every token fits in 8 bytes, else from two words."""
    word = _word_bytes(u, "v", keywords)
    if word is None:
        return None
    starts, ends = _tokens(word)
    dots = np.flatnonzero(u == ord("."))
    if not _three_a_line(starts, ends, keywords) or len(dots) != len(ends):
        return None
    places = int(ends[0] - dots[0])
    first = u[starts]
    negative = first == ord("-")
    signed = negative | (first == ord("+"))
    whole = dots - starts - signed  # digits before the dot
    if not (1 <= places <= 8 and (ends - dots == places).all() and whole.min() >= 0):
        return None
    if whole.max() > 7 or _digit_count(u) != whole.sum() + places * len(ends):
        return None
    last = _words_at(u, ends - 7)
    if whole.max() + 1 + places <= 8:
        fraction = np.uint64(2**64 - 2 ** (64 - 8 * places))  # the top ``places`` bytes
        mantissa = _word_digits_of((last & fraction) | ((last << np.uint64(8)) & ~fraction), whole + places)
    else:  # no digit before the dot: a shift by 64 bits, which numpy makes 0
        before = _word_digits_of(_words_at(u, dots - 8), whole)
        mantissa = before * np.uint64(10**places) + _word_digits_of(last, places)
    # a negative divisor, not a negated quotient: the same bits, -0.000 is -0.0 as float() reads it
    return mantissa / np.where(negative, -(10.0**places), 10.0**places)


def _pieces(lines: _Lines, kind: int):
    """``(u, keywords)`` for every PIECE_LINES consecutive lines of ``kind``: ``u`` their
    bytes between _PAD spaces on each side, in one scratch buffer reused from piece to
    piece, ``keywords`` where in ``u`` each line starts."""
    scratch = np.empty(0, np.uint8)
    for run_start, run_end in _runs(lines.kind == kind):
        for first in range(run_start, run_end, PIECE_LINES):
            last = min(first + PIECE_LINES, run_end) - 1
            starts = lines.starts_of(first, last + 1)
            begin, end = int(starts[0]), min(int(lines.ends[last]) + 1, len(lines.data))
            size = end - begin
            if len(scratch) < size + 2 * _PAD:
                scratch = np.empty(size + 2 * _PAD + (size >> 3), np.uint8)
            u = scratch[:size + 2 * _PAD]
            u[:_PAD] = u[_PAD + size:] = ord(" ")
            u[_PAD:_PAD + size] = np.frombuffer(lines.data, np.uint8, size, begin)
            starts -= begin - _PAD
            yield u, starts


def _runs(mask: np.ndarray) -> list:
    """``[(start, end)]`` of the runs of True in ``mask``."""
    change = np.flatnonzero(mask[1:] != mask[:-1]) + 1
    bounds = [0, *change.tolist(), len(mask)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if mask[a]]


def _word_bytes(u: np.ndarray, keyword: str, keywords: np.ndarray):
    """The bytes of the tokens after the keywords, as a mask (above 32, not the keyword),
    when the piece, whose lines start with ``keyword`` at ``keywords``, holds that letter
    nowhere else and no control bytes but line ends, CRs and tabs; else None."""
    is_keyword = u == ord(keyword)
    if np.count_nonzero(is_keyword) != len(keywords) or not _plain_whitespace(u):
        return None
    return (u > 32) & ~is_keyword


def _three_a_line(starts: np.ndarray, ends: np.ndarray, keywords: np.ndarray) -> bool:
    """Whether the tokens from ``starts`` to ``ends`` are three to each line starting at
    ``keywords``: three a line in all, and the first of every three after its line's
    keyword, the last before the next line's."""
    return (len(starts) == 3 * len(keywords) and (starts[0::3] > keywords).all()
            and (ends[2::3][:-1] < keywords[1:]).all())


def _plain_whitespace(u: np.ndarray) -> bool:
    """Whether the bytes below 32 are only line ends, CRs and tabs: the bytes
    :func:`_word_bytes` takes as whitespace (32 and below) are then those the reference
    splits at."""
    controls, line_ends = np.count_nonzero(u < 32), np.count_nonzero(u == ord("\n"))
    return controls == line_ends or controls == line_ends + np.count_nonzero((u == ord("\r")) | (u == ord("\t")))


def _tokens(word: np.ndarray) -> tuple:
    """``(first, last)`` byte of every run of True in ``word`` (False at both ends: the
    piece's padding)."""
    edges = np.flatnonzero(np.diff(word))
    return edges[0::2] + 1, edges[1::2]


def _digit_count(u: np.ndarray) -> int:
    """How many bytes of ``u`` are ASCII digits."""
    return int(np.count_nonzero((u - np.uint8(ord("0"))) < 10))


def _words_at(u: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The little-endian uint64 of bytes ``u[i:i + 8]`` for each ``i`` in ``at``: a gather
    from an overlapping, unaligned view of ``u`` (no copy)."""
    # np.take, not [at]: the same gather, 1.5 times as fast on this unaligned view
    return np.take(np.ndarray((len(u) - 7,), dtype="<u8", buffer=u, strides=(1,)), at)


def _word_digits(u: np.ndarray, ends: np.ndarray, length: np.ndarray) -> np.ndarray:
    """uint64 value of each run of ``length`` (1 to 8) digits ending at ``ends``."""
    return _word_digits_of(_words_at(u, ends - 7), length)


def _word_digits_of(words: np.ndarray, length) -> np.ndarray:
    """uint64 value of the top ``length`` (0 to 8) bytes of each word, digits (byte 7, the
    last one in the file, is the units). The bytes below are zeroed (numpy shifts by 64
    bits or more give 0), so they read as leading zeros; then pairs, quads and the eight
    digits are combined (Lemire 2018)."""
    shift = np.asarray(8 * (8 - length)).astype(np.uint64)
    d = words >> shift  # a new array (callers use ``words`` again); the rest in place
    d <<= shift
    d &= _LOW_NIBBLES
    t = d >> np.uint64(8)
    d *= np.uint64(10)
    d += t  # byte 2k: digits 2k, 2k+1 as a number
    np.right_shift(d, np.uint64(16), out=t)
    t &= _PAIRS
    t *= np.uint64(1 + (10000 << 32))
    d &= _PAIRS
    d *= np.uint64(100 + (1000000 << 32))
    d += t
    d >>= np.uint64(32)
    return d


def _defined_before(lines: _Lines, kind: int, face_lines: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Per corner: how many lines of ``kind`` come before its face (what a negative index
    counts back from)."""
    so_far = np.cumsum(lines.kind == kind)
    return np.repeat(so_far[face_lines], sizes)


def _resolved(raw: np.ndarray, before, count: int, what: str) -> np.ndarray:
    """Zero-based indices, flat: ``i > 0`` from the start, ``i < 0`` back from ``before``
    (0: no negative index); :class:`_NotBulk` when one is out of range (the reference
    names its line). ``raw`` may be a strided view (the arithmetic makes it contiguous);
    it is not used again, so a contiguous one becomes the indices in place (8 bytes a
    corner not allocated again)."""
    if np.isscalar(before) and raw.flags.c_contiguous:
        index = raw.reshape(-1)
        index -= 1
    elif np.isscalar(before):
        index = (raw - 1).reshape(-1)
    else:
        flat = raw.reshape(-1)
        index = np.where(flat > 0, flat - 1, before + flat)
    if len(index) and (index.min() < 0 or index.max() >= count):
        raise _NotBulk(f"a {what} index out of range")
    return index


def _bulk_uvs(lines: _Lines, face_lines: np.ndarray, sizes: np.ndarray, raw):
    """float32 (corners, 2) texture coordinates, as :func:`_uv_corners` makes them, or None.
    ``raw``: every corner's vt field (0: none), None when no corner has one."""
    vt_lines = lines.kind == _VT
    if not vt_lines.any():
        return None
    block, which = _block(lines, _VT)
    table = _uv_table(block.replace(b"vt", b"nan"), len(which))  # even if unused: "vt" alone is an error
    vt_so_far = np.cumsum(vt_lines)[face_lines]
    if vt_so_far[-1] == 0:
        return None  # no face after a vt line
    first_face = int(np.argmax(vt_so_far > 0))  # faces before it have no UVs
    first_corner = int(sizes[:first_face].sum())
    before = np.repeat(vt_so_far[first_face:], sizes[first_face:])
    raw = np.zeros(len(before), np.int64) if raw is None else raw[first_corner:]
    index = np.where(raw > 0, raw - 1, np.where(raw < 0, before + raw, -1))
    if ((index >= len(table)) | ((raw < 0) & (index < 0))).any():
        raise _NotBulk("a texture coordinate index out of range")
    table = np.concatenate([table, np.zeros((1, 2))]).astype(np.float32)  # row -1: (0, 0)
    uv = table[index]
    return np.concatenate([np.zeros((first_corner, 2), np.float32), uv]) if first_corner else uv


def _uv_table(text: bytes, n: int) -> np.ndarray:
    """(n, 2) float64 ``(u, v)`` of the ``vt`` lines (keyword replaced by ``nan``), v 0
    where a line has only u; finite in float32."""
    values = _numbers(text, np.float64)
    marks = np.flatnonzero(np.isnan(values))
    if len(marks) != n or marks[0] != 0:
        raise _NotBulk("a NaN texture coordinate or a stray keyword")
    count = np.diff(np.append(marks, len(values))) - 1
    if (count < 1).any():
        raise _NotBulk("a vt line without u")
    padded = np.append(values, 0.0)
    table = np.stack([values[marks + 1], np.where(count >= 2, padded[np.minimum(marks + 2, len(values))], 0.0)],
                     axis=1)
    if not (np.abs(table) <= np.finfo(np.float32).max).all():
        raise _NotBulk("a texture coordinate past float32")
    return table


# --------------------------------------------------------------------------- reference reader


def _excerpt(text: str) -> str:
    """A short, printable quote of file content for an error message."""
    text = text.strip()
    short = text[:EXCERPT_CHARS] + ("..." if len(text) > EXCERPT_CHARS else "")
    return repr(short)


def _decode(path, data: bytes) -> str:
    """The file as text; binary garbage (NUL bytes) is a SceneError, legacy 8-bit text is fine."""
    if b"\0" in data:
        raise SceneError(f"{path}: not a text OBJ file (contains NUL bytes): garbled or binary")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")  # old exporters write Latin-1 comments and names


def _read_reference(path, data: bytes) -> _Faces:
    """The file read line by line in Python, every problem a SceneError naming its line."""
    tok = _tokenise(path, _decode(path, data))
    if not tok.face_sizes:
        raise SceneError(f"{path}: no faces ({len(tok.v_lines)} positions): empty mesh or not an OBJ file")
    _check_size(path, np.asarray(tok.face_sizes, dtype=np.int64))
    positions = _positions(path, tok)
    index, sizes, _ = _corner_indices(path, tok, len(positions))
    uv = _uv_corners(path, tok)
    return _Faces(positions, index, sizes, np.asarray(tok.face_material, dtype=np.int64), tok.material_names,
                  tok.mtllibs, uv)


class _ObjTokens:
    """What one pass over the lines collects: raw tokens, not yet converted."""

    def __init__(self):
        self.coords = []  # 3 strings per "v" line
        self.v_lines = []  # line number of each "v" line (for error messages)
        self.corner_tokens = []  # the position part of every face corner
        self.face_sizes = []  # corners per face
        self.face_nv = []  # positions defined before each face (for negative indices)
        self.face_material = []  # material slot per face
        self.face_lines = []  # line number per face
        self.mtllibs = []
        self.material_names = []  # usemtl names in first-use order
        self.material_slot = {}
        self.uv_coords = []  # 2 strings per "vt" line
        self.uv_lines = []  # line number of each "vt" line
        # From the first face after a "vt" line on: each corner's vt field ("0": none)
        # and the vt lines defined before each face (for negative indices).
        self.uv_first_face = None
        self.uv_first_corner = None
        self.uv_tokens = []
        self.face_nvt = []


def _tokenise(path, text: str) -> _ObjTokens:
    """One pass over the lines of an OBJ file, with line-numbered errors."""
    tok = _ObjTokens()
    current = -1  # faces before any usemtl get the default material
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0][0] == "#":
            continue
        key = parts[0]
        if key == "v":
            if len(parts) < 4:
                raise SceneError(f"{path}:{lineno}: vertex needs 3 coordinates, got {_excerpt(line)} (truncated?)")
            tok.coords.extend(parts[1:4])  # a 4th value (w) or vertex colours are ignored
            tok.v_lines.append(lineno)
        elif key == "f":
            if len(parts) < 4:
                raise SceneError(f"{path}:{lineno}: face needs at least 3 corners, got {_excerpt(line)} (truncated?)")
            if not tok.uv_lines:
                tok.corner_tokens.extend(p.partition("/")[0] for p in parts[1:])
            else:  # inline, not a call per face: this loop is most of the reference's time
                if tok.uv_first_face is None:
                    tok.uv_first_face, tok.uv_first_corner = len(tok.face_sizes), len(tok.corner_tokens)
                for corner in parts[1:]:
                    position, _, rest = corner.partition("/")
                    tok.corner_tokens.append(position)
                    tok.uv_tokens.append(rest.partition("/")[0] or "0")
                tok.face_nvt.append(len(tok.uv_lines))
            tok.face_sizes.append(len(parts) - 1)
            tok.face_nv.append(len(tok.v_lines))
            tok.face_material.append(current)
            tok.face_lines.append(lineno)
        elif key == "usemtl":
            name = " ".join(parts[1:]) or DEFAULT_MATERIAL_NAME
            if name not in tok.material_slot:
                tok.material_slot[name] = len(tok.material_names)
                tok.material_names.append(name)
            current = tok.material_slot[name]
        elif key == "vt":
            if len(parts) < 2:
                raise SceneError(f"{path}:{lineno}: texture coordinate needs at least u, got {_excerpt(line)}")
            tok.uv_coords.extend((parts[1], parts[2] if len(parts) > 2 else "0"))
            tok.uv_lines.append(lineno)
        elif key == "mtllib":
            tok.mtllibs.extend(parts[1:])
        elif key not in _IGNORED:
            raise SceneError(f"{path}:{lineno}: unknown OBJ statement {key[:40]!r}: garbled file?")
    return tok


def _to_numbers(path, strings, dtype, line_numbers, per_line, what):
    """``strings`` as a numpy array; on a bad token, name its line."""
    try:
        return np.array(strings, dtype=dtype)
    except (ValueError, OverflowError):
        if np.dtype(dtype).kind == "i":
            # int() refuses over 4300 digits (sys.set_int_max_str_digits), leading zeros
            # too: an index's meaning must not hang on the interpreter's setting
            strings = [_LEADING_ZEROS.sub(r"\1", s) for s in strings]
            try:
                return np.array(strings, dtype=dtype)
            except (ValueError, OverflowError):
                pass
        for i, s in enumerate(strings):
            try:
                dtype(s)
            except (ValueError, OverflowError):
                lineno = line_numbers[np.searchsorted(per_line, i, side="right") - 1]
                raise SceneError(f"{path}:{lineno}: bad {what} {_excerpt(s)}") from None
        raise


_LEADING_ZEROS = re.compile(r"^([+-]?)0+(?=\d)")


def _positions(path, tok: _ObjTokens) -> np.ndarray:
    """(n, 3) float64 positions; NaN/Inf is a SceneError naming the line."""
    starts = np.arange(len(tok.v_lines)) * 3
    coords = _to_numbers(path, tok.coords, np.float64, tok.v_lines, starts, "vertex coordinate")
    positions = coords.reshape(-1, 3)
    bad = ~np.isfinite(positions).all(axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise SceneError(
            f"{path}:{tok.v_lines[first]}: vertex has a non-finite coordinate {positions[first].tolist()} "
            f"({int(bad.sum())} such vertices)"
        )
    return positions


def _corner_indices(path, tok: _ObjTokens, n_positions: int) -> np.ndarray:
    """Zero-based position index of every face corner, negative indices resolved."""
    sizes = np.asarray(tok.face_sizes, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    raw = _to_numbers(path, tok.corner_tokens, np.int64, tok.face_lines, starts, "face index")
    defined_before = np.repeat(np.asarray(tok.face_nv, dtype=np.int64), sizes)
    # OBJ: i > 0 is 1-based from the start; i < 0 counts back from the positions so far.
    index = np.where(raw > 0, raw - 1, defined_before + raw)
    bad = (raw == 0) | (index < 0) | (index >= n_positions)
    if bad.any():
        corner = int(np.argmax(bad))
        face = int(np.searchsorted(starts, corner, side="right") - 1)
        raise SceneError(
            f"{path}:{tok.face_lines[face]}: face index {int(raw[corner])} is out of range "
            f"({n_positions} positions in the file, {tok.face_nv[face]} defined before this face); "
            f"{int(bad.sum())} bad indices in all"
        )
    return index, sizes, starts


def _uv_corners(path, tok: _ObjTokens):
    """float32 ``(corners, 2)`` texture coordinates of every face corner, ``(0, 0)`` where
    a corner names none; None when no face follows a ``vt`` line. Bad values, values that
    are not finite in float32 and out-of-range indices are a SceneError naming the line."""
    if tok.uv_first_face is None:
        return None
    coords = _to_numbers(path, tok.uv_coords, np.float64, tok.uv_lines, np.arange(len(tok.uv_lines)) * 2,
                         "texture coordinate")
    table = coords.reshape(-1, 2)
    bad = ~(np.abs(table) <= np.finfo(np.float32).max).all(axis=1)  # NaN, Inf or past float32
    if bad.any():
        raise SceneError(f"{path}:{tok.uv_lines[int(np.argmax(bad))]}: texture coordinate is not a finite "
                         f"float32 ({int(bad.sum())} such vt lines)")
    sizes = np.asarray(tok.face_sizes[tok.uv_first_face:], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    lines = tok.face_lines[tok.uv_first_face:]
    raw = _to_numbers(path, tok.uv_tokens, np.int64, lines, starts, "texture coordinate index")
    defined_before = np.repeat(np.asarray(tok.face_nvt, dtype=np.int64), sizes)
    # As for positions; 0 (or an empty field) is a corner without texture coordinates.
    index = np.where(raw > 0, raw - 1, np.where(raw < 0, defined_before + raw, -1))
    bad = (index >= len(table)) | ((raw < 0) & (index < 0))
    if bad.any():
        face = int(np.searchsorted(starts, int(np.argmax(bad)), side="right") - 1)
        raise SceneError(f"{path}:{lines[face]}: texture coordinate index {int(raw[np.argmax(bad)])} is out of "
                         f"range ({len(table)} vt lines, {tok.face_nvt[face]} before this face)")
    # Row -1 of the table is (0, 0): what index -1, a corner without vt, picks.
    table = np.concatenate([table, np.zeros((1, 2))]).astype(np.float32)
    before = np.zeros((tok.uv_first_corner, 2), dtype=np.float32)  # faces before the first vt
    return np.concatenate([before, table[index]]) if len(before) else table[index]


# --------------------------------------------------------------------------- materials


def _libraries(path, faces: _Faces, strict: bool):
    """``(materials, the MTL path each came from, whether a library was missing)`` of the
    file's ``mtllib``s; a missing one is :func:`missing_asset` (grey materials)."""
    defined, libs, missing = [], [], False
    for lib in dict.fromkeys(faces.mtllibs):  # each library once, however often it is named
        # (4000 "mtllib m.mtl" lines were 4000 reads: 0.2 s for a 52 KB file, found by fuzzing)
        lib_path = path.parent / lib
        if not lib_path.exists():
            grey = f"materials it would define are grey ({FALLBACK_GREY[0]})"
            missing_asset(f"{path}: material library {lib!r} not found (looked for {lib_path})", grey, strict)
            missing = True
            continue
        found = read_mtl(lib_path)
        defined.extend(found)
        libs.extend([lib_path] * len(found))
    return defined, libs, missing


def _materials(path, faces: _Faces, face_material: np.ndarray, strict: bool = False):
    """(materials, per-face index into them, MTL path of each defined material): MTL
    materials in file order, then any extras."""
    defined, libs, missing = _libraries(path, faces, strict)
    by_name, materials, material_lib = {}, [], []
    for m, lib in zip(defined, libs):  # a name defined twice keeps its first definition
        if m.name not in by_name:
            by_name[m.name] = len(materials)
            materials.append(m)
            material_lib.append(lib)
    slot_to_index = np.empty(len(faces.material_names) + 1, dtype=np.int32)
    for slot, name in enumerate(faces.material_names):
        if name not in by_name:
            if missing:  # perhaps defined in the missing library, which was warned about
                materials.append(Material(name, FALLBACK_GREY))
            else:
                log.warning("%s: usemtl %r is not defined in %s; using white", path, name,
                            faces.mtllibs or "any mtllib")
                materials.append(Material(name))
            by_name[name] = len(materials) - 1
        slot_to_index[slot] = by_name[name]
    before_any = face_material[:1] < 0 if _one_slot(face_material) else face_material < 0
    if before_any.any() or not materials:
        slot_to_index[-1] = len(materials)  # slot -1: faces before any usemtl
        materials.append(default_material())
    return materials, _per_face(slot_to_index, face_material), material_lib


def _one_slot(face_material: np.ndarray) -> bool:
    """Whether every face is in the one material slot, as :func:`_face_slots` says it
    for a file without ``usemtl`` (one value broadcast, read without a pass)."""
    return len(face_material) > 0 and face_material.strides == (0,)


def _per_face(slot_to_index: np.ndarray, face_material: np.ndarray) -> np.ndarray:
    """int32 material index per face, ``slot_to_index[face_material]``. Faces all in one
    slot are not gathered: material 0 (a file without usemtl) is ``np.zeros``, whose
    pages are not touched until read (16 MB of a 4M-triangle file)."""
    if not _one_slot(face_material):
        return slot_to_index[face_material]
    index = slot_to_index[face_material[0]]
    return np.zeros(len(face_material), np.int32) if index == 0 else np.full(len(face_material), index, np.int32)


def _textures(materials, material_lib, used, strict: bool):
    """``(materials, textures)``: the used materials' ``map_Kd`` files read (relative to
    their MTL's folder) and indexed; an unreadable one warns and leaves that Kd alone."""
    table, failed, out = TextureTable(), set(), list(materials)
    for i in sorted(used):
        m = materials[i]
        if m.texture is None or i >= len(material_lib):
            continue
        file = material_lib[i].parent / m.texture
        try:
            out[i] = dataclasses.replace(m, texture_index=table.index_of(file, m.texture))
        except SceneError as exc:
            if file not in failed:  # one warning per file, however many materials use it
                failed.add(file)
                missing_asset(f"{material_lib[i]}: material {m.name!r}: map_Kd {exc}", "using its Kd", strict)
    return out, table.textures
