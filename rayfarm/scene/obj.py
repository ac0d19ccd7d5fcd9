"""Our own Wavefront OBJ reader: positions, polygon faces and ``usemtl`` groups.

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
"""

import logging
import pathlib

import numpy as np

from rayfarm.errors import SceneError
from rayfarm.scene.materials import DEFAULT_MATERIAL_NAME, Material, default_material, read_mtl

log = logging.getLogger(__name__)

# Statements of the OBJ format we read past (free-form geometry, grouping, display).
# Anything else on a non-comment line means the file is not what it claims to be.
_IGNORED = frozenset(
    "vt vn vp l p g o s mg maplib usemap lod shadow_obj trace_obj ctech stech bevel c_interp d_interp "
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
            tok.corner_tokens.extend(p.partition("/")[0] for p in parts[1:])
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


def _fan_triangulate(index, sizes, starts):
    """Corner triples (t, 3) of the fan (0, k, k+1) of each polygon, and the face of each."""
    per_face = sizes - 2
    face_of_tri = np.repeat(np.arange(len(sizes)), per_face)
    first_tri = np.concatenate([[0], np.cumsum(per_face)[:-1]])
    k = np.arange(len(face_of_tri)) - first_tri[face_of_tri]
    base = starts[face_of_tri]
    corners = np.stack([index[base], index[base + k + 1], index[base + k + 2]], axis=1)
    return corners, face_of_tri


def _materials(path, tok: _ObjTokens, face_material: np.ndarray):
    """(materials, per-face index into them): MTL materials in file order, then any extras."""
    defined = []
    for lib in dict.fromkeys(tok.mtllibs):  # each library once, however often it is named
        # (4000 "mtllib m.mtl" lines were 4000 reads: 0.2 s for a 52 KB file, found by fuzzing)
        lib_path = path.parent / lib
        if not lib_path.exists():
            raise SceneError(f"{path}: material library {lib!r} not found (looked for {lib_path})")
        defined.extend(read_mtl(lib_path))
    by_name, materials = {}, []
    for m in defined:  # a name defined twice keeps its first definition
        if m.name not in by_name:
            by_name[m.name] = len(materials)
            materials.append(m)
    slot_to_index = np.empty(len(tok.material_names) + 1, dtype=np.int32)
    for slot, name in enumerate(tok.material_names):
        if name not in by_name:
            log.warning("%s: usemtl %r is not defined in %s; using white", path, name, tok.mtllibs or "any mtllib")
            by_name[name] = len(materials)
            materials.append(Material(name))
        slot_to_index[slot] = by_name[name]
    if (face_material < 0).any() or not materials:
        slot_to_index[-1] = len(materials)  # slot -1: faces before any usemtl
        materials.append(default_material())
    return materials, slot_to_index[face_material]


def read_obj(path):
    """Parse an OBJ file: ``(triangles float64 (t,3,3), material_index int32 (t,), materials)``."""
    path = pathlib.Path(path)
    text = _decode(path, path.read_bytes())
    tok = _tokenise(path, text)
    if not tok.face_sizes:
        raise SceneError(f"{path}: no faces ({len(tok.v_lines)} positions): empty mesh or not an OBJ file")
    positions = _positions(path, tok)
    index, sizes, starts = _corner_indices(path, tok, len(positions))
    corners, face_of_tri = _fan_triangulate(index, sizes, starts)
    face_material = np.asarray(tok.face_material, dtype=np.int64)
    materials, per_face = _materials(path, tok, face_material)
    return positions[corners], per_face[face_of_tri].astype(np.int32), materials
