"""BVH build benchmark: seconds and SAH cost per builder, beside Embree's own build.

For each shared scene and two generated 1M-triangle meshes, in one run, best of
``--repeats`` rounds, each round running every measurement below once (interleaved):

* each builder (sweep, binned, median): ``build_seconds`` (host preparation + kernel
  waves; the one-time OpenCL compile and PoCL's first-launch JIT are done by a warm-up
  build before timing), the SAH cost and the depth;
* Embree (embreex 4.4, Embree 4, its default build), in two columns that are never
  added: the *commit*, Embree's BVH build and the anchor of every ratio, timed as the
  first 1-ray query on a fresh scene (embreex commits there) minus the same query on
  the built scene; and the embreex *copy*, ``EmbreeScene() + TriangleMesh(...)``, which
  fills Embree's buffers from Python before any tree exists;
* the ratios builder / Embree commit, and median / sweep SAH cost;
* the goals of issue 12 (binned <= 1.5x and sweep <= 3x Embree's commit on Sibenik,
  Conference and the 1M soup), met or MISSED;
* on Sibenik and Conference, from the cameras.toml camera: the mean box tests and
  triangle tests per primary ray of the seed's flat walk (reference traversal),
  sweep vs median: the traversal work behind the seed's "~1.5x speedup on Sibenik".

Writes the "BVH build" section of docs/BENCHMARKS.md, docs/bvh_build_ratios.png (bar
chart of build time / Embree commit) and docs/bvh_walk_sibenik.png (box tests per
pixel, sweep vs median). ``--quick`` skips the 1M meshes, the walk and the docs, for a
smoke run. ``time_embree`` is the Embree anchor bench_cache.py shares.
"""

import argparse
import datetime
import json
import os
import pathlib
import sys
import time
import tomllib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common import machine, write_section  # noqa: E402
from rayfarm.bvh_cache.builders import build_bvh  # noqa: E402
from rayfarm.bvh_cache.reference import traverse_flat_batch  # noqa: E402
from rayfarm.scene.camera import Camera  # noqa: E402
from rayfarm.scene.mesh import load_mesh  # noqa: E402

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
DOCS = REPO / "docs"
BUILDERS = ("sweep", "binned", "median")
SCENES = [
    ("sibenik", "scenes/sibenik/sibenik.obj"),
    ("conference", "scenes/conference/conference.ply"),
    ("bunny", "scenes/bunny/stanford-bunny.obj"),
    ("teapot", "scenes/teapot/teapot.obj"),
    ("suzanne", "scenes/suzanne/suzanne.obj"),
    ("cornell-box", "scenes/cornell-box/CornellBox-Original.obj"),
]
WALK_SCENES = ("sibenik", "conference")
SOUP = "soup-1M (generated)"
# Issue 12's goals, as build time / Embree's commit, on these scenes.
GOALS = {"binned": 1.5, "sweep": 3.0}
GOAL_SCENES = ("sibenik", "conference", SOUP)
TARGETS_1M = {"binned": 3.0, "sweep": 15.0}  # seconds, both generated 1M meshes (an earlier target)


# ------------------------------------------------------------------ meshes


def terrain_mesh(nx=1000, ny=500, seed=0):
    """A 1,000,000-triangle heightfield: a 1000 x 500 quad grid with hills and noise."""
    rng = np.random.default_rng(seed)
    x, z = np.meshgrid(np.linspace(0, 2, nx + 1), np.linspace(0, 1, ny + 1))
    y = 0.08 * np.sin(7 * x) * np.cos(9 * z) + 0.004 * rng.standard_normal(x.shape)
    v = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    i = (np.arange(ny)[:, None] * (nx + 1) + np.arange(nx)[None, :]).ravel()
    a, b, c, d = i, i + 1, i + nx + 1, i + nx + 2
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return v[faces].astype(np.float32)


def soup_mesh(n=1_000_000, seed=1):
    """1,000,000 random small triangles in the unit cube: no surface structure at all."""
    rng = np.random.default_rng(seed)
    centres = rng.random((n, 1, 3))
    return (centres + 0.004 * rng.standard_normal((n, 3, 3))).astype(np.float32)


# ----------------------------------------------------------------- timings


def embree_sample(tris):
    """One Embree build, in two parts: (embreex copy seconds, Embree commit seconds).

    The copy is ``EmbreeScene()`` + ``TriangleMesh(...)``: embreex allocates Embree's
    vertex and index buffers and fills them from the array on the Python side; no tree
    exists yet. embreex commits the scene (``rtcCommitScene``, Embree's BVH build) at the
    first query, so the commit is that first 1-ray query minus the same query on the
    built scene (a few microseconds).
    """
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    o = np.zeros((1, 3), np.float32)
    d = np.array([[0.0, 0.0, 1.0]], np.float32)
    start = time.perf_counter()
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, tris)
    copied = time.perf_counter()
    scene.run(o, d)  # commits: the build
    built = time.perf_counter()
    scene.run(o, d)  # the query alone
    queried = time.perf_counter()
    return copied - start, (built - copied) - (queried - built)


