"""The binary PLY reader (rayfarm.scene.ply) on files written byte by byte here with
struct, against trimesh's reading of the same meshes, and its errors: truncated bodies,
headers that promise more triangles than a scene may hold."""

import struct

import numpy as np
import pytest
import trimesh

from rayfarm import limits
from rayfarm.errors import SceneError
from rayfarm.scene import ply
from rayfarm.scene.mesh import load_mesh
from tests.conftest import SCENES, requires_shared
from tests.scene._assets import srgb_decode

QUAD = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.5, 1.5, 0.25)]
XYZ = (("x", "float", "f"), ("y", "float", "f"), ("z", "float", "f"))  # (name, PLY type, struct code)


def binary_ply(path, vertices, faces, endian="<", vertex_props=XYZ, index=("uchar", "B", "int", "i"), tail=b""):
    """A binary PLY written with struct: ``vertices`` rows of ``vertex_props`` values,
    ``faces`` lists of corner indices (any mix of sizes)."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[endian]
    header = ["ply", f"format {fmt} 1.0", "comment written by hand", f"element vertex {len(vertices)}"]
    header += [f"property {t} {n}" for n, t, _ in vertex_props]
    header += [f"element face {len(faces)}", f"property list {index[0]} {index[2]} vertex_indices", "end_header"]
    body = b"".join(struct.pack(endian + "".join(c for _, _, c in vertex_props), *v) for v in vertices)
    body += b"".join(struct.pack(f"{endian}{index[1]}{len(f)}{index[3]}", len(f), *f) for f in faces)
    path.write_bytes(("\n".join(header) + "\n").encode() + body + tail)
    return path


@pytest.mark.parametrize("endian", ["<", ">"])
def test_triangles_little_and_big_endian(tmp_path, endian):
    path = binary_ply(tmp_path / "t.ply", QUAD[:4], [(0, 1, 2), (0, 2, 3)], endian)
    mesh = load_mesh(path)
    np.testing.assert_array_equal(mesh.triangles, [[QUAD[0], QUAD[1], QUAD[2]], [QUAD[0], QUAD[2], QUAD[3]]])
    assert [m.name for m in mesh.materials] == ["default"] and mesh.uv is None and mesh.vertex_colour is None


@pytest.mark.parametrize("endian", ["<", ">"])
def test_double_coordinates_and_uint_short_indices(tmp_path, endian):
    props = (("x", "double", "d"), ("y", "double", "d"), ("z", "double", "d"))
    vertices = [(1e7 + 0.125, 2.0, -3.0), (1e7 + 1.5, 2.0, -3.0), (1e7, 3.0, -3.0)]
    path = binary_ply(tmp_path / "d.ply", vertices, [(0, 1, 2)], endian, props, index=("ushort", "H", "uint", "I"))
    part = ply.read_binary(path, ply.read_header(path))
    np.testing.assert_array_equal(part.triangles, [vertices])  # float64 kept exactly


def test_mixed_polygons_triangulate_as_trimesh_reads_the_ascii_file(tmp_path):
    """Triangle, quad, pentagon, quad, a 2-corner face (dropped), in any order: the same
    triangles as trimesh makes of the ASCII file (triangles, quads' (0 1 2) then (2 3 0),
    then fans)."""
    faces = [(0, 1, 2, 3), (0, 1, 2), (0, 1, 2, 4, 3), (1, 2, 4), (3, 4), (4, 3, 2, 1)]
    path = binary_ply(tmp_path / "m.ply", QUAD, faces)
    ascii_text = "\n".join(["ply", "format ascii 1.0", f"element vertex {len(QUAD)}", "property float x",
                            "property float y", "property float z", f"element face {len(faces)}",
                            "property list uchar int vertex_indices", "end_header"]
                           + [" ".join(map(str, v)) for v in QUAD] + [" ".join(map(str, (len(f), *f))) for f in faces])
    (tmp_path / "a.ply").write_text(ascii_text + "\n")
    theirs = trimesh.load(tmp_path / "a.ply", process=False)
    ours = load_mesh(path)
    np.testing.assert_array_equal(ours.triangles, np.asarray(theirs.vertices, np.float32)[theirs.faces])
    q = np.array(QUAD)
    expected = [q[[0, 1, 2]], q[[1, 2, 4]],  # triangles
                q[[0, 1, 2]], q[[4, 3, 2]], q[[2, 3, 0]], q[[2, 1, 4]],  # quads (0 1 2), then (2 3 0)
                q[[0, 1, 2]], q[[0, 2, 4]], q[[0, 4, 3]]]  # the pentagon's fan
    np.testing.assert_array_equal(ours.triangles, np.array(expected, np.float32))


def test_all_quads_are_split_as_trimesh_splits_them(tmp_path):
    path = binary_ply(tmp_path / "q.ply", QUAD[:4], [(0, 1, 2, 3), (3, 2, 1, 0)])
    part = ply.read_binary(path, ply.read_header(path))
    q = np.array(QUAD[:4])
    np.testing.assert_array_equal(part.triangles, [q[[0, 1, 2]], q[[3, 2, 1]], q[[2, 3, 0]], q[[1, 0, 3]]])


def test_other_elements_before_and_after_are_skipped(tmp_path):
    """An element of scalars before the vertices (skipped by its size) and one after."""
    header = ("ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty float view_px\nproperty uchar flag\n"
              "element vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n"
              "property uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\n"
              "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n")
    body = struct.pack("<fB", 1.0, 7)
    body += b"".join(struct.pack("<fffBBB", *v, 255, 128, 0) for v in QUAD[:3])
    body += struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<ii", 0, 1)
    (tmp_path / "e.ply").write_bytes(header.encode() + body)
    mesh = load_mesh(tmp_path / "e.ply")
    np.testing.assert_array_equal(mesh.triangles, [QUAD[:3]])
    np.testing.assert_allclose(mesh.vertex_colour[0, 0], [1.0, srgb_decode(128, 8), 0.0], atol=1e-6)


def test_big_endian_16_bit_colours_are_decoded(tmp_path):
    """trimesh's reading kept '>u2' colours, which the ushort test did not recognise."""
    props = (("x", "float", "f"), ("y", "float", "f"), ("z", "float", "f"), ("red", "ushort", "H"),
             ("green", "ushort", "H"), ("blue", "ushort", "H"))
    vertices = [(*v, 65535, 32768, 0) for v in QUAD[:3]]
    mesh = load_mesh(binary_ply(tmp_path / "c.ply", vertices, [(0, 1, 2)], ">", props))
    np.testing.assert_allclose(mesh.vertex_colour[0, 0], [1.0, srgb_decode(32768, 16), 0.0], atol=1e-6)


