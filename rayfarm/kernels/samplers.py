"""The AO samplers: a registry by name, the ring layout, and a float64 numpy reference.

Every sampler gives, for sample ``i`` of ``n`` at one subpixel, a direction in the
local frame (z along the normal) and a weight. The OpenCL code is in
``samplers.cl``; this module is its reference and the one place sampler ids live.

* ``ring``: the seed's "perfect hemisphere". ``n_rings`` bands of equal elevation
  step Δ = (π/2)/n_rings; band ``b`` holds ``max(1, round(2π cos(α_b)/Δ))`` cells
  (∝ cos of its mid elevation α_b), one direction at each cell centre, φ from 0 to
  2π exclusive (the seed's loop visited φ = 0 and 2π twice). Each direction's
  weight is its cell's cosine measure, (z_hi² − z_lo²)·Δφ/(2π), so the weights sum
  to exactly 1: an unoccluded point gets AO = 1. The pattern is the same at every
  pixel, so its error is a bias, not noise (measured by ``bench/bench_render.py``;
  table in docs/BENCHMARKS.md).
* ``ring-jittered``: the same cells, one cosine-distributed direction inside each
  cell, all rotated per pixel by a random φ. Unbiased and stratified.
* ``cosine``: independent cosine-weighted directions; AO = unoccluded fraction.
* ``uniform``: independent uniform hemisphere directions, weight 2 cos θ / n.
* ``fibonacci``: a randomly shifted rank-1 Fibonacci lattice on the unit square
  mapped to the cosine hemisphere; AO = unoccluded fraction.
* ``sobol``: the first two Sobol dimensions, Owen-scrambled per subpixel by hashing
  (Burley, JCGT 2020), cosine-mapped; AO = unoccluded fraction. Unlike the lattice,
  the sequence is *extensible*: samples ``first .. first + n`` continue it, so a
  render to an error target (:mod:`rayfarm.kernels.adaptive`) keeps QMC's
  convergence pass after pass.

The requested sample count maps to a ring layout deterministically:
:func:`ring_layout` takes the most rings whose cell count does not exceed the
request (at least one ring); :func:`samples_used` reports the count traced.

Randomness is a counter-based hash of (seed, frame, pixel x, pixel y, subpixel,
sample, dimension): :func:`pixel_key` and :func:`uniform` mirror ``samplers.cl``.
Two reserved sample counters sit above any real sample index: the per-pixel
rotation/shift (``ROTATION_SAMPLE``) and the subpixel jitter of the primary ray
(``JITTER_SAMPLE``).
"""

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rayfarm.errors import JobSpecError


@dataclass(frozen=True)
class Sampler:
    """One registered sampler: its name, build-time id and estimator kind."""

    name: str
    code: int  # RF_SAMPLER value in samplers.cl
    estimator: str  # "occluded-weight" | "count" | "weighted"
    random: bool  # does the pattern change per pixel?
    doc: str
    extensible: bool = False  # can later passes continue it (samples first .. first + n)?


SAMPLERS = {
    s.name: s
    for s in (
        Sampler("ring", 0, "occluded-weight", False, "the seed's rings, fixed pattern (biased)"),
        Sampler("ring-jittered", 1, "occluded-weight", True, "rings jittered in each cell, rotated per pixel"),
        Sampler("cosine", 2, "count", True, "i.i.d. cosine-weighted directions", True),
        Sampler("uniform", 3, "weighted", True, "i.i.d. uniform directions, weight 2 cos(theta)/n", True),
        Sampler("fibonacci", 4, "count", True, "shifted Fibonacci lattice, cosine-mapped"),
        Sampler("sobol", 5, "count", True, "Owen-scrambled Sobol (0,2)-sequence, cosine-mapped", True),
    )
}


ROTATION_SAMPLE = 0xFFFFFFFF  # samplers.cl uses it for the per-pixel rotation or shift
JITTER_SAMPLE = 0xFFFFFFFE  # the primary ray's position inside its subpixel
SOBOL_SALTS = (0x68E31DA4, 0xB5297A4D)  # one Owen scramble seed per Sobol dimension


def get_sampler(name: str) -> Sampler:
    """The sampler registered as ``name``; a :class:`JobSpecError` names the choices."""
    try:
        return SAMPLERS[name]
    except KeyError:
        raise JobSpecError(f"unknown sampler {name!r}; choose one of {', '.join(SAMPLERS)}") from None


def opencl_defines(name: str) -> str:
    """``#define`` lines for every sampler id plus ``RF_SAMPLER`` for ``name``."""
    lines = [f"#define RF_SAMPLER_{s.name.upper().replace('-', '_')} {s.code}" for s in SAMPLERS.values()]
    lines.append(f"#define RF_SAMPLER {get_sampler(name).code}")
    lines.append(f"#define RF_JITTER_SAMPLE {JITTER_SAMPLE:#x}u")
    lines += [f"#define RF_SOBOL_SALT{d} {salt:#x}u" for d, salt in enumerate(SOBOL_SALTS)]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- ring layout


