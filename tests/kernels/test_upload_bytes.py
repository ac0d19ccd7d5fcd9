"""The upload's device bytes are the reference's, byte for byte (issue 15, "time to first tile").

The wide collapse and the per-leaf albedo were made faster (whole-row gathers a block at
a time instead of strided column gathers over every node and triangle), then again
("scale with scene size": the collapse reads only the binary nodes it meets and lays out
its rows through in-cache index tables; the albedo is one fill for one material; the
surface buffers are made once, aligned, a chunk at a time). The references here are that
code as it was before, kept verbatim and slow: the device buffers :func:`upload_meshes`
makes must hold exactly their bytes, on small, degenerate, random, multi-material,
multi-mesh, textured, coloured and shared scenes, with chunks cut small as well.
"""

import pathlib
from types import SimpleNamespace

import numpy as np
import pytest

from rayfarm.bvh_cache import layout as seed_layout
from rayfarm.bvh_cache import wide
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.kernels import render, surface

SHARED = pathlib.Path("/work/shared/scenes")
TEAPOT = SHARED / "teapot" / "teapot.obj"
SIBENIK = SHARED / "sibenik" / "sibenik.obj"  # 15 materials, 3 textures, UVs
CONFERENCE = SHARED / "conference" / "conference.ply"  # 331k triangles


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


def reference_surfaces(meshes, orders) -> list:
    """The surface buffers (leaf UVs, texels, texture table, leaf colours; those the scene
    has) as surface.pack_surfaces made them before issue 15's scale work."""
    textured = any(getattr(m, "textures", ()) and getattr(m, "uv", None) is not None for m in meshes)
    coloured = any(getattr(m, "vertex_colour", None) is not None for m in meshes)
    out = []
    if textured:
        uv_rows, texels, info = [], [], []
        first = 0
        for mesh, order in zip(meshes, orders):
            n = len(order)
            index = surface.triangle_textures(mesh)[order]
            base = len(info)
            rows = np.zeros((n, surface.LEAF_UV_FLOAT4S, 4), dtype=np.float32)
            if mesh.uv is not None:
                corners = np.asarray(mesh.uv, dtype=np.float32)[order]
                rows[:, 0, :2], rows[:, 0, 2:], rows[:, 1, :2] = corners[:, 0], corners[:, 1], corners[:, 2]
            rows.view(np.int32)[:, 1, 2] = np.where(index >= 0, index + base, surface.NO_TEXTURE)
            uv_rows.append(rows.reshape(-1, 4))
            for texture in getattr(mesh, "textures", ()):
                h, w = texture.pixels.shape[:2]
                info.append((first, w, h, 0))
                texels.append(np.ascontiguousarray(texture.pixels, dtype=np.float32).reshape(-1, 4))
                first += h * w
        if not texels:
            texels, info = [np.ones((1, 4), np.float32)], [(0, 1, 1, 0)]
        out += [np.concatenate(uv_rows), np.concatenate(texels), np.asarray(info, dtype=np.uint32)]
    if coloured:
        parts = []
        for mesh, order in zip(meshes, orders):
            rows = np.ones((len(order), surface.LEAF_COLOUR_FLOAT4S, 4), dtype=np.float32)
            if getattr(mesh, "vertex_colour", None) is not None:
                rows[:, :, :3] = np.asarray(mesh.vertex_colour, dtype=np.float32)[order]
            parts.append(rows.reshape(-1, 4))
        out.append(np.concatenate(parts))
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


def _painted(n, seed, textures=2, colours=True, uv=True):
    """A mesh with per-corner UVs, ``textures`` small random textures (texture index per
    triangle, some -1) and per-corner vertex colours (each when asked for)."""
    rng = np.random.default_rng(seed)
    mesh = _multi_material(n, seed)
    mesh.textures = [SimpleNamespace(pixels=rng.uniform(0, 1, (3 + t, 5 + t, 4)).astype(np.float32))
                     for t in range(textures)]
    mesh.texture_index = rng.integers(-1, max(textures, 1), n).astype(np.int32)
    mesh.uv = rng.uniform(-2, 3, (n, 3, 2)).astype(np.float32) if uv else None
    mesh.vertex_colour = rng.uniform(0, 1, (n, 3, 3)).astype(np.float32) if colours else None
    return mesh


