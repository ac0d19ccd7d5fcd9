"""Rendering to an error target (rayfarm.kernels.adaptive and render_pass).

* the stop rule's statistics against a direct float64 computation;
* honesty: the measured RMSE against an independent converged reference (fixed-count
  fibonacci renders with other seeds, so nothing of the target path) is <= 1.2 E;
* invariance: a pixel's value and its error do not depend on the tiles;
* pixel jitter: the exported primary rays are the float64 reference's jittered ones,
  and jittered passes converge to the pixel-area average where centres alias.
"""

import pathlib
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.downsample import box_downsample
from rayfarm.kernels import adaptive, reference, render
from rayfarm.kernels.pipeline import prepare_scene, render_tiles
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from rayfarm.scene.instancing import SceneLayout
from rayfarm.scene.mesh import load_mesh

REPO = pathlib.Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
CORNELL = REPO / "examples" / "cornell-box" / "CornellBox-Original.obj"
CORNELL_CAMERA = Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0)


# ------------------------------------------------------------- statistics


def _pass_output(passes, ao, red=0.0):
    """One pass's compact output for the active pixels: AO per subpixel from ``ao``
    ((h, w) per pixel), red channel ``red``."""
    items = passes.items()
    py = items // (passes.w * passes.k) // passes.k
    px = items % (passes.w * passes.k) // passes.k
    out = np.zeros((len(items), 4), dtype=np.float32)
    out[:, 3] = np.asarray(ao)[py, px]
    out[:, 0] = red
    return out


def test_stderr_is_the_spread_of_four_block_means_plus_the_floor():
    rng = np.random.default_rng(3)
    passes = adaptive.PixelPasses(2, 3, 1, target=1e-9, limit=16, samples=4)
    values = rng.random((16, 2, 3)).astype(np.float32)
    for p in range(12):
        passes.add(p, _pass_output(passes, values[p]))
    v = values[:12].astype(np.float64).reshape(4, 3, 2, 3).mean(axis=1)  # 4 blocks of 3 passes
    want = np.sqrt(np.var(v, axis=0, ddof=1) / 4 + (adaptive.FLOOR / (12 * 4)) ** 2)
    np.testing.assert_allclose(passes.stderr(), want, rtol=1e-9)


def test_pixels_stop_at_the_target_or_the_cap_and_only_after_whole_rounds():
    passes = adaptive.PixelPasses(1, 2, 1, target=0.01, limit=8, samples=256)
    # pixel 0 is constant 0 (it stops at the floor 0.5/1024); pixel 1 alternates
    for p in range(3):
        passes.add(p, _pass_output(passes, [[0.0, 0.5 if p % 2 else 0.25]]))
        assert passes.active.tolist() == [0, 1]  # no decision inside a round
    passes.add(3, _pass_output(passes, [[0.0, 0.5]]))
    assert passes.active.tolist() == [1]
    for p in range(4, 8):
        passes.add(p, _pass_output(passes, [[0.0, 0.5 if p % 2 else 0.25]]))
    assert passes.active.size == 0  # the cap
    assert passes.n.tolist() == [4, 8]


def test_the_image_is_each_subpixels_mean_over_its_passes_with_the_error_channel():
    passes = adaptive.PixelPasses(1, 2, 2, target=1.0, limit=4, samples=4)
    for p in range(4):
        passes.add(p, _pass_output(passes, [[0.5, 0.25]], red=p))  # red varies by pass, AO constant
    image = passes.image()
    assert image.shape == (2, 4, 5)
    np.testing.assert_array_equal(image[..., 0], 1.5)
    np.testing.assert_array_equal(image[..., 3], 1.0)
    np.testing.assert_allclose(image[..., adaptive.ERROR_CHANNEL], adaptive.FLOOR / (4 * 16), rtol=1e-6)


def test_error_summary_counts_every_pixel():
    e = np.array([[0.0, 0.03], [0.04, 0.0]])
    s = adaptive.error_summary(e)
    assert s["error_rms"] == pytest.approx(0.025)
    assert s["error_mean"] == pytest.approx(0.0175)
    assert s["error_p95"] == pytest.approx(np.percentile(e, 95))


# ------------------------------------------------------------- on the device


@pytest.fixture(scope="module")
def cornell():
    mesh = load_mesh(CORNELL)
    return render.upload_scene(None, mesh, build_bvh(mesh.triangles, "sweep"))


def _image(scene, camera, settings):
    rgba, stats = render.render_tile(scene, camera, settings, Tile(0, 0, settings.width, settings.height))
    return box_downsample(rgba, settings.supersampling), stats


def _reference(scene, camera, settings, rays_per_pixel=2048):
    """Mean of two fixed-count fibonacci renders with seeds the target renders never use."""
    k = settings.supersampling
    ref = replace(settings, sampler="fibonacci", samples=rays_per_pixel // (k * k), target_error=0.0,
                  max_samples=RenderSettings().max_samples)
    a, _ = _image(scene, camera, replace(ref, seed=90001))
    b, _ = _image(scene, camera, replace(ref, seed=90002))
    return (a[..., :3].astype(np.float64) + b[..., :3]) / 2


