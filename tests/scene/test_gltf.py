"""glTF TEXCOORD_0, COLOR_0, baseColorTexture and baseColorFactor, on files whose JSON
and buffers are written by hand here (trimesh cannot export textures without Pillow)."""

import json
import logging
import struct

import numpy as np
import pytest

from rayfarm.errors import SceneError
from rayfarm.scene.mesh import load_mesh
from tests.scene._assets import srgb_decode, write_image

FLOAT, UBYTE, USHORT = 5126, 5121, 5123
POSITIONS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
INDICES = np.array([0, 1, 2, 1, 3, 2], np.uint16)
UV = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.25, 0.75]], np.float32)  # glTF: v = 0 at the top
PIXELS = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [128, 128, 128]]], np.uint8)


class Gltf:
    """A glTF 2.0 file under construction: one buffer, views and accessors appended."""

    def __init__(self):
        self.binary = b""
        self.header = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}], "nodes": [],
                       "meshes": [], "materials": [], "textures": [], "images": [], "accessors": [],
                       "bufferViews": []}

    def view(self, data: bytes) -> int:
        self.binary += b"\0" * (-len(self.binary) % 4)
        self.header["bufferViews"].append({"buffer": 0, "byteOffset": len(self.binary), "byteLength": len(data)})
        self.binary += data
        return len(self.header["bufferViews"]) - 1

    def accessor(self, array, component, kind, normalized=False) -> int:
        entry = {"bufferView": self.view(array.tobytes()), "componentType": component, "count": len(array),
                 "type": kind}
        if normalized:
            entry["normalized"] = True
        if kind == "VEC3" and component == FLOAT and array.ndim == 2:
            entry["min"], entry["max"] = array.min(0).tolist(), array.max(0).tolist()
        self.header["accessors"].append(entry)
        return len(self.header["accessors"]) - 1

    def mesh(self, attributes: dict, material=None, translation=(0.0, 0.0, 0.0)) -> None:
        attributes = {"POSITION": self.accessor(POSITIONS, FLOAT, "VEC3"), **attributes}
        primitive = {"attributes": attributes, "indices": self.accessor(INDICES, USHORT, "SCALAR")}
        if material is not None:
            primitive["material"] = material
        self.header["meshes"].append({"name": f"m{len(self.header['meshes'])}", "primitives": [primitive]})
        self.header["nodes"].append({"mesh": len(self.header["meshes"]) - 1, "translation": list(translation)})
        self.header["scenes"][0]["nodes"].append(len(self.header["nodes"]) - 1)

    def material(self, name, factor=None, image=None, tex_coord=0) -> int:
        material = {"name": name, "pbrMetallicRoughness": {}}
        if factor is not None:
            material["pbrMetallicRoughness"]["baseColorFactor"] = factor
        if image is not None:
            self.header["images"].append(image)
            self.header["textures"].append({"source": len(self.header["images"]) - 1})
            reference = {"index": len(self.header["textures"]) - 1}
            if tex_coord:
                reference["texCoord"] = tex_coord
            material["pbrMetallicRoughness"]["baseColorTexture"] = reference
        self.header["materials"].append(material)
        return len(self.header["materials"]) - 1

    def write_glb(self, path):
        self.header["buffers"] = [{"byteLength": len(self.binary)}]
        text = json.dumps(self.header).encode()
        text += b" " * (-len(text) % 4)
        binary = self.binary + b"\0" * (-len(self.binary) % 4)
        body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
        path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
        return path

    def write_gltf(self, path, bin_name="data.bin"):
        (path.parent / bin_name).write_bytes(self.binary)
        self.header["buffers"] = [{"byteLength": len(self.binary), "uri": bin_name}]
        path.write_text(json.dumps(self.header))
        return path


def _png_bytes(tmp_path):
    return write_image(tmp_path / "embedded.png", PIXELS).read_bytes()


