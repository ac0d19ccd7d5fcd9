"""Ray throughput of the OpenCL traversals against Embree on the identical rays.

For Sibenik and Conference with the standard cameras (shared/scenes/cameras.toml):

* primary rays: the camera rays of a W×H frame, exported from the device
  (``render.export_rays``), traced for the closest hit by traversal B (ordered)
  and A (the seed's skip), and by Embree ``run(..., output=1)``;
* AO rays: the cosine-sampler rays render_tile traces from those hits (camera's
  ``ao_radius``), traced for any hit by A and B, and by Embree ``OCCLUDED``.

Both sides run on every core: PoCL's pthread device uses one thread per core;
embreex traces single rays in a Cython loop that releases the GIL, so the rays
are split across one Python thread per core. Each number is the best of
``REPEATS`` runs of the kernel alone (buffers already on the device; PoCL's CPU
"device" memory is host memory, so this excludes only a memcpy). Also timed:
render_tile on the whole frame (camera + AO rays together). Writes
docs/render_<scene>.png (the measured view) and the "Rendering" section of
docs/BENCHMARKS.md.

Both BVH layouts are measured on the same rays: the seed's flat binary tree (traversals
A and B) and the wide layout (the default); ``--json`` prints, as the last line of
stdout, {"scenes": [{scene, primary_mrays, ao_mrays, embree_primary_mrays,
embree_ao_mrays, primary_vs_embree, ao_vs_embree, ...}]} for the wide layout.

Usage: .venv/bin/python bench/bench_render.py [--width 640 --height 360 --samples 8]
       [--scenes NAME ...] [--no-docs] [--json]
"""

import argparse
import datetime
import json
import os
import pathlib
import sys
import threading
import time
import tomllib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from common import cpu_model, write_section  # noqa: E402

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
DOCS = REPO / "docs"
REPEATS = 5
SCENE_NAMES = ("sibenik", "conference", "sibenik-mirrored")
# Not a standard camera: Sibenik seen from the other end of the nave (x mirrored),
# so that rays run against the BVH's array order (see the notes in BENCHMARKS.md).
EXTRA_VIEWS = {"sibenik-mirrored": ("sibenik", {"position": [18.0, -11.0, 0.0]})}




def best_of(fn, repeats=REPEATS) -> float:
    """Smallest wall time of ``repeats`` calls of fn (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def interleaved(runs, rounds=None) -> dict:
    """Best seconds per variant over ``rounds`` rounds that run every variant once each."""
    rounds = rounds or REPEATS
    for _, fn in runs.values():
        fn()  # warm-up: program build, first-launch JIT
    best = {key: float("inf") for key in runs}
    for _ in range(rounds):
        for key, (_, fn) in runs.items():
            start = time.perf_counter()
            fn()
            best[key] = min(best[key], time.perf_counter() - start)
    return best


class DeviceRays:
    """Rays already on the device and a function that traces them with one kernel."""

    def __init__(self, scene, origins, dirs, frame=None):
        import pyopencl as cl

        from rayfarm.kernels import render

        self.scene, self.n = scene, len(dirs)
        mf = cl.mem_flags
        self.o = cl.Buffer(scene.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=render._float4(origins))
        self.d = cl.Buffer(scene.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=render._float4(dirs))
        self.t = cl.Buffer(scene.context, mf.READ_WRITE, 4 * self.n)
        self.leaf = cl.Buffer(scene.context, mf.READ_WRITE, 4 * self.n)
        self.slot = cl.Buffer(scene.context, mf.READ_WRITE, 4 * self.n)
        self.frame = frame

    def closest(self, traversal, packets=False):
        """Callable tracing every ray for the closest hit with ``traversal``, or in packets
        of 16 (wide layout)."""
        from rayfarm.kernels import render

        features = render.scene_features(self.scene, self.frame, traversal=traversal, packets=packets)
        return self._run("closest_hit", features, self.t, self.leaf, self.slot)

    def any(self, traversal, packets=False):
        """Callable tracing every ray for any hit with ``traversal`` (tmax in origin.w), or
        in packets of 16 (wide layout)."""
        from rayfarm.kernels import render

        features = render.scene_features(self.scene, self.frame, any_traversal=traversal, packets=packets)
        return self._run("any_hit", features, self.t)

    def _run(self, query, features, *outputs):
        """Callable launching ray query ``query`` over every ray (render.ray_query)."""
        from rayfarm.kernels import render

        s = self.scene
        k, size, local = render.ray_query(s.device, query, features, self.n)
        args = (*render.scene_args(s, self.frame), self.o, self.d, np.uint32(self.n), *outputs)

        def run():
            k(s.queue, size, local, *args)
            s.queue.finish()

        return run


def embree_scene(triangles):
    """An embreex scene over the float32 triangles (built at the first query)."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(triangles, dtype=np.float32))
    scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))  # build now, not in the timing
    return scene


