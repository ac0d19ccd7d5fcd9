"""Measuring one view: converged references, the timed sampling grid, builder / traversal times.

A :class:`View` is what is measured: a prepared scene (the farm's pipeline,
:func:`rayfarm.kernels.pipeline.prepare_scene`), its layout, a camera, the frame and
base :class:`~rayfarm.kernels.settings.RenderSettings` (size, AO radius, traversal,
seed) with grey albedo 1, so a pixel's value is its AO and errors are in AO units (0..1).
Every render goes through :func:`rayfarm.kernels.pipeline.render_tiles` with the whole
frame as one tile where the tile buffer allows, then ``box_downsample``: the time is the
kernel's (enqueue to readback), without the farm's per-tile and queueing costs.

* :func:`render_reference`: the ``fibonacci`` sampler at ``rays_per_pixel`` AO
  directions per output pixel, as the mean of two renders with different seeds. Their
  difference gives the reference's own standard error, |a - b|/2 per pixel;
  :attr:`Reference.stderr` is its RMS over the pixels the reference covers.
* :func:`measure_grid`: every :class:`Config` (sampler × samples per subpixel × k):
  best-of-a-few seconds, rays traced, and RMSE, mean bias and 99th percentile |error|
  against a reference, over the pixels the reference covers.
* :func:`time_builders`: seconds of one configuration for each BVH builder × traversal
  (time only: they do not change the image beyond float ties).
"""

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from rayfarm.kernels.settings import RenderSettings
from rayfarm.limits import MAX_SEED, MAX_TILE_SUBPIXELS

SAMPLE_COUNTS = (1, 2, 4, 8, 16, 32, 64)  # AO samples per subpixel in the full grid
QUICK_SAMPLE_COUNTS = (1, 4, 16)
KS = (1, 2)  # supersampling factors in the grid
REF_SAMPLER = "fibonacci"  # unbiased and the lowest error per ray (docs/BENCHMARKS.md)
REF_RAYS_PER_PIXEL = 2048  # AO directions per output pixel, both seeds together
QUICK_REF_RAYS_PER_PIXEL = 512
REF_K = 4  # the "true" image's supersampling: above every k of the grid, so aliasing counts
REF_SEED_OFFSETS = (1000, 2000)  # reference seeds = the view's seed + these
REPEATS = 3  # renders per configuration; the best time is kept
LONG_RENDER_S = 1.0  # renders slower than this are repeated only twice


@dataclass(frozen=True)
class Config:
    """One point of the sampling grid."""

    sampler: str
    samples: int  # AO samples per subpixel
    supersampling: int  # k

    def label(self) -> str:
        """Short name for logs and plots: ``fibonacci n=16 k=2``."""
        return f"{self.sampler} n={self.samples} k={self.supersampling}"


@dataclass(frozen=True)
class View:
    """A scene, seen from one camera on one frame, with the settings every render starts from."""

    name: str
    prepared: object  # rayfarm.kernels.pipeline.PreparedScene
    layout: object  # rayfarm.scene.instancing.SceneLayout
    camera: object  # rayfarm.scene.camera.Camera
    base: RenderSettings  # width/height measured, radius, background, traversal, seed; albedo 1
    frame: int = 0

    def settings(self, config: Config, seed=None, traversal=None) -> RenderSettings:
        """The base settings with ``config``'s sampling (and another seed or traversal)."""
        k = config.supersampling
        return dataclasses.replace(
            self.base, sampler=config.sampler, samples=config.samples, supersampling=k,
            seed=self.base.seed if seed is None else seed,
            traversal=self.base.traversal if traversal is None else traversal,
            tile=tile_edge(self.base.width, self.base.height, k), albedo=1.0,
        )


