"""The OBJ reader's texture coordinates and map_Kd textures, against files written here
(and Sibenik's, parsed independently below)."""

import logging
import re

import numpy as np
import OpenImageIO as oiio
import pytest

from rayfarm.errors import SceneError
from rayfarm.scene.mesh import load_mesh
from tests.conftest import EXAMPLES, SCENES, requires_shared
from tests.scene._assets import srgb_decode, write_image

# Three vt lines, a triangle using them by positive index, a quad using them by negative
# index (fan: (1, 2, 3), (1, 3, 4)), a face without vt, and three materials: two share
# one texture, one has none.
OBJ = """mtllib m.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0.0 0.0
vt 1.0 0.0
vt 1.0 1.0
usemtl wood
f 1/1 2/2 3/3
vt 0.25 0.75 0.5
usemtl plain
f 1/-4/1 2/-3/1 3/-2/1 4/-1/1
usemtl wood_again
f 1//1 2//1 4//1
"""
MTL = """newmtl wood
Kd 0.5 0.5 0.5
map_Kd tex.png
newmtl plain
Kd 0.1 0.2 0.3
newmtl wood_again
Kd 1 1 1
map_Kd -bm 0.2 -s 2 2 tex.png
"""
PIXELS = np.array([[[255, 0, 0], [0, 128, 0], [1, 2, 3]], [[64, 64, 64], [10, 200, 30], [255, 255, 255]]],
                  dtype=np.uint8)


@pytest.fixture
def textured(tmp_path):
    (tmp_path / "m.obj").write_text(OBJ)
    (tmp_path / "m.mtl").write_text(MTL)
    write_image(tmp_path / "tex.png", PIXELS)
    return tmp_path / "m.obj"


def test_uvs_are_the_files(textured):
    mesh = load_mesh(textured)
    assert mesh.uv.dtype == np.float32 and mesh.uv.shape == (4, 3, 2)
    np.testing.assert_array_equal(mesh.uv[0], [[0, 0], [1, 0], [1, 1]])  # f 1/1 2/2 3/3
    # f 1/-4 2/-3 3/-2 4/-1 after four vt lines: vt 1, 2, 3, 4; fanned (0, 1, 2), (0, 2, 3)
    np.testing.assert_array_equal(mesh.uv[1], [[0, 0], [1, 0], [1, 1]])
    np.testing.assert_array_equal(mesh.uv[2], [[0, 0], [1, 1], [0.25, 0.75]])
    np.testing.assert_array_equal(mesh.uv[3], 0.0)  # f 1//1 ...: no vt, (0, 0)


def test_texture_is_decoded_and_indexed_per_triangle(textured, caplog):
    with caplog.at_level(logging.WARNING):
        mesh = load_mesh(textured)
    assert len(mesh.textures) == 1  # tex.png once, for both materials naming it
    texture = mesh.textures[0]
    assert texture.pixels.shape == (2, 3, 4) and texture.name == "tex.png"
    for j, i in [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]:
        expected = [srgb_decode(int(c), 8) for c in PIXELS[j, i]] + [1.0]
        np.testing.assert_allclose(texture.pixels[j, i], expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(mesh.texture_index, [0, -1, -1, 0])
    by_name = {m.name: m for m in mesh.materials}
    assert by_name["wood"].kd == (0.5, 0.5, 0.5) and by_name["plain"].texture_index == -1
    assert by_name["wood_again"].texture == "tex.png"
    # -bm and -s are read past with a warning that names them and the MTL
    assert any("-bm" in r.message and "-s" in r.message and "m.mtl" in r.message for r in caplog.records)


def test_map_kd_is_relative_to_the_mtl_and_may_hold_spaces(tmp_path):
    (tmp_path / "lib" / "maps").mkdir(parents=True)
    (tmp_path / "a.obj").write_text("mtllib lib/a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nusemtl s\nf 1/1 2/1 3/1\n")
    (tmp_path / "lib" / "a.mtl").write_text("newmtl s\nmap_Kd -clamp on maps/my tex.png\n")
    write_image(tmp_path / "lib" / "maps" / "my tex.png", PIXELS)
    mesh = load_mesh(tmp_path / "a.obj")
    assert mesh.materials[0].texture == "maps/my tex.png" and mesh.texture_index.tolist() == [0]


def test_unused_materials_textures_are_not_read(tmp_path):
    (tmp_path / "a.obj").write_text("mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl used\nf 1 2 3\n")
    (tmp_path / "a.mtl").write_text("newmtl used\nKd 1 0 0\nnewmtl unused\nmap_Kd gone.png\n")
    mesh = load_mesh(tmp_path / "a.obj", strict=True)  # the missing gone.png is never looked at
    assert mesh.textures == () and mesh.uv is None


@pytest.mark.parametrize("text, words", [
    ("vt 0 0\nf 1/2 2/1 3/1\n", ("a.obj:5", "texture coordinate index 2", "out of range")),
    ("vt 0 0\nf 1/-2 2/1 3/1\n", ("a.obj:5", "-2")),
    ("vt nan 0\nf 1/1 2/1 3/1\n", ("a.obj:4", "not a finite")),
    ("vt 1e300 0\nf 1/1 2/1 3/1\n", ("a.obj:4", "float32")),
    ("vt zero 0\nf 1/1 2/1 3/1\n", ("a.obj:4", "bad texture coordinate")),
    ("vt\nf 1 2 3\n", ("a.obj:4", "needs at least u")),
])
def test_bad_texture_coordinates_name_the_line(tmp_path, text, words):
    path = tmp_path / "a.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n" + text)
    with pytest.raises(SceneError) as info:
        load_mesh(path)
    for word in words:
        assert word in str(info.value)


