"""Peer check: rayfarm's AO against Mitsuba 3 on the same triangles, camera and sky.

Mitsuba is set up to compute the same image (bench/mitsuba_peer.py says how: ``path``
with ``max_depth = 2``, a ``constant`` emitter of radiance 1, ``twosided(diffuse)`` with
our albedo, the same perspective camera with a vertical fov, a ``box`` filter, the
``independent`` sampler). rayfarm renders through its real pipeline
(``pipeline.prepare_scene`` / ``render_tiles`` / ``box_downsample``, as ``render-still``
does) with the ``fibonacci`` sampler, the whole frame as one tile.

Views: the bundled Cornell box and the bundled teapot on its ground disc with
``ao_radius = inf`` (Mitsuba's stock ``path`` integrator, and beside it the
``rf_ao`` plugin of mitsuba_peer.py: one visibility ray per sample on Mitsuba's ray
tracing), and Sibenik from ../shared when it exists, at its cameras.toml radius with
``rf_ao`` only: Sibenik is a closed building, so its AO(∞), what ``path`` computes
under a constant sky, is black almost everywhere.

For each view:

1. **Camera**: Mitsuba's primary rays at a grid of film points against
   ``Camera.ray_directions`` (max angle, radians).
2. **Agreement**: our converged reference (fibonacci, ``REF_RAYS`` AO rays per pixel at
   k = ``K_REF``, two seeds, with ``pixel_jitter`` where it exists) against each Mitsuba integrator's (``REF_SPP`` samples per
   pixel, as ``REF_RENDERS`` renders with their own seeds): RMSE and mean difference over
   the pixels all cover fully, beside the RMSE their own noise explains. The Cornell box
   also with its material colours (Mitsuba's RGB variant, ``path``).
3. **Equal time**: Mitsuba at ``MITSUBA_SPP`` and our fibonacci configurations (samples per
   subpixel × k, also with ``pixel_jitter`` when RenderSettings has it), timed warm and
   interleaved in the same rounds. Error = RMSE over the covered pixels against the mean of
   our converged reference and the first Mitsuba integrator's (``path``, or ``rf_ao`` where
   the radius is finite), with that mean's own noise taken out in quadrature.
   Ratios both ways: our error at Mitsuba's time (our Pareto front interpolated log-log)
   over Mitsuba's, and ours over Mitsuba's at our front's times (< 1: we are better).
4. **Fixed costs**: a ``rayfarm render-still`` and a ``mitsuba`` command line process on an
   8×8 image (cold kernel caches and warm), the first in-process render's extra cost
   (program build, JIT), and the per-launch floor (a 1×1 tile, a 1×1 Mitsuba film).

Writes the "Peer check: Mitsuba 3" section of docs/BENCHMARKS.md (hand-written notes under
its "### Findings" are kept), docs/peer_mitsuba_<view>.png (log-log error vs seconds) and
docs/peer_mitsuba_renders_<view>.png (the two references, their difference, and an
equal-time pair).

Needs Mitsuba 3 and a libLLVM ≥ 16 (bench/mitsuba_peer.py ``INSTALL_HELP``)::

    .venv/bin/pip install -e '.[peer]'
    apt-get install -y libllvm19

Usage: .venv/bin/python bench/bench_mitsuba.py [--quick] [--no-write]
(``--quick``: Cornell box and teapot at 160×120, few configurations, small references,
under a minute; prints the section, writes nothing.)
"""

import argparse
import dataclasses
import datetime
import math
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
import mitsuba_peer as peer  # noqa: E402
from common import machine, write_section  # noqa: E402

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
DOCS = REPO / "docs"
HEADING = "Peer check: Mitsuba 3"
VARIANT = "llvm_ad_mono"  # grey AO: one channel, Mitsuba's cheapest LLVM variant
RGB_VARIANT = "llvm_ad_rgb"  # the material-colour check
SAMPLER = "fibonacci"
K_REF = 8  # our reference's k: its subpixel centres are none of k = 1, 2, 4's
REF_RAYS = 2048  # AO rays per output pixel in our reference, both seeds together
REF_SEEDS = (1001, 2002)
REF_SPP = 4096  # Mitsuba's reference, samples per pixel in all
REF_RENDERS = 16  # ... as this many renders (their spread gives its standard error)
MITSUBA_SPP = (1, 4, 16, 64, 256)
OUR_SAMPLES = {1: (1, 2, 4, 8, 16, 32, 64, 128, 256), 2: (1, 2, 4, 8, 16, 32, 64), 4: (1, 2, 4, 8, 16)}
SEED = 1  # our measured renders (the references use REF_SEEDS)
MITSUBA_SEED = 7  # Mitsuba's measured renders (its references use 1000 + i)
AGREE_RMSE, AGREE_MEAN = 0.01, 0.002
FLOOR_SECONDS = 0.010  # the "from 10 ms up"
# Untimed pause before every timed render, both sides: Dr.Jit's worker threads keep spinning
# for 10-30 ms after a render, and our next frame paid for it (Sibenik k=1 n=1 right after a
# Mitsuba render: 19.4 ms best of 8, after 10 ms 17.8, after 30 ms 14.0, after 0.1-0.3 s
# 13.7-14.4; Mitsuba's 1 spp after one of ours: 12.2 ms either way). With every
# configuration of one renderer in a row, ours k=1 n=1 always came right after Mitsuba's.
SETTLE_S = 0.05
DIFF_GAIN = 8.0
COLOURS = {"mitsuba": (0, 0, 0), 1: (220, 40, 40), 2: (40, 90, 230), 4: (30, 160, 60)}


@dataclass(frozen=True)
class View:
    """One measured view: mesh files (one mesh, concatenated), camera, frame size, AO radius."""

    name: str
    meshes: tuple
    camera: object
    width: int
    height: int
    radius: float = math.inf

    @property
    def integrators(self) -> tuple:
        """Mitsuba integrators compared, the one the equal-time reference uses first."""
        return ("path", "ao") if math.isinf(self.radius) else ("ao",)


# ------------------------------------------------------------------- views