def _bare(mesh):
    """A mesh with neither UVs, textures nor colours (as Mesh has them: None and empty)."""
    mesh.uv, mesh.textures, mesh.vertex_colour = None, [], None
    return mesh


# Scenes of several meshes: textured and not, coloured and not, a textured one with no UVs.
PAINTED = {
    "textured": lambda: [_painted(500, 1, colours=False)],
    "coloured": lambda: [_painted(500, 2, textures=0, uv=False)],
    "both": lambda: [_painted(700, 3)],
    "mixed": lambda: [_painted(300, 4), _bare(MESHES["materials"]()), _painted(200, 5, textures=1, colours=False),
                      _painted(100, 6, textures=0, uv=False)],
    "no-uv-mesh": lambda: [_painted(300, 7, colours=False), _painted(100, 8, textures=2, uv=False, colours=False)],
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
    surfaces = reference_surfaces(meshes, [np.asarray(bvh.tri_order, dtype=np.int64) for bvh in bvhs])
    assert len(scene.surface) == len(surfaces)
    leaf_rows = np.concatenate(albedo)
    if scene.one_albedo:  # one row only where every leaf has it
        assert (leaf_rows == leaf_rows[0]).all()
        albedo = [leaf_rows[:1]]
    for buf, parts in ((scene.nodes, nodes), (scene.triangles, tris), (scene.albedo, albedo),
                       *((b, [s]) for b, s in zip(scene.surface, surfaces))):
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


# ------------------------------------------------------------------ issue 15, "scale with scene size"


@pytest.fixture
def small_chunks(monkeypatch):
    """Every chunked loop of the upload cut into ragged little chunks."""
    monkeypatch.setattr(wide, "CHUNK_NODES", 7)
    monkeypatch.setattr(wide, "CHUNK_BLOCKS", 5)
    monkeypatch.setattr(seed_layout, "PACK_CHUNK", 3)
    monkeypatch.setattr(render, "ALBEDO_CHUNK", 11)
    monkeypatch.setattr(surface, "SURFACE_CHUNK", 13)


@pytest.mark.parametrize("name", sorted(MESHES))
def test_collapse_in_small_chunks_matches_reference(name, small_chunks):
    mesh = MESHES[name]()
    bvh = build_bvh(mesh.local, "sweep")
    leaf_order = mesh.local[bvh.tri_order]
    packed = seed_layout.pack_leaf_triangles(mesh.local, bvh.tri_order).reshape(-1, 3, 4)
    want = reference_collapse(np.ascontiguousarray(bvh.nodes), leaf_order).tobytes()
    assert wide.collapse(np.ascontiguousarray(bvh.nodes), packed).rows.tobytes() == want


@pytest.mark.parametrize("builder", ["sweep", "binned", "median"])
@pytest.mark.parametrize("n, seed", [(20_000, 11), (60_000, 12)])
def test_collapse_of_big_random_soups_matches_reference(n, seed, builder):
    """Soups big enough for many chunks, deep trees and every block size."""
    mesh = _mesh(_soup(n, seed))
    bvh = build_bvh(mesh.local, builder)
    nodes = np.ascontiguousarray(bvh.nodes)
    packed = seed_layout.pack_leaf_triangles(mesh.local, bvh.tri_order).reshape(-1, 3, 4)
    tree = wide.collapse(nodes, packed)
    assert tree.rows.tobytes() == reference_collapse(nodes, mesh.local[bvh.tri_order]).tobytes()
    assert tree.rows.ctypes.data % seed_layout.HOST_ALIGN == 0


def test_leaf_albedo_in_small_chunks_matches_reference(small_chunks):
    for mesh in (MESHES["materials"](), MESHES["soup-3000"]()):
        order = np.random.default_rng(1).permutation(len(mesh.local))
        assert render._leaf_albedo(mesh, order).tobytes() == reference_albedo(mesh, order).tobytes()


def test_leaf_albedo_of_one_material_and_odd_indices_is_the_gather():
    """The one-material fill is taken only when every index is 0; -1 (numpy's last
    material) is gathered like before, an index past the materials fails like before."""
    mesh = _mesh(_soup(50, 9), kds=((0.25, 0.5, 0.75),))
    order = np.random.default_rng(2).permutation(50)
    fill = render._leaf_albedo(mesh, order)
    assert fill.tobytes() == reference_albedo(mesh, order).tobytes()
    assert fill.ctypes.data % seed_layout.HOST_ALIGN == 0
    mesh.material_index[[3, 17]] = -1
    assert render._leaf_albedo(mesh, order).tobytes() == fill.tobytes()
    mesh.material_index[5] = 1
    with pytest.raises(IndexError):
        render._leaf_albedo(mesh, order)


@pytest.mark.parametrize("name", sorted(PAINTED))
@pytest.mark.parametrize("chunks", ["whole", "small"])
def test_surfaces_match_reference(name, chunks, monkeypatch):
    if chunks == "small":
        monkeypatch.setattr(surface, "SURFACE_CHUNK", 13)
    meshes = PAINTED[name]()
    orders = [np.random.default_rng(i).permutation(len(m.local)) for i, m in enumerate(meshes)]
    got, want = surface.pack_surfaces(meshes, orders).arrays(), reference_surfaces(meshes, orders)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes()
        assert g.ctypes.data % seed_layout.HOST_ALIGN == 0  # used in place by the upload


@pytest.mark.parametrize("name", sorted(PAINTED))
def test_upload_of_painted_scenes_matches_reference(name, small_chunks):
    meshes = PAINTED[name]()
    scene = _check_upload(meshes, [build_bvh(m.local, "sweep") for m in meshes])
    assert scene.textured == any(m.uv is not None and m.textures for m in meshes)


def test_tri_order_is_the_bvhs_own_and_hits_are_int64():
    """The upload keeps the builders' int32 tri_order (no int64 copy); closest_hit's input
    triangles are int64 all the same, and other integer orders are taken as int64."""
    mesh = MESHES["soup-3000"]()
    bvh = build_bvh(mesh.local, "sweep")
    assert render._leaf_order(bvh) is bvh.tri_order or bvh.tri_order.dtype != np.int32
    scene = render.upload_scene(None, mesh, bvh, "wide")
    origins = np.tile([[0.0, 0.0, 5.0]], (64, 1))
    dirs = np.column_stack([np.linspace(-0.2, 0.2, 64), np.zeros(64), -np.ones(64)])
    _, leaf, tri = render.closest_hit(scene, origins, dirs)
    assert tri.dtype == np.int64 and np.all((tri == -1) == (leaf == render.NO_HIT))
    hit = leaf != render.NO_HIT
    assert hit.any() and np.array_equal(tri[hit], np.asarray(bvh.tri_order)[leaf[hit]])
    for dtype in (np.uint32, np.int16, np.uint64):
        other = SimpleNamespace(tri_order=np.arange(5, dtype=dtype))
        assert render._leaf_order(other).dtype == np.int64


def _shared(path):
    from rayfarm.scene.mesh import load_mesh

    return load_mesh(path)


@pytest.mark.skipif(not SIBENIK.exists(), reason="needs /work/shared/scenes")
def test_upload_sibenik_device_bytes_match_reference(small_chunks):
    """Many materials (the albedo's gather), three textures and UVs (the surface buffers)."""
    mesh = _shared(SIBENIK)
    scene = _check_upload([mesh], [build_bvh(mesh.local, "sweep")])
    assert scene.textured


@pytest.mark.skipif(not CONFERENCE.exists(), reason="needs /work/shared/scenes")
@pytest.mark.parametrize("builder", ["sweep", "binned"])
def test_upload_conference_device_bytes_match_reference(builder):
    mesh = _shared(CONFERENCE)
    _check_upload([mesh], [build_bvh(mesh.local, builder)])
