"""The mesh blob: lossless round trip, hash verified on load, content hash sensitivity."""

import dataclasses

import numpy as np
import pytest

from rayfarm import blob
from rayfarm.errors import CacheIntegrityError
from rayfarm.scene.materials import Material
from rayfarm.scene.mesh import Mesh, load_mesh
from tests.conftest import EXAMPLES


@pytest.fixture(scope="module")
def box():
    return load_mesh(EXAMPLES / "cornell-box/CornellBox-Original.obj")


def test_round_trip_is_exact(box):
    back = Mesh.from_blob(box.to_blob())
    np.testing.assert_array_equal(back.triangles, box.triangles)
    np.testing.assert_array_equal(back.material_index, box.material_index)
    assert back.triangles.dtype == np.float32 and back.material_index.dtype == np.int32
    assert back.materials == box.materials
    assert back.stats == box.stats
    assert back.content_hash() == box.content_hash()


def test_blob_is_not_pickle(box):
    data = box.to_blob()
    assert data.startswith(blob.MAGIC)
    assert b"\x80\x04" not in data[:64] and b"rayfarm-mesh" in data


@pytest.mark.parametrize("position", [0, 20, 45, 100, -1, -500])
def test_flipped_byte_is_detected(box, position):
    data = bytearray(box.to_blob())
    data[position] ^= 0x40
    with pytest.raises(CacheIntegrityError):
        Mesh.from_blob(bytes(data))


@pytest.mark.parametrize("keep", [0, 10, blob.PREFIX_BYTES - 1, blob.PREFIX_BYTES, 200, -1])
def test_truncation_is_detected(box, keep):
    data = box.to_blob()
    with pytest.raises(CacheIntegrityError):
        Mesh.from_blob(data[:keep])


def test_content_hash_changes_with_geometry_material_and_kd(box):
    h = box.content_hash()
    moved = box.local.copy()
    moved[3, 1, 2] = np.nextafter(moved[3, 1, 2], np.float32(9))
    assert dataclasses.replace(box, local=moved).content_hash() != h
    shifted = (box.centre[0] + 1.0, box.centre[1], box.centre[2])
    assert dataclasses.replace(box, centre=shifted).content_hash() != h
    remapped = box.material_index.copy()
    remapped[0] = (remapped[0] + 1) % len(box.materials)
    assert dataclasses.replace(box, material_index=remapped).content_hash() != h
    recoloured = [Material(m.name, (0.5, 0.5, 0.5), m.texture) for m in box.materials]
    assert dataclasses.replace(box, materials=recoloured).content_hash() != h
    assert load_mesh(EXAMPLES / "cornell-box/CornellBox-Original.obj").content_hash() == h


# ---------------------------------------------------------- UVs, colours and textures


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    """A PLY with UVs, 8-bit colours and a TextureFile: every optional field present."""
    from tests.scene._assets import BLENDER_PLY, write_image

    folder = tmp_path_factory.mktemp("textured")
    rng = np.random.default_rng(4)
    write_image(folder / "t.png", rng.integers(0, 256, size=(5, 3, 4), dtype=np.uint8))
    (folder / "b.ply").write_text(BLENDER_PLY.replace("comment Created", "comment TextureFile t.png\ncomment C"))
    mesh = load_mesh(folder / "b.ply", strict=True)
    assert mesh.uv is not None and mesh.vertex_colour is not None and len(mesh.textures) == 1
    return mesh


def test_textured_round_trip_is_bit_exact(textured):
    back = Mesh.from_blob(textured.to_blob())
    for name in ("local", "uv", "vertex_colour"):
        ours, theirs = getattr(textured, name), getattr(back, name)
        assert theirs.dtype == ours.dtype == np.float32
        assert theirs.tobytes() == ours.tobytes()
    assert len(back.textures) == 1
    t, u = textured.textures[0], back.textures[0]
    assert (u.name, u.hash, u.pixels.dtype, u.pixels.tobytes()) == (t.name, t.hash, t.pixels.dtype, t.pixels.tobytes())
    assert back.materials == textured.materials and back.materials[0].texture_index == 0
    np.testing.assert_array_equal(back.texture_index, textured.texture_index)
    assert back.content_hash() == textured.content_hash()


def _texture_offset(mesh, data: bytes) -> int:
    offset = data.find(mesh.textures[0].pixels.tobytes())
    assert offset > 0
    return offset


