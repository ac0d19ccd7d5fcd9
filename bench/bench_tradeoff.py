"""Speed vs accuracy: render seconds against image error, for every sampler, sample count and k.

For the bundled Cornell box and (when the shared scenes exist) the standard Sibenik
view, with the real renderer (``render.upload_scene`` / ``render_tile`` on the whole
frame as one tile, then ``box_downsample``) and grey albedo 1 (so pixel values are AO):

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
  k=1 solid, k=2 dashed; drawn with numpy and a built-in 3×5 bitmap font, written by
  OpenImageIO), docs/tradeoff_errors_<scene>.png (|image - reference| ×
  ``ERROR_GAIN`` for ring / ring-jittered / cosine / fibonacci at equal samples) and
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

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
DOCS = REPO / "docs"
SAMPLERS = ("ring", "ring-jittered", "cosine", "uniform", "fibonacci")
SAMPLE_COUNTS = (1, 2, 4, 8, 16, 32, 64)
KS = (1, 2)
K_REF = 4
REF_SAMPLER = "fibonacci"
REF_RAYS_PER_PIXEL = 2048  # AO directions per output pixel, both halves together
REF_SEEDS = (1001, 2002)
SEED = 1
MAP_SAMPLES = 16  # error maps compare samplers at this many samples per subpixel, k=2
MAP_SAMPLERS = ("ring", "ring-jittered", "cosine", "fibonacci")
ERROR_GAIN = 8.0
COLOURS = {  # sampler → RGB in the plots (and named in the markdown)
    "ring": (220, 40, 40),
    "ring-jittered": (240, 150, 20),
    "cosine": (40, 90, 230),
    "uniform": (30, 160, 60),
    "fibonacci": (150, 50, 190),
}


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


def upload(path):
    """The mesh at ``path`` on the default device, with a sweep-SAH BVH."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels import render
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(path)
    return render.upload_scene(None, mesh, build_bvh(mesh.triangles, "sweep"))


# --------------------------------------------------------------- rendering


def settings_for(width, height, radius, sampler, samples, k, seed=SEED):
    """Render settings of one measured configuration (grey albedo 1: pixel = AO)."""
    from rayfarm.kernels.settings import RenderSettings

    return RenderSettings(width=width, height=height, supersampling=k, samples=samples, sampler=sampler,
                          ao_radius=radius, albedo=1.0, seed=seed, tile=max(width, height))


def render_image(scene, camera, settings):
    """The whole frame as one tile, box-downsampled: (float32 (H, W, 4), TileStats)."""
    from rayfarm.kernels import render
    from rayfarm.kernels.settings import Tile
    from rayfarm.downsample import box_downsample

    rgba, stats = render.render_tile(scene, camera, settings, Tile(0, 0, settings.width, settings.height))
    return box_downsample(rgba, settings.supersampling), stats


def timed_round_robin(scene, camera, configs):
    """{key: (image, stats, best seconds)} for {key: settings}, repeats interleaved.

    Every configuration renders once, then again in rounds that run each in turn, so
    a burst of other load on the shared cores hits all of them alike. Best of 3 for
    renders under a second, of 2 above (the long ones dominate the run time and are
    the least disturbed by a short burst). Images are deterministic: any run's will do.
    """
    out = {key: (*render_image(scene, camera, s), None) for key, s in configs.items()}
    best = {key: stats.seconds for key, (_, stats, _) in out.items()}
    for round_ in range(2):
        for key, s in configs.items():
            if round_ == 0 or best[key] < 1.0:
                best[key] = min(best[key], render_image(scene, camera, s)[1].seconds)
    return {key: (image, stats, best[key]) for key, (image, stats, _) in out.items()}


def reference(scene, camera, width, height, radius, k):
    """(mean image, per-pixel standard error, seconds) of the two-seed fibonacci reference at k."""
    per_subpixel = REF_RAYS_PER_PIXEL // (len(REF_SEEDS) * k * k)
    start = time.perf_counter()
    halves = [render_image(scene, camera, settings_for(width, height, radius, REF_SAMPLER, per_subpixel, k, seed))[0]
              for seed in REF_SEEDS]
    a, b = (h.astype(np.float64) for h in halves)
    # mean of two independent estimates: var(mean) = E[(a - b)^2] / 4
    return (a + b) / 2.0, np.abs(a - b) / 2.0, time.perf_counter() - start, per_subpixel


