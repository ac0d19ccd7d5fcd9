"""Animated scenes: what the two-level BVH costs and what it saves.

1. **Top-level builds.** ``tlas.frame_instances`` (camera-relative boxes, the SAH
   build over them, instance records) for 10, 1,000 and 100,000 instances of the
   bunny, best of 5; the build alone (``build_bvh_boxes``) is reported apart. The
   anchor is the bottom-level build of the bunny itself (what every frame of a
   baked scene pays per bunny instead).
2. **Instanced against baked.** Sibenik plus 100 bunny instances (scaled x10 and
   scattered over the nave's floor, random turns), rendered once as instances
   (two-level) and once as one baked mesh (single-level, every bunny's triangles
   transformed into world space and built into one BVH): BVH build seconds, device
   bytes and ``render_tile`` Mrays/s for the same view, and the images' mean |diff|.
3. **Against today.** A 48-frame animation (the demo's objects at 160x90, k=1, 4 AO
   samples) through the farm on 2 local workers and embedded Redis: as one job with
   ``[[object]]`` tables, and baked into 48 per-frame meshes, one job per frame (what
   a user had to do before objects existed). Bottom-level builds, top-level builds,
   wall seconds and bytes through Redis (``INFO stats`` net input + output).
4. **Static scenes.** Sibenik's standard view through the single-level kernel and
   forced through the two-level kernel (one identity instance), on the same primary
   and AO rays (interleaved, best of 5), and ``render_tile`` on the whole frame.
   Target: two-level <= 10 % slower.

Usage: ``python bench/bench_animation.py [--quick] [--no-docs]``. Writes the
"Animation" section of docs/BENCHMARKS.md and docs/animation_instanced_vs_baked.png.
"""

import argparse
import dataclasses
import datetime
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_farm import drive  # noqa: E402
from bench_render import DeviceRays, interleaved  # noqa: E402
from common import machine, write_section  # noqa: E402
from rayfarm import queue as q  # noqa: E402
from rayfarm.bvh_cache.builders import build_bvh, build_bvh_boxes  # noqa: E402
from rayfarm.bvh_cache.tlas import frame_instances, world_boxes  # noqa: E402
from rayfarm.kernels import render  # noqa: E402
from rayfarm.kernels.pipeline import prepare_scene, render_tiles  # noqa: E402
from rayfarm.kernels.settings import RenderSettings, Tile  # noqa: E402
from rayfarm.scene.camera import Camera  # noqa: E402
from rayfarm.scene.instancing import layout_for  # noqa: E402
from rayfarm.scene.mesh import Mesh, load_mesh  # noqa: E402
from rayfarm.scene.objects import rotation_matrix  # noqa: E402

SHARED = Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
DOCS = REPO / "docs"
REPEATS = 5


def best(fn, repeats=REPEATS) -> float:
    """Smallest wall seconds of ``repeats`` calls after one warm-up."""
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return min(out)


def random_instances(n, rng, spread):
    """(linear (n,3,3), translate (n,3)): random turns about y, unit scale, in a square."""
    linear = np.stack([rotation_matrix((0.0, a, 0.0)) for a in rng.uniform(0, 360, n)])
    translate = np.c_[rng.uniform(-spread, spread, n), np.zeros(n), rng.uniform(-spread, spread, n)]
    return linear, translate


# --- 1. top-level builds ---------------------------------------------------------------


def tlas_builds(bunny, counts, rng) -> list:
    """Rows: instances, frame_instances seconds, build_bvh_boxes seconds."""
    scene = prepare_scene(None, [bunny], lambda m: build_bvh(m.local, "sweep"))
    bottom = best(lambda: build_bvh(bunny.local, "sweep"), 3)
    rows = []
    for n in counts:
        linear, translate = random_instances(n, rng, 10.0 * np.sqrt(n))
        meshes = np.zeros(n, dtype=np.int64)
        cam = np.array([0.0, 1.0, 0.0])
        whole = best(lambda: frame_instances(scene.buffers.slots, meshes, linear, translate, cam, "sweep"))
        slot = scene.buffers.slots[0]
        A = np.concatenate([linear, (translate - cam)[:, :, None]], axis=2)
        lo, hi = world_boxes(np.repeat(slot.local_lo[None], n, 0), np.repeat(slot.local_hi[None], n, 0), A)
        alone = best(lambda: build_bvh_boxes(lo, hi, "sweep"))
        rows.append({"instances": n, "frame_s": whole, "build_s": alone, "bottom_s": bottom})
    return rows


