"""Self-intersection and contact: the AO ray origin against false occlusion and leaking.

Issue 11, item 2. Every image goes through the renderer's own path: float64 corners
become a :class:`~rayfarm.scene.mesh.Mesh` (float32 corners about the float64 box
centre), :func:`~rayfarm.kernels.pipeline.prepare_scene` uploads it and
:meth:`PreparedScene.render` renders a tile, single-level (the camera put in the mesh's
frame in float64) or two-level (camera-relative world, the instance affine in float64;
docs/camera.md). The grey albedo is 1, so a pixel is its AO estimate.

* **Open plane**: a square of half-size 100 s for scales s = 1e-6 .. 1e6, moved to
  ``offset * OFFSET_AXES`` for offsets 1 .. 1e7 (all three axes, with digits float32
  cannot hold), turned at random, axis-aligned, or 1e-3 and 1e-6 off the axes (then its
  corners are small along its normal in the centred frame); two triangles or an
  8-triangle fan around its centre; seen obliquely (fibonacci) and at grazing incidence
  (cosine); single-level, and two-level as an axis-aligned square under the rotation.
  Every AO ray must escape: 0 self-hits. One more two-level row puts the tilt in the mesh
  itself under a translation-only instance.
* **Creases**: a floor and a wall meeting at psi = 90, 30, 5, 1 degrees (``_scenes.wedge``,
  L = 1e4 X0) seen from inside the wedge at X0 from the crease, at scales 1e-6, 1, 1e4.
  Any point inside an infinite wedge has cosine-weighted AO (1 - cos psi) / 2
  (tests/kernels/_analytic.py); the finite one lets at most X0 / (2 L) more light in.
  Cosine sampler, within 4 binomial standard errors. Then psi is swept down to 1e-6
  degrees on that wedge and on a graded one (cells about X0 / 2 near the point), against
  :func:`floor_lift`, the AO origin's height predicted by a float32 emulation of
  rf_surface + rf_offset_ray: right while it is under the wall (X0 tan psi).
* **Contact**: a box resting on a floor (its bottom face in the floor's plane), at
  offsets 0 and 1e6: AO along a column of pixels crossing the front contact line, three
  zooms (+-0.5 to +-5e-5 around it), against
  :func:`~rayfarm.kernels.reference.reference_pixels`, the float64 numpy render of the
  same pixels with the same sample directions; and a 2 x 2 plate leaning at 5 degrees on
  a floor, floor points under it 0.1 to 1e-6 from the contact line, against float64:
  light leaks where the lifted origin passes the plate (:func:`predicted_leak`).
* **The trade**: rf_offset_ray's gamma(64), 256 ulps and gamma(8) of the extent, all
  scaled by m = 1/64 .. 64 in a measurement-only copy of the kernel source
  (:func:`offset_variant`): self-hits on the single-level open planes (false occlusion)
  against the leak distance under the plate (leaking).
* **Before**: the two faults this group found, on the offset as it was
  (:data:`FIXED_NEAR_ORIGIN`, :data:`NO_EXTENT`).

The figure (docs/robustness_contact.png): the contact line and the plate, ours against
float64, and both sides of the trade against m.
"""

import contextlib
import math
import pathlib
import sys
from dataclasses import dataclass

import numpy as np

from . import Row

REPO = pathlib.Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from rayfarm.bvh_cache.builders import build_bvh  # noqa: E402
from rayfarm.kernels import render  # noqa: E402
from rayfarm.kernels.pipeline import prepare_scene  # noqa: E402
from rayfarm.kernels.reference import reference_pixels  # noqa: E402
from rayfarm.kernels.settings import RenderSettings, Tile  # noqa: E402
from rayfarm.scene.camera import Camera  # noqa: E402
from rayfarm.scene.instancing import SceneLayout, layout_for  # noqa: E402
from rayfarm.scene.mesh import Mesh  # noqa: E402
from tests.kernels import _scenes  # noqa: E402

COMMAND = ".venv/bin/python bench/bench_extremes.py --only contact"
PNG = "robustness_contact.png"
SCALES = tuple(10.0**e for e in range(-6, 7))
OFFSETS = tuple(10.0**e for e in range(0, 8))
QUICK_SCALES = (1e-6, 1.0, 1e6)
QUICK_OFFSETS = (1.0, 1e7)
OFFSET_AXES = np.array([1.000123456789, -1.000987654321, 1.000314159265])
PLANE_HALF = 100.0  # the open plane's half-size, in units of the scale
CREASES_DEG = (90.0, 30.0, 5.0, 1.0)
WEDGE_EXTENT = 1e4
CREASE_X0 = 1.0
CONTACT_OFFSETS = (0.0, 1e6)
LEAN_DEG = 5.0  # the trade's leaning plate
TRADE_FACTORS = (1 / 64, 1 / 16, 1 / 4, 1 / 2, 1.0, 4.0, 16.0, 64.0)
EPS32 = 2.0**-24  # float32 unit roundoff


# ------------------------------------------------------------ kernel variants


@contextlib.contextmanager
def kernel_variant(replacements):
    """Render with the kernel source edited by ``(old, new)`` string pairs, then restore it.

    Measurement only: each ``old`` must occur in the source, so a changed kernel fails
    loudly instead of silently measuring the unedited code. Programs are cached by their
    source, so a variant never reuses the real kernel's build.
    """
    original = render.kernel_source

    def edited(features=None):
        source = original(features)
        for old, new in replacements:
            if old not in source:
                raise RuntimeError(f"kernel variant: {old!r} is not in the kernel source any more")
            source = source.replace(old, new)
        return source

    render.kernel_source = edited
    try:
        yield
    finally:
        render.kernel_source = original


