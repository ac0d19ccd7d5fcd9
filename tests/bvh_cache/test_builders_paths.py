"""The builders' fast paths, each against what it stands in for.

* the small-range path (binned ranges of at most ``SMALL_RANGE`` triangles, built in
  private memory) and the two-triangle rule, at the sizes around their thresholds;
* the device's references (``make_refs``: the boxes of ``sah.triangle_boxes``, bit
  for bit, signed zeros included) and its radix sort (numpy's stable argsort of the
  centroids, on every axis);
* node boxes with signed zeros: a corner where -0.0 and 0.0 tie gets the bits the
  fold over the node's order gives, as before the fast paths existed;
* the wave schedule's cutoff;
* binned's split ties: evenly spaced equal triangles, where many planes cost the
  same and the tie-break (distance from the middle, then the first plane) decides;
* the kernels' scalar arguments, declared as ints from the program's argument info;
* binned's top rounds (a range split by one work-item per chunk of it), against the
  reference and against the same build with no top rounds, on ranges cut into many
  chunks, with ties, signed zeros and coincident centroids.
"""

import numpy as np
import pytest

from rayfarm.bvh_cache import builders
from rayfarm.bvh_cache.builders import SMALL_RANGE, build_bvh
from rayfarm.bvh_cache.reference import reference_build
from rayfarm.bvh_cache.sah import box_centroids, triangle_boxes
from rayfarm.errors import DeviceError
from tests.bvh_cache.bvh_checks import check_structure, identical_centroid_triangles, random_soup

SIZES = sorted({2, 3, 4, 5, SMALL_RANGE - 1, SMALL_RANGE, SMALL_RANGE + 1, 2 * SMALL_RANGE + 1, 100})


def signed_zero_soup(n, seed):
    """A random soup where ~30% of the coordinates are 0.0 or -0.0 (half each)."""
    rng = np.random.default_rng(seed)
    tris = random_soup(n, seed)
    zero = rng.random(tris.shape) < 0.3
    tris[zero] = np.where(rng.random(zero.sum()) < 0.5, -0.0, 0.0).astype(np.float32)
    return tris


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("builder", ["sweep", "median", "binned"])
def test_sizes_around_the_small_range_build_the_reference_tree(builder, n):
    for seed in range(3):
        tris = random_soup(n, 100 * n + seed)
        bvh = build_bvh(tris, builder)
        nodes, order = reference_build(tris, builder)
        assert np.array_equal(bvh.tri_order, order), (builder, n, seed)
        assert np.array_equal(bvh.nodes, nodes), (builder, n, seed)


@pytest.mark.parametrize("bins", [2, 4, 32, 256])
@pytest.mark.parametrize("n", SIZES)
def test_small_range_path_matches_reference_for_every_bins(bins, n):
    tris = random_soup(n, 7 * n + bins, spread=0.2)
    bvh = build_bvh(tris, "binned", bins=bins)
    nodes, order = reference_build(tris, "binned", bins=bins)
    assert np.array_equal(bvh.tri_order, order)
    assert np.array_equal(bvh.nodes, nodes)


@pytest.mark.parametrize("builder", ["sweep", "median", "binned"])
def test_pairs_with_ties_on_some_axes(builder):
    """Two triangles whose centroids tie on x, or on x and y, or everywhere."""
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 1]], np.float32)
    for shift in ([0, 0, 2], [0, 3, 0], [0, 3, 2], [0, 0, 0], [-2, 0, 0]):
        tris = np.stack([base + np.float32(shift), base])
        bvh = build_bvh(tris, builder)
        check_structure(bvh.nodes, bvh.tri_order, tris)
        if shift != [0, 0, 0]:  # coincident centroids: binned keeps its own order
            nodes, order = reference_build(tris, builder)
            assert np.array_equal(bvh.tri_order, order), (builder, shift)
            assert np.array_equal(bvh.nodes, nodes), (builder, shift)


def _device_refs(tris):
    """(context, reference buffer) for triangles, as the build makes them."""
    import pyopencl as cl

    from rayfarm.kernels.device import get_queue

    device, program = builders._program(builders.DEFAULT_BINS)
    queue = get_queue(device)
    ctx = (queue, program, cl.mem_flags)
    return ctx, builders._refs_from_triangles(ctx, np.ascontiguousarray(tris, np.float32))


