"""The wide BVH layout on the device: the same hits as the seed layout, bit for bit, and
as the float64 brute force.

Both layouts come from the same builder tree (bvh_cache/wide.py collapses it), and the
wide walk keys a hit by its triangle's own box as the seed walk keys it by the leaf's,
so closest hits (t and leaf) and any-hit answers must be identical on every ray, and
rendered tiles must be identical bit for bit. The seed layout is checked against the
brute force in test_intersect.py; the wide layout is checked against it here too.
"""

import tomllib

import numpy as np
import pytest

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.kernels import render
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from tests.conftest import SCENES, requires_shared
from tests.kernels import _scenes
from tests.kernels.test_intersect import check_any, check_closest, random_rays


def _both(mesh, builder="sweep"):
    """(seed scene, wide scene) over one build of ``mesh``."""
    bvh = build_bvh(mesh.triangles, builder)
    return render.upload_scene(None, mesh, bvh), render.upload_scene(None, mesh, bvh, "wide")


def _assert_same_hits(seed, wide, o, d, tmax):
    """Closest (t, leaf) of seed B and A equal the wide walk's; any hit likewise."""
    t_w, leaf_w, _ = render.closest_hit(wide, o, d)
    for traversal in ("ordered", "skip"):
        t_s, leaf_s, _ = render.closest_hit(seed, o, d, traversal)
        assert np.array_equal(leaf_s, leaf_w), f"{np.count_nonzero(leaf_s != leaf_w)} leaves differ ({traversal})"
        assert np.array_equal(t_s, t_w), traversal
    any_w = render.any_hit(wide, o, d, tmax)
    for traversal in ("skip", "ordered"):
        assert np.array_equal(render.any_hit(seed, o, d, tmax, traversal), any_w), traversal
    return leaf_w


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_soups_match_the_seed_layout_and_brute_force(seed):
    rng = np.random.default_rng(seed)
    mesh = _scenes.soup(_scenes.random_soup(400, rng))
    scene_seed, scene_wide = _both(mesh, ["sweep", "binned", "median"][seed - 1])
    tris64 = mesh.triangles.astype(np.float64)
    o, d = random_rays(tris64, 3000, rng)
    tmax = rng.uniform(0.0, 2.0, len(o))
    leaf = _assert_same_hits(scene_seed, scene_wide, o, d, tmax)
    assert np.count_nonzero(leaf != render.NO_HIT) > 1000
    assert check_closest(scene_wide, tris64, o, d, "ordered") > 1000
    check_any(scene_wide, tris64, o, d, rng)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 17])
def test_tiny_meshes(n):
    """A root that is itself a leaf (n <= 4), and a root with one or two levels."""
    rng = np.random.default_rng(n)
    mesh = _scenes.soup(_scenes.random_soup(n, rng))
    scene_seed, scene_wide = _both(mesh)
    o, d = random_rays(mesh.triangles.astype(np.float64), 2000, rng)
    leaf = _assert_same_hits(scene_seed, scene_wide, o, d, np.full(len(o), 1.5))
    assert np.count_nonzero(leaf != render.NO_HIT) > 100


def test_coplanar_overlapping_triangles_tie_to_the_same_leaf():
    """Twenty copies of one square: every hit is a tie in t, broken by the smaller leaf."""
    square = np.array(_scenes.floor_square(1.0))
    mesh = _scenes.soup(np.concatenate([square] * 20))
    scene_seed, scene_wide = _both(mesh)
    rng = np.random.default_rng(5)
    o = np.c_[rng.uniform(-1, 1, 5000), np.full(5000, 2.0), rng.uniform(-1, 1, 5000)]
    d = np.c_[rng.normal(0, 0.1, 5000), -np.ones(5000), rng.normal(0, 0.1, 5000)]
    leaf = _assert_same_hits(scene_seed, scene_wide, o, d, np.full(5000, 3.0))
    assert np.count_nonzero(leaf != render.NO_HIT) > 4000


def test_axis_parallel_rays_in_a_cube():
    """Rays along +-x, +-y, +-z through faces, edges and corners of a closed cube."""
    mesh = _scenes.soup(_scenes.box(1.0))
    scene_seed, scene_wide = _both(mesh)
    g = np.array([-1.0, -0.5, 0.0, 0.25, 1.0])
    pts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    o, d = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            step = np.zeros(3)
            step[axis] = sign
            keep = pts[:, axis] != sign
            o.append(pts[keep])
            d.append(np.broadcast_to(step, (int(keep.sum()), 3)))
    o, d = np.concatenate(o), np.concatenate(d)
    leaf = _assert_same_hits(scene_seed, scene_wide, o, d, np.full(len(o), np.inf))
    assert np.all(leaf != render.NO_HIT)


