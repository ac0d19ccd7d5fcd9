"""OpenCL closest hit and any hit against float64 brute force; slab and watertightness.

The reference is Möller–Trumbore in float64 over every triangle
(rayfarm.bvh_cache.reference). A mismatch in the triangle hit is accepted only
when it is a tie: both triangles are hit at the same t within tolerance, or the
reference hit grazes its triangle's boundary (float32 may decide either way).
"""

import json
import zlib

import numpy as np
import pytest

from rayfarm.bvh_cache.reference import brute_any_hit, brute_closest_hit
from rayfarm.kernels import render
from tests.conftest import SCENES, requires_shared
from tests.kernels import _scenes

BARY_EDGE = 1e-5  # |barycentric| below this is "on the edge" (float32 may go either way)
F32_ULPS = 32  # float32 rounding reach of the device edge functions, in ulps of the coordinates


def _barycentric(tri, o, d):
    """float64 (u, v, w, t) of each ray on its own triangle (Möller–Trumbore)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.sum(e1 * p, axis=1)
    s = o - v0
    u = np.sum(s * p, axis=1) / det
    q = np.cross(s, e1)
    v = np.sum(d * q, axis=1) / det
    t = np.sum(e2 * q, axis=1) / det
    return u, v, 1 - u - v, t


def _cos_incidence(tri, d):
    """|cos| of the angle between each ray and its triangle's normal."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return np.abs(np.sum(n * d, axis=1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(d, axis=1))


def _segment_distance(p, a, b):
    """Distance from points p to segments a-b (rows)."""
    ab = b - a
    s = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def _grazing(tris64, idx, o, d):
    """Is ray i's hit on triangle idx[i] within float32 reach of that triangle's boundary?

    The device works in float32: edge functions are off by a few ulps of the
    coordinates involved (|o|, |p| and t), so a hit closer than that to an edge may
    go either way. Rays that miss the triangle in float64 count as grazing too.
    """
    tri = tris64[idx]
    with np.errstate(all="ignore"):
        u, v, w, t = _barycentric(tri, o, d)
    p = o + t[:, None] * d
    edge = np.minimum.reduce([_segment_distance(p, tri[:, i], tri[:, (i + 1) % 3]) for i in range(3)])
    reach = F32_ULPS * 2.0**-24 * (np.abs(o).max(1) + np.abs(p).max(1) + np.abs(t))
    inside = np.minimum(np.minimum(u, v), w) >= 0
    return ~inside | (edge <= reach)


def random_rays(tris64, n, rng):
    """float32-exact rays: half aimed at random points on random triangles, half isotropic."""
    lo, hi = tris64.reshape(-1, 3).min(0), tris64.reshape(-1, 3).max(0)
    pad = 0.1 * (hi - lo)
    o = rng.uniform(lo - pad, hi + pad, (n, 3))
    d = rng.normal(size=(n, 3))
    half = n // 2
    pick = tris64[rng.integers(0, len(tris64), half)]
    bary = rng.dirichlet((1, 1, 1), half)
    d[:half] = np.einsum("ij,ijk->ik", bary, pick) - o[:half]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)


def check_closest(scene, tris64, o, d, traversal, reference=None, packets=False):
    """Device closest hit agrees with the reference (default: brute force): same
    triangle unless tied, t close. ``reference`` is (input triangle or -1, t)."""
    t_dev, _, tri_dev = render.closest_hit(scene, o, d, traversal, packets=packets)
    tri_ref, t_ref = reference if reference is not None else brute_closest_hit(tris64, o, d)
    extent = float(np.ptp(tris64.reshape(-1, 3), axis=0).max())
    tol = 1e-5 * extent + 1e-5 * np.where(np.isfinite(t_ref), t_ref, 0)
    hit_ref, hit_dev = tri_ref >= 0, tri_dev >= 0
    differ = hit_ref != hit_dev
    # a hit/miss disagreement is only allowed where the reference grazes an edge
    graze = np.zeros(len(o), bool)
    graze[hit_ref] = _grazing(tris64, tri_ref[hit_ref], o[hit_ref], d[hit_ref])
    only_dev = hit_dev & ~hit_ref  # the device's triangle must then be grazed
    graze[only_dev] = _grazing(tris64, tri_dev[only_dev], o[only_dev], d[only_dev])
    assert not np.any(differ & ~graze), f"{np.count_nonzero(differ & ~graze)} hit/miss disagreements"
    both = hit_ref & hit_dev
    same = both & (tri_dev == tri_ref)
    # t is ill-conditioned for rays nearly parallel to the triangle: scale by 1/|cos|
    tol[same] /= np.maximum(_cos_incidence(tris64[tri_ref[same]], d[same]), 1e-3)
    assert np.all(np.abs(t_dev[same] - t_ref[same]) <= tol[same]), "t out of tolerance"
    other = both & (tri_dev != tri_ref)
    if np.any(other):
        # allowed: a tie (the device's triangle is hit in float64 at the same t), a
        # reference hit that grazes its edge, or a device hit that grazes its own
        # triangle's edge within float32 reach (tiny triangles far from the origin)
        with np.errstate(all="ignore"):
            u, v, w, t_own = _barycentric(tris64[tri_dev[other]], o[other], d[other])
        tie = (np.abs(t_own - t_ref[other]) <= tol[other]) & (np.minimum(np.minimum(u, v), w) > -BARY_EDGE)
        dev_graze = _grazing(tris64, tri_dev[other], o[other], d[other]) & (t_own <= t_ref[other] + tol[other])
        ok = tie | graze[other] | dev_graze
        assert np.all(ok), f"{np.count_nonzero(~ok)} non-tied triangle mismatches"
    return np.count_nonzero(hit_ref)


