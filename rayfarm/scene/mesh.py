"""Scene geometry: load mesh files into one flat triangle array with materials.

``load_mesh(paths) -> Mesh`` reads one file or several (concatenated, materials
appended). OBJ (+ .mtl) goes through our own reader, :mod:`rayfarm.scene.obj`,
because trimesh reads some OBJ files with the right face count but the wrong
geometry (tabs after ``v`` and negative indices in the McGuire Cornell boxes; the
details are in that module). Binary PLY goes through our own reader too
(:mod:`rayfarm.scene.ply`: numpy views of the file, at disk speed). ASCII PLY,
glTF/GLB, STL and OFF go through trimesh with ``process=False``, so nothing is merged
or reordered. Where a header says how many triangles a file holds (PLY, glTF), that
count is checked against the scene limit (:func:`rayfarm.limits.check_scene_triangles`)
before the geometry is read; every scene's total is checked after it.

Then, on every format alike:

* **Zero-area triangles are dropped and counted**: a triangle is zero-area when its
  corners are collinear up to the rounding of the file's decimals to float64 (each
  component of its float64 cross product is within 8 times :func:`decimal_noise`, what
  moving each coordinate by 2^-53 of itself can make of exactly collinear corners), or when
  its float32 local corners, the ones the renderer sees (see :class:`Mesh`), are exactly
  collinear. The rounding bound is why Sibenik has 11, not 8: three of its triangles are
  exactly collinear in the file's decimals but come out at 0.1 to 0.2 of that bound in
  binary; the next-thinnest is at 2.5e8 times it (3e-6 of its longest edge squared), a
  real sliver, and is kept. A triangle whose float64 area is above the bound and whose
  float32 local corners are not collinear is kept however thin: a sliver of relative
  area 1e-30 next to the mesh's centre is a triangle the renderer can hit. (The rule
  before this one, area <= 1e-12 of the longest edge squared, dropped those, and any
  triangle thinner than 1e-12; bench/extremes/degenerate.py.) Zero-area triangles can
  never be hit and would only add BVH nodes.
* **Exact duplicates are kept and counted**: triangles with the same three float32
  corners as another, in any order. Dropping them could change what a test expects
  to hit (and the Cornell box's duplicated faces are the upstream file's own
  quirk). Sibenik has 153, CornellBox-Original 4.

These passes, and the finiteness check and the float32 conversion before them, are
linear and work from the readers' positions and corner indices
(:class:`~rayfarm.scene.parts.MeshPart`; a binary PLY's are views of the file): the box
(:func:`_used_box`) and the float32 conversion per position, then one pass over the
triangles a chunk at a time (:func:`_triangle_pass`, :data:`CHUNK_TRIANGLES`) that
gathers the float32 corners, proves most triangles kept with a float32 test whose error
bound is derived in :mod:`rayfarm.scene.area_bound` (the float64 rule runs only on the
rest, so no float64 copy of the corners is made), and sums one hash per position over
each triangle's corners; the duplicate count finds the sums that repeat in linear
bucket rounds instead of sorting 36-byte rows (:func:`count_duplicates`). Each fast
path has its plain numpy reference beside it (:func:`zero_area_mask`,
:func:`_zero_area_of_part`, :func:`_indexed_hashes`, :func:`_used_positions`), which
tests/scene compares it with bit for bit. Memory touched for the first time costs more
than the arithmetic (page faults: 0.2-3 ms a MB on the 2-core test machine), so the
passes reuse their chunk buffers and make no array the size of the mesh but their
outputs.

Any problem with the input (missing, garbled or truncated file, NaN/Inf, bad index,
no triangles) is a :class:`~rayfarm.errors.SceneError` naming the file. A missing
material library or texture is a warning, with a fallback, unless ``strict``
(:func:`rayfarm.scene.materials.missing_asset`).

Surface attributes, per triangle corner like ``local`` (see :class:`Mesh`): texture
coordinates (OBJ ``vt``, PLY ``s``/``t`` and kin, glTF ``TEXCOORD_0``; v up), linear
vertex colours (PLY, glTF ``COLOR_0``) and a table of decoded textures (OBJ/MTL
``map_Kd``, PLY ``TextureFile``, glTF ``baseColorTexture``) that materials index. The
format-specific reading is in :mod:`rayfarm.scene.obj`, :mod:`rayfarm.scene.ply` and
:mod:`rayfarm.scene.gltf`; decoding and sampling in :mod:`rayfarm.scene.textures`.
A mesh without them stores nothing for them, blobs and content hash included.
"""

import hashlib
import logging
import math
import pathlib
import struct
from dataclasses import dataclass, field

import numpy as np

from rayfarm import blob, limits
from rayfarm.errors import CacheIntegrityError, SceneError
from rayfarm.limits import MAX_MESH_FILE_BYTES
from rayfarm.scene import area_bound, gltf, native, parts, ply
from rayfarm.scene.materials import WHITE, Material, default_material
from rayfarm.scene.obj import read_obj
from rayfarm.scene.textures import Texture, texture_hash

log = logging.getLogger(__name__)

BLOB_KIND = "rayfarm-mesh"
TRIMESH_SUFFIXES = (".ply", ".gltf", ".glb", ".stl", ".off")
SUPPORTED_SUFFIXES = (".obj",) + TRIMESH_SUFFIXES


