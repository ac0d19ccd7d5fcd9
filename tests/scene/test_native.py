"""The loader's C passes (rayfarm.scene.native) against the numpy passes they copy, bit for
bit: the gather, the float32 zero-area bound, the hashes, the duplicate count's rounds and
the index range, on corners as every reader gives them (a binary PLY's unaligned records
among them); and load_mesh with and without them."""

import shutil
import sys

import numpy as np
import pytest

from rayfarm.scene import area_bound, native, parts
from rayfarm.scene import mesh as mesh_module
from tests.scene.test_area_bound import slivers
from tests.scene.test_mesh_checks import near_the_bound, reference_duplicates


@pytest.fixture
def lib():
    library = native.library()
    if library is None:
        pytest.skip("rayfarm.scene._native is not built here (no C compiler at install); the numpy passes run")
    return library


def test_built_where_there_is_a_compiler():
    """A missing build would pass every other test on the numpy passes, only slower."""
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler here: the optional extension is not built")
    assert native.library() is not None, "rayfarm.scene._native did not build: run pip install -e . and read its log"


def test_the_switch_turns_it_off(monkeypatch):
    monkeypatch.setenv(native.ENV_SWITCH, "0")
    assert native.library() is None


def test_a_library_from_another_build_is_not_called(lib, monkeypatch):
    monkeypatch.setattr(native, "_loaded", [])  # loaded afresh, then forgotten
    monkeypatch.setattr(native, "ABI_VERSION", native.ABI_VERSION + 1)
    with pytest.warns(RuntimeWarning, match="another build of rayfarm"):
        assert native.library() is None


def test_a_library_that_does_not_load_is_not_an_error(monkeypatch):
    """A broken .so: the numpy passes and a warning, not an OSError blamed on a mesh."""
    def broken(path):
        raise OSError(f"{path}: invalid ELF header")

    monkeypatch.setattr(native, "_loaded", [])
    monkeypatch.setattr(native.ctypes, "CDLL", broken)
    if native.importlib.util.find_spec("rayfarm.scene._native") is None:
        pytest.skip("rayfarm.scene._native is not built here")
    with pytest.warns(RuntimeWarning, match="does not load"):
        assert native.library() is None


def test_unaligned_positions_are_read_as_numpy_reads_them(lib):
    positions = np.random.default_rng(1).normal(size=(1000, 3)).astype(np.float32)
    raw = np.frombuffer(b"\0" + positions.tobytes(), np.float32, offset=1).reshape(-1, 3)
    assert not raw.flags.aligned
    np.testing.assert_array_equal(native.position_hashes(lib, raw), mesh_module._position_hashes(positions))


def record_view(corners: np.ndarray) -> np.ndarray:
    """``corners`` as a binary PLY reader holds them: int32 inside 13-byte face records
    (a uchar count first), so 4-byte aligned in no row but every fourth."""
    records = np.zeros(len(corners), dtype=[("n", "u1"), ("v", "<i4", 3)])
    records["n"], records["v"] = 3, corners
    view = np.frombuffer(records.tobytes(), dtype=records.dtype)["v"]
    assert view.strides == (13, 4) and not view.flags.aligned
    return view


def as_read(corners: np.ndarray, how: str) -> np.ndarray:
    if how == "int64":
        return np.ascontiguousarray(corners, dtype=np.int64)
    if how == "int32":
        return np.ascontiguousarray(corners, dtype=np.int32)
    if how == "int32 columns":  # a transposed copy: column-major strides
        return np.asfortranarray(corners, dtype=np.int32)
    return record_view(corners)


def part_of(t: np.ndarray, shuffle_seed=None) -> parts.MeshPart:
    """Each corner of float64 triangles ``t`` its own position (in a shuffled order)."""
    flat = t.reshape(-1, 3)
    order = np.arange(len(flat)) if shuffle_seed is None else np.random.default_rng(shuffle_seed).permutation(len(flat))
    positions = np.empty_like(flat)
    positions[order] = flat
    return parts.MeshPart(positions, order.reshape(-1, 3), np.zeros(len(t), np.int32), [])