def test_a_face_before_the_first_vt_line_has_no_uvs(tmp_path):
    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nvt 0.5 0.25\nf 1/1 2/1 3/1\n")
    mesh = load_mesh(tmp_path / "a.obj")
    np.testing.assert_array_equal(mesh.uv, [[[0, 0]] * 3, [[0.5, 0.25]] * 3])


# Content hashes of the bundled untextured scenes as the loader before UVs and textures
# computed them: a mesh without either must hash as it did, or every cache keyed on it
# would miss after the upgrade.
HASHES_BEFORE_TEXTURES = {
    "cornell-box/CornellBox-Original.obj": "3ca435df45e0b68431d2a89f971ca76039a6295ad2143765e16a48ad61d0c117",
    "ground.obj": "7c48b4d8403f7650035b9e7494d98b6db62be4b48f03e5b6280d9652cd81169a",
}


@pytest.mark.parametrize("name", sorted(HASHES_BEFORE_TEXTURES))
def test_untextured_meshes_hash_as_before(name):
    mesh = load_mesh(EXAMPLES / name)
    assert mesh.uv is None and mesh.vertex_colour is None and mesh.textures == ()
    assert mesh.content_hash() == HASHES_BEFORE_TEXTURES[name]


def test_the_bundled_teapot_loads_its_texture():
    mesh = load_mesh(EXAMPLES / "teapot/teapot.obj")
    assert [t.name for t in mesh.textures] == ["default.png"] and mesh.textures[0].pixels.shape == (128, 128, 4)
    assert (mesh.texture_index == 0).all() and mesh.uv.shape == (len(mesh), 3, 2)


# --------------------------------------------------------------------------- Sibenik


def _sibenik_file():
    """From the files themselves, with regexes: the map_Kd of each material, and per
    material the set of corner-UV triples of its faces (fanned), or None for a face with
    a corner that names no vt."""
    mtl = (SCENES / "sibenik/sibenik.mtl").read_text()
    maps, current = {}, None
    for line in mtl.splitlines():
        words = line.split()
        if words[:1] == ["newmtl"]:
            current = words[1]
        elif words[:1] == ["map_Kd"]:
            maps[current] = words[-1]
    vts, faces, material = [], {}, None
    for line in (SCENES / "sibenik/sibenik.obj").read_text().splitlines():
        if line.startswith("vt "):
            vts.append(tuple(np.float32(x) for x in line.split()[1:3]))
        elif line.startswith("usemtl "):
            material = line.split()[1]
        elif line.startswith("f "):
            corners = [re.match(r"(-?\d+)/(-?\d*)", c) for c in line.split()[1:]]
            uvs = [vts[int(m.group(2)) - 1] if m and m.group(2) else None for m in corners]
            for k in range(1, len(uvs) - 1):
                faces.setdefault(material, []).append(None if None in uvs else (uvs[0], uvs[k], uvs[k + 1]))
    return maps, faces


@requires_shared
def test_sibenik_textures_and_uvs():
    maps, faces = _sibenik_file()
    assert len(maps) == 8 and len(set(maps.values())) == 3  # 8 map_Kd lines, 3 distinct images
    mesh = load_mesh(SCENES / "sibenik/sibenik.obj")
    textured = {m.name: m for m in mesh.materials if m.texture_index >= 0}
    assert {name: m.texture for name, m in textured.items()} == maps
    assert sorted(t.name for t in mesh.textures) == sorted(set(maps.values()))
    for texture in mesh.textures:  # all 8-bit RGB PNGs, decoded at their own size
        image = oiio.ImageInput.open(str(SCENES / "sibenik" / texture.name))
        spec = image.spec()
        image.close()
        assert (spec.format, spec.nchannels) == (oiio.TypeDesc("uint8"), 3)
        assert texture.pixels.shape == (spec.height, spec.width, 4)
    # every face of a textured material names vt on every corner, in the file...
    assert all(uv is not None for name in maps for uv in faces[name])
    # ...and every textured triangle carries UVs the file gives a face of its material
    index = mesh.texture_index
    for name, material in textured.items():
        slot = mesh.materials.index(material)
        ours = {tuple(map(tuple, t)) for t in mesh.uv[mesh.material_index == slot]}
        assert ours <= set(faces[name])
    assert int((index >= 0).sum()) >= sum(len(faces[n]) for n in maps) - mesh.stats.zero_area_dropped


def test_zero_area_triangles_drop_their_uvs_too(tmp_path):
    (tmp_path / "z.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nvt 0.1 0.1\nvt 0.2 0.2\nvt 0.3 0.3\n"
                                    "f 1/1 2/1 3/1\nf 1/2 2/2 4/2\nf 1/3 3/3 2/3\n")  # the middle one is collinear
    mesh = load_mesh(tmp_path / "z.obj")
    assert mesh.stats.zero_area_dropped == 1
    np.testing.assert_allclose(mesh.uv[:, 0, 0], [0.1, 0.3], rtol=1e-7)
