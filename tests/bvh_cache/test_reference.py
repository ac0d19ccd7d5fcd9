"""The float64 references themselves: analytic cases, Embree, and scalar vs batch traversal.

The builder tests trust these functions, so they are checked against things that
share no code with them: hand-computed intersections and Embree (embreex).
"""

import json

import numpy as np
import pytest

from rayfarm.bvh_cache import reference
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.reference import (
    brute_any_hit,
    brute_closest_hit,
    traverse_flat,
    traverse_flat_batch,
)
from tests.bvh_cache.bvh_checks import random_rays, random_soup
from tests.conftest import SCENES, SHARED, requires_shared

# one triangle in the plane z = 1 with corners (0,0), (1,0), (0,1)
TRI = np.array([[[0, 0, 1], [1, 0, 1], [0, 1, 1]]], np.float32)


def _cast(tris, o, d):
    return brute_closest_hit(tris, np.array([o], float), np.array([d], float))


def test_analytic_hits_and_misses():
    assert _cast(TRI, (0.2, 0.3, -1), (0, 0, 1)) == (0, 2.0)
    tri, t = _cast(TRI, (0.25, 0.25, 0), (0, 0, 0.5))  # unnormalised: t in units of d
    assert tri[0] == 0 and t[0] == 2.0
    for o, d in [
        ((0.8, 0.8, 0), (0, 0, 1)),  # outside u + v <= 1
        ((0.2, 0.2, 2), (0, 0, 1)),  # triangle behind the origin
        ((0.2, 0.2, 0), (1, 0, 0)),  # parallel to the plane
    ]:
        tri, t = _cast(TRI, o, d)
        assert tri[0] == -1 and np.isinf(t[0]), (o, d)


def test_edges_and_corners_count_as_hits():
    for o in [(0.5, 0.0, 0), (0.0, 0.5, 0), (0.5, 0.5, 0), (0.0, 0.0, 0)]:
        tri, t = _cast(TRI, o, (0, 0, 1))
        assert tri[0] == 0 and t[0] == 1.0, o


def test_closest_of_stacked_triangles_and_ties_go_to_lowest_index():
    far = TRI + np.float32([0, 0, 5])
    tris = np.concatenate([far, TRI, TRI])  # index 1 and 2 are duplicates
    tri, t = _cast(tris, (0.2, 0.2, 0), (0, 0, 1))
    assert tri[0] == 1 and t[0] == 1.0
    tri, t = _cast(tris, (0.2, 0.2, 3), (0, 0, 1))
    assert tri[0] == 0 and t[0] == 3.0


def test_any_hit_respects_tmax():
    o = np.array([[0.2, 0.2, 0.0]] * 3)
    d = np.array([[0, 0, 1.0]] * 3)
    assert brute_any_hit(TRI, o, d, np.array([0.5, 1.5, np.inf])).tolist() == [False, True, True]
    assert brute_any_hit(TRI, o, -d, np.inf).tolist() == [False] * 3


def test_chunking_does_not_change_results(monkeypatch):
    tris = random_soup(300, 1)
    flat = tris.reshape(-1, 3)
    o, d = random_rays(400, flat.min(0), flat.max(0), seed=2)
    tri, t = brute_closest_hit(tris, o, d)
    monkeypatch.setattr(reference, "PAIRS_PER_CHUNK", 1000)
    tri2, t2 = brute_closest_hit(tris, o, d)
    assert np.array_equal(tri, tri2) and np.array_equal(t, t2)
    assert np.array_equal(brute_any_hit(tris, o, d, 0.3), (t < 0.3))


def _embree_closest(tris, o, d):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(tris, np.float32))
    res = scene.run(o.astype(np.float32), d.astype(np.float32), output=1)
    hit = res["geomID"] >= 0
    return np.where(hit, res["primID"], -1), np.where(hit, res["tfar"], np.inf)


