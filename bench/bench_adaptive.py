"""Error targets: rays and seconds a target saves (or costs) against a fixed sample count
reaching the same error.

For the bundled Cornell box and (when ../shared holds them) the standard Sibenik and
Conference views (``scenes/cameras.toml``), at 160×120 output pixels, k in ``KS``,
grey albedo 1 (so a pixel is its AO value), the whole frame as one tile
(``render.render_tile`` then ``box_downsample``):

* reference per scene and k: the mean of two ``fibonacci`` renders of
  ``REF_RAYS_PER_PIXEL`` AO directions per output pixel with seeds ``REF_SEEDS``
  (used by nothing else here); its own RMS standard error is the RMS of (a - b)/2;
* target renders: ``target_error = E`` for E in ``ERRORS`` (``sobol``,
  ``PASS_SAMPLES`` AO samples per subpixel per pass, ``max_samples`` ``MAX_SAMPLES``):
  rays, seconds, measured RMSE and p99 |error| against the reference, RMSE / E, the
  renderer's own error estimate (RMS of channel 4) and the mean passes per pixel;
* fixed-count sweeps, ``sobol`` and ``fibonacci``, ``SWEEP_COUNTS`` samples per
  subpixel (up to ``SWEEP_MAX_PER_PIXEL`` AO directions per output pixel, so a sweep
  never outspends the reference), stopping at the first count whose RMSE and p99 are
  both at or below every target render's (larger counts bracket nothing): rays,
  seconds, RMSE, p99;
* equal-error cost: log-log interpolation along each sweep of the rays (and seconds)
  a fixed count needs to reach the target render's measured RMSE, and its measured
  p99 |error|; the ratio fixed / target (> 1: the target saves) for both samplers;
* PNG docs/adaptive_errors_<scene>.png (Sibenik, or the Cornell box without
  ../shared; E = ``MAP_ERROR``, k = 1): the reference, |error| × ``ERROR_GAIN`` of
  the target render and of the fixed sobol render nearest its RMSE, and the target's
  error estimate (channel 4) × ``ERROR_GAIN``.

Rays (primary + AO, from TileStats) are exact and deterministic: the main figure.
Seconds are best of 2 (of 3 for renders under 1 s), the repeats interleaved over all
renders of a scene and k, after a warm-up render of each kernel and the measuring render
of each configuration (untimed: a target render's first run at a size also pays for
PoCL's kernel variants for its shrinking work sizes; listed as "first s").

Writes the "Error targets" section of docs/BENCHMARKS.md.

Usage: .venv/bin/python bench/bench_adaptive.py [--quick] [--no-write]
(``--quick``: 64×48, Cornell box only, about a minute; prints the section, writes nothing.)
"""

import argparse
import datetime
import math
import os
import pathlib
import sys
import time
import tomllib
from dataclasses import dataclass, field, replace

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from common import DOCS, machine, write_section  # noqa: E402

SHARED = pathlib.Path(os.environ.get("RAYFARM_SHARED", REPO.parent / "shared"))
SIZE, QUICK_SIZE = (160, 120), (64, 48)
KS = (1, 2)
ERRORS = (0.05, 0.02, 0.01)
PASS_SAMPLES = 4  # AO samples per subpixel per pass of a target render
MAX_SAMPLES = 4096  # a target render's cap, AO samples per subpixel
REF_RAYS_PER_PIXEL = 2048  # AO directions per output pixel in each of the two reference renders
REF_SEEDS = (9001, 9002)
SEED = 7  # every measured render
SWEEP_SAMPLERS = ("sobol", "fibonacci")
SWEEP_COUNTS = tuple(2**i for i in range(11))  # 1 .. 1024 samples per subpixel
SWEEP_MAX_PER_PIXEL = 1024  # AO directions per output pixel: samples · k² at most this
FAST_SECONDS = 1.0  # renders faster than this get a third timing
MAP_ERROR, MAP_K = 0.02, 1
ERROR_GAIN = 8.0
GOAL = 1.5  # the goal: fixed / target rays on Sibenik
SECTION = "Error targets"


# ------------------------------------------------------------------ scenes


