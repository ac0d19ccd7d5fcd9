"""Quality presets on the bundled jobs: seconds, rays and the achieved error estimate.

For ``examples/cornell-still.toml`` (frame 1) and ``examples/orbit.toml`` (frame 1,
two-level: a teapot and its instances on a ground disc) this renders one frame in
this process through the render pipeline (``prepare_scene`` + ``render_tiles``, the
code workers run) with each ``[render] quality`` preset and, for comparison, the
job's own fixed sampling. The job's resolution, k, radius and materials are kept;
only the sampling changes. Per row: seconds (best of two, after a warm-up render
that builds the programs), rays, and the frame's achieved error estimate (RMS, mean
and p95 over its pixels; the fixed-count row has none).

Writes the "Quality presets" section of docs/BENCHMARKS.md; docs/jobs.md quotes it.

Usage: .venv/bin/python bench/bench_presets.py [--no-write]
"""

import argparse
import dataclasses
import datetime
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from common import machine, write_section  # noqa: E402

JOBS = (("cornell-still", REPO / "examples" / "cornell-still.toml", 1),
        ("orbit", REPO / "examples" / "orbit.toml", 1))
SAMPLING_KEYS = ("sampler", "samples", "target_error", "max_samples")


def prepared(job):
    """(PreparedScene, SceneLayout) of a job, its BVHs built here."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.scene.instancing import load_scene

    meshes, layout = load_scene(job)
    scene = prepare_scene(None, meshes, lambda m: build_bvh(m.local, job.bvh["builder"], job.bvh["bins"]))
    return scene, layout


def preset_settings(settings, quality: str):
    """The job's settings with its sampling replaced by ``quality`` (checked by the job spec)."""
    from rayfarm.kernels.settings import RenderSettings
    from rayfarm.scene.jobspec import render_settings

    table = {k: v for k, v in settings.to_dict().items() if k not in SAMPLING_KEYS}
    table["ao_radius"] = settings.ao_radius
    table["background"] = list(settings.background)
    table["quality"] = quality
    defaults = {f.name: f.default for f in dataclasses.fields(RenderSettings)}
    table = {k: v for k, v in table.items() if k == "quality" or v != defaults.get(k, object())}
    return render_settings(table)


def measure(scene, layout, job, frame: int, settings, repeats: int = 2) -> dict:
    """Best-of seconds, rays and the error estimate of one frame."""
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels.adaptive import ERROR_CHANNEL, error_summary
    from rayfarm.kernels.pipeline import render_tiles

    best, rays, quality = None, 0, {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        image, stats = render_tiles(scene, layout, job.camera_at(frame), settings, frame)
        seconds = time.perf_counter() - t0
        best = seconds if best is None else min(best, seconds)
        rays = sum(s.rays for s in stats)
    if image.shape[-1] > 4:
        quality = error_summary(box_downsample(image, settings.supersampling)[..., ERROR_CHANNEL])
    return {"seconds": best, "rays": rays, **quality}


def run() -> list:
    """Rows: job, label, settings, measurement."""
    from rayfarm.scene.jobspec import load_job

    rows = []
    for name, path, frame in JOBS:
        job = load_job(path)
        scene, layout = prepared(job)
        configs = [("job's own: " + f"{job.render.sampler}, {job.render.samples} samples", job.render)]
        configs += [(q, preset_settings(job.render, q)) for q in ("draft", "preview", "final")]
        for label, settings in configs:
            measure(scene, layout, job, frame, settings, repeats=1)  # programs built, caches warm
            m = measure(scene, layout, job, frame, settings)
            rows.append((name, label, settings, m))
            print(f"{name:14} {label:34} {m['seconds']:7.2f} s {m['rays'] / 1e6:8.1f} Mrays "
                  f"{m.get('error_rms', float('nan')):.4f}", file=sys.stderr)
    return rows


def markdown(rows: list) -> str:
    """The section body."""
    lines = [
        f"Command: `.venv/bin/python bench/bench_presets.py` · {datetime.date.today().isoformat()} · {machine()}",
        "",
        "One frame of each bundled job rendered in one process through the render pipeline (the workers' code), "
        "with the job's resolution, k, radius and materials; only the sampling changes. Seconds are the best of "
        "two after a warm-up; the error estimate is the frame's own (RMS, mean and p95 over its pixels, "
        "background pixels counting 0; see docs/jobs.md \"Error targets\").",
        "",
        "| job | sampling | size | seconds | Mrays | error rms | error mean | error p95 |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for name, label, s, m in rows:
        size = f"{s.width}x{s.height} k={s.supersampling}"
        if "error_rms" in m:
            errs = f"{m['error_rms']:.4f} | {m['error_mean']:.4f} | {m['error_p95']:.4f}"
        else:
            errs = "– | – | –"
        target = f" (E = {s.target_error})" if s.target_error else ""
        lines.append(f"| {name} | {label}{target} | {size} | {m['seconds']:.2f} | {m['rays'] / 1e6:.1f} | {errs} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true", help="print the section, write nothing")
    args = ap.parse_args()
    np.seterr(all="ignore")
    text = markdown(run())
    print(text)
    if not args.no_write:
        write_section("Quality presets", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
