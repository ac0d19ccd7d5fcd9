"""Accumulation: the device's pixel sums against float64 sums of the same samples.

Where sums happen, and what this group measures:

* the AO estimator loop, ``rf_ambient_occlusion`` in rayfarm/kernels/render.cl: ring
  and ring-jittered sum the weights of occluded directions, uniform the weights
  ``2 cos(theta) / n`` of unoccluded ones, the count samplers (cosine, fibonacci,
  sobol) count unoccluded directions. Measured here, for every sampler at
  ``samples`` in {64, 1024, 4096} and supersampling ``k`` in {1, 4, 16};
* the box downsample (rayfarm/downsample.py) and the error-target passes
  (rayfarm/kernels/adaptive.py) already sum in float64 on the host; the downsample
  is part of every pixel measured here.

The measurement uses the real kernels end to end. ``render_tile`` renders a small
frame of the Cornell box (grey albedo 1, so a pixel is its AO); ``export_rays``
gives the exact AO rays it traced; ``any_hit`` on them gives each ray's occlusion
flag; the float64 estimator of :mod:`rayfarm.kernels.samplers` (its reference
weights, summed in float64) over those flags, box-filtered in float64, is the
reference pixel. Figure: max |device - float64| over the frame's pixels, and the
same per subpixel (the kernel's own sum, before the float64 downsample). AO is in
[0, 1] and the weights sum to 1, so the absolute error is also the error relative
to full scale; the threshold is 1e-6.

Before the fix the loop was a plain float32 ``acc +=``: it drifted with the sample
count, up to 5.4e-6 (ring, ring-jittered) and 2.7e-6 (uniform) per subpixel at 4096
samples, 1.3e-6 per pixel at k = 4. Each row also replays that loop on the same terms
(float32 weights added in sample order; it reproduces the old kernel's figures
exactly), so the drift that the fix removes stays visible. The loop now sums weights
with Kahan compensation and counts in an integer: every sampler is within a couple of
float32 roundings (< 1e-7) of the float64 sum.
"""

import time

import numpy as np

from extremes import Row

SAMPLERS = ("ring", "ring-jittered", "cosine", "uniform", "fibonacci", "sobol")
SAMPLES = (64, 1024, 4096)
KS = (1, 4, 16)
THRESHOLD = 1e-6
# Output pixels per frame for each k: about 256 subpixels (1024 at k = 16), so one
# case is at most ~4M AO rays.
FRAME_FOR_K = {1: (16, 16), 2: (8, 8), 4: (4, 4), 16: (2, 2)}
COMMAND = ".venv/bin/python bench/bench_extremes.py --only accumulation"


def cornell():
    """(mesh, SceneBuffers) of examples/cornell-box, uploaded once."""
    from pathlib import Path

    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels import render
    from rayfarm.scene.mesh import load_mesh

    path = Path(__file__).resolve().parents[2] / "examples" / "cornell-box" / "CornellBox-Original.obj"
    mesh = load_mesh(path)
    return mesh, render.upload_scene(None, mesh, build_bvh(mesh.triangles))


def camera():
    """The tests' Cornell-box view (tests/kernels/test_render.py)."""
    from rayfarm.scene.camera import Camera

    return Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0)