@dataclass(frozen=True)
class MeshStats:
    """Counts from loading: triangles in the source, zero-area ones dropped, duplicates kept."""

    source_triangles: int
    zero_area_dropped: int
    duplicates: int

    def to_json(self) -> dict:
        """A JSON-safe dict."""
        return {
            "source_triangles": self.source_triangles,
            "zero_area_dropped": self.zero_area_dropped,
            "duplicates": self.duplicates,
        }


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle soup ready for BVH building, in its own frame of reference.

    ``local``: float32 ``(n, 3, 3)`` corners relative to ``centre``, the float64 centre
    of the mesh's box. The renderer and the BVH see ``local`` only: float32 keeps its
    24 bits for the mesh's own size, however far from the origin the mesh sits (a
    1e-4 sphere at 1e5 is a sphere, not a point). ``triangles`` is the float32
    world-space view, for tools that need world coordinates.

    Per triangle, like Kd through ``material_index`` into ``materials``:

    * ``uv``: float32 ``(n, 3, 2)`` texture coordinates of each corner (v up, the OBJ
      convention: :mod:`rayfarm.scene.textures`), or None when no source had any
      (corners without are ``(0, 0)`` when others have them);
    * ``vertex_colour``: float32 ``(n, 3, 3)`` linear RGB of each corner, or None
      (white where a source had none and another had them);
    * ``textures``: tuple of :class:`~rayfarm.scene.textures.Texture`, linear float32
      ``(h, w, 4)``, each distinct image once; a material's ``texture_index`` points in,
      and :attr:`texture_index` gives it per triangle (-1: none).
    """

    local: np.ndarray
    material_index: np.ndarray
    materials: list
    stats: MeshStats
    sources: tuple = field(default=())
    centre: tuple = (0.0, 0.0, 0.0)
    uv: np.ndarray | None = None
    vertex_colour: np.ndarray | None = None
    textures: tuple = ()

    def __len__(self) -> int:
        return len(self.local)

    @property
    def triangles(self) -> np.ndarray:
        """float32 ``(n, 3, 3)`` world corners: ``local + centre`` rounded once."""
        cached = self.__dict__.get("_world")
        if cached is None:
            world = np.asarray(self.local, dtype=np.float64) + np.asarray(self.centre, dtype=np.float64)
            cached = world.astype(np.float32)
            object.__setattr__(self, "_world", cached)
        return cached

    def local_bbox(self):
        """(min, max) of ``local`` as float32 arrays (the bottom-level root box)."""
        flat = self.local.reshape(-1, 3)
        return flat.min(axis=0), flat.max(axis=0)

    def bbox(self):
        """(min, max) world corners as float64 arrays."""
        lo, hi = self.local_bbox()
        c = np.asarray(self.centre, dtype=np.float64)
        return lo.astype(np.float64) + c, hi.astype(np.float64) + c

    @property
    def texture_index(self) -> np.ndarray:
        """int32 ``(n,)``: each triangle's index into ``textures`` (its material's), -1 for none."""
        per_material = np.asarray([m.texture_index for m in self.materials], dtype=np.int32)
        return per_material[self.material_index]

    def _kd_array(self) -> np.ndarray:
        return np.asarray([m.kd for m in self.materials], dtype="<f4").reshape(-1, 3)

    def content_hash(self) -> str:
        """sha256 hex of the local triangle bytes, the centre, material indices and Kd values,
        then, only for what the mesh has, its UVs, vertex colours, the materials' texture
        indices and each texture's hash (so a mesh without them hashes as it always did,
        and the caches that key on this keep hitting)."""
        # the arrays go to sha256 through the buffer protocol: the same bytes as tobytes(),
        # without a copy of the triangles (36 B a triangle at submit)
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.local, dtype="<f4"))
        h.update(np.asarray(self.centre, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(self.material_index, dtype="<i4"))
        h.update(self._kd_array().tobytes())
        for name, array in (("uv", self.uv), ("vertex_colour", self.vertex_colour)):
            if array is not None:
                h.update(f"\0{name}\0".encode())
                h.update(np.ascontiguousarray(array, dtype="<f4"))
        if self.textures:
            h.update(b"\0textures\0")
            h.update(np.asarray([m.texture_index for m in self.materials], dtype="<i4").tobytes())
            for texture in self.textures:
                h.update(bytes.fromhex(texture.hash))
        return h.hexdigest()

    def _arrays(self) -> dict:
        """The blob's arrays: always corners and material indices, the rest when present."""
        arrays = {"local": self.local, "material_index": self.material_index}
        for name in ("uv", "vertex_colour"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        for i, texture in enumerate(self.textures):
            arrays[f"texture{i}"] = texture.pixels
        return arrays

    def to_blob(self) -> bytes:
        """A self-describing, digest-verified blob (see :mod:`rayfarm.blob`); no pickle.

        Textures travel inside it as arrays ``texture0``, ``texture1``, ... with their
        names and hashes in ``meta["textures"]``; UVs and colours as ``uv`` and
        ``vertex_colour``. None of these keys appears for a mesh without them.
        """
        meta = {
            "materials": [m.to_json() for m in self.materials],
            "stats": self.stats.to_json(),
            "sources": [str(s) for s in self.sources],
            "content_hash": self.content_hash(),
            "centre": [float(c) for c in self.centre],
        }
        if self.textures:
            meta["textures"] = [{"name": t.name, "hash": t.hash} for t in self.textures]
        return blob.pack(BLOB_KIND, meta, self._arrays())

    @classmethod
    def from_blob(cls, data) -> "Mesh":
        """Decode :meth:`to_blob` output; :class:`CacheIntegrityError` if corrupt, truncated
        or not a sound mesh. Any bytes at all give one of the two, never another exception.

        The blob's digest says the bytes are the ones written, not that the writer wrote
        a mesh (whoever can write the Redis key can write a matching digest), so the fields
        are checked as a BVH cache entry's are (:func:`_blob_mesh_problem`).
        """
        meta, arrays = blob.unpack(data, BLOB_KIND, what="mesh blob")
        try:
            mesh = cls(
                local=arrays["local"],
                material_index=arrays["material_index"],
                materials=[Material.from_json(m) for m in meta["materials"]],
                stats=MeshStats(**meta["stats"]),
                sources=tuple(meta["sources"]),
                centre=tuple(float(c) for c in meta["centre"]),
                uv=arrays.get("uv"),
                vertex_colour=arrays.get("vertex_colour"),
                textures=tuple(Texture(str(t["name"]), arrays[f"texture{i}"], str(t["hash"]))
                               for i, t in enumerate(meta.get("textures", []))),
            )
        except (KeyError, TypeError, ValueError, OverflowError, AttributeError, RecursionError) as exc:
            raise CacheIntegrityError(f"mesh blob: malformed header ({type(exc).__name__}: {str(exc)[:120]})") from None
        problem = _blob_mesh_problem(mesh, meta)
        if problem:
            raise CacheIntegrityError(f"mesh blob: {problem}")
        return mesh

    @classmethod
    def from_world(cls, triangles, material_index=None, materials=None, centre=None, sources=()) -> "Mesh":
        """A mesh from float64 world corners, stored relative to ``centre`` (default: its box centre).

        ``centre=(0, 0, 0)`` keeps world coordinates as they are (float32 in world space).
        """
        t64 = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
        if centre is None:
            centre = box_centre(t64)
        local = np.ascontiguousarray((t64 - np.asarray(centre, dtype=np.float64)).astype(np.float32))
        if material_index is None:
            material_index = np.zeros(len(local), dtype=np.int32)
        stats = MeshStats(len(local), 0, count_duplicates(local))
        return cls(local, np.ascontiguousarray(material_index, dtype=np.int32), materials or [default_material()],
                   stats, tuple(sources), tuple(float(c) for c in centre))


def _blob_mesh_problem(mesh: Mesh, meta: dict):
    """Why a decoded blob is not a mesh :func:`load_mesh` could have made, or None.

    Corners float32 ``(n, 3, 3)``, ``n >= 1``, finite; material indices int32 ``(n,)``
    naming a material; materials with a name, 3 finite Kd values and a texture name or
    none; sources strings; stats counts; centre 3 finite numbers.
    """
    local, index = mesh.local, mesh.material_index
    if local.dtype != np.float32 or local.ndim != 3 or local.shape[1:] != (3, 3) or len(local) == 0:
        return f"corners are {local.dtype} {local.shape}, not float32 (n >= 1, 3, 3)"
    if index.dtype != np.int32 or index.shape != (len(local),):
        return f"material indices are {index.dtype} {index.shape}, not int32 ({len(local)},)"
    if not _all_finite(local):
        return "corners hold NaN or Inf"
    if not mesh.materials or int(index.min()) < 0 or int(index.max()) >= len(mesh.materials):
        return f"material indices {int(index.min())}..{int(index.max())} for {len(mesh.materials)} materials"
    for m in mesh.materials:
        if len(m.kd) != 3 or not all(map(math.isfinite, m.kd)) or not (m.texture is None or isinstance(m.texture, str)):
            return f"material {m.name[:40]!r}: kd {str(m.kd)[:60]} is not 3 finite numbers or texture is not a name"
    if not isinstance(meta["sources"], list) or not all(isinstance(x, str) for x in meta["sources"]):
        return "sources is not a list of paths"
    stats = (mesh.stats.source_triangles, mesh.stats.zero_area_dropped, mesh.stats.duplicates)
    if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in stats):
        return f"stats {str(stats)[:80]} are not counts"
    if len(mesh.centre) != 3 or not all(map(math.isfinite, mesh.centre)):
        return f"centre {mesh.centre!r} is not 3 finite numbers"
    return _attribute_problem(mesh)


