"""The three BVH builders against the float64 reference, the layout rules and brute force.

The fast builders (OpenCL on PoCL) are checked three independent ways:

* they build bit for bit the tree of ``reference.reference_build``, the same split
  rules written out in float64 numpy;
* every rule of the seed's flat layout holds (``bvh_checks.check_structure``);
* walking the flat array finds the same closest hit as brute force over all
  triangles, on random meshes and on every shared scene.
"""

import json
import math

import numpy as np
import pytest

from rayfarm.bvh_cache.builders import BUILDERS, build_bvh
from rayfarm.bvh_cache.reference import brute_closest_hit, reference_build, traverse_flat_batch
from rayfarm.bvh_cache.sah import sah_cost, surface_area, tree_depth
from rayfarm.errors import SceneError
from tests.bvh_cache.bvh_checks import (
    check_structure,
    identical_centroid_triangles,
    random_rays,
    random_soup,
)
from tests.conftest import SCENES, SHARED, requires_shared

NAMES = sorted(BUILDERS)


def _manifest_meshes():
    path = SCENES / "manifest.json"
    if not path.exists():
        return []
    return [m["path"] for m in json.loads(path.read_text())["meshes"]]


def assert_same_hits(tri_bvh, t_bvh, tri_brute, t_brute, tri_order):
    """Same triangle unless tied; t equal within float64 tolerance.

    Both sides use the same float64 Möller–Trumbore, so the same triangle gives the
    same t exactly; a different triangle is only accepted at an equal t (shared
    edges, duplicate triangles), to 1e-9 relative.
    """
    hit = tri_bvh >= 0
    assert np.array_equal(hit, tri_brute >= 0), "traversal and brute force disagree on hit/miss"
    picked = np.where(hit, tri_order[np.maximum(tri_bvh, 0)], -1)
    same = picked == tri_brute
    np.testing.assert_allclose(t_bvh[hit], t_brute[hit], rtol=1e-9)
    tied = ~same
    assert np.all(np.abs(t_bvh[tied] - t_brute[tied]) <= 1e-9 * np.abs(t_brute[tied]))
    return int(same.sum()), int(tied.sum())


# ------------------------------------------------------------- vs the reference


@pytest.mark.parametrize("builder", NAMES)
@pytest.mark.parametrize("n, seed", [(3, 1), (17, 2), (200, 3), (1500, 4)])
def test_fast_builder_builds_the_reference_tree(builder, n, seed):
    tris = random_soup(n, seed)
    bvh = build_bvh(tris, builder)
    ref_nodes, ref_order = reference_build(tris, builder)
    assert np.array_equal(bvh.tri_order, ref_order)
    assert np.array_equal(bvh.nodes, ref_nodes)
    assert bvh.sah_cost() == pytest.approx(sah_cost(ref_nodes), rel=1e-12)


@pytest.mark.parametrize("bins", [2, 7, 256])
def test_binned_bins_parameter_matches_reference(bins):
    tris = random_soup(600, 9)
    bvh = build_bvh(tris, "binned", bins=bins)
    ref_nodes, ref_order = reference_build(tris, "binned", bins=bins)
    assert bvh.params == {"bins": bins}
    assert np.array_equal(bvh.tri_order, ref_order)
    assert np.array_equal(bvh.nodes, ref_nodes)


def test_large_build_matches_reference_through_several_waves():
    """30k triangles: more than one wave of parallel tasks (cutoff 2048)."""
    tris = random_soup(30_000, 5, spread=0.01)
    for builder in ("sweep", "median"):
        bvh = build_bvh(tris, builder)
        ref_nodes, ref_order = reference_build(tris, builder)
        assert np.array_equal(bvh.tri_order, ref_order), builder
        assert np.array_equal(bvh.nodes, ref_nodes), builder


def test_sweep_beats_or_matches_median_on_random_meshes():
    for seed in range(5):
        tris = random_soup(800, seed)
        assert build_bvh(tris, "sweep").sah_cost() < build_bvh(tris, "median").sah_cost()


# ------------------------------------------------------------- structure, edges


@pytest.mark.parametrize("builder", NAMES)
@pytest.mark.parametrize("n", [1, 2, 3, 5, 64, 1000])
def test_structure_on_random_meshes(builder, n):
    tris = random_soup(n, n)
    bvh = build_bvh(tris, builder)
    check_structure(bvh.nodes, bvh.tri_order, tris)


@pytest.mark.parametrize("builder", NAMES)
def test_one_triangle_is_one_leaf(builder):
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 2, 3]]], np.float32)
    bvh = build_bvh(tri, builder)
    assert len(bvh.nodes) == 1
    node = bvh.nodes[0]
    assert node["node_count"] == 1 and node["extra"] == 0
    assert node["bmin"].tolist() == [0, 0, 0] and node["bmax"].tolist() == [1, 2, 3]
    assert bvh.tri_order.tolist() == [0]
    assert bvh.sah_cost() == 1.0 and bvh.depth() == 0


