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
    Pixels are kept flat (``py * w + px``) and subpixels flat in the tile
    (``j * w·k + i``, the kernels' order). Only the active pixels are traced and
    updated, so a pass costs what its active pixels cost; they all have taken the
    same number of passes (every pixel starts at pass 0 and is traced each pass until
    it retires), which is why one check every BLOCKS passes serves them all.
    """

    def __init__(self, h: int, w: int, k: int, target: float, limit: int, samples: int):
        self.h, self.w, self.k = int(h), int(w), int(k)
        self.target = float(target)
        self.limit = int(limit)
        self.pixel_samples = int(samples) * self.k * self.k  # per pixel per pass
        pixels = self.h * self.w
        self.rgb_sum = np.zeros((pixels * self.k * self.k, 3))  # per subpixel, float64
        self.ao_sum = np.zeros(pixels * self.k * self.k)  # per subpixel: the ao pass
        self.alpha_sum = np.zeros(pixels * self.k * self.k)  # per subpixel: coverage
        self.cum = np.zeros((pixels, self.limit + 1))  # prefix sums of each pixel's pass values
        self.n = np.zeros(pixels, dtype=np.int64)  # passes taken
        self.err = np.full(pixels, np.inf)  # the latest error estimate
        self.active = np.arange(pixels)  # pixels still rendering
        py, px = np.divmod(np.arange(pixels), self.w)
        sy, sx = (a.ravel() for a in np.mgrid[0 : self.k, 0 : self.k])
        # each pixel's k*k subpixels, pixel-major: the order of every pass's items
        self.subpixels_of = ((py[:, None] * self.k + sy) * (self.w * self.k) + px[:, None] * self.k + sx).astype(
            np.uint32)

    def items(self) -> np.ndarray:
        """uint32 subpixel indices of the active pixels, pixel-major (the kernels' items)."""
        return np.ascontiguousarray(self.subpixels_of[self.active].ravel())

    def add(self, pass_index: int, out: np.ndarray, alpha=None) -> None:
        """Take pass ``pass_index``'s output for the active pixels: ``(len(items()), 4)``
        float32 (RGB, AO in w) in items() order, and each item's alpha in this pass (1
        on a hit, the background alpha on a miss; None: every item hit); every BLOCKS
        passes, retire the pixels that are done."""
        a = self.active
        values = np.asarray(out[:, 3], dtype=np.float64).reshape(len(a), self.k * self.k).mean(axis=1)
        n = pass_index + 1
        self.cum[a, n] = self.cum[a, n - 1] + values
        self.n[a] = n
        subpixels = self.subpixels_of[a].ravel()
        self.rgb_sum[subpixels] += out[:, :3]
        self.ao_sum[subpixels] += out[:, 3]
        self.alpha_sum[subpixels] += 1.0 if alpha is None else np.asarray(alpha, dtype=np.float64)
        if n % BLOCKS == 0:
            err = self.block_stderr(a, n)
            self.err[a] = err
            done = (err <= STOP_FRACTION * self.target) | (n >= self.limit)
            self.active = a[~done]

    def block_stderr(self, pixels: np.ndarray, n: int) -> np.ndarray:
        """The error estimate (module doc) of ``pixels`` after ``n`` passes (a multiple of
        BLOCKS): BLOCKS consecutive block means from the prefix sums."""
        q = n // BLOCKS
        edges = self.cum[pixels][:, [b * q for b in range(BLOCKS + 1)]]
        blocks = np.diff(edges, axis=1) / q
        var = np.var(blocks, axis=1, ddof=1)
        m = n * self.pixel_samples
        return np.sqrt(var / BLOCKS + (FLOOR / m) ** 2)

    def stderr(self) -> np.ndarray:
        """Each pixel's latest error estimate, (h, w); inf before its first check."""
        return self.err.reshape(self.h, self.w)

    def image(self) -> np.ndarray:
        """float32 ``(h·k, w·k, 5)``: each subpixel's mean RGB and alpha over its pixel's
        passes, and the pixel's standard error in channel ERROR_CHANNEL (the same in all
        its subpixels, so the box filter keeps it)."""
        out = np.empty((self.h * self.k * self.w * self.k, 5), dtype=np.float32)
        order = self.subpixels_of.ravel()
        passes = self._passes_per_subpixel()
        out[order, :3] = self.rgb_sum[order] / passes[:, None]
        out[order, 3] = self.alpha_sum[order] / passes
        out[order, ERROR_CHANNEL] = np.repeat(self.err, self.k * self.k)
        return out.reshape(self.h * self.k, self.w * self.k, 5)

    def ao_means(self) -> np.ndarray:
        """float32 (h·k·w·k,): each subpixel's mean AO over its passes (0 on a miss), in
        the kernels' subpixel order: the ``ao`` pass of an error-target render."""
        out = np.empty(self.h * self.k * self.w * self.k, dtype=np.float32)
        order = self.subpixels_of.ravel()
        out[order] = self.ao_sum[order] / self._passes_per_subpixel()
        return out

    def _passes_per_subpixel(self) -> np.ndarray:
        """Passes taken, per subpixel in ``subpixels_of.ravel()`` order."""
        return np.repeat(self.n, self.k * self.k).astype(np.float64)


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
