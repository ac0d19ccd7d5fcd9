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

This reader splits on any whitespace (tabs, CRLF), resolves negative indices against
the number of ``v`` lines seen before the face, fan-triangulates polygons, and checks
every index. It is used for every OBJ file, so OBJ behaviour never depends on the
library. Only the per-line tokenising is a Python loop; number parsing, index
resolution and triangulation are vectorised numpy.

Texture coordinates: ``vt u [v [w]]`` (``v`` defaults to 0, ``w`` is ignored), indexed
by the second field of a face corner (``v/vt``, ``v/vt/vn``), negative indices counting
back from the ``vt`` lines so far, like positions. A corner that names none
(``v``, ``v//vn``) gets ``(0, 0)``. Files without ``vt`` lines pay nothing for this: the
corner loop only splits out the second field once a ``vt`` line has been seen.
Textures are read only for materials some face uses, each file once, relative to the
MTL's folder; a missing library or texture is a warning unless ``strict``
(:func:`rayfarm.scene.materials.missing_asset`).
"""

import dataclasses
import logging
import pathlib

import numpy as np

from rayfarm.errors import SceneError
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
            else:  # inline, not a call per face: this loop is most of an OBJ's load time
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
        for i, s in enumerate(strings):
            try:
                dtype(s)
            except (ValueError, OverflowError):
                lineno = line_numbers[np.searchsorted(per_line, i, side="right") - 1]
                raise SceneError(f"{path}:{lineno}: bad {what} {_excerpt(s)}") from None
        raise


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


def _fan_triangulate(sizes, starts):
    """Corner slots (t, 3) of the fan (0, k, k+1) of each polygon, and the face of each."""
    per_face = sizes - 2
    face_of_tri = np.repeat(np.arange(len(sizes)), per_face)
    first_tri = np.concatenate([[0], np.cumsum(per_face)[:-1]])
    k = np.arange(len(face_of_tri)) - first_tri[face_of_tri]
    base = starts[face_of_tri]
    return np.stack([base, base + k + 1, base + k + 2], axis=1), face_of_tri


def _libraries(path, tok: _ObjTokens, strict: bool):
    """``(materials, the MTL path each came from, whether a library was missing)`` of the
    file's ``mtllib``s; a missing one is :func:`missing_asset` (grey materials)."""
    defined, libs, missing = [], [], False
    for lib in dict.fromkeys(tok.mtllibs):  # each library once, however often it is named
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


def _materials(path, tok: _ObjTokens, face_material: np.ndarray, strict: bool = False):
    """(materials, per-face index into them, MTL path of each defined material): MTL
    materials in file order, then any extras."""
    defined, libs, missing = _libraries(path, tok, strict)
    by_name, materials, material_lib = {}, [], []
    for m, lib in zip(defined, libs):  # a name defined twice keeps its first definition
        if m.name not in by_name:
            by_name[m.name] = len(materials)
            materials.append(m)
            material_lib.append(lib)
    slot_to_index = np.empty(len(tok.material_names) + 1, dtype=np.int32)
    for slot, name in enumerate(tok.material_names):
        if name not in by_name:
            if missing:  # perhaps defined in the missing library, which was warned about
                materials.append(Material(name, FALLBACK_GREY))
            else:
                log.warning("%s: usemtl %r is not defined in %s; using white", path, name, tok.mtllibs or "any mtllib")
                materials.append(Material(name))
            by_name[name] = len(materials) - 1
        slot_to_index[slot] = by_name[name]
    if (face_material < 0).any() or not materials:
        slot_to_index[-1] = len(materials)  # slot -1: faces before any usemtl
        materials.append(default_material())
    return materials, slot_to_index[face_material], material_lib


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


def read_obj(path, strict: bool = False) -> MeshPart:
    """Parse an OBJ file into a :class:`~rayfarm.scene.parts.MeshPart`: float64 triangles,
    int32 material indices, materials, per-corner UVs when the file has ``vt`` lines, and
    the textures of the used materials (``strict``: a missing MTL or texture is an error)."""
    path = pathlib.Path(path)
    text = _decode(path, path.read_bytes())
    tok = _tokenise(path, text)
    if not tok.face_sizes:
        raise SceneError(f"{path}: no faces ({len(tok.v_lines)} positions): empty mesh or not an OBJ file")
    positions = _positions(path, tok)
    index, sizes, starts = _corner_indices(path, tok, len(positions))
    slots, face_of_tri = _fan_triangulate(sizes, starts)
    uv = _uv_corners(path, tok)
    face_material = np.asarray(tok.face_material, dtype=np.int64)
    materials, per_face, material_lib = _materials(path, tok, face_material, strict)
    material_index = per_face[face_of_tri].astype(np.int32)
    materials, textures = _textures(materials, material_lib, np.unique(per_face), strict)
    return MeshPart(positions[index[slots]], material_index, materials,
                    None if uv is None else uv[slots], None, textures)