def _ring_counts(n_rings: int) -> list:
    """Cells per band: ∝ cos(mid elevation), at least one."""
    step = (np.pi / 2.0) / n_rings
    mids = (np.arange(n_rings) + 0.5) * step
    return [max(1, int(round(2.0 * np.pi * np.cos(a) / step))) for a in mids]


@dataclass(frozen=True)
class RingLayout:
    """Bands of equal elevation step and their cells (float64, 8 numbers each)."""

    n_rings: int
    counts: tuple
    cells: np.ndarray  # (count, 8): z_lo, z_hi, phi_lo, dphi, weight, dir x, y, z

    @property
    def count(self) -> int:
        """Directions traced per subpixel."""
        return int(sum(self.counts))


@lru_cache(maxsize=64)
def ring_layout(requested: int) -> RingLayout:
    """The ring layout for a requested count: the most rings that fit (≥ 1 ring)."""
    if requested < 1:
        raise JobSpecError(f"samples must be >= 1, got {requested}")
    n_rings = 1
    while sum(_ring_counts(n_rings + 1)) <= requested:
        n_rings += 1
    counts = _ring_counts(n_rings)
    step = (np.pi / 2.0) / n_rings
    rows = []
    for band, count in enumerate(counts):
        z_lo, z_hi = np.sin(band * step), np.sin((band + 1) * step)
        z_mid = np.sin((band + 0.5) * step)
        dphi = 2.0 * np.pi / count
        weight = (z_hi**2 - z_lo**2) * dphi / (2.0 * np.pi)
        for cell in range(count):
            phi = (cell + 0.5) * dphi
            s = np.sqrt(1.0 - z_mid**2)
            rows.append((z_lo, z_hi, cell * dphi, dphi, weight, s * np.cos(phi), s * np.sin(phi), z_mid))
    cells = np.array(rows, dtype=np.float64)
    cells.setflags(write=False)
    return RingLayout(n_rings, tuple(counts), cells)


def samples_used(name: str, requested: int) -> int:
    """How many AO directions a subpixel traces for ``requested`` samples."""
    sampler = get_sampler(name)
    if requested < 1:
        raise JobSpecError(f"samples must be >= 1, got {requested}")
    if sampler.name in ("ring", "ring-jittered"):
        return ring_layout(requested).count
    return int(requested)


def cell_table(name: str, requested: int) -> np.ndarray:
    """The float32 table the kernel reads (a 1-cell dummy for non-ring samplers)."""
    if get_sampler(name).name in ("ring", "ring-jittered"):
        return np.ascontiguousarray(ring_layout(requested).cells, dtype=np.float32)
    return np.zeros((1, 8), dtype=np.float32)


# ------------------------------------------------------- counter-based hash


def mix(x):
    """lowbias32 on uint32 numpy values (mirror of rf_mix)."""
    x = np.asarray(x, dtype=np.uint32).copy()
    with np.errstate(over="ignore"):
        x ^= x >> np.uint32(16)
        x *= np.uint32(0x7FEB352D)
        x ^= x >> np.uint32(15)
        x *= np.uint32(0x846CA68B)
        x ^= x >> np.uint32(16)
    return x


def pixel_key(seed, frame, px, py, sub):
    """Key of one subpixel from (seed, frame, pixel x, y, subpixel) (mirror of rf_pixel_key)."""
    u32 = lambda v: np.asarray(v, dtype=np.int64).astype(np.uint32)  # noqa: E731
    h = mix(u32(seed) ^ np.uint32(0x9E3779B9))
    for part in (frame, px, py, sub):
        h = mix(h ^ u32(part))
    return h


def subpixel_key(seed, frame, X, Y, k):
    """Key of subpixel (X, Y) at supersampling k (mirror of rf_subpixel_key)."""
    X = np.asarray(X, dtype=np.int64)
    Y = np.asarray(Y, dtype=np.int64)
    return pixel_key(seed, frame, X // k, Y // k, (Y % k) * k + (X % k))


def subpixel_offset(key, jitter: bool):
    """(ox, oy) float64 in [0, 1): where the primary ray crosses its subpixel (mirror of
    rf_subpixel_offset): the centre, or a uniform point drawn from the key."""
    if not jitter:
        shape = np.shape(key)
        return np.full(shape, 0.5), np.full(shape, 0.5)
    return uniform(key, JITTER_SAMPLE, 0), uniform(key, JITTER_SAMPLE, 1)


def uniform(key, sample, dim):
    """Uniform [0, 1) float64 for (key, sample, dim) (mirror of rf_uniform)."""
    key = np.asarray(key, dtype=np.uint32)
    with np.errstate(over="ignore"):
        counter = np.asarray(sample, dtype=np.int64).astype(np.uint32) * np.uint32(4) + np.uint32(dim)
        counter = counter + np.uint32(0x632BE5AB)
    h = mix(key ^ mix(counter))
    return (h >> np.uint32(8)).astype(np.float64) * 2.0**-24


# ------------------------------------------------------ reference directions

_GOLDEN_FRAC = 0.6180339887498949


def _cosine_map(u1, u2):
    """Unit square to the cosine-weighted hemisphere (mirror of rf_cosine_map)."""
    r = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u1))], axis=-1)


