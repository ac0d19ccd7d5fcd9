"""Watertightness, edges and vertices, and the any-hit interval (issue 11, items 1 and 3).

The same checks and thresholds as bench/extremes/watertight.py and edges.py (the rows
of docs/ROBUSTNESS.md), through the same functions, on a few hundred rays per case:
no ray from inside a closed mesh escapes, none from outside aimed at its inside gets
past it, and a ray aimed at a vertex or an edge hits one of the triangles there, at the
aimed t, by both traversals and both queries. Each counter is also shown to count: a
mesh with a hole leaks, and a triangle exactly at tmax is hit.
"""

import dataclasses

import numpy as np
import pytest

from bench.extremes import edges, watertight
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.reference import brute_any_hit
from rayfarm.kernels import render
from tests.conftest import SCENES, requires_shared
from tests.kernels import _scenes

SMALL = watertight.Counts(inside_random=100, inside_aimed=300, inside_size=6, outside_synthetic=200, outside_size=8)
OURS = [label for label, _, _ in watertight.QUERIES]


@pytest.fixture(scope="module")
def closed():
    """The group's synthetic closed meshes by name (icosphere, torus, cube)."""
    meshes, _ = watertight.closed_meshes(shared=False)
    return {m.name: m for m in meshes}


def _leaks(cell: dict, side: str, kind: str) -> dict:
    return {label: cell[(side, kind, "local")][label] for label in OURS}


# ------------------------------------------------------------- watertight


@pytest.mark.parametrize("name", ["icosphere", "torus", "cube"])
@pytest.mark.parametrize("offset,scale", [(1.0, 1.0), (1e7, 1e-6), (1e7, 1e6), (1e3, 1e-3)])
def test_no_primary_ray_leaks_on_the_renderers_path(closed, name, offset, scale):
    """Camera rays and synthetic rays from inside (random, at vertices, at edge midpoints)
    and from outside through the inside: every one hits, closest (A, B) and any (A, B)."""
    cell = watertight.measure_cell(closed[name], scale, offset, SMALL, np.random.default_rng(1))
    for side, kind in (("inside", "primary"), ("inside", "aimed"), ("outside", "primary")):
        assert cell[(side, kind, "local")]["rays"] >= 200
        assert all(n == 0 for n in _leaks(cell, side, kind).values()), (side, kind, _leaks(cell, side, kind))


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e6])
def test_no_ao_ray_leaks_from_inside(closed, scale):
    """The AO rays render_tile traces from inside a closed sphere at offset 1e7 all hit it.

    At scale 1e-6 this failed with every AO ray escaping while rf_offset_ray lifted
    coordinates below 1/32 by a fixed 2^-16 (more than the sphere's diameter)."""
    cell = watertight.measure_cell(closed["icosphere"], scale, 1e7, SMALL, np.random.default_rng(2))
    assert cell[("inside", "AO", "local")]["rays"] > 500
    assert all(n == 0 for n in _leaks(cell, "inside", "AO").values()), _leaks(cell, "inside", "AO")


def test_a_mesh_with_a_hole_leaks(closed):
    """The counter counts: with 5 % of the sphere's triangles gone, rays get out by every
    query, ours and Embree's."""
    cm = closed["icosphere"]
    holed = watertight.ClosedMesh("holed", cm.vertices, cm.faces[np.arange(len(cm.faces)) % 20 != 0], cm.ball)
    assert watertight.open_edges(holed.world(1.0, 0.0)) > 0
    cell = watertight.measure_cell(holed, 1.0, 1e6, SMALL, np.random.default_rng(3))
    counts = cell[("inside", "primary", "local")]
    assert all(counts[label] > 0 for label in OURS + list(watertight.EMBREE_QUERIES) if label in counts), counts


def test_open_edges_finds_holes_and_seams():
    """0 for the closed meshes; a removed triangle or a duplicated vertex (a seam) shows."""
    v, f = _scenes.icosphere_vf(2)
    assert watertight.open_edges(v[f]) == 0
    assert watertight.open_edges(v[f[1:]]) == 3
    seam = v[f].copy()
    seam[0, 0] += 1e-6  # one corner no longer shared
    assert watertight.open_edges(seam) > 0


@requires_shared
def test_the_teapot_is_the_closed_shared_scene_and_does_not_leak():
    """The teapot passes the closed check (the bunny does not) and leaks nowhere at 1e7."""
    from rayfarm.scene.mesh import load_mesh

    assert watertight.open_edges(load_mesh(SCENES / "bunny" / "stanford-bunny.obj").local) > 0
    (teapot,), note = watertight.shared_closed_meshes()
    assert note == ""
    cell = watertight.measure_cell(teapot, 1.0, 1e7, SMALL, np.random.default_rng(4))
    for side, kind in (("inside", "primary"), ("inside", "aimed"), ("inside", "AO"), ("outside", "primary")):
        assert all(n == 0 for n in _leaks(cell, side, kind).values()), (side, kind, _leaks(cell, side, kind))


# ------------------------------------------------------- edges and vertices


@pytest.fixture(scope="module")
def targets():
    """The edge group's meshes by name (icosphere, cube, rotated cube)."""
    return {t.name: t for t in edges.meshes()}


