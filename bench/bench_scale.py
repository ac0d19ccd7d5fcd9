"""Scale: every stage from a mesh file to the first tile, against the scene's size (issue 15).

The scenes are generated terrains (height-field grids, ``rows x cols`` vertices, two
triangles a cell) of ``--sizes`` million triangles (default 1 4 16), written as OBJ and
binary PLY into a temp dir (not timed). Each stage runs in its own child process, so its
peak resident memory is its own: the child samples its RSS every 5 ms and reports the
peak above its RSS when the stage began, in bytes a triangle.

* **load**: ``load_mesh`` on the OBJ, on an OBJ as exporters write it (``vt``, ``vn``,
  ``usemtl``, ``f a/a/a``) and on the PLY (rayfarm's readers), and trimesh's loader on the
  same files (the anchor, ``force="mesh"``, no processing; for the exporter's OBJ its parse,
  ``trimesh.exchange.obj.load_obj``, since ``trimesh.load`` wants Pillow for its texture);
* **store**: the submitter's blob (``Mesh.to_blob``) into an embedded Redis
  (``put_scene``: sha256 and chunk digests in the same pass); Redis's ``used_memory``
  grows by about the blob;
* **worker**: one child doing what a worker's prepare does, stage by stage: fetch (the
  chunks, each checked), verify (``Mesh.from_blob``), BVH build (``sweep``, wide
  layout, published to the disk and Redis tiers), upload, first tile (64 x 64, one AO
  sample); its peak is the worker's, above its idle RSS and the blob;
* **disk hit / Redis hit**: the BVH from each tier alone, a fresh cache each (the Redis
  tier's 256 MiB entry cap lifted, so that the hit exists at every size);
* **Embree**: its commit (BVH build) on the same triangles, as bench_build.py times it
  (the embreex copy apart).

Every stage's seconds are fitted against triangles on a log-log scale: the exponent
(goal: <= 1.1, linear) is in the table and on docs/scale_stages.png.

**Warm memory.** Each child then runs again with every stage preceded by a touch of
fresh memory (:func:`prefault`: 1.25 times that stage's cold peak, plus 64 MiB), freed at
once. On a VM whose balloon reports free pages to the host (virtio-balloon
``VIRTIO_BALLOON_F_REPORTING``, as these machines have), the first touch of memory the
host has taken back costs a host fault: several times the guest's own page zeroing.
Pages freed a moment ago are still backed, and the stage then gets them. The warm table
is what the code costs when memory is already backed, as on a dedicated render node; the
cold one is what a fresh process pays on this machine. :func:`fresh_memory_cost` measures
both rates in the same run. ``--farm`` adds a
``rayfarm render --json`` of each PLY (embedded Redis, one local worker) with its stage
seconds and the peak RSS of each process (render, worker, redis-server).

Usage: ``python bench/bench_scale.py [--sizes 1 4 16] [--farm] [--no-docs]``; a quick
run: ``--sizes 0.25 1``. Writes the "Scale" section of docs/BENCHMARKS.md (a "### Findings"
part written by hand is kept).
"""

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from common import DOCS, machine, write_section  # noqa: E402

PLOT = DOCS / "scale_stages.png"
TILE = 64  # the first tile's edge, output pixels
# The Redis tier shares entries up to 256 MiB (~3.9M triangles); lifted here so that the
# Redis hit can be timed at every size.
REDIS_ENTRY_CAP = 2**40
STAGES = ("load_obj", "load_obj_exporter", "load_ply", "trimesh_obj", "trimesh_obj_exporter", "trimesh_ply",
          "store", "fetch", "verify", "build", "disk_hit", "redis_hit", "upload", "first_tile", "embree_commit")


# ------------------------------------------------------------------ the scenes


