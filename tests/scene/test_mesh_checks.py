"""load_mesh's per-triangle passes (chunked, on coordinate rows, hashed) against the
plain numpy formulas they replace, on adversarial triangles: the same bits."""

import json
import struct

import numpy as np
import pytest
import trimesh

from rayfarm import limits
from rayfarm.errors import SceneError
from rayfarm.scene import mesh as mesh_module
from rayfarm.scene import parts
from rayfarm.scene.mesh import (DECIMAL_NOISE_FACTOR, box_centre, count_duplicates, decimal_noise, load_mesh,
                                triangle_areas_x2, zero_area_mask)


def reference_zero_area(source, triangles32):
    """The rule as one numpy expression over (n, 3) columns (the loader's before chunking)."""
    t = np.asarray(source, dtype=np.float64)
    cross = np.abs(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))
    collinear = np.all(cross <= DECIMAL_NOISE_FACTOR * decimal_noise(t), axis=1)
    return collinear | (triangle_areas_x2(triangles32) == 0.0)


def reference_duplicates(triangles):
    """Sort each triangle's corners with lexsort, count distinct 36-byte rows."""
    t = np.ascontiguousarray(triangles, dtype=np.float32)
    order = np.lexsort((t[:, :, 2], t[:, :, 1], t[:, :, 0]), axis=1)
    canon = np.take_along_axis(t, order[:, :, None], axis=1).reshape(len(t), 9) + np.float32(0.0)
    return len(t) - len(np.unique(canon.view(np.dtype((np.void, 36))).ravel()))


def adversarial(n, seed=5):
    """Triangles at scales 1e-30..1e30, far from the origin, decimal-collinear, exactly
    collinear, with repeated corners, rounded to few decimals (so, many duplicates)."""
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(n, 3, 3)) * 10.0 ** rng.integers(-30, 30, size=(n, 1, 1))
    t[::7, 2] = t[::7, 0] + 0.5 * (t[::7, 1] - t[::7, 0])
    t[::11, 1] = t[::11, 0]
    t[::13] += 1e7
    t[::17] = np.round(t[::17], 2)
    t[::19, 2] = t[::19, 0] * (1 + 1e-15)
    t[::23] = np.round(rng.normal(size=t[::23].shape), 1)
    return t


def local32(t):
    return (t - np.asarray(box_centre(t))).astype(np.float32)


def test_zero_area_mask_is_the_formula_bit_for_bit(monkeypatch):
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 1000)  # many chunks, one ragged
    t = adversarial(20_345)
    local = local32(t)
    mask = zero_area_mask(t, local)
    np.testing.assert_array_equal(mask, reference_zero_area(t, local))
    assert 0 < mask.sum() < len(mask)


def test_local_corners_and_centre_are_as_before():
    t = adversarial(5_000)
    flat = t.reshape(-1, 3)
    assert box_centre(t) == tuple(float(c) for c in (flat.min(axis=0) + flat.max(axis=0)) * 0.5)
    part = parts.MeshPart(flat, np.arange(len(flat)).reshape(-1, 3), np.zeros(len(t), np.int32), [])
    assert mesh_module._local_positions(part, box_centre(t))[part.corners].tobytes() == local32(t).tobytes()


@pytest.mark.parametrize("seed", [1, 2])
def test_count_duplicates_is_the_sorted_row_count(seed):
    rng = np.random.default_rng(seed)
    t = local32(adversarial(30_000, seed))
    copies = t[rng.integers(0, len(t), 500)][:, rng.permutation(3)]  # same corners, other order
    zeros = np.zeros((3, 3, 3), np.float32)
    zeros[1, 0, 0] = -0.0  # -0.0 is the same corner as 0.0
    t = np.concatenate([t, copies, zeros])
    assert count_duplicates(t) == reference_duplicates(t) > 500


def test_count_duplicates_survives_hash_collisions(monkeypatch):
    """Every hash equal: each row is then compared exactly, and the count still holds."""
    monkeypatch.setattr(mesh_module, "_triangle_hashes", lambda t: np.zeros(len(t), np.uint64))
    t = local32(adversarial(3_000))
    assert count_duplicates(t) == reference_duplicates(t)
    distinct = np.random.default_rng(0).normal(size=(100, 3, 3)).astype(np.float32)
    assert count_duplicates(distinct) == 0


def test_shared_hashes_are_the_values_that_repeat():
    """The bucket rounds against np.unique's counts: planted repeats, and near misses that
    agree in every bit but the lowest (they share a bucket in every round, then the sort
    tells them apart)."""
    rng = np.random.default_rng(11)
    hashes = rng.integers(0, 2**64 - 1, 300_000, dtype=np.uint64, endpoint=True)
    hashes[rng.integers(0, len(hashes), 400)] = hashes[rng.integers(0, len(hashes), 400)]
    hashes[:300:3] = hashes[1:301:3] ^ np.uint64(1)
    hashes[-3:] = hashes[-4]  # one value four times
    values, counts = np.unique(hashes, return_counts=True)
    assert len(hashes) > 4 * mesh_module.SORT_HASHES_BELOW  # more than one round
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), values[counts > 1])
    assert (counts > 1).sum() > 300


