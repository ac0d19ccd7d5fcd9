"""load_mesh's fast paths against the plain numpy they replace: the box of the used
positions without finding them, float32 positions and unaligned int32 corners read in
place from a binary PLY, local positions from flat rows, and the duplicate count's
uint8 bucket rounds (a bucket of 256 or more wraps) and row lookup."""

import struct

import numpy as np
import pytest

from rayfarm.errors import SceneError
from rayfarm.scene import mesh as mesh_module
from rayfarm.scene import parts, ply
from rayfarm.scene.mesh import count_duplicates, load_mesh
from tests.scene.test_mesh_checks import near_the_bound, reference_duplicates


def reference_box(part):
    """The box of the positions some triangle uses, as the loader had it."""
    used = np.zeros(len(part.positions), dtype=bool)
    used[np.asarray(part.corners, dtype=np.int64)] = True
    return mesh_module.corner_box(part.positions if used.all() else part.positions[used])


def box_cases():
    """``(name, positions, corners, found without the scatter)``: parts whose used box is
    and is not the box of all positions: unused extremes, an unused NaN, 0.0 and -0.0 at
    a side (used and not), extremes used only by the last triangle, float32 positions."""
    rng = np.random.default_rng(3)
    base = rng.uniform(-1, 1, (3000, 3))
    corners = rng.integers(0, 3000, (5000, 3))
    every = np.concatenate([corners, np.arange(3000).reshape(-1, 3)])
    yield "all used", base, every, True
    far = np.concatenate([base, [[5.0, -5.0, 5.0]]])
    yield "unused extreme", far, corners, False
    yield "unused NaN", np.concatenate([base, [[np.nan, 0.0, 0.0]]]), corners, False
    yield "unused inf", np.concatenate([base, [[0.0, np.inf, 0.0]]]), corners, False
    zeros = np.abs(base)
    zeros[:10, 1] = 0.0
    zeros[10:20, 1] = -0.0
    yield "mixed zeros used", zeros, every, False
    yield "mixed zeros, -0.0 unused", zeros, np.concatenate([corners[(corners >= 20).all(axis=1)], [[0, 1, 2]]]), False
    one_sign = np.abs(base)
    one_sign[:10, 1] = -0.0
    yield "-0.0 only, all used", one_sign, every, True
    yield "-0.0 only, some unused", one_sign, np.concatenate([corners[(corners >= 5).all(axis=1)], [[6, 7, 8]]]), False
    order = np.argsort(base[:, 2])
    last = np.concatenate([corners[(corners != order[-1]).all(axis=1) & (corners != order[0]).all(axis=1)],
                           [[order[-1], order[0], 5]]])
    yield "extremes in the last triangle", base, last, True
    yield "duplicated extreme, first unused", np.concatenate([[far[-1]], far]), corners + 1, False
    yield "float32", base.astype(np.float32), every, True


@pytest.mark.parametrize("name, positions, corners, fast", list(box_cases()), ids=[c[0] for c in box_cases()])
def test_the_used_box_is_the_used_positions_box(name, positions, corners, fast, monkeypatch):
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 700)  # the search crosses chunks
    scattered = []
    used_positions = mesh_module._used_positions
    monkeypatch.setattr(mesh_module, "_used_positions", lambda p: scattered.append(1) or used_positions(p))
    part = parts.MeshPart(positions, corners, np.zeros(len(corners), np.int32), [])
    lo, hi = mesh_module._used_box(part)
    ref_lo, ref_hi = reference_box(part)
    assert lo.tobytes() == ref_lo.tobytes() and hi.tobytes() == ref_hi.tobytes()
    assert not scattered == fast


def test_all_used_finds_indices_anywhere(monkeypatch):
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 10)
    corners = np.arange(300).reshape(-1, 3)[::-1].copy()  # the reverse of where it looks first
    assert mesh_module._all_used(corners, {0, 299, 150}, 300)
    assert not mesh_module._all_used(corners, {0, 300}, 301)