def _ambiguous_any(tris64, o, d, tmax):
    """For one ray: is some triangle hit within float32 reach of an edge or of tmax?"""
    n = len(tris64)
    oo, dd = np.broadcast_to(o, (n, 3)), np.broadcast_to(d, (n, 3))
    with np.errstate(all="ignore"):
        u, v, w, t = _barycentric(tris64, oo, dd)
    near = np.isfinite(t) & (t > 0) & (t <= tmax * (1 + 1e-5) + 1e-5)
    grazed = _grazing(tris64, np.arange(n), oo, dd) & (np.minimum(np.minimum(u, v), w) > -0.5)
    inside = np.minimum(np.minimum(u, v), w) >= 0
    at_tmax = inside & (np.abs(t - tmax) <= 1e-5 * (np.abs(o).max() + tmax))
    return bool(np.any(near & grazed) or np.any(at_tmax))


def check_any(scene, tris64, o, d, rng):
    """Device any hit (traversal A) agrees with brute force for random tmax."""
    extent = float(np.ptp(tris64.reshape(-1, 3), axis=0).max())
    tmax = rng.uniform(0.0, 1.5 * extent, len(o)).astype(np.float32).astype(np.float64)
    ref = brute_any_hit(tris64, o, d, tmax)
    for traversal in ("skip", "ordered"):
        dev = render.any_hit(scene, o, d, tmax, traversal)
        for i in np.nonzero(dev != ref)[0]:
            assert _ambiguous_any(tris64, o[i], d[i], tmax[i]), f"any-hit ({traversal}) disagrees on ray {i}"
        assert np.count_nonzero(dev != ref) <= len(o) // 100
    assert np.count_nonzero(ref) > len(o) // 10, "test rays should hit often"


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_soups_both_traversals(seed):
    rng = np.random.default_rng(seed)
    tris = _scenes.random_soup(400, rng)
    mesh = _scenes.soup(tris)
    scene = _scenes.upload(mesh, builder=["sweep", "binned", "median"][seed - 1])
    tris64 = mesh.triangles.astype(np.float64)
    o, d = random_rays(tris64, 3000, rng)
    for traversal in ("ordered", "skip"):
        assert check_closest(scene, tris64, o, d, traversal) > 1000
    check_any(scene, tris64, o, d, rng)


def _shared_meshes():
    manifest = json.loads((SCENES / "manifest.json").read_text()) if (SCENES / "manifest.json").exists() else {}
    return [m["path"] for m in manifest.get("meshes", []) if "CornellBox-Empty" not in m["path"]]


MAX_TRIANGLES = 4000  # subsample big scenes so the float64 brute force stays fast


@requires_shared
@pytest.mark.parametrize("path", ["scenes/sibenik/sibenik.obj", "scenes/conference/conference.ply",
                                  "scenes/bunny/stanford-bunny.obj", "scenes/teapot/teapot.obj",
                                  "scenes/cornell-box/CornellBox-Original.obj", "scenes/suzanne/suzanne.obj"])
def test_shared_scenes_against_brute_force(path):
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(SCENES.parent / path)
    rng = np.random.default_rng(zlib.crc32(path.encode()))  # hash() is salted per process
    tris = mesh.triangles
    if len(tris) > MAX_TRIANGLES:
        tris = tris[np.sort(rng.choice(len(tris), MAX_TRIANGLES, replace=False))]
    sub = _scenes.soup(tris)
    scene = _scenes.upload(sub)
    tris64 = sub.triangles.astype(np.float64)
    o, d = random_rays(tris64, 2000, rng)
    for traversal in ("ordered", "skip"):
        check_closest(scene, tris64, o, d, traversal)
    check_any(scene, tris64, o, d, rng)