def test_mixed_faces_with_texcoord_lists_warn_and_keep_the_geometry(tmp_path, caplog):
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
              "property list uchar float texcoord\nend_header\n")
    body = b"".join(struct.pack("<fff", *v) for v in QUAD[:4])
    body += struct.pack("<B3iB6f", 3, 0, 1, 2, 6, *range(6)) + struct.pack("<B4iB8f", 4, 0, 1, 2, 3, 8, *range(8))
    (tmp_path / "t.ply").write_bytes(header.encode() + body)
    mesh = load_mesh(tmp_path / "t.ply")
    assert len(mesh) == 3 and mesh.uv is None
    assert any("texcoord" in r.getMessage() for r in caplog.records)


def test_a_header_over_the_triangle_limit_fails_before_the_body_is_read(tmp_path, monkeypatch):
    """The header says 1000 faces and the body stops after the vertices: the error is
    the limit, not the truncation (so nothing was read past the header)."""
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 999)
    path = tmp_path / "big.ply"
    binary_ply(path, QUAD[:3], [(0, 1, 2)] * 1000)
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"end_header\n") + len(b"end_header\n")])  # no body at all
    with pytest.raises(SceneError, match="1,000 triangles is over the 999 MAX_SCENE_TRIANGLES"):
        load_mesh(path)
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 1000)
    with pytest.raises(SceneError, match="truncated"):
        load_mesh(path)