# --- 2. instanced against baked ------------------------------------------------------------


def sibenik_camera():
    """Sibenik's standard camera and its AO radius."""
    entry = tomllib.loads((SHARED / "scenes" / "cameras.toml").read_text())["sibenik"]
    cam = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
    return cam, float(entry["ao_radius"])


def bunny_placements(bunny, sibenik, n, rng):
    """n (linear, translate): bunnies x4 standing on Sibenik's floor, random turns."""
    lo, hi = sibenik.bbox()
    blo, bhi = bunny.bbox()
    scale = 10.0
    linear = np.stack([rotation_matrix((0.0, a, 0.0)) * scale for a in rng.uniform(0, 360, n)])
    floor = lo[1] + 0.05 * (hi[1] - lo[1])
    xs = rng.uniform(lo[0] + 0.15 * (hi[0] - lo[0]), hi[0] - 0.15 * (hi[0] - lo[0]), n)
    zs = rng.uniform(lo[2] + 0.3 * (hi[2] - lo[2]), hi[2] - 0.3 * (hi[2] - lo[2]), n)
    translate = np.c_[xs, np.full(n, floor - scale * blo[1]), zs]
    return linear, translate


def baked_mesh(sibenik, bunny, linear, translate) -> Mesh:
    """One float64 world-space mesh: Sibenik plus every bunny transformed (what a user bakes)."""
    b64 = bunny.local.astype(np.float64) + np.asarray(bunny.centre)
    parts = [sibenik.local.astype(np.float64) + np.asarray(sibenik.centre)]
    parts += [np.einsum("ij,nkj->nki", L, b64) + t for L, t in zip(linear, translate)]
    index = np.concatenate([sibenik.material_index, np.full(len(b64) * len(linear), len(sibenik.materials))])
    return Mesh.from_world(np.concatenate(parts), index, list(sibenik.materials) + list(bunny.materials))


def instanced_vs_baked(sibenik, bunny, n, width, height, samples, rng) -> dict:
    """Build, memory and render rate of the same scene as instances and baked."""
    camera, radius = sibenik_camera()
    settings = RenderSettings(width=width, height=height, supersampling=1, samples=samples, sampler="cosine",
                              ao_radius=radius, albedo=1.0, tile=max(width, height))
    linear, translate = bunny_placements(bunny, sibenik, n, rng)
    items = [(0, np.hstack([np.eye(3), np.zeros((3, 1))]))]
    items += [(1, np.hstack([L, t[:, None]])) for L, t in zip(linear, translate)]
    out = {}
    t0 = time.perf_counter()
    inst = prepare_scene(None, [sibenik, bunny], lambda m: build_bvh(m.local, "sweep"))
    out["inst_build"] = time.perf_counter() - t0
    inst_layout = layout_for(["sibenik", "bunny"], {0: items})
    baked = baked_mesh(sibenik, bunny, linear, translate)
    t0 = time.perf_counter()
    flat = prepare_scene(None, [baked], lambda m: build_bvh(m.local, "sweep"))
    out["baked_build"] = time.perf_counter() - t0
    flat_layout = layout_for(["baked"], {0: [(0, items[0][1])]})
    whole = Tile(0, 0, width, height)
    runs = {"inst": (None, lambda: inst.render(inst_layout, camera, settings, whole, 0)),
            "baked": (None, lambda: flat.render(flat_layout, camera, settings, whole, 0))}
    secs = interleaved(runs, 3)
    img_i, st_i = inst.render(inst_layout, camera, settings, whole, 0)
    img_b, st_b = flat.render(flat_layout, camera, settings, whole, 0)
    out.update(
        triangles_inst=len(sibenik) + len(bunny), triangles_baked=len(baked),
        bytes_inst=inst.device_bytes(), bytes_baked=flat.device_bytes(),
        mrays_inst=st_i.rays / secs["inst"] / 1e6, mrays_baked=st_b.rays / secs["baked"] / 1e6,
        rays_inst=st_i.rays, rays_baked=st_b.rays,
        mean_diff=float(np.abs(img_i[..., :3] - img_b[..., :3]).mean()),
    )
    # the picture: the same view with 32 samples and materials, so the bunnies show
    shown = dataclasses.replace(settings, samples=32, albedo="materials", width=640, height=360, tile=640)
    whole = Tile(0, 0, 640, 360)
    _write_pair(inst.render(inst_layout, camera, shown, whole, 0)[0], flat.render(flat_layout, camera, shown, whole, 0)[0],
                DOCS / "animation_instanced_vs_baked.png")
    return out


