"""The float32 test that proves triangles kept (rayfarm.scene.area_bound) against the
float64 zero-area rule it stands in for: never "kept" where the rule drops, on slivers
built to sit at the rule's bounds and the test's, at scales 1e-40..1e30 and far from
the origin; and the generator has teeth (a weakened bound is caught)."""

import numpy as np
import pytest

from rayfarm.scene import area_bound
from rayfarm.scene import mesh as mesh_module
from tests.scene.test_mesh_checks import near_the_bound, reference_zero_area


def slivers(n, seed, scale, offset, thin):
    """Triangles of edges 1e-4..1 whose third corner is off the first edge's line by
    about 10**thin of its length (a few decades either side), some exactly on it, scaled
    and moved; returned as float64 (n, 3, 3)."""
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(-1, 1, (n, 3))
    e = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-4, 0, (n, 1))
    length = np.linalg.norm(e, axis=1, keepdims=True)
    off = rng.normal(size=(n, 3)) * length * 10.0 ** rng.uniform(thin - 3, thin + 3, (n, 1))
    v2 = v0 + rng.uniform(-2, 2, (n, 1)) * e + off
    v2[::9] = v0[::9] + 0.5 * e[::9]  # on the line in float64 (up to rounding)
    t = np.stack([v0, v0 + e, v2], axis=1)
    t[::5] = np.round(t[::5], 4)  # decimals: the noise rule's own case
    return t * scale + offset


def local_and_bounds(t):
    """float32 local corners of float64 triangles, and the test's bounds for them."""
    flat = t.reshape(-1, 3)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    centre = tuple(float(c) for c in (lo + hi) * 0.5)
    local = (t - np.asarray(centre)).astype(np.float32)
    return local, area_bound.bounds(lo, hi, centre)


def kept_by_test(local, abc):
    return area_bound.surely_kept(local, abc, area_bound.Scratch(len(local)))


CASES = [(scale, offset, thin) for scale, offset in [(1, 0), (1, 3), (1e-3, 1e3), (1e-3, 1e5), (1, 1e7), (1e-30, 0),
                                                     (1e30, 0), (1e-40, 0), (1e15, 1e17)]
         for thin in (-3, -6, -8, -11)]


@pytest.mark.parametrize("scale, offset, thin", CASES)
def test_never_kept_where_the_rule_drops(scale, offset, thin):
    t = slivers(20_000, abs(hash((scale, offset, thin))) % 2**32, scale, offset, thin)
    local, abc = local_and_bounds(t)
    if abc is None:  # beyond MAX_RHO: the loader sends every triangle to the rule
        assert scale * 2 > area_bound.MAX_RHO
        return
    zero = reference_zero_area(t, local)
    kept = kept_by_test(local, abc)
    assert not (kept & zero).any()
    # and it is of use: every triangle whose cross product is clear of the bound passes
    # (below ~1e-17 float32 products of the edges underflow and nothing is clear)
    clear = np.abs(exact_cross(local)).max(axis=1) > 4 * bound_of(local, abc)
    assert kept[clear].all() and (clear.sum() > len(t) // 20 or scale < 1e-17)


def exact_cross(local):
    """float64 cross products of float32 corners' edges (what the test approximates)."""
    t = local.astype(np.float64)
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])


def bound_of(local, abc):
    """T(m) of area_bound, in float64."""
    t = local.astype(np.float64)
    m = np.abs(np.concatenate([t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]], axis=1)).max(axis=1)
    alpha, beta, gamma = map(float, abc)
    return (alpha * m + beta) * m + gamma


@pytest.mark.parametrize("seed", range(4))
def test_near_the_noise_bound_too(seed):
    """tests/scene/test_mesh_checks.py's slivers around the rule's noise bound."""
    part = near_the_bound(20_000, seed)
    t = part.triangles
    local, abc = local_and_bounds(t)
    zero = reference_zero_area(t, local)
    assert zero.sum() > 1000
    assert not (kept_by_test(local, abc) & zero).any()