def errors(image, ref, mask):
    """RMSE, mean bias (image - ref) and 99th-percentile |error| of the AO over mask."""
    diff = image[..., 0].astype(np.float64)[mask] - ref[..., 0][mask]
    return float(np.sqrt(np.mean(diff**2))), float(np.mean(diff)), float(np.percentile(np.abs(diff), 99))


def measure_view(view, counts, log):
    """Every configuration of one view: rows of numbers, references and images for the maps."""
    from rayfarm.kernels import samplers

    name, path, camera, radius, width, height = view
    scene = upload(path)
    for sampler in SAMPLERS:  # warm-up: program builds are not render time
        render_image(scene, camera, settings_for(width, height, radius, sampler, 1, 1))
    refs = {}
    for k in (*KS, K_REF):
        ref, se, seconds, per_sub = reference(scene, camera, width, height, radius, k)
        mask = ref[..., 3] > 0
        refs[k] = dict(image=ref, mask=mask, se_rms=float(np.sqrt(np.mean(se[..., 0][mask] ** 2))),
                       seconds=seconds, per_subpixel=per_sub)
        log(f"{name}: reference k={k}: {per_sub} x {len(REF_SEEDS)} per subpixel, {seconds:.1f} s, "
            f"RMS standard error {refs[k]['se_rms']:.5f}")
    rows, maps = [], {}
    for k in KS:
        for n in counts:
            configs = {sampler: settings_for(width, height, radius, sampler, n, k) for sampler in SAMPLERS}
            for sampler, (image, stats, seconds) in timed_round_robin(scene, camera, configs).items():
                rmse, bias, p99 = errors(image, refs[k]["image"], refs[k]["mask"])
                rmse_true = errors(image, refs[K_REF]["image"], refs[K_REF]["mask"])[0]
                rows.append(dict(sampler=sampler, samples=n, used=samplers.samples_used(sampler, n), k=k,
                                 seconds=seconds, rays=stats.rays, rmse=rmse, bias=bias, p99=p99,
                                 rmse_true=rmse_true))
                if k == 2 and n == MAP_SAMPLES and sampler in MAP_SAMPLERS:
                    maps[sampler] = image
                log(f"{name} k={k} {sampler:13s} n={n:3d}: {seconds:.3f} s  rmse {rmse:.4f}  "
                    f"bias {bias:+.4f}  true {rmse_true:.4f}")
    rows.sort(key=lambda r: (r["k"], SAMPLERS.index(r["sampler"]), r["samples"]))
    return dict(name=name, width=width, height=height, radius=radius, rows=rows, refs=refs, maps=maps)


def pareto(rows, key):
    """Rows on the front: none faster has a lower (or equal) ``key`` error."""
    front, best = [], float("inf")
    for row in sorted(rows, key=lambda r: (r["seconds"], r[key])):
        if row[key] < best:
            front.append(row)
            best = row[key]
    return front


# ----------------------------------------------------------------- drawing

