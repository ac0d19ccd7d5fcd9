"""A float32 test that proves most triangles keep their place under the zero-area rule.

:func:`rayfarm.scene.mesh.zero_area_mask` drops a triangle when either

* **A** (decimal noise): every component of the float64 cross product
  ``(v1 - v0) x (v2 - v0)`` of its source corners is within DECIMAL_NOISE_FACTOR times
  :func:`~rayfarm.scene.mesh.decimal_noise`, or
* **B** (float32 collinear): every component of the float64 cross product of its float32
  local corners ``w = float32(v - centre)`` is exactly zero.

Both are float64 work on every triangle (the source corners gathered as float64, the
noise bound, two cross products). This module proves "neither A nor B" from the float32
local corners alone, which the loader has already gathered: the float32 cross product
``c`` of the edges ``d1 = w1 - w0``, ``d2 = w2 - w0``, and the largest edge component
``m = max |d|``. When ``max_k |c_k| > T(m) = alpha m^2 + beta m + gamma`` the triangle is
kept, and only the others (none on most meshes) go through the float64 rule, which
decides them exactly as before. The bound, with ``u = 2^-24`` (float32) and ``e = 2^-53``
(float64) the unit roundoffs, ``D = w1 - w0``, ``w2 - w0`` the exact edges (so
``|D| <= m' = m / (1 - u)``), ``L`` the largest source coordinate in magnitude and
``delta`` the most by which a local coordinate misses ``v - centre``:

1. **float32 evaluation.** Each edge, product and difference rounds once (relative
   ``u``; below float32's normal range at most ``2^-150`` absolute, and subtraction is
   then exact), so ``|c_k - (D x D')_k| <= 8.002 u m^2 + 2^-148``.
2. **B is false** when ``|(D x D')_k| > 6.001 e m'^2``: the float64 cross product of the
   local corners is then nonzero in component k (its edges are the float32 differences
   rounded once, its products are at least 2^-298 when nonzero: no float64 underflow).
3. **A is false** when ``|(D x D')_k|`` is above the noise and the gap to the source:
   the exact source edges ``E`` are within ``2 delta`` of ``D`` per coordinate, so the
   exact cross products differ by at most ``8 delta m' + 8 delta^2``; the float64 cross
   product of the source is within ``8.001 e (m' + 2 delta)^2`` of its exact one; and
   DECIMAL_NOISE_FACTOR times the noise as computed is at most
   ``2^-47 L (m' + 2 delta)(1 + 10 e)`` (its four products are each at most
   ``2 L (m' + 2 delta)``).
4. ``delta <= (u + 2e) rho + 2^-150`` where ``rho`` bounds ``|v - centre|``: the
   local coordinate is ``float64(v - centre)`` rounded to float32, and every used
   position lies in the box whose centre is ``centre``.

Summing 1-3 and folding the roundings gives :func:`bounds`' ``alpha``, ``beta`` and
``gamma``; each is rounded up to float32 after a ``1 + 8u`` margin, which covers the four
roundings of ``T`` evaluated in float32 (:func:`surely_kept`). The test is skipped
(every triangle goes to the float64 rule) when ``rho > 2^60``, where float32 products of
edges could overflow, and when the process flushes float32 subnormals to zero. On a terrain of unit size with 4M triangles ``T`` is ~1e-9 against
cross products of ~1e-6; a triangle is sent to the rule only when it is within a factor
of about ``1 + 2^-20 rho / m`` of collinear in float32, a few per million on real scenes.
"""

import math

import numpy as np

U32, U64 = 2.0**-24, 2.0**-53  # unit roundoffs of float32 and float64
# rho above this and float32 products of edges (up to (2 rho)^2) could overflow
MAX_RHO = 2.0**60


def bounds(lo, hi, centre):
    """``(alpha, beta, gamma)`` as float32 for the mesh whose used positions lie in the box
    ``lo``..``hi`` (float64 (3,)) with float64 ``centre`` (module doc), or None where the
    test must not run (rho > MAX_RHO)."""
    if _subnormals_flushed():
        return None
    lo, hi, c = (np.asarray(x, dtype=np.float64) for x in (lo, hi, centre))
    largest = float(max(np.abs(lo).max(), np.abs(hi).max()))
    rho = float(max((hi - c).max(), (c - lo).max())) * (1.0 + 2.0**-50)  # each difference rounded once
    if not rho <= MAX_RHO:
        return None
    delta = (U32 + 2.0 * U64) * rho + 2.0**-140
    alpha = 8.01 * U32 + 30.0 * U64
    beta = (2.0**-47 * largest + 8.0 * delta) * (1.0 + 2.0 * U32)
    gamma = 2.0**-46 * largest * delta * (1.0 + U32) + 9.0 * delta * delta + 2.0**-140
    return tuple(_up32(x * (1.0 + 8.0 * U32)) for x in (alpha, beta, gamma))


def _subnormals_flushed() -> bool:
    """Whether float32 arithmetic here flushes subnormals to zero (a library built with
    -ffast-math can switch the CPU to it for the whole process): the bound's absolute
    terms assume gradual underflow, so the test is not run then."""
    tiny = np.array([2.0**-140], dtype=np.float32)
    return bool((tiny * np.float32(0.5))[0] == 0 or (tiny + tiny)[0] == 0)


def _up32(x: float) -> np.float32:
    """The float32 at or above ``x`` (inf past float32's range)."""
    y = np.float32(x) if x < 3.4e38 else np.float32(math.inf)
    return y if float(y) >= x else np.nextafter(y, np.float32(math.inf))


class Scratch:
    """Reused float32 rows for :func:`surely_kept` on up to ``n`` triangles: the chunks'
    temporaries stay in the cache and are not fresh memory each time."""

    def __init__(self, n: int):
        self.edges = np.empty((6, n), np.float32)
        self.cross = np.empty((3, n), np.float32)
        self.row = np.empty((2, n), np.float32)


def surely_kept(local: np.ndarray, abc, scratch: Scratch) -> np.ndarray:
    """bool (n,): True for the triangles of float32 ``(n, 3, 3)`` ``local`` that the
    module's test proves neither A nor B, for ``abc`` = :func:`bounds`. All float32, on
    rows of ``scratch`` (the edges' components read strided from ``local``)."""
    n = len(local)
    alpha, beta, gamma = abc
    f = local.reshape(n, 9)
    d, c, t, m = scratch.edges[:, :n], scratch.cross[:, :n], scratch.row[0, :n], scratch.row[1, :n]
    for k in range(3):
        np.subtract(f[:, 3 + k], f[:, k], out=d[k])  # w1 - w0
        np.subtract(f[:, 6 + k], f[:, k], out=d[3 + k])  # w2 - w0
    for k, (a, b, p, q) in enumerate(((1, 5, 2, 4), (2, 3, 0, 5), (0, 4, 1, 3))):  # np.cross's components
        np.multiply(d[a], d[b], out=c[k])
        np.multiply(d[p], d[q], out=t)
        np.subtract(c[k], t, out=c[k])
    np.abs(c, out=c)
    np.maximum.reduce(c, axis=0, out=t)  # max_k |c_k|
    np.abs(d, out=d)
    np.maximum.reduce(d, axis=0, out=m)  # m: the largest edge component
    threshold = c[0]  # T(m) = (alpha m + beta) m + gamma, in the first cross row (done with)
    np.multiply(m, alpha, out=threshold)
    np.add(threshold, beta, out=threshold)
    np.multiply(threshold, m, out=threshold)
    np.add(threshold, gamma, out=threshold)
    return np.greater(t, threshold)