def test_a_weakened_bound_is_caught():
    """The slivers reach the bound: with beta (the noise and the float32 rounding of the
    corners, the terms that decide far from the origin) a thousandth of what it is, some
    triangle the rule drops would be called kept."""
    t = np.concatenate([slivers(20_000, 1, 1e-3, 1e5, thin) for thin in (-8, -11)])
    local, (alpha, beta, gamma) = local_and_bounds(t)
    zero = reference_zero_area(t, local)
    assert not (kept_by_test(local, (alpha, beta, gamma)) & zero).any()
    assert (kept_by_test(local, (alpha, beta * np.float32(1e-3), gamma)) & zero).any()


def test_bounds_are_rounded_up_and_refused_past_max_rho():
    abc = area_bound.bounds(np.array([-1.0, -2.0, -3.0]), np.array([1.0, 2.0, 3.0]), (0.0, 0.0, 0.0))
    assert all(isinstance(x, np.float32) and x > 0 for x in abc)
    assert float(abc[0]) >= 8.01 * 2.0**-24
    assert area_bound.bounds(np.zeros(3) - 2.0**61, np.zeros(3) + 2.0**61, (0.0, 0.0, 0.0)) is None
    assert area_bound._up32(1.0 + 2.0**-30) > 1.0 and area_bound._up32(1e39) == np.inf


def test_exactly_collinear_and_point_triangles_are_never_kept():
    local = np.zeros((4, 3, 3), np.float32)
    local[1] = [[0, 0, 0], [1, 1, 1], [2, 2, 2]]
    local[2] = [[1e-30, 0, 0], [2e-30, 0, 0], [3e-30, 0, 0]]
    local[3] = [[0, 0, 0], [1e-45, 0, 0], [0, 1e-45, 0]]  # subnormal: float32 cross underflows
    abc = area_bound.bounds(np.full(3, -2.0), np.full(3, 2.0), (0.0, 0.0, 0.0))
    assert not kept_by_test(local, abc).any()


def triangle_pass_of(t):
    """``(part, float32 local positions, mesh._triangle_pass's (local, zero, hashes))`` of
    float64 triangles ``t``, each corner its own position, as load_mesh runs the pass."""
    part = mesh_module.parts.MeshPart(t.reshape(-1, 3), np.arange(3 * len(t)).reshape(-1, 3),
                                      np.zeros(len(t), np.int32), [])
    lo, hi = mesh_module._check_finite("p", part)
    centre = mesh_module._centre(lo, hi)
    positions32 = mesh_module._local_positions(part, centre)
    return part, positions32, mesh_module._triangle_pass(part, positions32, lo, hi, centre)


def test_the_chunked_pass_is_the_reference(monkeypatch):
    """mesh._triangle_pass (the test, then the rule on the rest) against the plain rule
    and hashes, over several chunks of the slivers."""
    monkeypatch.setattr(mesh_module, "CHUNK_TRIANGLES", 4096)
    t = np.concatenate([slivers(5_000, 7, 1e-3, 1e5, -11), slivers(5_000, 8, 1, 0, -7)])
    part, positions32, (local, zero, hashes) = triangle_pass_of(t)
    assert local.tobytes() == np.take(positions32, part.corners, axis=0).tobytes()
    np.testing.assert_array_equal(zero, reference_zero_area(t, local))
    np.testing.assert_array_equal(hashes, mesh_module._indexed_hashes(positions32, part.corners))
    assert 100 < zero.sum() < len(t) - 100


def test_no_test_where_subnormals_would_be_flushed(monkeypatch):
    """The bound's absolute terms assume gradual underflow: with float32 subnormals flushed
    (a -ffast-math library can switch the process to it) the pass leaves every triangle to
    the float64 rule, and the result is still the rule's."""
    assert not area_bound._subnormals_flushed()  # this process: IEEE gradual underflow
    monkeypatch.setattr(area_bound, "_subnormals_flushed", lambda: True)
    assert area_bound.bounds(np.full(3, -1.0), np.full(3, 1.0), (0.0, 0.0, 0.0)) is None
    t = slivers(3_000, 9, 1, 0, -7)
    _, _, (local, zero, _) = triangle_pass_of(t)
    np.testing.assert_array_equal(zero, reference_zero_area(t, local))