# 3×5 bitmap glyphs (upper case: legible at this size), rows top to bottom joined by "|".
GLYPHS = {
    "0": "###|# #|# #|# #|###", "1": " # |## | # | # |###", "2": "###|  #|###|#  |###",
    "3": "###|  #| ##|  #|###", "4": "# #|# #|###|  #|  #", "5": "###|#  |###|  #|###",
    "6": "###|#  |###|# #|###", "7": "###|  #|  #|  #|  #", "8": "###|# #|###|# #|###",
    "9": "###|# #|###|  #|###", ".": "   |   |   |   | # ", "-": "   |   |###|   |   ",
    "=": "   |###|   |###|   ", "/": "  #|  #| # |#  |#  ", " ": "   |   |   |   |   ",
    "A": " # |# #|###|# #|# #", "B": "## |# #|## |# #|## ", "C": " ##|#  |#  |#  | ##",
    "D": "## |# #|# #|# #|## ", "E": "###|#  |## |#  |###", "F": "###|#  |## |#  |#  ",
    "G": " ##|#  |# #|# #| ##", "H": "# #|# #|###|# #|# #", "I": "###| # | # | # |###",
    "J": "  #|  #|  #|# #| # ", "K": "# #|# #|## |# #|# #", "L": "#  |#  |#  |#  |###",
    "M": "# #|###|###|# #|# #", "N": "## |# #|# #|# #|# #", "O": " # |# #|# #|# #| # ",
    "P": "## |# #|## |#  |#  ", "Q": " # |# #|# #|###| ##", "R": "## |# #|## |# #|# #",
    "S": " ##|#  | # |  #|## ", "T": "###| # | # | # | # ", "U": "# #|# #|# #|# #|###",
    "V": "# #|# #|# #|# #| # ", "W": "# #|# #|###|###|# #", "X": "# #|# #| # |# #|# #",
    "Y": "# #|# #| # | # | # ", "Z": "###|  #| # |#  |###",
}


def _glyph(ch):
    """A 5×3 bool array for one character (unknown ones blank)."""
    rows = GLYPHS.get(ch, GLYPHS[" "]).split("|")
    return np.array([[c == "#" for c in row.ljust(3)[:3]] for row in rows])


def draw_text(canvas, x, y, text, colour=(0, 0, 0), scale=2):
    """Stamp ``text`` with its top-left corner at (x, y), clipped to the canvas."""
    for i, ch in enumerate(text.upper()):
        ink = np.kron(_glyph(ch), np.ones((scale, scale), dtype=bool))
        x0 = x + i * 4 * scale
        ys, xs = np.nonzero(ink)
        ys, xs = ys + y, xs + x0
        keep = (ys >= 0) & (ys < canvas.shape[0]) & (xs >= 0) & (xs < canvas.shape[1])
        canvas[ys[keep], xs[keep]] = colour


def text_width(text, scale=2):
    """Pixels ``draw_text`` covers horizontally."""
    return len(text) * 4 * scale - scale