def reverse_bits(x):
    """32-bit reversal of uint32 values (mirror of rf_reverse_bits)."""
    x = np.asarray(x, dtype=np.uint32)
    out = np.zeros_like(x)
    for bit in range(32):
        out |= ((x >> np.uint32(bit)) & np.uint32(1)) << np.uint32(31 - bit)
    return out


def owen_scramble(x, seed):
    """Hash-based Owen scrambling (mirror of rf_owen_scramble)."""
    x = reverse_bits(x)
    with np.errstate(over="ignore"):
        x = x + np.asarray(seed, dtype=np.uint32)
        for m in (0x6C50B47C, 0xB82F1E52, 0xC7AFE638, 0x8D22F6E6):
            x = x ^ (x * np.uint32(m))
    return reverse_bits(x)


def sobol1(i):
    """Sobol's second dimension for indices ``i`` (mirror of rf_sobol1)."""
    i = np.asarray(i, dtype=np.uint32)
    out = np.zeros_like(i)
    v = 0x80000000
    for bit in range(32):
        out ^= np.where((i >> np.uint32(bit)) & np.uint32(1), np.uint32(v), np.uint32(0))
        v ^= v >> 1
    return out


def sobol_points(key, i):
    """(u1, u2) float64 of Owen-scrambled Sobol points ``i`` for one key."""
    key = np.uint32(key)
    a = owen_scramble(reverse_bits(i), mix(key ^ np.uint32(SOBOL_SALTS[0])))
    b = owen_scramble(sobol1(i), mix(key ^ np.uint32(SOBOL_SALTS[1])))
    return (a >> np.uint32(8)) * 2.0**-24, (b >> np.uint32(8)) * 2.0**-24


def local_directions(name: str, requested: int, key, first: int = 0):
    """float64 (n, 3) local directions and (n,) weights for one subpixel key; an
    extensible sampler's samples ``first .. first + n``."""
    sampler = get_sampler(name)
    n = samples_used(name, requested)
    i = np.arange(n) + (first if sampler.extensible else 0)
    if sampler.name == "ring":
        cells = ring_layout(requested).cells
        return cells[:, 5:8].copy(), cells[:, 4].copy()
    if sampler.name == "ring-jittered":
        cells = ring_layout(requested).cells
        z2lo, z2hi = cells[:, 0] ** 2, cells[:, 1] ** 2
        z = np.sqrt(z2lo + uniform(key, i, 0) * (z2hi - z2lo))
        rotation = uniform(key, ROTATION_SAMPLE, 0)
        phi = cells[:, 2] + uniform(key, i, 1) * cells[:, 3] + 2.0 * np.pi * rotation
        s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1), cells[:, 4].copy()
    if sampler.name == "cosine":
        return _cosine_map(uniform(key, i, 0), uniform(key, i, 1)), np.full(n, 1.0 / n)
    if sampler.name == "uniform":
        z = 1.0 - uniform(key, i, 0)
        s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        phi = 2.0 * np.pi * uniform(key, i, 1)
        return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1), 2.0 * z / n
    if sampler.name == "sobol":
        return _cosine_map(*sobol_points(key, i)), np.full(n, 1.0 / n)
    # fibonacci
    u1 = np.mod((i + 0.5) / n + uniform(key, ROTATION_SAMPLE, 0), 1.0)
    u2 = np.mod(i * _GOLDEN_FRAC + uniform(key, ROTATION_SAMPLE, 1), 1.0)
    return _cosine_map(u1, u2), np.full(n, 1.0 / n)


def tangent_frame(n):
    """(b1, b2) around unit normal(s) n, float64 (Duff et al. 2017; mirror of rf_tangent_frame)."""
    n = np.asarray(n, dtype=np.float64)
    sign = np.where(np.signbit(n[..., 2] + 0.0), -1.0, 1.0)  # -0 counts as +0, as on the device
    a = -1.0 / (sign + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    b1 = np.stack([1.0 + sign * n[..., 0] ** 2 * a, sign * b, -sign * n[..., 0]], axis=-1)
    b2 = np.stack([b, sign + n[..., 1] ** 2 * a, -n[..., 1]], axis=-1)
    return b1, b2


def world_directions(name: str, requested: int, key, normal):
    """float64 (n, 3) world directions and weights around one unit ``normal``."""
    local, weights = local_directions(name, requested, key)
    b1, b2 = tangent_frame(normal)
    n = np.asarray(normal, dtype=np.float64)
    return local[:, :1] * b1 + local[:, 1:2] * b2 + local[:, 2:3] * n, weights


def estimate(name: str, weights, occluded) -> float:
    """The sampler's AO estimate from per-direction weights and occlusion flags."""
    occluded = np.asarray(occluded, dtype=bool)
    kind = get_sampler(name).estimator
    if kind == "occluded-weight":
        return max(0.0, 1.0 - float(np.sum(weights[occluded])))
    if kind == "weighted":
        return float(np.sum(weights[~occluded]))
    return float(np.count_nonzero(~occluded)) / len(occluded)
