"""Speed vs accuracy: render seconds against image error, for every sampler, sample count and k.

For the bundled Cornell box and (when the shared scenes exist) the standard Sibenik
view, with the machinery of ``rayfarm tradeoff`` (:mod:`rayfarm.tradeoff`: the farm's
pipeline, the whole frame as one tile, then ``box_downsample``) and grey albedo 1 (so
pixel values are AO):

* references: the ``fibonacci`` sampler at ``REF_RAYS_PER_PIXEL`` AO directions per
  output pixel, as the mean of two renders with different seeds. Their difference
  gives the reference's own standard error, (a - b)/2 per pixel, reported beside the
  errors. One reference per k in ``KS`` (same primary rays as the renders, so the
  error is the AO sampling error alone) and one at ``K_REF`` (the "true" image: its
  error also holds the aliasing of a lower k);
* every sampler × samples per subpixel × k: best-of-a-few render seconds, rays traced,
  and error over the pixels the reference covers: RMSE and mean bias against the
  same-k reference, 99th percentile |error|, and RMSE against the k=K_REF reference;
* the Pareto front (lowest error for a time budget) on both errors;
* PNGs: docs/tradeoff_<scene>.png (log-log error vs seconds, one colour per sampler,
  k=1 solid, k=2 dashed; :func:`rayfarm.tradeoff.plot.plot_tradeoff`),
  docs/tradeoff_errors_<scene>.png (|image - reference| × ``ERROR_GAIN`` for ring /
  ring-jittered / cosine / fibonacci at equal samples) and
  docs/tradeoff_reference_<scene>.png.

Writes the "Speed vs accuracy" section of docs/BENCHMARKS.md.

Usage: .venv/bin/python bench/bench_tradeoff.py [--quick] [--no-write]
(``--quick``: 160×120, three sample counts, about 30 s; prints the section, writes nothing.)
"""

import argparse
import datetime
import os
import pathlib
import sys
import time
import tomllib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from common import machine, write_section  # noqa: E402

from rayfarm.tradeoff import measure, plot  # noqa: E402
from rayfarm.tradeoff.measure import Config  # noqa: E402
from rayfarm.tradeoff.pareto import pareto_front  # noqa: E402
from rayfarm.tradeoff.report import ROW_COLUMNS, table  # noqa: E402

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
DOCS = REPO / "docs"
SAMPLERS = ("ring", "ring-jittered", "cosine", "uniform", "fibonacci")
SAMPLE_COUNTS = measure.SAMPLE_COUNTS
KS = measure.KS
K_REF = measure.REF_K
REF_RAYS_PER_PIXEL = measure.REF_RAYS_PER_PIXEL  # AO directions per output pixel, both halves together
SEED = 1
MAP_SAMPLES = 16  # error maps compare samplers at this many samples per subpixel, k=2
MAP_SAMPLERS = ("ring", "ring-jittered", "cosine", "fibonacci")
ERROR_GAIN = 8.0


# ------------------------------------------------------------------ scenes


def views(quick: bool):
    """(name, mesh path, Camera, ao_radius, width, height) for each measured view."""
    from rayfarm.scene.camera import Camera

    size = (160, 120) if quick else (320, 240)
    out = [("cornell-box", REPO / "examples/cornell-box/CornellBox-Original.obj",
            Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0), 0.5, *size)]
    cameras = SHARED / "scenes" / "cameras.toml"
    if cameras.exists():
        entry = tomllib.loads(cameras.read_text())["sibenik"]
        camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
        out.append(("sibenik", SHARED / entry["mesh"], camera, float(entry["ao_radius"]), *size))
    return out


