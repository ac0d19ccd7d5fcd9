"""Rendering to an error target: the per-pixel passes, their error estimate and the stop rule.

With ``[render] target_error = E`` a tile is rendered in passes
(``render.render_tile`` launches the ``render_pass`` kernel; this module holds the
statistics, in float64 numpy). Pass ``p`` traces AO samples ``p·s .. (p+1)·s`` of
every subpixel's own sequence (``s = samples``) at the pixels still active: the
passes *continue* one sequence, so with the Owen-scrambled ``sobol`` sampler a
pixel's estimate after ``n`` passes is one well-stratified QMC estimate of ``n·s``
samples. (Independent passes, each its own small randomised lattice, fall back to
plain Monte Carlo's 1/sqrt(n) rate: measured 3-10x more rays for the same error.
Four independent replicates of the sequence, the textbook RQMC error estimate,
cost 1.3-1.5x more rays than one sequence. Both were tried first.) Only
*extensible* samplers (``sobol``, ``cosine``, ``uniform``) take a target.

After every ``BLOCKS`` passes a pixel's error is estimated from its passes split
into ``BLOCKS`` consecutive blocks (each the mean AO over the pixel's k×k subpixels
and the block's passes; a subpixel that misses counts 0, exactly):

    stderr = sqrt(s² / BLOCKS + (FLOOR / m)²)

with ``s²`` the sample variance of the block means and ``m`` the AO samples the
pixel has taken. Consecutive blocks of a nested-scrambled sequence are negatively
correlated, so ``s² / BLOCKS`` overstates the error of the whole prefix: a
conservative estimate for the price of some extra passes. The second term is the
resolution of ``m`` samples: a pixel whose samples all agree (all unoccluded, say)
has ``s = 0`` whether its occluded fraction is 0 or merely too small to have been
hit yet. A pixel stops when its standard error is at most ``STOP_FRACTION × E``, or
when its subpixels have ``max_samples`` samples. The constants were measured so
that the RMSE against an independent converged reference stays within E on the
Cornell box and Sibenik for E from 0.05 to 0.005, k = 1 and 2 (0.34-0.96 E;
tests/kernels/test_adaptive.py asserts <= 1.2 E).

The decision for a pixel depends only on that pixel's own passes, whose values
depend only on (scene, camera, settings, frame, pixel): tile and worker invariance
hold as for a fixed sample count.

The ``ring`` sampler is deterministic (every pass would trace the same directions),
so its error is a bias that passes cannot see; ``fibonacci``'s lattice and
``ring-jittered``'s cells are fixed by the sample count and cannot be continued.
The job spec refuses a target with any of them.
"""

import math

import numpy as np

BLOCKS = 4  # the error is checked every BLOCKS passes, from BLOCKS block means
STOP_FRACTION = 1.0
FLOOR = 0.5
PASS_SAMPLES = 4  # AO samples per subpixel per pass when a job sets only a target
ERROR_CHANNEL = 4  # a tile rendered to a target carries its pixels' error here (RGBA + 1)

# ``[render] quality``: each preset is an error target (AO units) met by the passes
# above, with the sobol sampler; explicit [render] keys override a preset's. The
# targets and their measured times are in docs/jobs.md ("Quality presets").
QUALITY_PRESETS = {
    "draft": {"target_error": 0.04, "sampler": "sobol", "samples": PASS_SAMPLES},
    "preview": {"target_error": 0.02, "sampler": "sobol", "samples": PASS_SAMPLES},
    "final": {"target_error": 0.01, "sampler": "sobol", "samples": PASS_SAMPLES},
}


