"""Property tests: adversarial small meshes (coordinates on a coarse integer grid, so
centroids, boxes and SAH costs tie constantly) still give the reference tree and a
valid layout, and a build is deterministic however the parallel waves ran.
"""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.reference import reference_build
from tests.bvh_cache.bvh_checks import check_structure, random_soup

grid_meshes = st.integers(1, 60).flatmap(
    lambda n: arrays(np.float32, (n, 3, 3), elements=st.integers(-3, 3).map(float))
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tris=grid_meshes)
def test_tie_heavy_meshes_build_the_reference_tree(tris):
    for builder in ("sweep", "median"):
        bvh = build_bvh(tris, builder)
        check_structure(bvh.nodes, bvh.tri_order, tris)
        nodes, order = reference_build(tris, builder)
        assert np.array_equal(bvh.tri_order, order), builder
        assert np.array_equal(bvh.nodes, nodes), builder
    # binned splits a node whose centroids all coincide at the middle of its current
    # (partitioned) order, which the reference does not reproduce; check the layout
    bvh = build_bvh(tris, "binned", bins=4)
    check_structure(bvh.nodes, bvh.tri_order, tris)


def test_parallel_waves_are_deterministic():
    tris = random_soup(120_000, 31, spread=0.003)
    for builder in ("sweep", "binned", "median"):
        a, b = build_bvh(tris, builder), build_bvh(tris, builder)
        assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.tri_order, b.tri_order)
