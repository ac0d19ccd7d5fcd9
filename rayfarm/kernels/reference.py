"""A float64 numpy reference of render_tile for a few pixels (the tests' ground truth).

Everything here is independent of the OpenCL path except the sampler definition
(:mod:`rayfarm.kernels.samplers`, itself checked against the device): camera rays
in float64 from :class:`~rayfarm.scene.camera.Camera`, brute-force Möller–Trumbore
hits over every triangle (:mod:`rayfarm.bvh_cache.reference`), hit points
``o + t d`` in float64 with a tiny relative offset (float64 has ~9 more decimal
digits than the device, so a fixed relative epsilon is safe here), the same
per-subpixel keys, and a plain mean over each pixel's k×k subpixels.
"""

import numpy as np

from rayfarm.bvh_cache.reference import brute_any_hit, brute_closest_hit
from rayfarm.kernels import samplers

RELATIVE_OFFSET = 1e-9


def subpixel_rays(camera, settings, px: int, py: int, frame=0):
    """(X, Y) subpixel coordinates and float64 unit directions for output pixel (px, py)
    (at each subpixel's centre, or its jittered point with ``pixel_jitter``)."""
    k = settings.supersampling
    sy, sx = np.mgrid[0:k, 0:k]
    X = (px * k + sx).ravel()
    Y = (py * k + sy).ravel()
    key = samplers.subpixel_key(settings.seed % 2**32, frame, X, Y, k)
    ox, oy = samplers.subpixel_offset(key, bool(getattr(settings, "pixel_jitter", False)))
    s = (X + ox) / (settings.width * k)
    t = (Y + oy) / (settings.height * k)
    return X, Y, camera.ray_directions(s, t, settings.width / settings.height)


def _facing_normal(tri, d):
    """Unit geometric normal of ``tri`` turned against direction ``d``."""
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    n /= np.linalg.norm(n)
    return -n if np.dot(n, d) > 0 else n


def subpixel_value(triangles, albedo, camera, settings, X, Y, d, frame=0):
    """RGB of one subpixel: albedo × AO at the closest hit, or the background."""
    o = np.asarray(camera.position, dtype=np.float64)
    tri, t = brute_closest_hit(triangles, o[None], d[None])
    if tri[0] < 0:
        return np.asarray(settings.background, dtype=np.float64)
    p = o + t[0] * d
    n = _facing_normal(triangles[tri[0]], d)
    scale = max(1.0, float(np.max(np.abs(p))), float(np.max(np.abs(triangles))))
    origin = p + RELATIVE_OFFSET * scale * n
    k = settings.supersampling
    key = samplers.pixel_key(settings.seed % 2**32, frame, X // k, Y // k, (Y % k) * k + (X % k))
    dirs, weights = samplers.world_directions(settings.sampler, settings.samples, key, n)
    occluded = brute_any_hit(triangles, np.broadcast_to(origin, dirs.shape), dirs, settings.ao_radius)
    ao = samplers.estimate(settings.sampler, weights, occluded)
    grey = settings.albedo not in (None, "materials")
    rgb = np.full(3, float(settings.albedo)) if grey else np.asarray(albedo[tri[0]], dtype=np.float64)
    return rgb * ao


def reference_pixels(triangles, albedo, camera, settings, pixels, frame=0):
    """float64 (len(pixels), 3): box-filtered RGB of output pixels [(px, py), ...].

    ``triangles`` (n, 3, 3) in any order and ``albedo`` (n, 3) per triangle.
    """
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    alb = np.asarray(albedo, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((len(pixels), 3))
    for i, (px, py) in enumerate(pixels):
        X, Y, dirs = subpixel_rays(camera, settings, px, py, frame)
        values = [subpixel_value(tris, alb, camera, settings, x, y, d, frame) for x, y, d in zip(X, Y, dirs)]
        out[i] = np.mean(values, axis=0)
    return out
