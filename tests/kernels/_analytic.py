"""Scenes whose cosine-weighted ambient occlusion is known in closed form.

Each case renders a small image with a tiny field of view aimed at one surface
point, so every pixel is an independent AO estimate at (almost) that point.
Y is up; the grey albedo is 1, so a pixel's value is its AO estimate.
"""

import math
from dataclasses import dataclass

import numpy as np

from rayfarm.kernels.render import render_tile
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from tests.kernels import _scenes

PIXELS = 16  # the image is PIXELS x PIXELS, one subpixel each
FOV = 1e-3  # degrees: all pixels hit within ~1e-5 of the target point


@dataclass(frozen=True)
class Case:
    """One analytic AO case: geometry, camera, radius, the exact value, a geometric tolerance."""

    name: str
    triangles: list
    eye: tuple  # camera position; it looks straight down at `target`
    target: tuple
    radius: float
    expected: float
    geometry_tol: float  # error of the tessellated / finite geometry against the formula
    visible: object  # float64 (m, 3) world directions -> (m,) margin: > 0 visible, < 0 occluded


def cases():
    """The table of issue 3: open plane, well floor, wedge crease, ceiling, enclosed point."""
    out = [Case("open plane", _scenes.floor_square(1e3), (0.3, 1.0, 0.2), (0.3, 0.0, 0.2), math.inf, 1.0, 0.0,
                lambda d: np.ones(len(d))),
           Case("open plane, R=2", _scenes.floor_square(1e3), (0.3, 1.0, 0.2), (0.3, 0.0, 0.2), 2.0, 1.0, 0.0,
                lambda d: np.ones(len(d)))]
    R, H = 1.0, 2.0  # floor of a well: tan a = R/H, AO = sin^2 a
    a = math.atan(R / H)
    a_out = math.atan(R / math.cos(math.pi / 256) / H)
    out.append(Case("well floor, tan a = 1/2", _scenes.well(R, H), (0.0, 1.0, 0.0), (0.0, 0.0, 0.0), math.inf,
                    math.sin(a) ** 2, math.sin(a_out) ** 2 - math.sin(a) ** 2 + 1e-4,
                    lambda d: R * d[:, 1] - np.hypot(d[:, 0], d[:, 2]) * H))
    for deg in (60, 90, 135):  # crease of a wedge with opening psi: (1 - cos psi) / 2
        psi = math.radians(deg)
        out.append(Case(f"wedge crease, psi = {deg} deg", _scenes.wedge(psi), (1.0, 0.3, 0.0), (1.0, 0.0, 0.0),
                        math.inf, (1 - math.cos(psi)) / 2, 3e-4,
                        lambda d, psi=psi: psi - np.arctan2(d[:, 1], d[:, 0])))
    h, r = 0.5, 1.0  # ceiling at height h < R: (h/R)^2
    ceiling = _scenes.floor_square(1e3) + _scenes.floor_square(1e3, y=h)
    out.append(Case("ceiling h/R = 1/2", ceiling, (0.0, 0.25, 0.0), (0.0, 0.0, 0.0), r, (h / r) ** 2, 0.0,
                    lambda d: h - d[:, 1] * r))
    out.append(Case("enclosed point", _scenes.box(1.0), (0.0, 0.0, 0.0), (0.0, -1.0, 0.0), math.inf, 0.0, 0.0,
                    lambda d: -np.ones(len(d))))
    return out


def render_case(case, sampler, samples, scene=None, seed=1):
    """float64 (PIXELS²,) AO estimates of a case, rendered by render_tile."""
    scene = scene or _scenes.upload(_scenes.soup(case.triangles))
    camera = Camera(case.eye, case.target, up=(0.0, 0.0, 1.0), fov=FOV)
    settings = RenderSettings(width=PIXELS, height=PIXELS, supersampling=1, samples=samples, sampler=sampler,
                              ao_radius=case.radius, albedo=1.0, seed=seed)
    rgba, stats = render_tile(scene, camera, settings, Tile(0, 0, PIXELS, PIXELS))
    assert stats.ao_rays == PIXELS * PIXELS * stats.samples_per_hit, "every pixel must hit the target surface"
    return rgba[..., 0].astype(np.float64).ravel()


def ring_quadrature(case, samples, ambiguous=1e-9):
    """(low, high) ring value at the case's point from the analytic visibility (float64).

    A ring direction can lie exactly on the visibility boundary (the 90° wedge's wall
    contains the φ = 90° cells); those may go either way, hence an interval.
    """
    from rayfarm.kernels import samplers

    normal = np.array([0.0, 1.0, 0.0])
    dirs, weights = samplers.world_directions("ring", samples, 0, normal)
    margin = case.visible(dirs)
    low = samplers.estimate("ring", weights, margin <= ambiguous)
    high = samplers.estimate("ring", weights, margin < -ambiguous)
    return low, high
