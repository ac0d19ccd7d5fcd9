"""Samplers: device output against the numpy reference, χ² against the claimed
densities, the ring layout's rules, the hash, and the tangent frame."""

import math

import numpy as np
import pytest

from rayfarm.errors import JobSpecError
from rayfarm.kernels import render, samplers


def _normals(rng, n):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:4] = [(0, 0, -1), (0, 0, 1), (1, 0, 0), (0, -1e-8, -1)]
    v[3] /= np.linalg.norm(v[3])
    return v


def test_device_hash_matches_numpy():
    rng = np.random.default_rng(0)
    rows = rng.integers(0, 2**32, (1000, 5), dtype=np.uint64).astype(np.uint32)
    rows[:3] = [(0, 0, 0, 0, 0), (1, 0, 0, 0, 0), (0, 0, 0, 0, 1)]
    dev = render.device_pixel_keys(None, rows)
    ref = samplers.pixel_key(*rows.T.astype(np.int64))
    assert np.array_equal(dev, ref)
    assert len(np.unique(dev)) == len(dev)  # no collisions in this small set


@pytest.mark.parametrize("name", list(samplers.SAMPLERS))
def test_device_directions_match_reference(name):
    rng = np.random.default_rng(1)
    normals = _normals(rng, 64)
    keys = rng.integers(0, 2**32, 64, dtype=np.uint64).astype(np.uint32)
    out = render.sample_directions(None, name, 40, normals, keys)
    for g in range(len(normals)):
        dirs, weights = samplers.world_directions(name, 40, keys[g], normals[g])
        # float32 trig/sqrt and (for fibonacci) float32 i * golden: small differences
        assert np.allclose(out[g, :, :3], dirs, atol=3e-3), name
        assert np.allclose(out[g, :, 3], weights, rtol=1e-5, atol=1e-7)
        assert np.all(np.einsum("ij,j->i", dirs, normals[g]) >= 0)  # in the hemisphere
        assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)


@pytest.mark.parametrize("n", [(0, 0, -1.0), (0, 0, 1.0), (0, 1e-9, -1.0), (0.6, 0.0, -0.8), (1.0, 0, 0)])
def test_tangent_frame_orthonormal(n):
    n = np.asarray(n) / np.linalg.norm(n)
    b1, b2 = samplers.tangent_frame(n)
    m = np.array([b1, b2, n])
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(m), 1.0)


def test_ring_layout_rules():
    seen = []
    for requested in range(1, 400):
        lay = samplers.ring_layout(requested)
        assert lay.count <= requested or lay.n_rings == 1
        assert samplers.samples_used("ring", requested) == lay.count
        assert samplers.ring_layout(requested) == lay  # deterministic
        seen.append(lay.count)
        # cells: weight = exact cosine measure; sum is exactly 1 in float64
        assert math.isclose(lay.cells[:, 4].sum(), 1.0, rel_tol=1e-12)
        # counts per ring ∝ cos(mid elevation), at least one
        step = (np.pi / 2) / lay.n_rings
        mids = (np.arange(lay.n_rings) + 0.5) * step
        assert list(lay.counts) == [max(1, round(2 * np.pi * np.cos(a) / step)) for a in mids]
        # no direction twice (the seed's loop visited phi = 0 and 2*pi both)
        d = np.round(lay.cells[:, 5:8], 12)
        assert len(np.unique(d, axis=0)) == lay.count
    assert seen == sorted(seen)  # more requested never gives fewer
    assert samplers.samples_used("ring", 32) == 23 and samplers.samples_used("cosine", 32) == 32


def test_unknown_sampler_is_a_jobspec_error():
    with pytest.raises(JobSpecError, match="choose one of"):
        samplers.get_sampler("hammersley")
    with pytest.raises(JobSpecError):
        samplers.ring_layout(0)


def _chi2_uniform_square(u, v, bins=12):
    """χ² of points on [0,1)² against the uniform density, and its dof."""
    h, _, _ = np.histogram2d(u, v, bins=bins, range=[[0, 1], [0, 1]])
    expected = len(u) / bins**2
    return float(((h - expected) ** 2 / expected).sum()), bins**2 - 1


def _chi2_threshold(dof):
    """~ 1e-4 upper tail of χ²(dof) (Wilson–Hilferty)."""
    z = 3.72
    return dof * (1 - 2 / (9 * dof) + z * math.sqrt(2 / (9 * dof))) ** 3


@pytest.mark.parametrize("name,density", [("cosine", "cos"), ("uniform", "uniform")])
def test_chi2_directions_follow_claimed_density(name, density):
    """Map device directions to the square by the inverse CDF of the claimed density.

    cos θ/π: (sin²θ, φ/2π) is uniform. Uniform 1/2π: (1 - cos θ, φ/2π) is uniform.
    Directions are taken in the frame of a tilted normal, so the frame is tested too.
    """
    rng = np.random.default_rng(5)
    n = np.array([0.3, -0.5, 0.81])
    n /= np.linalg.norm(n)
    items = 400
    keys = rng.integers(0, 2**32, items, dtype=np.uint64).astype(np.uint32)
    out = render.sample_directions(None, name, 256, np.repeat(n[None], items, 0), keys)
    d = out[:, :, :3].reshape(-1, 3).astype(np.float64)
    b1, b2 = samplers.tangent_frame(n)
    x, y, z = d @ b1, d @ b2, d @ n
    phi = np.mod(np.arctan2(y, x), 2 * np.pi) / (2 * np.pi)
    u = 1.0 - np.clip(z, 0, 1) ** 2 if density == "cos" else 1.0 - np.clip(z, 0, 1)
    chi2, dof = _chi2_uniform_square(u, phi)
    assert chi2 < _chi2_threshold(dof), f"{name}: chi2 {chi2:.1f} for {dof} dof"
    # and the wrong density is rejected, so the test has power
    wrong = 1.0 - np.clip(z, 0, 1) if density == "cos" else 1.0 - np.clip(z, 0, 1) ** 2
    assert _chi2_uniform_square(wrong, phi)[0] > 10 * _chi2_threshold(dof)