# The offset before this suite, as measurement-only edits: Waechter & Binder's fixed 2^-16
# step below |p| = 1/32, and no share of the triangle's extent in the error magnitudes.
FIXED_NEAR_ORIGIN = [
    ("F near = 0x1.0p-20f * fmax(fmax(p_abs.x, p_abs.y), p_abs.z);", "F near = 1.0f / 32.0f;"),
    ("(p) + (RF_INT_SCALE * 0x1.0p-23f * (near)) * (n)", "(p) + (1.0f / 65536.0f) * (n)"),
]
NO_EXTENT = [("#define RF_EXTENT_SHARE 0.125f", "#define RF_EXTENT_SHARE 0.0f")]
# The same extent share for two-level hits (rf_scene_surface in instances.cl, outside this
# suite's files): proposed, and measured here as a measurement-only edit until it is applied.
INSTANCE_EXTENT = [("    float3 ao = fabs(uvw.x * v0) + fabs(uvw.y * v1) + fabs(uvw.z * v2);\n",
                    "    float3 ext = fmax(fmax(fabs(v0 - po), fabs(v1 - po)), fabs(v2 - po));\n"
                    "    float3 ao = fabs(uvw.x * v0) + fabs(uvw.y * v1) + fabs(uvw.z * v2) +\n"
                    "                (float3)(RF_EXTENT_SHARE * fmax(fmax(ext.x, ext.y), ext.z));\n")]


def instance_extent_applied() -> bool:
    """Whether instances.cl already carries the extent share (INSTANCE_EXTENT applied)."""
    return "RF_EXTENT_SHARE" in (render.KERNEL_DIR / "instances.cl").read_text()


def offset_variant(factor: float) -> list:
    """Source edits scaling rf_offset_ray's gamma(64) and 256-ulp step by ``factor``."""
    return [("(RF_GAMMA(64) * p_abs.", f"(RF_GAMMA({64 * factor!r}) * p_abs."),
            ("#define RF_INT_SCALE 256.0f", f"#define RF_INT_SCALE {256 * factor!r}f")]


# ------------------------------------------------------------------ scenes


@dataclass
class View:
    """A prepared scene, its layout and a camera: one thing to render."""

    prepared: object
    layout: SceneLayout
    camera: Camera
    triangles: np.ndarray  # float64 world corners (for the reference)


def prepare_single(triangles64) -> tuple:
    """(PreparedScene, SceneLayout) of float64 world corners as the static single-level scene."""
    mesh = Mesh.from_world(triangles64)
    # the seed layout: these cases compare traversals A and B (the wide layout's frames are
    # bit-identical to the seed's, tests/kernels/test_wide.py)
    prepared = prepare_scene(None, [mesh], lambda m: build_bvh(m.local), bvh_layout="seed")
    return prepared, SceneLayout.single(mesh.content_hash())


def prepare_instanced(object_triangles64, affine) -> tuple:
    """(PreparedScene, SceneLayout) of one mesh under a float64 (3, 4) affine, two-level."""
    mesh = Mesh.from_world(object_triangles64)
    prepared = prepare_scene(None, [mesh], lambda m: build_bvh(m.local), bvh_layout="seed")
    return prepared, layout_for([mesh.content_hash()], {0: [(0, affine)]}, force_two_level=True)


def ao_image(view: View, settings: RenderSettings) -> np.ndarray:
    """float64 (H, W) AO of one view (grey albedo 1: the red channel)."""
    rgba, stats = view.prepared.render(view.layout, view.camera, settings,
                                       Tile(0, 0, settings.width, settings.height), 0)
    return rgba[..., 0].astype(np.float64)


TILTS = ("random", "axis", "near-axis 1e-3", "near-axis 1e-6")


def plane_frame(seed: int, tilt: str = "random") -> np.ndarray:
    """The plane's rotation (columns u, n, v: its axes and its normal), det +1: random, the
    world axes, or the world axes turned by a small angle about a random horizontal axis
    (``near-axis 1e-3``: the plane's corners then have small y in its centred frame)."""
    rng = np.random.default_rng(seed)
    if tilt == "random":
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        return q * np.sign(np.linalg.det(q))
    theta = 0.0 if tilt == "axis" else float(tilt.split()[-1])
    a = rng.uniform(0.0, 2.0 * np.pi)
    k = np.array([[0.0, 0.0, math.sin(a)], [0.0, 0.0, -math.cos(a)], [-math.sin(a), math.cos(a), 0.0]])
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)  # Rodrigues about (cos a, 0, sin a)


def plane_triangles(h: float, kind: str) -> np.ndarray:
    """float64 corners of a square of half-size ``h`` in the plane y = 0: two triangles
    (``quad``), or eight around a hub at its centre (``fan``: hits near the hub have small
    barycentric magnitudes on triangles 100 times larger, the case a pure p_abs bound misses)."""
    if kind == "quad":
        return np.array(_scenes.floor_square(h), dtype=np.float64)
    rim = [(h * x, 0.0, h * z) for x, z in ((-1, -1), (0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0))]
    return np.array([[(0.0, 0.0, 0.0), rim[(i + 1) % 8], rim[i]] for i in range(8)], dtype=np.float64)