@dataclass
class View:
    """A scene on the default device, its camera and AO radius."""

    name: str
    scene: object  # render.SceneBuffers
    camera: object
    radius: float
    triangles: int


def view_specs(quick: bool) -> list:
    """(name, mesh path, Camera, ao_radius) of each measured view; prints why a view is skipped."""
    from rayfarm.scene.camera import Camera

    specs = [("cornell-box", REPO / "examples/cornell-box/CornellBox-Original.obj",
              Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0), 0.5)]
    if quick:
        return specs
    cameras = SHARED / "scenes" / "cameras.toml"
    if not cameras.exists():
        print(f"skipping sibenik and conference: {cameras} not found", flush=True)
        return specs
    entries = tomllib.loads(cameras.read_text())
    for name in ("sibenik", "conference"):
        e = entries[name]
        camera = Camera(tuple(e["position"]), tuple(e["look_at"]), tuple(e["up"]), float(e["fov"]))
        specs.append((name, SHARED / e["mesh"], camera, float(e["ao_radius"])))
    return specs


def load_view(name, path, camera, radius) -> View:
    """The mesh at ``path`` with a sweep-SAH BVH, uploaded to the default device."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels import render
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(path)
    scene = render.upload_scene(None, mesh, build_bvh(mesh.triangles, "sweep"))
    return View(name, scene, camera, radius, len(mesh))


# ------------------------------------------------------------------ renders


@dataclass(frozen=True)
class Config:
    """One measured render: a fixed count (``error`` 0) or a target (``error`` E)."""

    sampler: str
    samples: int  # per subpixel; per pass with a target
    error: float = 0.0

    @property
    def label(self) -> str:
        """Short name for the log."""
        return f"target E={self.error:g}" if self.error else f"{self.sampler} n={self.samples}"


def settings_for(base, config: Config, seed: int = SEED):
    """``base`` RenderSettings with the config's sampler, samples, target and the seed."""
    s = replace(base, sampler=config.sampler, samples=config.samples, seed=seed)
    if config.error:
        s = replace(s, target_error=config.error, max_samples=MAX_SAMPLES)
    return s


def render_image(view: View, settings):
    """The whole frame as one tile, box-downsampled: float32 (H, W, C) and TileStats."""
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels import render
    from rayfarm.kernels.settings import Tile

    rgba, stats = render.render_tile(view.scene, view.camera, settings, Tile(0, 0, settings.width, settings.height))
    return box_downsample(rgba, settings.supersampling), stats


def warm_up(view: View, base) -> None:
    """Build every kernel the measured renders use (a fixed render per sampler, one target)."""
    small = replace(base, width=8, height=8)
    for sampler in SWEEP_SAMPLERS:
        render_image(view, settings_for(small, Config(sampler, 1)))
    render_image(view, settings_for(small, Config("sobol", PASS_SAMPLES, ERRORS[0])))


@dataclass
class Reference:
    """The mean of two fixed fibonacci renders and its own RMS standard error."""

    ao: np.ndarray  # (H, W) float64
    stderr: float
    per_subpixel: int
    seconds: float


def render_reference(view: View, base) -> Reference:
    """REF_RAYS_PER_PIXEL fibonacci directions per pixel, once per seed in REF_SEEDS."""
    k = base.supersampling
    n = REF_RAYS_PER_PIXEL // (k * k)
    start = time.perf_counter()
    a, b = (render_image(view, settings_for(base, Config("fibonacci", n), seed))[0][..., 0].astype(np.float64)
            for seed in REF_SEEDS)
    stderr = float(np.sqrt(np.mean(((a - b) / 2) ** 2)))
    return Reference((a + b) / 2, stderr, n, time.perf_counter() - start)


def image_errors(ao: np.ndarray, ref: Reference) -> dict:
    """RMSE and 99th percentile |error| of an AO image against the reference, over every pixel."""
    err = np.abs(ao.astype(np.float64) - ref.ao)
    return dict(rmse=float(np.sqrt(np.mean(err**2))), p99=float(np.percentile(err, 99)))