def make_view(name, path, camera, radius, width, height) -> measure.View:
    """The mesh at ``path`` on the default device (sweep-SAH BVH) as a single-level View."""
    from rayfarm.kernels.settings import RenderSettings
    from rayfarm.scene.instancing import SceneLayout
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(path)
    prepared, _ = measure.prepare(None, [mesh], "sweep")
    layout = SceneLayout.single(mesh.content_hash(), [0], len(mesh))
    base = RenderSettings(width=width, height=height, ao_radius=radius, albedo=1.0, seed=SEED)
    return measure.View(name, prepared, layout, camera, base, 0)


# --------------------------------------------------------------- measuring


def measure_view(spec, counts, log):
    """Every configuration of one view: rows of numbers, references and images for the maps."""
    name, path, camera, radius, width, height = spec
    view = make_view(*spec)
    configs = measure.grid(SAMPLERS, counts, KS)
    measure.warm_up(view, configs)
    refs = {}
    for k in (*KS, K_REF):
        refs[k] = measure.render_reference(view, k, REF_RAYS_PER_PIXEL)
        log(f"{name}: reference k={k}: {refs[k].per_subpixel} x {len(refs[k].seeds)} per subpixel, "
            f"{refs[k].seconds:.1f} s, RMS standard error {refs[k].stderr:.5f}")
    keep = {Config(s, MAP_SAMPLES, 2) for s in MAP_SAMPLERS}
    rows, kept = measure.measure_grid(view, configs, lambda c: refs[c.supersampling],
                                      extra={"rmse_true": refs[K_REF]}, keep=keep, log=log)
    maps = {c.sampler: image for c, image in kept.items()}
    return dict(name=name, width=width, height=height, radius=radius, rows=rows, refs=refs, maps=maps)


def pareto(rows, key):
    """Rows on the front of seconds against the ``key`` error, fastest first."""
    return [rows[i] for i in pareto_front(rows, "seconds", key)]


# ----------------------------------------------------------------- drawing


def plot_view(result, path):
    """Two panels (sampling error vs the same-k reference; error vs the k=K_REF one) and a legend."""
    refs = result["refs"]
    panels = [dict(x_key="seconds", y_key="rmse", title="rmse vs same-k reference",
                   floor=max(refs[k].stderr for k in KS)),
              dict(x_key="seconds", y_key="rmse_true", title=f"rmse vs k={K_REF} reference",
                   floor=refs[K_REF].stderr)]
    title = f"{result['name']} {result['width']}x{result['height']}  rmse of ao per pixel"
    plot.plot_tradeoff(result["rows"], panels, title, path)


def error_map_sheet(result, path):
    """Reference and |image - reference| × ERROR_GAIN for the map samplers, side by side, labelled."""
    ref = result["refs"][2].image[..., 0]
    images = [(f"{s} n={MAP_SAMPLES} err x{ERROR_GAIN:g}", result["maps"][s][..., 0])
              for s in MAP_SAMPLERS if s in result["maps"]]
    plot.error_sheet(ref, images, ERROR_GAIN, path, reference_title="reference k=2")


# ---------------------------------------------------------------- markdown

COLUMNS = ROW_COLUMNS + [(f"RMSE vs k={K_REF}", lambda r: f"{r['rmse_true']:.4f}")]


def view_markdown(result) -> str:
    """Tables of one view: references, all configurations, the two Pareto fronts."""
    name = result["name"]
    seeds = next(iter(result["refs"].values())).seeds
    lines = [f"### {name} ({result['width']}×{result['height']}, ao_radius {result['radius']:g})", ""]
    lines += ["References (fibonacci, mean of seeds " + " and ".join(map(str, seeds)) + "):", "",
              "| k | samples per subpixel × seeds | AO dirs per pixel | seconds | RMS standard error |",
              "|---|---|---|---|---|"]
    for k, ref in result["refs"].items():
        lines.append(f"| {k} | {ref.per_subpixel} × {len(ref.seeds)} | {ref.rays_per_pixel}"
                     f" | {ref.seconds:.1f} | {ref.stderr:.5f} |")
    lines += [""] + table(result["rows"], COLUMNS)
    for key, what in (("rmse", "sampling error (vs the same-k reference)"),
                      ("rmse_true", f"error vs the k={K_REF} reference (sampling + aliasing)")):
        lines += ["", f"Pareto front, {what}: the fastest configuration for each lower error.", ""]
        lines += table(pareto(result["rows"], key), COLUMNS)
    lines += ["", f"![{name} error vs time](tradeoff_{name}.png)", "",
              f"![{name} error maps](tradeoff_errors_{name}.png)", ""]
    return "\n".join(lines)