def _all_finite(array: np.ndarray) -> bool:
    """Whether every value of the float ``array`` is finite, a chunk at a time into one
    small reused buffer: ``np.isfinite(array).all()`` makes a bool array a quarter of the
    mesh's corners, fresh memory whose first touch cost 0.23 s at 16M triangles in a new
    worker (this is 0.05 s)."""
    flat = array.reshape(-1)
    step = 9 * CHUNK_TRIANGLES
    buffer = np.empty(min(step, len(flat)), dtype=bool)
    for i in range(0, len(flat), step):
        part = buffer[: len(flat[i:i + step])]
        np.isfinite(flat[i:i + step], out=part)
        if not part.all():
            return False
    return True


def _attribute_problem(mesh: Mesh):
    """Why a decoded blob's UVs, vertex colours or textures are unsound, or None: float32
    finite ``(n, 3, 2)`` / ``(n, 3, 3)``, textures float32 finite ``(h >= 1, w >= 1, 4)``
    whose bytes hash to the hash they travel with, materials' texture indices in range."""
    n = len(mesh.local)
    for name, width in (("uv", 2), ("vertex_colour", 3)):
        array = getattr(mesh, name)
        if array is not None and (array.dtype != np.float32 or array.shape != (n, 3, width)):
            return f"{name} is {array.dtype} {array.shape}, not float32 ({n}, 3, {width})"
        if array is not None and not _all_finite(array):
            return f"{name} holds NaN or Inf"
    for i, t in enumerate(mesh.textures):
        p = t.pixels
        if p.dtype != np.float32 or p.ndim != 3 or p.shape[2] != 4 or 0 in p.shape:
            return f"texture {i} is {p.dtype} {p.shape}, not float32 (h, w, 4)"
        if not _all_finite(p):
            return f"texture {i} holds NaN or Inf"
        if texture_hash(p) != t.hash:
            return f"texture {i} ({t.name[:40]!r}): its pixels do not hash to {t.hash[:12]}"
    if any(not -1 <= m.texture_index < len(mesh.textures) for m in mesh.materials):
        return f"a material's texture_index is outside -1..{len(mesh.textures) - 1}"
    return None


# Collinear up to decimal rounding: twice the area within this many times the first-order
# bound of decimal_noise. Sibenik's three decimal-collinear triangles come out at 0.1-0.2 of
# the bound, its thinnest real sliver at 2.5e8 times it.
DECIMAL_NOISE_FACTOR = 8.0


# The per-triangle passes below take this many triangles at a time: 64K float64 triangles
# are 4.5 MiB, so a pass's temporaries stay in the last-level cache and none is the size
# of the mesh.
CHUNK_TRIANGLES = 1 << 16


def _chunks(n: int) -> list:
    """Slices of CHUNK_TRIANGLES covering ``range(n)``."""
    return [slice(i, i + CHUNK_TRIANGLES) for i in range(0, n, CHUNK_TRIANGLES)]


def corner_box(triangles: np.ndarray) -> tuple:
    """``(lo, hi)``: float64 (3,) min and max over every corner; NaN where a coordinate is
    NaN (min and max propagate it). A column at a time: numpy's axis-0 reduction of an
    (n, 3) array is 5-8 times slower than three strided 1-D ones."""
    flat = np.asarray(triangles).reshape(-1, 3)
    lo = np.array([flat[:, k].min() for k in range(3)], dtype=np.float64)
    hi = np.array([flat[:, k].max() for k in range(3)], dtype=np.float64)
    return lo, hi


def box_centre(triangles64: np.ndarray) -> tuple:
    """The float64 centre of the triangles' box: the origin of a mesh's local frame."""
    return _centre(*corner_box(triangles64))


def _centre(lo: np.ndarray, hi: np.ndarray) -> tuple:
    return tuple(float(c) for c in (lo + hi) * 0.5)


