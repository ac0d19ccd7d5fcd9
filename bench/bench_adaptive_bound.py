"""How many rays any per-pixel allocation could save at equal RMSE: the oracle bound.

An error target decides per pixel how many samples to take. Whatever the rule, at equal
image RMSE it can save at most what the best allocation saves, and with each pixel's
variance known in advance (an oracle) the best allocation is Neyman's: samples in
proportion to the pixel's standard deviation sigma_i. Against a fixed count reaching the
same RMSE it saves the factor

    mean(sigma^2) / mean(sigma)^2   (>= 1; 1 when every pixel has the same sigma)

(fixed count: N * mean(sigma^2) / E^2 samples; Neyman: N * mean(sigma)^2 / E^2). The
rule the renderer uses (stop each pixel at error E) spends what a fixed count spends.

Here sigma_i is measured, per output pixel, from ``SEEDS`` independent renders of
``SAMPLES`` AO samples (grey albedo 1, k = 1, the whole frame as one tile, 160x120): for
the ``cosine`` sampler (plain Monte Carlo) and ``sobol`` (Owen-scrambled QMC, whose
variance at a given count is what a target's passes reach). The bound is computed with
the per-pixel variances of the renders as the pixels' sigma_i^2; sampling noise in
those estimates makes mean(sigma^2)/mean(sigma)^2 slightly larger than the truth, so
the figure is an upper bound on the upper bound.

Writes the "Error targets: the allocation bound" section of docs/BENCHMARKS.md.

Usage: .venv/bin/python bench/bench_adaptive_bound.py [--no-write]
"""

import argparse
import datetime
import pathlib
import sys
from dataclasses import replace

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import bench_adaptive as adaptive_bench  # noqa: E402
from common import machine, write_section  # noqa: E402

SEEDS = 8
SAMPLES = ((("cosine", 16), ("sobol", 16), ("sobol", 64)))
SIZE = (160, 120)
GOAL = 1.5  # issue 10: fixed / target rays on Sibenik


def bound(view) -> list:
    """Rows (sampler, samples, RMSE of one render, zero-variance share, bound) for a view."""
    from rayfarm.kernels.settings import RenderSettings

    base = RenderSettings(width=SIZE[0], height=SIZE[1], supersampling=1, samples=1, sampler="cosine",
                          ao_radius=view.radius, albedo=1.0)
    rows = []
    for sampler, n in SAMPLES:
        images = [adaptive_bench.render_image(view, replace(base, sampler=sampler, samples=n, seed=100 + s))[0][..., 0]
                  for s in range(SEEDS)]
        var = np.stack(images).astype(np.float64).var(axis=0, ddof=1)
        sd = np.sqrt(var)
        rows.append((sampler, n, float(np.sqrt(var.mean())), float(np.mean(var == 0)),
                     float(var.mean() / sd.mean() ** 2)))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    lines = [f"Command: `.venv/bin/python bench/bench_adaptive_bound.py`, "
             f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}, PoCL CPU device.",
             "", "Any per-pixel allocation of AO samples (an error target's included) saves at most what Neyman's "
             "allocation with each pixel's standard deviation known in advance saves: samples in proportion to "
             "sigma_i. At equal image RMSE a fixed count spends N mean(sigma^2) / E^2 samples, Neyman "
             "N mean(sigma)^2 / E^2, so the bound is mean(sigma^2) / mean(sigma)^2. sigma_i: per-pixel variance of "
             f"{SEEDS} independent renders (seeds 100..{99 + SEEDS}) at the stated count, {SIZE[0]}x{SIZE[1]}, k = 1, "
             "grey albedo 1, the bench_adaptive views. The estimate's own noise only raises the figure, and the "
             "primary rays, one per pixel either way, are not counted, so the true bound is lower still. "
             "(With QMC the per-pixel convergence rates also differ, which the count-by-count figures show "
             "moves the bound little.)", "",
             "| view | sampler | samples | RMSE of one render | pixels with zero variance | bound: fixed / best rays |",
             "|---|---|---|---|---|---|"]
    bounds = {}
    for spec in adaptive_bench.view_specs(False):
        view = adaptive_bench.load_view(*spec)
        for sampler, n, rmse, zero, b in bound(view):
            bounds.setdefault(view.name, []).append(b)
            lines.append(f"| {view.name} | {sampler} | {n} | {rmse:.4f} | {zero:.1%} | {b:.2f}× |")
            print(lines[-1], flush=True)
    if "sibenik" in bounds:
        best = max(bounds["sibenik"])
        lines += ["", f"Goal (issue 10): >= {GOAL}x fewer rays on Sibenik at equal RMSE. The best any per-pixel "
                  f"allocation could give there is {best:.2f}x ({'below' if best < GOAL else 'at or above'} the goal): "
                  "Sibenik's interior has few pixels of zero or very low variance, so the sigma_i are too alike "
                  "for any allocation to save much."]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section("Error targets: the allocation bound", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
