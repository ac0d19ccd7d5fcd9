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