def terrain(n_triangles: int):
    """(float32 (V, 3) vertices, int32 (F, 3) faces) of a height-field grid with at least
    ``n_triangles`` triangles: y = 0.05 (sin 7x cos 5z + 0.3 sin 23x sin 19z) over [-1, 1]^2."""
    cols = int(np.sqrt(n_triangles / 2)) + 1
    rows = -(-n_triangles // (2 * (cols - 1))) + 1
    x = np.linspace(-1.0, 1.0, cols, dtype=np.float32)[None, :]
    z = np.linspace(-1.0, 1.0, rows, dtype=np.float32)[:, None]
    verts = np.empty((rows, cols, 3), dtype=np.float32)
    verts[..., 0], verts[..., 2] = x, z
    verts[..., 1] = 0.05 * (np.sin(7 * x) * np.cos(5 * z) + 0.3 * np.sin(23 * x) * np.sin(19 * z))
    idx = np.arange(rows * cols, dtype=np.int32).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


def write_obj(path: Path, verts, faces) -> None:
    """An OBJ: ``v x y z`` lines, then ``f a b c`` (1-based), in blocks (numpy formatting)."""
    with open(path, "w") as f:
        _write_rows(f, verts, "v %.6f %.6f %.6f")
        _write_rows(f, faces + 1, "f %d %d %d")


def _write_rows(f, rows, fmt: str) -> None:
    """``rows`` as text lines of ``fmt``, a million at a time (numpy formatting)."""
    for block in np.array_split(rows, max(1, len(rows) // 1_000_000)):
        np.savetxt(f, block, fmt=fmt)


def write_exporter_obj(path: Path, verts, faces) -> None:
    """An OBJ as exporters write one: ``mtllib``, ``o``, ``v``, ``vt`` (x and z over the
    terrain), ``vn``, ``usemtl``, ``s``, then ``f a/a/a b/b/b c/c/c`` (1-based)."""
    uv = (verts[:, [0, 2]] + 1.0) / 2.0
    with open(path, "w") as f:
        f.write("mtllib terrain.mtl\no terrain\n")
        _write_rows(f, verts, "v %.6f %.6f %.6f")
        _write_rows(f, uv, "vt %.6f %.6f")
        f.write("vn 0.0000 1.0000 0.0000\n" * len(verts))  # the same up a vertex: the reader skips vn anyway
        f.write("usemtl ground\ns 1\n")
        _write_rows(f, np.repeat(faces + 1, 3, axis=1), "f %d/%d/%d %d/%d/%d %d/%d/%d")


def write_ply(path: Path, verts, faces) -> None:
    """A binary little-endian PLY: float xyz vertices, uchar-counted int faces."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    packed = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", 3)])
    packed["n"], packed["v"] = 3, faces
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(np.ascontiguousarray(verts, "<f4").tobytes())
        f.write(packed.tobytes())


# ------------------------------------------------------- stages (child processes)


class PeakRSS:
    """This process's peak RSS above a baseline, sampled every 5 ms on a thread."""

    def __init__(self):
        import psutil

        self.proc = psutil.Process()
        self.peak = self.base = self.proc.memory_info().rss
        threading.Thread(target=self._sample, daemon=True).start()

    def _sample(self):
        while True:
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(0.005)

    def stage(self, fn, warm_bytes=0):
        """(result, seconds, peak bytes above the RSS at the start) of ``fn()``, after
        :func:`prefault` of ``warm_bytes`` (not timed)."""
        if warm_bytes:
            prefault(warm_bytes)
        self.peak = self.base = self.proc.memory_info().rss
        t0 = time.perf_counter()
        out = fn()
        seconds = time.perf_counter() - t0
        self.peak = max(self.peak, self.proc.memory_info().rss)
        return out, seconds, self.peak - self.base


def prefault(nbytes: int) -> None:
    """Touch ``nbytes`` of fresh memory and free it: the next allocations get those pages,
    backed by the host (module doc, "Warm memory")."""
    np.ones(int(nbytes), np.uint8)


def _prefault_for(args, stage: str) -> int:
    """The bytes to prefault before ``stage`` in a warm child (0 in a cold one)."""
    return int(json.loads(args.warm or "{}").get(stage, 0))


def child_memory(args) -> dict:
    """:func:`fresh_memory_cost`'s two rates, in this fresh process."""
    mb = 512
    t0 = time.perf_counter()
    np.ones(mb << 20, np.uint8)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    np.ones(mb << 20, np.uint8)  # the pages just freed
    return {"cold_ms_per_mb": cold * 1e3 / mb, "warm_ms_per_mb": (time.perf_counter() - t0) * 1e3 / mb}


def child_load(args) -> dict:
    """One loader on one file: seconds and peak above the child's idle RSS."""
    rss = PeakRSS()
    if args.loader == "rayfarm":
        from rayfarm.scene.mesh import load_mesh

        mesh, seconds, peak = rss.stage(lambda: load_mesh([Path(args.file)]), _prefault_for(args, "load"))
        n = len(mesh)
    elif args.loader == "trimesh-parse":  # its OBJ parse: trimesh.load's textured visual needs Pillow
        from trimesh.exchange.obj import load_obj

        def parse():
            with open(args.file, "rb") as f:
                return load_obj(f, skip_materials=True)["geometry"]

        geometry, seconds, peak = rss.stage(parse, _prefault_for(args, "load"))
        n = sum(len(g["faces"]) for g in geometry.values())
    else:
        import trimesh

        mesh, seconds, peak = rss.stage(lambda: trimesh.load(args.file, force="mesh", process=False),
                                        _prefault_for(args, "load"))
        n = len(mesh.faces)
    return {"seconds": seconds, "peak": peak, "triangles": n}


def child_store(args) -> dict:
    """The submitter: load the PLY (its peak counted too), then store the blob."""
    from rayfarm import queue as q
    from rayfarm.redisconn import connect
    from rayfarm.scene.mesh import load_mesh

    rss = PeakRSS()
    farm = q.FarmQueue(connect(args.redis))
    mesh, _, load_peak = rss.stage(lambda: load_mesh([Path(args.file)]))
    before = int(farm.r.info("memory")["used_memory"])
    scene, seconds, peak = rss.stage(lambda: farm.put_scene(mesh.to_blob(), triangles=len(mesh)),
                                     _prefault_for(args, "store"))
    redis_bytes = int(farm.r.info("memory")["used_memory"]) - before
    return {"seconds": seconds, "peak": max(load_peak, peak + load_peak), "stage_peak": peak, "scene": scene,
            "redis_bytes": redis_bytes, "triangles": len(mesh)}


def child_worker(args) -> dict:
    """What a worker's prepare does, stage by stage, with the worker's own peak."""
    from rayfarm import queue as q
    from rayfarm.bvh_cache.cache import BVHCache
    from rayfarm.kernels import device as devmod
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.redisconn import connect
    from rayfarm.scene.mesh import Mesh
    from rayfarm.worker.scenes import SceneSource

    client = connect(args.redis)
    queue = devmod.get_queue(devmod.get_device(None))
    _warm(queue)
    rss = PeakRSS()
    idle = rss.base
    out = {"peaks": {}}

    def timed(name, fn):
        value, out[name], out["peaks"][name] = rss.stage(fn, _prefault_for(args, name))
        out["peak"] = max(out.get("peak", 0), rss.peak - idle)
        return value

    [blob] = timed("fetch", lambda: SceneSource(q.FarmQueue(client)).fetch([args.scene]))
    out["blob"] = len(blob)
    mesh = timed("verify", lambda: Mesh.from_blob(blob))
    # a warm child builds too: a cache of its own (the cold child's entry is on disk and
    # in Redis; the tiers are written after the timed build, in cache.flush, either way)
    cache = BVHCache(cache_dir=tempfile.mkdtemp(prefix="scale-warm-"), redis_client=None) if args.warm else \
        BVHCache(cache_dir=args.cache_dir, redis_client=client, redis_max_entry_bytes=REDIS_ENTRY_CAP)
    bvh = timed("build", lambda: cache.get(mesh.local, "sweep", 32)[0])
    cache.flush()
    prepared = timed("upload", lambda: prepare_scene(queue, [mesh], lambda m: bvh, "sweep", 32, None, "wide"))
    centre = mesh.centre
    del mesh, bvh, blob
    timed("first_tile", lambda: _first_tile(prepared, centre))
    return out


def _warm(queue) -> None:
    """Compile the build, tree-check and render programs on a small mesh, outside every
    timed stage (8192 triangles: over validate.DEVICE_MIN_NODES, so the check's OpenCL
    program is loaded here too, not in the first timed check)."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.bvh_cache.validate import check_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.scene.mesh import Mesh

    verts, faces = terrain(8192)
    bvh = build_bvh(verts[faces], "sweep")
    check_bvh(bvh.nodes, bvh.tri_order, len(faces), verts[faces])
    mesh = Mesh.from_world(verts[faces])
    _first_tile(prepare_scene(queue, [mesh], lambda m: build_bvh(m.local, "sweep"), "sweep", 32, None, "wide"),
                mesh.centre)


def _first_tile(prepared, centre):
    """One 64 x 64 tile, one AO sample, looking down at the terrain (centred at ``centre``)."""
    from rayfarm.kernels import render
    from rayfarm.kernels.settings import RenderSettings, Tile
    from rayfarm.scene.camera import Camera

    settings = RenderSettings(width=TILE, height=TILE, samples=1, supersampling=1, tile=TILE)
    camera = Camera((0.0, 1.2, 1.6), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0)
    return render.render_tile(prepared.buffers, camera, settings, Tile(0, 0, TILE, TILE), 0,
                              translate=np.asarray(centre, dtype=np.float64))


def child_hit(args) -> dict:
    """The BVH from one tier alone (a fresh cache: disk only, or Redis only)."""
    from rayfarm.bvh_cache.cache import BVHCache
    from rayfarm.redisconn import connect
    from rayfarm.scene.mesh import Mesh
    from rayfarm.worker.scenes import SceneSource
    from rayfarm import queue as q

    client = connect(args.redis)
    [blob] = SceneSource(q.FarmQueue(client)).fetch([args.scene])
    mesh = Mesh.from_blob(blob)
    if args.tier == "disk":
        cache = BVHCache(cache_dir=args.cache_dir, redis_client=None)
    else:
        cache = BVHCache(cache_dir=tempfile.mkdtemp(prefix="scale-empty-"), redis_client=client,
                         redis_max_entry_bytes=REDIS_ENTRY_CAP)
    rss = PeakRSS()
    (_, event), seconds, peak = rss.stage(lambda: cache.get(mesh.local, "sweep", 32), _prefault_for(args, "hit"))
    assert event.tier == args.tier, event.tier
    return {"seconds": seconds, "peak": peak}


def child_embree(args) -> dict:
    """Embree's commit on the PLY's triangles, and embreex's copy apart (bench_build.py's
    ``embree_sample``): the anchor is the commit alone."""
    from bench_build import embree_sample
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh([Path(args.file)])
    rss = PeakRSS()
    (copy, commit), _, peak = rss.stage(lambda: embree_sample(np.ascontiguousarray(mesh.local, np.float32)),
                                        _prefault_for(args, "embree"))
    return {"seconds": commit, "copy_seconds": copy, "peak": peak}


CHILDREN = {"load": child_load, "store": child_store, "worker": child_worker, "hit": child_hit,
            "embree": child_embree, "memory": child_memory}


def run_child(kind: str, **options) -> dict:
    """Run one stage in a fresh interpreter; its JSON result."""
    cmd = [sys.executable, __file__, "--child", kind]
    for name, value in options.items():
        cmd += [f"--{name.replace('_', '-')}", str(value)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"{kind} child failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------ one size


def prefault_bytes(peak) -> int:
    """What a warm child prefaults before a stage whose cold peak was ``peak`` bytes."""
    return int(1.25 * max(int(peak or 0), 0)) + (64 << 20)


def both(kind: str, stages: dict, **options) -> tuple:
    """A child run cold, then warm (:func:`prefault` before each stage): ``stages`` maps
    each warm stage name to the key of its peak in the cold result."""
    cold = run_child(kind, **options)
    peaks = {stage: prefault_bytes(_peak_of(cold, key)) for stage, key in stages.items()}
    return cold, run_child(kind, warm=json.dumps(peaks), **options)


def _peak_of(result: dict, key: str):
    return result["peaks"][key] if key in result.get("peaks", {}) else result[key]


def measure(n_triangles: int, tmp: Path, url: str) -> dict:
    """Every stage at one size: {"triangles", stage: (seconds, peak bytes), "warm":
    {stage: seconds with warm memory}}."""
    verts, faces = terrain(n_triangles)
    obj, ply = tmp / f"terrain{n_triangles}.obj", tmp / f"terrain{n_triangles}.ply"
    exporter = tmp / f"terrain{n_triangles}-exporter.obj"
    write_obj(obj, verts, faces)
    write_exporter_obj(exporter, verts, faces)
    write_ply(ply, verts, faces)
    row = {"triangles": len(faces), "obj_bytes": obj.stat().st_size, "ply_bytes": ply.stat().st_size,
           "obj_exporter_bytes": exporter.stat().st_size, "warm": {}}
    del verts, faces
    warm = row["warm"]
    for name, loader, path in (("load_obj", "rayfarm", obj), ("load_obj_exporter", "rayfarm", exporter),
                               ("load_ply", "rayfarm", ply), ("trimesh_obj", "trimesh", obj),
                               ("trimesh_obj_exporter", "trimesh-parse", exporter), ("trimesh_ply", "trimesh", ply)):
        r, w = both("load", {"load": "peak"}, loader=loader, file=path)
        row[name], warm[name] = (r["seconds"], r["peak"]), w["seconds"]
    stored, w = both("store", {"store": "stage_peak"}, file=ply, redis=url)
    row["store"], warm["store"] = (stored["seconds"], stored["peak"]), w["seconds"]
    row["redis_bytes"] = stored["redis_bytes"]
    cache_dir = tmp / f"cache{n_triangles}"
    names = ("fetch", "verify", "build", "upload", "first_tile")
    worker, w = both("worker", {name: name for name in names}, scene=stored["scene"], redis=url, cache_dir=cache_dir)
    for name in names:
        row[name], warm[name] = (worker[name], None), w[name]
    row["worker_peak"], row["blob_bytes"] = worker["peak"], worker["blob"]
    for tier in ("disk", "redis"):
        r, w = both("hit", {"hit": "peak"}, scene=stored["scene"], redis=url, cache_dir=cache_dir, tier=tier)
        row[f"{tier}_hit"], warm[f"{tier}_hit"] = (r["seconds"], r["peak"]), w["seconds"]
    r, w = both("embree", {"embree": "peak"}, file=ply)
    row["embree_commit"], warm["embree_commit"] = (r["seconds"], r["peak"]), w["seconds"]
    row["embree_copy"] = r["copy_seconds"]  # embreex's Python-side copy: reported apart, in no fit
    obj.unlink()
    exporter.unlink()
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row


def farm_render(ply: Path, tmp: Path) -> dict:
    """``rayfarm render --json`` of one PLY (embedded Redis, one worker): its stages and
    each process's peak RSS (render, worker, redis-server), sampled every 50 ms."""
    import psutil

    job = tmp / "scale.toml"
    job.write_text('[job]\nname = "scale"\nframes = "1"\noutput = "out/{name}/f_{frame:04d}"\n'
                   f'[scene]\nmesh = "{ply}"\n[bvh]\nbuilder = "sweep"\n'
                   '[render]\nwidth = 160\nheight = 90\nsamples = 4\nsupersampling = 1\ntile = 64\n'
                   '[camera]\nfov = 45.0\nkeys = [{ frame = 1, position = [0.0, 1.2, 1.6], look_at = [0.0, 0.0, 0.0] }]\n')
    cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(job), "--workers", "1", "--json",
           "--out-root", str(tmp / "out"), "--cache-dir", str(tmp / "farm-cache"), "--overwrite"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peaks = {}
    top = psutil.Process(proc.pid)
    while proc.poll() is None:
        try:
            for p in [top, *top.children(recursive=True)]:
                kind = _process_kind(p)
                peaks[kind] = max(peaks.get(kind, 0), p.memory_info().rss)
        except psutil.Error:
            pass
        time.sleep(0.05)
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"rayfarm render failed:\n{err[-3000:]}")
    summary = json.loads(out.strip().splitlines()[-1])
    return {"seconds": summary["seconds"], "stages": summary["stages"], "peaks": peaks}


def _process_kind(p) -> str:
    """render, worker or redis, from a process's command line."""
    line = " ".join(p.cmdline())
    return "redis" if "redis" in p.name() else "worker" if " worker" in line else "render"


# ------------------------------------------------------------------ fits and docs


def fresh_memory_cost() -> dict:
    """This machine's cost of touching memory, in a fresh process: fresh pages (the
    host may have to back them) and pages just freed, ms a MB."""
    return run_child("memory")


def exponent(rows, name, warm=False):
    """The fitted exponent of ``name``'s seconds against triangles (log-log least squares),
    cold or with warm memory."""
    pts = [(r["triangles"], r["warm"][name] if warm else r[name][0]) for r in rows]
    pts = [p for p in pts if p[1] and p[1] > 0]
    if len(pts) < 2:
        return None
    x, y = np.log10([p[0] for p in pts]), np.log10([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def plot(rows, fits, path) -> None:
    """Log-log seconds against triangles, one line per stage, the exponent in its label."""
    from rayfarm.tradeoff.plot import _axes, _decades, draw_dots, draw_polyline, draw_text, write_png

    names = [n for n in STAGES if fits.get(n) is not None]
    canvas = np.full((600, 980, 3), 255, dtype=np.uint8)
    box = (90, 50, 640, 520)
    lx = _decades(np.array([r["triangles"] for r in rows], float))
    ly = _decades(np.array([r[n][0] for r in rows for n in names], float))
    to_x = lambda v: box[0] + (np.log10(v) - lx[0]) / (lx[1] - lx[0]) * (box[2] - box[0])  # noqa: E731
    to_y = lambda v: box[3] - (np.log10(v) - ly[0]) / (ly[1] - ly[0]) * (box[3] - box[1])  # noqa: E731
    _axes(canvas, box, lx, ly, to_x, to_y)
    draw_text(canvas, 90, 15, "SECONDS PER STAGE AGAINST TRIANGLES, LOG-LOG; FITTED EXPONENT, GOAL AT MOST 1.1")
    draw_text(canvas, 300, 560, "triangles")
    for i, name in enumerate(names):
        colour = tuple(int(c) for c in (np.array(_PALETTE[i % len(_PALETTE)])))
        xs = to_x(np.array([r["triangles"] for r in rows], float))
        ys = to_y(np.array([r[name][0] for r in rows], float))
        draw_polyline(canvas, xs, ys, colour, width=2)
        draw_dots(canvas, xs, ys, colour, 6)
        canvas[60 + 26 * i:72 + 26 * i, 670:694] = colour
        draw_text(canvas, 700, 60 + 26 * i, f"{name} {fits[name]:.2f}")
    write_png(canvas, path)


_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (0, 0, 0), (90, 160, 255),
            (255, 90, 160), (120, 70, 0), (0, 120, 110)]  # one colour a stage (STAGES)


def table(rows, fits, warm_fits) -> str:
    """Seconds per stage and size, cold then with warm memory, and both fitted exponents."""
    sizes = [f"{r['triangles'] / 1e6:.2f} M" for r in rows]
    head = "| stage | " + " | ".join(sizes) + " | exponent | warm: " + " | ".join(sizes) + " | warm exponent |"
    lines = [head, "|---" * (2 * len(rows) + 3) + "|"]
    for name in STAGES:
        cells = [f"{r[name][0]:.3f}" for r in rows]
        warm = [f"{r['warm'][name]:.3f}" for r in rows]
        fit, warm_fit = (f"{f:.2f}" if f is not None else "-" for f in (fits.get(name), warm_fits.get(name)))
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {fit} | " + " | ".join(warm) + f" | {warm_fit} |")
    if all("embree_copy" in r for r in rows):  # the anchor's overhead, not the anchor
        lines.append("| (embreex copy, not in the anchor) | " + " | ".join(f"{r['embree_copy']:.3f}" for r in rows)
                     + " | - |" + " - |" * len(rows) + " - |")
    return "\n".join(lines)


def memory_table(rows) -> str:
    """Peak bytes a triangle per process and stage."""
    lines = ["| triangles | OBJ load | exporter OBJ load | PLY load | submitter (load + store) | Redis | "
             "worker (above idle + blob) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        n = r["triangles"]
        lines.append(f"| {n / 1e6:.2f} M | {r['load_obj'][1] / n:.0f} | {r['load_obj_exporter'][1] / n:.0f} | "
                     f"{r['load_ply'][1] / n:.0f} | "
                     f"{r['store'][1] / n:.0f} | {r['redis_bytes'] / n:.0f} | "
                     f"{(r['worker_peak'] - r['blob_bytes']) / n:.0f} |")
    return "\n".join(lines)


LOADS = (("load_obj", "obj_bytes", "OBJ (v, f a b c)"), ("load_obj_exporter", "obj_exporter_bytes",
         "exporter OBJ (v, vt, vn, usemtl, f a/a/a)"), ("load_ply", "ply_bytes", "binary PLY"))


def load_table(rows) -> str:
    """Each loader's MB of file a second, cold and warm, ours against trimesh's (goals:
    100 MB/s of OBJ, 500 of binary PLY)."""
    sizes = [f"{r['triangles'] / 1e6:.2f} M" for r in rows]
    lines = ["| file | loader | " + " | ".join(sizes) + " | warm: " + " | ".join(sizes) + " |",
             "|---" * (2 * len(rows) + 2) + "|"]
    for ours, size_key, label in LOADS:
        for loader, name in (("rayfarm", ours), ("trimesh", ours.replace("load_", "trimesh_"))):
            cold = [f"{r[size_key] / r[name][0] / 1e6:.0f}" for r in rows]
            warm = [f"{r[size_key] / r['warm'][name] / 1e6:.0f}" for r in rows]
            lines.append(f"| {label} | {loader} | " + " | ".join(cold) + " | " + " | ".join(warm) + " |")
    return "\n".join(lines)


def farm_table(farm_rows) -> str:
    """``rayfarm render --json`` stages and process peaks per size."""
    if not farm_rows:
        return ""
    keys = ("load", "store", "fetch", "verify", "bvh", "upload", "first_tile", "to_first_tile")
    lines = [FARM_CAPTION, "", "| triangles | " + " | ".join(keys) + " | total s | peak GiB render / worker |",
             "|---" * (len(keys) + 3) + "|"]
    for n, f in farm_rows:
        s, p = f["stages"], f["peaks"]
        cells = " | ".join(f"{s.get(k, 0):.2f}" for k in keys)
        gib = " / ".join(f"{p.get(k, 0) / 2**30:.2f}" for k in ("render", "worker"))
        lines.append(f"| {n / 1e6:.2f} M | {cells} | {f['seconds']:.1f} | {gib} |")
    return "\n".join(lines)


FARM_CAPTION = ("`rayfarm render --json` of each PLY (160x90, 4 AO samples, 64-pixel tiles, one worker, embedded "
                "Redis): its `stages` in seconds, the job's seconds after the submit, and the peak RSS of the "
                "render process (load, store, scheduler) and of the worker. The embedded redis-server is not "
                "a child of `render` and is left out (its memory is the blob: the table above).")


def section(rows, fits, warm_fits, memory, farm_rows, argv) -> str:
    """The docs/BENCHMARKS.md "Scale" section."""
    today = datetime.date.today().isoformat()
    from rayfarm.scene import native

    passes = "C (rayfarm/scene/native.c)" if native.library() is not None else "numpy (the C library not built or off)"
    return f"""Command: `python bench/bench_scale.py {' '.join(argv)}` ({today}; {machine()}; PoCL CPU device;
the loader's passes and OBJ reader: {passes}).
Generated terrains written as OBJ (plain, and as exporters write it) and binary PLY; each stage in its own process (bench/bench_scale.py
says how). Seconds per stage, and the fitted exponent of seconds against triangles
(goal: every exponent <= 1.1); plot: docs/scale_stages.png. Each child ran twice: cold (a fresh
process's memory, as a user gets it here) and warm (each stage just after a touch and free of
fresh memory, so its pages are backed by the host: bench/bench_scale.py, "Warm memory"). This
machine, in the same run: touching fresh memory {memory['cold_ms_per_mb']:.3f} ms a MB, memory just
freed {memory['warm_ms_per_mb']:.3f} ms a MB.

{table(rows, fits, warm_fits)}

Loads in MB of file a second (the goals: 100 MB/s of OBJ and 500 of binary PLY on one core):

{load_table(rows)}

`first_tile` in the one-process run may include the render program's build when the scene's
traversal stack size (a power of two over the tree depth) differs from the warm-up's; through
the farm (last table) it is the tile alone.

Peak resident memory above each process's idle RSS, bytes a triangle:

{memory_table(rows)}

{farm_table(farm_rows)}
"""


# ------------------------------------------------------------------ main


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=float, nargs="+", default=[1, 4, 16], help="million triangles")
    p.add_argument("--farm", action="store_true", help="also `rayfarm render --json` each PLY")
    p.add_argument("--no-docs", action="store_true")
    for name in ("child", "loader", "file", "redis", "scene", "cache-dir", "tier", "warm"):
        p.add_argument(f"--{name}", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse(argv)
    if args.child:
        print(json.dumps(CHILDREN[args.child](args)))
        return 0
    from rayfarm.redisconn import EmbeddedRedis, connect

    rows, farm_rows = [], []
    memory = fresh_memory_cost()
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as d, EmbeddedRedis() as server:
        tmp = Path(d)
        for size in args.sizes:
            n = int(size * 1e6)
            rows.append(measure(n, tmp, server.url))
            if args.farm:
                farm_rows.append((rows[-1]["triangles"], farm_render(tmp / f"terrain{n}.ply", tmp)))
                print(json.dumps(farm_rows[-1][1]), file=sys.stderr, flush=True)
            connect(server.url).flushall()  # the next size's Redis starts empty
    fits = {name: exponent(rows, name) for name in STAGES}
    warm_fits = {name: exponent(rows, name, warm=True) for name in STAGES}
    text = section(rows, fits, warm_fits, memory, farm_rows, argv)
    print(text)
    if not args.no_docs:
        plot(rows, fits, PLOT)
        write_section("Scale", text, keep_from="### Findings")
    return 0


if __name__ == "__main__":
    sys.exit(main())