def _rmse(image, ref):
    return float(np.sqrt(np.mean((image[..., :3] - ref) ** 2)))


CORNELL_VIEW = RenderSettings(width=64, height=48, supersampling=1, ao_radius=0.5, albedo=1.0, sampler="sobol",
                              samples=4, max_samples=4096, seed=7)


@pytest.mark.parametrize("k", [1, 2])
def test_target_error_is_honest_on_the_cornell_box(cornell, k):
    view = replace(CORNELL_VIEW, supersampling=k)
    ref = _reference(cornell, CORNELL_CAMERA, view)
    for target in (0.05, 0.02, 0.01):
        image, stats = _image(cornell, CORNELL_CAMERA, replace(view, target_error=target))
        assert image.shape[-1] == 5
        assert _rmse(image, ref) <= 1.2 * target, (k, target, _rmse(image, ref))


def test_target_error_is_honest_on_sibenik():
    cameras = SHARED / "scenes" / "cameras.toml"
    if not cameras.exists():
        pytest.skip(f"the shared scenes are not at {SHARED} (clone the repo beside ../shared)")
    entry = tomllib.loads(cameras.read_text())["sibenik"]
    mesh = load_mesh(SHARED / entry["mesh"])
    scene = render.upload_scene(None, mesh, build_bvh(mesh.triangles, "sweep"))
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
    view = replace(CORNELL_VIEW, width=48, height=36, ao_radius=float(entry["ao_radius"]))
    ref = _reference(scene, camera, view)
    for target in (0.05, 0.02, 0.01):
        image, _ = _image(scene, camera, replace(view, target_error=target))
        assert _rmse(image, ref) <= 1.2 * target, (target, _rmse(image, ref))


def test_a_lower_target_takes_more_rays_and_reports_a_lower_error(cornell):
    coarse, coarse_stats = _image(cornell, CORNELL_CAMERA, replace(CORNELL_VIEW, target_error=0.05))
    fine, fine_stats = _image(cornell, CORNELL_CAMERA, replace(CORNELL_VIEW, target_error=0.01))
    assert fine_stats.rays > 2 * coarse_stats.rays
    assert fine_stats.passes_mean > coarse_stats.passes_mean
    e_coarse = adaptive.error_summary(coarse[..., 4])["error_rms"]
    e_fine = adaptive.error_summary(fine[..., 4])["error_rms"]
    assert e_fine <= 0.01 < e_coarse <= 0.05


def _tiled(scene_mesh, settings, tile):
    mesh = scene_mesh
    prepared = prepare_scene(None, [mesh], lambda m: build_bvh(m.local, "sweep"))
    layout = SceneLayout.single(mesh.content_hash(), [0], len(mesh))
    image, stats = render_tiles(prepared, layout, CORNELL_CAMERA, replace(settings, tile=tile), 0)
    return image, sum(s.rays for s in stats)


def test_a_target_render_is_the_same_whatever_the_tiles():
    mesh = load_mesh(CORNELL)
    settings = replace(CORNELL_VIEW, width=40, height=30, supersampling=2, target_error=0.02, pixel_jitter=True)
    whole, rays_whole = _tiled(mesh, settings, 64)
    split, rays_split = _tiled(mesh, settings, 7)
    np.testing.assert_array_equal(whole, split)
    assert rays_whole == rays_split


def test_jittered_primary_rays_are_the_references(cornell):
    settings = replace(CORNELL_VIEW, width=8, height=6, supersampling=2, pixel_jitter=True, sampler="cosine")
    rays = render.export_rays(cornell, CORNELL_CAMERA, settings, Tile(0, 0, 8, 6))
    dirs = rays["primary_dir"].reshape(12, 16, 3)
    centred = render.export_rays(cornell, CORNELL_CAMERA, replace(settings, pixel_jitter=False), Tile(0, 0, 8, 6))
    assert np.abs(dirs - centred["primary_dir"].reshape(12, 16, 3)).max() > 1e-3  # they moved
    for px, py in [(0, 0), (3, 2), (7, 5)]:
        X, Y, want = reference.subpixel_rays(CORNELL_CAMERA, settings, px, py)
        got = dirs[Y, X]
        np.testing.assert_allclose(got, want, atol=2e-6)


def test_jittered_passes_converge_to_the_pixel_area_average_where_centres_alias(cornell):
    """At k = 1 a centre ray sees one point of each edge pixel: against the k = 8
    reference (the area average) its error stays at the aliasing floor however many
    samples it takes. Jittered passes sample the whole pixel and get under it."""
    view = replace(CORNELL_VIEW, width=48, height=36)
    area = _reference(cornell, CORNELL_CAMERA, replace(view, supersampling=8), rays_per_pixel=1024)
    centre, _ = _image(cornell, CORNELL_CAMERA, replace(view, target_error=0.005))
    jitter, _ = _image(cornell, CORNELL_CAMERA, replace(view, target_error=0.005, pixel_jitter=True))
    centre_rmse, jitter_rmse = _rmse(centre, area), _rmse(jitter, area)
    assert centre_rmse > 0.015  # the aliasing floor
    assert jitter_rmse < 0.6 * centre_rmse, (centre_rmse, jitter_rmse)