def views(quick: bool, log) -> list:
    """The Cornell box and the teapot on its ground (radius inf), and (with ../shared) Sibenik (its radius)."""
    from rayfarm.scene.camera import Camera

    w, h = (160, 120) if quick else (320, 240)
    examples = REPO / "examples"
    out = [View("cornell-box", (examples / "cornell-box/CornellBox-Original.obj",),
                Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0), w, h),
           View("teapot", (examples / "teapot/teapot.obj", examples / "ground.obj"),
                Camera((0.0, 110.0, 220.0), (5.0, 35.0, 0.0), (0.0, 1.0, 0.0), 50.0), w, h)]
    cameras = SHARED / "scenes" / "cameras.toml"
    if quick:
        log("sibenik: skipped (--quick)")
    elif not cameras.exists():
        log(f"sibenik: skipped, {cameras} is absent (set RAYFARM_SHARED to the folder holding scenes/)")
    else:
        entry = tomllib.loads(cameras.read_text())["sibenik"]
        camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), float(entry["fov"]))
        out.append(View("sibenik", (SHARED / entry["mesh"],), camera, 320, 180, float(entry["ao_radius"])))
    return out


def load_view_mesh(view):
    """The view's triangles as one rayfarm Mesh (several files are concatenated)."""
    from rayfarm.scene.mesh import load_mesh

    paths = [str(p) for p in view.meshes]
    return load_mesh(paths if len(paths) > 1 else paths[0])


def has_pixel_jitter() -> bool:
    """Does this checkout's RenderSettings have ``pixel_jitter`` (being added in parallel)?"""
    from rayfarm.kernels.settings import RenderSettings

    return "pixel_jitter" in {f.name for f in dataclasses.fields(RenderSettings)}


# ------------------------------------------------------------ our renderer


class OurView:
    """One view on rayfarm's pipeline: scene prepared once, then render_tiles + box_downsample."""

    def __init__(self, mesh, view):
        from rayfarm.bvh_cache.builders import build_bvh
        from rayfarm.kernels.pipeline import prepare_scene
        from rayfarm.scene.instancing import SceneLayout

        self.view = view
        self.prepared = prepare_scene(None, [mesh], lambda m: build_bvh(m.local, "sweep"))
        self.layout = SceneLayout.single(mesh.content_hash(), [0], len(mesh))

    def settings(self, k, samples, seed=SEED, jitter=False, albedo=1.0, background=(0.0, 0.0, 0.0)):
        """RenderSettings of one configuration: fibonacci, the view's radius, the whole frame one tile."""
        from rayfarm.kernels.settings import RenderSettings

        extra = {"pixel_jitter": True} if jitter else {}
        return RenderSettings(width=self.view.width, height=self.view.height, supersampling=k, samples=samples,
                              sampler=SAMPLER, ao_radius=self.view.radius, albedo=albedo, background=tuple(background),
                              seed=seed, tile=max(self.view.width, self.view.height), **extra)

    def render(self, settings):
        """(float64 (H, W, 3) colour, wall seconds of render_tiles + box_downsample).

        The clock stops at the float32 frame in host memory, as Mitsuba's stops at its
        float32 film (render_config): the float64 copy for the error is not render time.
        """
        from rayfarm.downsample import box_downsample
        from rayfarm.kernels.pipeline import render_tiles

        start = time.perf_counter()
        image, _ = render_tiles(self.prepared, self.layout, self.view.camera, settings, 0)
        out = box_downsample(image, settings.supersampling)
        seconds = time.perf_counter() - start
        return out[..., :3].astype(np.float64), seconds

    def coverage(self, k) -> np.ndarray:
        """Fraction of each pixel's k×k subpixels whose primary ray hits: background 1 minus background 0."""
        black, _ = self.render(self.settings(k, 1))
        white, _ = self.render(self.settings(k, 1, background=(1.0, 1.0, 1.0)))
        return 1.0 - (white[..., 0] - black[..., 0])


# -------------------------------------------------------------- references


