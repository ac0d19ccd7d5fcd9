"""The wide layout's collapse (bvh_cache/wide.py): structure, on the builders' trees.

The device tests (tests/kernels/test_wide.py) check the walk; these check the tree the
walk is given: sound (check_wide), collapsed as documented, and refused when damaged.
"""

import numpy as np
import pytest

from rayfarm.bvh_cache import wide
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.errors import CacheIntegrityError
from tests.kernels import _scenes


def _tree(n, builder="sweep", seed=1):
    tris = _scenes.random_soup(n, np.random.default_rng(seed)).astype(np.float32)
    bvh = build_bvh(tris, builder)
    leaf_order = tris[bvh.tri_order]
    return wide.collapse(bvh.nodes, leaf_order), leaf_order, bvh


@pytest.mark.parametrize("builder", ["sweep", "binned", "median"])
@pytest.mark.parametrize("n", [1, 3, 4, 5, 9, 1000])
def test_collapsed_trees_are_sound(n, builder):
    tree, leaf_order, _ = _tree(n, builder)
    wide.check_wide(tree, leaf_order)


def test_nodes_fill_until_only_leaves_are_left():
    """A node has fewer than 4 children only when every child it has is a leaf (nothing left
    to open); every node has at least 2; leaves hold 1 to 4 triangles, 2.5 or more on average."""
    tree, leaf_order, bvh = _tree(5000)
    nodes = tree.rows[: tree.n_nodes * wide.NODE_FLOAT4S].reshape(tree.n_nodes, wide.NODE_ROWS, wide.WIDTH)
    child = nodes.view(np.uint32)[:, wide.ROW_CHILD]
    used = child != wide.EMPTY
    is_leaf = used & ((child & wide.LEAF_BIT) != 0)
    assert np.all(used.sum(axis=1) >= 2)
    partial = ~used.all(axis=1)
    assert partial.any() and np.all(is_leaf[partial] == used[partial])
    assert 2.5 < len(leaf_order) / tree.n_blocks <= wide.LEAF_TRIANGLES
    assert tree.depth <= bvh.depth() // 2 + 2  # two binary levels (at least) per wide level


def test_tiny_root_leaf():
    tree, leaf_order, _ = _tree(3)
    assert tree.n_nodes == 1 and tree.n_blocks == 1 and tree.depth == 1


@pytest.mark.parametrize("damage", ["child index", "block coordinates", "box", "slot emptied", "block count"])
def test_damaged_trees_are_refused(damage):
    tree, leaf_order, _ = _tree(200)
    rows = tree.rows.copy()
    nodes = rows[: tree.n_nodes * wide.NODE_FLOAT4S].reshape(tree.n_nodes, wide.NODE_ROWS, wide.WIDTH)
    blocks = rows[tree.n_nodes * wide.NODE_FLOAT4S:].reshape(tree.n_blocks, wide.BLOCK_FLOAT4S, 4)
    child = nodes.view(np.uint32)[:, wide.ROW_CHILD]
    if damage == "child index":
        inner = np.argwhere((child & wide.LEAF_BIT) == 0)[0]
        child[tuple(inner)] = 0
    elif damage == "block coordinates":
        blocks[0, 1, 0] += 1.0
    elif damage == "box":
        used = np.argwhere(child != wide.EMPTY)[0]
        nodes[used[0], wide.ROW_HI_X, used[1]] = nodes[used[0], wide.ROW_LO_X, used[1]]
    elif damage == "slot emptied":
        nodes[0, wide.ROW_LO_X, 0] = np.inf  # still used: its box no longer holds its child
        nodes[0, wide.ROW_HI_X, 0] = -np.inf
    elif damage == "block count":
        blocks.view(np.uint32)[0, 0, 1] = 5
    with pytest.raises(CacheIntegrityError, match="wide tree"):
        wide.check_wide(wide.WideBVH(rows, tree.n_nodes, tree.n_blocks, tree.depth), leaf_order)


@pytest.mark.parametrize("seed", [1, 2])
def test_float64_walk_of_the_wide_tree_finds_the_brute_force_hits(seed):
    """The tree leads every ray to its nearest triangle: the float64 wide walk returns the
    brute-force t on every ray (and its triangle, but for exact ties in t)."""
    from rayfarm.bvh_cache.reference import brute_closest_hit
    from tests.kernels.test_intersect import random_rays

    rng = np.random.default_rng(seed)
    tree, leaf_order, bvh = _tree(300, seed=seed)
    tris64 = leaf_order.astype(np.float64)
    o, d = random_rays(tris64, 400, rng)
    leaf, t = wide.reference_walk(tree, tris64, o, d)
    ref_leaf, ref_t = brute_closest_hit(tris64, o, d)
    assert np.count_nonzero(ref_leaf >= 0) > 150
    assert np.array_equal(t, ref_t)
    differ = leaf != ref_leaf
    assert np.all(t[differ] == ref_t[differ])  # only ties


def test_a_tree_whose_leaves_run_past_its_triangles_is_refused():
    """Counts that disagree with the root (5 triangles, children claiming 4 each) would make
    the leaf blocks gather past the triangles; the collapse refuses them instead."""
    from rayfarm.bvh_cache import layout

    nodes = layout.empty_nodes(5)
    nodes["node_count"] = 1
    nodes["node_count"][[0, 1, 8]] = [9, 7, 7]
    nodes["bmax"] = 1.0
    tris = np.zeros((5, 3, 3), np.float32)
    with pytest.raises(CacheIntegrityError, match="run past"):
        wide.collapse(nodes, tris)
