"""The upload's device bytes are the reference's, byte for byte (issue 15, "time to first tile").

The wide collapse and the per-leaf albedo were made faster (whole-row gathers a block at
a time instead of strided column gathers over every node and triangle). The reference
here is that code as it was before, kept verbatim and slow: the device buffers
:func:`upload_meshes` makes must hold exactly its bytes, on small, degenerate, random,
multi-material, multi-mesh and shared scenes.
"""

import pathlib
from types import SimpleNamespace

import numpy as np
import pytest

from rayfarm.bvh_cache import layout as seed_layout
from rayfarm.bvh_cache import wide
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.kernels import render

SHARED = pathlib.Path("/work/shared/scenes")
TEAPOT = SHARED / "teapot" / "teapot.obj"


# ------------------------------------------------------------------ the reference (pre-issue-15 code)


def _ref_binary_facts(nodes):
    words = nodes.view(np.float32).reshape(-1, 8)
    count = words[:, 3].view(np.uint32).astype(np.int32)
    n = len(count)
    is_leaf = count == 1
    left = np.arange(1, n + 1, dtype=np.int32)
    left[is_leaf] = -1
    right = np.full(n, -1, dtype=np.int32)
    inner = np.flatnonzero(~is_leaf).astype(np.int32)
    right[inner] = inner + 1 + count[inner + 1]
    ex = words[:, 4] - words[:, 0]
    ey = words[:, 5] - words[:, 1]
    area = ex * ey
    ez = words[:, 6] - words[:, 2]
    area += ey * ez
    area += ez * ex
    return left, right, count, area, words


def _ref_wide_children(candidates, left, right, openable, area):
    m = len(candidates)
    slots = np.full((m, wide.WIDTH), -1, dtype=np.int32)
    slots[:, 0], slots[:, 1] = left[candidates], right[candidates]
    for filled in range(2, wide.WIDTH):
        ok = slots >= 0
        can = np.zeros_like(ok)
        can[ok] = openable[slots[ok]]
        key = np.where(can, area[np.maximum(slots, 0)], -1.0)
        pick = np.argmax(key, axis=1)
        rows = np.flatnonzero(can[np.arange(m), pick])
        node = slots[rows, pick[rows]]
        slots[rows, pick[rows]] = left[node]
        slots[rows, filled] = right[node]
    return slots


def _ref_wide_levels(nodes):
    left, right, count, area, words = _ref_binary_facts(nodes)
    openable = count > wide.LEAF_NODE_COUNT
    if not openable[0]:
        return [np.array([0])], np.array([[0] + [-1] * (wide.WIDTH - 1)], dtype=np.int32), words, count
    levels, slot_rows = [np.array([0], dtype=np.int32)], []
    while True:
        slots = _ref_wide_children(levels[-1], left, right, openable, area)
        slot_rows.append(slots)
        nxt = slots[(slots >= 0) & openable[np.maximum(slots, 0)]]
        if nxt.size == 0:
            return levels, np.concatenate(slot_rows), words, count
        levels.append(nxt)