def triangle_areas_x2(triangles: np.ndarray) -> np.ndarray:
    """Twice each triangle's area, float64, from the given corners."""
    t = np.asarray(triangles, dtype=np.float64)
    return np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _abs_cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Componentwise bound of |a x b| from |a| and |b|: (a_y b_z + a_z b_y, ...)."""
    return np.stack([a[:, 1] * b[:, 2] + a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] + a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] + a[:, 1] * b[:, 0]], axis=1)


def decimal_noise(triangles64: np.ndarray) -> np.ndarray:
    """Per component, how much of (v1 - v0) x (v2 - v0) rounding each coordinate to float64
    (by 2^-53 of itself) can make: to first order 2^-53 ((|v0| + |v1|) x |e2| + |e1| x (|v0| +
    |v2|)) with e1 = v1 - v0, e2 = v2 - v0 (x the componentwise bound :func:`_abs_cross`).
    It scales with each coordinate, not with the mesh: a 1e-30 sliver at the origin is not
    noise, a 1e-9 one at 1e7 is. (n, 3)."""
    t = np.asarray(triangles64, dtype=np.float64)
    a = np.abs(t)
    e1, e2 = np.abs(t[:, 1] - t[:, 0]), np.abs(t[:, 2] - t[:, 0])
    return 2.0**-53 * (_abs_cross(a[:, 0] + a[:, 1], e2) + _abs_cross(e1, a[:, 0] + a[:, 2]))


def zero_area_mask(source: np.ndarray, triangles32: np.ndarray) -> np.ndarray:
    """True for triangles that are degenerate in the file's coordinates (every component of
    the cross product within DECIMAL_NOISE_FACTOR times its decimal_noise: what exactly
    collinear decimals can come out as) or in the float32 local corners the renderer sees
    (exactly collinear: ``triangle_areas_x2(triangles32) == 0``).

    A chunk of triangles at a time (:data:`CHUNK_TRIANGLES`), each turned to coordinate
    rows (:func:`_rows`) so that every operation runs over contiguous arrays; the same
    operations in the same order as :func:`decimal_noise` and ``np.cross``, so the same
    bits (tests/scene/test_mesh_checks.py compares them). The noise itself is computed only
    for the triangles whose cross product is below a bound on it (:func:`_noise_bound`)."""
    lo, hi = corner_box(source)
    largest = max(np.abs(lo).max(), np.abs(hi).max())
    mask = np.empty(len(source), dtype=bool)
    for part in _chunks(len(source)):
        mask[part] = _zero_area_rows(_rows(source[part]), _rows(triangles32[part]), largest)
    return mask


def _zero_area_rows(source: np.ndarray, local: np.ndarray, largest: float) -> np.ndarray:
    """:func:`zero_area_mask` of one chunk, from the float64 rows (:func:`_rows`) of its
    source corners and of its float32 local corners; no source coordinate is larger than
    ``largest`` in magnitude."""
    v0, v1, v2 = source
    bound = _noise_bound(largest)
    x, y, z = _cross_components(v1 - v0, v2 - v0)
    collinear = (np.abs(x) <= bound) & (np.abs(y) <= bound) & (np.abs(z) <= bound)  # may be: the rule decides
    maybe = np.flatnonzero(collinear)
    if len(maybe):
        collinear[maybe] = _decimal_collinear(source[:, :, maybe])
    w0, w1, w2 = local
    x, y, z = _cross_components(w1 - w0, w2 - w0)
    return collinear | ((x == 0) & (y == 0) & (z == 0))


def _decimal_collinear(source: np.ndarray) -> np.ndarray:
    """Every component of |(v1 - v0) x (v2 - v0)| of the ``source`` rows within
    DECIMAL_NOISE_FACTOR times :func:`decimal_noise`, computed as it computes it."""
    v0, v1, v2 = source
    e1, e2 = v1 - v0, v2 - v0
    a0, a1, a2 = np.abs(v0), np.abs(v1), np.abs(v2)
    noise = 2.0**-53 * (_abs_cross_rows(a0 + a1, np.abs(e2)) + _abs_cross_rows(np.abs(e1), a0 + a2))
    return (np.abs(_cross_rows(e1, e2)) <= DECIMAL_NOISE_FACTOR * noise).all(axis=0)


def _noise_bound(largest: float) -> float:
    """An upper bound on DECIMAL_NOISE_FACTOR x :func:`decimal_noise` (as computed) of any
    component, for coordinates up to ``largest`` in magnitude: each of its four products is
    at most (2 largest)^2, so the noise is at most 2^-53 16 largest^2 = 2^-49 largest^2;
    the factor 1 + 2^-40 covers the roundings (a few of 2^-53 each). A triangle with a
    component of its cross product above it is not collinear, and the noise (most of the
    rule's arithmetic) is computed only for the others. Where the bound would be near
    float64's underflow (roundings there are not relative), it is infinite: every
    triangle goes through the rule."""
    bound = DECIMAL_NOISE_FACTOR * 2.0**-49 * largest * largest * (1.0 + 2.0**-40)
    return bound if bound > 2.0**-900 else math.inf


def _rows(triangles: np.ndarray) -> np.ndarray:
    """float64 (3 corners, 3 coordinates, n): each coordinate of each corner one
    contiguous row (numpy is several times faster on those than on (n, 3) columns)."""
    return np.ascontiguousarray(np.asarray(triangles).transpose(1, 2, 0), dtype=np.float64)


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of (3, n) rows, as ``np.cross`` computes it: (a1 b2 - a2 b1, a2 b0 - a0 b2,
    a0 b1 - a1 b0), each product rounded, then the difference. The float32 corners' one is
    zero or at least ~1e-106 in each component (products of nonzero differences of
    float32 values are at least 2^-298), so "any component nonzero" is "area > 0"."""
    return np.stack(_cross_components(a, b))


def _cross_components(a: np.ndarray, b: np.ndarray) -> tuple:
    """The three rows of :func:`_cross_rows`, not stacked (a copy the callers that test
    each component need not make)."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _abs_cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`_abs_cross` of (3, n) rows."""
    return np.stack([a[1] * b[2] + a[2] * b[1], a[2] * b[0] + a[0] * b[2], a[0] * b[1] + a[1] * b[0]])


def count_duplicates(triangles: np.ndarray, hashes: np.ndarray | None = None) -> int:
    """Triangles whose three corners (in any order) equal an earlier triangle's.

    Each triangle is hashed to 64 bits as the sum of its corners' hashes, which no corner
    order changes (:func:`_triangle_hashes`). Triangles whose hash no other has are
    distinct; :func:`_shared_hashes` finds the hash values that repeat in linear passes,
    and only the triangles with one of those (the duplicates, and any hash collision;
    :func:`_rows_with`) are put in one corner order (:func:`_canonical`) and compared byte
    for byte. ``np.unique`` of the 36-byte rows took 2 s for 4M triangles, one sort of the
    hashes 0.3 s. ``hashes``: the triangles' :func:`_triangle_hashes` when the caller has
    them (:func:`_indexed_hashes`)."""
    n = len(triangles)
    if n < 2:
        return 0
    hashes = _all_triangle_hashes(triangles) if hashes is None else hashes
    shared = _shared_hashes(hashes)
    if not len(shared):
        return 0
    rows = _rows_with(hashes, shared)
    exact = np.ascontiguousarray(_canonical(np.asarray(triangles)[rows]).reshape(9, -1).T)
    return len(rows) - len(np.unique(exact.view(np.dtype((np.void, 36))).ravel()))


# Below this many hashes one sort of them is cheaper than another bucket round.
SORT_HASHES_BELOW = 1 << 16
# Round r buckets the hashes by the top bits of hash * _ROUND_MIX[r % 4]: multiplying by an
# odd number is a bijection of the 64-bit values, so equal hashes still share a bucket, while
# those that shared one in an earlier round are spread afresh (rounds never run out of bits).
_ROUND_MIX = (np.uint64(1), np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F),
              np.uint64(0x165667B19E3779F9))


