"""Surface colour on the device: per-leaf UVs, vertex colours and the texture table.

Owns the host side of rayfarm/kernels/surface.cl: how a scene's UVs (``Mesh.uv``),
vertex colours (``Mesh.vertex_colour``) and textures (``Mesh.textures``, linear float32
RGBA, row 0 at the top) are packed per leaf-ordered triangle for the kernels, the
``#define``s of that packing, and :func:`reference_albedo`, the float64 albedo the
kernels' ``rf_surface_albedo`` computes (Kd x bilinear texture x interpolated colour),
which tests compare renders with.

Only what a scene has is packed and compiled (``KernelFeatures.textures`` and
``vertex_colours``): a scene without UVs and textures, or without colours, gets no
buffer and no code for them.
"""

from dataclasses import dataclass

import numpy as np

from rayfarm.bvh_cache import layout
from rayfarm.scene.textures import sample_texture_bilinear

LEAF_UV_FLOAT4S = 2  # (u0, v0, u1, v1), (u2, v2, texture index bits, 0)
LEAF_COLOUR_FLOAT4S = 3  # each corner's linear RGB (w unused)
NO_TEXTURE = -1


def opencl_defines() -> str:
    """The packing constants surface.cl checks, from here (one source of truth)."""
    return f"#define RF_LEAF_UV_FLOAT4S {LEAF_UV_FLOAT4S}u\n#define RF_LEAF_COLOUR_FLOAT4S {LEAF_COLOUR_FLOAT4S}u\n"


@dataclass
class SurfaceArrays:
    """Host arrays of a scene's surface buffers; None where the scene has no such thing."""

    leaf_uv: np.ndarray | None = None  # float32 (n_leaves * LEAF_UV_FLOAT4S, 4)
    texels: np.ndarray | None = None  # float32 (total texels, 4)
    tex_info: np.ndarray | None = None  # uint32 (n_textures, 4): first texel, width, height, 0
    leaf_colour: np.ndarray | None = None  # float32 (n_leaves * LEAF_COLOUR_FLOAT4S, 4)

    @property
    def textured(self) -> bool:
        return self.leaf_uv is not None

    @property
    def coloured(self) -> bool:
        return self.leaf_colour is not None

    def arrays(self) -> list:
        """The buffers in the kernels' argument order (RF_SURFACE_PARAMS after albedo)."""
        out = [self.leaf_uv, self.texels, self.tex_info] if self.textured else []
        return out + ([self.leaf_colour] if self.coloured else [])


def triangle_textures(mesh) -> np.ndarray:
    """int32 (n,) texture index of each triangle of ``mesh`` (in its own order); -1: none."""
    n = len(mesh.material_index) if getattr(mesh, "material_index", None) is not None else 0
    if not getattr(mesh, "textures", ()) or getattr(mesh, "uv", None) is None:
        return np.full(n, NO_TEXTURE, dtype=np.int32)
    return np.asarray(mesh.texture_index, dtype=np.int32)


def pack_surfaces(meshes, orders) -> SurfaceArrays:
    """The surface buffers of meshes uploaded in ``orders`` (each mesh's tri_order), one
    texture table for all (each mesh's indices offset by the textures before it).

    Each buffer is made once for all meshes, on the host alignment (layout.aligned_zeros,
    so that the upload uses it in place), and filled ``SURFACE_CHUNK`` leaves at a time:
    no leaf-ordered gather of a whole mesh's UVs or colours beside it, no concatenation."""
    textured = any(getattr(m, "textures", ()) and getattr(m, "uv", None) is not None for m in meshes)
    coloured = any(getattr(m, "vertex_colour", None) is not None for m in meshes)
    out = SurfaceArrays()
    if textured:
        out.leaf_uv, out.texels, out.tex_info = _pack_textures(meshes, orders)
    if coloured:
        out.leaf_colour = _leaf_colours(meshes, orders)
    return out


SURFACE_CHUNK = 1 << 16  # leaves whose UVs or colours are gathered in one go (1.5-2.5 MB)


def _chunks(n: int):
    """Slices of SURFACE_CHUNK covering ``range(n)``."""
    return [slice(s, s + SURFACE_CHUNK) for s in range(0, n, SURFACE_CHUNK)]