def case_settings(sampler: str, samples: int, k: int):
    """Render settings of one case: a whole small frame, grey albedo 1, AO radius 0.5."""
    from rayfarm.kernels.settings import RenderSettings

    width, height = FRAME_FOR_K.get(k, (max(1, 16 // k), max(1, 16 // k)))
    return RenderSettings(width=width, height=height, supersampling=k, samples=samples, sampler=sampler,
                          ao_radius=0.5, albedo=1.0, seed=7)


def hit_weights(settings, hit) -> np.ndarray:
    """float64 (hits, n) reference weights of each hit subpixel's samples, in the
    order ``export_rays`` lists them (:func:`rayfarm.kernels.samplers.local_directions`)."""
    from rayfarm.kernels import samplers

    k = settings.supersampling
    ws = settings.width * k
    rows = []
    for idx in np.flatnonzero(hit):
        Y, X = divmod(int(idx), ws)
        key = samplers.subpixel_key(settings.seed % 2**32, 0, X, Y, k)
        rows.append(samplers.local_directions(settings.sampler, settings.samples, key)[1])
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)


def estimates(estimator: str, weights, occluded) -> tuple:
    """(float64, plain float32 loop) AO per row of (hits, n) weights and flags.

    The float64 one is the reference: numpy's float64 sum of the reference weights.
    The other replays the estimator loop before compensation: float32 weights added
    one at a time in sample order (``acc += w``), the arithmetic render.cl used to do.
    """
    free = ~occluded
    if estimator == "count":
        count = free.sum(axis=1)
        plain = count.astype(np.float32) / np.float32(weights.shape[1])
        return count / weights.shape[1], plain.astype(np.float64)
    terms = np.where(occluded if estimator == "occluded-weight" else free, weights, 0.0)
    exact = terms.sum(axis=1)
    acc = np.zeros(len(terms), dtype=np.float32)
    for column in terms.astype(np.float32).T:
        acc += column
    if estimator == "occluded-weight":
        return np.maximum(0.0, 1.0 - exact), np.maximum(np.float32(0.0), np.float32(1.0) - acc).astype(np.float64)
    return exact, acc.astype(np.float64)


def measure(scene, sampler: str, samples: int, k: int, settings=None) -> dict:
    """Device vs float64 for one (sampler, samples, k).

    Returns the max abs error per output pixel and per subpixel, the same for the
    plain float32 loop replayed on the same terms (``plain_*``: what the kernel did
    before the fix), the rays traced, and whether the count samplers' counts agree
    exactly (a check that ``any_hit`` saw the rays as ``render_tile`` did).
    """
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels import render, samplers
    from rayfarm.kernels.settings import Tile

    settings = settings or case_settings(sampler, samples, k)
    cam = camera()
    tile = Tile(0, 0, settings.width, settings.height)
    rgba, _ = render.render_tile(scene, cam, settings, tile)
    rays = render.export_rays(scene, cam, settings, tile)
    _, leaf, _ = render.closest_hit(scene, np.broadcast_to(rays["primary_origin"], rays["primary_dir"].shape),
                                    rays["primary_dir"], traversal=settings.traversal)
    hit = leaf != render.NO_HIT
    used = samplers.samples_used(sampler, samples)
    if len(rays["ao_dir"]) != int(hit.sum()) * used:
        raise AssertionError(f"{len(rays['ao_dir'])} AO rays for {int(hit.sum())} hits x {used} samples")
    occluded = render.any_hit(scene, np.c_[rays["ao_origin"], rays["ao_tmax"]], rays["ao_dir"]).reshape(-1, used)
    estimator = samplers.get_sampler(sampler).estimator
    exact, plain = estimates(estimator, hit_weights(settings, hit), occluded)
    shape = (settings.height * k, settings.width * k)
    ref_sub, plain_sub = np.zeros(hit.size), np.zeros(hit.size)
    ref_sub[hit], plain_sub[hit] = exact, plain
    ref_sub, plain_sub = ref_sub.reshape(shape), plain_sub.reshape(shape)
    dev_sub = rgba[..., 0].astype(np.float64)

    def pixels(sub):  # the worker's box downsample (float64 mean, float32 result)
        return box_downsample(sub.astype(np.float32)[..., None], k)[..., 0].astype(np.float64)

    ref_px = ref_sub.reshape(settings.height, k, settings.width, k).mean(axis=(1, 3))
    dev_px = box_downsample(rgba, k)[..., 0].astype(np.float64)
    hits = hit.reshape(shape)
    return {
        "sampler": sampler, "samples": samples, "used": used, "k": k,
        "pixels": settings.width * settings.height, "subpixels": int(hit.size),
        "ao_rays": int(occluded.size), "mean_ao": float(ref_px.mean()),
        "max_pixel": float(np.max(np.abs(dev_px - ref_px))),
        "max_subpixel": float(np.max(np.abs(dev_sub - ref_sub))),
        "plain_pixel": float(np.max(np.abs(pixels(plain_sub) - ref_px))),
        "plain_subpixel": float(np.max(np.abs(plain_sub - ref_sub))),
        "counts_agree": estimator != "count" or bool(np.array_equal(np.rint(dev_sub[hits] * used),
                                                                      np.rint(ref_sub[hits] * used))),
    }


def measure_all(scene, samplers=SAMPLERS, samples=SAMPLES, ks=KS) -> list:
    """:func:`measure` for every combination, in order."""
    return [measure(scene, s, n, k) for s in samplers for n in samples for k in ks]


def rows_of(results: list, quick: bool) -> list:
    """One Row per sampler: the worst case over its (samples, k) grid, the grid in notes."""
    rows = []
    for sampler in dict.fromkeys(r["sampler"] for r in results):
        mine = [r for r in results if r["sampler"] == sampler]
        worst = max(mine, key=lambda r: r["max_pixel"])
        plain = max(mine, key=lambda r: r["plain_subpixel"])
        grid = ", ".join(f"n={r['samples']}{'' if r['used'] == r['samples'] else '(' + str(r['used']) + ')'} "
                         f"k={r['k']}: {r['max_pixel']:.1e}" for r in mine)
        agree = all(r["counts_agree"] for r in mine)
        rows.append(Row(
            case=f"accumulation: {sampler}, samples {'/'.join(str(n) for n in sorted({r['samples'] for r in mine}))}, "
                 f"k {'/'.join(str(k) for k in sorted({r['k'] for r in mine}))}",
            figure=f"max |device - float64| {worst['max_pixel']:.1e} per pixel, "
                   f"{max(r['max_subpixel'] for r in mine):.1e} per subpixel; "
                   f"plain float32 loop (before the fix): {plain['plain_subpixel']:.1e} per subpixel "
                   f"(n={plain['samples']}, k={plain['k']})",
            threshold=f"<= {THRESHOLD:.0e} (AO full scale 1)",
            passed=agree and all(r["max_pixel"] <= THRESHOLD and r["max_subpixel"] <= THRESHOLD for r in mine),
            command=COMMAND + (" --quick" if quick else ""),
            notes=f"Cornell box, ao_radius 0.5, {sum(r['ao_rays'] for r in mine):,} AO rays rendered, exported and "
                  f"re-traced by any_hit; per pixel {grid}"
                  + ("" if agree else "; COUNTS DISAGREE with any_hit (the flags are not the kernel's)"),
        ))
    return rows


def run(quick: bool) -> list:
    """Rows of the group: one per sampler (quick: samples 64/1024, k 1/4)."""
    t0 = time.perf_counter()
    _, scene = cornell()
    grid = dict(samples=(64, 1024), ks=(1, 4)) if quick else {}
    results = measure_all(scene, **grid)
    rows = rows_of(results, quick)
    rows[-1].notes += f"; group {time.perf_counter() - t0:.0f} s"
    return rows