def test_count_duplicates_of_distinct_triangles_is_zero():
    t = np.random.default_rng(3).normal(size=(200_000, 3, 3)).astype(np.float32)
    assert count_duplicates(t) == 0 and count_duplicates(t[:1]) == 0


NON_FINITE = "1 of 2 triangles have a NaN or Inf"  # only the second triangle uses the bad vertex


@pytest.mark.parametrize("value, words", [(np.nan, NON_FINITE), (np.inf, NON_FINITE), (-np.inf, NON_FINITE),
                                          (1e39, "overflows float32")])
@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian"])
def test_non_finite_and_float32_overflow(tmp_path, value, words, encoding):
    """Found from the corner box alone (min and max propagate NaN and Inf)."""
    vertices = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (value, 1, 1)]
    header = (f"ply\nformat {encoding} 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
              "property double z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n").encode()
    if encoding == "ascii":
        body = "".join(f"{x!r} {y} {z}\n" for x, y, z in vertices).encode() + b"3 0 1 2\n3 1 2 3\n"
    else:
        body = b"".join(struct.pack("<3d", *v) for v in vertices) + struct.pack("<B3iB3i", 3, 0, 1, 2, 3, 1, 2, 3)
    (tmp_path / "n.ply").write_bytes(header + body)
    with pytest.raises(SceneError, match=words):
        load_mesh(tmp_path / "n.ply")


def test_the_total_of_several_files_is_checked(tmp_path, monkeypatch):
    one = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 3 2\n"
    for name in ("a.obj", "b.obj"):
        (tmp_path / name).write_text(one)
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 3)
    load_mesh(tmp_path / "a.obj")
    with pytest.raises(SceneError, match="4 triangles is over the 3"):
        load_mesh([tmp_path / "a.obj", tmp_path / "b.obj"])


def _glb(path, triangles: int, instances: int):
    """A GLB of one mesh of ``triangles`` (indexed) instanced by ``instances`` nodes."""
    positions = np.random.default_rng(0).normal(size=(triangles * 3, 3)).astype(np.float32)
    indices = np.arange(triangles * 3, dtype=np.uint32)
    binary = positions.tobytes() + indices.tobytes()
    header = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": list(range(instances))}],
              "nodes": [{"mesh": 0, "translation": [i, 0, 0]} for i in range(instances)],
              "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
              "buffers": [{"byteLength": len(binary)}],
              "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": positions.nbytes},
                              {"buffer": 0, "byteOffset": positions.nbytes, "byteLength": indices.nbytes}],
              "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(positions), "type": "VEC3",
                             "min": positions.min(0).tolist(), "max": positions.max(0).tolist()},
                            {"bufferView": 1, "componentType": 5125, "count": len(indices), "type": "SCALAR"}]}
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    return path


def test_gltf_accessor_counts_are_checked_before_trimesh_reads_the_file(tmp_path, monkeypatch):
    path = _glb(tmp_path / "g.glb", triangles=4, instances=3)
    assert len(load_mesh(path)) == 12
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 11)  # 4 triangles x 3 instances
    monkeypatch.setattr(trimesh, "load", lambda *a, **k: pytest.fail("the buffers were read"))
    with pytest.raises(SceneError, match="12 triangles is over the 11"):
        load_mesh(path)


# --------------------------------------------------------------------------- from positions and corners
# load_mesh works from a reader's positions and corner indices (rayfarm.scene.parts.MeshPart):
# the box of the used positions, float32 per position, the zero-area rule from gathered
# rows with a bound that skips the noise, one hash per position.


def near_the_bound(n, seed=7):
    """Positions in a unit box, and triangles whose cross product is around the noise
    bound of the rule (slivers 1e-20..1e-10 thin), decimal-collinear ones, exactly
    collinear ones, normal ones; every third triangle shares its corners with others."""
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(-1, 1, size=(n, 3))
    d = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-6, 0, size=(n, 1))
    v2 = v0 + rng.uniform(0, 1, size=(n, 1)) * d + rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-20, -9, size=(n, 1))
    v1 = v0 + d
    v1[::5] = np.round(v0[::5] + np.round(d[::5], 3), 3)
    v0[::5], v2[::5] = np.round(v0[::5], 3), np.round(0.5 * (v0[::5] + v1[::5]), 4)  # decimal-collinear
    v2[::7] = v0[::7] + 0.25 * (v1[::7] - v0[::7])
    v2[::11] = rng.uniform(-1, 1, size=v2[::11].shape)  # a real triangle
    positions = np.concatenate([v0, v1, v2, [[50.0, 50.0, 50.0]]])  # the last one no triangle uses
    corners = np.arange(3 * n).reshape(3, n).T.copy()
    corners[::3] = corners[rng.integers(0, n, len(corners[::3]))][:, rng.permutation(3)]
    return parts.MeshPart(positions, corners, np.zeros(n, np.int32), [])


