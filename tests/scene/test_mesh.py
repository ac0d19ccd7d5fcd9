"""Mesh loading against independent references: the shared manifest, trimesh where it
is right, and hand-built files whose triangles, areas and counts are known exactly."""

import json

import numpy as np
import pytest
import trimesh

from rayfarm.scene.mesh import load_mesh
from tests.conftest import EXAMPLES, SCENES, requires_shared


def _manifest_entries():
    path = SCENES / "manifest.json"
    if not path.exists():
        return []
    return json.loads(path.read_text())["meshes"]


def canonical(triangles):
    """Triangles as a sorted multiset: corners sorted within each, then rows sorted."""
    t = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    order = np.lexsort((t[:, :, 2], t[:, :, 1], t[:, :, 0]), axis=1)
    t = np.take_along_axis(t, order[:, :, None], axis=1).reshape(-1, 9)
    return t[np.lexsort(t.T[::-1])]


@requires_shared
@pytest.mark.parametrize("entry", _manifest_entries(), ids=lambda e: e["path"].split("/")[-1])
def test_manifest_counts_and_bbox(entry):
    mesh = load_mesh(SCENES.parent / entry["path"])
    assert mesh.stats.source_triangles == entry["triangles"]
    assert mesh.stats.zero_area_dropped == entry["zero_area_triangles"]
    assert mesh.stats.duplicates == entry["duplicate_triangles"]
    assert len(mesh) == entry["triangles"] - entry["zero_area_triangles"]
    assert mesh.triangles.dtype == np.float32 and mesh.triangles.shape == (len(mesh), 3, 3)
    assert mesh.material_index.dtype == np.int32 and mesh.material_index.shape == (len(mesh),)
    assert 0 <= mesh.material_index.min() and mesh.material_index.max() < len(mesh.materials)
    lo, hi = mesh.bbox()
    scale = np.abs(np.array(entry["bbox_max"]) - np.array(entry["bbox_min"])).max()
    np.testing.assert_allclose(lo, entry["bbox_min"], rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(hi, entry["bbox_max"], rtol=0, atol=1e-5 * scale)


def _trimesh_triangles(path):
    """trimesh's (n, 3, 3) triangles of an OBJ, geometry by geometry (its force="mesh"
    concatenation deep-copies materials, which needs PIL for textured files)."""
    scene = trimesh.load(path, force="scene", process=False)
    return np.concatenate([np.asarray(g.vertices)[g.faces] for g in scene.geometry.values()])


# Flagged trimesh_geometry_correct in the manifest, but trimesh 5.2.5 puts the walls'
# triangles on other objects' vertices (relative indices again); the bbox happens to
# come out right, which is presumably all the flag checked. See the test below.
MANIFEST_FLAG_WRONG = ("scenes/cornell-box/CornellBox-Glossy.obj", "scenes/cornell-box/CornellBox-Glossy-Floor.obj")


def _obj_entries(correct):
    """Manifest OBJ entries by their trimesh_geometry_correct flag (OBJ is read by our reader;
    entries with zero-area triangles are left out: we drop those, trimesh keeps them)."""
    return [e["path"] for e in _manifest_entries() if e["path"].endswith(".obj")
            and e["trimesh_geometry_correct"] is correct and e["zero_area_triangles"] == 0
            and e["path"] not in MANIFEST_FLAG_WRONG]


@requires_shared
@pytest.mark.parametrize("path", _obj_entries(True), ids=lambda p: p.split("/")[-1])
def test_obj_matches_trimesh_where_trimesh_is_right(path):
    """On files the manifest marks trimesh_geometry_correct, the same triangle multiset
    (compared in our local frame: float32 of the float64 corners minus the centre)."""
    ours = load_mesh(SCENES.parent / path)
    ref = (_trimesh_triangles(SCENES.parent / path) - np.asarray(ours.centre)).astype(np.float32)
    np.testing.assert_array_equal(canonical(ours.local), canonical(ref))


@requires_shared
@pytest.mark.parametrize("path", _obj_entries(False), ids=lambda p: p.split("/")[-1])
def test_trimesh_is_wrong_where_the_manifest_says_so(path):
    """Where the manifest marks trimesh wrong, trimesh's bbox misses the manifest's (ours
    matches it, test_manifest_counts_and_bbox): the reason for rayfarm.scene.obj."""
    entry = next(e for e in _manifest_entries() if e["path"] == path)
    tris = _trimesh_triangles(SCENES.parent / path).reshape(-1, 3)
    expected = np.concatenate([entry["bbox_min"], entry["bbox_max"]])
    assert not np.allclose(np.concatenate([tris.min(0), tris.max(0)]), expected, atol=1e-3)


@requires_shared
@pytest.mark.parametrize("path", MANIFEST_FLAG_WRONG, ids=lambda p: p.split("/")[-1])
def test_glossy_walls_where_trimesh_misreads_them(path):
    """The left wall's own vertices (lines 2970-2973 of the file) are at x = -1.02..-0.99:
    ours puts its triangles there; trimesh puts them at the ceiling light's height."""
    mesh = load_mesh(SCENES.parent / path)
    wall = mesh.triangles[mesh.material_index == [m.name for m in mesh.materials].index("leftWall")]
    assert len(wall) == 2 and np.all(wall[..., 0] <= -0.99)
    theirs = trimesh.load(SCENES.parent / path, force="scene", process=False).geometry["leftWall"]
    assert not np.all(np.asarray(theirs.vertices)[theirs.faces][..., 0] <= -0.99)


@requires_shared
def test_cornell_original_geometry_and_materials():
    """Wall triangles sit on their walls and carry the MTL's Kd; the light is on the ceiling."""
    mesh = load_mesh(SCENES / "cornell-box/CornellBox-Original.obj")
    by_name = {m.name: i for i, m in enumerate(mesh.materials)}
    assert mesh.materials[by_name["leftWall"]].kd == (0.63, 0.065, 0.05)
    assert mesh.materials[by_name["rightWall"]].kd == (0.14, 0.45, 0.091)

    def tris(name):
        return mesh.triangles[mesh.material_index == by_name[name]]

    # the world view is local + centre rounded to float32 again: within an ulp of the box
    atol = 2 * np.spacing(np.float32(2.0))
    np.testing.assert_allclose(tris("rightWall")[..., 0], 1.0, atol=atol)
    assert np.all(tris("leftWall")[..., 0] <= -0.99)
    np.testing.assert_allclose(tris("floor")[..., 1], 0.0, atol=atol)
    np.testing.assert_allclose(tris("light")[..., 1], 1.98, atol=atol)
    counts = {name: int((mesh.material_index == i).sum()) for name, i in by_name.items()}
    assert counts == {"floor": 2, "ceiling": 2, "backWall": 2, "rightWall": 2, "leftWall": 2,
                      "shortBox": 12, "tallBox": 12, "light": 2}  # 6 quads per box (bottom repeats a side)
    assert "default" not in by_name  # every face names a material


@requires_shared
def test_sibenik_keeps_texture_names():
    mesh = load_mesh(SCENES / "sibenik/sibenik.obj")
    textures = {m.name: m.texture for m in mesh.materials}
    assert textures["kamen_zid"] == "kamen.png"
    assert textures["sprljci"] is None


@requires_shared
def test_ply_without_materials_gets_one_white_default():
    mesh = load_mesh(SCENES / "conference/conference.ply")
    assert [(m.name, m.kd) for m in mesh.materials] == [("default", (1.0, 1.0, 1.0))]
    assert np.all(mesh.material_index == 0)


def test_examples_ship_and_load():
    """The bundled scenes load without ../shared, with the manifest's numbers."""
    teapot = load_mesh(EXAMPLES / "teapot/teapot.obj")
    assert len(teapot) == 15704 and teapot.materials[0].texture == "default.png"
    box = load_mesh(EXAMPLES / "cornell-box/CornellBox-Original.obj")
    assert len(box) == 36 and box.stats.duplicates == 4
    lo, hi = box.bbox()
    np.testing.assert_allclose(hi, [1.0, 1.99, 0.99], atol=1e-6)
    np.testing.assert_allclose(lo, [-1.02, 0.0, -1.04], atol=1e-6)


def test_negative_indices_tabs_crlf_and_polygons(tmp_path):
    """Relative indices count back from the positions defined so far; polygons fan out."""
    text = (
        "mtllib m.mtl\r\n"
        "v\t0 0 0\r\nv 1 0 0\r\nv\t1 1 0\r\nv 0 1 0\r\n"
        "usemtl red\r\n"
        "f -4 -3 -2 -1\r\n"  # unit square at z = 0
        "v 0 0 5\r\nv 2 0 5\r\nv 2 2 5\r\n"
        "f -3/1 -2/2 -1/3\r\n"  # triangle at z = 5, area 2
        "usemtl blue\r\n"
        "f 5//1 6//1 7//1\r\n"  # the same triangle again: a duplicate
    )
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 1 0 0\nnewmtl blue\nKd 0 0 1\nmap_Kd -s 1 1 1 tex.png\n")
    (tmp_path / "a.obj").write_bytes(text.encode())
    mesh = load_mesh(tmp_path / "a.obj")
    assert len(mesh) == 4 and mesh.stats.duplicates == 1
    expected = np.array(
        [[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]],
         [[0, 0, 5], [2, 0, 5], [2, 2, 5]], [[0, 0, 5], [2, 0, 5], [2, 2, 5]]], dtype=np.float32)
    np.testing.assert_array_equal(mesh.triangles, expected)
    assert [m.name for m in mesh.materials] == ["red", "blue"]
    assert mesh.materials[1].texture == "tex.png" and mesh.materials[1].kd == (0.0, 0.0, 1.0)
    np.testing.assert_array_equal(mesh.material_index, [0, 0, 0, 1])


