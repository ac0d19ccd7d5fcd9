"""Structural checks of a flat BVH, written from the layout's definition alone.

Shared by the builder tests. Every check is vectorised numpy over the whole node
array, so it is cheap even on Conference (662k nodes).
"""

import numpy as np


def random_soup(n, seed, spread=0.05):
    """n random triangles near random points of the unit cube (float32)."""
    rng = np.random.default_rng(seed)
    centres = rng.random((n, 1, 3))
    return (centres + spread * rng.standard_normal((n, 3, 3))).astype(np.float32)


def identical_centroid_triangles(n, seed=0):
    """n distinct triangles whose boxes are all centred exactly on the origin.

    Each triangle touches -e and +e on every axis (random half-extents e), so its
    box is [-e, e] in exact float32 and every centroid is exactly 0.
    """
    rng = np.random.default_rng(seed)
    e = rng.uniform(0.5, 2.0, size=(n, 3)).astype(np.float32)
    r = rng.uniform(-1.0, 1.0, size=(n, 3)).astype(np.float32)
    v0 = np.stack([-e[:, 0], -e[:, 1], r[:, 0] * e[:, 2]], axis=1)
    v1 = np.stack([e[:, 0], r[:, 1] * e[:, 1], -e[:, 2]], axis=1)
    v2 = np.stack([r[:, 2] * e[:, 0], e[:, 1], e[:, 2]], axis=1)
    return np.stack([v0, v1, v2], axis=1).astype(np.float32)


def random_rays(m, lo, hi, seed):
    """m rays from random points in the box [lo, hi] (slightly grown) in random directions."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = 0.1 * (hi - lo)
    origins = rng.uniform(lo - pad, hi + pad, size=(m, 3))
    dirs = rng.standard_normal((m, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return origins, dirs


def leaf_counter(nodes):
    """For every node, the number of leaves strictly before it in array order."""
    is_leaf = (nodes["node_count"] == 1).astype(np.int64)
    return np.concatenate([[0], np.cumsum(is_leaf)[:-1]])


def check_structure(nodes, tri_order, triangles):
    """Assert every rule of the seed's layout on a built tree over ``triangles``."""
    n = len(triangles)
    count = nodes["node_count"].astype(np.int64)
    idx = np.arange(len(nodes))
    # 2n - 1 nodes, the root spans them all, every subtree has odd size
    assert len(nodes) == 2 * n - 1
    assert count[0] == len(nodes)
    assert np.all(count % 2 == 1) and np.all(count >= 1)
    assert np.all(idx + count <= len(nodes))
    # each triangle sits in exactly one leaf
    assert sorted(tri_order.tolist()) == list(range(n))
    leaf = count == 1
    assert leaf.sum() == n
    # the (node_count + 1) / 2 rule: leaves inside [i, i + count) equal (count + 1) / 2,
    # and a leaf's spare word is its leaf-order index (the counting rule's value)
    before = np.concatenate([[0], np.cumsum(leaf)])
    assert np.array_equal(before[idx + count] - before[idx], (count + 1) // 2)
    assert np.array_equal(nodes["extra"][leaf], np.arange(n))
    assert np.array_equal(leaf_counter(nodes)[leaf], np.arange(n))
    # children: i + 1 and i + 1 + count[i + 1], sizes add up, split axis is 0..2
    inner = idx[~leaf]
    left = inner + 1
    right = left + count[left]
    assert np.array_equal(1 + count[left] + count[right], count[inner])
    assert np.array_equal(right + count[right], inner + count[inner])
    assert np.all(nodes["extra"][inner] <= 2)
    # boxes: a leaf's box holds its triangle, a parent's box holds both children's
    lo, hi = nodes["bmin"], nodes["bmax"]
    tris = np.asarray(triangles, np.float32)[tri_order]
    assert np.all(lo[leaf] <= tris.min(axis=1)) and np.all(hi[leaf] >= tris.max(axis=1))
    for child in (left, right):
        assert np.all(lo[inner] <= lo[child]) and np.all(hi[inner] >= hi[child])
    # and the root is exactly the scene's bounds
    flat = np.asarray(triangles, np.float32).reshape(-1, 3)
    assert np.array_equal(lo[0], flat.min(axis=0)) and np.array_equal(hi[0], flat.max(axis=0))