def plane_views(scale: float, offset: float, two_level: bool, seed: int, kind: str = "quad",
                tilt: str = "random", in_object: bool = False) -> list:
    """The open plane at (scale, offset): an oblique and a grazing view of it. Two-level, the
    tilt is the instance's rotation, or with ``in_object`` the mesh's own (a translation-only
    instance of a tilted mesh)."""
    q = plane_frame(seed, tilt)
    u, n, v = q[:, 0], q[:, 1], q[:, 2]
    c = offset * OFFSET_AXES
    square = plane_triangles(PLANE_HALF * scale, kind)  # y = 0: x -> u, y -> n, z -> v
    if two_level and in_object:
        prepared, layout = prepare_instanced(square @ q.T, np.hstack([np.eye(3), c[:, None]]))
    elif two_level:
        prepared, layout = prepare_instanced(square, np.hstack([q, c[:, None]]))
    else:
        prepared, layout = prepare_single(square @ q.T + c)
    oblique = Camera(tuple(c + scale * (n + 0.3 * u)), tuple(c), tuple(v), 60.0)
    # 0.05 s above the plane, pixels 0.9 to 4.9 degrees below the horizon (0.6 s to 3 s away)
    grazing = Camera(tuple(c + 0.05 * scale * n), tuple(c + scale * u), tuple(n), 4.0)
    return [View(prepared, layout, cam, None) for cam in (oblique, grazing)]


MISS = -1.0  # the background: no AO value is negative, so a miss is told apart


def occluded_samples(ao: np.ndarray, n_samples: int) -> int:
    """AO rays that hit something, from count-estimator AO values (fibonacci, cosine) of hit pixels."""
    hit = ao != MISS
    return int(np.rint((1.0 - ao[hit]) * n_samples).sum())


def plane_settings(sampler: str, size: int = 24, samples: int = 64) -> RenderSettings:
    """The open plane's render settings: grey albedo 1, sky light, misses at MISS."""
    return RenderSettings(width=size, height=size, supersampling=1, samples=samples, sampler=sampler, albedo=1.0,
                          background=(MISS, MISS, MISS))


def open_plane_cell(scale: float, offset: float, two_level: bool, samplers=("fibonacci", "cosine"),
                    size: int = 24, samples: int = 64, kinds=("quad", "fan"), tilts=("random",),
                    in_object: bool = False) -> dict:
    """Self-hits and AO rays of both views of one (scale, offset) plane per kind and tilt, per sampler."""
    seed = int(round(math.log10(scale))) + 20 + 31 * int(round(math.log10(offset)))
    hits = rays = missed = 0
    views = [view for kind in kinds for tilt in tilts
             for view in plane_views(scale, offset, two_level, seed, kind, tilt, in_object)]
    for view in views:
        for sampler in samplers:
            ao = ao_image(view, plane_settings(sampler, size, samples))
            hits += occluded_samples(ao, samples)
            rays += int(np.count_nonzero(ao != MISS)) * samples
            missed += int(np.count_nonzero(ao == MISS))
    return {"self_hits": hits, "rays": rays, "missed_pixels": missed}


def open_plane(scales, offsets, two_level: bool, **kw) -> dict:
    """Self-hits over a grid of (scale, offset) planes: totals and the worst cells."""
    cells = {(s, o): open_plane_cell(s, o, two_level, **kw) for s in scales for o in offsets}
    total = {key: sum(c[key] for c in cells.values()) for key in ("self_hits", "rays", "missed_pixels")}
    return {"cells": cells, **total}


# --------------------------------------------------------- the offset, predicted


def predicted_origin(tri32, bary, n, factor: float = 1.0) -> np.ndarray:
    """float32 emulation of rf_surface + rf_offset_ray (single-level): the AO origin of the
    point with barycentrics ``bary`` on float32 corners ``tri32`` (kernel frame) with unit
    normal ``n``, the offset scaled by ``factor`` as :func:`offset_variant` does."""
    f = np.float32
    v = np.asarray(tri32, dtype=f)
    w = np.asarray(bary, dtype=f)
    n = np.asarray(n, dtype=f)
    p = (w[0] * v[0] + w[1] * v[1]) + w[2] * v[2]
    extent = np.abs(v - p).max()
    p_abs = (np.abs(w[0] * v[0]) + np.abs(w[1] * v[1])) + np.abs(w[2] * v[2]) + f(0.125) * extent
    k = 64 * factor * EPS32
    dist = f(np.dot(np.abs(n), f(k / (1 - k)) * p_abs))
    p = (p + dist * n).astype(f)
    near = f(2.0**-20) * p_abs.max()
    step = np.trunc(f(256 * factor) * n).astype(np.int32)  # convert_int3 rounds toward zero
    bits = p.view(np.int32) + np.where(p < 0, -step, step)
    stepped = bits.astype(np.int32).view(f)
    return np.where(np.abs(p) < near, p + f(256 * factor * 2.0**-23) * near * n, stepped).astype(f)


def floor_lift(triangles64, point, factor: float = 1.0) -> float:
    """How far above the floor y = 0 the AO origin of floor ``point`` starts, single-level:
    the scene's float64 corners go to the centred float32 frame as Mesh.from_world does."""
    tris = np.asarray(triangles64, dtype=np.float64)
    centre = (tris.reshape(-1, 3).min(axis=0) + tris.reshape(-1, 3).max(axis=0)) * 0.5
    local = (tris - centre).astype(np.float32)
    q = np.asarray(point, dtype=np.float64) - centre
    for tri32, tri in zip(local, tris):
        if np.ptp(tri[:, 1]) == 0.0 and tri[0, 1] == 0.0:  # a floor triangle
            a, b, c = tri32.astype(np.float64)
            m = np.array([[b[0] - a[0], c[0] - a[0]], [b[2] - a[2], c[2] - a[2]]])
            s, t = np.linalg.solve(m, [q[0] - a[0], q[2] - a[2]])
            if min(s, t, 1 - s - t) >= 0:
                origin = predicted_origin(tri32, (1 - s - t, s, t), (0.0, 1.0, 0.0), factor)
                return float(np.float64(origin[1]) - np.float64(tri32[0, 1]))
    raise ValueError(f"no floor triangle holds {point}")


# ------------------------------------------------------------------ creases