def draw_polyline(canvas, xs, ys, colour, width=2, dash=0):
    """Line through points (pixel coordinates); ``dash`` > 0: on/off runs of that length."""
    travelled = 0.0
    for (x0, y0), (x1, y1) in zip(zip(xs[:-1], ys[:-1]), zip(xs[1:], ys[1:])):
        length = float(np.hypot(x1 - x0, y1 - y0))
        steps = max(2, int(length * 2))
        t = np.linspace(0.0, 1.0, steps)
        px, py = x0 + t * (x1 - x0), y0 + t * (y1 - y0)
        along = travelled + t * length
        travelled += length
        if dash:
            keep = (along // dash) % 2 == 0
            px, py = px[keep], py[keep]
        draw_dots(canvas, px, py, colour, width)


def draw_dots(canvas, xs, ys, colour, size):
    """Filled squares of edge ``size`` centred on each point."""
    for dy in range(-(size // 2), size - size // 2):
        for dx in range(-(size // 2), size - size // 2):
            yy = np.round(np.asarray(ys)).astype(int) + dy
            xx = np.round(np.asarray(xs)).astype(int) + dx
            keep = (yy >= 0) & (yy < canvas.shape[0]) & (xx >= 0) & (xx < canvas.shape[1])
            canvas[yy[keep], xx[keep]] = colour


def _decade_label(e):
    """10**e as a short decimal string (0.001 .. 1000)."""
    return f"{10.0**e:.{max(0, -e)}f}"


def plot_panel(canvas, box, rows, key, title, floor=None):
    """Log-log error (``key``) vs seconds in ``box`` = (x0, y0, x1, y1), one line per sampler and k."""
    x0, y0, x1, y1 = box
    secs = np.array([r["seconds"] for r in rows])
    errs = np.array([r[key] for r in rows])
    lx = np.floor(np.log10(secs.min())), np.ceil(np.log10(secs.max()))
    ly = np.floor(np.log10(errs.min())), np.ceil(np.log10(errs.max()))
    to_x = lambda s: x0 + (np.log10(s) - lx[0]) / (lx[1] - lx[0]) * (x1 - x0)  # noqa: E731
    to_y = lambda e: y1 - (np.log10(e) - ly[0]) / (ly[1] - ly[0]) * (y1 - y0)  # noqa: E731
    grid, ink = (225, 225, 225), (0, 0, 0)
    for e in range(int(lx[0]), int(lx[1]) + 1):
        x = int(round(to_x(10.0**e)))
        canvas[y0:y1, x] = grid
        canvas[y1:y1 + 6, x] = ink
        label = _decade_label(e)
        draw_text(canvas, x - text_width(label) // 2, y1 + 10, label)
    for e in range(int(ly[0]), int(ly[1]) + 1):
        y = int(round(to_y(10.0**e)))
        canvas[y, x0:x1] = grid
        canvas[y, x0 - 6:x0] = ink
        label = _decade_label(e)
        draw_text(canvas, x0 - 10 - text_width(label), y - 5, label)
    if floor:  # the reference's own RMS standard error: errors near it are not resolved
        y = int(round(to_y(floor)))
        if y0 <= y <= y1:
            draw_polyline(canvas, [x0, x1], [y, y], (120, 120, 120), width=1, dash=4)
    canvas[y1, x0:x1 + 1] = ink
    canvas[y0:y1 + 1, x0] = ink
    draw_text(canvas, x0, y0 - 22, title)
    draw_text(canvas, (x0 + x1) // 2 - text_width("seconds") // 2, y1 + 30, "seconds")
    for sampler in SAMPLERS:
        for k in KS:
            line = sorted((r for r in rows if r["sampler"] == sampler and r["k"] == k), key=lambda r: r["samples"])
            if not line:
                continue
            xs = to_x(np.array([r["seconds"] for r in line]))
            ys = to_y(np.array([r[key] for r in line]))
            draw_polyline(canvas, xs, ys, COLOURS[sampler], width=2, dash=0 if k == 1 else 6)
            draw_dots(canvas, xs, ys, COLOURS[sampler], 5)


def plot_view(result, path):
    """Two panels (sampling error vs the same-k reference; error vs the k=K_REF one) and a legend."""
    width, height = 1180, 540
    canvas = np.full((height, width, 3), 255, dtype=np.uint8)
    rows = result["rows"]
    floor = max(result["refs"][k]["se_rms"] for k in KS)
    plot_panel(canvas, (90, 60, 520, 440), rows, "rmse", "rmse vs same-k reference", floor)
    plot_panel(canvas, (640, 60, 1070, 440), rows, "rmse_true", f"rmse vs k={K_REF} reference",
               result["refs"][K_REF]["se_rms"])
    x = 90
    for sampler in SAMPLERS:
        canvas[505:517, x:x + 24] = COLOURS[sampler]
        draw_text(canvas, x + 30, 506, sampler)
        x += 40 + text_width(sampler)
    draw_text(canvas, x + 10, 506, "k=1 solid  k=2 dashed", (80, 80, 80))
    draw_text(canvas, 90, 8, f"{result['name']} {result['width']}x{result['height']}  rmse of ao per pixel")
    write_png(canvas, path)


def error_map_sheet(result, path):
    """Reference and |image - reference| × ERROR_GAIN for the map samplers, side by side, labelled."""
    ref = result["refs"][2]["image"][..., 0]
    h, w = ref.shape
    panels = [("reference k=2", np.clip(ref, 0, 1))]
    for sampler in MAP_SAMPLERS:
        if sampler in result["maps"]:
            err = np.abs(result["maps"][sampler][..., 0] - ref) * ERROR_GAIN
            panels.append((f"{sampler} n={MAP_SAMPLES} err x{ERROR_GAIN:g}", np.clip(err, 0, 1)))
    pad, label = 6, 24
    sheet = np.full((h + label + pad, len(panels) * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i, (title, img) in enumerate(panels):
        x = pad + i * (w + pad)
        grey = (img * 255 + 0.5).astype(np.uint8)
        sheet[label:label + h, x:x + w] = grey[..., None]
        draw_text(sheet, x, 5, title, scale=2 if w >= 300 else 1)
    write_png(sheet, path)


def write_png(pixels, path):
    """Write uint8 (H, W, 3) as a PNG with OpenImageIO (values as given: no sRGB curve)."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], oiio.UINT8)
    if out is None or not out.open(str(path), spec) or not out.write_image(np.ascontiguousarray(pixels)):
        raise RuntimeError(f"cannot write {path}: {oiio.geterror()}")
    out.close()


# ---------------------------------------------------------------- markdown


def _row_cells(r):
    """One table row's cells."""
    return (f"| {r['sampler']} | {r['samples']} | {r['used']} | {r['k']} | {r['seconds']:.3f} | "
            f"{r['rays'] / 1e6:.2f} | {r['rays'] / r['seconds'] / 1e6:.1f} | {r['rmse']:.4f} | {r['bias']:+.4f} | {r['p99']:.4f} | {r['rmse_true']:.4f} |")


def view_markdown(result) -> str:
    """Tables of one view: references, all configurations, the two Pareto fronts."""
    name = result["name"]
    lines = [f"### {name} ({result['width']}×{result['height']}, ao_radius {result['radius']:g})", ""]
    lines += ["References (fibonacci, mean of seeds " + " and ".join(map(str, REF_SEEDS)) + "):", "",
              "| k | samples per subpixel × seeds | AO dirs per pixel | seconds | RMS standard error |",
              "|---|---|---|---|---|"]
    for k, ref in result["refs"].items():
        lines.append(f"| {k} | {ref['per_subpixel']} × {len(REF_SEEDS)} | {ref['per_subpixel'] * len(REF_SEEDS) * k * k}"
                     f" | {ref['seconds']:.1f} | {ref['se_rms']:.5f} |")
    head = ("| sampler | samples | AO dirs traced | k | seconds | Mrays | Mrays/s | RMSE | bias | p99 |err| | "
            f"RMSE vs k={K_REF} |")
    lines += ["", head, "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [_row_cells(r) for r in result["rows"]]
    for key, what in (("rmse", "sampling error (vs the same-k reference)"),
                      ("rmse_true", f"error vs the k={K_REF} reference (sampling + aliasing)")):
        lines += ["", f"Pareto front, {what}: the fastest configuration for each lower error.", "",
                  head, "|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += [_row_cells(r) for r in pareto(result["rows"], key)]
    lines += ["", f"![{name} error vs time](tradeoff_{name}.png)", "",
              f"![{name} error maps](tradeoff_errors_{name}.png)", ""]
    return "\n".join(lines)


def section(results, args, total_seconds) -> str:
    """The whole "Speed vs accuracy" section body (findings are added by hand below it)."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = ".venv/bin/python bench/bench_tradeoff.py" + (" --quick" if args.quick else "")
    colours = ", ".join(f"{s} {'#%02x%02x%02x' % COLOURS[s]}" for s in SAMPLERS)
    intro = f"""Command: `{command}` — {now}, {machine()}, whole run {total_seconds:.0f} s.

What is measured: `render_tile` on the whole frame as one tile (the farm's kernel: primary
+ AO rays), then `box_downsample`; grey albedo 1, so a pixel is its AO value and errors are in AO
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
    counts = (1, 4, 16) if args.quick else SAMPLE_COUNTS
    start = time.perf_counter()
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    results = [measure_view(view, counts, log) for view in views(args.quick)]
    text = section(results, args, time.perf_counter() - start)
    print(text)
    if not (args.no_write or args.quick):  # a quick check must not replace the measured tables
        for result in results:
            plot_view(result, DOCS / f"tradeoff_{result['name']}.png")
            error_map_sheet(result, DOCS / f"tradeoff_errors_{result['name']}.png")
            from rayfarm.kernels.stillio import write_still

            write_still(result["refs"][2]["image"].astype(np.float32), DOCS / f"tradeoff_reference_{result['name']}.png")
        write_section("Speed vs accuracy", text, keep_from="### Findings")
    return 0


if __name__ == "__main__":
    sys.exit(main())
