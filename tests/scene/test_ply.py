"""PLY texture coordinates, vertex colours and TextureFile, on files written here: the
Blender-style and trimesh-exported files that used to end in ``No module named 'PIL'``."""

import logging
import struct

import numpy as np
import pytest
import trimesh

from rayfarm.cli import main
from rayfarm.errors import SceneError
from rayfarm.scene.mesh import load_mesh
from tests.scene._assets import BLENDER_PLY, srgb_decode, write_image


def test_blender_ply_with_s_t_loads_with_uvs_and_srgb_colours(tmp_path):
    (tmp_path / "b.ply").write_text(BLENDER_PLY)
    mesh = load_mesh(tmp_path / "b.ply")
    assert mesh.uv.dtype == np.float32 and mesh.uv.shape == (2, 3, 2)
    np.testing.assert_array_equal(mesh.uv, [[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 0.5]]])
    # 8-bit colours are sRGB codes: decoded, alpha dropped
    np.testing.assert_allclose(mesh.vertex_colour[1, 2], [srgb_decode(c, 8) for c in (128, 64, 32)], atol=1e-6)
    np.testing.assert_array_equal(mesh.vertex_colour[0], np.eye(3))
    assert [(m.name, m.kd, m.texture_index) for m in mesh.materials] == [("default", (1.0, 1.0, 1.0), -1)]
    np.testing.assert_array_equal(mesh.triangles[1], [[0, 0, 0], [1, 1, 0], [0, 1, 0]])


def test_the_cli_reads_it_too(tmp_path, capsys):
    """``rayfarm bvh stats`` on the file ended in a ModuleNotFoundError traceback."""
    (tmp_path / "b.ply").write_text(BLENDER_PLY)
    assert main(["bvh", "stats", str(tmp_path / "b.ply")]) == 0
    assert "triangles" in capsys.readouterr().out


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_trimesh_exported_ply_with_uvs_loads(tmp_path, encoding):
    rng = np.random.default_rng(2)
    vertices = rng.uniform(-1, 1, size=(30, 3))
    faces = np.arange(30).reshape(10, 3)
    uv = rng.uniform(0, 1, size=(30, 2))
    exported = trimesh.Trimesh(vertices, faces, process=False)
    exported.visual = trimesh.visual.TextureVisuals(uv=uv)
    path = tmp_path / "t.ply"
    exported.export(path, encoding=encoding)
    assert b"property double s" in path.read_bytes()[:400] or b"property float s" in path.read_bytes()[:400]
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.uv, uv[faces], atol=1e-7)
    np.testing.assert_allclose(mesh.triangles, vertices[faces], atol=1e-6)


def test_texture_file_comment_is_read_relative_to_the_ply(tmp_path):
    """MeshLab's ``comment TextureFile``: a white material with the decoded texture."""
    (tmp_path / "maps").mkdir()
    write_image(tmp_path / "maps" / "t.png", np.array([[[255, 128, 0]]], dtype=np.uint8))
    (tmp_path / "b.ply").write_text(BLENDER_PLY.replace("comment Created", "comment TextureFile maps/t.png\ncomment C"))
    mesh = load_mesh(tmp_path / "b.ply")
    assert mesh.materials[0].texture == "maps/t.png" and mesh.texture_index.tolist() == [0, 0]
    np.testing.assert_allclose(mesh.textures[0].pixels[0, 0], [1.0, srgb_decode(128, 8), 0.0, 1.0], atol=1e-6)


def test_missing_texture_file_warns_and_strict_fails(tmp_path, caplog):
    (tmp_path / "b.ply").write_text(BLENDER_PLY.replace("comment Created", "comment TextureFile gone.png\ncomment C"))
    with caplog.at_level(logging.WARNING):
        mesh = load_mesh(tmp_path / "b.ply")
    assert mesh.textures == () and any("gone.png" in r.getMessage() for r in caplog.records)
    with pytest.raises(SceneError, match="gone.png"):
        load_mesh(tmp_path / "b.ply", strict=True)


def _binary_ply(path, header_props, rows, faces, face_props="property list uchar int vertex_indices"):
    """A binary little-endian PLY from ``(name, struct code)`` vertex properties."""
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(rows)}"]
    header += [f"property {t} {n}" for n, t, _ in header_props]
    header += [f"element face {len(faces)}", face_props, "end_header"]
    body = b"".join(struct.pack("<" + "".join(c for _, _, c in header_props), *row) for row in rows)
    body += b"".join(face for face in faces)
    path.write_bytes(("\n".join(header) + "\n").encode() + body)
    return path


def test_binary_ply_float_colours_are_linear_and_u_v_names_work(tmp_path):
    props = [("x", "float", "f"), ("y", "float", "f"), ("z", "float", "f"), ("u", "float", "f"), ("v", "float", "f"),
             ("red", "float", "f"), ("green", "float", "f"), ("blue", "float", "f")]
    rows = [(0, 0, 0, 0.1, 0.2, 0.5, 0.25, 2.0), (1, 0, 0, 0.3, 0.4, 0, 0, 0), (0, 1, 0, 0.5, 0.6, 1, 1, 1)]
    path = _binary_ply(tmp_path / "f.ply", props, rows, [struct.pack("<Biii", 3, 0, 1, 2)])
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.uv[0], [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], atol=1e-7)
    np.testing.assert_array_equal(mesh.vertex_colour[0, 0], [0.5, 0.25, 2.0])  # as written: linear


def test_binary_ply_16_bit_colours_and_meshlab_face_texcoords(tmp_path):
    props = [("x", "float", "f"), ("y", "float", "f"), ("z", "float", "f"), ("red", "ushort", "H"),
             ("green", "ushort", "H"), ("blue", "ushort", "H")]
    rows = [(0, 0, 0, 65535, 0, 1), (1, 0, 0, 32768, 0, 0), (0, 1, 0, 0, 0, 0)]
    face = struct.pack("<Biii", 3, 0, 1, 2) + struct.pack("<B6f", 6, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0)
    path = _binary_ply(tmp_path / "m.ply", props, rows, [face],
                       "property list uchar int vertex_indices\nproperty list uchar float texcoord")
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.vertex_colour[0, 0], [1.0, 0.0, srgb_decode(1, 16)], rtol=0, atol=1e-9)
    np.testing.assert_allclose(mesh.vertex_colour[0, 1, 0], srgb_decode(32768, 16), atol=1e-6)
    np.testing.assert_array_equal(mesh.uv[0], [[0, 0], [1, 0], [0, 1]])


def test_ply_without_attributes_stores_none(tmp_path):
    trimesh.Trimesh(np.eye(3), [[0, 1, 2]], process=False).export(tmp_path / "p.ply")
    mesh = load_mesh(tmp_path / "p.ply")
    assert mesh.uv is None and mesh.vertex_colour is None and mesh.textures == ()


def test_non_finite_uvs_are_a_scene_error(tmp_path):
    (tmp_path / "b.ply").write_text(BLENDER_PLY.replace("1 1 0 0 0 1 1.0 1.0", "1 1 0 0 0 1 nan 1.0"))
    with pytest.raises(SceneError, match="texture coordinates hold NaN"):
        load_mesh(tmp_path / "b.ply")