def test_the_box_is_that_of_the_used_positions():
    part = near_the_bound(1000)
    lo, hi = mesh_module._check_finite("p", part)
    flat = part.triangles.reshape(-1, 3)
    assert lo.tolist() == flat.min(axis=0).tolist() and hi.tolist() == flat.max(axis=0).tolist()
    assert hi.max() < 50  # the unused position is not in it


def test_zero_area_from_positions_is_the_formula_bit_for_bit(monkeypatch):
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 1000)
    part = near_the_bound(20_345)
    lo, hi = mesh_module._check_finite("p", part)
    local = np.take(mesh_module._local_positions(part, mesh_module._centre(lo, hi)), part.corners, axis=0)
    assert local.tobytes() == local32(part.triangles).tobytes()  # per position, the same bits
    mask = mesh_module._zero_area_of_part(part, local, max(np.abs(lo).max(), np.abs(hi).max()))
    expected = reference_zero_area(part.triangles, local)
    np.testing.assert_array_equal(mask, expected)
    assert 100 < expected.sum() < len(expected) - 100


@pytest.mark.parametrize("largest", [1e-150, 1e-30, 1.0, 7.5, 1e7, 3.4e38])
def test_the_noise_bound_bounds_the_noise(largest):
    """No triangle with coordinates up to ``largest`` has more noise than the bound,
    corners at +-largest included (where the bound is reached)."""
    rng = np.random.default_rng(1)
    t = rng.uniform(-largest, largest, size=(20_000, 3, 3))
    t[::2] = largest * rng.choice([-1.0, 1.0], size=t[::2].shape)
    noise = DECIMAL_NOISE_FACTOR * decimal_noise(t)
    assert noise.max() <= mesh_module._noise_bound(largest)
    assert noise.max() > 0.99 * mesh_module._noise_bound(largest) or largest < 1e-140  # and it is tight


def test_position_hashes_summed_are_the_triangle_hashes():
    part = near_the_bound(5000)
    positions32 = part.positions.astype(np.float32)
    positions32[::4] = -0.0  # one corner, either sign
    positions32[1::4] = 0.0
    hashes = mesh_module._indexed_hashes(positions32, part.corners)
    np.testing.assert_array_equal(hashes, mesh_module._all_triangle_hashes(np.take(positions32, part.corners, axis=0)))
    triangles = np.take(positions32, part.corners, axis=0)
    assert count_duplicates(triangles, hashes) == reference_duplicates(triangles) > 1000


def test_load_mesh_is_the_float64_numpy_reference(tmp_path):
    """An OBJ of near-bound slivers, decimal-collinear and repeated triangles and an unused
    position, against plain numpy: float64 corners, their box, float32 local corners."""
    part = near_the_bound(3000)
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in part.positions.tolist())
    text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in part.corners.tolist())
    (tmp_path / "m.obj").write_text(text)
    mesh = load_mesh(tmp_path / "m.obj")
    t = part.triangles
    local = local32(t)
    zero = reference_zero_area(t, local)
    assert mesh.centre == box_centre(t)
    assert mesh.local.tobytes() == local[~zero].tobytes()
    assert mesh.stats.to_json() == {"source_triangles": len(t), "zero_area_dropped": int(zero.sum()),
                                    "duplicates": reference_duplicates(local[~zero])}
    assert mesh.stats.zero_area_dropped > 100 and mesh.stats.duplicates > 100


@pytest.mark.parametrize("where", [None, 0, "boundary", "last"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_the_chunked_finite_check_is_numpys(where, bad):
    """mesh._all_finite (a blob's corners, UVs, colours, textures) against np.isfinite, with
    the bad value first, at a chunk's edge, last or nowhere; over several chunks."""
    a = np.random.default_rng(4).normal(size=(3 * mesh_module.CHUNK_TRIANGLES + 5, 3, 3)).astype(np.float32)
    flat = a.reshape(-1)
    at = {None: None, 0: 0, "boundary": 9 * mesh_module.CHUNK_TRIANGLES, "last": len(flat) - 1}[where]
    if at is not None:
        flat[at] = bad
    assert mesh_module._all_finite(a) == bool(np.isfinite(a).all()) == (at is None)
    assert mesh_module._all_finite(np.zeros((0, 3, 3), np.float32))