def _read(ctx, buf, count):
    import pyopencl as cl

    out = np.empty(count, dtype=builders.REF_DTYPE)
    cl.enqueue_copy(ctx[0], out, buf)
    ctx[0].finish()
    return out


def test_device_references_are_the_triangle_boxes_bit_for_bit():
    tris = signed_zero_soup(3000, 1)
    ctx, refs = _device_refs(tris)
    got = _read(ctx, refs, len(tris))
    lo, hi = triangle_boxes(tris)
    assert np.array_equal(got["lo"].view(np.uint32), lo.view(np.uint32))
    assert np.array_equal(got["hi"].view(np.uint32), hi.view(np.uint32))
    assert np.array_equal(got["tri"], np.arange(len(tris)))


def test_radix_sort_is_numpys_stable_argsort_on_every_axis():
    rng = np.random.default_rng(3)
    n = 5000
    tris = signed_zero_soup(n, 2)
    tris[:1000] *= np.float32(-1e4)  # negative and large centroids
    tris[1000:2000] = tris[2000:3000]  # duplicated centroids: ties by index
    tris[3000:3100] = rng.integers(-2, 3, (100, 3, 3)).astype(np.float32)  # exact ties, zeros
    ctx, refs = _device_refs(tris)
    sorted_buf = builders._sorted_refs(ctx, refs, n)
    got = _read(ctx, sorted_buf, 3 * n)["tri"].reshape(3, n)
    cents = box_centroids(*triangle_boxes(tris))
    for axis in range(3):
        assert np.array_equal(got[axis], np.argsort(cents[:, axis], kind="stable")), axis


def _fold_box(lo, hi):
    """box_grow folded left to right: numpy's minimum/maximum take the second on ties."""
    return np.minimum.accumulate(lo, axis=0)[-1], np.maximum.accumulate(hi, axis=0)[-1]


