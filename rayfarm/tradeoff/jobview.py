"""A job's frame as a tradeoff :class:`~rayfarm.tradeoff.measure.View`, at a fraction of its size.

The job's own scene (:func:`rayfarm.scene.instancing.load_scene` on that one frame),
camera on that frame, ``[render]`` settings and ``[bvh]`` builder, uploaded with the
farm's pipeline; only the resolution is scaled, and the albedo is grey 1 so that pixel
values are AO (the quantity the sampling settings control; a material albedo only
scales it).

Loading one frame, not the whole job, keeps a long mesh sequence from being read in
full. A sequence makes the farm use the two-level kernel (frames show different
meshes) even where one frame alone would not need it, so that is forced here too:
the measured kernel is the one the farm runs.
"""

import dataclasses

from rayfarm.errors import JobSpecError
from rayfarm.tradeoff.measure import View, prepare

FIXED_SAMPLING = {"target_error": 0.0}  # RenderSettings fields pinned while measuring


def scaled_size(width: int, height: int, scale: float) -> tuple:
    """(width, height) times ``scale``, rounded, at least one pixel each."""
    return max(1, round(width * scale)), max(1, round(height * scale))


def pick_frame(job, frame=None) -> int:
    """``frame`` if the job renders it (default: the job's first frame); else a JobSpecError."""
    if frame is None:
        return job.frames[0]
    if frame not in job.frames:
        shown = ", ".join(map(str, job.frames[:8])) + (", ..." if len(job.frames) > 8 else "")
        raise JobSpecError(f"--frame {frame} is not one of the job's frames ({shown})", source="tradeoff options")
    return frame


def farm_two_level(job) -> bool:
    """Whether the farm renders this job two-level although one frame alone might not:
    a mesh sequence over more than one frame."""
    return len(job.frames) > 1 and any(obj.is_sequence for obj in job.objects)


def fixed_sampling(settings) -> dict:
    """Overrides that keep each grid point at its own sample count: an adaptive error
    target, where the settings have one, would render until it is met instead."""
    names = {f.name for f in dataclasses.fields(settings)}
    return {name: value for name, value in FIXED_SAMPLING.items() if name in names}


def job_view(job, frame: int, scale: float, device=None):
    """(View, prepare_for) of ``frame`` at ``scale`` × the job's size on ``device``.

    ``prepare_for(builder)`` uploads the same scene built with another BVH builder, for
    :func:`rayfarm.tradeoff.measure.time_builders`.
    """
    from rayfarm.kernels import device as devmod
    from rayfarm.scene.instancing import load_scene

    meshes, layout = load_scene(dataclasses.replace(job, frames=[frame]), force_two_level=farm_two_level(job))
    dev = devmod.get_device(device)
    bins = int(job.bvh["bins"])

    def prepare_for(builder):
        return prepare(dev, meshes, builder, bins, bvh_layout=job.bvh.get("layout"))

    prepared, _ = prepare_for(job.bvh["builder"])
    width, height = scaled_size(job.render.width, job.render.height, scale)
    base = dataclasses.replace(job.render, width=width, height=height, albedo=1.0, **fixed_sampling(job.render))
    return View(job.name, prepared, layout, job.camera_at(frame), base, frame), prepare_for