def test_a_flipped_texture_byte_fails_the_digest(textured):
    data = bytearray(textured.to_blob())
    data[_texture_offset(textured, bytes(data)) + 17] ^= 0x01
    with pytest.raises(CacheIntegrityError, match="digest"):
        Mesh.from_blob(bytes(data))


def test_a_forged_texture_fails_its_own_hash(textured):
    """Past the blob digest (re-hashed after the change): the pixels no longer hash to the
    hash they travel with, which is what the content hash and device caches key on."""
    data = bytearray(textured.to_blob())
    data[_texture_offset(textured, bytes(data)) + 17] ^= 0x01
    start = len(blob.MAGIC) + blob.DIGEST_BYTES
    data[len(blob.MAGIC):start] = blob.digest(bytes(data[start:]))
    with pytest.raises(CacheIntegrityError, match="do not hash"):
        Mesh.from_blob(bytes(data))


def test_content_hash_covers_uvs_colours_and_textures(textured):
    h = textured.content_hash()
    uv = textured.uv.copy()
    uv[1, 2, 0] = np.nextafter(uv[1, 2, 0], np.float32(2))
    assert dataclasses.replace(textured, uv=uv).content_hash() != h
    assert dataclasses.replace(textured, vertex_colour=textured.vertex_colour * 0.5).content_hash() != h
    from rayfarm.scene.textures import Texture

    pixels = textured.textures[0].pixels.copy()
    pixels[0, 0, 0] += 0.25
    retextured = (Texture.from_pixels("t.png", pixels),)
    assert dataclasses.replace(textured, textures=retextured).content_hash() != h
    untextured = [dataclasses.replace(m, texture_index=-1) for m in textured.materials]
    assert dataclasses.replace(textured, materials=untextured).content_hash() != h
    assert dataclasses.replace(textured, uv=None, vertex_colour=None, textures=(), materials=untextured
                               ).content_hash() != h


def test_untextured_blob_has_none_of_the_new_keys(box):
    meta, arrays = blob.unpack(box.to_blob(), "rayfarm-mesh")
    assert set(arrays) == {"local", "material_index"} and "textures" not in meta
    assert all("texture_index" not in m for m in meta["materials"])


def test_a_blob_from_before_textures_still_reads(box):
    """The header an older rayfarm wrote (no uv, vertex_colour, textures, texture_index)."""
    meta = {"materials": [{"name": m.name, "kd": list(m.kd), "texture": m.texture} for m in box.materials],
            "stats": box.stats.to_json(), "sources": list(box.sources), "content_hash": box.content_hash(),
            "centre": list(box.centre)}
    old = blob.pack("rayfarm-mesh", meta, {"local": box.local, "material_index": box.material_index})
    back = Mesh.from_blob(old)
    assert back.uv is None and back.vertex_colour is None and back.textures == ()
    assert back.content_hash() == box.content_hash()


@pytest.mark.parametrize("change, words", [
    (lambda meta, arrays: arrays.update(uv=arrays["uv"][:1]), "uv is"),
    (lambda meta, arrays: arrays.update(vertex_colour=np.full(arrays["vertex_colour"].shape, np.nan, np.float32)),
     "vertex_colour holds NaN"),
    (lambda meta, arrays: arrays.update(texture0=arrays["texture0"].astype(np.float64)), "texture 0 is"),
    (lambda meta, arrays: meta["materials"][0].update(texture_index=3), "texture_index"),
    (lambda meta, arrays: meta["materials"][0].update(texture_index=True), "malformed"),
    (lambda meta, arrays: meta.pop("textures"), "texture_index"),
])
def test_forged_attribute_fields_are_refused(textured, change, words):
    meta, arrays = blob.unpack(textured.to_blob(), "rayfarm-mesh")
    meta, arrays = dict(meta), {k: np.array(v) for k, v in arrays.items()}
    change(meta, arrays)
    with pytest.raises(CacheIntegrityError, match=words):
        Mesh.from_blob(blob.pack("rayfarm-mesh", meta, arrays))


def test_textures_reach_a_worker_through_redis(textured, redis_url):
    """What submit stores and a worker reads: no shared filesystem, the texture is in Redis."""
    from rayfarm import queue as q
    from rayfarm.redisconn import connect

    farm = q.FarmQueue(connect(redis_url))
    back = Mesh.from_blob(farm.get_scene(farm.put_scene(textured.to_blob())))
    assert back.textures[0].pixels.tobytes() == textured.textures[0].pixels.tobytes()
    assert back.uv.tobytes() == textured.uv.tobytes() and back.content_hash() == textured.content_hash()