def wedge_mesh(psi: float, extent: float = WEDGE_EXTENT, x0: float = 0.0) -> np.ndarray:
    """float64 corners of the floor-and-wall wedge of opening ``psi`` (radians): two triangles
    a face (``_scenes.wedge``), or with ``x0`` a graded mesh whose cells near the point X0
    from the crease are about X0 / 2 and grow 1.4 times a step out to ``extent``."""
    if not x0:
        return np.array(_scenes.wedge(psi, extent), dtype=np.float64)
    g = np.geomspace(x0 / 4.0, extent, 30)
    r = np.concatenate([[0.0], g])
    zs = np.concatenate([-g[::-1], [0.0], g])
    out = []
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([math.cos(psi), math.sin(psi), 0.0])):
        for a, b in zip(r[:-1], r[1:]):
            for z0, z1 in zip(zs[:-1], zs[1:]):
                corner = lambda rr, zz: tuple(axis * rr + np.array([0.0, 0.0, zz]))  # noqa: E731
                out += _scenes.quad(corner(a, z0), corner(b, z0), corner(b, z1), corner(a, z1))
    return np.array(out, dtype=np.float64)


def crease_camera(edge, into, normal, along, psi: float, x0: float) -> Camera:
    """A camera inside the crease between a floor (``into`` from ``edge``, ``normal`` up) and an
    occluder rising at ``psi``, aimed at the floor point ``x0`` from the crease; the field of view
    is small enough that every pixel hits within ~1e-5 x0 of it."""
    edge, into, normal = (np.asarray(a, dtype=np.float64) for a in (edge, into, normal))
    eye = edge + 2.0 * x0 * (math.cos(psi / 2) * into + math.sin(psi / 2) * normal)
    fov = min(1e-3, math.degrees(psi) / 100.0)
    return Camera(tuple(eye), tuple(edge + x0 * into), tuple(along), fov)


def crease_settings(samples: int, size: int, sampler: str = "cosine", seed: int = 1) -> RenderSettings:
    """AO of a crease: grey albedo 1, sky light, misses at MISS."""
    return RenderSettings(width=size, height=size, supersampling=1, samples=samples, sampler=sampler, albedo=1.0,
                          seed=seed, background=(MISS, MISS, MISS))


def crease_case(psi: float, samples: int = 256, size: int = 16, scale: float = 1.0, graded: bool = False,
                variant=()) -> dict:
    """AO at X0 = ``scale`` from the crease of a wedge ``psi`` of extent 1e4 ``scale``, against
    (1 - cos psi) / 2: within 4 standard errors of a binomial mean (every cosine sample is a
    Bernoulli trial at the exact value) plus X0 / L, more than the finite wedge lets in."""
    x0, extent = CREASE_X0 * scale, WEDGE_EXTENT * scale
    tris = wedge_mesh(psi, extent, x0 if graded else 0.0)
    prepared, layout = prepare_single(tris)
    view = View(prepared, layout, crease_camera((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), psi, x0), tris)
    with kernel_variant(variant):
        ao = ao_image(view, crease_settings(samples, size))
    expected = (1.0 - math.cos(psi)) / 2.0
    n = ao.size * samples
    se = math.sqrt(max(expected * (1.0 - expected), 1.0 / n) / n)
    tol = 4.0 * se + x0 / extent
    mean = float(ao.mean())
    return {"psi_deg": math.degrees(psi), "scale": scale, "mean": mean, "expected": expected, "se": se, "tol": tol,
            "passed": bool(np.all(ao != MISS)) and abs(mean - expected) <= tol,
            "lift": floor_lift(tris, (x0, 0.0, 0.0)), "wall": x0 * math.tan(psi)}


SWEEP_DEG = tuple(10.0 ** (k / 4) for k in range(4, -25, -1))  # 10 .. 1e-6 degrees, 4 a decade


def smallest_correct(cases) -> float:
    """The smallest angle (degrees) down to which every case of a sweep (largest first) passed."""
    smallest = None
    for case in cases:
        if not case["passed"]:
            break
        smallest = case["psi_deg"]
    return smallest


def predicted_smallest(cases) -> float:
    """The smallest swept angle whose AO origin is predicted below the wall (lift < X0 tan psi)."""
    smallest = None
    for case in cases:
        if case["lift"] >= case["wall"]:
            break
        smallest = case["psi_deg"]
    return smallest


# ------------------------------------------------------------------ contact


def resting_box(offset: float) -> np.ndarray:
    """float64 corners: a floor of half-size 10 at y = 0 and a box [-1, 1] x [0, 2] x [-1, 1]
    standing on it (its bottom face in the floor's plane), moved to ``offset * OFFSET_AXES``."""
    return np.array(_scenes.floor_square(10.0) + _scenes.box(1.0, (0.0, 1.0, 0.0)), dtype=np.float64) + \
        offset * OFFSET_AXES


def leaning_plate(alpha: float, offset: float = 0.0) -> np.ndarray:
    """float64 corners: a floor of half-size 2 at y = 0 and a 2 x 2 plate (one quad) standing on
    the line y = z = 0 and leaning over the floor's z < 0 half at ``alpha`` (radians)."""
    top = (-2.0 * math.cos(alpha), 2.0 * math.sin(alpha))
    plate = _scenes.quad((-1.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, top[1], top[0]), (-1.0, top[1], top[0]))
    return np.array(_scenes.floor_square(2.0) + plate, dtype=np.float64) + offset * OFFSET_AXES


@dataclass
class LineCase:
    """A column of pixels and the float64 reference of each."""

    name: str
    view: View
    settings: RenderSettings
    offset: np.ndarray  # where the scene was moved: the reference renders it unmoved