def _write_pair(a, b, path) -> None:
    """Instanced (left) and baked (right) side by side, as one PNG."""
    from rayfarm.kernels.stillio import write_still

    write_still(np.concatenate([a, np.ones((a.shape[0], 4, 4), np.float32), b], axis=1), path, overwrite=True)


# --- 3. against today: the farm ------------------------------------------------------------


def redis_bytes(client) -> int:
    """Bytes in and out of the Redis server so far."""
    info = client.info("stats")
    return int(info["total_net_input_bytes"]) + int(info["total_net_output_bytes"])


def small_demo_job(out_root, frames):
    """The demo job at 160x90, k=1, 4 samples, on the given frames."""
    from rayfarm.scene.jobspec import load_job

    job = load_job(REPO / "examples" / "orbit.toml", out_root=out_root)
    s = dataclasses.replace(job.render, width=160, height=90, supersampling=1, samples=4, tile=32)
    return dataclasses.replace(job, render=s, frames=list(frames), name="anim")


def write_obj(path: Path, triangles) -> None:
    """A triangle soup as OBJ with full float64 precision (one vertex per corner)."""
    t = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
    n = len(t) // 3
    with open(path, "w") as fh:
        np.savetxt(fh, t, fmt="v %.17g %.17g %.17g")
        np.savetxt(fh, np.arange(1, 3 * n + 1).reshape(n, 3), fmt="f %d %d %d")


def baked_jobs(job, tmp: Path) -> list:
    """One job per frame, each with that frame's instances baked into one world mesh."""
    from rayfarm.scene.instancing import load_scene

    meshes, layout = load_scene(job)
    jobs = []
    for f in job.frames:
        p = layout.placement(f)
        parts = [np.einsum("ij,nkj->nki", a[:, :3], meshes[m].local.astype(np.float64) + np.asarray(meshes[m].centre))
                 + a[:, 3] for m, a in zip(p.mesh, p.affine)]
        path = tmp / f"baked_{f:04d}.obj"
        write_obj(path, np.concatenate(parts))
        jobs.append(dataclasses.replace(job, name=f"baked-{f}", frames=[f], objects=(), mesh_paths=[path],
                                        scene_transform=None))
    return jobs


def farm_run(jobs, tmp: Path, workers: int = 2) -> dict:
    """Submit ``jobs`` to a fresh embedded Redis with local workers; builds, time, bytes."""
    from rayfarm.redisconn import EmbeddedRedis, connect
    from rayfarm.scheduler.commands import spawn_workers, stop_workers
    from rayfarm.scheduler.service import Scheduler
    from rayfarm.scheduler.submit import submit_job

    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "logs").mkdir()
    with EmbeddedRedis(tmp / "redis") as server:
        client = connect(server.url)
        farm = q.FarmQueue(client)
        procs = spawn_workers(server.url, workers, tmp / "logs", cache_dir=tmp / "cache", lease_s=10.0)
        try:
            sched = Scheduler(client, out_root=tmp / "out", lease_s=10.0)
            b0 = redis_bytes(client)
            t0 = time.perf_counter()
            ids = [submit_job(farm, job) for job in jobs]
            for job_id in ids:
                drive(client, job_id, sched)
            wall = time.perf_counter() - t0
            moved = redis_bytes(client) - b0
            counters = [farm.progress(i)["bvh"] for i in ids]
        finally:
            stop_workers(procs)
    total = lambda name: int(sum(float(c.get(name, 0)) for c in counters))  # noqa: E731
    return {"jobs": len(jobs), "wall": wall, "bytes": moved, "builds": total("builds"),
            "tlas_builds": total("tlas_builds"), "build_s": sum(float(c.get("build_seconds", 0)) for c in counters)}