def section(results, args, total_seconds) -> str:
    """The whole "Speed vs accuracy" section body (findings are added by hand below it)."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = ".venv/bin/python bench/bench_tradeoff.py" + (" --quick" if args.quick else "")
    colours = ", ".join(f"{s} {'#%02x%02x%02x' % plot.COLOURS[s]}" for s in SAMPLERS)
    intro = f"""Command: `{command}` — {now}, {machine()}, whole run {total_seconds:.0f} s.

What is measured (the code of `rayfarm tradeoff`, `rayfarm/tradeoff/`): the farm's pipeline
(`prepare_scene`, `render_tiles`) on the whole frame as one tile (primary + AO rays), then
`box_downsample`; grey albedo 1, so a pixel is its AO value and errors are in AO
units (0..1). Seconds = best of 3 (of 2 for renders over 1 s), enqueue to readback, the repeats
interleaved across the five samplers at each (samples, k), after a warm-up render per sampler
(program build excluded). Rays = primary + AO rays traced. Errors are
over every pixel the reference covers, against a **fibonacci reference** of
{REF_RAYS_PER_PIXEL} AO directions per output pixel (mean of two seeds): RMSE and bias (mean of
image − reference) against the reference at the **same k** (same primary rays: AO sampling error
alone), p99 = 99th percentile of |error|, and RMSE against a **k={K_REF} reference** (what the
image should be; for k=1 and 2 it also holds the aliasing of too few primary rays). The
reference's own noise is its RMS standard error, |a − b|/2 from its two seeds' renders, listed
with each reference; measured RMSEs within about 2× of it are limited by the reference. Ring and
ring-jittered trace the ring layout's direction count (≤ the request, "AO dirs traced").

Plots: log-log RMSE vs seconds, left vs the same-k reference, right vs the k={K_REF} reference;
colours {colours}; k=1 solid, k=2 dashed; the grey dashed line is the reference's RMS standard
error. Error maps: the k=2 reference, then |image − reference| × {ERROR_GAIN:g} (white = an AO error
of {1 / ERROR_GAIN:g} or more) for samplers at {MAP_SAMPLES} samples per subpixel, k=2.
"""
    return intro + "\n" + "\n".join(view_markdown(r) for r in results)


# -------------------------------------------------------------------- main


def main() -> int:
    """Measure every view, write PNGs and the BENCHMARKS.md section."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="160x120, samples 1/4/16: a fast check of the path (prints, writes nothing in docs/)")
    parser.add_argument("--no-write", action="store_true", help="print the section, write nothing in docs/")
    args = parser.parse_args()
    counts = measure.QUICK_SAMPLE_COUNTS if args.quick else SAMPLE_COUNTS
    start = time.perf_counter()
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    results = [measure_view(spec, counts, log) for spec in views(args.quick)]
    text = section(results, args, time.perf_counter() - start)
    print(text)
    if not (args.no_write or args.quick):  # a quick check must not replace the measured tables
        from rayfarm.kernels.stillio import write_still

        for result in results:
            plot_view(result, DOCS / f"tradeoff_{result['name']}.png")
            error_map_sheet(result, DOCS / f"tradeoff_errors_{result['name']}.png")
            write_still(result["refs"][2].image.astype(np.float32), DOCS / f"tradeoff_reference_{result['name']}.png", overwrite=True)
        write_section("Speed vs accuracy", text, keep_from="### Findings")
    return 0


if __name__ == "__main__":
    sys.exit(main())