def test_regular_polygon_area_is_preserved(tmp_path):
    """A regular 12-gon fan-triangulates into 10 triangles whose area sums to the analytic one."""
    n = 12
    ang = 2 * np.pi * np.arange(n) / n
    lines = [f"v {np.cos(a):.17g} {np.sin(a):.17g} 0" for a in ang]
    lines.append("f " + " ".join(str(i + 1) for i in range(n)))
    (tmp_path / "p.obj").write_text("\n".join(lines) + "\n")
    mesh = load_mesh(tmp_path / "p.obj")
    assert len(mesh) == n - 2
    t = mesh.triangles.astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
    assert area == pytest.approx(0.5 * n * np.sin(2 * np.pi / n), rel=1e-6)


def test_zero_area_dropped_and_duplicates_counted(tmp_path):
    """Repeated corners, exactly collinear corners and a decimal-collinear sliver are dropped."""
    (tmp_path / "d.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv 0.1 0.1 0\nv 0.3 0.3 0\nv 0.7 0.7 0\n"
        "f 1 2 3\n"  # real
        "f 3 2 1\n"  # same corners, other winding: duplicate
        "f 1 1 2\n"  # repeated corner
        "f 1 2 4\n"  # collinear on the x axis
        "f 5 6 7\n"  # collinear in decimal, not exactly in binary
    )
    mesh = load_mesh(tmp_path / "d.obj")
    assert mesh.stats.source_triangles == 5
    assert mesh.stats.zero_area_dropped == 3
    assert mesh.stats.duplicates == 1
    assert len(mesh) == 2


