"""Wrong but well-formed BVHs: a real tree with one thing changed, and a valid chain.

Each forgery keeps the dtype, the sizes and (once re-packed by ``encode_entry``) a
matching hash, so only the structural checks can tell. ``forge(bvh, name, tris)``
returns ``(nodes, tri_order, rule, node)``: the rule the check must name and the node
it must point at (None when any node of the rule will do).
"""

import numpy as np

from rayfarm.bvh_cache.builders import FlatBVH
from rayfarm.bvh_cache.layout import NODE_DTYPE


def parent_of(nodes, child: int) -> int:
    """The inner node whose left or right child is ``child``."""
    count = nodes["node_count"].astype(np.int64)
    inner = np.flatnonzero(count > 1)
    right = inner + 1 + count[inner + 1]
    hits = inner[(inner + 1 == child) | (right == child)]
    return int(hits[0])


def _inner_count(nodes, order, tris):
    """An inner node's node_count two too big (still odd, still in range)."""
    count = nodes["node_count"]
    i = int(np.flatnonzero(count[1:] > 1)[0]) + 1  # the first inner node below the root
    count[i] += 2
    return "balance", None  # its parent (or itself) no longer adds up


def _leaf_extra(nodes, order, tris):
    leaf = int(np.flatnonzero(nodes["node_count"] == 1)[3])
    nodes["extra"][leaf] = len(order) + 7
    return "leaf_index", leaf


def _child_outside(nodes, order, tris):
    last = len(nodes) - 1  # the last node is a leaf
    parent = parent_of(nodes, last)
    nodes["bmax"][last, 0] = nodes["bmax"][parent, 0] + 1.0
    return "contain", parent


def _nan_box(nodes, order, tris):
    k = len(nodes) // 2
    nodes["bmin"][k, 1] = np.nan
    return "box", k


def _not_a_permutation(nodes, order, tris):
    order[3] = order[4]
    return "order", None


def _bad_axis(nodes, order, tris):
    nodes["extra"][0] = 3
    return "axis", 0


def _leaf_misses_triangle(nodes, order, tris):
    leaf = int(np.flatnonzero(nodes["node_count"] == 1)[5])
    nodes["bmax"][leaf] = nodes["bmin"][leaf]  # a point: still bmin <= bmax, inside its parent
    return "leaf_triangle", leaf


def _root_infinite(nodes, order, tris):
    nodes["bmin"][0, 2] = -np.inf
    return "root_finite", 0


def _zero_count(nodes, order, tris):
    nodes["node_count"][5] = 0
    return "count", 5


def _root_short(nodes, order, tris):
    nodes["node_count"][0] -= 2
    return "root", 0


FORGERIES = {
    "inner node_count": _inner_count,
    "leaf extra out of range": _leaf_extra,
    "child box outside its parent": _child_outside,
    "NaN box": _nan_box,
    "tri_order not a permutation": _not_a_permutation,
    "split axis 3": _bad_axis,
    "leaf box misses its triangle": _leaf_misses_triangle,
    "root box infinite": _root_infinite,
    "node_count 0": _zero_count,
    "root does not cover": _root_short,
}
# what the issue names, for the cache and worker tests
CACHE_FORGERIES = ("inner node_count", "leaf extra out of range", "child box outside its parent", "NaN box",
                   "tri_order not a permutation", "leaf box misses its triangle")


def forge(bvh, name: str, tris=None):
    """``(nodes, tri_order, rule, node)``: ``bvh`` with forgery ``name`` applied (copies)."""
    nodes = np.array(bvh.nodes, copy=True)
    order = np.array(bvh.tri_order, dtype=np.int32, copy=True)
    rule, node = FORGERIES[name](nodes, order, tris)
    return nodes, order, rule, node


def forged_bvh(bvh, name: str) -> FlatBVH:
    """A FlatBVH carrying forgery ``name``, with ``bvh``'s builder and parameters."""
    nodes, order, _, _ = forge(bvh, name)
    return FlatBVH(nodes, order, bvh.builder, dict(bvh.params), bvh.build_seconds)


def chain_tree(n: int):
    """A sound but degenerate tree of depth n - 1: each inner node's left child a leaf.

    ``(triangles, nodes, tri_order)``; triangle k sits at x = k.
    """
    base = np.array([[0, 0, 0], [0.5, 1, 0], [0.5, 0, 1]], dtype=np.float32)
    tris = base[None] + np.stack([np.arange(n, dtype=np.float32), np.zeros(n, np.float32),
                                  np.zeros(n, np.float32)], axis=1)[:, None, :]
    lo, hi = tris.min(axis=1), tris.max(axis=1)
    nodes = np.zeros(2 * n - 1, dtype=NODE_DTYPE)
    for k in range(n - 1):  # inner node 2k over leaves k..n-1, leaf 2k + 1 holds triangle k
        nodes[2 * k] = (lo[k:].min(axis=0), 2 * (n - k) - 1, hi[k:].max(axis=0), 0)
        nodes[2 * k + 1] = (lo[k], 1, hi[k], k)
    nodes[2 * n - 2] = (lo[n - 1], 1, hi[n - 1], n - 1)
    return tris, nodes, np.arange(n, dtype=np.int32)