# --- 4. static scenes: single- against two-level ------------------------------------------------


def static_cost(sibenik, width, height, samples) -> dict:
    """Same rays through the single-level and the two-level kernel (identity instance)."""
    camera, radius = sibenik_camera()
    scene = prepare_scene(None, [sibenik], lambda m: build_bvh(m.local, "sweep"))
    single = layout_for(["s"], {0: [(0, np.hstack([np.eye(3), np.zeros((3, 1))]))]})
    forced = layout_for(["s"], {0: [(0, np.hstack([np.eye(3), np.zeros((3, 1))]))]}, force_two_level=True)
    frame, _ = scene.frame_setup(forced, 0, camera)
    settings = RenderSettings(width=width, height=height, supersampling=1, samples=samples, sampler="cosine",
                              ao_radius=radius, albedo=1.0, tile=max(width, height))
    whole = Tile(0, 0, width, height)
    rays = render.export_rays(scene.buffers, camera, settings, whole, instances=frame)  # camera-relative
    prim_d = rays["primary_dir"]
    prim_o = np.zeros_like(prim_d)
    ao = (np.c_[rays["ao_origin"], rays["ao_tmax"]], rays["ao_dir"])
    # the single-level kernel's frame is the mesh's local one: the same rays, shifted by camera - centre
    shift = (np.asarray(camera.position) - scene.buffers.centre).astype(np.float32)
    prim_1 = DeviceRays(scene.buffers, prim_o + shift, prim_d)
    prim_2 = DeviceRays(scene.buffers, prim_o, prim_d, frame)
    ao_1 = DeviceRays(scene.buffers, np.c_[ao[0][:, :3] + shift, ao[0][:, 3]], ao[1])
    ao_2 = DeviceRays(scene.buffers, ao[0], ao[1], frame)
    runs = {
        "prim_single": (None, prim_1.closest("ordered")), "prim_two": (None, prim_2.closest("ordered")),
        "ao_single": (None, ao_1.any("skip")), "ao_two": (None, ao_2.any("skip")),
        "render_single": (None, lambda: scene.render(single, camera, settings, whole, 0)),
        "render_two": (None, lambda: scene.render(forced, camera, settings, whole, 0)),
    }
    secs = interleaved(runs, REPEATS)
    img_1, _ = scene.render(single, camera, settings, whole, 0)
    img_2, _ = scene.render(forced, camera, settings, whole, 0)
    return {"primary": len(prim_d), "ao": len(ao[1]), **secs,
            "mean_diff": float(np.abs(img_1[..., :3] - img_2[..., :3]).mean())}


# --- report -------------------------------------------------------------------------------


