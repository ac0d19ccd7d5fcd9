"""What textures cost: Sibenik rendered with its map_Kd textures, with Kd only, and grey.

Sibenik's MTL names 8 ``map_Kd`` textures (3 distinct PNGs). One frame of the
``sibenik`` camera (shared/scenes/cameras.toml, its AO radius) is rendered in this
process through the render pipeline (``prepare_scene`` + ``render_tiles``, the workers'
code) at 640x360, k = 1, the default sampler with 8 AO samples, in three ways:

* **textured**: the mesh as loaded (Kd x bilinear texture, ``RF_TEXTURES``);
* **Kd only**: the same triangles and materials with the textures dropped (the
  program without texture code);
* **grey**: one grey albedo (``RF_GREY_ALBEDO``: no material lookup at all).

The three are interleaved round by round (a slow spell of the shared machine hits
them all) and each row is the best and the median of ``--repeats`` rounds, after a
warm-up round that builds every program. Also timed: the load itself with and without
decoding the textures, and the device bytes the textures add. Writes
docs/sibenik_textured.png (the textured frame) and the "Textures" section of
docs/BENCHMARKS.md.

Usage: .venv/bin/python bench/bench_textures.py [--repeats 5] [--no-write]
"""

import argparse
import dataclasses
import datetime
import os
import pathlib
import statistics
import sys
import time
import tomllib

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from common import DOCS, machine, write_section  # noqa: E402

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
WIDTH, HEIGHT, SAMPLES = 640, 360, 8


def scenes():
    """(camera, radius, {label: (PreparedScene, SceneLayout, albedo)}, texture facts)."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.scene.camera import Camera
    from rayfarm.scene.instancing import SceneLayout
    from rayfarm.scene.mesh import load_mesh

    entry = tomllib.loads((SHARED / "scenes" / "cameras.toml").read_text())["sibenik"]
    start = time.perf_counter()
    mesh = load_mesh(SHARED / entry["mesh"])
    load_s = time.perf_counter() - start
    plain = dataclasses.replace(mesh, textures=(), uv=None)
    bvh = build_bvh(mesh.local)
    out = {}
    for label, m, albedo in (("textured", mesh, "materials"), ("Kd only", plain, "materials"),
                             ("grey", plain, 0.8)):
        prepared = prepare_scene(None, [m], lambda _: bvh)
        out[label] = (prepared, SceneLayout.single(m.content_hash(), frames=(1,)), albedo)
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
    facts = {
        "load_s": load_s,
        "textures": len(mesh.textures),
        "texels": sum(t.pixels.shape[0] * t.pixels.shape[1] for t in mesh.textures),
        "texture_bytes": sum(t.pixels.nbytes for t in mesh.textures),
        "textured_triangles": int((mesh.texture_index >= 0).sum()),
        "triangles": len(mesh),
    }
    return camera, float(entry["ao_radius"]), out, facts


def settings_for(radius, albedo):
    from rayfarm.kernels.settings import RenderSettings

    return RenderSettings(width=WIDTH, height=HEIGHT, supersampling=1, samples=SAMPLES, ao_radius=radius,
                          albedo=albedo, seed=1, background_alpha=1.0)


def render_once(prepared, layout, camera, settings):
    from rayfarm.kernels.pipeline import render_tiles

    start = time.perf_counter()
    image, stats = render_tiles(prepared, layout, camera, settings, 1)
    return time.perf_counter() - start, image, sum(s.rays for s in stats)


def measure(repeats: int, log=print) -> dict:
    camera, radius, variants, facts = scenes()
    times = {label: [] for label in variants}
    images, rays = {}, {}
    for round_no in range(repeats + 1):  # round 0 builds the programs
        for label, (prepared, layout, albedo) in variants.items():
            seconds, image, n = render_once(prepared, layout, camera, settings_for(radius, albedo))
            if round_no:
                times[label].append(seconds)
            images[label], rays[label] = image, n
        log(f"round {round_no}: " + ", ".join(f"{k} {v[-1]:.3f} s" for k, v in times.items() if v))
    return {"times": times, "images": images, "rays": rays, "facts": facts,
            "device_bytes": {k: v[0].device_bytes() for k, v in variants.items()}}


def write_frame(image) -> pathlib.Path:
    from rayfarm.images import encode_srgb8
    from rayfarm.scheduler.output import write_png

    path = DOCS / "sibenik_textured.png"
    write_png(encode_srgb8(image), path)
    return path


def markdown(result, args) -> str:
    t, facts = result["times"], result["facts"]
    base = min(t["Kd only"])
    rows = ["| albedo | best s | median s | Mrays/s (best) | / Kd only | device bytes |", "|---|---|---|---|---|---|"]
    for label, series in t.items():
        best = min(series)
        rows.append(f"| {label} | {best:.3f} | {statistics.median(series):.3f} | "
                    f"{result['rays'][label] / best / 1e6:.2f} | {best / base:.2f} | "
                    f"{result['device_bytes'][label]:,} |")
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return "\n".join([
        "", f"Command: `.venv/bin/python bench/bench_textures.py --repeats {args.repeats}` · {now} · {machine()} · "
            "PoCL CPU device, other work sharing the cores (best and median of the rounds).", "",
        f"Sibenik, `sibenik` camera, {WIDTH}×{HEIGHT}, k = 1, {SAMPLES} AO samples (default sampler), one tile per "
        f"64 pixels as the farm renders; {facts['triangles']:,} triangles, {facts['textured_triangles']:,} of them "
        f"textured; {facts['textures']} distinct textures, {facts['texels']:,} texels, "
        f"{facts['texture_bytes'] / 2**20:.1f} MiB as linear float32 RGBA (load with textures "
        f"{facts['load_s']:.2f} s).", "",
        *rows, "",
        "![Sibenik with its textures](sibenik_textured.png)", "",
    ])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    if not (SHARED / "scenes" / "cameras.toml").exists():
        print(f"skipped: {SHARED}/scenes is absent (set RAYFARM_SHARED)")
        return 0
    result = measure(args.repeats)
    text = markdown(result, args)
    print(text)
    if not args.no_write:
        write_frame(result["images"]["textured"])
        write_section("Textures", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
