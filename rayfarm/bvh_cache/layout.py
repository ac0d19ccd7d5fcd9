"""The flat BVH byte layout: the one definition both Python and OpenCL use.

The seed's layout: nodes in depth-first order in one array, no child pointers.

* ``node_count`` is the size of the node's subtree including itself (a leaf has 1).
  With exactly one triangle per leaf a subtree of ``n`` triangles has ``2n - 1``
  nodes, so ``(node_count + 1) / 2`` is the number of triangles it holds.
* Skipping a subtree advances the node index by ``node_count`` and the triangle
  index by ``(node_count + 1) / 2``.
* The children of internal node ``i`` are ``i + 1`` and ``i + 1 + node_count[i + 1]``.
* ``extra`` is the spare word: for a leaf, the index of its triangle in the
  leaf-ordered triangle array (so ordered traversal needs no leaf counting); for an
  internal node, the split axis (0, 1, 2), used to visit the near child first.

Triangles live in a separate float32 array in leaf order, 9 floats each
(v0, v1, v2), padded to 12 floats (48 bytes) so a triangle is three float4 loads.

Instances (the two-level scene's top-level leaves) are 7 float4 each, in the
top level's leaf order: rows 0-2 the inverse affine (object from world, 3x4,
row-major, translation in w), rows 3-5 the forward affine (world from object),
row 6 the bottom level as uint4 (node offset, node count, triangle offset, 0) into
the concatenated bottom-level arrays.

OpenCL sources get these names through :func:`opencl_defines`; the kernels'
``static_assert``-style checks compare ``sizeof`` against the constants here.
"""

import numpy as np

# Bump whenever the meaning or byte layout of NODE_DTYPE / TRIANGLE_* changes:
# it is part of every BVH cache key.
LAYOUT_VERSION = 1

NODE_DTYPE = np.dtype(
    [
        ("bmin", np.float32, (3,)),
        ("node_count", np.uint32),
        ("bmax", np.float32, (3,)),
        ("extra", np.uint32),
    ],
    align=True,
)
NODE_BYTES = 32
assert NODE_DTYPE.itemsize == NODE_BYTES

# float offsets (in 4-byte words) of the fields inside one node
NODE_WORD_BMIN = 0
NODE_WORD_COUNT = 3
NODE_WORD_BMAX = 4
NODE_WORD_EXTRA = 7

TRIANGLE_FLOATS = 12  # v0.xyz, pad, v1.xyz, pad, v2.xyz, pad
TRIANGLE_BYTES = TRIANGLE_FLOATS * 4


INSTANCE_FLOAT4S = 7
INSTANCE_ROW_INVERSE = 0
INSTANCE_ROW_FORWARD = 3
INSTANCE_ROW_MESH = 6


def pack_instances(inverse: np.ndarray, forward: np.ndarray, mesh_rows: np.ndarray) -> np.ndarray:
    """(m, 3, 4) float inverse and forward affines and (m, 3) or (m, 4) uint (node offset,
    node count, triangle offset[, instance index]) into the (m, 7, 4) float32 device layout.

    The instance index (the instance's place in its frame, what the ``instance`` pass
    writes) is 0 when not given."""
    m = len(mesh_rows)
    rows = np.asarray(mesh_rows, dtype=np.uint32).reshape(m, -1)
    out = np.zeros((m, INSTANCE_FLOAT4S, 4), dtype=np.float32)
    out[:, INSTANCE_ROW_INVERSE:INSTANCE_ROW_INVERSE + 3] = inverse
    out[:, INSTANCE_ROW_FORWARD:INSTANCE_ROW_FORWARD + 3] = forward
    words = out.view(np.uint32)
    words[:, INSTANCE_ROW_MESH, : rows.shape[1]] = rows
    return out


def empty_nodes(n_triangles: int) -> np.ndarray:
    """A zeroed node array sized for ``n_triangles`` leaves (2n - 1 nodes)."""
    return np.zeros(max(2 * n_triangles - 1, 0), dtype=NODE_DTYPE)