def report(tl, ib, farm_rows, st, args, date) -> str:
    """The markdown section."""
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    lines = [
        f"Command: `python bench/bench_animation.py{' --quick' if args.quick else ''}` (commit {commit}), {date}, "
        f"{machine()}; PoCL CPU device, both cores. Best of {REPEATS} unless noted.",
        "",
        "### Top-level builds (per frame)",
        "",
        "| instances | frame setup (boxes + SAH build + records) | SAH build alone | per instance | "
        "bunny bottom-level build (the anchor) |",
        "|---:|---:|---:|---:|---:|",
    ]
    for r in tl:
        lines.append(f"| {r['instances']:,} | {r['frame_s'] * 1e3:.2f} ms | {r['build_s'] * 1e3:.2f} ms | "
                     f"{r['frame_s'] / r['instances'] * 1e6:.2f} µs | {r['bottom_s'] * 1e3:.1f} ms |")
    lines += [
        "",
        f"### Instanced against baked: Sibenik + {args.bunnies} bunnies, {args.width}x{args.height}, "
        f"{args.samples} cosine AO samples",
        "",
        "| | triangles stored | BVH build | device bytes | render_tile Mrays/s | rays |",
        "|---|---:|---:|---:|---:|---:|",
        f"| instances (two-level) | {ib['triangles_inst']:,} | {ib['inst_build']:.2f} s | "
        f"{ib['bytes_inst'] / 2**20:.1f} MiB | {ib['mrays_inst']:.2f} | {ib['rays_inst']:,} |",
        f"| baked (one mesh) | {ib['triangles_baked']:,} | {ib['baked_build']:.2f} s | "
        f"{ib['bytes_baked'] / 2**20:.1f} MiB | {ib['mrays_baked']:.2f} | {ib['rays_baked']:,} |",
        "",
        f"Instanced renders at {ib['mrays_inst'] / ib['mrays_baked']:.2f}x the baked mesh's rate with "
        f"{ib['bytes_baked'] / ib['bytes_inst']:.0f}x less device memory; the images differ by mean |diff| "
        f"{ib['mean_diff']:.2e} (float32 rounding of the baked world coordinates). "
        "`docs/animation_instanced_vs_baked.png`: instanced left, baked right.",
        "",
        f"### Against today: {args.frames} frames through the farm (2 workers, embedded Redis)",
        "",
        "The demo's scene (ground + 4 teapot instances, moving) at 160x90, k=1, 4 samples. *Baked* is "
        "what a user had to do before `[[object]]`: every frame's instances transformed into one mesh "
        "file, one job per frame.",
        "",
        "| | jobs | bottom-level builds | build s (sum) | top-level builds | wall s | bytes through Redis |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in farm_rows:
        lines.append(f"| {name} | {r['jobs']} | {r['builds']} | {r['build_s']:.2f} | {r['tlas_builds']} | "
                     f"{r['wall']:.1f} | {r['bytes'] / 2**20:.1f} MiB |")
    ratio = lambda a, b: st[a] / st[b]  # noqa: E731
    lines += [
        "",
        f"### Static scenes: Sibenik, single-level against forced two-level (one identity instance), "
        f"{args.width}x{args.height}",
        "",
        "| query | rays | single-level | two-level | two-level / single-level time |",
        "|---|---:|---:|---:|---:|",
        f"| primary, closest hit (B) | {st['primary']:,} | {st['prim_single'] * 1e3:.1f} ms | "
        f"{st['prim_two'] * 1e3:.1f} ms | {ratio('prim_two', 'prim_single'):.3f} |",
        f"| AO, any hit (A) | {st['ao']:,} | {st['ao_single'] * 1e3:.1f} ms | {st['ao_two'] * 1e3:.1f} ms | "
        f"{ratio('ao_two', 'ao_single'):.3f} |",
        f"| render_tile, whole frame | | {st['render_single'] * 1e3:.1f} ms | {st['render_two'] * 1e3:.1f} ms | "
        f"{ratio('render_two', 'render_single'):.3f} |",
        "",
        f"Target: two-level <= 1.10x. Images: mean |diff| {st['mean_diff']:.2e}.",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run the four measurements, print the section, update the docs."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, print only")
    ap.add_argument("--no-docs", action="store_true")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--bunnies", type=int, default=100)
    args = ap.parse_args(argv)
    if not (SHARED / "scenes").is_dir():
        print(f"bench_animation needs the shared scenes at {SHARED / 'scenes'}", file=sys.stderr)
        return 1
    if args.quick:
        args.width, args.height, args.bunnies, args.no_docs = 96, 54, 10, True
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    rng = np.random.default_rng(8)
    bunny = load_mesh(SHARED / "scenes" / "bunny" / "stanford-bunny.obj")
    sibenik = load_mesh(SHARED / "scenes" / "sibenik" / "sibenik.obj")
    tl = tlas_builds(bunny, (10, 1000) if args.quick else (10, 1000, 100_000), rng)
    st = static_cost(sibenik, args.width, args.height, args.samples)
    ib = instanced_vs_baked(sibenik, bunny, args.bunnies, args.width, args.height, args.samples, rng)
    frames = range(1, 5) if args.quick else range(1, 49)
    args.frames = len(frames)
    with tempfile.TemporaryDirectory(prefix="bench-anim-") as tmpdir:
        tmp = Path(tmpdir)
        job = small_demo_job(tmp / "out", frames)
        farm_rows = [("objects (two-level)", farm_run([job], tmp / "objects")),
                     ("baked per frame (today)", farm_run(baked_jobs(job, tmp), tmp / "baked"))]
    body = report(tl, ib, farm_rows, st, args, date)
    print(body)
    if not args.no_docs:
        write_section("Animation", body, keep_from="### Findings")
    return 0


if __name__ == "__main__":
    sys.exit(main())