@pytest.mark.parametrize("builder", NAMES)
def test_two_triangles_root_and_two_leaves(builder):
    tris = np.array(
        [[[5, 0, 0], [6, 0, 0], [5, 1, 0]], [[0, 0, 0], [1, 0, 0], [0, 1, 1]]], np.float32
    )
    bvh = build_bvh(tris, builder)
    check_structure(bvh.nodes, bvh.tri_order, tris)
    assert bvh.nodes["node_count"].tolist() == [3, 1, 1]
    # the x axis separates them; the lower x (input 1) is the left leaf
    assert bvh.nodes[0]["extra"] == 0
    assert bvh.tri_order.tolist() == [1, 0]
    # SAH by hand: root 6x1x1 box, leaves 1x1x0 and 1x1x1
    root = 2 * (6 * 1 + 1 * 1 + 1 * 6)
    expected = (root + 2 * (1 * 1) + 2 * (1 + 1 + 1)) / root
    assert bvh.sah_cost() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("builder", NAMES)
def test_100k_identical_centroids_build_balanced(builder):
    """No split plane separates coincident centroids: the middle split keeps it balanced."""
    n = 100_000
    tris = identical_centroid_triangles(n)
    bvh = build_bvh(tris, builder)
    check_structure(bvh.nodes, bvh.tri_order, tris)
    assert bvh.depth() == math.ceil(math.log2(n))  # 17: balanced, not a chain


@pytest.mark.parametrize("builder", NAMES)
def test_100k_copies_of_one_triangle(builder):
    n = 100_000
    tris = np.repeat(random_soup(1, 3), n, axis=0)
    bvh = build_bvh(tris, builder)
    check_structure(bvh.nodes, bvh.tri_order, tris)
    assert bvh.depth() == math.ceil(math.log2(n))


def test_bad_input_is_a_clear_error():
    with pytest.raises(SceneError, match="0 triangles"):
        build_bvh(np.zeros((0, 3, 3), np.float32))
    tris = random_soup(10, 0)
    tris[4, 1, 2] = np.nan
    with pytest.raises(SceneError, match="NaN/Inf"):
        build_bvh(tris)
    with pytest.raises(SceneError, match="shape"):
        build_bvh(np.zeros((4, 9), np.float32))
    with pytest.raises(ValueError, match="unknown BVH builder"):
        build_bvh(random_soup(4, 0), "octree")
    with pytest.raises(ValueError, match="bins"):
        build_bvh(random_soup(4, 0), "binned", bins=1)


def test_registry_and_params():
    assert set(BUILDERS) == {"sweep", "binned", "median"}
    tris = random_soup(50, 1)
    assert build_bvh(tris, "binned", bins=16).params == {"bins": 16}
    assert build_bvh(tris, "sweep", bins=16).params == {}
    bvh = build_bvh(tris, "median")
    assert bvh.builder == "median" and bvh.build_seconds > 0.0


def test_sah_cost_is_area_weighted_node_sum():
    """sah_cost against an explicit loop over the nodes."""
    bvh = build_bvh(random_soup(300, 7), "binned")
    areas = [surface_area(nd["bmin"], nd["bmax"]) for nd in bvh.nodes]
    expected = sum(a / areas[0] for a in areas)  # C_trav = C_isect = 1, 1 triangle per leaf
    assert bvh.sah_cost() == pytest.approx(expected, rel=1e-12)


def test_depth_matches_walk():
    bvh = build_bvh(random_soup(500, 8), "sweep")
    count = bvh.nodes["node_count"]
    deepest, stack = 0, [(0, 0)]
    while stack:
        i, d = stack.pop()
        deepest = max(deepest, d)
        if count[i] > 1:
            stack += [(i + 1, d + 1), (i + 1 + count[i + 1], d + 1)]
    assert tree_depth(bvh.nodes) == deepest


# --------------------------------------------------------- traversal vs brute


@pytest.mark.parametrize("builder", NAMES)
def test_traversal_matches_brute_force_random_mesh(builder):
    tris = random_soup(400, 11)
    bvh = build_bvh(tris, builder)
    flat = tris.reshape(-1, 3)
    o, d = random_rays(3000, flat.min(0), flat.max(0), seed=12)
    tri_b, t_b = brute_closest_hit(tris, o, d)
    tri, t = traverse_flat_batch(bvh.nodes, bvh.sorted_triangles(tris), o, d)
    same, tied = assert_same_hits(tri, t, tri_b, t_b, bvh.tri_order)
    assert same > 1000  # the rays really hit things