def _compare_with_embree(tris, o, d):
    """Embree (float32, watertight) vs our float64 brute force, ray by ray."""
    tri, t = brute_closest_hit(tris, o, d)
    etri, et = _embree_closest(tris, o, d)
    both = (tri >= 0) & (etri >= 0)
    # Hit/miss may differ only for rays grazing an edge to float32 precision; there
    # are none in practice, and we allow at most 1 in 1000.
    assert np.mean((tri >= 0) != (etri >= 0)) <= 1e-3
    np.testing.assert_allclose(t[both], et[both], rtol=1e-4, atol=1e-6 * np.abs(t[both]).max())
    assert np.mean(tri[both] == etri[both]) > 0.99  # the rest are ties (shared edges, duplicates)
    return int(both.sum())


def test_brute_force_agrees_with_embree_on_random_mesh():
    tris = random_soup(2000, 4)
    flat = tris.reshape(-1, 3)
    o, d = random_rays(2000, flat.min(0), flat.max(0), seed=5)
    assert _compare_with_embree(tris, o, d) > 500


@requires_shared
def test_brute_force_agrees_with_embree_on_teapot():
    from rayfarm.scene.mesh import load_mesh

    tris = load_mesh(SCENES / "teapot" / "teapot.obj").triangles
    flat = tris.reshape(-1, 3)
    rng = np.random.default_rng(6)
    o, _ = random_rays(1000, flat.min(0), flat.max(0), seed=6)
    target = tris[rng.integers(0, len(tris), 1000)].astype(np.float64).mean(axis=1)
    d = (target - o) / np.linalg.norm(target - o, axis=1, keepdims=True)
    assert _compare_with_embree(tris, o, d) > 900


@pytest.mark.parametrize("builder", ["sweep", "median"])
def test_scalar_walk_equals_batch_walk_and_brute_force(builder):
    tris = random_soup(150, 7)
    bvh = build_bvh(tris, builder)
    flat = tris.reshape(-1, 3)
    o, d = random_rays(300, flat.min(0), flat.max(0), seed=8)
    d[:20, 0] = 0.0  # zero direction components take the containment branch
    d[:20] /= np.linalg.norm(d[:20], axis=1, keepdims=True)
    sorted_tris = bvh.sorted_triangles(tris)
    tri_s, t_s = traverse_flat(bvh.nodes, sorted_tris, o, d)
    tri_v, t_v = traverse_flat_batch(bvh.nodes, sorted_tris, o, d)
    assert np.array_equal(tri_s, tri_v) and np.array_equal(t_s, t_v)
    tri_b, t_b = brute_closest_hit(tris, o, d)
    assert np.array_equal(t_s, t_b)
    one = traverse_flat(bvh.nodes, sorted_tris, o[0], d[0])
    assert one == (int(tri_s[0]), float(t_s[0]))


@requires_shared
def test_walk_hits_axis_aligned_walls_of_cornell_box():
    """Flat (zero-thickness) boxes: the slab slack must not cull hits on the walls."""
    from rayfarm.scene.mesh import load_mesh

    path = SHARED / next(
        m["path"] for m in json.loads((SCENES / "manifest.json").read_text())["meshes"]
        if m["path"].endswith("CornellBox-Original.obj")
    )
    tris = load_mesh(path).triangles
    bvh = build_bvh(tris, "sweep")
    rng = np.random.default_rng(9)
    o = np.tile([0.0, 1.0, 0.0], (2000, 1)) + rng.uniform(-0.3, 0.3, (2000, 3))
    d = rng.standard_normal((2000, 3))
    d[:500, 1:] = 0.0  # straight at the side walls
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tri_b, t_b = brute_closest_hit(tris, o, d)
    tri, t = traverse_flat_batch(bvh.nodes, bvh.sorted_triangles(tris), o, d)
    assert np.all(tri_b[:500] >= 0)  # the box is open only at the front (+z)
    assert np.array_equal(tri >= 0, tri_b >= 0)
    assert np.array_equal(t, t_b)
