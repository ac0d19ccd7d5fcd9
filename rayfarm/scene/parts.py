"""What a mesh reader returns for one file or one glTF primitive, and how parts join.

A :class:`MeshPart` is the vertex positions of one source and its triangles as corner
indices into them, with their materials and, when the source has them, per-corner
texture coordinates and vertex colours, and the textures its materials index. The
triangles stay an index (``triangles`` gathers them): ``load_mesh`` makes its float32
corners from the positions, and a float64 copy of every corner (72 B a triangle) is
never made. Positions are float64, or float32 where the file stores float32 (a binary
PLY's, possibly a view of the file itself): every use widens them to float64, which
holds float32 values exactly, so either kind gives the same mesh. :func:`concatenate`
joins the parts of a scene graph or of several files into one: material indices are
offset, texture indices point into one table holding each distinct image once, and a
part without UVs (or colours) next to one with them gets zeros (or white, which tints
nothing).
"""

import dataclasses
from dataclasses import dataclass, field

import numpy as np


@dataclass
class MeshPart:
    """One source's float64 (or float32, module doc) ``(v, 3)`` ``positions`` and
    ``(t, 3)`` integer ``corners`` into them (checked; int64, or a binary PLY's int32 view
    of its face records: :func:`index_rows` reads them a chunk at a time), int32 ``(t,)``
    material indices into ``materials``, optional float32
    ``uv`` ``(t, 3, 2)`` (v up, see :mod:`rayfarm.scene.textures`) and linear
    ``vertex_colour`` ``(t, 3, 3)``, and the :class:`~rayfarm.scene.textures.Texture` list
    the materials' ``texture_index`` names."""

    positions: np.ndarray
    corners: np.ndarray
    material_index: np.ndarray
    materials: list
    uv: np.ndarray | None = None
    vertex_colour: np.ndarray | None = None
    textures: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.corners)

    @property
    def triangles(self) -> np.ndarray:
        """float64 ``(t, 3, 3)`` corners (a new array: the whole mesh in float64)."""
        # np.take, not positions[...]: the same gather, 2-3 times as fast (numpy 2.4)
        return np.take(self.positions, self.corners, axis=0).astype(np.float64, copy=False)


def _joined(parts, name: str, width: int, fill: float):
    """The parts' per-corner ``name`` arrays concatenated, ``fill`` where a part has none;
    None when no part has any (an absent feature costs nothing)."""
    if all(getattr(p, name) is None for p in parts):
        return None
    arrays = [getattr(p, name) if getattr(p, name) is not None else np.full((len(p), 3, width), fill, np.float32)
              for p in parts]
    return np.ascontiguousarray(np.concatenate(arrays), dtype=np.float32)


def _merge_textures(parts) -> tuple:
    """One texture table for all parts (each distinct texture once, by hash) and each
    part's materials re-pointed into it."""
    table, by_hash, materials = [], {}, []
    for part in parts:
        remap = []
        for texture in part.textures:
            if texture.hash not in by_hash:
                by_hash[texture.hash] = len(table)
                table.append(texture)
            remap.append(by_hash[texture.hash])
        materials.extend(m if m.texture_index < 0 else dataclasses.replace(m, texture_index=remap[m.texture_index])
                         for m in part.materials)
    return table, materials


def concatenate(parts) -> MeshPart:
    """All ``parts`` as one, in order (see the module doc)."""
    parts = list(parts)
    if len(parts) == 1:
        return parts[0]
    offsets = np.cumsum([0] + [len(p.materials) for p in parts[:-1]])
    material_index = np.concatenate([p.material_index + np.int32(o) for p, o in zip(parts, offsets)])
    first_vertex = np.cumsum([0] + [len(p.positions) for p in parts[:-1]])
    textures, materials = _merge_textures(parts)
    return MeshPart(
        np.concatenate([p.positions for p in parts]),
        np.concatenate([p.corners.astype(np.int64) + v for p, v in zip(parts, first_vertex)]),
        material_index.astype(np.int32),
        materials,
        _joined(parts, "uv", 2, 0.0),
        _joined(parts, "vertex_colour", 3, 1.0),
        textures,
    )


def index_rows(corners: np.ndarray, rows: slice) -> np.ndarray:
    """intp ``(n, 3)`` corner indices of the triangles ``rows`` of ``corners`` (not copied
    when they are intp already). A binary PLY's corners are a view of its face records:
    int32 13 bytes apart, unaligned, which numpy converts one value at a time, 5-6 times
    slower than it copies each row as one 12-byte item and widens the packed rows."""
    block = corners[rows]
    if block.dtype == np.dtype("=i4") and block.strides[1] == 4 and not block.flags.c_contiguous:
        packed = np.empty(block.shape, np.int32)
        packed.view("V12")[...] = block.view("V12")
        block = packed
    return block.astype(np.intp, copy=False)


def corner_values(per_vertex: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """float32 ``(t, 3, k)`` per-corner values from ``(n, k)`` per-vertex values and
    ``(t, 3)`` vertex indices."""
    return np.ascontiguousarray(np.asarray(per_vertex)[faces], dtype=np.float32)
