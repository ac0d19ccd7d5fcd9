"""The builders' fast paths, each against what it stands in for.

* the small-range path (binned ranges of at most ``SMALL_RANGE`` triangles, built in
  private memory) and the two-triangle rule, at the sizes around their thresholds;
* the device's references (``make_refs``: the boxes of ``sah.triangle_boxes``, bit
  for bit, signed zeros included) and its radix sort (numpy's stable argsort of the
  centroids, on every axis);
* node boxes with signed zeros: a corner where -0.0 and 0.0 tie gets the bits the
  fold over the node's order gives, as before the fast paths existed;
* the wave schedule's cutoff.
"""

import numpy as np
import pytest

from rayfarm.bvh_cache import builders
from rayfarm.bvh_cache.builders import SMALL_RANGE, build_bvh
from rayfarm.bvh_cache.reference import reference_build
from rayfarm.bvh_cache.sah import box_centroids, triangle_boxes
from tests.bvh_cache.bvh_checks import check_structure, random_soup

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