def test_watertight_sphere_from_inside():
    """2e5 rays from inside a closed icosphere, many aimed at its vertices: none escapes."""
    tris = _scenes.icosphere(5)
    scene_seed, scene_wide = _both(_scenes.soup(tris))
    rng = np.random.default_rng(11)
    n = 200_000
    o = rng.uniform(-0.5, 0.5, (n, 3))
    o[: n // 4] = 0.0
    d = rng.normal(size=(n, 3))
    verts = tris.reshape(-1, 3)
    d[: n // 4] = verts[rng.integers(0, len(verts), n // 4)]
    leaf = _assert_same_hits(scene_seed, scene_wide, o, d, np.full(n, np.inf))
    assert np.count_nonzero(leaf == render.NO_HIT) == 0


def test_rendered_tiles_are_identical_to_the_seed_layout():
    """render_tile on the Cornell box: every channel of every subpixel, both layouts."""
    from rayfarm.scene.mesh import load_mesh
    from tests.conftest import REPO

    mesh = load_mesh(REPO / "examples/cornell-box/CornellBox-Original.obj")
    scene_seed, scene_wide = _both(mesh)
    camera = Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0)
    for settings in (RenderSettings(width=48, height=40, supersampling=2, samples=8, sampler="cosine", ao_radius=0.5),
                     RenderSettings(width=40, height=32, supersampling=1, samples=4, sampler="sobol",
                                    target_error=0.05, max_samples=64)):
        a, _ = render.render_tile(scene_seed, camera, settings, Tile(0, 0, settings.width, settings.height))
        b, _ = render.render_tile(scene_wide, camera, settings, Tile(0, 0, settings.width, settings.height))
        assert np.array_equal(a, b)


@requires_shared
@pytest.mark.parametrize("name", ["sibenik", "conference"])
def test_standard_views_match_the_seed_layout(name):
    """Every camera ray and AO ray of the standard view (whole scene), both layouts."""
    from rayfarm.scene.mesh import load_mesh

    entry = tomllib.loads((SCENES / "cameras.toml").read_text())[name]
    mesh = load_mesh(SCENES.parent / entry["mesh"])
    scene_seed, scene_wide = _both(mesh)
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), entry["fov"])
    settings = RenderSettings(width=160, height=90, supersampling=1, samples=4, sampler="cosine",
                              ao_radius=float(entry["ao_radius"]))
    rays = render.export_rays(scene_seed, camera, settings, Tile(0, 0, 160, 90))
    d = rays["primary_dir"]
    o = np.broadcast_to(rays["primary_origin"], d.shape)
    leaf = _assert_same_hits(scene_seed, scene_wide, o, d, np.full(len(d), np.inf))
    assert np.count_nonzero(leaf != render.NO_HIT) > len(d) // 2
    ao = _assert_same_hits(scene_seed, scene_wide, rays["ao_origin"], rays["ao_dir"], rays["ao_tmax"])
    assert len(ao) == len(rays["ao_dir"])


def test_two_level_frames_are_identical_to_the_seed_layout():
    """Instances (rotated, scaled, mirrored) of two meshes over wide bottom levels: the frame
    renders bit for bit as over seed bottom levels (the top level is seed-laid in both)."""
    from rayfarm.kernels.pipeline import prepare_scene, render_tiles
    from tests.kernels.test_two_level import TEAPOT, load_mesh, mixed_instances

    meshes, layout, camera = mixed_instances(load_mesh(TEAPOT))
    settings = RenderSettings(width=40, height=28, supersampling=2, samples=6, sampler="cosine", ao_radius=40.0,
                              seed=9, tile=16)
    images = [render_tiles(prepare_scene(None, meshes, lambda m: build_bvh(m.local), bvh_layout=name), layout,
                           camera, settings, 2)[0] for name in ("seed", "wide")]
    assert np.count_nonzero(images[0][..., :3].sum(axis=-1) > 0) > 0.2 * images[0][..., 0].size  # mostly hits
    assert images[0].tobytes() == images[1].tobytes()
