"""What each AOV pass costs: render seconds with and without it, in one run.

For Sibenik (single-level, 75k triangles, the ``sibenik`` camera of
shared/scenes/cameras.toml) and frame 1 of ``examples/orbit.toml`` (two-level: a
ground disc and four teapot instances), one frame is rendered in this process through
the render pipeline (``prepare_scene`` + ``render_tiles``, the workers' code) and
reduced to output pixels (``rayfarm.passes.downsample``, each channel by its rule),
at 320x180, k = 2, 64-pixel tiles, the default sampler (fibonacci, 32 AO samples per
subpixel): with no pass, with each pass alone, and with all six. The configurations
are interleaved round by round (so a slow spell of the shared machine hits them all)
and each row is the best (and the median) of ``--repeats`` rounds, after a warm-up
round that builds every program.

Writes the "AOV passes" section of docs/BENCHMARKS.md.

Usage: .venv/bin/python bench/bench_passes.py [--repeats 5] [--no-write]
"""

import argparse
import datetime
import pathlib
import sys
import time
import tomllib

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from common import machine, write_section  # noqa: E402

SHARED = REPO.parent / "shared"
WIDTH, HEIGHT, K, TILE = 320, 180, 2, 64


def configs() -> list:
    """(label, passes): none, each pass alone, all."""
    from rayfarm.passes import PASS_NAMES

    return [("none (RGBA)", ())] + [(name, (name,)) for name in PASS_NAMES] + [("all six", PASS_NAMES)]


def sibenik():
    """(name, PreparedScene, SceneLayout, camera, ao_radius) of the shared Sibenik view."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.scene.camera import Camera
    from rayfarm.scene.instancing import SceneLayout
    from rayfarm.scene.mesh import load_mesh

    entry = tomllib.loads((SHARED / "scenes" / "cameras.toml").read_text())["sibenik"]
    mesh = load_mesh(SHARED / entry["mesh"])
    scene = prepare_scene(None, [mesh], lambda m: build_bvh(m.local))
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
    return "sibenik", scene, SceneLayout.single(mesh.content_hash(), frames=(1,)), camera, float(entry["ao_radius"])


def orbit():
    """The same for frame 1 of examples/orbit.toml (two-level)."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.scene.instancing import load_scene
    from rayfarm.scene.jobspec import load_job

    job = load_job(REPO / "examples" / "orbit.toml")
    meshes, layout = load_scene(job)
    scene = prepare_scene(None, meshes, lambda m: build_bvh(m.local, job.bvh["builder"], job.bvh["bins"]))
    return "orbit (frame 1)", scene, layout, job.camera_at(1), job.render.ao_radius


def settings_for(passes, radius):
    """The benchmark's render settings with ``passes``."""
    from rayfarm.kernels.settings import RenderSettings

    return RenderSettings(width=WIDTH, height=HEIGHT, supersampling=K, tile=TILE, ao_radius=radius, passes=passes)


def render_once(view, settings) -> tuple:
    """(render seconds, downsample seconds) of one frame."""
    from rayfarm import passes
    from rayfarm.kernels.pipeline import render_tiles

    _, scene, layout, camera, _ = view
    t0 = time.perf_counter()
    image, _ = render_tiles(scene, layout, camera, settings, 1)
    t1 = time.perf_counter()
    passes.downsample(image, settings.supersampling, passes.channel_names(settings.passes))
    return t1 - t0, time.perf_counter() - t1


def measure(view, repeats: int) -> list:
    """Rows (label, extra channels, best render s, median render s, best downsample s) for one view."""
    import statistics

    from rayfarm.passes import pass_channels

    chosen = [(label, settings_for(p, view[4])) for label, p in configs()]
    for _, settings in chosen:
        render_once(view, settings)  # programs built
    times = {label: [] for label, _ in chosen}
    for r in range(repeats):
        for label, settings in chosen:
            times[label].append(render_once(view, settings))
        print(f"{view[0]}: round {r + 1}/{repeats}", file=sys.stderr)
    return [(label, len(pass_channels(s.passes)), min(t for t, _ in times[label]),
             statistics.median(t for t, _ in times[label]), min(d for _, d in times[label])) for label, s in chosen]


def markdown(results: list, repeats: int) -> str:
    """The section body."""
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"Command: `.venv/bin/python bench/bench_passes.py --repeats {repeats}` · {when} · {machine()}, "
        "PoCL CPU device",
        "",
        f"One frame, {WIDTH}x{HEIGHT}, k = {K}, {TILE}-pixel tiles, fibonacci with 32 AO samples per subpixel, "
        "rendered through the render pipeline (`render_tiles`, the workers' code; the AOV buffers are read back "
        "and appended per tile) and reduced to output pixels by `rayfarm.passes.downsample`. Best of "
        f"{repeats} interleaved rounds after a warm-up (the median beside it): this 2-core machine is shared "
        "with other work, so single runs vary by 10-30 %, and differences of a few per cent are within that "
        "noise. \"+best\" is against the no-pass row of the same view.",
        "",
        "| view | passes | extra channels | render s (best) | +best | render s (median) | downsample ms (best) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for name, rows in results:
        base = rows[0][2]
        for label, extra, best_s, median_s, down_s in rows:
            delta = "–" if extra == 0 else f"{100.0 * (best_s / base - 1.0):+.1f} %"
            lines.append(f"| {name} | {label} | {extra} | {best_s:.3f} | {delta} | {median_s:.3f} | "
                         f"{1e3 * down_s:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="rounds; each row is the best of them")
    ap.add_argument("--no-write", action="store_true", help="print the section, write nothing")
    args = ap.parse_args()
    views = ([sibenik()] if (SHARED / "scenes" / "cameras.toml").exists() else []) + [orbit()]
    results = [(view[0], measure(view, args.repeats)) for view in views]
    text = markdown(results, args.repeats)
    print(text)
    if not args.no_write:
        write_section("AOV passes", text, keep_from="### Findings")  # the notes under it are hand-written
    return 0


if __name__ == "__main__":
    sys.exit(main())