def _shared_hashes(hashes: np.ndarray) -> np.ndarray:
    """The sorted hash values that more than one entry of ``hashes`` (uint64) has.

    Linear, where a sort of every hash is not: each round buckets the hashes left, about
    as many buckets as hashes, and keeps only those whose bucket holds another
    (:func:`_crowded`): a hash alone in its bucket is had by no other row. A round keeps
    about 63 % of the hashes, so after a few rounds few are left, and one sort of those
    finds the values that repeat. (Sorting was the cost: ~70 ns a hash here.) Where a
    round keeps nearly all (the hashes left are mostly repeated ones), they are sorted.
    """
    lib = native.library()
    left = _thinned(hashes) if lib is None else native.crowded_rounds(lib, hashes, SORT_HASHES_BELOW)
    left = np.sort(left)
    repeats = left[1:][left[1:] == left[:-1]]  # sorted: each value once is a run's first
    return repeats[np.r_[True, repeats[1:] != repeats[:-1]]] if len(repeats) else repeats


def _thinned(hashes: np.ndarray) -> np.ndarray:
    """The bucket rounds of :func:`_shared_hashes` in numpy (where the C library is not
    here; :func:`rayfarm.scene.native.crowded_rounds` keeps another subset, with the same
    repeated values): a subset of ``hashes`` that keeps every repeated value, at most
    SORT_HASHES_BELOW long unless the rounds stop thinning."""
    left, round_ = hashes, 0
    while len(left) > SORT_HASHES_BELOW:
        before = len(left)
        out = np.empty(before, np.uint64) if left is hashes else left  # later rounds compact in place
        left = _crowded(left, round_, int(before - 1).bit_length(), out)
        round_ += 1
        if len(left) > before - before // 8:  # nearly all repeats (a mesh stored twice): rounds thin no more
            break
    return left


def _crowded(left: np.ndarray, round_: int, bits: int, out: np.ndarray) -> np.ndarray:
    """The entries of ``left`` whose round-``round_`` bucket (of ``2**bits``,
    :func:`_buckets`) holds another entry, in order, written to the front of ``out``
    (which may be ``left`` itself: an entry is written at or before where it was read).

    Counts are uint8 (a 4 MB table for 4M hashes, where np.bincount's int64 one is 32 MB
    and 2-3 times slower to fill); a bucket of 256 or more would wrap, which the total
    shows (it is then short of ``len(left)``), and np.bincount counts instead. Buckets are
    computed a chunk at a time, so no array of them the size of ``left`` is made."""
    counts = np.zeros(1 << bits, np.uint8)
    for chunk in _chunks(len(left)):
        b = _buckets(left[chunk], round_, bits)
        np.add.at(counts, b, np.broadcast_to(np.uint8(1), b.shape))  # increments without an array of them
    if int(counts.sum(dtype=np.int64)) != len(left):
        counts = np.bincount(_buckets(left, round_, bits), minlength=1 << bits)
    crowded, kept = counts > 1, 0
    for chunk in _chunks(len(left)):
        mask = np.take(crowded, _buckets(left[chunk], round_, bits))
        k = int(np.count_nonzero(mask))
        np.compress(mask, left[chunk], out=out[kept:kept + k])
        kept += k
    return out[:kept]


def _buckets(hashes: np.ndarray, round_: int, bits: int) -> np.ndarray:
    """int64 bucket (0 .. 2**bits - 1) of each hash in round ``round_``: the top ``bits`` of
    ``hash * _ROUND_MIX[round_ % 4]`` (module doc of :func:`_shared_hashes`)."""
    mix = _ROUND_MIX[round_ % len(_ROUND_MIX)]
    b = np.multiply(hashes, mix) if round_ % len(_ROUND_MIX) else hashes.copy()
    np.right_shift(b, np.uint64(64 - bits), out=b)
    return b.view(np.int64)


def _rows_with(hashes: np.ndarray, shared: np.ndarray) -> np.ndarray:
    """Indices of the entries of ``hashes`` whose value is in the sorted ``shared``: a
    table of the shared values' top bits first (one cheap lookup a hash), then a binary
    search for the few that pass (a search of every hash took 250 ms for 4M)."""
    bits = max(int(len(hashes) - 1).bit_length(), 1)
    table = np.zeros(1 << bits, dtype=bool)
    table[_buckets(shared, 0, bits)] = True
    maybe = np.concatenate([np.flatnonzero(np.take(table, _buckets(hashes[chunk], 0, bits))) + chunk.start
                            for chunk in _chunks(len(hashes))])
    h = hashes[maybe]
    return maybe[shared[np.minimum(np.searchsorted(shared, h), len(shared) - 1)] == h]


def _canonical(triangles: np.ndarray) -> np.ndarray:
    """float32 (3 corners, 3 coordinates, n): each triangle's corners sorted
    lexicographically (x, then y, then z; three compare-exchanges), -0.0 written as 0.0
    (the same corner)."""
    t = np.ascontiguousarray(np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3).transpose(1, 2, 0))
    for i, j in ((0, 1), (1, 2), (0, 1)):
        a, b = t[i], t[j]
        later = (a[0] > b[0]) | ((a[0] == b[0]) & ((a[1] > b[1]) | ((a[1] == b[1]) & (a[2] > b[2]))))
        t[i], t[j] = np.where(later, b, a), np.where(later, a, b)
    return t + np.float32(0.0)


# Odd 64-bit multipliers (golden ratio, xxHash's, splitmix64's): the x|y word and z are
# multiplied apart and xored, then splitmix64's finaliser mixes every bit into the top ones,
# which the duplicate count's buckets use; corners that differ only in a few high bits
# (float exponents) still hash apart.
_MIX_XY, _MIX_Z, _MIX_OUT = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x94D049BB133111EB)


def _all_triangle_hashes(triangles: np.ndarray) -> np.ndarray:
    """:func:`_triangle_hashes` of every triangle, a chunk at a time."""
    hashes = np.empty(len(triangles), np.uint64)
    for part in _chunks(len(triangles)):
        hashes[part] = _triangle_hashes(triangles[part])
    return hashes


def _triangle_hashes(triangles: np.ndarray) -> np.ndarray:
    """uint64 hash of each float32 ``(n, 3, 3)`` triangle: the sum (wrapping) of its three
    corners' :func:`_corner_hashes`, so the same corners in any order hash the same."""
    h = _corner_hashes(np.asarray(triangles, dtype=np.float32).reshape(-1, 3))
    return h[0::3] + h[1::3] + h[2::3]  # three strided adds: sum(axis=1) of (n, 3) is 15 times slower


