"""The AO estimator's sums against float64 (issue 11, case 5), on small frames.

Through the functions of bench/extremes/accumulation.py: render_tile, export_rays
and any_hit on the Cornell box, the float64 estimator over the same occlusion flags.
A plain float32 ``acc +=`` over 4096 weights drifts past 1e-6; the kernel's Kahan sum
and integer count stay within a few float32 roundings.
"""

import sys
from dataclasses import replace

import numpy as np
import pytest

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
from extremes import accumulation  # noqa: E402

THRESHOLD = accumulation.THRESHOLD


@pytest.fixture(scope="module")
def scene():
    return accumulation.cornell()[1]


def _measure(scene, sampler, samples, k, width, height):
    settings = replace(accumulation.case_settings(sampler, samples, k), width=width, height=height)
    return accumulation.measure(scene, sampler, samples, k, settings)


@pytest.mark.parametrize("sampler", ["ring", "ring-jittered", "uniform"])
def test_weighted_sums_at_4096_samples_stay_within_1e6_of_float64(scene, sampler):
    # 8x8 pixels: on 4x4 the largest plain-sum drift of uniform weights was 9.3e-7, just
    # under the threshold, after a change of AO origins; 8x8 gives 2.1e-6
    r = _measure(scene, sampler, 4096, 1, 8, 8)
    assert r["counts_agree"]
    assert r["max_subpixel"] <= THRESHOLD and r["max_pixel"] <= THRESHOLD, r
    # the same terms added as a plain float32 running sum (the loop before the fix) drift past it
    assert r["plain_subpixel"] > THRESHOLD, r


@pytest.mark.parametrize("sampler", ["cosine", "fibonacci", "sobol"])
def test_count_samplers_are_exact_at_4096_samples(scene, sampler):
    r = _measure(scene, sampler, 4096, 1, 4, 4)
    assert r["counts_agree"]
    assert r["max_subpixel"] == 0.0 and r["max_pixel"] == 0.0, r


def test_a_count_over_a_non_power_of_two_is_one_rounding_off(scene):
    r = _measure(scene, "cosine", 1000, 1, 4, 4)
    assert r["counts_agree"] and r["max_subpixel"] <= 2.0**-24, r


@pytest.mark.parametrize("sampler", ["ring-jittered", "uniform"])
def test_supersampled_pixels_at_k16_stay_within_1e6_of_float64(scene, sampler):
    r = _measure(scene, sampler, 1024, 16, 1, 1)
    assert r["subpixels"] == 256 and r["pixels"] == 1
    assert r["max_subpixel"] <= THRESHOLD and r["max_pixel"] <= THRESHOLD, r


def test_the_float32_replay_is_the_plain_loop():
    """estimates() replays ``acc += w`` in float32, in order: checked on terms whose
    float32 sum is known to round (1 + 2^-24 per step is lost every time)."""
    weights = np.full((1, 4), 2.0**-24)
    weights[0, 0] = 1.0
    occluded = np.zeros((1, 4), dtype=bool)
    exact, plain = accumulation.estimates("weighted", weights, occluded)
    assert exact[0] == 1.0 + 3 * 2.0**-24 and plain[0] == 1.0
    exact, plain = accumulation.estimates("count", weights, occluded)
    assert exact[0] == plain[0] == 1.0


def test_error_target_passes_sum_like_one_fixed_count_render(scene):
    """An error-target render (ao_pass, the same rf_ambient_occlusion) of uniform in four
    passes of 1024 samples continues one sequence: its mean equals the fixed-count render
    of 4096 samples to float32 rounding. With the plain float32 loop the two drifted
    apart by ~3e-6."""
    from rayfarm.kernels import render
    from rayfarm.kernels.settings import Tile

    fixed = replace(accumulation.case_settings("uniform", 4096, 1), width=4, height=4)
    passes = replace(fixed, samples=1024, target_error=1e-3, max_samples=4096)  # exactly 4 passes
    a, _ = render.render_tile(scene, accumulation.camera(), fixed, Tile(0, 0, 4, 4))
    b, stats = render.render_tile(scene, accumulation.camera(), passes, Tile(0, 0, 4, 4))
    assert stats.passes_mean == 4
    np.testing.assert_allclose(b[..., 0], a[..., 0], rtol=0, atol=2e-7)