def tile_edge(width: int, height: int, k: int) -> int:
    """The whole frame as one tile, unless its subpixels overflow one tile buffer."""
    if width * height * k * k <= MAX_TILE_SUBPIXELS:
        return max(width, height)
    return max(1, int(MAX_TILE_SUBPIXELS**0.5) // k)


def prepare(device, meshes, builder="sweep", bins=32, mesh_ids=None, bvh_layout=None):
    """(PreparedScene, BVH build seconds) for ``meshes``, each bottom level built with ``builder``
    and uploaded in ``bvh_layout``."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.bvh_cache.layouts import DEFAULT_LAYOUT
    from rayfarm.kernels.pipeline import prepare_scene

    built = []

    def bvh_for(mesh):
        bvh = build_bvh(mesh.local, builder, bins)
        built.append(bvh.build_seconds)
        return bvh

    prepared = prepare_scene(device, meshes, bvh_for, builder, bins, mesh_ids, bvh_layout or DEFAULT_LAYOUT)
    return prepared, sum(built)


# ------------------------------------------------------------------ rendering


def render_image(view: View, settings: RenderSettings):
    """(float32 (H, W, 4) downsampled image, kernel seconds, rays traced) of one render."""
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels.pipeline import render_tiles

    image, stats = render_tiles(view.prepared, view.layout, view.camera, settings, view.frame)
    return (box_downsample(image, settings.supersampling), sum(s.seconds for s in stats),
            sum(s.rays for s in stats))


@dataclass
class Reference:
    """A converged image: the mean of two independent renders, with its own noise."""

    image: np.ndarray  # float64 (H, W, 4), the mean of the two seeds' images
    mask: np.ndarray  # bool (H, W): pixels the reference covers (alpha > 0)
    stderr: float  # RMS over mask of |a - b|/2: the reference's standard error
    seconds: float
    per_subpixel: int  # AO samples per subpixel, per seed
    supersampling: int
    seeds: tuple

    @property
    def rays_per_pixel(self) -> int:
        """AO directions per output pixel, both seeds together."""
        return self.per_subpixel * len(self.seeds) * self.supersampling**2


def reference_seeds(seed: int) -> tuple:
    """Two seeds for a reference, distinct from ``seed`` (the renders it judges)."""
    return tuple((seed + offset) % (MAX_SEED + 1) for offset in REF_SEED_OFFSETS)


def render_reference(view: View, k: int = REF_K, rays_per_pixel: int = REF_RAYS_PER_PIXEL,
                     seeds=None) -> Reference:
    """The two-seed fibonacci reference at supersampling ``k``."""
    seeds = tuple(seeds or reference_seeds(view.base.seed))
    per_subpixel = max(1, rays_per_pixel // (len(seeds) * k * k))
    config = Config(REF_SAMPLER, per_subpixel, k)
    start = time.perf_counter()
    a, b = (render_image(view, view.settings(config, seed=s))[0].astype(np.float64) for s in seeds)
    mask = ((a[..., 3] + b[..., 3]) / 2.0) > 0
    # mean of two independent estimates: var(mean) = E[(a - b)^2] / 4
    half_diff = (a[..., 0] - b[..., 0])[mask] / 2.0
    stderr = float(np.sqrt(np.mean(half_diff**2))) if half_diff.size else 0.0
    return Reference((a + b) / 2.0, mask, stderr, time.perf_counter() - start, per_subpixel, k, seeds)


def errors(image, reference: Reference) -> dict:
    """RMSE, mean bias (image - reference) and 99th-percentile |error| of the AO over its mask."""
    diff = image[..., 0].astype(np.float64)[reference.mask] - reference.image[..., 0][reference.mask]
    if not diff.size:
        return dict(rmse=0.0, bias=0.0, p99=0.0)
    return dict(rmse=float(np.sqrt(np.mean(diff**2))), bias=float(np.mean(diff)),
                p99=float(np.percentile(np.abs(diff), 99)))


# ------------------------------------------------------------------- the grid


def grid(samplers, counts, ks=KS) -> list:
    """Every sampler × samples × k, as Configs (k outermost, then sampler, then samples)."""
    return [Config(s, int(n), int(k)) for k in ks for s in samplers for n in counts]


def warm_up(view: View, configs, traversals=None) -> None:
    """One cheap render per (sampler, k, traversal): OpenCL program builds are not render time."""
    seen = set()
    for c in configs:
        for traversal in traversals or (view.base.traversal,):
            key = (c.sampler, c.supersampling, traversal)
            if key not in seen:
                seen.add(key)
                render_image(view, view.settings(Config(c.sampler, 1, c.supersampling), traversal=traversal))


def time_configs(view: View, configs, repeats: int = REPEATS, traversal=None) -> dict:
    """{config: (image, rays, best seconds)}, the repeats interleaved.

    Every configuration renders once, then again in rounds that run each in turn, so a
    burst of other load on shared cores hits all of them alike. Best of ``repeats``
    for renders under LONG_RENDER_S, of at most 2 above (the long ones dominate the run
    time and are the least disturbed by a short burst). Images are deterministic: any
    run's will do.
    """
    settings = {c: view.settings(c, traversal=traversal) for c in configs}
    out = {c: render_image(view, s) for c, s in settings.items()}
    best = {c: seconds for c, (_, seconds, _) in out.items()}
    for round_ in range(repeats - 1):
        for c, s in settings.items():
            if round_ == 0 or best[c] < LONG_RENDER_S:
                best[c] = min(best[c], render_image(view, s)[1])
    return {c: (image, rays, best[c]) for c, (image, _, rays) in out.items()}


def measure_row(config: Config, seconds: float, rays: int, errs: dict) -> dict:
    """One row of numbers: the configuration, its cost and its errors."""
    from rayfarm.kernels import samplers

    return dict(sampler=config.sampler, samples=config.samples, supersampling=config.supersampling,
                used=samplers.samples_used(config.sampler, config.samples), seconds=seconds, rays=int(rays),
                mrays_per_s=rays / max(seconds, 1e-12) / 1e6, **errs)


def measure_grid(view: View, configs, reference_for, extra=None, keep=(), repeats: int = REPEATS, log=None):
    """(rows, {config: image for those in ``keep``}) for every configuration.

    ``reference_for(config)`` is the Reference its rmse / bias / p99 are taken against;
    ``extra`` = {column: Reference} adds the RMSE against each under that column name.
    Configurations are timed in groups of equal (k, samples), every sampler interleaved
    (:func:`time_configs`), so only one group's images are held at a time.
    """
    groups = {}
    for c in configs:
        groups.setdefault((c.supersampling, c.samples), []).append(c)
    rows, kept = [], {}
    for group in groups.values():
        for c, (image, rays, seconds) in time_configs(view, group, repeats).items():
            errs = errors(image, reference_for(c))
            errs.update({col: errors(image, ref)["rmse"] for col, ref in (extra or {}).items()})
            rows.append(measure_row(c, seconds, rays, errs))
            if c in keep:
                kept[c] = image
            if log:
                log(f"{view.name} {c.label():28s} {seconds:.3f} s  rmse {errs['rmse']:.4f}  bias {errs['bias']:+.4f}")
    order = {c: i for i, c in enumerate(configs)}
    rows.sort(key=lambda r: order[Config(r["sampler"], r["samples"], r["supersampling"])])
    return rows, kept


# ------------------------------------------------------- builders / traversals


def time_builders(view: View, config: Config, prepare_for, builders, traversals, repeats: int = REPEATS,
                  log=None) -> list:
    """Rows {builder, traversal, build_seconds, seconds, rays} of ``config`` for each pair.

    ``prepare_for(builder)`` gives (PreparedScene, build seconds) of the view's scene
    built with that builder. The sampling is fixed: only the time is compared.
    """
    rows = []
    for builder in builders:
        prepared, build_seconds = prepare_for(builder)
        built = dataclasses.replace(view, prepared=prepared)
        warm_up(built, [config], traversals)
        for traversal in traversals:
            _, rays, seconds = time_configs(built, [config], repeats, traversal)[config]
            rows.append(dict(builder=builder, traversal=traversal, build_seconds=build_seconds,
                             seconds=seconds, rays=int(rays)))
            if log:
                log(f"{view.name} {builder} / {traversal}: {seconds:.3f} s (build {build_seconds:.3f} s)")
    return rows