@pytest.mark.parametrize("builder", ["sweep", "median"])
def test_signed_zero_corners_are_the_fold_over_axis_0_order(builder):
    """A sorted build's node box is box_grow folded over axis 0's (centroid, index)
    order of its triangles: the exact bits, -0.0 against 0.0 included."""
    tris = signed_zero_soup(400, 4)
    bvh = build_bvh(tris, builder)
    lo, hi = triangle_boxes(tris)
    c0 = box_centroids(lo, hi)[:, 0]
    count = bvh.nodes["node_count"].astype(np.int64)
    leaf_of_node = np.cumsum(count == 1) - (count == 1)  # leaves before each node
    for i in np.flatnonzero(count > 1):
        members = bvh.tri_order[leaf_of_node[i] : leaf_of_node[i] + (count[i] + 1) // 2]
        members = members[np.lexsort((members, c0[members]))]
        blo, bhi = _fold_box(lo[members], hi[members])
        assert np.array_equal(bvh.nodes["bmin"][i].view(np.uint32), blo.view(np.uint32)), i
        assert np.array_equal(bvh.nodes["bmax"][i].view(np.uint32), bhi.view(np.uint32)), i


@pytest.mark.parametrize("builder", ["sweep", "median", "binned"])
def test_signed_zero_soups_build_the_reference_tree(builder):
    for n in (50, 3000):
        tris = signed_zero_soup(n, n)
        bvh = build_bvh(tris, builder)
        nodes, order = reference_build(tris, builder)
        assert np.array_equal(bvh.tri_order, order)
        assert np.array_equal(bvh.nodes, nodes)
        again = build_bvh(tris, builder)
        assert bvh.nodes.tobytes() == again.nodes.tobytes()


def test_wave_cutoff_builds_to_the_end_only_when_balanced():
    tasks = np.array([[0, 100, 0, 0], [100, 200, 0, 0], [200, 300, 0, 0], [300, 400, 0, 0]], np.int32)
    assert builders._wave_cutoff(tasks, 2048, cores=2) == 0  # 100 * 4 <= 400
    lopsided = np.array([[0, 1000, 0, 0], [1000, 1100, 0, 0]], np.int32)
    assert builders._wave_cutoff(lopsided, 2048, cores=2) == 2048
    assert builders._wave_cutoff(tasks[:1], 2048, cores=2) == 2048  # one task: keep splitting


def evenly_spaced_triangles(n, grid):
    """n equal triangles at unit steps along x, or on a square grid in x and y."""
    base = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0.5]], np.float32)
    k = np.arange(n)
    side = int(np.ceil(np.sqrt(n))) if grid else n
    steps = np.stack([k % side, k // side, np.zeros_like(k)], axis=1)
    return (base[None] + steps[:, None, :]).astype(np.float32)


@pytest.mark.parametrize("bins", [2, 7, 32])
@pytest.mark.parametrize("n", [17, 33, 100, 257, 1000])
def test_evenly_spaced_ties_take_the_reference_plane(bins, n):
    """Mirror-image planes cost the same and lie as far from the middle: the
    smaller one wins, on the sweeps over bins and over small ranges alike."""
    for grid in (False, True):
        tris = evenly_spaced_triangles(n, grid)
        bvh = build_bvh(tris, "binned", bins=bins)
        nodes, order = reference_build(tris, "binned", bins=bins)
        assert np.array_equal(bvh.tri_order, order), grid
        assert np.array_equal(bvh.nodes, nodes), grid


def test_scalar_arguments_are_declared_ints_and_nothing_else():
    import pyopencl as cl

    from rayfarm.kernels.device import build_program

    device, program = builders._program(builders.DEFAULT_BINS)
    kernel = builders._kernel(program, "build_binned")
    scalars = [i for i in range(kernel.num_args) if builders._arg_dtype(kernel, i) is not None]
    assert scalars == [7, 8, 10]  # n_tris, cutoff, n_tasks
    source = "__kernel void probe(__global int *out, float x) { out[0] = (int)x; }"
    probe = cl.Kernel(build_program(device, source, options=("-cl-kernel-arg-info",)), "probe")
    assert builders._arg_dtype(probe, 0) is None
    with pytest.raises(DeviceError, match="float, not an int"):
        builders._arg_dtype(probe, 1)


# ------------------------------------------------------------- binned's top rounds


@pytest.fixture
def top_everywhere(monkeypatch):
    """binned splits every range of 8 or more triangles in top rounds, in chunks of
    16 or more: on a few thousand triangles that is many rounds, ranges of up to 64
    chunks, chunks with nothing to move and chunks that hold the split."""
    monkeypatch.setattr(builders, "TOP_MIN", 8)
    monkeypatch.setattr(builders, "TOP_SPLIT", 1 << 20)
    monkeypatch.setattr(builders, "TOP_CHUNK", 16)


@pytest.fixture
def top_rounds(monkeypatch):
    """The number of top rounds each build ran, in a list (one entry a build)."""
    counts = []
    split, top = builders._TopRounds.split, builders._split_top

    def counting_split(self, *args):
        counts[-1] += 1
        return split(self, *args)

    def counting_top(*args):
        counts.append(0)
        return top(*args)

    monkeypatch.setattr(builders._TopRounds, "split", counting_split)
    monkeypatch.setattr(builders, "_split_top", counting_top)
    return counts


def _no_top_rounds(tris, bins=builders.DEFAULT_BINS):
    """The binned tree built by the waves alone, as before the top rounds."""
    saved = builders.TOP_MIN
    builders.TOP_MIN = 1 << 30
    try:
        return build_bvh(tris, "binned", bins=bins)
    finally:
        builders.TOP_MIN = saved


def _grid_mesh(n_side, seed):
    """A jittered height field (2 n_side^2 triangles) in row order: coherent, with
    many equal coordinates, like a scanned or modelled mesh."""
    rng = np.random.default_rng(seed)
    x, z = np.meshgrid(np.arange(n_side + 1, dtype=np.float32), np.arange(n_side + 1, dtype=np.float32))
    y = np.round(rng.random(x.shape) * 4).astype(np.float32)
    v = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    i = (np.arange(n_side)[:, None] * (n_side + 1) + np.arange(n_side)[None, :]).ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + n_side + 2], 1), np.stack([i, i + n_side + 2, i + n_side + 1], 1)])
    return v[faces]