def contact_line(offset: float, half: float, size: int = 48, samples: int = 256) -> LineCase:
    """A column of ``size`` pixels crossing the box's front contact line (x = 0.3, z = 1) from
    the box face (top rows) to the floor, spanning about +-``half`` around it."""
    c = offset * OFFSET_AXES
    target = np.array([0.3, 0.0, 1.0])
    eye = target + np.array([0.0, 1.0, 3.0])
    fov = math.degrees(2.0 * math.atan(half / np.linalg.norm(eye - target)))
    camera = Camera(tuple(eye + c), tuple(target + c), (0.0, 1.0, 0.0), fov)
    tris = resting_box(offset)
    prepared, layout = prepare_single(tris)
    settings = RenderSettings(width=1, height=size, supersampling=1, samples=samples, sampler="cosine", albedo=1.0,
                              seed=7, background=(MISS, MISS, MISS))
    return LineCase(f"box on plane, offset {offset:g}, +-{half:g}", View(prepared, layout, camera, tris), settings, c)


def compare_line(case: LineCase) -> dict:
    """Our AO per pixel against reference_pixels of the unmoved scene, same seed: the same
    sample directions, so they differ only where a ray grazes an edge in float32."""
    ours = ao_image(case.view, case.settings)[:, 0]
    c = case.offset
    cam = case.view.camera
    ref_cam = Camera(tuple(np.asarray(cam.position) - c), tuple(np.asarray(cam.look_at) - c), cam.up, cam.fov)
    tris = case.view.triangles - c
    pixels = [(0, y) for y in range(case.settings.height)]
    ref = reference_pixels(tris, np.ones((len(tris), 3)), ref_cam, case.settings, pixels)[:, 0]
    diff = np.abs(ours - ref)
    return {"ours": ours, "ref": ref, "max": float(diff.max()), "mean": float(diff.mean()),
            "samples": case.settings.samples}


def plate_case(d: float, alpha: float = math.radians(LEAN_DEG), size: int = 4, samples: int = 64, scene=None,
               reference: bool = False, variant=()) -> dict:
    """AO of the floor at ``d`` from a plate leaning at ``alpha``: ours, and with ``reference``
    the float64 reference_pixels of the same pixels (same sample directions)."""
    tris = leaning_plate(alpha)
    prepared, layout = scene or prepare_single(tris)
    camera = crease_camera((0, 0, 0), (0, 0, -1), (0, 1, 0), (1, 0, 0), alpha, d)
    settings = crease_settings(samples, size, seed=3)
    with kernel_variant(variant):
        ours = ao_image(View(prepared, layout, camera, tris), settings)
    out = {"d": d, "ours": float(ours.mean()), "missed": int(np.count_nonzero(ours == MISS))}
    if reference:
        pixels = [(x, y) for y in range(size) for x in range(size)]
        out["ref"] = float(reference_pixels(tris, np.ones((len(tris), 3)), camera, settings, pixels)[:, 0].mean())
    return out


# 0.1 .. 1e-6: below ~1e-7 the eye inside the crease is within an ulp of the floor in the
# float32 frame (the floor sits 0.087 below the scene's centre) and the view means nothing.
PLATE_DISTANCES = tuple(10.0 ** (-k / 4) for k in range(4, 25))


def leak_distance(cases, threshold: float = 0.5) -> float:
    """The largest distance from the contact line at which the floor sees the sky through the
    plate (AO above ``threshold``; the right value there is (1 - cos alpha) / 2, about 0.002)."""
    leaking = [c["d"] for c in cases if c["ours"] > threshold]
    return max(leaking) if leaking else 0.0


def predicted_leak(factor: float = 1.0, alpha: float = math.radians(LEAN_DEG)) -> float:
    """The largest swept distance at which rf_offset_ray lifts the floor's AO origin above the plate."""
    tris = leaning_plate(alpha)
    over = [d for d in PLATE_DISTANCES if floor_lift(tris, (0.0, 0.0, -d), factor) > d * math.tan(alpha)]
    return max(over) if over else 0.0


# ------------------------------------------------------------------ the trade


def trade_point(factor: float, scales, offsets, size: int = 16, samples: int = 64) -> dict:
    """Both sides of the offset scaled by ``factor``: self-hits on the single-level stress planes
    (random and near-axis tilts) and the leak distance under the 5-degree plate."""
    with kernel_variant(offset_variant(factor)):
        plane = open_plane(scales, offsets, False, samplers=("cosine",), size=size, samples=samples, kinds=("quad",),
                           tilts=("random", "near-axis 1e-3"))
        scene = prepare_single(leaning_plate(math.radians(LEAN_DEG)))
        cases = [plate_case(d, scene=scene, samples=32) for d in PLATE_DISTANCES]
    return {"factor": factor, "self_hits": plane["self_hits"], "rays": plane["rays"],
            "leak": leak_distance(cases), "predicted_leak": predicted_leak(factor)}


# ------------------------------------------------------------------ figure


OURS, FLOAT64, PREDICTED = (40, 90, 230), (220, 40, 40), (110, 110, 110)


def _label(value: float) -> str:
    """An axis end in the plot font: 1E-9 for powers of ten, 1/64 for their inverses of 2."""
    if value > 0 and abs(math.log10(value) - round(math.log10(value))) < 1e-9 and value != 1:
        return f"1E{round(math.log10(value))}"
    if 0 < value < 1 and abs(1 / value - round(1 / value)) < 1e-9:
        return f"1/{round(1 / value)}"
    return f"{value:g}"