def target_configs() -> list:
    """The target renders, largest E first."""
    return [Config("sobol", PASS_SAMPLES, e) for e in ERRORS]


def sweep_counts(k: int) -> list:
    """A sweep's samples per subpixel: SWEEP_COUNTS up to SWEEP_MAX_PER_PIXEL directions per pixel."""
    return [n for n in SWEEP_COUNTS if n * k * k <= SWEEP_MAX_PER_PIXEL]


@dataclass
class Measured:
    """What one configuration measured: rays, best seconds, errors, and target extras."""

    config: Config
    rays: int
    first: float  # seconds of the measuring render (cold for a target)
    seconds: list = field(default_factory=list)  # the timed repeats
    rmse: float = 0.0
    p99: float = 0.0
    estimate: float = None  # RMS of the target render's error channel
    passes: float = None
    at_floor: float = None  # share of pixels whose estimate is the 0.5/m floor
    z99: float = None  # p99 of |error| / estimate

    @property
    def best(self) -> float:
        """Best of the timed repeats."""
        return min(self.seconds)


def at_floor(estimate: np.ndarray, k: int, tolerance: float = 0.005) -> np.ndarray:
    """Pixels whose error estimate is (within ``tolerance``) the floor FLOOR / m of a whole
    number of rounds (m = rounds · BLOCKS · PASS_SAMPLES · k² samples): the floor, not the
    variance of their passes, stopped them. (A larger m whose variance term makes up the
    difference exactly is possible, but lands within the tolerance only by chance.)"""
    from rayfarm.kernels import adaptive

    per_round = adaptive.BLOCKS * PASS_SAMPLES * k * k
    rounds = np.maximum(1, np.ceil(adaptive.FLOOR / (per_round * np.maximum(estimate, 1e-12)) - 1e-9))
    floor = adaptive.FLOOR / (rounds * per_round)
    return np.abs(estimate / floor - 1) <= tolerance


def measure_once(view, base, config, ref) -> tuple:
    """First render of a config: Measured (errors, rays, one time) and its AO image."""
    from rayfarm.kernels.adaptive import ERROR_CHANNEL

    image, stats = render_image(view, settings_for(base, config))
    m = Measured(config, stats.rays, stats.seconds, **image_errors(image[..., 0], ref))
    if config.error:
        estimate = image[..., ERROR_CHANNEL].astype(np.float64)
        m.estimate = float(np.sqrt(np.mean(estimate**2)))
        m.passes = stats.passes_mean
        m.at_floor = float(np.mean(at_floor(estimate, base.supersampling)))
        m.z99 = float(np.percentile(np.abs(image[..., 0] - ref.ao) / np.maximum(estimate, 1e-12), 99))
    return m, image


def retime(view, base, measured: dict, log) -> None:
    """The interleaved timing repeats: two rounds of every config, a third of fast ones."""
    for round_ in (1, 2, 3):
        for config, m in measured.items():
            if round_ == 3 and m.best >= FAST_SECONDS:
                continue
            _, stats = render_image(view, settings_for(base, config))
            if stats.rays != m.rays:
                raise RuntimeError(f"{view.name} {config.label}: rays {stats.rays} != {m.rays} (not deterministic)")
            m.seconds.append(stats.seconds)
        log(f"  {view.name}: timing round {round_} done")


def measure_k(view: View, size, k: int, keep_images: bool, log) -> dict:
    """Reference, targets and sweeps of one view at one k: a result dict."""
    from rayfarm.kernels.settings import RenderSettings

    base = RenderSettings(width=size[0], height=size[1], supersampling=k, samples=1, ao_radius=view.radius,
                          albedo=1.0)
    warm_up(view, base)
    ref = render_reference(view, base)
    log(f"{view.name} k={k}: reference {ref.per_subpixel} x 2 per subpixel, {ref.seconds:.1f} s, "
        f"RMS standard error {ref.stderr:.5f}")
    measured, images = {}, {}

    def run(config):
        m, image = measure_once(view, base, config, ref)
        measured[config] = m
        if keep_images and (config.error == MAP_ERROR or (config.sampler == "sobol" and not config.error)):
            images[config] = image
        log(f"  {config.label}: {m.rays:,} rays, {m.first:.2f} s, rmse {m.rmse:.5f}, p99 {m.p99:.4f}"
            + (f", estimate {m.estimate:.5f}, passes {m.passes:.1f}" if config.error else ""))
        return m

    goal = [run(config) for config in target_configs()]
    least_rmse, least_p99 = min(m.rmse for m in goal), min(m.p99 for m in goal)
    for sampler in SWEEP_SAMPLERS:
        for n in sweep_counts(k):
            m = run(Config(sampler, n))
            if m.rmse <= least_rmse and m.p99 <= least_p99:  # every target is bracketed: stop
                break
    retime(view, base, measured, log)
    return dict(view=view.name, k=k, size=size, radius=view.radius, ref=ref, measured=measured, images=images)


