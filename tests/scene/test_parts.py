"""Joining files into one mesh: material and texture indices re-pointed, one copy of each
distinct image, fill values where one file has an attribute and another has not."""

import numpy as np

from rayfarm.scene.mesh import load_mesh
from tests.scene._assets import BLENDER_PLY, write_image


def _obj(folder, name, texture, uv=True):
    """A one-triangle OBJ with its own MTL whose material uses ``texture`` (or none)."""
    corners = "1/1 2/2 3/1" if uv else "1 2 3"
    (folder / f"{name}.obj").write_text(f"mtllib {name}.mtl\nv 0 0 {len(name)}\nv 1 0 0\nv 0 1 0\n"
                                        + ("vt 0.5 0.25\nvt 0.75 1\n" if uv else "") + f"usemtl {name}\nf {corners}\n")
    (folder / f"{name}.mtl").write_text(f"newmtl {name}\nKd 1 1 1\n" + (f"map_Kd {texture}\n" if texture else ""))
    return folder / f"{name}.obj"


def test_textures_are_stored_once_and_indices_follow(tmp_path):
    write_image(tmp_path / "a.png", np.zeros((1, 2, 3), np.uint8))
    write_image(tmp_path / "b.png", np.full((2, 1, 3), 9, np.uint8))
    files = [_obj(tmp_path, "one", "b.png"), _obj(tmp_path, "two", None, uv=False), _obj(tmp_path, "three", "a.png"),
             _obj(tmp_path, "four", "b.png")]
    mesh = load_mesh(files)
    assert [t.name for t in mesh.textures] == ["b.png", "a.png"]
    np.testing.assert_array_equal(mesh.texture_index, [0, -1, 1, 0])
    np.testing.assert_array_equal(mesh.material_index, [0, 1, 2, 3])
    assert [m.name for m in mesh.materials] == ["one", "two", "three", "four"]
    # the file without vt gets (0, 0) corners beside the others' UVs
    np.testing.assert_array_equal(mesh.uv[1], 0.0)
    np.testing.assert_array_equal(mesh.uv[0], [[0.5, 0.25], [0.75, 1.0], [0.5, 0.25]])
    assert mesh.vertex_colour is None  # no file has colours: nothing stored


def test_colours_from_one_file_white_for_the_other(tmp_path):
    (tmp_path / "b.ply").write_text(BLENDER_PLY)
    mesh = load_mesh([_obj(tmp_path, "plain", None, uv=False), tmp_path / "b.ply"])
    assert mesh.vertex_colour.shape == (3, 3, 3)
    np.testing.assert_array_equal(mesh.vertex_colour[0], 1.0)
    np.testing.assert_array_equal(mesh.vertex_colour[1], np.eye(3))
    np.testing.assert_array_equal(mesh.uv[0], 0.0)