def binary_ply(path, positions, faces, vertex="f", endian="<", index="i", extra=False):
    """A binary PLY of ``positions`` (float or double, optional uchar colour after xyz)
    and triangles of int/uint indices."""
    names = {"f": "float", "d": "double", "i": "int", "I": "uint"}
    props = "".join(f"property {names[vertex]} {c}\n" for c in "xyz")
    props += "property uchar red\nproperty uchar green\nproperty uchar blue\n" if extra else ""
    header = (f"ply\nformat {'binary_little_endian' if endian == '<' else 'binary_big_endian'} 1.0\n"
              f"element vertex {len(positions)}\n{props}element face {len(faces)}\n"
              f"property list uchar {names[index]} vertex_indices\nend_header\n")
    vertex_dtype = [(c, endian + vertex) for c in "xyz"] + ([(c, "u1") for c in "rgb"] if extra else [])
    records = np.zeros(len(positions), vertex_dtype)
    for k, c in enumerate("xyz"):
        records[c] = positions[:, k]
    face_records = np.empty(len(faces), [("n", "u1"), ("v", endian + index, 3)])
    face_records["n"], face_records["v"] = 3, faces
    path.write_bytes(header.encode() + records.tobytes() + face_records.tobytes())
    return path


def test_float_ply_positions_are_read_in_place_and_load_as_double_ones(tmp_path):
    """float x, y, z alone: the positions are the file's records; with a colour after
    them, a float32 copy; doubles stay float64. All three give the same mesh."""
    part = near_the_bound(3000)
    positions = part.positions.astype(np.float32).astype(np.float64)
    plain = ply.read_binary(binary_ply(tmp_path / "f.ply", positions, part.corners),
                            ply.read_header(tmp_path / "f.ply"))
    assert plain.positions.dtype == np.float32 and not plain.positions.flags.owndata
    assert plain.corners.dtype == np.int32 and not plain.corners.flags.c_contiguous  # the records' view
    coloured = ply.read_binary(binary_ply(tmp_path / "c.ply", positions, part.corners, extra=True),
                               ply.read_header(tmp_path / "c.ply"))
    assert coloured.positions.dtype == np.float32 and coloured.positions.flags.owndata
    assert ply.read_binary(binary_ply(tmp_path / "b.ply", positions, part.corners, endian=">"),
                           ply.read_header(tmp_path / "b.ply")).positions.dtype == np.float32
    binary_ply(tmp_path / "d.ply", positions, part.corners, vertex="d")
    meshes = [load_mesh(tmp_path / name) for name in ("f.ply", "c.ply", "b.ply", "d.ply")]
    for mesh in meshes[1:]:
        assert mesh.local.tobytes() == meshes[0].local.tobytes() and mesh.centre == meshes[0].centre
        assert mesh.stats == meshes[0].stats
    assert meshes[0].stats.zero_area_dropped > 100 and meshes[0].stats.duplicates > 100


def test_index_rows_of_the_records_view(tmp_path):
    part = near_the_bound(1000)
    path = binary_ply(tmp_path / "f.ply", part.positions, part.corners)
    corners = ply.read_binary(path, ply.read_header(path)).corners
    for rows in (slice(0, 1000), slice(3, 700), slice(999, 2000)):
        got = parts.index_rows(corners, rows)
        assert got.dtype == np.intp and got.tolist() == part.corners[rows].tolist()
    contiguous = np.arange(30, dtype=np.int64).reshape(-1, 3)
    assert np.shares_memory(parts.index_rows(contiguous, slice(0, 5)), contiguous)  # not copied


@pytest.mark.parametrize("bad, words", [(-1, "(-1..8 for 9 vertices)"), (9, "(0..9 for 9 vertices)"),
                                        (2**31 - 1, f"(0..{2**31 - 1} for 9 vertices)")])
