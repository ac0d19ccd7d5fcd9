"""Submitting a job: validate, store the scene by content hash, record the job.

Nothing is queued unless the whole spec is valid (``load_job`` raises
:class:`~rayfarm.errors.JobSpecError` listing every problem first) and the scene
loads. Workers need no shared filesystem: everything they read is in the job's
metadata (settings, one camera per frame, BVH settings) and the scene blob.
"""

import dataclasses

from rayfarm import queue as q
from rayfarm.scheduler.tiling import tile_count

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


def job_meta(job, scene_hash: str, max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> dict:
    """Everything the farm stores about a job, from a validated ``Job``."""
    s = job.render
    per_frame = tile_count(s.width, s.height, s.tile)
    builder = job.bvh.get("builder", "sweep")
    bins = int(job.bvh.get("bins", 32))
    return {
        "name": job.name,
        "priority": int(job.priority),
        "frames": [int(f) for f in job.frames],
        "settings": s.to_dict(),
        "cameras": {str(f): camera_record(job.camera_at(f)) for f in job.frames},
        "bvh": {"builder": builder, "bins": bins},
        "bvh_field": q.scene_bvh_field(scene_hash, builder, bins),
        "scene": scene_hash,
        "spec": job.to_dict(),
        "max_attempts": int(max_attempts),
        "tiles_per_frame": per_frame,
        "frames_total": len(job.frames),
        "tiles_total": per_frame * len(job.frames),
    }


def submit_job(farm: q.FarmQueue, job, mesh=None, max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> str:
    """Store the scene (once per content) and the job; return the job id.

    ``mesh`` defaults to loading ``job.mesh_paths``; any SceneError is raised before
    anything is written.
    """
    if max_attempts < 1:
        raise ValueError("max_attempts must be at least 1")
    if mesh is None:
        from rayfarm.scene.mesh import load_mesh

        mesh = load_mesh(job.mesh_paths)
    scene_hash = farm.put_scene(mesh.to_blob())
    return farm.submit(job_meta(job, scene_hash, max_attempts))