def _pack_textures(meshes, orders) -> tuple:
    """(leaf UV rows, texels, texture table) of every mesh, textures numbered in mesh order."""
    leaf_uv = layout.aligned_zeros((sum(len(order) for order in orders), LEAF_UV_FLOAT4S, 4), np.float32)
    pixels, info = [], []
    start = first = 0
    for mesh, order in zip(meshes, orders):
        _fill_leaf_uvs(leaf_uv[start:start + len(order)], mesh, order, base=len(info))
        start += len(order)
        for texture in getattr(mesh, "textures", ()):
            h, w = texture.pixels.shape[:2]
            info.append((first, w, h, 0))
            pixels.append(texture.pixels)
            first += h * w
    if not pixels:  # textured meshes with no texture used: one dummy texel keeps buffers non-empty
        pixels, info = [np.ones((1, 1, 4), np.float32)], [(0, 1, 1, 0)]
    table = layout.aligned_zeros((len(info), 4), np.uint32)
    table[...] = info
    return leaf_uv.reshape(-1, 4), _texels(pixels, first or 1), table


def _fill_leaf_uvs(rows, mesh, order, base: int) -> None:
    """One mesh's (n, 2, 4) leaf UV rows: (u0, v0, u1, v1), (u2, v2, texture index + ``base``
    or NO_TEXTURE as int bits, 0); zero UVs for a mesh without any."""
    index = triangle_textures(mesh)
    uv = None if mesh.uv is None else np.asarray(mesh.uv, dtype=np.float32)
    words = rows.view(np.int32)
    for part in _chunks(len(order)):
        if uv is not None:
            corners = np.take(uv, order[part], axis=0)  # (k, 3, 2)
            block = rows[part]
            block[:, 0, :2], block[:, 0, 2:], block[:, 1, :2] = corners[:, 0], corners[:, 1], corners[:, 2]
        texture = np.take(index, order[part])
        words[part, 1, 2] = np.where(texture >= 0, texture + base, NO_TEXTURE)  # as_int in the kernel


def _texels(pixels: list, total: int) -> np.ndarray:
    """Every texture's linear RGBA texels end to end, float32 (total, 4) on the host alignment."""
    out = layout.aligned_zeros((total, 4), np.float32)
    start = 0
    for image in pixels:
        texels = np.asarray(image, dtype=np.float32).reshape(-1, 4)
        out[start:start + len(texels)] = texels
        start += len(texels)
    return out


def _leaf_colours(meshes, orders) -> np.ndarray:
    """float32 (n * 3, 4) corner colours of every mesh in leaf order (w 1); white for a mesh
    without any."""
    rows = layout.aligned_zeros((sum(len(order) for order in orders), LEAF_COLOUR_FLOAT4S, 4), np.float32)
    start = 0
    for mesh, order in zip(meshes, orders):
        mine = rows[start:start + len(order)]
        start += len(order)
        if getattr(mesh, "vertex_colour", None) is None:
            mine[...] = 1.0
            continue
        colours = np.asarray(mesh.vertex_colour, dtype=np.float32)
        mine[:, :, 3] = 1.0
        for part in _chunks(len(order)):
            mine[part, :, :3] = np.take(colours, order[part], axis=0)
    return rows.reshape(-1, 4)


def reference_albedo(mesh, triangle: int, bary) -> np.ndarray:
    """float64 RGB albedo of ``mesh``'s triangle ``triangle`` (its own order) at
    barycentric weights ``bary`` (of corners 0, 1, 2): Kd x texture x vertex colour."""
    bary = np.asarray(bary, dtype=np.float64)
    kd = np.ones(3)
    if getattr(mesh, "materials", None):
        kd = np.asarray(mesh.materials[int(mesh.material_index[triangle])].kd, dtype=np.float64)
    tex = int(triangle_textures(mesh)[triangle])
    if tex >= 0:
        uv = bary @ np.asarray(mesh.uv[triangle], dtype=np.float64)
        kd = kd * sample_texture_bilinear(mesh.textures[tex], uv)[:3]
    if getattr(mesh, "vertex_colour", None) is not None:
        kd = kd * (bary @ np.asarray(mesh.vertex_colour[triangle], dtype=np.float64))
    return kd