def embree_run(scene, origins, dirs, threads, query, dists=None):
    """Trace with embreex on ``threads`` Python threads (its loop releases the GIL)."""
    n = len(dirs)
    bounds = np.linspace(0, n, threads + 1).astype(int)
    results = [None] * threads

    def work(i):
        sl = slice(bounds[i], bounds[i + 1])
        kw = {"dists": dists[sl]} if dists is not None else {}
        if query == "INTERSECT":
            results[i] = scene.run(origins[sl], dirs[sl], output=1, **kw)["primID"]
        else:
            results[i] = scene.run(origins[sl], dirs[sl], query="OCCLUDED", **kw)

    pool = [threading.Thread(target=work, args=(i,)) for i in range(threads)]
    for th in pool:
        th.start()
    for th in pool:
        th.join()
    return np.concatenate(results)


def embree_forked(triangles, origins, dirs, procs, query, dists=None, repeats=REPEATS) -> float:
    """Best wall seconds of Embree on ``procs`` forked processes, one slice of rays each.

    For when embreex's loop holds the GIL (its INTERSECT path with ``output=1`` does
    not speed up on threads). Each child builds its own scene before the clock
    starts; parent and children talk through pipes (no pickle).
    """
    bounds = np.linspace(0, len(dirs), procs + 1).astype(int)
    children = []
    for i in range(procs):
        go_r, go_w = os.pipe()
        done_r, done_w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: build, then trace its slice on every "go"
            try:
                scene = embree_scene(triangles)
                sl = slice(bounds[i], bounds[i + 1])
                kw = {} if dists is None else {"dists": dists[sl]}
                os.write(done_w, b"r")
                for _ in range(repeats + 1):
                    os.read(go_r, 1)
                    if query == "INTERSECT":
                        scene.run(origins[sl], dirs[sl], output=1, **kw)
                    else:
                        scene.run(origins[sl], dirs[sl], query="OCCLUDED", **kw)
                    os.write(done_w, b"d")
            finally:
                os._exit(0)
        children.append((pid, go_w, done_r))
    for _, _, done_r in children:
        os.read(done_r, 1)
    times = []
    for _ in range(repeats + 1):  # the first round is a warm-up
        start = time.perf_counter()
        for _, go_w, _ in children:
            os.write(go_w, b"g")
        for _, _, done_r in children:
            os.read(done_r, 1)
        times.append(time.perf_counter() - start)
    for pid, go_w, done_r in children:
        os.waitpid(pid, 0)
        os.close(go_w)
        os.close(done_r)
    return min(times[1:])


def missing_rays(triangles, n: int):
    """``n`` float32 rays that start outside the mesh's box and point away from it: an
    embreex call on them costs its per-ray wrapper work and one root-box miss."""
    flat = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
    lo, hi = flat.min(0), flat.max(0)
    d = np.random.default_rng(1).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = (lo + hi) / 2 + 10.0 * max(float((hi - lo).max()), 1.0) * d
    return o.astype(np.float32), d.astype(np.float32)


def embree_floor_ns(emb, triangles, n: int, threads: int, query: str, how: str) -> float:
    """ns per ray of an embreex call on ``n`` missing rays, the same way (threads or forked
    processes) as the measured call: the overhead the Embree column leaves out. It holds a
    root-box test of Embree's own, so Embree's own work is, if anything, overstated."""
    o, d = missing_rays(triangles, n)
    dists = np.full(n, np.inf, dtype=np.float32) if query == "OCCLUDED" else None
    if how == "processes":
        seconds = embree_forked(triangles, o, d, threads, query, dists)
    else:
        seconds = best_of(lambda: embree_run(emb, o, d, threads, query, dists))
    return seconds / n * 1e9


def own_rate(call_rate: float, floor_ns: float) -> float:
    """Rays per second of Embree's own work: per-ray seconds of the call minus the floor."""
    return 1.0 / max(1.0 / call_rate - floor_ns * 1e-9, 1e-12)


