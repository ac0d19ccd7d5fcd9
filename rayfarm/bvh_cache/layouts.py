"""The BVH layouts the kernels can walk, by name, and what a layout gives the device.

Every builder makes one binary SAH tree in the seed's flat layout
(:mod:`rayfarm.bvh_cache.layout`), which the cache stores and validates. A layout is
how that tree is laid out for the kernels:

* ``seed``: the tree as it is (flat depth-first nodes, one triangle per leaf, skip by
  ``node_count``), walked by traversal A (skip) or B (ordered);
* ``wide``: the tree collapsed to 4 children per node and up to 4 triangles per leaf
  (:mod:`rayfarm.bvh_cache.wide`), walked with float4 lanes; the default, measured
  faster on every scene (docs/BENCHMARKS.md, "Wide BVH").

What each layout has, and where:

| | seed | wide |
|---|---|---|
| byte layout, ``#define``s | layout.py (NODE_DTYPE) | wide.py (rows of 4 lanes) |
| from the binary tree | itself | wide.collapse |
| integrity check | validate.check_bvh | wide.check_wide |
| float64 reference walk | reference.traverse_flat_batch | wide.reference_walk |
| OpenCL walk | kernels/intersect.cl | kernels/wide.cl |

:func:`device_tree` gives the kernels a bottom level in either layout;
:class:`~rayfarm.kernels.features.KernelFeatures` picks the walk by name (``RF_WIDE``),
so a third layout is one module here, its walk in kernels/, and one entry in each table.
"""

from dataclasses import dataclass

import numpy as np

from rayfarm.bvh_cache import layout as seed
from rayfarm.bvh_cache import wide

LAYOUT_NAMES = ("wide", "seed")
DEFAULT_LAYOUT = "wide"
LAYOUT_VERSIONS = {"seed": seed.LAYOUT_VERSION, "wide": wide.WIDE_VERSION}


@dataclass
class DeviceTree:
    """A bottom level as the kernels read it: ``rows`` in 32-byte units (one seed node
    each, so offsets into the concatenated buffer count alike for every layout), the node
    count the walk is given, and the traversal stack entries it can need."""

    rows: np.ndarray
    n_nodes: int
    stack_need: int


def device_tree(name: str, nodes: np.ndarray, depth: int, triangles_leaf_order: np.ndarray) -> DeviceTree:
    """The device form of a checked binary tree (``depth`` its depth) in layout ``name``;
    ``triangles_leaf_order`` is (n, 3, 3) or the padded (n, 3, 4) device triangles."""
    if name == "seed":
        return DeviceTree(nodes, len(nodes), depth)
    if name == "wide":
        tree = wide.collapse(nodes, triangles_leaf_order)
        return DeviceTree(tree.rows.reshape(-1, 8), tree.n_nodes, tree.stack_entries - 2)
    raise ValueError(f"unknown BVH layout {name!r}; choose one of {', '.join(LAYOUT_NAMES)}")


def opencl_defines() -> str:
    """Every layout's ``#define`` block (the kernel source carries all of them)."""
    return seed.opencl_defines() + wide.opencl_defines()