def both_passes(part: parts.MeshPart, monkeypatch):
    lo, hi = mesh_module._check_finite("p", part)
    centre = mesh_module._centre(lo, hi)
    positions32 = mesh_module._local_positions(part, centre)
    fast = mesh_module._triangle_pass(part, positions32, lo, hi, centre)
    slow = mesh_module._triangle_pass_numpy(part, positions32, lo, hi, centre)
    return positions32, (lo, hi, centre), fast, slow


CASES = [slivers(6_000, 3, 1, 0, -7), slivers(6_000, 4, 1e-3, 1e5, -11), slivers(3_000, 5, 1e-30, 0, -6),
         slivers(3_000, 6, 1e15, 1e17, -8)]


@pytest.mark.parametrize("how", ["int64", "int32", "int32 columns", "ply records"])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_the_pass_is_the_numpy_pass(lib, how, case, monkeypatch):
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 2048)  # the numpy pass over several chunks
    t = CASES[case]
    part = part_of(t, shuffle_seed=case)
    part = parts.MeshPart(part.positions, as_read(part.corners, how), part.material_index, [])
    _, _, fast, slow = both_passes(part, monkeypatch)
    (local, zero, hashes), (local0, zero0, hashes0) = fast, slow
    assert local.tobytes() == local0.tobytes()
    np.testing.assert_array_equal(zero, zero0)
    np.testing.assert_array_equal(hashes, hashes0)
    assert 50 < zero.sum() < len(t) - 50  # both kinds present: the rule ran on some rows


@pytest.mark.parametrize("scale", [1.0, 1e-19])
def test_the_bound_is_numpys_bound(lib, scale):
    """The C test says "not proved kept" exactly where area_bound.surely_kept does, near the
    bound too (the rows it leaves to the float64 rule are the same); at 1e-19 the bound's
    absolute term (gamma, 2^-140 and up) is most of it."""
    t = np.concatenate([slivers(20_000, 11, scale, 0, -7), slivers(20_000, 12, scale, 3 * scale, -8)])
    part = part_of(t)
    lo, hi = mesh_module._check_finite("p", part)
    centre = mesh_module._centre(lo, hi)
    positions32 = mesh_module._local_positions(part, centre)
    abc = area_bound.bounds(lo, hi, centre)
    local, maybe, _ = native.triangle_pass(lib, positions32, part.corners, abc)
    kept = area_bound.surely_kept(local, abc, area_bound.Scratch(len(local)))
    np.testing.assert_array_equal(maybe, ~kept)
    assert 100 < maybe.sum() < len(t) - 100  # both kinds, at each scale
    _, all_maybe, _ = native.triangle_pass(lib, positions32, part.corners, None)
    assert all_maybe.all()


def test_shared_corners_and_duplicates(lib, monkeypatch):
    """Positions shared by many triangles, repeats in other corner orders: the same
    local corners, hashes and duplicate count as numpy."""
    part = near_the_bound(20_000)
    positions32, _, fast, slow = both_passes(part, monkeypatch)
    assert fast[0].tobytes() == slow[0].tobytes()
    np.testing.assert_array_equal(fast[2], slow[2])
    np.testing.assert_array_equal(fast[1], slow[1])
    kept = fast[0][~fast[1]]
    expected = reference_duplicates(kept)
    assert mesh_module.count_duplicates(kept, fast[2][~fast[1]]) == expected > 1000


def test_an_index_outside_the_positions_is_refused(lib):
    positions = np.zeros((4, 3), np.float32)
    for bad in (4, -1, 2**31 - 1):
        corners = np.array([[0, 1, 2], [1, 2, bad]], np.int32)
        with pytest.raises(ValueError, match="outside the positions"):
            native.triangle_pass(lib, positions, record_view(corners), None)