def _assert_exact(result: dict):
    bad = {k: v for k, v in result.items() if (k.endswith(" miss") or k.endswith(" wrong")) and v}
    assert not bad, bad


@pytest.mark.parametrize("name", ["icosphere", "cube", "rotated cube"])
def test_rays_at_vertices_and_edges_hit_an_incident_triangle(targets, name):
    """From inside and outside, at every vertex and edge: no miss, no other triangle, t aimed."""
    rng = np.random.default_rng(5)
    tg = targets[name]
    for sets in (edges.vertex_rays(tg, 1, rng), edges.edge_rays(tg, 1, rng)):
        for side, rays in sets.items():
            _assert_exact(edges.check_ours(tg, rays))


def test_axis_parallel_rays_with_signed_zeros_in_the_cube(targets):
    """±x, ±y, ±z with every ±0 choice from a grid through faces, edges and corners: the
    exact float32 t where one exists, and no hit where the ray leaves or runs in a face."""
    cube = targets["cube"]
    rays = edges.cube_axis_rays(cube)
    assert np.any(np.signbit(rays.d) & (rays.d == 0)) and np.any(~np.signbit(rays.d) & (rays.d == 0))
    assert 0 < np.count_nonzero(np.isfinite(rays.t)) < len(rays)
    result = edges.check_ours(cube, rays)
    _assert_exact(result)
    assert result["closest B max dt"] == 0.0 and result["closest A max dt"] == 0.0


def test_axis_parallel_rays_through_sphere_vertices(targets):
    """Rays along the axes exactly through the icosphere's vertices, from inside and outside."""
    tg = targets["icosphere"]
    for side, rays in edges.sphere_axis_rays(tg).items():
        _assert_exact(edges.check_ours(tg, rays))


def test_grazing_rays_at_shared_edges(targets):
    """Exact rays at 2^-2 .. 2^-21 to the cube's faces through its diagonals and edges, and
    rays along the icosphere's edges at 1e-1 .. 1e-3 rad: each hits there."""
    for side, rays in edges.cube_graze_rays(targets["cube"]).items():
        _assert_exact(edges.check_ours(targets["cube"], rays))
    sphere = targets["icosphere"]
    for side, rays in edges.sphere_graze_rays(sphere, 60, np.random.default_rng(6)).items():
        _assert_exact(edges.check_ours(sphere, rays))


def test_double_counts_are_measured(targets):
    """Classes share no vertex; rays exactly on the cube's diagonals are accepted by both
    triangles (the watertight test's exact-zero rule), and none by no triangle."""
    cube = targets["cube"]
    cs = edges.class_scenes(cube)
    for members in cs.classes:
        assert len(np.unique(cube.faces[members])) == 3 * len(members)
    zero, one, more = edges.acceptances(cs, edges.cube_graze_rays(cube)["inside"])["ours"]
    assert zero == 0 and more > 0


def test_a_hole_at_an_edge_is_a_miss(targets):
    """The checker counts: the cube's edge rays against the cube less one triangle miss
    where they go through the hole."""
    cube = targets["cube"]
    rest = cube.local[1:]
    holed = dataclasses.replace(cube, scene=render.upload_scene(None, _scenes.soup(rest), build_bvh(rest)))
    result = edges.check_ours(holed, edges.edge_rays(cube, 8, np.random.default_rng(7))["inside"])
    assert result["closest B miss"] > 0 and result["closest A miss"] > 0 and result["any A miss"] > 0


def test_ao_from_exact_inside_edges_and_corners_does_not_leak():
    """Primary hits exactly on the inside edges and corners of a closed cube: every AO ray
    (sky) must hit the cube, as everywhere else inside it."""
    edge, corner = edges.crease_ao(edges.exact_cube(), 16)
    assert edge["rays"] == 36 * 16 and corner["rays"] == 8 * 16
    assert all(edge[label] == 0 and corner[label] == 0 for label in OURS), (edge, corner)


# -------------------------------------------------------- any-hit interval


@pytest.mark.parametrize("dz", [-1.0, -0.5])
def test_any_hit_at_exactly_tmax_agrees_with_the_reference(dz):
    """A triangle exactly at t = tmax (2 or 4, exact in float32) is a hit for the device
    (A and B) and for the float64 reference; one float32 ulp less tmax is a miss for both."""
    tri = np.array([[[0.0, 0.0, -2.0], [1.0, 0.0, -2.0], [0.0, 1.0, -2.0]]])
    scene = _scenes.upload(_scenes.soup(tri))
    o, d = np.array([[0.25, 0.25, 0.0]]), np.array([[0.0, 0.0, dz]])
    t_exact = 2.0 / -dz
    t, _, _ = render.closest_hit(scene, o, d)
    assert t[0] == np.float32(t_exact)
    for tmax, expect in ((t_exact, True), (float(np.nextafter(np.float32(t_exact), np.float32(0))), False)):
        assert brute_any_hit(tri, o, d, tmax).tolist() == [expect]
        for traversal in ("skip", "ordered"):
            assert render.any_hit(scene, o, d, tmax, traversal).tolist() == [expect], (traversal, tmax)