def max_passes(samples_per_pass: int, max_samples: int) -> int:
    """Passes a pixel may take: whole rounds of BLOCKS passes up to ``max_samples``
    samples per subpixel, at least one round."""
    rounds = max(1, int(max_samples) // (max(1, int(samples_per_pass)) * BLOCKS))
    return rounds * BLOCKS


class PixelPasses:
    """The passes of one tile's output pixels: sums, the active set, the stop rule.

    ``h, w`` output pixels at supersampling ``k``; ``target`` is E; ``limit`` the
    passes a pixel may take (whole rounds); ``samples`` AO samples per subpixel per pass.
    Pass values are kept per pass (``limit`` floats per pixel) for the block means.
    """

    def __init__(self, h: int, w: int, k: int, target: float, limit: int, samples: int):
        self.h, self.w, self.k = int(h), int(w), int(k)
        self.target = float(target)
        self.limit = int(limit)
        self.pixel_samples = int(samples) * self.k * self.k  # per pixel per pass
        self.rgb_sum = np.zeros((self.h * self.k, self.w * self.k, 3))  # per subpixel, float64
        self.values = np.zeros((self.h, self.w, self.limit))  # each pass's pixel value
        self.n = np.zeros((self.h, self.w), dtype=np.int64)  # passes taken
        self.active = np.ones((self.h, self.w), dtype=bool)

    def subpixel_mask(self, pixels=None) -> np.ndarray:
        """A per-pixel array (default: the active mask) spread over each k×k block."""
        pixels = self.active if pixels is None else pixels
        return np.repeat(np.repeat(pixels, self.k, axis=0), self.k, axis=1)

    def add(self, pass_index: int, out: np.ndarray) -> None:
        """Take pass ``pass_index``'s ``(h·k, w·k, 4)`` output (RGB, AO in w) for the
        active pixels; every BLOCKS passes, retire the pixels that are done."""
        a = self.active
        values = np.asarray(out[..., 3], dtype=np.float64).reshape(self.h, self.k, self.w, self.k).mean(axis=(1, 3))
        self.values[a, pass_index] = values[a]
        self.n[a] += 1
        sub = self.subpixel_mask(a)
        self.rgb_sum[sub] += out[..., :3][sub]
        if (pass_index + 1) % BLOCKS == 0:
            self.active = a & ~self.done()

    def stderr(self) -> np.ndarray:
        """Each pixel's standard error estimate (module doc); inf before BLOCKS passes."""
        err = np.full((self.h, self.w), np.inf)
        for n in np.unique(self.n):
            if n < BLOCKS:
                continue
            at = self.n == n
            blocks = self.values[at, : n - n % BLOCKS].reshape(-1, BLOCKS, n // BLOCKS).mean(axis=-1)
            var = np.var(blocks, axis=-1, ddof=1)
            m = n * self.pixel_samples
            err[at] = np.sqrt(var / BLOCKS + (FLOOR / m) ** 2)
        return err

    def done(self) -> np.ndarray:
        """Pixels that may stop: a small enough error, or the cap."""
        return (self.stderr() <= STOP_FRACTION * self.target) | (self.n >= self.limit)

    def image(self) -> np.ndarray:
        """float32 ``(h·k, w·k, 5)``: each subpixel's mean RGB over its pixel's passes,
        alpha 1, and the pixel's standard error in channel ERROR_CHANNEL (the same in
        all its subpixels, so the box filter keeps it)."""
        out = np.empty((self.h * self.k, self.w * self.k, 5), dtype=np.float32)
        out[..., :3] = self.rgb_sum / self.subpixel_mask(self.n)[..., None]
        out[..., 3] = 1.0
        out[..., ERROR_CHANNEL] = self.subpixel_mask(self.stderr())
        return out


def error_summary(stderr: np.ndarray) -> dict:
    """A frame's achieved error estimate over all its pixels (background pixels count
    with their exact 0): RMS (the predicted RMSE of the frame), mean and p95."""
    e = np.asarray(stderr, dtype=np.float64).ravel()
    if e.size == 0:
        return {"error_rms": 0.0, "error_mean": 0.0, "error_p95": 0.0}
    return {
        "error_rms": float(math.sqrt(np.mean(e * e))),
        "error_mean": float(np.mean(e)),
        "error_p95": float(np.percentile(e, 95)),
    }
