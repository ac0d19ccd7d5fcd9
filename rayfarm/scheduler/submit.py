"""Submitting a job: validate, store each distinct mesh by content hash, record the job.

Nothing is queued unless the whole spec is valid (``load_job`` raises
:class:`~rayfarm.errors.JobSpecError` listing every problem first), every mesh
loads (:func:`rayfarm.scene.instancing.load_scene`) within
:data:`~rayfarm.limits.MAX_SCENE_TRIANGLES`, and every mesh blob fits the Redis
server's ``maxmemory`` (:class:`~rayfarm.errors.QueueError`, checked before its
chunks are written: :mod:`rayfarm.queue.scenes`). A refused blob leaves nothing
half-written; the blobs of a job's earlier meshes, stored whole, go with ``rayfarm gc``
an hour later if no job names them. Workers need no shared
filesystem: everything they read is in the job's metadata (settings, one camera per
frame, BVH settings, the :class:`~rayfarm.scene.instancing.SceneLayout` with every
frame's instances in float64) and the mesh blobs.

Frames are not overwritten silently: a job whose frames' files exist under the output
root is refused (:class:`~rayfarm.errors.OutputError`, exit 7) before anything is
stored, unless it may overwrite (``--overwrite``, or ``[output] overwrite = true``).
That choice is stored in the job's spec (its ``output_options``), where the scheduler
that writes the frames reads it.
"""

import dataclasses

from rayfarm import queue as q
from rayfarm.limits import check_scene_triangles
from rayfarm.metadata import camera_record  # noqa: F401 - the job's cameras, as frame headers show them
from rayfarm.tiling import tile_count

DEFAULT_MAX_ATTEMPTS = q.DEFAULT_MAX_ATTEMPTS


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


def mesh_name(mesh) -> str:
    """A mesh as messages name it: its first source file, else its content hash."""
    return f"mesh {mesh.sources[0]}" if mesh.sources else f"mesh {mesh.content_hash()[:12]}"


def with_overwrite(job, overwrite: bool):
    """``job``, with ``--overwrite`` recorded in its ``[output]`` options when given."""
    if not overwrite or job.output_options["overwrite"]:
        return job
    return dataclasses.replace(job, output_options={**job.output_options, "overwrite": True})


def submit_job(farm: q.FarmQueue, job, scene=None, max_attempts: int = DEFAULT_MAX_ATTEMPTS,
               overwrite: bool = False) -> str:
    """Store each distinct mesh (once per content) and the job; return the job id.

    ``scene`` is ``(meshes, layout)`` from :func:`load_scene`, loaded here when not
    given; any SceneError is raised before anything is written. Unless ``overwrite``
    (or the job's ``[output] overwrite``), a job whose frames another job (not failed)
    writes is refused (JobSpecError), and so is one whose frames' files exist already
    (OutputError).
    """
    from rayfarm.scheduler.output import refuse_existing_frames

    if max_attempts < 1:
        raise ValueError("max_attempts must be at least 1")
    job = with_overwrite(job, overwrite)
    overwrite = job.output_options["overwrite"]
    refuse_existing_frames(job)
    if scene is None:
        from rayfarm.scene.instancing import load_scene

        scene = load_scene(job)
    meshes, layout = scene
    for mesh in meshes:
        check_scene_triangles(len(mesh), mesh_name(mesh))
    # one blob at a time: the manifest records the triangles, for the workers' memory check
    blob_hashes = [farm.put_scene(mesh.to_blob(), triangles=len(mesh)) for mesh in meshes]
    layout = dataclasses.replace(layout, meshes=blob_hashes)
    return farm.submit(job_meta(job, layout, max_attempts), overwrite=overwrite)