# Device buffers may use host arrays in place (kernels/render.py): OpenCL's
# CL_DEVICE_MEM_BASE_ADDR_ALIGN is 1024 bits on PoCL's CPU device, and kernels load whole
# vectors, so an array used in place starts on a 128-byte boundary.
HOST_ALIGN = 128


def aligned_zeros(shape, dtype) -> np.ndarray:
    """A zeroed array whose data starts on a HOST_ALIGN boundary (numpy's own start on 16)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    raw = np.zeros(nbytes + HOST_ALIGN, dtype=np.uint8)
    start = (-raw.ctypes.data) % HOST_ALIGN
    return raw[start:start + nbytes].view(dtype).reshape(shape)


def pack_triangles(triangles: np.ndarray) -> np.ndarray:
    """Pack an (n, 3, 3) float array into the padded (n, 12) float32 device layout."""
    tris = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    packed = aligned_zeros((tris.shape[0], 3, 4), np.float32)
    packed[:, :, :3] = tris
    return packed.reshape(-1, TRIANGLE_FLOATS)


def pack_leaf_triangles(triangles: np.ndarray, order: np.ndarray) -> np.ndarray:
    """:func:`pack_triangles` of ``triangles[order]`` (the leaf order), gathered
    ``PACK_CHUNK`` triangles at a time straight into the padded rows: no (n, 3, 3)
    leaf-ordered copy beside them (the wide collapse reads the padded rows themselves).

    A triangle is gathered as one 36-byte item and a vertex written as one 12-byte item
    (numpy's loops over a vertex's 3 floats cost more than the copy)."""
    tris = np.ascontiguousarray(triangles, dtype=np.float32).reshape(-1, 9).view(_V_TRIANGLE)[:, 0]
    packed = aligned_zeros((len(order), 3, 4), np.float32)
    vertices = packed.reshape(-1, 4)[:, :3].view(_V_VERTEX)[:, 0]  # xyz of each padded vertex row
    for s in range(0, len(order), PACK_CHUNK):
        gathered = np.take(tris, order[s:s + PACK_CHUNK])
        vertices[3 * s:3 * (s + len(gathered))] = gathered.view(_V_VERTEX)
    return packed.reshape(-1, TRIANGLE_FLOATS)


PACK_CHUNK = 1 << 14  # triangles a gather (~0.6 MB, in cache while it is padded)
_V_TRIANGLE, _V_VERTEX = np.dtype("V36"), np.dtype("V12")  # a float32 triangle, a vertex, as raw bytes


def leaves_in_subtree(node_count):
    """Triangles held by a subtree with ``node_count`` nodes: the seed's (n+1)/2."""
    return (node_count + 1) // 2


def opencl_defines() -> str:
    """The ``#define`` block that OpenCL sources include for this layout."""
    lines = [
        f"#define RF_LAYOUT_VERSION {LAYOUT_VERSION}",
        f"#define RF_NODE_BYTES {NODE_BYTES}",
        f"#define RF_NODE_WORD_BMIN {NODE_WORD_BMIN}",
        f"#define RF_NODE_WORD_COUNT {NODE_WORD_COUNT}",
        f"#define RF_NODE_WORD_BMAX {NODE_WORD_BMAX}",
        f"#define RF_NODE_WORD_EXTRA {NODE_WORD_EXTRA}",
        f"#define RF_TRIANGLE_FLOATS {TRIANGLE_FLOATS}",
        f"#define RF_INSTANCE_FLOAT4S {INSTANCE_FLOAT4S}",
        f"#define RF_INSTANCE_ROW_INVERSE {INSTANCE_ROW_INVERSE}u",
        f"#define RF_INSTANCE_ROW_FORWARD {INSTANCE_ROW_FORWARD}u",
        f"#define RF_INSTANCE_ROW_MESH {INSTANCE_ROW_MESH}u",
        # The struct mirrors NODE_DTYPE; kernels check sizeof(rf_node) == RF_NODE_BYTES.
        "typedef struct { float bmin[3]; uint node_count; float bmax[3]; uint extra; } rf_node;",
    ]
    return "\n".join(lines) + "\n"
