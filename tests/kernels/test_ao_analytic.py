"""Analytic ambient occlusion for every sampler, within 4 standard errors.

The ring sampler is deterministic (no per-pixel randomness), so it has no
standard error; its bias is measured separately (test_ring_bias_is_recorded,
bench/bench_render.py, docs/BENCHMARKS.md).
"""

import numpy as np
import pytest

from rayfarm.kernels import samplers
from tests.kernels import _analytic, _scenes

CASES = _analytic.cases()
RANDOM_SAMPLERS = [name for name, s in samplers.SAMPLERS.items() if s.random]
SAMPLES = 64


@pytest.fixture(scope="module")
def uploaded():
    return {case.name: _scenes.upload(_scenes.soup(case.triangles)) for case in CASES}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
@pytest.mark.parametrize("sampler", RANDOM_SAMPLERS)
def test_random_samplers_within_4_standard_errors(case, sampler, uploaded):
    ao = _analytic.render_case(case, sampler, SAMPLES, uploaded[case.name])
    mean = ao.mean()
    se = ao.std(ddof=1) / np.sqrt(len(ao))
    assert abs(mean - case.expected) <= 4 * se + case.geometry_tol + 1e-6, (
        f"{sampler} on {case.name}: {mean:.5f} vs {case.expected:.5f} (se {se:.5f})")
    if case.expected in (0.0, 1.0) and samplers.get_sampler(sampler).estimator != "weighted":
        # open plane / enclosed point: every estimate is exact, not just on average
        assert np.all(np.abs(ao - case.expected) <= 1e-6)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_ring_exact_where_trivial_and_bias_bounded(case, uploaded):
    ao = _analytic.render_case(case, "ring", SAMPLES, uploaded[case.name])
    assert np.all(ao == ao[0]), "ring is a fixed pattern: every pixel of the same point agrees"
    if case.expected in (0.0, 1.0):
        assert abs(ao[0] - case.expected) <= 1e-6  # weights sum to 1: exact
    # the pixel is the ring quadrature of the exact visibility: its error is a bias
    low, high = _analytic.ring_quadrature(case, SAMPLES)
    assert low - 1e-5 <= ao[0] <= high + 1e-5


def test_ring_bias_is_recorded(record_property, uploaded):
    """Ring bias per case and sample count (recorded; documented in BENCHMARKS.md)."""
    rows = []
    for case in CASES:
        for n in (16, 64, 256):
            value = _analytic.render_case(case, "ring", n, uploaded[case.name])[0]
            rows.append((case.name, samplers.samples_used("ring", n), value - case.expected))
            record_property(f"ring_bias[{case.name}][{rows[-1][1]}]", round(rows[-1][2], 6))
    well = [abs(b) for name, _, b in rows if name.startswith("well")]
    assert well[-1] <= well[0] + 1e-6, "more rings should not make the well worse"