def test_face_index_range_over_chunks(tmp_path, monkeypatch, bad, words):
    positions = np.random.default_rng(0).normal(size=(9, 3))
    faces = np.tile(np.arange(9).reshape(3, 3), (70_000, 1))  # more than one chunk of 65536
    faces[-1, 1] = bad
    with pytest.raises(SceneError, match=words.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        load_mesh(binary_ply(tmp_path / "r.ply", positions, faces))


def test_all_negative_indices_name_their_range(tmp_path):
    path = binary_ply(tmp_path / "n.ply", np.eye(3), [[-3, -2, -1]])
    with pytest.raises(SceneError, match=r"\(-3\.\.-1 for 3 vertices\)"):
        load_mesh(path)


def test_local_positions_from_flat_rows_are_the_broadcast_subtraction(monkeypatch):
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 1000)
    rng = np.random.default_rng(2)
    for positions in (rng.normal(size=(7001, 3)) * 10.0 ** rng.integers(-30, 30, (7001, 1)),
                      (rng.normal(size=(7001, 3)) * 1e3 + 1e5).astype(np.float32)):
        part = parts.MeshPart(positions, np.zeros((1, 3), np.int64), np.zeros(1, np.int32), [])
        centre = (0.1, -3e4, 7.25e-3)
        expected = np.empty(positions.shape, np.float32)
        np.subtract(positions, np.asarray(centre), out=expected, casting="same_kind")
        assert mesh_module._local_positions(part, centre).tobytes() == expected.tobytes()


def test_a_bucket_of_more_than_255_hashes_is_counted(monkeypatch):
    """300 copies of one hash (and 256, 257: uint8 counts wrap to 0 and 1) among 200K
    distinct ones: the total gives the wrap away and np.bincount counts instead."""
    rng = np.random.default_rng(5)
    hashes = rng.integers(0, 2**64 - 1, 200_000, dtype=np.uint64, endpoint=True)
    hashes[:300] = hashes[300]
    hashes[1000:1256] = hashes[1256 + 5]
    hashes[5000:5257] = hashes[9999]
    values, counts = np.unique(hashes, return_counts=True)
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), values[counts > 1])


@pytest.mark.parametrize("distinct", [1, 1000, 100_000])
def test_rounds_end_when_the_hashes_are_mostly_repeats(distinct):
    """200K hashes of ``distinct`` values: the rounds stop thinning (every hash is
    repeated) and the sort finishes; the same values as np.unique."""
    rng = np.random.default_rng(distinct)
    values = rng.integers(0, 2**64 - 1, distinct, dtype=np.uint64, endpoint=True)
    hashes = values[rng.integers(0, distinct, 200_000)]
    unique, counts = np.unique(hashes, return_counts=True)
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), unique[counts > 1])


def test_many_copies_of_one_triangle_are_counted():
    t = np.random.default_rng(8).normal(size=(100_000, 3, 3)).astype(np.float32)
    t[:600] = t[600][[2, 0, 1]]  # 600 copies of one, corners turned
    assert count_duplicates(t) == reference_duplicates(t) == 600


def test_a_mesh_of_one_triangle_repeated():
    t = np.tile(np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32), (100_000, 1, 1))
    t[1::2] = t[1::2][:, [1, 2, 0]]
    assert count_duplicates(t) == 99_999


def test_rows_with_is_a_search_of_every_hash():
    rng = np.random.default_rng(9)
    hashes = rng.integers(0, 2**64 - 1, 300_000, dtype=np.uint64, endpoint=True)
    shared = np.unique(np.concatenate([hashes[rng.integers(0, len(hashes), 50)],
                                       rng.integers(0, 2**64 - 1, 50, dtype=np.uint64, endpoint=True)]))
    expected = np.flatnonzero(np.isin(hashes, shared))
    np.testing.assert_array_equal(mesh_module._rows_with(hashes, shared), expected)


def test_ply_with_unaligned_corners_loads_as_the_obj(tmp_path):
    """The same triangles as an OBJ and as a binary PLY of doubles: the same mesh (the PLY
    reads its int32 corners in place)."""
    part = near_the_bound(2000)
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in part.positions.tolist())
    text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in part.corners.tolist())
    (tmp_path / "m.obj").write_text(text)
    a = load_mesh(tmp_path / "m.obj")
    b = load_mesh(binary_ply(tmp_path / "m.ply", part.positions, part.corners, vertex="d"))
    assert a.local.tobytes() == b.local.tobytes() and a.stats == b.stats and a.centre == b.centre


def test_struct_written_ply_of_one_triangle(tmp_path):
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
              "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<B3i", 3, 0, 1, 2)
    (tmp_path / "t.ply").write_bytes(header.encode() + body)
    mesh = load_mesh(tmp_path / "t.ply")
    np.testing.assert_array_equal(mesh.triangles, [[[0, 0, 0], [1, 0, 0], [0, 1, 0]]])
