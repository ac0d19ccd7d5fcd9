"""Submitting a job: validate, store each distinct mesh by content hash, record the job.

Nothing is queued unless the whole spec is valid (``load_job`` raises
:class:`~rayfarm.errors.JobSpecError` listing every problem first) and every mesh
loads (:func:`rayfarm.scene.instancing.load_scene`). Workers need no shared
filesystem: everything they read is in the job's metadata (settings, one camera per
frame, BVH settings, the :class:`~rayfarm.scene.instancing.SceneLayout` with every
frame's instances in float64) and the mesh blobs.
"""

import dataclasses

from rayfarm import queue as q
from rayfarm.tiling import tile_count

DEFAULT_MAX_ATTEMPTS = q.DEFAULT_MAX_ATTEMPTS


def camera_record(camera) -> dict:
    """A Camera as a JSON-safe dict (floats, lists)."""
    d = dataclasses.asdict(camera)
    return {
        "position": [float(x) for x in d["position"]],
        "look_at": [float(x) for x in d["look_at"]],
        "up": [float(x) for x in d["up"]],
        "fov": float(d["fov"]),
    }


def job_meta(job, layout, max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> dict:
    """Everything the farm stores about a job, from a validated ``Job`` and its layout
    (whose ``meshes`` are the stored blobs' hashes)."""
    s = job.render
    scene = q.scene_id(layout.meshes)
    per_frame = tile_count(s.width, s.height, s.tile)
    builder = job.bvh.get("builder", "sweep")
    bins = int(job.bvh.get("bins", 32))
    return {
        "name": job.name,
        "priority": int(job.priority),
        "frames": [int(f) for f in job.frames],
        "settings": s.to_dict(),
        "cameras": {str(f): camera_record(job.camera_at(f)) for f in job.frames},
        "bvh": {"builder": builder, "bins": bins, "layout": job.bvh.get("layout", "seed")},
        "bvh_field": q.scene_bvh_field(scene, builder, bins),
        "scene": layout.meshes[0],
        "scene_layout": layout.to_dict(),
        "spec": job.to_dict(),
        "max_attempts": int(max_attempts),
        "output_bases": output_bases(job),
        "tiles_per_frame": per_frame,
        "frames_total": len(job.frames),
        "tiles_total": per_frame * len(job.frames),
    }


def output_bases(job) -> list:
    """The job's frames' output paths relative to the output root, without extension:
    what two jobs must not share (the queue refuses a collision at submit)."""
    return [job.output_template.format(name=job.name, frame=int(f)) for f in job.frames]


def submit_job(farm: q.FarmQueue, job, scene=None, max_attempts: int = DEFAULT_MAX_ATTEMPTS,
               overwrite: bool = False) -> str:
    """Store each distinct mesh (once per content) and the job; return the job id.

    ``scene`` is ``(meshes, layout)`` from :func:`load_scene`, loaded here when not
    given; any SceneError is raised before anything is written. A job whose frames
    another job (not failed) writes is refused unless ``overwrite``.
    """
    if max_attempts < 1:
        raise ValueError("max_attempts must be at least 1")
    if scene is None:
        from rayfarm.scene.instancing import load_scene

        scene = load_scene(job)
    meshes, layout = scene
    blob_hashes = [farm.put_scene(mesh.to_blob()) for mesh in meshes]
    layout = dataclasses.replace(layout, meshes=blob_hashes)
    return farm.submit(job_meta(job, layout, max_attempts), overwrite=overwrite)
