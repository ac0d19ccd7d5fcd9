"""The surface area heuristic: box areas, the SAH cost of a flat BVH, and tree depth.

The SAH cost of a tree is the expected cost of tracing a random ray that hits the
root box: each node is visited with probability ``area(node) / area(root)``, a visit
costs ``C_trav`` at an internal node and ``C_isect`` per triangle at a leaf. With
``C_trav = C_isect = 1`` and one triangle per leaf, that is simply the sum over all
nodes of ``area(node) / area(root)`` (the root contributes 1).

:func:`surface_area` is the one formula for a box's area, used by the float64
reference builders and mirrored operation for operation by ``build.cl``
(``box_area``), so both choose identical splits.
"""

import numpy as np

C_TRAV = 1.0
C_ISECT = 1.0


def surface_area(lo, hi):
    """Surface area of boxes ``lo``/``hi`` (..., 3), in float64.

    The operation order matches ``box_area`` in build.cl exactly: the builders'
    split choice depends on it bit for bit.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    d = hi - lo
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    return 2.0 * (dx * dy + dy * dz + dz * dx)


def node_areas(nodes) -> np.ndarray:
    """float64 surface area of every node of a flat BVH."""
    return surface_area(nodes["bmin"], nodes["bmax"])


def sah_cost(nodes) -> float:
    """SAH cost of a flat BVH (one triangle per leaf), normalised by the root's area.

    A root of zero area (every triangle in one point or line: no real mesh) makes
    the probabilities undefined; every ray that hits such a root visits every node,
    so the cost is then the node count.
    """
    if len(nodes) == 0:
        return 0.0
    areas = node_areas(nodes)
    root = areas[0]
    if not root > 0.0:
        return float(len(nodes))
    is_leaf = nodes["node_count"] == 1
    inner = areas[~is_leaf].sum() * C_TRAV
    leaves = areas[is_leaf].sum() * C_ISECT  # one triangle per leaf
    return float((inner + leaves) / root)


def node_depths(nodes) -> np.ndarray:
    """Depth of every node (root 0), level by level: O(n) numpy, no recursion."""
    count = nodes["node_count"].astype(np.int64)
    depth = np.zeros(len(nodes), dtype=np.int32)
    level = np.array([0], dtype=np.int64) if len(nodes) else np.zeros(0, np.int64)
    d = 0
    while level.size:
        depth[level] = d
        inner = level[count[level] > 1]
        left = inner + 1
        right = left + count[left]
        level = np.concatenate([left, right])
        d += 1
    return depth


def tree_depth(nodes) -> int:
    """Edges on the longest root-to-leaf path (a single leaf has depth 0)."""
    if len(nodes) == 0:
        return 0
    return int(node_depths(nodes).max())


def triangle_boxes(triangles):
    """float32 boxes ``(lo, hi)``, each (n, 3), of an (n, 3, 3) triangle array (exact)."""
    tris = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    v0, v1, v2 = tris[:, 0], tris[:, 1], tris[:, 2]
    # elementwise min/max of the three corners: exact, and ~5x faster than .min(axis=1)
    return np.minimum(np.minimum(v0, v1), v2), np.maximum(np.maximum(v0, v1), v2)


def box_centroids(lo, hi) -> np.ndarray:
    """The split key of every builder: the centre of each triangle's box, float64.

    One definition for the fast and the reference builders, so they sort, bin and
    split on identical numbers.
    """
    return 0.5 * (np.asarray(lo, dtype=np.float64) + np.asarray(hi, dtype=np.float64))