def test_an_ascii_header_over_the_limit_fails_before_trimesh_reads_it(tmp_path, monkeypatch):
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 1)
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: pytest.fail("the body was read"))
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
                                    "end_header\n")
    with pytest.raises(SceneError, match="MAX_SCENE_TRIANGLES"):
        load_mesh(tmp_path / "a.ply")


@pytest.mark.parametrize("cut", [10, 40, 60, -1])
def test_truncated_binary_ply_says_so(tmp_path, cut):
    """Cut in the vertices, in the faces (fixed-size and, for the mixed file, walked)."""
    for name, faces in (("tri.ply", [(0, 1, 2)] * 4), ("mixed.ply", [(0, 1, 2), (0, 1, 2, 3)] * 2)):
        path = binary_ply(tmp_path / name, QUAD[:4], faces)
        data = path.read_bytes()
        body = data.index(b"end_header\n") + len(b"end_header\n")
        path.write_bytes(data[: body + cut] if cut >= 0 else data[:-1])
        with pytest.raises(SceneError, match=f"{name}: truncated binary PLY"):
            load_mesh(path)


def test_bytes_after_the_last_element_are_an_error(tmp_path):
    path = binary_ply(tmp_path / "x.ply", QUAD[:3], [(0, 1, 2)], tail=b"\0" * 5)
    with pytest.raises(SceneError, match="5 bytes after its last element"):
        load_mesh(path)


def test_index_out_of_range(tmp_path):
    path = binary_ply(tmp_path / "i.ply", QUAD[:3], [(0, 1, 3)])
    with pytest.raises(SceneError, match=r"face index out of range \(0\.\.3 for 3 vertices\)"):
        load_mesh(path)


def test_unknown_layouts_go_to_trimesh(tmp_path):
    """Vertex lists (not a mesh layout this reader takes) are left to trimesh, as before."""
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
              "property float z\nproperty list uchar int oddity\nelement face 1\n"
              "property list uchar int vertex_indices\nend_header\n")
    path = tmp_path / "o.ply"
    path.write_bytes(header.encode() + b"".join(struct.pack("<fffB", *v, 0) for v in QUAD[:3])
                     + struct.pack("<B3i", 3, 0, 1, 2))
    assert ply.read_binary(path, ply.read_header(path)) is None


@requires_shared
def test_conference_reads_as_trimesh_reads_it():
    path = SCENES / "conference/conference.ply"
    theirs = trimesh.load(path, process=False)
    ours = ply.read_binary(path, ply.read_header(path))
    expected = np.asarray(theirs.vertices, dtype=np.float64)[theirs.faces]
    assert ours.triangles.dtype == np.float64 and ours.triangles.tobytes() == expected.tobytes()


def test_mixed_faces_with_a_scalar_property_beside_the_list(tmp_path):
    """A per-face colour byte after the corner list, faces of 3 and 4 corners: the walk
    steps over the scalar too."""
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              "property float z\nelement face 2\nproperty list uchar uint vertex_indices\nproperty uchar red\n"
              "end_header\n")
    body = b"".join(struct.pack(">fff", *v) for v in QUAD[:4])
    body += struct.pack(">B4IB", 4, 0, 1, 2, 3, 200) + struct.pack(">B3IB", 3, 1, 2, 3, 100)
    (tmp_path / "s.ply").write_bytes(header.encode() + body)
    q = np.array(QUAD[:4])
    np.testing.assert_array_equal(load_mesh(tmp_path / "s.ply").triangles,
                                  np.array([q[[1, 2, 3]], q[[0, 1, 2]], q[[2, 3, 0]]], np.float32))