def positions_cases():
    """Positions as readers hold them (float32, float64, float32 at an odd byte of a file),
    with ties at the extremes, both zeros, infinities and NaN first, inside and last."""
    rng = np.random.default_rng(6)
    base = rng.normal(size=(5000, 3)) * 10.0 ** rng.integers(-3, 4, size=(5000, 1))
    base[[10, 4000], 0] = base[:, 0].max()  # a tie: the first is numpy's
    base[[7, 9], 1] = [0.0, -0.0]
    base[:, 2] = np.abs(base[:, 2])
    base[[3, 33], 2] = [-0.0, 0.0]  # the least z: zeros of both signs
    cases = {}
    for name, dtype in (("float32", np.float32), ("float64", np.float64)):
        cases[name] = base.astype(dtype)
        odd = np.frombuffer(b"\0" + base.astype(dtype).tobytes(), dtype, offset=1).reshape(-1, 3)
        assert not odd.flags.aligned
        cases[name + " unaligned"] = odd
        for where in (0, 2500, 4999):
            bad = base.astype(dtype)
            bad[where, 1], bad[where + 1 if where < 4999 else 0, 2] = np.nan, np.inf
            bad[2, 2] = np.nan if where == 2500 else bad[2, 2]
            cases[f"{name} nan at {where}"] = bad
    return cases


POSITIONS = positions_cases()


@pytest.mark.parametrize("name", sorted(POSITIONS))
def test_column_extremes_are_numpys(lib, name):
    positions = POSITIONS[name]
    columns = [positions[:, k] for k in range(3)]
    expected = [int(np.argmin(c)) for c in columns], [int(np.argmax(c)) for c in columns]
    assert native.column_extremes(lib, positions) == expected
    assert native.column_extremes(lib, positions[:1]) == ([0, 0, 0], [0, 0, 0])


@pytest.mark.parametrize("name", [n for n in sorted(POSITIONS) if "nan" not in n])
@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (0.1, -3.3, 1e7), (1e-30, 2.5, -0.0)])
def test_local_positions_are_numpys(lib, name, centre):
    part = parts.MeshPart(POSITIONS[name], np.zeros((1, 3), np.int64), np.zeros(1, np.int32), [])
    fast = native.local_positions(lib, part.positions, centre)
    assert fast.tobytes() == mesh_module._local_positions_numpy(part, centre).tobytes()
    assert fast.tobytes() == (part.positions.astype(np.float64) - np.asarray(centre)).astype(np.float32).tobytes()


def test_position_layouts_it_does_not_read():
    assert native.position_layout(np.zeros((0, 3), np.float32)) is None
    assert native.position_layout(np.zeros((3, 3), np.float16)) is None
    assert native.position_layout(np.zeros((3, 3), np.int32)) is None
    assert native.position_layout(np.zeros((3, 2), np.float64)) is None
    assert native.position_layout(np.zeros((3, 3), np.float64)) == (24, 8, 1)


def hashes_with_repeats(n, seed):
    rng = np.random.default_rng(seed)
    hashes = rng.integers(0, 2**64 - 1, n, dtype=np.uint64, endpoint=True)
    hashes[rng.integers(0, n, 400)] = hashes[rng.integers(0, n, 400)]
    hashes[:300:3] = hashes[1:301:3] ^ np.uint64(1)  # differ only in the lowest bit
    hashes[1:301:6] ^= np.uint64(1 << 63)  # only in the highest
    hashes[-3:] = hashes[-4]  # one value four times
    return hashes


@pytest.mark.parametrize("n", [1_000, 70_000, 300_000, 1_000_003])
def test_the_rounds_keep_every_repeated_hash(lib, n):
    hashes = hashes_with_repeats(n, n)
    values, counts = np.unique(hashes, return_counts=True)
    left = native.crowded_rounds(lib, hashes, mesh_module.SORT_HASHES_BELOW)
    assert np.isin(values[counts > 1], left).all()
    if n <= mesh_module.SORT_HASHES_BELOW:
        np.testing.assert_array_equal(left, hashes)  # too few for a round: all of them, for the sort
    else:
        assert len(left) <= mesh_module.SORT_HASHES_BELOW  # the rounds thinned the distinct ones
    assert np.isin(left, hashes).all()
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), values[counts > 1])