def test_glb_with_everything(tmp_path):
    g = Gltf()
    colours = np.array([[1, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 1], [0.5, 0.25, 0.125, 1]], np.float32)
    image = {"bufferView": g.view(_png_bytes(tmp_path)), "mimeType": "image/png"}
    painted = g.material("painted", factor=[0.5, 0.25, 1.0, 1.0], image=image)
    g.mesh({"TEXCOORD_0": g.accessor(UV, FLOAT, "VEC2"), "COLOR_0": g.accessor(colours, FLOAT, "VEC4")}, painted)
    g.mesh({}, None, translation=(5.0, 0.0, 0.0))  # no material, no attributes, moved
    mesh = load_mesh(g.write_glb(tmp_path / "s.glb"))
    assert len(mesh) == 4
    by_x = np.argsort(mesh.triangles[:, 0, 0])  # the first mesh at x < 5, the second at x >= 5
    first, second = by_x[:2], by_x[2:]
    assert (mesh.triangles[second][..., 0] >= 5).all()
    # baseColorFactor as written (not rounded to 8 bits); the plain mesh is white
    materials = [mesh.materials[i] for i in mesh.material_index]
    assert {m.name: m.kd for m in materials} == {"painted": (0.5, 0.25, 1.0), "default": (1.0, 1.0, 1.0)}
    np.testing.assert_array_equal(mesh.texture_index[first], 0)
    np.testing.assert_array_equal(mesh.texture_index[second], -1)
    # TEXCOORD_0 with v flipped to the OBJ convention: stored v = 1 - glTF v
    corners = INDICES.reshape(2, 3)
    flipped = np.stack([UV[:, 0], 1 - UV[:, 1]], axis=1)
    np.testing.assert_array_equal(mesh.uv[np.sort(first)], flipped[corners])
    np.testing.assert_array_equal(mesh.uv[second], 0.0)
    # COLOR_0 is linear: kept as written, alpha dropped; white where a primitive has none
    np.testing.assert_array_equal(mesh.vertex_colour[np.sort(first)], colours[corners][..., :3])
    np.testing.assert_array_equal(mesh.vertex_colour[second], 1.0)
    # the embedded PNG, decoded from sRGB; row 0 is the image's top row
    pixels = mesh.textures[0].pixels
    np.testing.assert_allclose(pixels[0, 1], [0, 1, 0, 1], atol=1e-7)
    np.testing.assert_allclose(pixels[1, 1], [srgb_decode(128, 8)] * 3 + [1], atol=1e-6)


def test_gltf_with_external_files_and_normalised_colours(tmp_path):
    """A .gltf beside its .bin and an image named by a percent-encoded uri; COLOR_0 as
    normalised unsigned bytes is divided by 255, not sRGB-decoded (glTF colours are linear)."""
    g = Gltf()
    write_image(tmp_path / "my tex.png", PIXELS)
    colours = np.array([[255, 0, 0], [0, 128, 0], [0, 0, 51], [255, 255, 255]], np.uint8)
    material = g.material("ext", image={"uri": "my%20tex.png"})
    g.mesh({"TEXCOORD_0": g.accessor(UV, FLOAT, "VEC2"), "COLOR_0": g.accessor(colours, UBYTE, "VEC3", True)},
           material)
    mesh = load_mesh(g.write_gltf(tmp_path / "s.gltf"))
    np.testing.assert_allclose(mesh.vertex_colour.reshape(-1, 3), colours[INDICES] / 255.0, atol=1e-7)
    assert mesh.materials[0].kd == (1.0, 1.0, 1.0)  # the spec's default factor
    assert len(mesh.textures) == 1 and mesh.textures[0].pixels.shape == (2, 2, 4)


def test_missing_image_warns_and_keeps_the_factor_strict_fails(tmp_path, caplog):
    g = Gltf()
    material = g.material("lost", factor=[0.2, 0.4, 0.6, 1.0], image={"uri": "lost.png"})
    g.mesh({"TEXCOORD_0": g.accessor(UV, FLOAT, "VEC2")}, material)
    path = g.write_gltf(tmp_path / "s.gltf")
    with caplog.at_level(logging.WARNING):
        mesh = load_mesh(path)
    assert mesh.textures == () and mesh.materials[0].kd == (0.2, 0.4, 0.6)
    assert any("lost.png" in r.getMessage() and "baseColorFactor" in r.getMessage() for r in caplog.records)
    with pytest.raises(SceneError, match="lost.png"):
        load_mesh(path, strict=True)


def test_a_texture_on_texcoord_1_is_not_read(tmp_path, caplog):
    g = Gltf()
    image = {"bufferView": g.view(_png_bytes(tmp_path)), "mimeType": "image/png"}
    material = g.material("second_set", image=image, tex_coord=1)
    g.mesh({"TEXCOORD_0": g.accessor(UV, FLOAT, "VEC2")}, material)
    with caplog.at_level(logging.WARNING):
        mesh = load_mesh(g.write_glb(tmp_path / "s.glb"))
    assert mesh.textures == () and mesh.uv is not None
    assert any("TEXCOORD_1" in r.getMessage() for r in caplog.records)