def bench_scene(name, entry, args, threads):
    """Measure one scene; return a dict of numbers."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels import render
    from rayfarm.kernels.pipeline import PreparedScene, render_tiles
    from rayfarm.scene.instancing import SceneLayout
    from rayfarm.kernels.settings import RenderSettings, Tile
    from rayfarm.kernels.stillio import write_still
    from rayfarm.scene.camera import Camera
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(SHARED / entry["mesh"])
    bvh = build_bvh(mesh.triangles, "sweep")
    scene = render.upload_scene(None, mesh, bvh)
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
    settings = RenderSettings(width=args.width, height=args.height, supersampling=1, samples=args.samples,
                              sampler="cosine", ao_radius=float(entry["ao_radius"]), albedo=1.0, tile=args.width)
    frame = Tile(0, 0, args.width, args.height)
    rays = render.export_rays(scene, camera, settings, frame)
    # 4 x 4 pixel blocks in a row, the packets' order (every side traces the same order)
    prim_d = np.ascontiguousarray(block_order(rays["primary_dir"], args.width, args.height))
    prim_o = np.ascontiguousarray(np.broadcast_to(rays["primary_origin"], prim_d.shape), dtype=np.float32)
    ao_o, ao_d, ao_t = rays["ao_origin"], rays["ao_dir"], rays["ao_tmax"]
    out = {"scene": name, "triangles": len(mesh.triangles), "primary": len(prim_d), "ao": len(ao_d),
           "depth": bvh.depth()}

    prim = DeviceRays(scene, prim_o, prim_d)
    ao = DeviceRays(scene, np.c_[ao_o, ao_t], ao_d)
    wide = render.upload_scene(None, mesh, bvh, "wide")
    prim_w = DeviceRays(wide, prim_o, prim_d)
    ao_w = DeviceRays(wide, np.c_[ao_o, ao_t], ao_d)
    emb = embree_scene(mesh.triangles)
    runs = {
        "prim_B": (len(prim_d), prim.closest("ordered")),
        "prim_A": (len(prim_d), prim.closest("skip")),
        "prim_W": (len(prim_d), prim_w.closest("ordered")),
        "prim_P": (len(prim_d), prim_w.closest("ordered", packets=True)),
        "ao_A": (len(ao_d), ao.any("skip")),
        "ao_B": (len(ao_d), ao.any("ordered")),
        "ao_W": (len(ao_d), ao_w.any("skip")),
        "ao_P": (len(ao_d), ao_w.any("skip", packets=True)),
        "prim_embree_threads": (len(prim_d), lambda: embree_run(emb, prim_o, prim_d, threads, "INTERSECT")),
        "ao_embree_threads": (len(ao_d), lambda: embree_run(emb, ao_o, ao_d, threads, "OCCLUDED", ao_t)),
        "prim_embree_1t": (len(prim_d), lambda: embree_run(emb, prim_o, prim_d, 1, "INTERSECT")),
        "ao_embree_1t": (len(ao_d), lambda: embree_run(emb, ao_o, ao_d, 1, "OCCLUDED", ao_t)),
    }
    # the farm's path: render_tile on the whole frame (camera + AO rays in one kernel)
    for tr, key, sc, packets in (("ordered", "B", scene, False), ("skip", "A", scene, False),
                                 ("ordered", "W1", wide, False), ("ordered", "W", wide, True)):
        s = RenderSettings(**{**settings.__dict__, "traversal": tr, "packets": packets})
        rays_traced = render.render_tile(sc, camera, s, frame)[1].rays
        runs[f"tile_{key}"] = (rays_traced, lambda s=s, sc=sc: render.render_tile(sc, camera, s, frame))
    # interleaved rounds: a burst of load from other processes hits every variant alike
    best = interleaved(runs)
    for key, (count, _) in runs.items():
        out[key] = count / best[key]
    # Embree on all cores: the better of threads and forked processes
    prim_procs = embree_forked(mesh.triangles, prim_o, prim_d, threads, "INTERSECT")
    ao_procs = embree_forked(mesh.triangles, ao_o, ao_d, threads, "OCCLUDED", ao_t)
    out["prim_embree_call"] = max(out["prim_embree_threads"], len(prim_d) / prim_procs)
    out["ao_embree_call"] = max(out["ao_embree_threads"], len(ao_d) / ao_procs)
    out["embree_how"] = ("threads" if out["prim_embree_call"] == out["prim_embree_threads"] else "processes",
                         "threads" if out["ao_embree_call"] == out["ao_embree_threads"] else "processes")
    # Embree's own work: the call minus embreex's per-ray wrapper cost, measured apart
    out["prim_embree_floor_ns"] = embree_floor_ns(emb, mesh.triangles, len(prim_d), threads, "INTERSECT",
                                                  out["embree_how"][0])
    out["ao_embree_floor_ns"] = embree_floor_ns(emb, mesh.triangles, len(ao_d), threads, "OCCLUDED",
                                                out["embree_how"][1])
    out["prim_embree"] = own_rate(out["prim_embree_call"], out["prim_embree_floor_ns"])
    out["ao_embree"] = own_rate(out["ao_embree_call"], out["ao_embree_floor_ns"])

    # the same answers on the same rays (sanity, not a test)
    _, seed_leaf, tri = render.closest_hit(scene, prim_o, prim_d)
    out["prim_agree"] = float(np.mean(tri == embree_run(emb, prim_o, prim_d, threads, "INTERSECT")))
    occluded = render.any_hit(scene, np.c_[ao_o, ao_t], ao_d)
    out["ao_agree"] = float(np.mean(occluded == (embree_run(emb, ao_o, ao_d, threads, "OCCLUDED", ao_t) >= 0)))
    # the wide walk answers exactly as the seed's (tests/kernels/test_wide.py); checked here too
    out["wide_same"] = bool(np.array_equal(render.closest_hit(wide, prim_o, prim_d)[1], seed_leaf)
                            and np.array_equal(render.any_hit(wide, np.c_[ao_o, ao_t], ao_d), occluded))
    out["packets_same"] = bool(np.array_equal(render.closest_hit(wide, prim_o, prim_d, packets=True)[1], seed_leaf)
                               and np.array_equal(render.any_hit(wide, np.c_[ao_o, ao_t], ao_d, packets=True),
                                                  occluded))

    image, _ = render_tiles(PreparedScene(scene), SceneLayout.single(name), camera,
                            RenderSettings(**{**settings.__dict__, "samples": 32, "albedo": "materials", "tile": 64}))
    write_still(image, DOCS / f"render_{name}.png", overwrite=True)
    return out


def block_order(rows, width, height):
    """Per-pixel rows (row-major, width x height) reordered into 4 x 4 blocks."""
    return rows.reshape(height // 4, 4, width // 4, 4, -1).transpose(0, 2, 1, 3, 4).reshape(width * height, -1)


RING_COUNTS = (16, 64, 256)


def ring_bias_table() -> str:
    """Ring sampler bias (value - exact) on the analytic AO cases, beside the cosine
    sampler's per-pixel standard deviation at the same number of directions."""
    from rayfarm.kernels import samplers
    from tests.kernels import _analytic, _scenes

    head = " | ".join(f"ring bias @{samplers.samples_used('ring', n)} | cosine σ @{samplers.samples_used('ring', n)}"
                      for n in RING_COUNTS)
    lines = [f"| case | exact | {head} |", "|---|---|" + "---|---|" * len(RING_COUNTS)]
    for case in _analytic.cases():
        scene = _scenes.upload(_scenes.soup(case.triangles))
        cells = []
        for n in RING_COUNTS:
            used = samplers.samples_used("ring", n)
            ring = _analytic.render_case(case, "ring", n, scene)[0]
            cosine = _analytic.render_case(case, "cosine", used, scene)
            cells += [f"{ring - case.expected:+.4f}", f"{cosine.std(ddof=1):.4f}"]
        lines.append(f"| {case.name} | {case.expected:.4f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


ERROR_SAMPLES = 64


def sampler_error_table() -> str:
    """Per-pixel RMS error against the exact AO of every sampler at the same direction count."""
    from rayfarm.kernels import samplers
    from tests.kernels import _analytic, _scenes

    names = list(samplers.SAMPLERS)
    used = samplers.samples_used("ring", ERROR_SAMPLES)
    lines = ["| case | exact | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for case in _analytic.cases():
        scene = _scenes.upload(_scenes.soup(case.triangles))
        cells = []
        for name in names:
            ao = _analytic.render_case(case, name, used, scene)
            cells.append(f"{np.sqrt(np.mean((ao - case.expected) ** 2)):.4f}")
        lines.append(f"| {case.name} | {case.expected:.4f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table(rows, args, threads) -> str:
    """The markdown section for docs/BENCHMARKS.md."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = f".venv/bin/python bench/bench_render.py --width {args.width} --height {args.height} --samples {args.samples}"
    lines = [
        f"Command: `{cmd}`, {now}, nproc {os.cpu_count()}, {cpu_model()}.",
        "",
        f"Mrays/s, best of {REPEATS}. Primary: the {args.width}×{args.height} camera rays of the standard view "
        f"(closest hit). AO: the {args.samples} cosine-sampler rays per hit that render_tile traces, with the "
        f"camera's `ao_radius` (any hit). Rays exported from the device (`render.export_rays`) and traced by both "
        f"sides unchanged. Threads: PoCL pthread device, {threads} threads; Embree (embreex single-ray `run`) on "
        f"{threads} Python threads or {threads} forked processes, whichever was faster (named in the last column), "
        f"and on 1 thread in parentheses (the raw call). Embree columns and ratios are Embree's own work: the "
        f"call's seconds minus embreex's per-ray wrapper cost (converting and looping over the rays in Python-side "
        f"code), measured apart as the same call on as many rays that start outside the scene's box and point away "
        f"from it; the wide table gives the raw call rate and that cost in ns per ray. The cost includes one "
        f"root-box miss of Embree's own, so Embree's own work is, if anything, overstated. BVH: `sweep`, one "
        "triangle per leaf. `render_tile` = the farm's kernel on the whole frame (primary + AO, traversal as "
        "named, AO always A). Agree = fraction of rays where our hit (triangle / occluded) equals Embree's.",
        "",
        "Seed layout (the presentation's flat binary tree, traversals B and A):",
        "",
        "| scene | tris | depth | rays prim / AO | B prim | A prim | Embree prim (1t) | B/Embree prim | "
        "A/Embree prim | B/A prim | A AO | B AO | Embree AO (1t) | A/Embree AO | B/Embree AO | A/B AO | "
        "render_tile B / A | agree prim / AO | Embree on |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    m = 1e6
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['triangles']:,} | {r['depth']} | {r['primary']:,} / {r['ao']:,} "
            f"| {r['prim_B'] / m:.2f} | {r['prim_A'] / m:.2f} | {r['prim_embree'] / m:.2f} ({r['prim_embree_1t'] / m:.2f}) "
            f"| {r['prim_B'] / r['prim_embree']:.2f} | {r['prim_A'] / r['prim_embree']:.2f} "
            f"| {r['prim_B'] / r['prim_A']:.2f} "
            f"| {r['ao_A'] / m:.2f} | {r['ao_B'] / m:.2f} | {r['ao_embree'] / m:.2f} ({r['ao_embree_1t'] / m:.2f}) "
            f"| {r['ao_A'] / r['ao_embree']:.2f} | {r['ao_B'] / r['ao_embree']:.2f} | {r['ao_A'] / r['ao_B']:.2f} "
            f"| {r['tile_B'] / m:.2f} / {r['tile_A'] / m:.2f} | {r['prim_agree']:.4f} / {r['ao_agree']:.4f} "
            f"| {' / '.join(r['embree_how'])} |"
        )
    lines += [
        "",
        "Wide layout (the default: 4 children per node, up to 4 triangles per leaf, float4 lanes; "
        "bvh_cache/wide.py), the same rays and the same Embree runs. \"Same\" = every closest hit and "
        "any-hit answer equal to the seed layout's (bit for bit). Goals: primary and AO ≥ 1.0× Embree; "
        "render_tile ≥ 1.7× today's kernels (the seed layout, B). Packets: primary rays 16 at a time, "
        "4 × 4 pixel blocks, and AO rays 16 at a time in render_tile's order (a subpixel's samples, then the "
        "next subpixel's) (kernels/packets.cl; the default on CPU devices); `render_tile wide` uses both, "
        "`1 ray` is the same kernel with one ray per work-item. Primary rays are in 4 × 4 block order for "
        "every column.",
        "",
        "| scene | wide prim | wide packets prim | Embree prim (call; embreex ns/ray) | wide/Embree prim "
        "| packets/Embree prim | packets/wide prim | wide/seed B prim | wide AO | wide packets AO "
        "| Embree AO (call; embreex ns/ray) | wide/Embree AO | packets/Embree AO | packets/wide AO | wide/seed A AO "
        "| render_tile wide (1 ray) | render_tile wide / seed B | packets / 1 ray | same as seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['prim_W'] / m:.2f} | {r['prim_P'] / m:.2f} "
            f"| {r['prim_embree'] / m:.2f} ({r['prim_embree_call'] / m:.2f}; {r['prim_embree_floor_ns']:.0f}) "
            f"| {r['prim_W'] / r['prim_embree']:.2f} | {r['prim_P'] / r['prim_embree']:.2f} "
            f"| {r['prim_P'] / r['prim_W']:.2f} "
            f"| {r['prim_W'] / r['prim_B']:.2f} | {r['ao_W'] / m:.2f} | {r['ao_P'] / m:.2f} "
            f"| {r['ao_embree'] / m:.2f} ({r['ao_embree_call'] / m:.2f}; {r['ao_embree_floor_ns']:.0f}) "
            f"| {r['ao_W'] / r['ao_embree']:.2f} | {r['ao_P'] / r['ao_embree']:.2f} | {r['ao_P'] / r['ao_W']:.2f} "
            f"| {r['ao_W'] / r['ao_A']:.2f} | {r['tile_W'] / m:.2f} ({r['tile_W1'] / m:.2f}) "
            f"| {r['tile_W'] / r['tile_B']:.2f} | {r['tile_W'] / r['tile_W1']:.2f} "
            f"| {'yes' if r['wide_same'] and r['packets_same'] else '**no**'} |"
        )
    lines += ["", "Views measured: " + ", ".join(f"`docs/render_{r['scene']}.png`" for r in rows) + "."]
    lines += ["", "Ring sampler bias on the analytic AO cases (tests/kernels/_analytic.py; 16×16 pixels at one "
              "point, radius as in the case). The ring pattern is the same at every pixel, so its error does not "
              "average out; the cosine sampler's σ (per-pixel standard deviation at the same direction count) is "
              "the noise it trades the bias for.", "", ring_bias_table(),
              f"Per-pixel RMS error against the exact value, every sampler at {ERROR_SAMPLES} requested "
              "directions (the ring layout's count for all, so each traces the same number of rays):", "",
              sampler_error_table()]
    return "\n".join(lines) + "\n"




def main() -> int:
    """Run both scenes, print the table, update the docs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--scenes", nargs="*", default=list(SCENE_NAMES))
    parser.add_argument("--no-docs", action="store_true", help="print only")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object as the last line of stdout (the rest goes to stderr)")
    args = parser.parse_args()
    log = sys.stderr if args.json else sys.stdout
    cameras = tomllib.loads((SHARED / "scenes" / "cameras.toml").read_text())
    for view, (base, changes) in EXTRA_VIEWS.items():
        cameras[view] = {**cameras[base], **changes}
    threads = os.cpu_count()
    rows = []
    for name in args.scenes:
        rows.append(bench_scene(name, cameras[name], args, threads))
        print({k: (round(v / 1e6, 3) if isinstance(v, float) and v > 1e3 else v) for k, v in rows[-1].items()},
              flush=True, file=log)
    section = table(rows, args, threads)
    print(section, file=log)
    if not args.no_docs:
        write_section("Rendering", section, keep_from="### Rendering notes")
    if args.json:
        print(json.dumps({"scenes": [json_row(r) for r in rows]}))
    return 0


def json_row(r: dict) -> dict:
    """One scene for ``--json``: the default (wide) layout's Mrays/s beside Embree's."""
    m = 1e6
    return {
        "scene": r["scene"],
        "primary_mrays": round(r["prim_P"] / m, 4),
        "primary_single_ray_mrays": round(r["prim_W"] / m, 4),
        "ao_mrays": round(r["ao_P"] / m, 4),
        "ao_single_ray_mrays": round(r["ao_W"] / m, 4),
        "embree_primary_mrays": round(r["prim_embree"] / m, 4),
        "embree_ao_mrays": round(r["ao_embree"] / m, 4),
        "embreex_overhead_ns_per_ray": {"primary": round(r["prim_embree_floor_ns"], 1),
                                        "ao": round(r["ao_embree_floor_ns"], 1)},
        "primary_vs_embree": round(r["prim_P"] / r["prim_embree"], 4),
        "primary_single_ray_vs_embree": round(r["prim_W"] / r["prim_embree"], 4),
        "ao_vs_embree": round(r["ao_P"] / r["ao_embree"], 4),
        "ao_single_ray_vs_embree": round(r["ao_W"] / r["ao_embree"], 4),
        "seed_primary_mrays": round(r["prim_B"] / m, 4),
        "seed_ao_mrays": round(r["ao_A"] / m, 4),
        "render_tile_vs_seed": round(r["tile_W"] / r["tile_B"], 4),
        "render_tile_packets_vs_single_ray": round(r["tile_W"] / r["tile_W1"], 4),
    }


if __name__ == "__main__":
    sys.exit(main())
