"""What a rendered image's header says about how it was made: the ``rayfarm:*`` keys.

One definition for a job's frames (:meth:`rayfarm.scheduler.service.Scheduler.frame_metadata`)
and for ``render-still`` (:mod:`rayfarm.kernels.commands`), so a still carries the same
keys as a farm frame:

``rayfarm:job``
    the job id; :data:`STILL_JOB` for a still
``rayfarm:name``
    the job name; a still's output file name without its extension
``rayfarm:frame``
    the frame number
``rayfarm:settings``, ``rayfarm:camera``, ``rayfarm:bvh``
    compact JSON: the render settings (``RenderSettings.to_dict()``), the frame's camera
    (position, look_at, up, fov) and the BVH (builder, bins, layout)
``rayfarm:scene``
    sha256 of the (first) mesh's blob, the hash the farm stores it under
``rayfarm:tiles``, ``rayfarm:render_seconds``, ``rayfarm:rays``
    tiles rendered for the frame, their render seconds summed (over all workers), rays traced
``rayfarm:error_rms``, ``rayfarm:error_mean``, ``rayfarm:error_p95``
    the achieved error estimate, only with an error target

:func:`rayfarm.images.metadata_attributes` turns the values into header strings (numbers
as JSON). Nothing here imports OpenImageIO, Redis or OpenCL.
"""

import dataclasses
import json

STILL_JOB = "render-still"  # rayfarm:job of an image written by ``render-still``


def camera_record(camera) -> dict:
    """A Camera as a JSON-safe dict (floats, lists): ``rayfarm:camera``, and each frame's
    camera in a job's stored metadata."""
    d = dataclasses.asdict(camera)
    return {
        "position": [float(x) for x in d["position"]],
        "look_at": [float(x) for x in d["look_at"]],
        "up": [float(x) for x in d["up"]],
        "fov": float(d["fov"]),
    }


def frame_metadata(job: str, name: str, frame: int, settings: dict, camera: dict, bvh: dict, scene: str,
                   tiles: int, totals: dict) -> dict:
    """The ``rayfarm:*`` header entries of one rendered frame (see the module doc).

    ``totals`` holds ``seconds`` and ``rays`` summed over the frame's tiles, and with an
    error target ``error_rms``, ``error_mean``, ``error_p95``.
    """
    return {
        "rayfarm:job": job,
        "rayfarm:name": name,
        "rayfarm:frame": int(frame),
        "rayfarm:settings": compact_json(settings),
        "rayfarm:camera": compact_json(camera),
        "rayfarm:bvh": compact_json(bvh),
        "rayfarm:scene": scene,
        "rayfarm:tiles": int(tiles),
        "rayfarm:render_seconds": round(float(totals["seconds"]), 6),
        "rayfarm:rays": int(totals["rays"]),
        **{f"rayfarm:{k}": round(float(v), 6) for k, v in totals.items() if k.startswith("error_")},
    }


def compact_json(value) -> str:
    """Compact JSON with sorted keys: the text the queue stores the same values as."""
    return json.dumps(value, separators=(",", ":"), sort_keys=True)
