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
    texture table for all (each mesh's indices offset by the textures before it)."""
    textured = any(getattr(m, "textures", ()) and getattr(m, "uv", None) is not None for m in meshes)
    coloured = any(getattr(m, "vertex_colour", None) is not None for m in meshes)
    out = SurfaceArrays()
    if textured:
        out.leaf_uv, out.texels, out.tex_info = _pack_textures(meshes, orders)
    if coloured:
        out.leaf_colour = np.concatenate([_leaf_colours(m, order) for m, order in zip(meshes, orders)])
    return out


def _pack_textures(meshes, orders) -> tuple:
    uv_rows, texels, info = [], [], []
    first = 0
    for mesh, order in zip(meshes, orders):
        n = len(order)
        index = triangle_textures(mesh)[order]
        base = len(info)
        rows = np.zeros((n, LEAF_UV_FLOAT4S, 4), dtype=np.float32)
        if mesh.uv is not None:
            corners = np.asarray(mesh.uv, dtype=np.float32)[order]  # (n, 3, 2)
            rows[:, 0, :2], rows[:, 0, 2:], rows[:, 1, :2] = corners[:, 0], corners[:, 1], corners[:, 2]
        rows.view(np.int32)[:, 1, 2] = np.where(index >= 0, index + base, NO_TEXTURE)  # as_int in the kernel
        uv_rows.append(rows.reshape(-1, 4))
        for texture in getattr(mesh, "textures", ()):
            h, w = texture.pixels.shape[:2]
            info.append((first, w, h, 0))
            texels.append(np.ascontiguousarray(texture.pixels, dtype=np.float32).reshape(-1, 4))
            first += h * w
    if not texels:  # textured meshes with no texture used: one dummy texel keeps buffers non-empty
        texels, info = [np.ones((1, 4), np.float32)], [(0, 1, 1, 0)]
    return np.concatenate(uv_rows), np.concatenate(texels), np.asarray(info, dtype=np.uint32)


def _leaf_colours(mesh, order) -> np.ndarray:
    """float32 (n * 3, 4) corner colours in leaf order; white for a mesh without any."""
    n = len(order)
    rows = np.ones((n, LEAF_COLOUR_FLOAT4S, 4), dtype=np.float32)
    if getattr(mesh, "vertex_colour", None) is not None:
        rows[:, :, :3] = np.asarray(mesh.vertex_colour, dtype=np.float32)[order]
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