# ------------------------------------------------------------ equal error


def sweep(result, sampler: str) -> list:
    """The fixed-count rows of one sampler, fewest samples first."""
    rows = [m for c, m in result["measured"].items() if not c.error and c.sampler == sampler]
    return sorted(rows, key=lambda m: m.config.samples)


def targets(result) -> list:
    """The target rows, largest E first."""
    return sorted((m for c, m in result["measured"].items() if c.error), key=lambda m: -m.config.error)


def fixed_cost(rows: list, key: str, value: float):
    """(rays, seconds, mark) a fixed count needs for error ``key`` (rmse or p99) = ``value``.

    Log-log interpolation between the first two consecutive sweep points whose errors
    bracket ``value``. ``mark`` is "" inside the sweep, "≤" when even the smallest count
    is at least that good (its cost is an upper bound), and the cost is None when no
    count in the sweep gets there.
    """
    errs = [getattr(m, key) for m in rows]
    if value >= errs[0]:
        return rows[0].rays, rows[0].best, "≤"
    for lo, hi in zip(rows, rows[1:]):
        e0, e1 = getattr(lo, key), getattr(hi, key)
        if e0 >= value >= e1 and e0 > e1 > 0:
            t = math.log(value / e0) / math.log(e1 / e0)
            rays = math.exp(math.log(lo.rays) + t * math.log(hi.rays / lo.rays))
            seconds = math.exp(math.log(lo.best) + t * math.log(hi.best / lo.best))
            return rays, seconds, ""
    return None, None, ">"


def ratios(result, target: Measured) -> dict:
    """{(sampler, key): (rays ratio, seconds ratio, mark)}: fixed / target at equal ``key`` error."""
    out = {}
    for sampler in SWEEP_SAMPLERS:
        for key in ("rmse", "p99"):
            rays, seconds, mark = fixed_cost(sweep(result, sampler), key, getattr(target, key))
            if rays is None:
                out[sampler, key] = (None, None, mark)
            else:
                out[sampler, key] = (rays / target.rays, seconds / target.best, mark)
    return out


def nearest_fixed(result, sampler: str, rmse: float) -> Measured:
    """The measured fixed count whose RMSE is nearest ``rmse`` (in log)."""
    return min(sweep(result, sampler), key=lambda m: abs(math.log(m.rmse / rmse)))


# ----------------------------------------------------------------- drawing