def our_reference(ours, k=K_REF, rays=REF_RAYS, albedo=1.0, jitter=False):
    """Mean of two seeds' fibonacci renders at k: dict(image, se (per pixel), seconds, per_subpixel, ...).

    With ``jitter`` (``pixel_jitter``, where RenderSettings has it) each subpixel's primary
    ray passes at a random point of it, so the reference converges to the pixel-area
    average Mitsuba's box filter computes; at the subpixel centres a k=8 grid still
    differs from it at edges (0.005 RMS on Sibenik at 160×90, measured beside a k=16 grid
    and a jittered k=8).
    """
    per_subpixel = max(1, rays // (len(REF_SEEDS) * k * k))
    start = time.perf_counter()
    a, b = (ours.render(ours.settings(k, per_subpixel, seed, jitter=jitter, albedo=albedo))[0] for seed in REF_SEEDS)
    return dict(image=(a + b) / 2.0, se=np.abs(a - b) / 2.0, seconds=time.perf_counter() - start,
                per_subpixel=per_subpixel, k=k, rays=per_subpixel * k * k * len(REF_SEEDS), jitter=jitter)


def mitsuba_reference(mits, spp=REF_SPP, renders=REF_RENDERS):
    """Mean of ``renders`` Mitsuba renders of spp/renders each: dict(image, se, alpha, seconds, spp, renders)."""
    each = max(1, spp // renders)
    start = time.perf_counter()
    stack = np.stack([mits.render(each, 1000 + i) for i in range(renders)])
    colour, alpha = stack[..., :-1], stack[..., -1]
    return dict(image=colour.mean(axis=0), se=colour.std(axis=0, ddof=1) / math.sqrt(renders),
                alpha=alpha.mean(axis=0), seconds=time.perf_counter() - start, spp=each * renders, renders=renders)


def agreement(ours_ref, mits_ref, mask) -> dict:
    """Our reference minus Mitsuba's over ``mask``: RMSE, mean, p99, and the RMSE noise explains."""
    diff = (ours_ref["image"] - mits_ref["image"])[mask]
    noise2 = (ours_ref["se"] ** 2 + mits_ref["se"] ** 2)[mask]
    rmse, noise = float(np.sqrt(np.mean(diff**2))), float(np.sqrt(np.mean(noise2)))
    return dict(rmse=rmse, mean=float(np.mean(diff)), p99=float(np.percentile(np.abs(diff), 99)), noise=noise,
                beyond=math.sqrt(max(0.0, rmse**2 - noise**2)), pixels=int(np.count_nonzero(mask)),
                ok=rmse <= AGREE_RMSE and abs(float(np.mean(diff))) <= AGREE_MEAN)


def camera_check(view, mits) -> float:
    """Largest angle (radians) between Mitsuba's primary rays and ours at a 9×7 grid of film points."""
    s, t = np.meshgrid(np.linspace(0.0, 1.0, 9), np.linspace(0.0, 1.0, 7))
    _, d_mits = mits.camera_rays(s.ravel(), t.ravel())
    d_ours = view.camera.ray_directions(s.ravel(), t.ravel(), view.width / view.height)
    return float(np.max(np.arccos(np.clip(np.sum(d_mits * d_ours, axis=-1), -1.0, 1.0))))


# --------------------------------------------------------------- equal time


@dataclass(frozen=True)
class Config:
    """One timed configuration: a Mitsuba integrator at ``spp``, or ours at (k, samples, jitter)."""

    who: str  # "mitsuba" | "ours"
    integrator: str = ""  # Mitsuba's: "path" | "ao"
    spp: int = 0
    k: int = 0
    samples: int = 0
    jitter: bool = False

    @property
    def label(self) -> str:
        """Short name for tables and logs."""
        if self.who == "mitsuba":
            return f"mitsuba {self.integrator} {self.spp} spp"
        return f"ours k={self.k} n={self.samples}" + (" jitter" if self.jitter else "")

    @property
    def rays_per_pixel(self) -> int:
        """AO rays per output pixel (ours) or samples per pixel (Mitsuba)."""
        return self.spp if self.who == "mitsuba" else self.k * self.k * self.samples


def configs(quick: bool, jitter: bool, integrators) -> list:
    """Every timed configuration, Mitsuba's first."""
    spps = (1, 4, 16) if quick else MITSUBA_SPP
    ours = {1: (1, 4, 16), 2: (4,)} if quick else OUR_SAMPLES
    out = [Config("mitsuba", integrator=i, spp=n) for i in integrators for n in spps]
    for jit in (False, True) if jitter else (False,):
        out += [Config("ours", k=k, samples=n, jitter=jit) for k, counts in ours.items() for n in counts]
    return out


def render_config(config, ours, mits):
    """(value image float64 (H, W), seconds) of one configuration; ``mits``: {integrator: MitsubaView}."""
    if config.who == "mitsuba":
        start = time.perf_counter()
        image = mits[config.integrator].render_float32(config.spp, MITSUBA_SEED)
        seconds = time.perf_counter() - start
        return image[..., 0].astype(np.float64), seconds
    image, seconds = ours.render(ours.settings(config.k, config.samples, jitter=config.jitter))
    return image[..., 0], seconds


def rounds_for(seconds: float, rounds: int) -> int:
    """How many rounds a configuration this slow runs: all under 0.2 s, 3 under 1 s, else 2."""
    return rounds if seconds < 0.2 else min(rounds, 3) if seconds < 1.0 else min(rounds, 2)


def timed_interleaved(cfgs, ours, mits, rounds=5, log=print) -> dict:
    """{config: (image, best seconds)}: every configuration once per round, ours and Mitsuba's in turn.

    A burst of other load on the shared cores hits both renderers alike; each render starts
    after :data:`SETTLE_S` of quiet, so no renderer pays for the other's spinning threads. Best of ``rounds``
    for renders under 0.2 s, of 3 under a second, of 2 above (:func:`rounds_for`). Both
    renderers are deterministic for a seed, so the first round's image is the image.
    """
    images, best = {}, {}
    for round_ in range(rounds):
        for config in cfgs:
            if round_ and round_ >= rounds_for(best[config], rounds):
                continue
            time.sleep(SETTLE_S)  # not in the timing: the last render's threads go idle
            image, seconds = render_config(config, ours, mits)
            images.setdefault(config, image)
            best[config] = min(best.get(config, math.inf), seconds)
        log(f"  round {round_ + 1}/{rounds} done")
    return {config: (images[config], best[config]) for config in cfgs}


def corrected_rmse(image, ref, ref_var, mask) -> tuple:
    """(raw RMSE, RMSE with the reference's mean noise variance taken out in quadrature) over mask."""
    raw2 = float(np.mean((image - ref)[mask] ** 2))
    return math.sqrt(raw2), math.sqrt(max(0.0, raw2 - float(np.mean(ref_var[mask]))))


def pareto(rows) -> list:
    """Rows on the front: none faster has a lower (or equal) error."""
    front, best = [], math.inf
    for row in sorted(rows, key=lambda r: (r["seconds"], r["rmse"])):
        if row["rmse"] < best:
            front.append(row)
            best = row["rmse"]
    return front


def loglog_at(points, t):
    """Error at time ``t`` on the polyline through (seconds, error) points, in log-log.

    (error, "interp") inside; (None, "slower") before the first point (nothing is that
    fast); (None, "past") after the last (the caller decides what a longer budget buys).
    """
    pts = sorted(points)
    if t < pts[0][0]:
        return None, "slower"
    for (t0, e0), (t1, e1) in zip(pts, pts[1:]):
        if t0 <= t <= t1:
            w = 0.0 if t1 == t0 else (math.log(t) - math.log(t0)) / (math.log(t1) - math.log(t0))
            return math.exp(math.log(e0) + w * (math.log(e1) - math.log(e0))), "interp"
    return None, "past"


def extrapolate(points, t):
    """Past the last point of a curve: along its last segment's log-log slope."""
    (t0, e0), (t1, e1) = sorted(points)[-2:]
    slope = (math.log(e1) - math.log(e0)) / (math.log(t1) - math.log(t0))
    return math.exp(math.log(e1) + slope * (math.log(t) - math.log(t1)))


def equal_time(rows, integrator) -> dict:
    """Ratios both ways against one Mitsuba integrator: at Mitsuba's times, and at our front's."""
    mits = [r for r in rows if r["config"].who == "mitsuba" and r["config"].integrator == integrator]
    front = pareto([r for r in rows if r["config"].who == "ours"])
    ours_pts = [(r["seconds"], r["rmse"]) for r in front]
    mits_pts = [(r["seconds"], r["rmse"]) for r in mits]
    at_mits = []
    for r in mits:
        e, how = loglog_at(ours_pts, r["seconds"])
        if how == "past":  # slower than our slowest front point: our best is what we reach by then
            e, how = front[-1]["rmse"], "best"
        at_mits.append(dict(row=r, ours=e, how=how, ratio=None if e is None else e / r["rmse"]))
    at_ours = []
    for r in front:
        e, how = loglog_at(mits_pts, r["seconds"])
        if how == "past":
            e, how = extrapolate(mits_pts, r["seconds"]), "extrap"
        at_ours.append(dict(row=r, mits=e, how=how, ratio=None if e is None else r["rmse"] / e))
    return dict(at_mits=at_mits, at_ours=at_ours, front=front)


# -------------------------------------------------------------- fixed costs


def _fresh_cache_env(folder) -> dict:
    """Environment whose kernel caches (pyopencl, PoCL, Dr.Jit: all under HOME/XDG) start empty."""
    env = dict(os.environ)
    env.update(HOME=str(folder), XDG_CACHE_HOME=str(pathlib.Path(folder) / ".cache"),
               POCL_CACHE_DIR=str(pathlib.Path(folder) / "pocl"))
    return env


def _wall(cmd, env=None) -> float:
    """Wall seconds of one subprocess, which must succeed."""
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{done.stderr[-2000:]}")
    return seconds


def process_costs(view, parts, folder, repeats) -> dict:
    """Wall seconds of a whole 8×8 render in a new process, cold caches and warm: ours and Mitsuba's CLI."""
    cam = view.camera
    rayfarm = shutil.which("rayfarm", path=str(pathlib.Path(sys.executable).parent)) or "rayfarm"
    ours = [rayfarm, "render-still", *map(str, view.meshes), "--position", *map(str, cam.position),
            "--look-at", *map(str, cam.look_at), "--up", *map(str, cam.up), "--fov", str(cam.fov),
            "--width", "8", "--height", "8", "--supersampling", "1", "--samples", "1", "--radius", "inf",
            "--albedo", "1", "--tile", "8", "--overwrite", "-o", str(pathlib.Path(folder) / "ours.exr")]
    xml = pathlib.Path(folder) / "scene.xml"
    xml.write_text(peer.scene_xml(parts, cam, 8, 8, 1))
    mitsuba = shutil.which("mitsuba", path=str(pathlib.Path(sys.executable).parent)) or "mitsuba"
    mits = [mitsuba, "-m", VARIANT, "-o", str(pathlib.Path(folder) / "mitsuba.exr"), str(xml)]
    out = {}
    for name, cmd in (("ours", ours), ("mitsuba", mits)):
        cold = pathlib.Path(tempfile.mkdtemp(dir=folder, prefix=f"cold-{name}-"))
        out[name] = dict(cold=_wall(cmd, _fresh_cache_env(cold)),
                         warm=min(_wall(cmd) for _ in range(repeats)))
    return out


def launch_floor(ours, mits_small, repeats) -> dict:
    """Median seconds of the smallest launch: our 1×1 tile (k=1, 1 sample), Mitsuba's 1×1 film at 1 spp."""
    from rayfarm.kernels.settings import Tile

    settings = ours.settings(1, 1)
    tile = Tile(0, 0, 1, 1)
    ours_times = []
    time.sleep(SETTLE_S)
    for _ in range(repeats):
        start = time.perf_counter()
        ours.prepared.render(ours.layout, ours.view.camera, settings, tile, 0)
        ours_times.append(time.perf_counter() - start)
    mits_times = []
    time.sleep(SETTLE_S)
    for _ in range(repeats):
        start = time.perf_counter()
        mits_small.render(1, MITSUBA_SEED)
        mits_times.append(time.perf_counter() - start)
    return dict(ours=float(np.median(ours_times)), mitsuba=float(np.median(mits_times)))


# ------------------------------------------------------------------ drawing


def drawing():
    """The bitmap-font plotting helpers of rayfarm.tradeoff.plot (or of bench_tradeoff.py, where they were)."""
    names = ("draw_text", "text_width", "draw_polyline", "draw_dots", "write_png")
    candidates = ["rayfarm.tradeoff.plot", "bench_tradeoff"]
    import importlib

    for module_name in candidates:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        if all(hasattr(module, n) for n in names):
            return module
    raise ImportError("no plotting helpers (draw_text, draw_polyline, ...) in " + ", ".join(candidates))


def _decade(e) -> str:
    """10**e as a short decimal string."""
    return f"{10.0**e:.{max(0, -e)}f}"


MITSUBA_LINES = {"path": ("mitsuba path", (0, 0, 0)), "ao": ("mitsuba ao plugin", (150, 150, 150))}


def _series(result):
    """(label, colour, dash, [(seconds, rmse)]) per line of the plot."""
    rows = result["rows"]
    out = []
    for integrator in result["integrators"]:
        label, colour = MITSUBA_LINES[integrator]
        out.append((label, colour, 0, [(r["seconds"], r["rmse"]) for r in rows
                                       if r["config"].who == "mitsuba" and r["config"].integrator == integrator]))
    for jitter in (False, True):
        for k in OUR_SAMPLES:
            pts = [(r["seconds"], r["rmse"]) for r in rows
                   if r["config"].who == "ours" and r["config"].k == k and r["config"].jitter == jitter]
            if pts:
                out.append((f"k={k}" + (" jitter" if jitter else ""), COLOURS[k], 6 if jitter else 0, pts))
    return out


def plot_view(result, path):
    """Log-log RMSE (reference noise removed) vs seconds: Mitsuba and our k lines, the 10 ms mark."""
    d = drawing()
    width, height = 960, 560
    canvas = np.full((height, width, 3), 255, dtype=np.uint8)
    x0, y0, x1, y1 = 90, 60, 900, 460
    series = _series(result)
    pts = np.array([p for s in series for p in s[3] if p[1] > 0])
    lx = math.floor(math.log10(min(pts[:, 0].min(), FLOOR_SECONDS))), math.ceil(math.log10(pts[:, 0].max()))
    ly = math.floor(math.log10(pts[:, 1].min())), math.ceil(math.log10(pts[:, 1].max()))
    to_x = lambda s: x0 + (np.log10(s) - lx[0]) / (lx[1] - lx[0]) * (x1 - x0)  # noqa: E731
    to_y = lambda e: y1 - (np.log10(e) - ly[0]) / (ly[1] - ly[0]) * (y1 - y0)  # noqa: E731
    grid, ink = (225, 225, 225), (0, 0, 0)
    for e in range(lx[0], lx[1] + 1):
        x = int(round(to_x(10.0**e)))
        canvas[y0:y1, x] = grid
        d.draw_text(canvas, x - d.text_width(_decade(e)) // 2, y1 + 10, _decade(e))
    for e in range(ly[0], ly[1] + 1):
        y = int(round(to_y(10.0**e)))
        canvas[y, x0:x1] = grid
        d.draw_text(canvas, x0 - 10 - d.text_width(_decade(e)), y - 5, _decade(e))
    xf = int(round(to_x(FLOOR_SECONDS)))
    d.draw_polyline(canvas, [xf, xf], [y0, y1], (150, 150, 150), width=1, dash=4)
    canvas[y1, x0:x1 + 1] = ink
    canvas[y0:y1 + 1, x0] = ink
    for label, colour, dash, line in series:
        line = sorted(p for p in line if p[1] > 0)
        xs, ys = to_x(np.array([p[0] for p in line])), to_y(np.array([p[1] for p in line]))
        d.draw_polyline(canvas, xs, ys, colour, width=2, dash=dash)
        d.draw_dots(canvas, xs, ys, colour, 5)
    x = x0
    for label, colour, dash, _ in series:
        canvas[515:527, x:x + 24] = colour
        if dash:
            canvas[515:527, x + 8:x + 16] = 255
        d.draw_text(canvas, x + 30, 516, label)
        x += 44 + d.text_width(label)
    d.draw_text(canvas, (x0 + x1) // 2 - d.text_width("seconds") // 2, y1 + 30, "seconds")
    radius = "inf" if math.isinf(result["radius"]) else f"{result['radius']:g}"
    d.draw_text(canvas, x0, 8, f"{result['name']} {result['width']}x{result['height']}  ao radius {radius}  "
                "rmse vs converged reference  rayfarm fibonacci vs mitsuba 3")
    d.draw_text(canvas, x0, 32, "grey dashed: 10 ms", (120, 120, 120))
    d.write_png(canvas, path)


def renders_sheet(result, path):
    """Our reference, Mitsuba's, |difference| × DIFF_GAIN, then an equal-time pair, labelled."""
    d = drawing()
    ours, mits = result["refs"]["ours"], result["refs"]["mitsuba"][result["integrators"][0]]
    panels = [(f"rayfarm k={ours['k']}{' jitter' if ours['jitter'] else ''} {ours['rays']}/px", ours["image"][..., 0]),
              (f"mitsuba {result['integrators'][0]} {mits['spp']} spp", mits["image"][..., 0]),
              (f"abs diff x{DIFF_GAIN:g}", np.abs(ours["image"][..., 0] - mits["image"][..., 0]) * DIFF_GAIN)]
    for row in result.get("pair") or ():
        panels.append((f"{row['config'].label} {row['seconds'] * 1000:.0f} ms", row["image"]))
    h, w = panels[0][1].shape
    pad, label = 6, 24
    sheet = np.full((h + label + pad, len(panels) * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i, (title, img) in enumerate(panels):
        x = pad + i * (w + pad)
        sheet[label:label + h, x:x + w] = (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)[..., None]
        d.draw_text(sheet, x, 5, title, scale=2 if w >= 300 else 1)
    d.write_png(sheet, path)


# ---------------------------------------------------------------- measuring


def measure_view(view, quick, jitter, log) -> dict:
    """Camera check, agreement, equal-time rows and the images for one view."""
    mi = peer.import_mitsuba(VARIANT)
    mesh = load_view_mesh(view)
    folder = tempfile.mkdtemp(prefix=f"peer-{view.name}-")
    parts = peer.mesh_parts(mesh, folder)
    start = time.perf_counter()
    ours = OurView(mesh, view)
    ours_setup = time.perf_counter() - start
    start = time.perf_counter()
    mits = {i: peer.MitsubaView(mi, parts, view.camera, view.width, view.height, integrator=i, radius=view.radius)
            for i in view.integrators}
    mits_setup = (time.perf_counter() - start) / len(mits)
    first = dict(ours=warm_ours(ours, jitter), mitsuba={i: warm_mitsuba(m) for i, m in mits.items()},
                 ours_setup=ours_setup, mitsuba_setup=mits_setup)
    angle = camera_check(view, mits[view.integrators[0]])
    log(f"{view.name}: {len(mesh)} triangles, radius {view.radius:g}, camera max angle {angle:.2e} rad, "
        f"setup ours {ours_setup:.2f} s, mitsuba {mits_setup:.2f} s")
    refs = references(ours, mits, quick, log, view.name)
    truth, truth_var = reference_mean(refs, view.integrators[0])
    mask = refs["mask"]
    cfgs = configs(quick, jitter, view.integrators)
    log(f"{view.name}: timing {len(cfgs)} configurations, interleaved")
    rows = []
    for config, (image, seconds) in timed_interleaved(cfgs, ours, mits, rounds=3 if quick else 5, log=log).items():
        raw, rmse = corrected_rmse(image, truth, truth_var, mask)
        rows.append(dict(config=config, seconds=seconds, raw=raw, rmse=rmse, image=image))
        log(f"{view.name} {config.label:28s} {seconds:8.4f} s  rmse {rmse:.4f} (raw {raw:.4f})")
    measured = [r for r in rows if r["rmse"] > 0]
    result = dict(name=view.name, width=view.width, height=view.height, radius=view.radius, triangles=len(mesh),
                  angle=angle, integrators=view.integrators, refs=refs, floor=math.sqrt(float(np.mean(truth_var[mask]))),
                  rows=rows, first=first, equal={i: equal_time(measured, i) for i in view.integrators},
                  folder=folder, parts=parts, ours=ours, mi=mi, view=view)
    result["pair"] = equal_time_pair(result)
    return result


def reference_mean(refs, integrator):
    """(mean of our reference and ``integrator``'s, its per-pixel noise variance), value channel."""
    ours, mits = refs["ours"], refs["mitsuba"][integrator]
    mean = (ours["image"][..., 0] + mits["image"][..., 0]) / 2.0
    return mean, (ours["se"][..., 0] ** 2 + mits["se"][..., 0] ** 2) / 4.0


def warm_ours(ours, jitter) -> dict:
    """First render per program (build included) and a warm one: {jitter: (first s, warm s)}."""
    out = {}
    for jit in (False, True) if jitter else (False,):
        settings = ours.settings(1, 1, jitter=jit)
        first = ours.render(settings)[1]
        out[jit] = (first, ours.render(settings)[1])
    return out


def warm_mitsuba(mits) -> tuple:
    """(first render seconds: JIT compile or kernel-cache load, warm render seconds) at 1 spp."""
    start = time.perf_counter()
    mits.render(1, MITSUBA_SEED)
    first = time.perf_counter() - start
    start = time.perf_counter()
    mits.render(1, MITSUBA_SEED)
    return first, time.perf_counter() - start


def references(ours, mits, quick, log, name) -> dict:
    """Our converged reference and each Mitsuba integrator's, the covered-pixel mask, agreements."""
    rays, spp = (256, 256) if quick else (REF_RAYS, REF_SPP)
    ours_ref = our_reference(ours, rays=rays, jitter=has_pixel_jitter())
    log(f"{name}: our reference k={ours_ref['k']} {ours_ref['rays']}/px in {ours_ref['seconds']:.1f} s")
    mits_refs = {}
    for integrator, view in mits.items():
        mits_refs[integrator] = mitsuba_reference(view, spp=spp, renders=4 if quick else REF_RENDERS)
        log(f"{name}: Mitsuba {integrator} reference {spp} spp in {mits_refs[integrator]['seconds']:.1f} s")
    mask = ours.coverage(ours_ref["k"]) > 1.0 - 1e-6
    for ref in mits_refs.values():
        mask &= ref["alpha"] > 1.0 - 1e-6
    agree = {i: agreement(ours_ref, ref, mask) for i, ref in mits_refs.items()}
    for i, a in agree.items():
        log(f"{name}: agreement with {i}: rmse {a['rmse']:.4f} mean {a['mean']:+.5f} "
            f"(noise explains {a['noise']:.4f}) over {a['pixels']} pixels")
    return dict(ours=ours_ref, mitsuba=mits_refs, mask=mask, agree=agree)


def equal_time_pair(result):
    """The first Mitsuba integrator at 16 spp (or its largest below) and our front point closest in time."""
    integrator = result["integrators"][0]
    mits = [r for r in result["rows"] if r["config"].who == "mitsuba" and r["config"].integrator == integrator
            and r["config"].spp <= 16]
    front = result["equal"][integrator]["front"]
    if not mits or not front:
        return None
    m = max(mits, key=lambda r: r["config"].spp)
    return [m, min(front, key=lambda r: abs(math.log(r["seconds"] / m["seconds"])))]


def material_check(view, quick, log) -> dict:
    """Agreement with the mesh's material colours (Mitsuba's RGB variant, path), per channel."""
    mi = peer.import_mitsuba(RGB_VARIANT)
    mesh = load_view_mesh(view)
    folder = tempfile.mkdtemp(prefix=f"peer-rgb-{view.name}-")
    mits = peer.MitsubaView(mi, peer.mesh_parts(mesh, folder, grey=False), view.camera, view.width, view.height,
                            mono=False)
    ours = OurView(mesh, view)
    rays, spp = (256, 256) if quick else (REF_RAYS, REF_SPP)
    ours_ref = our_reference(ours, rays=rays, albedo="materials", jitter=has_pixel_jitter())
    mits_ref = mitsuba_reference(mits, spp=spp, renders=4 if quick else REF_RENDERS)
    mask = (ours.coverage(ours_ref["k"]) > 1.0 - 1e-6) & (mits_ref["alpha"] > 1.0 - 1e-6)

    def channel(ref, c):
        return {**ref, "image": ref["image"][..., c], "se": ref["se"][..., c]}

    per_channel = [agreement(channel(ours_ref, c), channel(mits_ref, c), mask) for c in range(3)]
    log(f"{view.name} materials: rmse r/g/b " + " ".join(f"{a['rmse']:.4f}" for a in per_channel)
        + " mean " + " ".join(f"{a['mean']:+.5f}" for a in per_channel))
    return dict(name=view.name, channels=per_channel, ours=ours_ref, mitsuba=mits_ref)


def fixed_costs(result, quick, log) -> dict:
    """Process-level and launch-level fixed costs on the first view (the Cornell box)."""
    view = result["view"]
    procs = process_costs(view, result["parts"], result["folder"], repeats=1 if quick else 3)
    small = peer.MitsubaView(result["mi"], result["parts"], view.camera, 1, 1, integrator=view.integrators[0],
                             radius=view.radius)
    small.render(1, MITSUBA_SEED)
    floor = launch_floor(result["ours"], small, repeats=10 if quick else 50)
    log(f"fixed costs: process ours {procs['ours']} mitsuba {procs['mitsuba']}; launch floor {floor}")
    return dict(process=procs, floor=floor, first=result["first"], name=result["name"],
                integrator=view.integrators[0])


# ---------------------------------------------------------------- markdown


def _ratio(value) -> str:
    """A ratio cell, bold when we are not better (≥ 1)."""
    if value is None:
        return "—"
    return f"**{value:.2f}**" if value >= 1.0 else f"{value:.2f}"


def _agreement_cells(a) -> str:
    """The numeric cells of one agreement row."""
    return (f"| {a['pixels']} | {a['rmse']:.4f} | {a['mean']:+.5f} | {a['p99']:.4f} | {a['noise']:.4f} "
            f"| {a['beyond']:.4f} | {'yes' if a['ok'] else '**no**'} |")


def agreement_table(results, materials) -> list:
    """Markdown lines: one agreement row per view and Mitsuba integrator (grey), then the colour rows."""
    lines = ["| view | size, radius | rayfarm reference | Mitsuba reference | covered pixels | RMSE "
             "| mean (ours − Mitsuba) | p99 \\|diff\\| | RMSE from noise alone | RMSE beyond noise "
             f"| within {AGREE_RMSE:g} / {AGREE_MEAN:g} |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        o = r["refs"]["ours"]
        for integrator, m in r["refs"]["mitsuba"].items():
            lines.append(f"| {r['name']} | {r['width']}×{r['height']}, {r['radius']:g} | k={o['k']}"
                         f"{' jittered' if o['jitter'] else ''}, {o['rays']}/px, "
                         f"{o['seconds']:.1f} s | {integrator}, {m['spp']} spp, {m['seconds']:.1f} s "
                         + _agreement_cells(r["refs"]["agree"][integrator]))
    for mat in materials:
        for name, a in zip("RGB", mat["channels"]):
            lines.append(f"| {mat['name']}, material Kd, {name} | | k={mat['ours']['k']}"
                         f"{' jittered' if mat['ours']['jitter'] else ''}, {mat['ours']['rays']}/px "
                         f"| path, {mat['mitsuba']['spp']} spp ({RGB_VARIANT}) " + _agreement_cells(a))
    return lines


def _at_mitsuba_rows(r) -> list:
    """Rows: each Mitsuba configuration, and our error at its time."""
    lines = []
    for integrator in r["integrators"]:
        for e in r["equal"][integrator]["at_mits"]:
            if e["ours"] is None:
                ours = "no configuration that fast"
            else:
                ours = f"{e['ours']:.4f}" + (" (our best, reached sooner)" if e["how"] == "best" else "")
            lines.append(f"| {e['row']['config'].label} | {e['row']['seconds']:.4f} | {e['row']['rmse']:.4f} "
                         f"| {ours} | {_ratio(e['ratio'])} |")
    return lines


def _at_ours_rows(r) -> list:
    """Rows: each point of our front, and each Mitsuba integrator's error at its time."""
    by_label = {}
    for integrator in r["integrators"]:
        for e in r["equal"][integrator]["at_ours"]:
            if e["mits"] is None:
                cell = "its 1 spp is slower"
            else:
                cell = f"{e['mits']:.4f}" + (" (extrapolated)" if e["how"] == "extrap" else "")
            by_label.setdefault(e["row"]["config"].label, [e["row"]]).append(f"{cell} | {_ratio(e['ratio'])}")
    return [f"| {label} | {cells[0]['seconds']:.4f} | {cells[0]['rmse']:.4f} | " + " | ".join(cells[1:]) + " |"
            for label, cells in by_label.items()]


def view_markdown(r) -> list:
    """One view's equal-time tables: every configuration, then the ratios both ways."""
    names = [MITSUBA_LINES[i][0] for i in r["integrators"]]
    lines = [f"### {r['name']} ({r['width']}×{r['height']}, {r['triangles']} triangles, ao_radius {r['radius']:g})", "",
             f"Reference: mean of ours and Mitsuba {r['integrators'][0]}'s; its RMS noise {r['floor']:.4f} is taken "
             "out of every RMSE below in quadrature (raw RMSE beside it).", "",
             "| configuration | AO rays or samples per pixel | seconds | RMSE | raw RMSE |", "|---|---|---|---|---|"]
    front = {id(row) for row in r["equal"][r["integrators"][0]]["front"]}
    order = {name: i for i, name in enumerate(r["integrators"])}
    for row in sorted(r["rows"], key=lambda x: (x["config"].who != "mitsuba", order.get(x["config"].integrator, 0),
                                                x["config"].jitter, x["config"].k, x["config"].rays_per_pixel)):
        mark = " (front)" if id(row) in front else ""
        lines.append(f"| {row['config'].label}{mark} | {row['config'].rays_per_pixel} | {row['seconds']:.4f} "
                     f"| {row['rmse']:.4f} | {row['raw']:.4f} |")
    lines += ["", "Our error at Mitsuba's times (our front interpolated log-log; ratio < 1: ours is lower):", "",
              "| Mitsuba | seconds | Mitsuba RMSE | our RMSE then | ours / Mitsuba |", "|---|---|---|---|---|"]
    lines += _at_mitsuba_rows(r)
    lines += ["", "Mitsuba's error at our front's times (its spp curve interpolated log-log; "
              f"extrapolated past {MITSUBA_SPP[-1]} spp along its last segment):", "",
              "| ours | seconds | our RMSE | " + " | ".join(f"{n} RMSE then | ours / {n}" for n in names) + " |",
              "|---|---|---|" + "---|---|" * len(names)]
    lines += _at_ours_rows(r)
    lines += ["", f"![{r['name']}: error vs time, rayfarm and Mitsuba](peer_mitsuba_{r['name']}.png)", "",
              f"![{r['name']}: references, difference, equal-time pair](peer_mitsuba_renders_{r['name']}.png)", ""]
    return lines


def costs_markdown(costs, results) -> list:
    """Fixed costs: whole processes, first renders, launch floors."""
    p, f, i = costs["process"], costs["first"], costs["integrator"]
    mits_first = f["mitsuba"][i][0] - f["mitsuba"][i][1]
    lines = [f"Fixed costs ({costs['name']}, Mitsuba {i}):", "",
             "| cost | rayfarm | Mitsuba 3 |", "|---|---|---|",
             f"| whole process (`rayfarm render-still` / `mitsuba` CLI), 8×8 image, 1 sample, kernel caches empty "
             f"| {p['ours']['cold']:.2f} s | {p['mitsuba']['cold']:.2f} s |",
             f"| the same with warm kernel caches (best of the repeats) | {p['ours']['warm']:.2f} s "
             f"| {p['mitsuba']['warm']:.2f} s |",
             f"| scene setup in-process (load + BVH build + upload / `load_dict`) | {f['ours_setup']:.3f} s "
             f"| {f['mitsuba_setup']:.3f} s |",
             "| first render's extra cost in-process, caches warm (program from the binary cache / Dr.Jit kernel "
             f"cache) | {f['ours'][False][0] - f['ours'][False][1]:.3f} s | {mits_first:.3f} s |",
             f"| launch floor: a 1×1 tile / a 1×1 film, 1 sample (median) | {costs['floor']['ours'] * 1000:.2f} ms "
             f"| {costs['floor']['mitsuba'] * 1000:.2f} ms |"]
    fastest = []
    for r in results:
        for who in ("ours", "mitsuba"):
            rows = [x for x in r["rows"] if x["config"].who == who]
            if rows:
                row = min(rows, key=lambda x: x["seconds"])
                fastest.append(f"{r['name']} {row['config'].label} {row['seconds'] * 1000:.1f} ms")
    return lines + ["", "Fastest full-frame render of each side per view: " + "; ".join(fastest) + "."]


def section(results, materials, costs, args, info, total) -> str:
    """The whole section body (hand-written findings are kept below it)."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = ".venv/bin/python bench/bench_mitsuba.py" + (" --quick" if args.quick else "")
    angles = ", ".join(f"{r['name']} {r['angle']:.1e}" for r in results)
    jitter = ("with and without `pixel_jitter`" if info["jitter"]
              else "(this checkout's RenderSettings has no `pixel_jitter`)")
    ours_ref = results[0]["refs"]["ours"]
    mits_ref = results[0]["refs"]["mitsuba"][results[0]["integrators"][0]]
    text = [f"Command: `{command}` — {now}, {machine()}, Mitsuba {info['version']} (`{VARIANT}`, "
            f"DRJIT_LIBLLVM_PATH={info['llvm']}), whole run {total:.0f} s.", "",
            "Install: `.venv/bin/pip install -e '.[peer]'` and `apt-get install -y libllvm19` (Debian's libLLVM 15 "
            "crashes Dr.Jit). Both renderers use both cores (PoCL's CPU device; Dr.Jit's LLVM backend, which "
            "traces rays with Embree).", "",
            "Same image on both sides: the mesh as loaded by rayfarm, written as PLY (world float32 corners, face "
            "normals), `twosided(diffuse)` with reflectance = our albedo (grey 1 here, so a pixel is its AO); a "
            "`perspective` sensor with `fov_axis = \"y\"` (our fov is vertical), `look_at` from our camera, a `box` "
            "filter (the pixel-area average) and the `independent` sampler. Mitsuba integrators: **path** = the "
            "stock `path` integrator, `max_depth = 2`, `hide_emitters`, a `constant` emitter of radiance 1: direct "
            "light from a white sky = ∫ V cos θ / π dω = AO(∞), which rayfarm's fibonacci estimator (unoccluded "
            "count / N over cosine-distributed directions) estimates; **ao** = bench/mitsuba_peer.py's `rf_ao` "
            "plugin on Mitsuba's ray queries, one cosine-distributed shadow ray of length `ao_radius` per sample "
            "(Mitsuba has no AO integrator; this one is needed for a finite radius). Camera check, largest angle "
            f"between the two renderers' primary rays at 63 film points: {angles} rad.",
            "", "Ours: `prepare_scene` + `render_tiles` (the whole frame as one tile) + `box_downsample`, "
            f"sampler `{SAMPLER}`, {jitter}. Seconds: warm (after each side's first render: "
            "program build, JIT), best of 5 under 0.2 s, of 3 under 1 s, of 2 above, every configuration of both "
            "renderers in turn in each round; Mitsuba's include `mi.render` and the copy to a float32 numpy array, ours "
            "the kernel, readback and downsample to a float32 frame (each side's float64 copy for the error is "
            "outside the clock). Errors: over the pixels all references cover fully (hit by every subpixel "
            "and every Mitsuba sample).",
            "", "### Agreement of the converged renders", "",
            f"Our reference: fibonacci at k={K_REF}"
            + (" with `pixel_jitter` (a random point in each subpixel: it converges to the pixel-area average, as "
               "Mitsuba's box filter does; at the subpixel centres a k=8 grid still aliases at edges)"
               if ours_ref["jitter"] else " (its subpixel centres are none of the measured k=1, 2, 4 configurations')")
            + f", {ours_ref['rays']} AO rays per pixel as seeds {REF_SEEDS[0]} and {REF_SEEDS[1]}; "
            f"noise = |a − b|/2. Mitsuba's: {mits_ref['renders']} renders of {mits_ref['spp'] // mits_ref['renders']} "
            "spp; noise = their standard "
            "error. \"RMSE from noise alone\" is what two unbiased renders with these noises would differ by.", ""]
    text += agreement_table(results, materials)
    text += ["", "### Equal time", "",
             "RMSE against the mean of our converged reference and Mitsuba's first integrator's, with that mean's "
             "own noise (its per-pixel variance, (se_ours² + se_Mitsuba²)/4) taken out in quadrature: the measured "
             "renders use other seeds, so their noise is independent of the reference's. Ratio = our RMSE / "
             "Mitsuba's at equal time (< 1: ours lower; **bold**: not lower). \"Front\": our configurations that no "
             "faster one of ours beats.", ""]
    text += costs_markdown(costs, results) + [""]
    for r in results:
        text += view_markdown(r)
    return "\n".join(text)


# --------------------------------------------------------------------- main


def main() -> int:
    """Check the peer, measure every view, write the section and PNGs."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="Cornell box and teapot at 160x120, under a minute; "
                        "prints the section, writes nothing in docs/")
    parser.add_argument("--no-write", action="store_true", help="print the section, write nothing in docs/")
    args = parser.parse_args()
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    try:
        llvm = peer.prepare_environment()
        version = peer.probe(VARIANT)
        peer.probe(RGB_VARIANT)
    except peer.PeerUnavailable as exc:
        print(f"bench_mitsuba: {exc}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    jitter = has_pixel_jitter()
    log(f"Mitsuba {version}, DRJIT_LIBLLVM_PATH={llvm}, pixel_jitter {'measured' if jitter else 'absent'}")
    chosen = views(args.quick, log)
    results = [measure_view(view, args.quick, jitter, log) for view in chosen]
    costs = fixed_costs(results[0], args.quick, log)
    materials = [material_check(v, args.quick, log) for v in chosen if v.name == "cornell-box"]
    info = dict(version=version, llvm=llvm, jitter=jitter)
    text = section(results, materials, costs, args, info, time.perf_counter() - start)
    print(text)
    if not (args.no_write or args.quick):
        for r in results:
            plot_view(r, DOCS / f"peer_mitsuba_{r['name']}.png")
            renders_sheet(r, DOCS / f"peer_mitsuba_renders_{r['name']}.png")
        write_section(HEADING, text, keep_from="### Findings")
    return 0


if __name__ == "__main__":
    sys.exit(main())