def time_embree(tris, repeats):
    """Best-of-``repeats`` seconds of Embree's commit (its BVH build), the embreex copy excluded."""
    tris = np.ascontiguousarray(tris, np.float32)
    return min(embree_sample(tris)[1] for _ in range(repeats))


def measure(tris, repeats):
    """Best-of-``repeats`` seconds for Embree (copy, commit) and each builder, interleaved.

    Each round runs Embree once and then every builder once, so a slow stretch of the
    shared machine hits all of them alike; the best of the rounds is the least disturbed.
    Also returns each builder's SAH cost and depth (from its last tree).
    """
    tris = np.ascontiguousarray(tris, np.float32)
    copies, commits, seconds, trees = [], [], {b: [] for b in BUILDERS}, {}
    for _ in range(repeats):
        copy, commit = embree_sample(tris)
        copies.append(copy)
        commits.append(commit)
        for b in BUILDERS:
            trees[b] = build_bvh(tris, b)
            seconds[b].append(trees[b].build_seconds)
    row = {"triangles": len(tris), "embree_commit_seconds": min(commits), "embree_copy_seconds": min(copies)}
    for b in BUILDERS:
        row.update({f"{b}_seconds": min(seconds[b]), f"{b}_sah": trees[b].sah_cost(), f"{b}_depth": trees[b].depth()})
    return row


def walk_cost(tris, bvh, camera, width=160, height=120):
    """Per-pixel (box tests, triangle tests) of the seed's walk for primary rays."""
    s = (np.arange(width) + 0.5) / width
    t = (np.arange(height) + 0.5) / height
    ss, tt = np.meshgrid(s, t)
    dirs = camera.ray_directions(ss, tt, width / height).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(camera.position, np.float64), dirs.shape)
    _, _, boxes, tests = traverse_flat_batch(bvh.nodes, bvh.sorted_triangles(tris), origins, dirs, counts=True)
    return boxes.reshape(height, width), tests.reshape(height, width)


def load_cameras():
    """cameras.toml entries by scene name."""
    return tomllib.loads((SHARED / "scenes" / "cameras.toml").read_text())


# ------------------------------------------------------------------ images