def reference_collapse(nodes, triangles_leaf_order) -> np.ndarray:
    """The wide rows as wide.collapse made them before issue 15's upload work."""
    tris = np.asarray(triangles_leaf_order, dtype=np.float32).reshape(-1, 9)
    levels, slots, words, count = _ref_wide_levels(nodes)
    wide_of = np.concatenate(levels)
    n_nodes = len(wide_of)
    used = slots >= 0
    safe = np.maximum(slots, 0)
    leaf_slot = used & (count[safe] <= wide.LEAF_NODE_COUNT)
    leaf_nodes = slots[leaf_slot]
    n_blocks = len(leaf_nodes)
    rows = np.zeros((n_nodes * wide.NODE_FLOAT4S + n_blocks * wide.BLOCK_FLOAT4S, 4), np.float32)
    node_rows = rows[: n_nodes * wide.NODE_FLOAT4S].reshape(n_nodes, wide.NODE_ROWS, wide.WIDTH)
    for axis in range(3):
        node_rows[:, 2 * axis] = np.where(used, words[:, axis][safe], np.inf)
        node_rows[:, 2 * axis + 1] = np.where(used, words[:, 4 + axis][safe], -np.inf)
    child = np.full(slots.shape, wide.EMPTY, dtype=np.uint32)
    inner_slot = used & ~leaf_slot
    order = np.argsort(wide_of, kind="stable")
    child[inner_slot] = order[np.searchsorted(wide_of[order], slots[inner_slot])]
    child[leaf_slot] = wide.LEAF_BIT | np.arange(int(leaf_slot.sum()), dtype=np.int64)
    node_rows.view(np.uint32)[:, wide.ROW_CHILD] = child
    is_leaf = count == 1
    first = (np.cumsum(is_leaf, dtype=np.int32)[leaf_nodes] - is_leaf[leaf_nodes]).astype(np.int32)
    n_tris = (count[leaf_nodes] + 1) // 2
    blocks = rows[n_nodes * wide.NODE_FLOAT4S:].reshape(n_blocks, wide.BLOCK_FLOAT4S, 4)
    header = blocks.view(np.uint32)[:, 0]
    header[:, 0], header[:, 1] = first, n_tris
    lane = np.arange(wide.LEAF_TRIANGLES, dtype=np.int32)
    has = lane < n_tris[:, None]
    lanes = np.where(has, first[:, None] + lane, 0)
    for c in range(9):
        row = tris[:, c][lanes]
        row[~has] = 0.0
        blocks[:, 1 + c] = row
    return rows


def reference_albedo(mesh, tri_order) -> np.ndarray:
    materials = getattr(mesh, "materials", None) or []
    out = np.ones((len(tri_order), 4), dtype=np.float32)
    if materials:
        kd = np.array([m.kd for m in materials], dtype=np.float32).reshape(-1, 3)
        out[:, :3] = kd[np.asarray(mesh.material_index, dtype=np.int64)[tri_order]]
    return out


# ------------------------------------------------------------------ the meshes


def _mesh(tris, material_index=None, kds=((1.0, 1.0, 1.0),)):
    local = np.ascontiguousarray(np.asarray(tris, dtype=np.float32).reshape(-1, 3, 3))
    index = np.zeros(len(local), np.int32) if material_index is None else np.asarray(material_index, np.int32)
    materials = [SimpleNamespace(name=f"m{i}", kd=kd, texture=None) for i, kd in enumerate(kds)]
    return SimpleNamespace(local=local, triangles=local, material_index=index, materials=materials,
                           centre=(0.0, 0.0, 0.0))


def _soup(n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 1, 3)) + rng.normal(0, 0.15, (n, 3, 3)) * rng.uniform(0.05, 1, (n, 1, 1))


def _terrain(cells):
    x, z = np.meshgrid(np.linspace(-1, 1, cells + 1), np.linspace(-1, 1, cells + 1))
    v = np.stack([x, 0.05 * np.sin(7 * x) * np.cos(5 * z), z], -1)
    a, b, c, d = v[:-1, :-1], v[:-1, 1:], v[1:, 1:], v[1:, :-1]
    return np.stack([np.stack([a, b, c], -2), np.stack([a, c, d], -2)], 2).reshape(-1, 3, 3)


def _coincident(n):
    """n copies of one triangle plus a few flat ones: degenerate boxes and area ties."""
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    flat = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.float64)
    return np.concatenate([np.repeat(tri[None], n, 0), np.repeat(flat[None], 5, 0)])


def _multi_material(n, seed):
    rng = np.random.default_rng(seed)
    kds = [tuple(map(float, rng.uniform(0, 1, 3))) for _ in range(5)]
    return _mesh(_soup(n, seed), rng.integers(0, 5, n), kds)


MESHES = {
    "one": lambda: _mesh(_soup(1, 1)),
    "three": lambda: _mesh(_soup(3, 2)),
    "five": lambda: _mesh(_soup(5, 3)),
    "soup-3000": lambda: _mesh(_soup(3000, 4)),
    "terrain": lambda: _mesh(_terrain(60)),
    "coincident": lambda: _mesh(_coincident(40)),
    "materials": lambda: _multi_material(2000, 5),
}


def _read_back(scene, buf, like: np.ndarray) -> np.ndarray:
    cl = render._cl()
    out = np.empty(like.nbytes, dtype=np.uint8)
    cl.enqueue_copy(scene.queue, out, buf)
    scene.queue.finish()
    return out