@requires_shared
@pytest.mark.parametrize("path", ["scenes/sibenik/sibenik.obj", "scenes/conference/conference.ply"])
def test_full_big_scenes_against_float64_flat_traversal(path):
    """The whole scene (no subsampling) against the float64 walk of the same flat tree."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.bvh_cache.reference import traverse_flat_batch
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(SCENES.parent / path)
    bvh = build_bvh(mesh.triangles)
    scene = render.upload_scene(None, mesh, bvh)
    tris64 = mesh.triangles.astype(np.float64)
    o, d = random_rays(tris64, 3000, np.random.default_rng(len(path)))
    leaf, t_ref = traverse_flat_batch(bvh.nodes, tris64[bvh.tri_order], o, d)
    tri_ref = np.where(leaf >= 0, np.asarray(bvh.tri_order)[np.maximum(leaf, 0)], -1)
    for traversal in ("ordered", "skip"):
        assert check_closest(scene, tris64, o, d, traversal, (tri_ref, t_ref)) > 900


def test_axis_parallel_rays_in_a_cube():
    """Rays along ±x, ±y, ±z from a grid that includes the faces, edges and corners."""
    scene = _scenes.upload(_scenes.soup(_scenes.box(1.0)))
    g = np.array([-1.0, -0.5, 0.0, 0.25, 1.0])
    pts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    origins, dirs, expect = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            d = np.zeros(3)
            d[axis] = sign
            for p in pts:
                if p[axis] == sign:  # on the face it moves toward: only a t = 0 hit
                    continue
                origins.append(p)
                dirs.append(d)
                expect.append(sign - p[axis] if sign > 0 else p[axis] + 1.0)
    o, d, expect = np.array(origins), np.array(dirs), np.array(expect)
    for traversal in ("ordered", "skip"):
        t, leaf, _ = render.closest_hit(scene, o, d, traversal)
        assert np.all(leaf != render.NO_HIT), "an axis-parallel ray slipped out of the closed cube"
        assert np.array_equal(t, expect.astype(np.float32))
    for traversal in ("skip", "ordered"):
        assert render.any_hit(scene, o, d, np.inf, traversal).all()
        assert not render.any_hit(scene, o, d, expect * 0.999, traversal).any()


def test_watertight_sphere_million_rays():
    """>= 10^6 rays from inside a closed sphere mesh, many through vertices and edges."""
    tris = _scenes.icosphere(5)
    scene = _scenes.upload(_scenes.soup(tris))
    rng = np.random.default_rng(7)
    n = 1_000_000
    o = rng.uniform(-0.5, 0.5, (n, 3))
    o[: n // 4] = 0.0  # from the centre, aimed exactly at vertices and edge midpoints
    verts = tris.reshape(-1, 3)
    k = n // 8
    d = rng.normal(size=(n, 3))
    d[:k] = verts[rng.integers(0, len(verts), k)]
    mids = 0.5 * (tris[:, 0] + tris[:, 1])
    d[k: 2 * k] = mids[rng.integers(0, len(mids), k)]
    d[2 * k: 3 * k] = verts[rng.integers(0, len(verts), k)] - o[2 * k: 3 * k]  # off-centre, at vertices
    for traversal in ("ordered", "skip"):
        t, leaf, _ = render.closest_hit(scene, o, d, traversal)
        assert np.count_nonzero(leaf == render.NO_HIT) == 0, "rays slipped through the closed sphere"
    assert render.any_hit(scene, o, d, np.inf).all()


@requires_shared
@pytest.mark.parametrize("name", ["conference", "sibenik"])
def test_traversals_identical_on_standard_camera_rays(name):
    """A and B return the same (t, leaf) bit for bit on every camera ray of the standard view."""
    import tomllib

    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.settings import RenderSettings, Tile
    from rayfarm.scene.camera import Camera
    from rayfarm.scene.mesh import load_mesh

    entry = tomllib.loads((SCENES / "cameras.toml").read_text())[name]
    mesh = load_mesh(SCENES.parent / entry["mesh"])
    scene = render.upload_scene(None, mesh, build_bvh(mesh.triangles))
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), entry["fov"])
    settings = RenderSettings(width=320, height=180, supersampling=2, samples=1, sampler="cosine")
    rays = render.export_rays(scene, camera, settings, Tile(0, 0, 320, 180))
    d = rays["primary_dir"]
    o = np.broadcast_to(rays["primary_origin"], d.shape)
    t_a, leaf_a, _ = render.closest_hit(scene, o, d, "skip")
    t_b, leaf_b, _ = render.closest_hit(scene, o, d, "ordered")
    assert np.array_equal(leaf_a, leaf_b) and np.array_equal(t_a, t_b)
    assert np.count_nonzero(leaf_a != render.NO_HIT) > len(d) // 2


def test_one_triangle_scene():
    """The root is the only leaf: both traversals must still test it."""
    scene = _scenes.upload(_scenes.soup([[(0, 0, 0), (1, 0, 0), (0, 1, 0)]]))
    o = np.array([[0.2, 0.2, 1.0], [2.0, 2.0, 1.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    for traversal in ("ordered", "skip"):
        t, _, tri = render.closest_hit(scene, o, d, traversal)
        assert list(tri) == [0, -1] and t[0] == 1.0
        assert list(render.any_hit(scene, o, d, np.inf, traversal)) == [True, False]