def error_map_sheet(result, path) -> None:
    """Reference, |target - ref| and |nearest fixed sobol - ref| × ERROR_GAIN, and the
    target's own error estimate × ERROR_GAIN, side by side (×2 nearest), labelled."""
    from rayfarm.kernels.adaptive import ERROR_CHANNEL
    from rayfarm.tradeoff.plot import draw_text, write_png

    ref = result["ref"].ao
    target_config = next(c for c in result["images"] if c.error == MAP_ERROR)
    target = result["images"][target_config]
    fixed = nearest_fixed(result, "sobol", result["measured"][target_config].rmse)
    fixed_image = result["images"][fixed.config][..., 0]
    panels = [("reference", ref),
              (f"target e={MAP_ERROR:g} err x{ERROR_GAIN:g}", np.abs(target[..., 0] - ref) * ERROR_GAIN),
              (f"sobol n={fixed.config.samples} err x{ERROR_GAIN:g}", np.abs(fixed_image - ref) * ERROR_GAIN),
              (f"target estimate x{ERROR_GAIN:g}", target[..., ERROR_CHANNEL] * ERROR_GAIN)]
    scale, pad, label = 2, 6, 16
    h, w = ref.shape[0] * scale, ref.shape[1] * scale
    sheet = np.full((h + label + pad, len(panels) * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i, (title, img) in enumerate(panels):
        x = pad + i * (w + pad)
        big = np.kron(np.clip(img, 0, 1), np.ones((scale, scale)))
        sheet[label:label + h, x:x + w] = (big * 255 + 0.5).astype(np.uint8)[..., None]
        draw_text(sheet[:, x:x + w], 0, 3, title, scale=2)
    write_png(sheet, path)


def map_result(results):
    """The result the PNG is drawn from: Sibenik at MAP_K, else the Cornell box."""
    by_name = {(r["view"], r["k"]): r for r in results}
    return by_name.get(("sibenik", MAP_K)) or by_name.get(("cornell-box", MAP_K))


# ---------------------------------------------------------------- markdown


def _ratio(value, mark) -> str:
    """A ratio cell: '1.23', '≤0.40' (upper bound), or '—' beyond the sweep."""
    return "—" if value is None else f"{mark}{value:.2f}"


def target_table(results) -> list:
    """One row per scene × k × E: the target render's rays, seconds, errors, estimate, passes."""
    lines = ["| scene | k | E | rays | rays/px | s | first s | RMSE | RMSE/E | p99 \\|err\\| | estimate (RMS) | passes"
             " | at floor | p99 \\|err\\|/est |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        px = r["size"][0] * r["size"][1]
        for m in targets(r):
            e = m.config.error
            lines.append(f"| {r['view']} | {r['k']} | {e:g} | {m.rays:,} | {m.rays / px:.0f}"
                         f" | {m.best:.2f} | {m.first:.2f}"
                         f" | {m.rmse:.4f} | {m.rmse / e:.2f} | {m.p99:.4f} | {m.estimate:.4f} | {m.passes:.1f}"
                         f" | {100 * m.at_floor:.0f} % | {m.z99:.2f} |")
    return lines


def ratio_table(results) -> list:
    """One row per scene × k × E: fixed / target rays and seconds at equal RMSE and equal p99."""
    head = [f"{what} {s}" for what in ("rays = RMSE", "rays = p99", "s = RMSE", "s = p99") for s in SWEEP_SAMPLERS]
    lines = ["| scene | k | E | " + " | ".join(head) + " |", "|---|---|---|" + "---|" * len(head)]
    for r in results:
        for m in targets(r):
            q = ratios(r, m)
            cells = [_ratio(q[s, key][0], q[s, key][2]) for key in ("rmse", "p99") for s in SWEEP_SAMPLERS]
            cells += [_ratio(q[s, key][1], q[s, key][2]) for key in ("rmse", "p99") for s in SWEEP_SAMPLERS]
            lines.append(f"| {r['view']} | {r['k']} | {m.config.error:g} | " + " | ".join(cells) + " |")
    return lines


def reference_table(results) -> list:
    """One row per scene × k: the reference's samples, seconds and RMS standard error."""
    lines = ["| scene | k | fibonacci per subpixel × seeds | AO dirs per pixel | seconds | RMS standard error |",
             "|---|---|---|---|---|---|"]
    for r in results:
        ref = r["ref"]
        lines.append(f"| {r['view']} | {r['k']} | {ref.per_subpixel} × {len(REF_SEEDS)} | {2 * REF_RAYS_PER_PIXEL}"
                     f" | {ref.seconds:.1f} | {ref.stderr:.5f} |")
    return lines


def sweep_table(result) -> list:
    """The fixed-count sweeps of one scene × k, sobol and fibonacci side by side."""
    k = result["k"]
    lines = [f"{result['view']}, k={k}:", "",
             "| samples/subpixel | AO dirs/px | rays | sobol s | sobol RMSE | sobol p99 | fibonacci s"
             " | fibonacci RMSE | fibonacci p99 |",
             "|---|---|---|---|---|---|---|---|---|"]
    rows = {s: {m.config.samples: m for m in sweep(result, s)} for s in SWEEP_SAMPLERS}
    for n in sorted(set(rows["sobol"]) | set(rows["fibonacci"])):
        cells = []
        for s in SWEEP_SAMPLERS:
            m = rows[s].get(n)
            cells += [f"{m.best:.2f}", f"{m.rmse:.4f}", f"{m.p99:.4f}"] if m else ["", "", ""]
        rays = sorted({f"{rows[s][n].rays:,}" for s in SWEEP_SAMPLERS if n in rows[s]})
        lines.append(f"| {n} | {n * k * k} | {' / '.join(rays)} | " + " | ".join(cells) + " |")
    return lines + [""]


def ratio_range(results, view: str, sampler: str, key: str):
    """(min, max) of the fixed / target rays ratios of one view, or None without numbers."""
    values = [ratios(r, m)[sampler, key][0] for r in results if r["view"] == view for m in targets(r)]
    values = [v for v in values if v is not None]
    return (min(values), max(values)) if values else None


def findings(results) -> str:
    """The findings paragraph, from the numbers: per view the ratio ranges, then the goal."""
    lines = ["### Findings", ""]
    views = list(dict.fromkeys(r["view"] for r in results))
    for view in views:
        parts = []
        for key, what in (("rmse", "equal RMSE"), ("p99", "equal p99 |error|")):
            spans = []
            for s in SWEEP_SAMPLERS:
                span = ratio_range(results, view, s, key)
                spans.append(f"{span[0]:.2f}–{span[1]:.2f} vs {s}" if span else f"— vs {s}")
            parts.append(f"at {what} {', '.join(spans)}")
        seconds = [ratios(r, m)[s, "rmse"][1] for r in results if r["view"] == view for m in targets(r)
                   for s in SWEEP_SAMPLERS]
        seconds = [v for v in seconds if v is not None]
        secs = f" Fixed / target seconds at equal RMSE: {min(seconds):.2f}–{max(seconds):.2f}." if seconds else ""
        lines.append(f"- **{view}**: fixed / target rays {'; '.join(parts)}.{secs}")
    lines.append("")
    lines.append(goal_text(results))
    return "\n".join(lines)


def goal_text(results) -> str:
    """Whether the issue's goal (≥ GOAL× fewer rays on Sibenik, at equal RMSE) is met, with the numbers."""
    spans = {s: ratio_range(results, "sibenik", s, "rmse") for s in SWEEP_SAMPLERS}
    if not any(spans.values()):
        return f"Goal (≥ {GOAL:g}× fewer rays on Sibenik): not measured (no Sibenik)."
    best = max(span[1] for span in spans.values() if span)
    worst = min(span[0] for span in spans.values() if span)
    p99 = [ratio_range(results, "sibenik", s, "p99") for s in SWEEP_SAMPLERS]
    p99_best = max((span[1] for span in p99 if span), default=None)
    verdict = "**met**" if worst >= GOAL else ("**met only in part**" if best >= GOAL else "**not met**")
    text = (f"Goal (≥ {GOAL:g}× fewer rays on Sibenik at equal RMSE): {verdict}. The fixed / target ray ratio "
            f"at equal RMSE is {worst:.2f}–{best:.2f} over k, E and both fixed samplers")
    if best < 1:
        text += (f"; below 1 everywhere, i.e. the target traces {1 / best:.2f}–{1 / worst:.2f}× *more* rays than "
                 f"a fixed count of the same RMSE")
    elif worst < 1:
        text += "; below 1 means the target traces more rays than a fixed count of the same RMSE"
    text += "."
    if p99_best is not None:
        text += f" At equal p99 |error| the best ratio is {p99_best:.2f}."
    return text


EXPLANATION = """\
Why a target does not save rays at equal RMSE: stopping each pixel at an equal error is
RMSE-neutral for Monte Carlo. A pixel of variance σᵢ² reaches standard error E after
σᵢ²/E² samples, so the frame spends Σσᵢ²/E² samples for RMSE E; a fixed count n spends
N·n samples for RMSE² = Σσᵢ²/(N·n), i.e. the same Σσᵢ²/E² samples for the same RMSE.
Moving samples from smooth pixels to noisy ones is meant to make the error uniform; it does
not lower the mean squared error per sample. Savings can only come from (a) pixels whose variance is
zero or tiny (open sky within the radius, fully enclosed creases), which a target retires
after one round while a fixed count keeps spending on them, and (b) QMC rates that differ
across pixels (Owen-scrambled Sobol converges faster than 1/√n on smooth pixels, so where
the rate is better a fixed count is already cheaper than the Monte Carlo count). Against
that, the target pays for its stop rule: a pixel takes at least one round of 4 passes
(16 samples per subpixel at 4 per pass), the 0.5/m floor keeps zero-variance pixels going
until m ≥ 0.5/E, and a pixel stops only at whole rounds, at an estimate ≤ E, so the frame
lands below its target ({overshoot}). Fixed fibonacci (a lattice fixed by its count) cannot be continued, so
it cannot take a target at all; where it needs fewer rays than fixed sobol for the same
error (lower ratios against it), that is the sampler, not the target. Seconds fare worse
than rays: a tile runs as many passes as its slowest pixel (up to max_samples / 4), each an
upload of the active list, an AO launch and a readback, so the late passes over a few noisy
pixels cost launches rather than rays."""


def explanation(results) -> str:
    """EXPLANATION with the measured overshoot (RMSE / E) and the estimate's bias (RMSE / estimate)."""
    rows = [m for r in results for m in targets(r)]
    over = [m.rmse / m.config.error for m in rows]
    bias = [m.rmse / m.estimate for m in rows]
    overshoot = (f"RMSE / E {min(over):.2f}–{max(over):.2f}; measured RMSE / RMS estimate "
                 f"{min(bias):.2f}–{max(bias):.2f}, above 1 where the estimate understates the error")
    return EXPLANATION.format(overshoot=overshoot)


def median(values) -> float:
    """The median of the values that are not None (nan without any)."""
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else float("nan")


def p99_text(results) -> str:
    """Whether the target helps at equal p99 |error| (uniform error) more than at equal RMSE, and why."""
    rows = [(r, m) for r in results for m in targets(r)]
    at = {key: median(ratios(r, m)["sobol", key][0] for r, m in rows) for key in ("rmse", "p99")}
    floor = [m.at_floor for _, m in rows]
    z99 = [m.z99 for _, m in rows]
    text = (f"Equal p99 |error| asks whether the target's error is more uniform (the worst 1 % of pixels, "
            f"the visible noisy patches): over all scenes, k and E the median fixed sobol / target ray ratio "
            f"is {at['p99']:.2f} at equal p99 against {at['rmse']:.2f} at equal RMSE. ")
    if at["p99"] > at["rmse"]:
        text += ("The target does better on the tail than on the mean: its error is more uniform across the "
                 "frame than a fixed count's, which must raise every pixel to what the hardest ones need.")
    else:
        text += ("The target does *not* do better on the tail: its errors are no more uniform than a fixed "
                 "count's.")
    text += (f" What limits it (measured): the estimate is the 0.5/m floor for {100 * min(floor):.0f}–"
             f"{100 * max(floor):.0f} % of the pixels")
    if median(floor) >= 0.5:
        text += (" (for most pixels the floor, not their variance, decides when they stop, so they take the same "
                 "whole rounds whatever their noise)")
    text += (f", and the 4-block variance (3 degrees of freedom) is itself noisy, so pixels whose blocks "
             f"happen to agree stop early: p99 of |error| / estimate is {min(z99):.2f}–{max(z99):.2f}, against "
             f"about 2.6 for a right standard error.")
    return text


def section(results, args, total_seconds) -> str:
    """The whole "Error targets" section body."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = ".venv/bin/python bench/bench_adaptive.py" + (" --quick" if args.quick else "")
    w, h = results[0]["size"]
    map_r = map_result(results)
    intro = f"""Command: `{command}` — {now}, {machine()}, whole run {total_seconds:.0f} s.

Rays saved (or spent) by `target_error = E` (sobol, {PASS_SAMPLES} samples per subpixel per pass,
`max_samples` {MAX_SAMPLES}) against a fixed sample count reaching the same measured error.
{w}×{h} output pixels, k = {' and '.join(map(str, KS))}, grey albedo 1 (pixel value = AO), the whole
frame as one tile (`render.render_tile`, then `box_downsample`), seed {SEED}. Errors are over
every pixel against a **fibonacci reference** per scene and k: the mean of two renders of
{REF_RAYS_PER_PIXEL} AO directions per pixel (seeds {REF_SEEDS[0]} and {REF_SEEDS[1]}, used
nowhere else), whose own RMS standard error ((a − b)/2) is listed; it adds about equally to every
measured RMSE, so equal measured RMSE is equal true RMSE. **Rays** (primary + AO, exact and
deterministic) are the main figure; seconds are best of 2 (3 under {FAST_SECONDS:g} s),
interleaved over all renders of a scene and k, each after an untimed first render (for a target
"first s": it also compiles PoCL's kernel variants for the shrinking work sizes of its passes),
on a 2-core machine shared with other work.

Fixed sweeps: sobol and fibonacci at {', '.join(map(str, SWEEP_COUNTS))} samples per subpixel, up to
{SWEEP_MAX_PER_PIXEL} AO directions per pixel, each stopping at the first count at least as good as
every target render on both RMSE and p99 (tables at the end). The fixed cost at the target's error is log-log
interpolated between the two sweep points that bracket it; ratio = fixed / target (> 1: the target
saves). "≤" marks an upper bound (the smallest count is already that good), "—" an error the sweep
does not reach. Estimate = RMS of the renderer's own per-pixel error estimate (channel 4);
passes = mean passes per pixel; at floor = share of pixels whose estimate is the floor 0.5/m of
a whole number of rounds (within 0.5 %: the floor, not their variance, stopped them);
p99 |err|/est = 99th percentile of |error| / estimate over the pixels (about 2.6 if the estimate
were a right standard error and the errors Gaussian; the reference's own noise adds a little).
"""
    parts = [intro, "References:", ""] + reference_table(results)
    parts += ["", "Target renders:", ""] + target_table(results)
    parts += ["", "Fixed / target at equal error (rays, then seconds):", ""] + ratio_table(results)
    parts += ["", findings(results), "", explanation(results), "", p99_text(results), ""]
    if map_r:
        parts += [f"![{map_r['view']} error maps](adaptive_errors_{map_r['view']}.png)", "",
                  f"{map_r['view']}, k={map_r['k']}, E = {MAP_ERROR:g}: the reference; |error| × {ERROR_GAIN:g} "
                  "(white = an AO error of "
                  f"{1 / ERROR_GAIN:g} or more) of the target render and of the fixed sobol render nearest its "
                  f"RMSE; the target's own per-pixel error estimate × {ERROR_GAIN:g}.", ""]
    parts += ["Fixed-count sweeps:", ""]
    for r in results:
        parts += sweep_table(r)
    return "\n".join(parts)


# -------------------------------------------------------------------- main


def main() -> int:
    """Measure every view at every k, write the PNG and the BENCHMARKS.md section."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="64x48, Cornell box only: a fast check of the path (prints, writes nothing in docs/)")
    parser.add_argument("--no-write", action="store_true", help="print the section, write nothing in docs/")
    args = parser.parse_args()
    size = QUICK_SIZE if args.quick else SIZE
    start = time.perf_counter()
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    results = []
    for spec in view_specs(args.quick):
        view = load_view(*spec)
        log(f"{view.name}: {view.triangles:,} triangles")
        results += [measure_k(view, size, k, keep_images=(k == MAP_K), log=log) for k in KS]
    text = section(results, args, time.perf_counter() - start)
    print(text)
    if not (args.no_write or args.quick):  # a quick check must not replace the measured tables
        map_r = map_result(results)
        if map_r:
            error_map_sheet(map_r, DOCS / f"adaptive_errors_{map_r['view']}.png")
        write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