def test_several_files_concatenate_with_material_offsets(tmp_path):
    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "b.mtl").write_text("newmtl green\nKd 0 1 0\n")
    (tmp_path / "b.obj").write_text("mtllib b.mtl\nv 0 0 1\nv 1 0 1\nv 0 1 1\nusemtl green\nf 1 2 3\n")
    mesh = load_mesh([tmp_path / "a.obj", tmp_path / "b.obj"])
    assert [m.name for m in mesh.materials] == ["default", "green"]
    np.testing.assert_array_equal(mesh.material_index, [0, 1])
    np.testing.assert_array_equal(mesh.triangles[:, :, 2], [[0, 0, 0], [1, 1, 1]])


@pytest.mark.parametrize("suffix", ["ply", "stl", "off", "glb"])
def test_other_formats_round_trip_through_trimesh_export(tmp_path, suffix):
    """Random triangles exported by trimesh come back as the same triangle multiset."""
    rng = np.random.default_rng(7)
    vertices = rng.uniform(-3, 3, size=(60, 3)).astype(np.float32)
    faces = np.stack([np.arange(0, 60, 3), np.arange(1, 60, 3), np.arange(2, 60, 3)], axis=1)
    path = tmp_path / f"m.{suffix}"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    mesh = load_mesh(path)
    np.testing.assert_allclose(canonical(mesh.triangles), canonical(vertices[faces]), atol=1e-6)


def test_gltf_node_transforms_are_applied(tmp_path):
    """A glTF scene graph is flattened with each node's transform (checked with numpy)."""
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64)
    scene = trimesh.Scene()
    shift = np.eye(4)
    shift[:3, 3] = [10, 20, 30]
    scene.add_geometry(trimesh.Trimesh(tri, [[0, 1, 2]], process=False), node_name="a", transform=shift)
    scene.add_geometry(trimesh.Trimesh(tri * 2, [[0, 1, 2]], process=False), node_name="b")
    scene.export(tmp_path / "s.glb")
    mesh = load_mesh(tmp_path / "s.glb")
    np.testing.assert_allclose(canonical(mesh.triangles), canonical([tri + [10, 20, 30], tri * 2]), atol=1e-6)
    assert len(mesh.materials) == 2


def test_gltf_base_colour_becomes_kd(tmp_path):
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64)
    mesh = trimesh.Trimesh(tri, [[0, 1, 2]], process=False)
    material = trimesh.visual.material.PBRMaterial(name="red", baseColorFactor=[255, 64, 0, 255])
    mesh.visual = trimesh.visual.TextureVisuals(material=material)
    mesh.export(tmp_path / "r.glb")
    loaded = load_mesh(tmp_path / "r.glb")
    assert [m.name for m in loaded.materials] == ["red"]
    np.testing.assert_allclose(loaded.materials[0].kd, (1.0, 64 / 255, 0.0))
