"""One whole trade-off study of a job's frame: the steps of ``rayfarm tradeoff``, in order.

``run_study`` = warm up → reference → grid (with the job's own settings as one more
row) → predictions → Pareto front → recommendation → builder / traversal times at the
recommended sampling → the images for the error maps. Every error is against one
reference at k = ``REF_K`` (or the job's k, if higher): what the image should be, so the
aliasing of a low k counts, as it does in the user's frames. The result is a plain
:class:`Study`; :mod:`rayfarm.tradeoff.report` writes it.
"""

import time
from dataclasses import dataclass, field

from rayfarm.limits import MAX_SUPERSAMPLING
from rayfarm.tradeoff import measure
from rayfarm.tradeoff.measure import Config
from rayfarm.tradeoff.pareto import pareto_front
from rayfarm.tradeoff.recommend import Recommendation, add_predictions, pixel_ratio, recommend

QUICK_REPEATS = 2  # a quick study keeps the best of two renders (the first may pay a JIT)


@dataclass
class Study:
    """Everything one study measured and chose."""

    name: str
    frame: int
    scale: float
    width: int  # measured size
    height: int
    full_width: int  # the job's size
    full_height: int
    frames: int  # frames in the job
    job_settings: object  # the job's RenderSettings
    builder: str  # the job's BVH builder
    device: str
    quick: bool
    reference: measure.Reference
    rows: list
    front: list  # indices into rows, fastest first
    current: int  # the row of the job's own sampling settings
    recommendation: Recommendation
    builders: list = field(default_factory=list)  # time_builders rows, with predictions
    maps: dict = field(default_factory=dict)  # title -> AO image (H, W) for the error maps
    seconds: float = 0.0  # the whole study, wall clock

    @property
    def recommended(self) -> dict:
        """The recommended row."""
        return self.rows[self.recommendation.index]


def job_config(settings) -> Config:
    """The sampling configuration of a job's ``[render]`` settings."""
    return Config(settings.sampler, settings.samples, settings.supersampling)


def study_configs(settings, quick: bool) -> list:
    """The grid (every registered sampler × sample counts × KS), plus the job's own
    configuration when the grid lacks it."""
    from rayfarm.kernels.samplers import SAMPLERS

    counts = measure.QUICK_SAMPLE_COUNTS if quick else measure.SAMPLE_COUNTS
    configs = measure.grid(tuple(SAMPLERS), counts, measure.KS)
    own = job_config(settings)
    return configs if own in configs else configs + [own]


def reference_k(configs) -> int:
    """The reference's k: above every measured k, so each one's aliasing is measured."""
    return min(MAX_SUPERSAMPLING, max(measure.REF_K, max(c.supersampling for c in configs)))


def run_study(view, prepare_for, job, scale: float, budget=None, target=None, quick=False, log=None) -> Study:
    """Measure ``view`` (a job's frame at ``scale``, :func:`rayfarm.tradeoff.jobview.job_view`)
    and choose settings for ``budget`` (s/frame), ``target`` (RMSE) or the current cost."""
    from rayfarm.kernels import device as devmod

    start = time.perf_counter()
    log = log or (lambda msg: None)
    configs = study_configs(job.render, quick)
    own = job_config(job.render)
    ref, rows, kept = measure_rows(view, configs, {own}, quick, log)
    ratio = pixel_ratio(job.render.width, job.render.height, view.base.width, view.base.height)
    add_predictions(rows, ratio, len(job.frames))
    front = pareto_front(rows, "seconds", "rmse")
    current = configs.index(own)
    mark_rows(rows, front, current)
    rec = recommend(rows, front, budget=budget, target=target, current=current)
    chosen = row_config(rows[rec.index])
    builders = builder_rows(view, chosen, prepare_for, QUICK_REPEATS if quick else measure.REPEATS, log)
    add_predictions(builders, ratio, len(job.frames))
    return Study(
        name=job.name, frame=view.frame, scale=scale, width=view.base.width, height=view.base.height,
        full_width=job.render.width, full_height=job.render.height, frames=len(job.frames),
        job_settings=job.render, builder=job.bvh["builder"],
        device=devmod.describe(view.prepared.buffers.device), quick=quick, reference=ref, rows=rows,
        front=front, current=current, recommendation=rec, builders=builders,
        maps=error_map_images(view, own, chosen, kept), seconds=time.perf_counter() - start,
    )


def measure_rows(view, configs, keep, quick: bool, log):
    """(reference, rows, kept images): warm-up, the reference, then every configuration."""
    measure.warm_up(view, configs)
    rays = measure.QUICK_REF_RAYS_PER_PIXEL if quick else measure.REF_RAYS_PER_PIXEL
    ref = measure.render_reference(view, reference_k(configs), rays)
    log(f"reference: fibonacci k={ref.supersampling}, {ref.rays_per_pixel} AO directions per pixel, "
        f"{ref.seconds:.1f} s, RMS standard error {ref.stderr:.5f}")
    repeats = QUICK_REPEATS if quick else measure.REPEATS
    rows, kept = measure.measure_grid(view, configs, lambda c: ref, keep=keep, repeats=repeats, log=log)
    return ref, rows, kept


def mark_rows(rows, front, current: int) -> None:
    """Flag each row ``pareto`` (on the front) and ``current`` (the job's settings), in place."""
    on_front = set(front)
    for i, row in enumerate(rows):
        row["pareto"] = i in on_front
        row["current"] = i == current


def row_config(row) -> Config:
    """The configuration a row measured."""
    return Config(row["sampler"], row["samples"], row["supersampling"])


def builder_rows(view, config, prepare_for, repeats: int, log) -> list:
    """Seconds of ``config`` for every registered BVH builder × traversal."""
    from rayfarm.bvh_cache.builders import BUILDERS
    from rayfarm.kernels.features import TRAVERSALS

    return measure.time_builders(view, config, prepare_for, tuple(BUILDERS), tuple(TRAVERSALS), repeats, log)


def error_map_images(view, own: Config, chosen: Config, kept) -> dict:
    """{title: AO image} of the job's settings and the recommended ones (rendered again
    if it was not kept: images are deterministic)."""
    chosen_image = kept[chosen] if chosen in kept else measure.render_image(view, view.settings(chosen))[0]
    return {f"current {own.label()}": kept[own][..., 0], f"recommended {chosen.label()}": chosen_image[..., 0]}