@pytest.mark.parametrize("bins", [2, 7, 32, 256])
def test_top_rounds_build_the_reference_tree(top_everywhere, top_rounds, bins):
    for name, tris in {"soup": random_soup(2500, bins), "signed zeros": signed_zero_soup(2500, bins + 1)}.items():
        bvh = build_bvh(tris, "binned", bins=bins)
        assert top_rounds[-1] >= 8, name  # split by top rounds down to ranges of 8
        nodes, order = reference_build(tris, "binned", bins=bins)
        assert np.array_equal(bvh.tri_order, order), name
        assert np.array_equal(bvh.nodes, nodes), name


@pytest.mark.parametrize("bins", [2, 32])
def test_top_rounds_build_the_waves_tree_on_ties(top_everywhere, top_rounds, bins):
    """Meshes with coincident centroids, whose leaf order the reference does not
    model (binned keeps its swap order): the same tree as the waves alone build."""
    cases = {
        "grid": _grid_mesh(30, bins),
        "half coincident": np.concatenate([identical_centroid_triangles(1200, bins), random_soup(1300, bins)]),
    }
    for name, tris in cases.items():
        bvh = build_bvh(tris, "binned", bins=bins)
        assert top_rounds[-1] >= 8, name
        serial = _no_top_rounds(tris, bins)
        assert np.array_equal(bvh.tri_order, serial.tri_order), name
        assert bvh.nodes.tobytes() == serial.nodes.tobytes(), name
        check_structure(bvh.nodes, bvh.tri_order, tris)


def test_top_rounds_split_coincident_centroids_in_the_middle(top_everywhere, top_rounds):
    """No plane separates them: each top round splits in the middle and moves nothing."""
    tris = identical_centroid_triangles(5000)
    bvh = build_bvh(tris, "binned")
    assert top_rounds[-1] >= 8
    assert bvh.nodes.tobytes() == _no_top_rounds(tris).nodes.tobytes()
    check_structure(bvh.nodes, bvh.tri_order, tris)


def test_top_rounds_at_their_own_sizes_match_the_waves_alone(top_rounds):
    """With the shipped parameters, on meshes big enough for several rounds."""
    for tris in (random_soup(120_000, 8, spread=0.01), _grid_mesh(200, 3), signed_zero_soup(60_000, 9)):
        bvh = build_bvh(tris, "binned")
        assert top_rounds[-1] >= 2
        serial = _no_top_rounds(tris)
        assert np.array_equal(bvh.tri_order, serial.tri_order)
        assert bvh.nodes.tobytes() == serial.nodes.tobytes()


def test_top_tables_cut_each_range_into_its_chunks():
    ranges = [(0, 50_000, 0, 0, 3, 0), (50_000, 50_010, 99_999, 0, 3, 1), (60_000, 900_000, 5, 2, 1, 1)]
    tasks, chunks = builders._top_tables(ranges, cores=2)
    assert tasks.shape[1] == len(builders.TOP_TASK_FIELDS) and chunks.shape[1] == len(builders.TOP_CHUNK_FIELDS)
    for t, (s, e, ni, first, k, part_first, part_count, side) in enumerate(tasks.tolist()):
        assert (s, e, ni, part_first, part_count, side) == ranges[t]
        assert 1 <= k <= builders.TOP_CHUNKS
        mine = chunks[first : first + k]
        assert (mine[:, 2] == t).all()
        assert mine[0, 0] == s and mine[-1, 1] == e and (mine[1:, 0] == mine[:-1, 1]).all()
        assert (mine[:, 1] > mine[:, 0]).all()


def test_top_children_go_on_or_to_the_waves():
    tasks = np.array([[0, 100, 0, 0, 2, 0, 0, 0], [100, 130, 199, 2, 1, 0, 0, 0]], np.int32)
    again, rest = builders._top_children(tasks, [60, 10], limit=40)
    # their bounds: the sides of this round's chunks 0..1
    assert again == [(0, 60, 1, 0, 2, 0), (60, 100, 120, 0, 2, 1)]
    assert rest == [(100, 110, 200, 0), (110, 130, 219, 0)]