def _check_upload(meshes, bvhs):
    """The device buffers of upload_meshes hold the reference bytes."""
    scene = render.upload_meshes(None, meshes, bvhs, "wide")
    nodes, tris, albedo = [], [], []
    for mesh, bvh in zip(meshes, bvhs):
        order = np.asarray(bvh.tri_order, dtype=np.int64)
        leaf_order = np.asarray(mesh.local, dtype=np.float32).reshape(-1, 3, 3)[order]
        nodes.append(reference_collapse(np.ascontiguousarray(bvh.nodes), leaf_order).reshape(-1, 8))
        tris.append(seed_layout.pack_triangles(leaf_order))
        albedo.append(reference_albedo(mesh, order))
    for buf, parts in ((scene.nodes, nodes), (scene.triangles, tris), (scene.albedo, albedo)):
        expected = np.concatenate(parts)
        assert buf.size == expected.nbytes
        assert _read_back(scene, buf, expected).tobytes() == expected.tobytes()
    return scene


@pytest.mark.parametrize("name", sorted(MESHES))
def test_collapse_matches_reference(name):
    mesh = MESHES[name]()
    bvh = build_bvh(mesh.local, "sweep")
    leaf_order = mesh.local[bvh.tri_order]
    tree = wide.collapse(np.ascontiguousarray(bvh.nodes), leaf_order)
    assert tree.rows.tobytes() == reference_collapse(np.ascontiguousarray(bvh.nodes), leaf_order).tobytes()
    wide.check_wide(tree, leaf_order)


@pytest.mark.parametrize("name", sorted(MESHES))
def test_leaf_albedo_matches_reference(name):
    mesh = MESHES[name]()
    order = np.random.default_rng(0).permutation(len(mesh.local))
    got = render._leaf_albedo(mesh, order)
    want = reference_albedo(mesh, order)
    assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


def test_leaf_albedo_without_materials_is_white():
    mesh = _mesh(_soup(10, 6))
    mesh.materials = []
    assert np.array_equal(render._leaf_albedo(mesh, np.arange(10)), np.ones((10, 4), np.float32))


@pytest.mark.parametrize("builder", ["sweep", "binned"])
def test_upload_device_bytes_match_reference(builder):
    meshes = [MESHES[name]() for name in ("soup-3000", "materials", "one", "terrain")]
    bvhs = [build_bvh(m.local, builder) for m in meshes]
    _check_upload(meshes, bvhs)
    _check_upload(meshes[:1], bvhs[:1])  # one mesh: no concatenation


@pytest.mark.skipif(not TEAPOT.exists(), reason="needs /work/shared/scenes")
def test_upload_teapot_device_bytes_match_reference():
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(TEAPOT)
    _check_upload([mesh], [build_bvh(mesh.local, "sweep")])


@pytest.mark.parametrize("name", sorted(MESHES))
def test_collapse_of_padded_rows_is_collapse_of_triangles(name):
    """The upload hands the collapse the padded device triangles; the rows are the same."""
    mesh = MESHES[name]()
    bvh = build_bvh(mesh.local, "sweep")
    nodes = np.ascontiguousarray(bvh.nodes)
    packed = seed_layout.pack_leaf_triangles(mesh.local, np.asarray(bvh.tri_order, dtype=np.int64))
    padded = wide.collapse(nodes, packed.reshape(-1, 3, 4))
    assert padded.rows.tobytes() == wide.collapse(nodes, mesh.local[bvh.tri_order]).rows.tobytes()


@pytest.mark.parametrize("n", [0, 1, 7, seed_layout.PACK_CHUNK + 3])
def test_pack_leaf_triangles_is_pack_of_the_gather(n):
    rng = np.random.default_rng(n)
    tris = rng.normal(size=(n, 3, 3)).astype(np.float32)
    order = rng.permutation(n)
    got = seed_layout.pack_leaf_triangles(tris, order)
    want = seed_layout.pack_triangles(tris[order])
    assert got.shape == want.shape and got.dtype == want.dtype and got.tobytes() == want.tobytes()
    assert n == 0 or got.ctypes.data % seed_layout.HOST_ALIGN == 0
    strided = np.asfortranarray(tris)  # not C-contiguous: gathered from a contiguous copy
    assert seed_layout.pack_leaf_triangles(strided, order).tobytes() == want.tobytes()