def _panel(canvas, box, series, xlim, ylim, title, xlabel, xlog=False, ylog=False, marks=()):
    """Curves in ``box`` = (x0, y0, x1, y1): ``series`` = [(xs, ys, RGB, dots)], a log or
    linear axis each way with its two ends labelled, ``marks`` = [(x, RGB)] vertical lines."""
    from rayfarm.tradeoff.plot import draw_dots, draw_polyline, draw_text, text_width

    x0, y0, x1, y1 = box
    fx = (lambda v: np.log10(v)) if xlog else (lambda v: np.asarray(v, dtype=float))  # noqa: E731
    fy = (lambda v: np.log10(v)) if ylog else (lambda v: np.asarray(v, dtype=float))  # noqa: E731
    lx, ly = fx(np.array(xlim, dtype=float)), fy(np.array(ylim, dtype=float))
    to_x = lambda v: x0 + (fx(v) - lx[0]) / (lx[1] - lx[0]) * (x1 - x0)  # noqa: E731
    to_y = lambda v: y1 - (fy(v) - ly[0]) / (ly[1] - ly[0]) * (y1 - y0)  # noqa: E731
    canvas[y1, x0:x1 + 1] = 0
    canvas[y0:y1 + 1, x0] = 0
    for value, x in ((xlim[0], x0), (xlim[1], x1)):
        label = _label(value)
        draw_text(canvas, x - text_width(label) // 2, y1 + 8, label)
    for value, y in ((ylim[0], y1), (ylim[1], y0)):
        label = _label(value)
        draw_text(canvas, x0 - 8 - text_width(label), y - 5, label)
    for x, colour in marks:
        xx = int(round(float(to_x(x))))
        draw_polyline(canvas, [xx, xx], [y0, y1], colour, width=1, dash=4)
    for xs, ys, colour, dots in series:
        xs, ys = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
        px, py = to_x(xs), to_y(np.clip(ys, ylim[0], ylim[1]))
        if dots:
            draw_dots(canvas, px, py, colour, 5)
        else:
            draw_polyline(canvas, px, py, colour, width=2)
    draw_text(canvas, x0, y0 - 20, title)
    draw_text(canvas, (x0 + x1) // 2 - text_width(xlabel) // 2, y1 + 26, xlabel)


def write_figure(path, line: dict, plate: list, plate_leak: float, trade: list) -> None:
    """docs/robustness_contact.png: the contact line and the leaning plate, ours against
    float64, and the two sides of the offset trade against its scale m."""
    from rayfarm.tradeoff.plot import draw_text, write_png

    canvas = np.full((540, 1700, 3), 255, dtype=np.uint8)
    rows = np.arange(len(line["ours"]))
    _panel(canvas, (80, 70, 440, 400), [(rows, line["ours"], OURS, False), (rows, line["ref"], FLOAT64, True)],
           (0, len(rows) - 1), (0.0, 1.0), "BOX ON PLANE: AO ACROSS THE CONTACT", "PIXEL ROW: BOX FACE TO FLOOR")
    ds = [c["d"] for c in plate]
    _panel(canvas, (520, 70, 880, 400), [(ds, [c["ours"] for c in plate], OURS, False),
                                         (ds, [c["ref"] for c in plate], FLOAT64, True)],
           (min(ds), max(ds)), (0.0, 1.0), "PLATE LEANING AT 5 DEG: AO UNDER IT", "DISTANCE FROM THE CONTACT",
           xlog=True, marks=[(plate_leak, PREDICTED)])
    ms = [t["factor"] for t in trade]
    per_million = [max(t["self_hits"] / t["rays"] * 1e6, 0.1) for t in trade]
    _panel(canvas, (960, 70, 1260, 400), [(ms, per_million, OURS, False), (ms, per_million, OURS, True)],
           (min(ms), max(ms)), (0.1, 1e6), "SELF-HITS PER MILLION AO RAYS", "OFFSET SCALE M", xlog=True, ylog=True,
           marks=[(1.0, PREDICTED)])
    leaks = [max(t["leak"], 1e-9) for t in trade]  # 0: below the swept range
    _panel(canvas, (1340, 70, 1640, 400), [(ms, leaks, OURS, False), (ms, leaks, OURS, True),
                                           (ms, [max(t["predicted_leak"], 1e-9) for t in trade], FLOAT64, True)],
           (min(ms), max(ms)), (1e-9, 1e-1), "LEAK DISTANCE UNDER THE PLATE", "OFFSET SCALE M", xlog=True, ylog=True,
           marks=[(1.0, PREDICTED)])
    draw_text(canvas, 80, 12, "SELF-INTERSECTION AND CONTACT  OURS BLUE  FLOAT64 OR PREDICTED RED  CHOSEN M = 1 GREY")
    notes = ("AO ALONG 48 PIXELS ACROSS THE FRONT CONTACT LINE OF A BOX RESTING ON A FLOOR  ZOOM 5E-3",
             "FLOOR POINTS UNDER A 2 X 2 PLATE  THE ORIGIN LIFT OUTGROWS THE PLATE BELOW THE GREY LINE",
             "M SCALES GAMMA 64  256 ULPS AND GAMMA 8 OF THE EXTENT  SELF-HITS ON RANDOM AND NEAR-AXIS PLANES",
             "LEAKS UNDER 1E-6 ARE BELOW THE SWEPT RANGE AND DRAWN AT 1E-9")
    for i, note in enumerate(notes):
        draw_text(canvas, 80, 450 + 20 * i, note, (80, 80, 80))
    write_png(canvas, path)


# ------------------------------------------------------------------ rows


def plane_grid(scales, offsets, two_level: bool, size: int = 16, samples: int = 64) -> dict:
    """The open-plane rows' grid: every (scale, offset) with all four tilts, quad and fan on
    alternate cells, the oblique view with fibonacci and the grazing one with cosine."""
    hits = rays = missed = 0
    worst = (0, None)
    for i, scale in enumerate(scales):
        for j, offset in enumerate(offsets):
            seed = 20 + i + 31 * j
            for tilt in TILTS:
                views = plane_views(scale, offset, two_level, seed, ("quad", "fan")[(i + j) % 2], tilt)
                for view, sampler in zip(views, ("fibonacci", "cosine")):
                    ao = ao_image(view, plane_settings(sampler, size, samples))
                    cell = occluded_samples(ao, samples)
                    hits += cell
                    rays += int(np.count_nonzero(ao != MISS)) * samples
                    missed += int(np.count_nonzero(ao == MISS))
                    worst = max(worst, (cell, (scale, offset, tilt)), key=lambda w: w[0])
    return {"self_hits": hits, "rays": rays, "missed": missed, "worst": worst}


def instance_tilt_row(quick: bool) -> Row:
    """Two-level, a translation-only instance of a plane tilted 1e-3 in its own frame: the case
    the single-level extent share fixed, still open in instances.cl."""
    scales = QUICK_SCALES if quick else SCALES
    kw = dict(samplers=("cosine",), size=16, kinds=("quad", "fan"), tilts=("near-axis 1e-3",), in_object=True)
    now = open_plane(scales, (1.0, 1e4, 1e7), True, **kw)
    applied = instance_extent_applied()
    if not applied:
        with kernel_variant(INSTANCE_EXTENT):
            proposed = open_plane(scales, (1.0, 1e4, 1e7), True, **kw)
    figure = f"{now['self_hits']:,} self-hits / {now['rays']:,} AO rays"
    if not applied:
        figure += f"; with the proposed instances.cl edit {proposed['self_hits']}"
    return Row("contact: open plane AO = 1, two-level, translation-only instance of a plane tilted 1e-3 in its "
               "own frame", figure, "0 self-hits", now["self_hits"] == 0, command=COMMAND,
               notes=("rf_scene_surface's error magnitudes carry RF_EXTENT_SHARE of the triangle's extent, as the "
                      "single level's; without it 31,989 of 2,555,904 AO rays (1.25 %) self-hit" if applied else
                      "rf_scene_surface's error magnitudes lack the triangle's extent (contact.INSTANCE_EXTENT is "
                      "the 3-line edit, measured as a kernel variant)"))


def plane_rows(quick: bool) -> list:
    """Open plane, single- and two-level."""
    scales, offsets = (QUICK_SCALES, QUICK_OFFSETS) if quick else (SCALES, OFFSETS)
    rows = []
    for two_level in (False, True):
        r = plane_grid(scales, offsets, two_level, size=16 if quick else 32)
        where = f"worst {r['worst'][1]}" if r["self_hits"] else ""
        rows.append(Row(
            f"contact: open plane AO = 1, {'two' if two_level else 'single'}-level, scales "
            f"{_label(min(scales))}..{_label(max(scales))}, offsets {_label(min(offsets))}..{_label(max(offsets))}",
            f"{r['self_hits']} self-hits / {r['rays']:,} AO rays ({r['missed']} pixels missed the plane)",
            "0 self-hits, 0 misses", r["self_hits"] == 0 and r["missed"] == 0, command=COMMAND,
            notes="random, axis-aligned and 1e-3 / 1e-6 near-axis tilts; 2-triangle and 8-triangle fan squares; "
                  f"oblique (fibonacci) and grazing (cosine) views; render_tile through prepare_scene. {where}"))
    return rows


def crease_rows(quick: bool) -> tuple:
    """The four creases at three scales, and the two sweeps for the smallest angle."""
    rows = []
    scales = (1.0,) if quick else (1e-6, 1.0, 1e4)
    for deg in CREASES_DEG:
        cases = [crease_case(math.radians(deg), scale=s) for s in scales]
        worst = max(cases, key=lambda c: abs(c["mean"] - c["expected"]) / c["tol"])
        rows.append(Row(
            f"contact: crease {deg:g} deg vs (1 - cos psi) / 2, X0 = 1e-4 L, scales "
            f"{', '.join(_label(s) for s in scales)}",
            f"worst {worst['mean']:.3g} vs {worst['expected']:.3g} (tol {worst['tol']:.2g}, scale {worst['scale']:g})",
            "within 4 se + X0/L", all(c["passed"] for c in cases), command=COMMAND,
            notes="cosine, 16x16 px x 256 samples seen from inside the wedge (_scenes.wedge, L = 1e4 X0)"))
    sweeps = {}
    degrees = SWEEP_DEG[::2] if quick else SWEEP_DEG
    for graded in (False, True):
        cases = [crease_case(math.radians(d), samples=64, size=8, graded=graded) for d in degrees]
        sweeps[graded] = cases
        measured, predicted = smallest_correct(cases), predicted_smallest(cases)
        if graded:
            rows.append(Row(
                "contact: smallest correct crease, graded mesh (cells ~X0/2 near the point)",
                f"{measured:.3g} deg (predicted {predicted:.3g} deg: the origin lift reaches the wall X0 tan psi)",
                "= the prediction", measured == predicted, command=COMMAND,
                notes="below it the AO origin starts above the wall and sees the sky (AO -> 1)"))
        else:
            rows.append(Row(
                "contact: smallest correct crease, 2 triangles a face (1e4 X0 across)",
                f"{measured:.3g} deg (lift reaches the wall at {predicted:.3g} deg)", "<= 1 deg",
                measured is not None and measured <= 1.0, command=COMMAND,
                notes="limited by float32 on 1e4-wide triangles: near hits (t ~ X0 psi) on them come out at t <= 0 "
                      "once X0 psi ~ eps L, and the origin lift carries gamma(8) of the floor triangle's extent"))
    return rows, sweeps


def contact_rows(quick: bool) -> tuple:
    """The box resting on the floor and the leaning plate against float64."""
    results = []
    halves = (5e-3,) if quick else (0.5, 5e-3, 5e-5)
    for offset in CONTACT_OFFSETS:
        for half in halves:
            results.append(compare_line(contact_line(offset, half, samples=64 if quick else 256)))
    worst = max(r["max"] for r in results)
    n = sum(len(r["ours"]) for r in results)
    rows = [Row(f"contact: box resting on a plane, AO across the contact line vs float64 ({n} pixels)",
                f"max |ours - float64| {worst:.4f}, mean {np.mean([r['mean'] for r in results]):.2g}",
                "<= 2/256 per pixel", worst <= 2.0 / 256.0 + 1e-9, command=COMMAND,
                notes=f"offsets {', '.join(f'{o:g}' for o in CONTACT_OFFSETS)}, pixel columns spanning "
                      f"{', '.join(f'+-{h:g}' for h in halves)} around the line; same sample directions, "
                      "reference_pixels of the unmoved scene")]
    scene = prepare_single(leaning_plate(math.radians(LEAN_DEG)))
    distances = PLATE_DISTANCES[::2] if quick else PLATE_DISTANCES
    plate = [plate_case(d, scene=scene, reference=True) for d in distances]
    leak, predicted = leak_distance(plate), predicted_leak()
    clear = [c for c in plate if c["d"] > 2 * predicted]
    off = max(abs(c["ours"] - c["ref"]) for c in clear)
    rows.append(Row(f"contact: plate leaning at {LEAN_DEG:g} deg on the floor, light leaking under it",
                    f"leaks below {leak:.2g} (predicted {predicted:.2g}; the plate is 2 long); beyond 2x that "
                    f"|ours - float64| <= {off:.3f}", "leak = prediction; 0.05 beyond",
                    leak == predicted and off <= 0.05, command=COMMAND,
                    notes="floor points at 4 distances a decade from the contact line, 4x4 px x 64 cosine samples"))
    return rows, results[len(halves) // 2 if not quick else 0], plate, predicted


def _distance(d: float) -> str:
    """A leak distance, or that it is below the swept range."""
    return f"{d:.2g}" if d else f"< {min(PLATE_DISTANCES):.0e}"


def trade_rows(quick: bool) -> tuple:
    """The offset scaled by m: both sides."""
    factors = (1 / 8, 1.0, 8.0) if quick else TRADE_FACTORS
    scales, offsets = (QUICK_SCALES, QUICK_OFFSETS) if quick else (SCALES, OFFSETS)
    trade = [trade_point(m, scales, offsets, size=16 if quick else 24) for m in factors]
    rows = []
    for t in trade:
        chosen = t["factor"] == 1.0
        rows.append(Row(
            f"contact: the offset x {_label(t['factor'])}{' (chosen)' if chosen else ''}: "
            f"gamma({64 * t['factor']:g}) + "
            f"{256 * t['factor']:g} ulps + gamma({8 * t['factor']:g}) of the extent",
            f"{t['self_hits']:,} self-hits / {t['rays']:,} AO rays; leak distance under the 5-degree plate "
            f"{_distance(t['leak'])} (predicted {_distance(t['predicted_leak'])})",
            "0 self-hits" if chosen else "-", t["self_hits"] == 0 if chosen else True, command=COMMAND,
            notes="single-level random and near-axis 1e-3 planes, cosine; measurement-only kernel copy "
                  "(contact.offset_variant)"))
    return rows, trade


def before_rows(quick: bool) -> list:
    """The two bugs this group found, measured on the offset as it was (measurement-only copies)."""
    crease = crease_case(math.radians(30.0), scale=1e-6, samples=64, size=8, variant=FIXED_NEAR_ORIGIN)
    now = crease_case(math.radians(30.0), scale=1e-6, samples=64, size=8)
    scales = (1.0, 1e3) if quick else (1e-2, 1.0, 1e2, 1e4)
    planes = {}
    for name, variant in (("before", NO_EXTENT), ("now", [])):
        with kernel_variant(variant):
            planes[name] = open_plane(scales, (1.0, 1e7), False, samplers=("cosine",), size=16, kinds=("quad",),
                                      tilts=("near-axis 1e-3",))
    return [
        Row("contact: crease 30 deg at scale 1e-6 (wedge 1e-2 across), W&B's fixed 2^-16 step near the origin "
            "(before)", f"AO {crease['mean']:.3f} vs {crease['expected']:.3f}; now {now['mean']:.3f}",
            "now within 4 se", now["passed"], command=COMMAND,
            notes="the fixed step lifted the origin 15 X0, above the wall: light leaked into every crease under "
                  "86 deg in scenes under ~1e-2; now 256 ulps of 2^-20 of the error magnitude (render.cl)"),
        Row("contact: plane 1e-3 from a coordinate plane through the frame's centre, no extent term (before)",
            f"{planes['before']['self_hits']:,} self-hits / {planes['before']['rays']:,} AO rays; now "
            f"{planes['now']['self_hits']}", "now 0", planes["now"]["self_hits"] == 0, command=COMMAND,
            notes="there |u v0| + |v v1| + |w v2| along n is 1e-3 of the triangle: gamma(64) of it is below the "
                  "watertight t error; now gamma(8) of the extent joins it (RF_EXTENT_SHARE, intersect.cl)"),
    ]


def run(quick: bool) -> list:
    """Every row of the group; the full run also writes docs/robustness_contact.png."""
    rows = plane_rows(quick)
    rows.append(instance_tilt_row(quick))
    rows += before_rows(quick)
    crease, _ = crease_rows(quick)
    rows += crease
    contact, line, plate, plate_leak = contact_rows(quick)
    rows += contact
    trade, points = trade_rows(quick)
    rows += trade
    if not quick:
        write_figure(REPO / "docs" / PNG, line, plate, plate_leak, points)
        for row in rows:
            if row.case.startswith("contact: box resting") or row.case.startswith("contact: the offset x 1 "):
                row.figure_png = PNG
    return rows
