"""Bad input gives a SceneError that names the file and the problem; never a crash."""

import numpy as np
import pytest
import trimesh

from rayfarm.errors import SceneError
from rayfarm.scene.mesh import load_mesh

CUBE_OBJ = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1)) + (
    "f 1 2 4 3\nf 5 7 8 6\nf 1 5 6 2\nf 3 4 8 7\nf 1 3 7 5\nf 2 6 8 4\n"
)


def expect_scene_error(path, *words, strict=False):
    """load_mesh(path) raises SceneError whose message names the file and each word."""
    with pytest.raises(SceneError) as info:
        load_mesh(path, strict=strict)
    message = str(info.value)
    assert str(path) in message
    for word in words:
        assert word.lower() in message.lower(), message
    return message


def write(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def test_good_cube_loads(tmp_path):
    """The control for the cases below: the intact file is fine."""
    assert len(load_mesh(write(tmp_path, "cube.obj", CUBE_OBJ))) == 12


def test_missing_file(tmp_path):
    expect_scene_error(tmp_path / "nope.obj", "no such")


def test_directory_is_not_a_mesh(tmp_path):
    (tmp_path / "dir.obj").mkdir()
    expect_scene_error(tmp_path / "dir.obj", "directory")


def test_unsupported_format(tmp_path):
    expect_scene_error(write(tmp_path, "m.xyz", "1 2 3\n"), "unsupported")


def test_binary_garbage_obj(tmp_path):
    noise = np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    expect_scene_error(write(tmp_path, "g.obj", noise + b"\0"), "garbled")


def test_text_garbage_obj(tmp_path):
    expect_scene_error(write(tmp_path, "g.obj", CUBE_OBJ[:40] + "<html>oops</html>\n" + CUBE_OBJ[40:]), "unknown")


@pytest.mark.parametrize("cut", ["f 1 2", "v 1 0", "f 1 2 /", "f 1 2 4 -"])
def test_truncated_obj(tmp_path, cut):
    """A file cut mid-line leaves a partial statement, reported with its line (15)."""
    path = write(tmp_path, "t.obj", CUBE_OBJ + cut)
    expect_scene_error(path, f"{path}:15")


def test_bad_number(tmp_path):
    expect_scene_error(write(tmp_path, "n.obj", CUBE_OBJ.replace("v 1 1 1", "v 1 1e 1")), "bad vertex", ":8")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e400"])
def test_non_finite_vertex_obj(tmp_path, value):
    path = write(tmp_path, "nan.obj", CUBE_OBJ.replace("v 0 1 1", f"v 0 {value} 1"))
    expect_scene_error(path, "non-finite", ":4")


def test_non_finite_vertex_ply(tmp_path):
    ply = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n"
    )
    expect_scene_error(write(tmp_path, "nan.ply", ply), "nan or inf")


@pytest.mark.parametrize("face", ["f 1 2 9", "f 0 1 2", "f -9 -1 -2", "f 1 2 -8000"])
def test_out_of_range_index_obj(tmp_path, face):
    expect_scene_error(write(tmp_path, "i.obj", CUBE_OBJ + face + "\n"), "out of range", ":15")


def test_negative_index_before_its_vertices_is_out_of_range(tmp_path):
    """-1 on the first line after one vertex is fine; -2 there is not (counts back from here)."""
    expect_scene_error(write(tmp_path, "r.obj", "v 0 0 0\nf -1 -2 -3\nv 1 0 0\nv 0 1 0\n"), "out of range", ":2")


def test_out_of_range_index_ply(tmp_path):
    ply = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    )
    expect_scene_error(write(tmp_path, "i.ply", ply))


def test_truncated_binary_ply(tmp_path):
    rng = np.random.default_rng(3)
    mesh = trimesh.Trimesh(rng.uniform(size=(300, 3)), rng.integers(0, 300, size=(500, 3)), process=False)
    data = mesh.export(file_type="ply")
    expect_scene_error(write(tmp_path, "t.ply", data[: len(data) // 2]))


def test_garbled_glb(tmp_path):
    expect_scene_error(write(tmp_path, "g.glb", b"glTF" + bytes(range(256)) * 4))


@pytest.mark.parametrize("content", ["", "# only a comment\n", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"])
def test_empty_obj(tmp_path, content):
    expect_scene_error(write(tmp_path, "e.obj", content), "no faces")


def test_all_zero_area_is_empty(tmp_path):
    expect_scene_error(write(tmp_path, "z.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 1\n"), "zero area", "empty")


def test_empty_ply(tmp_path):
    ply = (
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    )
    expect_scene_error(write(tmp_path, "e.ply", ply))


def test_missing_material_library_is_an_error_when_strict(tmp_path):
    """Without strict it is a warning (tests/scene/test_materials.py)."""
    path = write(tmp_path, "m.obj", "mtllib gone.mtl\n" + CUBE_OBJ)
    expect_scene_error(path, "gone.mtl", "not found", strict=True)


def test_bad_kd_names_the_mtl(tmp_path):
    write(tmp_path, "k.mtl", "newmtl a\nKd 1 x 0\n")
    with pytest.raises(SceneError, match=r"k\.mtl:2"):
        load_mesh(write(tmp_path, "k.obj", "mtllib k.mtl\nusemtl a\n" + CUBE_OBJ))


def test_one_bad_file_in_a_list_is_named(tmp_path):
    good = write(tmp_path, "good.obj", CUBE_OBJ)
    with pytest.raises(SceneError, match="missing.obj"):
        load_mesh([good, tmp_path / "missing.obj"])


def test_obj_errors_quote_a_short_excerpt_not_the_file(tmp_path):
    path = tmp_path / "long.obj"
    secret = "v 1 2 " + "x" * 5000
    path.write_text(secret + "\nf 1 1 1\n")
    with pytest.raises(SceneError) as err:
        load_mesh(path)
    assert len(str(err.value)) < 200 and "xxxx..." in str(err.value)


def test_a_mesh_file_over_the_cap_is_refused_before_it_is_read(tmp_path, monkeypatch):
    from rayfarm.scene import mesh as mesh_module

    path = tmp_path / "big.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    monkeypatch.setattr(mesh_module, "MAX_MESH_FILE_BYTES", 10)
    monkeypatch.setattr(mesh_module, "read_obj", lambda p: pytest.fail("the file was read"))
    with pytest.raises(SceneError, match="MAX_MESH_FILE_BYTES"):
        load_mesh(path)