def _write_png(rgb, path, labels=()):
    """Write float RGB (h, w, 3) in [0, 1] as PNG with OIIO, with (x, y, text, size) labels."""
    import OpenImageIO as oiio

    h, w, _ = rgb.shape
    buf = oiio.ImageBuf(oiio.ImageSpec(w, h, 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(), np.ascontiguousarray(rgb, np.float32))
    for x, y, text, size in labels:
        oiio.ImageBufAlgo.render_text(buf, int(x), int(y), text, int(size), "DroidSans", [0.0, 0.0, 0.0])
    if not buf.write(str(path), oiio.UINT8):
        raise RuntimeError(f"could not write {path}: {buf.geterror()}")


def ratio_chart(rows, path):
    """Horizontal bars of build seconds / Embree's commit per scene and builder (log scale)."""
    colours = {"sweep": (0.20, 0.40, 0.80), "binned": (0.90, 0.55, 0.10), "median": (0.35, 0.65, 0.35)}
    rows = [r for r in rows if r["embree_commit_seconds"] > 0]
    bar, gap, left, width = 14, 12, 150, 520
    height = 60 + len(rows) * (3 * bar + gap) + 40
    img = np.ones((height, left + width + 120, 3), np.float32)
    lo, hi = np.log10(0.1), np.log10(100.0)

    def xpos(v):
        return left + int(width * (np.log10(np.clip(v, 0.1, 100.0)) - lo) / (hi - lo))

    labels = [(10, 22, "BVH build time / Embree commit time (log scale; 1 = as fast as Embree's build)", 15)]
    for v in (0.1, 1, 10, 100):
        img[40 : height - 30, xpos(v)] = 0.6
        labels.append((xpos(v) - 8, height - 12, f"{v:g}x", 12))
    y = 50
    for row in rows:
        labels.append((10, y + 2 * bar, row["scene"], 14))
        for b in BUILDERS:
            r = ratio(row, b)
            img[y : y + bar - 2, left : xpos(r)] = colours[b]
            labels.append((xpos(r) + 4, y + bar - 3, f"{b} {r:.2f}x", 11))
            y += bar
        y += gap
    _write_png(img, path, labels)


def walk_heatmap(boxes_sweep, boxes_median, path):
    """Box tests per primary ray, sweep | median side by side, one shared colour scale."""
    top = max(boxes_sweep.max(), boxes_median.max())

    def colour(a):
        x = np.sqrt(a / top)[..., None]  # sqrt: the cheap regions stay readable
        return np.concatenate([x, x**2, 0.3 * (1 - x)], axis=-1)

    zoom = 2  # each ray is a 2x2 block, so the picture is readable at 160x120 rays
    a = np.repeat(np.repeat(colour(boxes_sweep), zoom, 0), zoom, 1)
    b = np.repeat(np.repeat(colour(boxes_median), zoom, 0), zoom, 1)
    h, w, _ = a.shape
    img = np.ones((h + 30, 2 * w + 10, 3), np.float32)
    img[30:, :w] = a
    img[30:, w + 10 :] = b
    labels = [
        (4, 20, f"sweep: {boxes_sweep.mean():.0f} box tests/ray", 13),
        (w + 14, 20, f"median: {boxes_median.mean():.0f} box tests/ray", 13),
    ]
    _write_png(img, path, labels)


# ------------------------------------------------------------------ report


def ratio(row, builder) -> float:
    """Build seconds of ``builder`` / Embree's commit seconds (inf if the commit measured 0)."""
    commit = row["embree_commit_seconds"]
    return row[f"{builder}_seconds"] / commit if commit > 0 else float("inf")


def table(rows) -> str:
    """The markdown table of build times (ms), ratios to Embree's commit and SAH costs."""
    head = (
        "| scene | triangles | Embree commit ms | embreex copy ms | sweep ms | binned ms | median ms "
        "| sweep/commit | binned/commit | median/commit | SAH sweep | SAH binned | SAH median "
        "| SAH median/sweep | depth s/b/m |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        ms = {k: f"{1e3 * r[k]:.2f}" for k in r if k.endswith("_seconds")}
        lines.append(
            f"| {r['scene']} | {r['triangles']:,} | {ms['embree_commit_seconds']} | {ms['embree_copy_seconds']} "
            f"| {ms['sweep_seconds']} | {ms['binned_seconds']} | {ms['median_seconds']} "
            f"| {ratio(r, 'sweep'):.2f} | {ratio(r, 'binned'):.2f} | {ratio(r, 'median'):.2f} "
            f"| {r['sweep_sah']:.3f} | {r['binned_sah']:.3f} | {r['median_sah']:.3f} "
            f"| {r['median_sah'] / r['sweep_sah']:.3f} | {r['sweep_depth']}/{r['binned_depth']}/{r['median_depth']} |"
        )
    return "\n".join(lines)


def walk_table(walks) -> str:
    """Markdown table of the traversal-work proxy."""
    lines = [
        "| scene | rays | box tests/ray sweep | median | median/sweep | triangle tests/ray sweep | median | median/sweep |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, w in walks.items():
        lines.append(
            f"| {name} | {w['rays']:,} | {w['sweep_boxes']:.1f} | {w['median_boxes']:.1f} "
            f"| {w['median_boxes'] / w['sweep_boxes']:.2f} | {w['sweep_tris']:.1f} | {w['median_tris']:.1f} "
            f"| {w['median_tris'] / w['sweep_tris']:.2f} |"
        )
    return "\n".join(lines)


def goals_text(rows) -> str:
    """One line per goal scene: each builder's ratio to Embree's commit, met or MISSED."""
    out = []
    by = {r["scene"]: r for r in rows}
    for scene in GOAL_SCENES:
        if scene not in by:
            continue
        parts = []
        for b, limit in GOALS.items():
            x = ratio(by[scene], b)
            parts.append(f"{b} {x:.2f}x (goal <= {limit:g}x) {'met' if x <= limit else 'MISSED'}")
        out.append(f"- {scene}, build / Embree commit: " + "; ".join(parts))
    return "\n".join(out)


def targets_1m_text(rows) -> str:
    """The earlier absolute target on the generated 1M meshes, met or missed."""
    out = []
    for r in rows:
        if r["triangles"] >= 1_000_000:
            for b, limit in TARGETS_1M.items():
                x = r[f"{b}_seconds"]
                verdict = "met" if x <= limit else "MISSED"
                out.append(f"- {b} on {r['scene']}: {x:.3f} s (target <= {limit:g} s): {verdict}")
    return "\n".join(out)


def main(argv=None) -> int:
    """Run the benchmark, print the tables, update the docs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="no 1M meshes, no walk, no docs")
    parser.add_argument("--no-docs", action="store_true", help="print only")
    args = parser.parse_args(argv)

    warm = soup_mesh(5000)
    for b in BUILDERS:  # warm-up: compile + first-launch JIT, all kernels
        build_bvh(warm, b)
    embree_sample(warm)  # warm-up: Embree's device and thread pool
    meshes = []
    for name, rel in SCENES:
        if (SHARED / rel).exists():
            meshes.append((name, load_mesh(SHARED / rel).triangles))
        else:
            print(f"{name}: skipped, {SHARED / rel} is absent (set RAYFARM_SHARED to the folder holding scenes/)",
                  file=sys.stderr)
    if not args.quick:
        meshes += [("terrain-1M (generated)", terrain_mesh()), (SOUP, soup_mesh())]
    rows = []
    load_start = os.getloadavg()[0]
    for name, tris in meshes:
        row = {"scene": name, **measure(tris, args.repeats)}
        rows.append(row)
        print(json.dumps(row), flush=True)

    load_end = os.getloadavg()[0]
    print(f"load average (1 min): {load_start:.2f} at the start, {load_end:.2f} at the end", flush=True)
    walks, heat = {}, {}
    if not args.quick:
        cams = load_cameras()
        for name, tris in meshes:
            if name not in WALK_SCENES:
                continue
            c = cams[name]
            cam = Camera(tuple(c["position"]), tuple(c["look_at"]), tuple(c["up"]), c["fov"])
            w = {}
            for b in ("sweep", "median"):
                boxes, tests = walk_cost(tris, build_bvh(tris, b), cam)
                w.update({f"{b}_boxes": boxes.mean(), f"{b}_tris": tests.mean(), "rays": boxes.size})
                heat[(name, b)] = boxes
            walks[name] = w
            print(name, json.dumps(w), flush=True)

    report = table(rows)
    print(report)
    print(goals_text(rows))
    print(targets_1m_text(rows))
    if walks:
        print(walk_table(walks))
    if args.quick or args.no_docs:
        return 0
    ratio_chart(rows, DOCS / "bvh_build_ratios.png")
    if ("sibenik", "sweep") in heat:
        walk_heatmap(heat[("sibenik", "sweep")], heat[("sibenik", "median")], DOCS / "bvh_walk_sibenik.png")
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    write_section("BVH build", SECTION.format(
        date=date, machine=machine(), repeats=args.repeats, table=report,
        load=f"{load_start:.2f} and {load_end:.2f}",
        goals=goals_text(rows), targets_1m=targets_1m_text(rows), walk=walk_table(walks) if walks else "(not run)",
    ), keep_from=NOTES)
    return 0


NOTES = "### BVH build notes"  # hand-written, below the generated body; kept by write_section

SECTION = """
Command: `.venv/bin/python bench/bench_build.py` (part of `make bench`), {date}, {machine}.

Milliseconds, best of {repeats} rounds. Each round runs Embree once and then each builder
once, so all columns share the shared machine's slow and quiet moments. Load average
(1 min) when the timings started and ended: {load}. Builder ms are `FlatBVH.build_seconds`:
everything after the input checks, on PoCL's CPU device: the 32-byte primitive
references made from the triangles (`make_refs`), for sweep/median the per-axis radix
sort of the references by centroid (`sort_refs`), every kernel wave, and the nodes and
leaf order, which the kernels write in place into the returned arrays; after a warm-up
build that pays the one-time program compile and PoCL's first-launch JIT.

Embree (embreex 4.4, which bundles Embree 4; default build quality) has two columns, and
they are never added together:
- **Embree commit** is Embree's BVH build and the anchor of every ratio. embreex commits the
  scene (`rtcCommitScene`) at the first query, so the column is the first 1-ray `run` on a
  freshly created scene and mesh, minus the same query on the built scene (microseconds).
- **embreex copy** is `EmbreeScene()` + `TriangleMesh(...)`: the binding fills Embree's
  vertex and index buffers from the numpy array on the Python side, before any tree
  exists. This is the binding's cost, not the build.

Both sides start from the same float32 (n, 3, 3) array and use every core. Each builds its
own kind of tree: Embree's has several triangles per leaf, ours has one triangle per leaf
(2n - 1 nodes of 32 bytes).

{table}

Goals (issue 12: binned <= 1.5x and sweep <= 3x Embree's commit, on Sibenik, Conference and
the 1M soup):
{goals}

Earlier target (absolute seconds on the generated 1M meshes):
{targets_1m}

SAH cost uses C_trav = C_isect = 1, normalised by the root's surface area. The median/sweep
column is the seed's "~1.5x speedup on Sibenik" seen as tree quality. The table below is the
traversal work of the seed's flat walk (no near-child ordering, skip by `node_count`,
t-culling): float64 reference traversal of the primary rays of the cameras.toml camera at
160x120.

{walk}

![build time / Embree commit](bvh_build_ratios.png)

![box tests per primary ray on Sibenik, sweep vs median](bvh_walk_sibenik.png)
"""


if __name__ == "__main__":
    sys.exit(main())