def _indexed_hashes(positions32: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """:func:`_triangle_hashes` of ``positions32[corners]``, from one hash per position
    (a mesh has about half as many positions as triangles, a sixth of its corners)."""
    per_position = _position_hashes(positions32)
    hashes = np.empty(len(corners), np.uint64)
    for chunk in _chunks(len(corners)):
        _summed_hashes(per_position, parts.index_rows(corners, chunk), hashes[chunk])
    return hashes


def _position_hashes(positions32: np.ndarray) -> np.ndarray:
    """:func:`_corner_hashes` of every float32 ``(m, 3)`` position, a chunk at a time."""
    per_position = np.empty(len(positions32), np.uint64)
    for chunk in _chunks(len(positions32)):
        per_position[chunk] = _corner_hashes(positions32[chunk])
    return per_position


def _summed_hashes(per_position: np.ndarray, index: np.ndarray, out: np.ndarray) -> None:
    """``out`` = the (wrapping) sum of the three corners' ``per_position`` hashes of each
    intp ``(n, 3)`` row of ``index``."""
    h = np.take(per_position, index, mode="clip")
    np.add(h[:, 0], h[:, 1], out=out)
    np.add(out, h[:, 2], out=out)


def _corner_hashes(corners: np.ndarray) -> np.ndarray:
    """uint64 hash of each float32 ``(m, 3)`` corner's bits, -0.0 taken as 0.0 (the same
    corner): x and y paired into one 64-bit word, z the other, each multiplied by an odd
    constant, xored and finalised (splitmix64's xor-shift-multiply). In place on a few
    (m,) arrays: ten operations a corner."""
    bits = (np.asarray(corners, dtype=np.float32) + np.float32(0.0)).view(np.uint32).reshape(-1, 3)
    h = bits[:, 1].astype(np.uint64)
    h <<= np.uint64(32)
    h |= bits[:, 0]
    h *= _MIX_XY
    z = bits[:, 2].astype(np.uint64)
    z *= _MIX_Z
    h ^= z
    h ^= h >> np.uint64(31)
    h *= _MIX_OUT
    h ^= h >> np.uint64(29)
    return h


def _trimesh_material(geometry, index: int) -> Material:
    """The diffuse colour trimesh found for one geometry, else white. Its images are never
    touched: without Pillow trimesh's image attributes raise (a PLY with UVs ended in
    ``No module named 'PIL'``); :mod:`rayfarm.scene.gltf` and :mod:`rayfarm.scene.ply`
    read textures."""
    visual = getattr(geometry, "visual", None)
    material = getattr(visual, "material", None)
    if material is None:
        return default_material()
    name = getattr(material, "name", None) or f"material{index}"
    color = getattr(material, "baseColorFactor", None)
    if color is None:
        color = getattr(material, "diffuse", None)
    kd = WHITE
    if color is not None:
        color = np.asarray(color)
        # trimesh keeps colours as uint8 0..255 (and sometimes floats 0..1)
        scale = 255.0 if color.dtype.kind in "ui" else 1.0
        kd = tuple(float(c) / scale for c in color.reshape(-1)[:3])
    return Material(name, kd)


def _gltf_prepass(path: pathlib.Path) -> tuple:
    """``(header, binary chunk)`` of a glTF file that has UVs, colours or base colour
    textures, else ``(None, None)``: trimesh then reads it alone, as before (and reports
    a malformed file its own way). The header's triangle count is checked against the
    scene limit first, before any buffer is read."""
    try:
        header = gltf.read_header(path)
    except (OSError, ValueError, TypeError, AttributeError, RecursionError, struct.error):
        return None, None
    if not isinstance(header, dict):
        return None, None
    limits.check_scene_triangles(gltf.triangle_count(header), str(path))
    try:
        if gltf.needs_attributes(header):
            return header, gltf.read_binary(path)
    except (OSError, ValueError, TypeError, AttributeError, RecursionError, struct.error):
        pass
    return None, None


def _trimesh_load(path: pathlib.Path, header, binary):
    """trimesh's reading of ``path`` (for glTF with attributes, of its marked copy)."""
    import trimesh

    source, kwargs = str(path), {"process": False}
    if path.suffix.lower() == ".ply":
        kwargs["fix_texture"] = False  # faces index the file's vertices (rayfarm.scene.ply)
    if header is not None:
        source, kwargs["file_type"] = gltf.marked_copy(header, binary)
        kwargs["resolver"] = trimesh.resolvers.FilePathResolver(str(path))
    try:
        return trimesh.load(source, **kwargs)
    except Exception as exc:  # third-party parsers raise anything on bad bytes
        raise SceneError(f"{path}: cannot read {path.suffix[1:].upper()} mesh: {type(exc).__name__}: {exc}") from None


def _pieces(path, loaded) -> list:
    """``[(float64 world vertices, geometry)]`` of a trimesh load, scene graphs flattened."""
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        pieces = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            geometry = loaded.geometry[name]
            if isinstance(geometry, trimesh.Trimesh):
                pieces.append((trimesh.transform_points(geometry.vertices, transform), geometry))
        return pieces
    if isinstance(loaded, trimesh.Trimesh):
        return [(loaded.vertices, loaded)]
    raise SceneError(f"{path}: holds no triangle mesh (trimesh read a {type(loaded).__name__})")


def _checked_faces(path, geometry, n_vertices: int) -> np.ndarray:
    """int64 ``(t, 3)`` faces of a trimesh geometry; an index past its vertices is a SceneError."""
    faces = np.asarray(geometry.faces, dtype=np.int64)
    if len(faces) and (faces.min() < 0 or faces.max() >= n_vertices):
        raise SceneError(
            f"{path}: face index out of range ({int(faces.min())}..{int(faces.max())} for {n_vertices} vertices)"
        )
    return faces


def _gltf_material(header, geometry, index: int, texture_of: dict, textures: list) -> Material:
    """A glTF geometry's material: the file's name and base colour factor, the decoded texture."""
    k = gltf.material_index_of(geometry)
    if k < 0:
        return default_material()
    kd = gltf.base_colour_factor(header, k, _trimesh_material(geometry, index).kd)
    t = texture_of.get(k, -1)
    return Material(gltf.material_name(header, k, f"material{index}"), kd, textures[t].name if t >= 0 else None, t)


def _read_with_trimesh(path: pathlib.Path, strict: bool = False) -> parts.MeshPart:
    """PLY/glTF/GLB/STL/OFF through trimesh, scene graphs flattened with their transforms;
    UVs, colours and textures of PLY and glTF by :mod:`~rayfarm.scene.ply` and
    :mod:`~rayfarm.scene.gltf`."""
    is_ply = path.suffix.lower() == ".ply"
    header, binary = _gltf_prepass(path) if path.suffix.lower() in (".gltf", ".glb") else (None, None)
    pieces = _pieces(path, _trimesh_load(path, header, binary))
    texture_of, textures = gltf.base_colour_textures(header, path, binary, strict) if header else ({}, [])
    if is_ply:
        ply_mat, textures = ply.ply_material(path, strict)
    out = []
    for i, (vertices, geometry) in enumerate(pieces):
        vertices, faces = np.asarray(vertices, dtype=np.float64), _checked_faces(path, geometry, len(vertices))
        if len(faces) == 0:
            continue
        uv = colour = None
        if is_ply:
            material = ply_mat
            uv, colour = ply.ply_attributes(path, geometry, faces)
        elif header is not None:
            material = _gltf_material(header, geometry, i, texture_of, textures)
            uv, colour = gltf.geometry_attributes(geometry, faces)
        else:
            material = _trimesh_material(geometry, i)
        out.append(parts.MeshPart(vertices, faces, np.zeros(len(faces), np.int32), [material], uv, colour,
                                  list(textures)))
    if not out:
        raise SceneError(f"{path}: no triangles: empty mesh")
    return parts.concatenate(out)


def _read_one(path, strict: bool = False) -> parts.MeshPart:
    """One file as a :class:`~rayfarm.scene.parts.MeshPart`."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such mesh file" + (" (it is a directory)" if path.is_dir() else ""))
    size = path.stat().st_size
    if size > MAX_MESH_FILE_BYTES:  # checked before reading: a wrong path must not fill memory
        raise SceneError(f"{path}: {size / 2**30:.1f} GiB is over the {MAX_MESH_FILE_BYTES / 2**30:.0f} GiB "
                         "MAX_MESH_FILE_BYTES cap for one mesh file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            return read_obj(path, strict)
        if suffix == ".ply":
            part = _read_ply(path, strict)
            if part is not None:
                return part
    except OSError as exc:
        raise SceneError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if suffix in TRIMESH_SUFFIXES:
        return _read_with_trimesh(path, strict)
    raise SceneError(f"{path}: unsupported mesh format {suffix!r} (supported: {', '.join(SUPPORTED_SUFFIXES)})")


def _read_ply(path: pathlib.Path, strict: bool):
    """A binary PLY file by :mod:`rayfarm.scene.ply`, or None for trimesh (ASCII, or a
    header it does not parse); the header's face count is checked first either way."""
    header = ply.read_header(path)
    ply.check_size(path, header)
    if header is None or header.format == "ascii":
        return None
    return ply.read_binary(path, header, strict)


def _check_finite(path, part: parts.MeshPart) -> tuple:
    """The corner box ``(lo, hi)`` of one file's triangles (of the positions they use);
    NaN or Inf in a triangle is a SceneError (trimesh readers do not check), and so is a
    coordinate past float32. The box says both: min and max propagate NaN and are +-Inf
    where any coordinate is."""
    lo, hi = _used_box(part)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        bad = (~np.isfinite(part.positions).all(axis=1))[part.corners].any(axis=1)
        raise SceneError(f"{path}: {int(bad.sum())} of {len(part)} triangles have a NaN or Inf vertex coordinate")
    big = max(np.abs(lo).max(), np.abs(hi).max())
    if big > np.finfo(np.float32).max:
        raise SceneError(f"{path}: coordinate {big:g} overflows float32")
    return lo, hi


def _used_box(part: parts.MeshPart) -> tuple:
    """``corner_box(_used_positions(part))``, the same bits, mostly without finding which
    positions are used (a scatter of every corner, 11 ns a triangle): the box of all the
    positions is the used ones' when, on each side, a position at the extreme is used
    (:func:`_all_used`). Bit for bit because equal nonzero floats are the same bits; a
    side at zero is the used ones' only when the column's zeros have one sign (min and
    max may return either of 0.0 and -0.0). Otherwise, and where a coordinate is not
    finite (an unused NaN is no error), the used positions are found."""
    positions = part.positions
    lo, hi, at = np.empty(3), np.empty(3), []
    lows, highs = _column_extremes(positions)
    for k in range(3):
        lo[k], hi[k] = positions[lows[k], k], positions[highs[k], k]
        at += [lows[k], highs[k]]
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return corner_box(_used_positions(part))
    if any((lo[k] == 0 or hi[k] == 0) and _mixed_zeros(positions[:, k]) for k in range(3)):
        return corner_box(_used_positions(part))
    if not _all_used(part.corners, set(at), len(positions)):
        return corner_box(_used_positions(part))
    return lo, hi


def _column_extremes(positions: np.ndarray) -> tuple:
    """``(argmin, argmax)`` of each column of ``positions`` as lists (numpy's: a column's
    first NaN where it has one), in one C pass where the library is here."""
    lib = native.library()
    if lib is not None and native.position_layout(positions) is not None:
        return native.column_extremes(lib, positions)
    columns = [positions[:, k] for k in range(3)]
    return [int(np.argmin(c)) for c in columns], [int(np.argmax(c)) for c in columns]


def _mixed_zeros(column: np.ndarray) -> bool:
    """Whether ``column`` holds both 0.0 and -0.0."""
    signs = np.signbit(column[column == 0])
    return bool(signs.any() and not signs.all())


def _all_used(corners: np.ndarray, indices: set, n_positions: int) -> bool:
    """Whether every position index in ``indices`` (a few) is some triangle's corner.
    Each is looked for first in the chunk of triangles where it would be if triangles
    came in the order of their positions (most meshes' files are close to it: found
    there, a chunk decides), then every chunk is compared with those not found yet."""
    chunks = _chunks(len(corners))
    left = set(indices)
    for i in sorted(left):
        expected = chunks[min(i * len(chunks) // max(n_positions, 1), len(chunks) - 1)]
        if (parts.index_rows(corners, expected) == i).any():
            left.discard(i)
    for chunk in chunks if left else ():
        block = parts.index_rows(corners, chunk)
        left = {i for i in left if not (block == i).any()}
        if not left:
            break
    return not left


def _used_positions(part: parts.MeshPart) -> np.ndarray:
    """The positions some triangle uses (all of them, not copied, in the common case): the
    triangles' box is theirs, a third as many rows as the corners."""
    used = np.zeros(len(part.positions), dtype=bool)
    for chunk in _chunks(len(part.corners)):  # a chunk of intp indices at a time (parts.index_rows)
        used[parts.index_rows(part.corners, chunk)] = True
    return part.positions if used.all() else part.positions[used]


def _local_positions(part: parts.MeshPart, centre: tuple) -> np.ndarray:
    """float32 ``positions - centre``, rounded once: gathered by the corners, the same bits
    as the float64 corners less the centre rounded to float32, from a third as many rows
    (:func:`_local_positions_numpy`, in C where the library is here)."""
    lib = native.library()
    if lib is not None and native.position_layout(part.positions) is not None:
        return native.local_positions(lib, part.positions, centre)
    return _local_positions_numpy(part, centre)


def _local_positions_numpy(part: parts.MeshPart, centre: tuple) -> np.ndarray:
    """:func:`_local_positions` in numpy, a chunk of rows at a time."""
    local = np.empty(part.positions.shape, np.float32)
    source, out = np.ascontiguousarray(part.positions).reshape(-1), local.reshape(-1)
    # flat rows with the centre tiled: (v, 3) - (3,) has an inner loop of 3 (3-4 times slower)
    step = 3 * CHUNK_TRIANGLES
    tiled = np.tile(np.asarray(centre, dtype=np.float64), CHUNK_TRIANGLES)
    wide = np.empty(step, np.float64)
    for i in range(0, len(source), step):
        x = source[i:i + step]
        w = wide[:len(x)]
        w[...] = x  # float64, exactly
        np.subtract(w, tiled[:len(x)], out=w)
        out[i:i + step] = w  # the float64 difference rounded to float32
    return local


def _zero_area_by_rule(positions: np.ndarray, index: np.ndarray, local: np.ndarray, largest: float) -> np.ndarray:
    """:func:`_zero_area_rows` of the triangles whose intp ``(k, 3)`` corner indices into
    ``positions`` are ``index`` and whose float32 local corners are ``local``: their float64
    source rows gathered here, ``largest`` bounding every coordinate."""
    return _zero_area_rows(_rows(np.take(positions, index, axis=0)), _rows(local), largest)


def _zero_area_of_part(part: parts.MeshPart, local: np.ndarray, largest: float) -> np.ndarray:
    """:func:`zero_area_mask` of a part's triangles, whose float32 local corners are
    ``local`` and coordinates at most ``largest`` in magnitude: a chunk at a time, each
    chunk's float64 rows gathered from the positions (no float64 corners the size of the
    mesh). The reference for :func:`_triangle_pass`'s zero-area mask."""
    mask = np.empty(len(local), dtype=bool)
    for chunk in _chunks(len(local)):
        mask[chunk] = _zero_area_by_rule(part.positions, parts.index_rows(part.corners, chunk), local[chunk], largest)
    return mask


def _triangle_pass(part: parts.MeshPart, local_positions: np.ndarray, lo, hi, centre) -> tuple:
    """``(local, zero, hashes)`` of a part's triangles (:func:`_triangle_pass_numpy`), by
    the C pass of :mod:`~rayfarm.scene.native` where it is built and reads the corners in
    place: the same bits."""
    lib = native.library()
    if lib is None or native.corner_layout(part.corners) is None:
        return _triangle_pass_numpy(part, local_positions, lo, hi, centre)
    local, maybe, hashes = native.triangle_pass(lib, local_positions, part.corners, area_bound.bounds(lo, hi, centre))
    zero = np.zeros(len(local), dtype=bool)
    largest = max(np.abs(lo).max(), np.abs(hi).max())
    rows = np.flatnonzero(maybe)  # none, on most meshes: those the float32 bound did not prove kept
    for chunk in _chunks(len(rows)):
        at = rows[chunk]
        zero[at] = _zero_area_by_rule(part.positions, part.corners[at].astype(np.intp), local[at], largest)
    return local, zero, hashes


def _triangle_pass_numpy(part: parts.MeshPart, local_positions: np.ndarray, lo, hi, centre) -> tuple:
    """``(local, zero, hashes)`` of a part's triangles in one pass, a chunk at a time: the
    float32 local corners gathered from ``local_positions`` (:func:`_local_positions`),
    the :func:`zero_area_mask` of each triangle and its :func:`_triangle_hashes`. Each
    chunk's corner indices are read once and its temporaries stay in the cache.

    The zero-area rule's float64 work runs only on the triangles that the float32 test
    of :mod:`~rayfarm.scene.area_bound` does not prove kept (none, on most meshes); the
    hashes come from one hash per position (:func:`_position_hashes`). ``lo``, ``hi``:
    the used positions' box, ``centre`` its centre. The same arrays as
    :func:`_zero_area_of_part` and :func:`_indexed_hashes` (tests/scene/test_mesh_checks.py)."""
    n = len(part)
    local = np.empty((n, 3, 3), np.float32)
    zero = np.zeros(n, dtype=bool)
    hashes = np.empty(n, np.uint64)
    per_position = _position_hashes(local_positions)
    largest = max(np.abs(lo).max(), np.abs(hi).max())
    abc = area_bound.bounds(lo, hi, centre)
    scratch = area_bound.Scratch(min(n, CHUNK_TRIANGLES))
    for chunk in _chunks(n):
        index = parts.index_rows(part.corners, chunk)
        # mode="clip": an unbuffered take (the default "raise" buffers ``out``); the
        # indices were checked by the reader, so clipping changes none of them
        np.take(local_positions, index, axis=0, out=local[chunk], mode="clip")
        if abc is None:
            maybe = np.arange(len(index))
        else:
            maybe = np.flatnonzero(~area_bound.surely_kept(local[chunk], abc, scratch))
        if len(maybe):
            zero[chunk][maybe] = _zero_area_by_rule(part.positions, index[maybe], local[chunk][maybe], largest)
        _summed_hashes(per_position, index, hashes[chunk])
    return local, zero, hashes


def _kept(array, keep):
    """``array[keep]`` contiguous (``keep`` None: all of it, not copied), or None for an
    absent attribute."""
    if array is None:
        return None
    return np.ascontiguousarray(array if keep is None else array[keep])


def load_mesh(paths, strict: bool = False) -> Mesh:
    """Load one mesh file or a list of them into one :class:`Mesh` (see the module doc).
    ``strict``: a missing material library or texture is a SceneError, not a warning."""
    if isinstance(paths, (str, pathlib.Path)):
        paths = [paths]
    paths = [pathlib.Path(p) for p in paths]
    if not paths:
        raise SceneError("no mesh files given")
    read, boxes = [], []
    for path in paths:
        read.append(_read_one(path, strict))
        boxes.append(_check_finite(path, read[-1]))
    part = parts.concatenate(read)
    limits.check_scene_triangles(len(part), ", ".join(map(str, paths)))
    # The box of all files from each file's: min and max are exact, so this is box_centre(part.triangles).
    lo, hi = np.min([lo for lo, _ in boxes], axis=0), np.max([hi for _, hi in boxes], axis=0)
    centre = _centre(lo, hi)
    local_positions = _local_positions(part, centre)
    local, zero, hashes = _triangle_pass(part, local_positions, lo, hi, centre)
    dropped = int(np.count_nonzero(zero))
    keep = ~zero if dropped else None  # nothing dropped: keep the arrays as they are, no copies
    local, material_index, hashes = _kept(local, keep), _kept(part.material_index, keep), _kept(hashes, keep)
    if len(local) == 0:
        raise SceneError(f"{', '.join(map(str, paths))}: all {dropped} triangles have zero area: empty mesh")
    if dropped:
        log.info("%s: dropped %d zero-area triangles", paths[0], dropped)
    source, materials, textures = len(part), part.materials, tuple(part.textures)
    uv, colour = _kept(part.uv, keep), _kept(part.vertex_colour, keep)
    # The positions and corner indices (~18-30 B a triangle) are done with: freed before
    # the duplicate count's buckets, so that they do not raise the load's peak.
    del read, part, local_positions, zero
    stats = MeshStats(source, dropped, count_duplicates(local, hashes))
    return Mesh(local, material_index.astype(np.int32, copy=False), materials, stats,
                tuple(str(p) for p in paths), centre, uv, colour, textures)