def _scene_rays(tris, m, seed):
    """Half random rays in the scene box, half aimed at random triangle centres."""
    flat = tris.reshape(-1, 3)
    o, d = random_rays(m, flat.min(0), flat.max(0), seed)
    rng = np.random.default_rng(seed + 1)
    target = tris[rng.integers(0, len(tris), m // 2)].astype(np.float64).mean(axis=1)
    aim = target - o[: m // 2]
    d[: m // 2] = aim / np.linalg.norm(aim, axis=1, keepdims=True)
    return o, d


@requires_shared
@pytest.mark.parametrize("path", _manifest_meshes())
def test_shared_scene_trees(path):
    """Structure, brute-force hits and the SAH order sweep <= binned <= median.

    Greedy top-down SAH is not optimal, so binned can beat sweep: on random triangle
    soups (40 of them, 50..5000 triangles) binned was cheaper in 20, by up to 0.87%
    (e.g. 818 triangles: sweep 26.143, binned 25.914). On every shared scene sweep
    measured strictly cheaper (Sibenik 51.386 vs 51.816, Conference 40.126 vs 42.529,
    bunny 32.333 vs 32.476, teapot 35.034 vs 35.135; the 12-triangle Cornell boxes
    tie exactly). Builds are deterministic, so on the shared scenes the issue's
    order sweep <= binned <= median is asserted exactly, with no tolerance.
    """
    from rayfarm.scene.mesh import load_mesh

    tris = load_mesh(SHARED / path).triangles
    m = int(np.clip(3e7 / len(tris), 100, 3000))  # rays: brute force costs m * n
    o, d = _scene_rays(tris, m, seed=len(tris))
    tri_b, t_b = brute_closest_hit(tris, o, d)
    costs = {}
    for builder in NAMES:
        bvh = build_bvh(tris, builder)
        check_structure(bvh.nodes, bvh.tri_order, tris)
        tri, t = traverse_flat_batch(bvh.nodes, bvh.sorted_triangles(tris), o, d)
        assert_same_hits(tri, t, tri_b, t_b, bvh.tri_order)
        costs[builder] = bvh.sah_cost()
    assert costs["sweep"] <= costs["binned"], costs
    assert costs["binned"] <= costs["median"], costs


def test_checks_catch_broken_trees():
    """The structure checks and the traversal comparison fail on corrupted trees."""
    tris = random_soup(300, 21)
    bvh = build_bvh(tris, "sweep")
    leaf = int(np.flatnonzero(bvh.nodes["node_count"] == 1)[10])
    inner = int(np.flatnonzero(bvh.nodes["node_count"] > 1)[3])
    breakages = {
        "count": lambda n, o: n["node_count"].__setitem__(inner, n["node_count"][inner] - 2),
        "extra": lambda n, o: n["extra"].__setitem__(leaf, n["extra"][leaf] + 1),
        "box": lambda n, o: n["bmax"].__setitem__(leaf, n["bmin"][leaf]),
        "order": lambda n, o: o.__setitem__(0, o[1]),
    }
    for name, breaks in breakages.items():
        nodes, order = bvh.nodes.copy(), bvh.tri_order.copy()
        breaks(nodes, order)
        with pytest.raises(AssertionError):
            check_structure(nodes, order, tris)
    # a leaf box shrunk to a point hides its triangle from traversal
    nodes = bvh.nodes.copy()
    hidden = np.flatnonzero(nodes["node_count"] == 1)
    nodes["bmax"][hidden] = nodes["bmin"][hidden]
    flat = tris.reshape(-1, 3)
    o, d = random_rays(500, flat.min(0), flat.max(0), seed=22)
    tri_b, t_b = brute_closest_hit(tris, o, d)
    tri, t = traverse_flat_batch(nodes, bvh.sorted_triangles(tris), o, d)
    with pytest.raises(AssertionError):
        assert_same_hits(tri, t, tri_b, t_b, bvh.tri_order)


@requires_shared
@pytest.mark.parametrize("path", ["scenes/sibenik/sibenik.obj", "scenes/conference/conference.ply"])
def test_big_scene_walk_agrees_with_embree_on_3000_rays(path):
    """Thousands of rays on the big scenes, against Embree (float32, independent code).

    Brute force in float64 would cost minutes here, so Embree is the reference. Its
    float32 t differs from our float64 t by up to 4.1e-4 relative (measured, rays
    starting close to a surface); where it reports another triangle, the two t agree
    to 2.4e-5 (coplanar overlapping triangles and shared edges). Bounds: 1e-3, 1e-4.
    """
    from rayfarm.scene.mesh import load_mesh
    from tests.bvh_cache.test_reference import _embree_closest

    tris = load_mesh(SHARED / path).triangles
    o, d = _scene_rays(tris, 3000, seed=5)
    etri, et = _embree_closest(tris, o, d)
    for builder in ("sweep", "binned"):
        bvh = build_bvh(tris, builder)
        tri, t = traverse_flat_batch(bvh.nodes, bvh.sorted_triangles(tris), o, d)
        ours = np.where(tri >= 0, bvh.tri_order[np.maximum(tri, 0)], -1)
        assert np.array_equal(ours >= 0, etri >= 0)
        both = ours >= 0
        assert both.sum() > 2000
        rel = np.abs(t[both] - et[both]) / t[both]
        assert rel.max() < 1e-3
        other = ours[both] != etri[both]
        assert np.all(rel[other] < 1e-4) and other.mean() < 0.02