def test_the_rounds_stop_on_a_mesh_stored_twice(lib):
    """Every hash twice: no round thins them, and every one is left for the sort."""
    once = np.random.default_rng(2).integers(0, 2**63, 200_000, dtype=np.uint64)
    hashes = np.concatenate([once, once[::-1]])
    left = native.crowded_rounds(lib, hashes, mesh_module.SORT_HASHES_BELOW)
    assert np.array_equal(np.sort(left), np.sort(hashes))
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), np.unique(once))


def test_one_crowded_partition(lib):
    """A third of the hashes one value: its partition is far over the size the bitsets
    are made for, and it and the near misses around it are still told apart."""
    hashes = np.random.default_rng(5).integers(0, 2**64 - 1, 600_000, dtype=np.uint64, endpoint=True)
    hashes[::3] = hashes[1]
    hashes[1:3000:3] = hashes[1] + np.arange(1, 1001, dtype=np.uint64)  # the same top bits, all distinct
    values, counts = np.unique(hashes, return_counts=True)
    left = native.crowded_rounds(lib, hashes, mesh_module.SORT_HASHES_BELOW)
    assert np.isin(values[counts > 1], left).all()
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), values[counts > 1])


def test_the_numpy_rounds_are_the_same_set(lib, monkeypatch):
    hashes = hashes_with_repeats(400_000, 9)
    fast = mesh_module._shared_hashes(hashes)
    monkeypatch.setattr(native, "library", lambda: None)
    np.testing.assert_array_equal(mesh_module._shared_hashes(hashes), fast)


@pytest.mark.parametrize("how", ["int64", "int32", "int32 columns", "ply records"])
def test_the_index_range_is_numpys(lib, how):
    corners = np.random.default_rng(4).integers(-5, 2**31 - 1, size=(100_003, 3))
    corners[77_777, 1] = -2**31
    corners[3, 2] = 2**31 - 1
    view = as_read(corners, how)
    assert native.index_range(lib, view) == (-2**31, 2**31 - 1)
    assert native.index_range(lib, view[:1]) == (int(corners[0].min()), int(corners[0].max()))


def test_corner_layouts_it_does_not_read():
    assert native.corner_layout(np.zeros((3, 3), np.uint32)) is None
    assert native.corner_layout(np.zeros((3, 3), np.int16)) is None
    assert native.corner_layout(np.zeros((3, 4), np.int32)) is None
    other = ">i4" if sys.byteorder == "little" else "<i4"
    assert native.corner_layout(np.zeros((3, 3), other)) is None
    assert native.corner_layout(np.zeros((3, 3), np.int32)) == (12, 4, 4)


def write_ply(path, positions, corners):
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(positions)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(corners)}\nproperty list uchar int vertex_indices\nend_header\n")
    records = np.zeros(len(corners), dtype=[("n", "u1"), ("v", "<i4", 3)])
    records["n"], records["v"] = 3, corners
    path.write_bytes(header.encode() + np.ascontiguousarray(positions, "<f4").tobytes() + records.tobytes())


def test_load_mesh_with_and_without_it(lib, tmp_path, monkeypatch):
    """A binary PLY of slivers, repeats and zero-area triangles loads to the same bits."""
    part = near_the_bound(30_000)
    write_ply(tmp_path / "m.ply", part.positions.astype(np.float32), part.corners)
    fast = mesh_module.load_mesh(tmp_path / "m.ply")
    monkeypatch.setenv(native.ENV_SWITCH, "0")
    slow = mesh_module.load_mesh(tmp_path / "m.ply")
    assert fast.local.tobytes() == slow.local.tobytes()
    assert fast.stats == slow.stats and fast.centre == slow.centre
    assert fast.stats.zero_area_dropped > 100 and fast.stats.duplicates > 100
    assert fast.content_hash() == slow.content_hash()
