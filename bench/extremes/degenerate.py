"""Degenerate geometry: slivers, needles, 100,000 triangles at one point, coplanar overlaps.

Issue 11, item 4, and the RF_CULL_SCALE loose end. Every scene takes the renderer's path
(:meth:`Mesh.from_world`, ``prepare_scene``, :meth:`PreparedScene.render`). For each:

* **deterministic**: the same frame rendered twice is the same bytes;
* **A = B**: traversal A (``skip``) and B (``ordered``) render the same bytes, and
  :func:`~rayfarm.kernels.render.closest_hit` gives both the same (t, leaf) on rays aimed
  at the scene's triangles (their corners, edge midpoints, random interior points);
* **tile-invariant**: the frame rendered as one tile and as uneven tiles is the same bytes.

Scenes (float64 corners; each on a floor, so AO has something to see):

* **slivers**: triangles of relative area 2 A / l_max^2 from 1e-3 down to 1e-30, half
  with the thin side along an axis through the mesh's centre (float32 can hold them
  exactly there) and half turned at random (float32 collapses the thinnest);
* **needles**: one edge 1e-3 .. 1e-30 of the other two;
* **100,000 at one point**: 100,000 copies of one small triangle lying in the floor (every
  centroid equal: the builder can only split by index), and 100,000 zero-area triangles
  (all corners at one point of the floor), whose image must be the bare floor's, bytes;
* **coplanar overlaps**: four squares in one plane, each triangulated its own way, each
  its own colour, seen from 1e-3 to 1 of their size above: the case where the old closest-hit
  culling let A and B pick different triangles.

**The loader's zero-area rule** (:func:`~rayfarm.scene.mesh.zero_area_mask`): slivers and
needles written to OBJ (repr precision) near the mesh's centre and at offset 1e7 go
through :func:`~rayfarm.scene.mesh.load_mesh`; none that is valid in float64 and in its
float32 local corners may be dropped; decimal-collinear and exactly collinear controls
must be.

**RF_CULL_SCALE** (rayfarm/kernels/intersect.cl): A against B on (t, leaf[, instance]) over
coplanar overlaps (single- and two-level, origins at 1e-2 to 10 from the plane) and the
shared scenes, for the kernel as it is and three measurement-only variants: without the
hit key max(t, leaf box entry) and/or with the scale set to 1.
"""

import math
import pathlib
import sys
import tempfile

import numpy as np

from . import Row
from .contact import MISS, kernel_variant

REPO = pathlib.Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from rayfarm.bvh_cache.builders import build_bvh  # noqa: E402
from rayfarm.bvh_cache.sah import tree_depth  # noqa: E402
from rayfarm.kernels import render  # noqa: E402
from rayfarm.kernels.pipeline import prepare_scene  # noqa: E402
from rayfarm.kernels.settings import RenderSettings, Tile  # noqa: E402
from rayfarm.scene.camera import Camera  # noqa: E402
from rayfarm.scene.instancing import SceneLayout  # noqa: E402
from rayfarm.scene.materials import Material  # noqa: E402
from rayfarm.scene.mesh import Mesh, load_mesh, triangle_areas_x2  # noqa: E402
from tests.conftest import SCENES  # noqa: E402
from tests.kernels import _scenes  # noqa: E402

COMMAND = ".venv/bin/python bench/bench_extremes.py --only degenerate"
RELATIVE_AREAS = (1e-3, 1e-6, 1e-9, 1e-12, 1e-13, 1e-15, 1e-20, 1e-25, 1e-30)
ONE_POINT = 100_000
CULL_SCALE = "#define RF_CULL_SCALE 1.0000152587890625f"
HIT_KEY = "    return t_leaf > t ? t_leaf : t;"
CULL_VARIANTS = {  # name -> measurement-only source edits
    "as built: key max(t, leaf entry), scale 1 + 2^-16": [],
    "key, scale 1": [(CULL_SCALE, "#define RF_CULL_SCALE 1.0f")],
    "no key (triangle t), scale 1 + 2^-16 (before)": [(HIT_KEY, "    return t;")],
    "no key, scale 1": [(HIT_KEY, "    return t;"), (CULL_SCALE, "#define RF_CULL_SCALE 1.0f")],
}
SHARED_SCENES = ("sibenik/sibenik.obj", "teapot/teapot.obj", "cornell-box/CornellBox-Original.obj")


# ------------------------------------------------------------------ geometry


def slivers(rng, n_each: int, centre_line: bool = True, areas=RELATIVE_AREAS) -> np.ndarray:
    """float64 slivers (near-collinear: apex off the middle of the base) of each relative area.

    ``centre_line``: base along x at y = 0 and the apex at +-area in y, so in a mesh whose box
    is symmetric about y = 0 float32 holds every apex exactly; else each turned at random.
    """
    out = []
    for area in areas:
        for i in range(n_each):
            a = np.array([rng.uniform(-4, 3), 0.0, rng.uniform(-4, 4)])
            length = rng.uniform(0.5, 1.0)
            sign = 1.0 if i % 2 == 0 else -1.0
            tri = np.array([a, a + (length, 0.0, 0.0), a + (length / 2, sign * area * length, 0.0)])
            if not centre_line:
                q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
                tri = (tri - tri.mean(axis=0)) @ q.T + tri.mean(axis=0)
            out.append(tri)
    return np.array(out)


def family_areas(n_each: int, areas=RELATIVE_AREAS) -> np.ndarray:
    """The relative area of each triangle :func:`slivers` and :func:`needles` make, in order."""
    return np.repeat(np.asarray(areas, dtype=np.float64), n_each)


def needles(rng, n_each: int, areas=RELATIVE_AREAS) -> np.ndarray:
    """float64 needles: two long edges and a short one ``area`` of them, across y = 0."""
    out = []
    for i, area in enumerate(np.repeat(areas, n_each)):
        a = np.array([rng.uniform(-4, 3), 0.0, rng.uniform(-4, 4)])
        length = rng.uniform(0.5, 1.0)
        sign = 1.0 if i % 2 == 0 else -1.0
        out.append([a, a + (length, 0.0, 0.0), a + (length, sign * area * length, 0.0)])
    return np.array(out)


def floor(half: float = 6.0, y: float = -1.0) -> np.ndarray:
    """The floor under every scene."""
    return np.array(_scenes.floor_square(half, y), dtype=np.float64)


def coincident(n: int = ONE_POINT) -> np.ndarray:
    """``n`` copies of one small triangle lying in the floor's plane: every centroid equal."""
    tri = np.array([[0.0, -1.0, 0.0], [0.3, -1.0, 0.0], [0.0, -1.0, 0.3]])
    return np.repeat(tri[None], n, axis=0)


def point_triangles(n: int = ONE_POINT) -> np.ndarray:
    """``n`` zero-area triangles, every corner at one point of the floor."""
    return np.full((n, 3, 3), (0.1, -1.0, 0.1))


def overlaps(layers: int = 4, half: float = 1.0, rng=None) -> tuple:
    """Coplanar squares (y = 0), each turned and triangulated its own way: (corners, material index)."""
    rng = rng or np.random.default_rng(4)
    tris, index = [], []
    for k in range(layers):
        a = rng.uniform(0, 2 * np.pi)
        c, s = math.cos(a), math.sin(a)
        pts = [(half * (c * x - s * z), 0.0, half * (s * x + c * z)) for x, z in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        quad = _scenes.quad(*pts) if k % 2 == 0 else _scenes.quad(*(pts[1:] + pts[:1]))
        tris += quad
        index += [k] * len(quad)
    return np.array(tris, dtype=np.float64), np.array(index, dtype=np.int32)


LAYER_COLOURS = [Material(f"layer{k}", kd) for k, kd in
                 enumerate([(0.9, 0.2, 0.2), (0.2, 0.9, 0.2), (0.2, 0.2, 0.9), (0.9, 0.9, 0.2)])]


def overlap_mesh(layers: int = 4) -> Mesh:
    """The coplanar overlaps as one mesh, one colour per layer."""
    tris, index = overlaps(layers)
    return Mesh.from_world(tris, material_index=index, materials=LAYER_COLOURS[:layers])


# ------------------------------------------------------------------ checks


def settings(traversal: str = "ordered", size=(40, 30), samples: int = 8, radius: float = 2.0) -> RenderSettings:
    """The frame every degenerate scene is checked on: fibonacci AO, materials, misses at MISS."""
    return RenderSettings(width=size[0], height=size[1], supersampling=2, samples=samples, sampler="fibonacci",
                          ao_radius=radius, traversal=traversal, background=(MISS, MISS, MISS), seed=5)


def frame(prepared, layout, camera, st: RenderSettings, tiles) -> np.ndarray:
    """The supersampled frame assembled from ``tiles``."""
    k = st.supersampling
    image = np.full((st.height * k, st.width * k, 4), np.nan, dtype=np.float32)
    for t in tiles:
        rgba, _ = prepared.render(layout, camera, st, t, 0)
        image[t.y0 * k:(t.y0 + t.h) * k, t.x0 * k:(t.x0 + t.w) * k] = rgba
    return image


def uneven_tiles(width: int, height: int) -> list:
    """A split of the frame into tiles of uneven sizes."""
    xs = sorted({0, 3, 4, width // 2 + 1, width})
    ys = sorted({0, 1, height // 3 + 1, height})
    return [Tile(x0, y0, x1 - x0, y1 - y0) for y0, y1 in zip(ys, ys[1:]) for x0, x1 in zip(xs, xs[1:])]


def image_checks(prepared, layout, camera, st: RenderSettings) -> dict:
    """Determinism, A = B and tile invariance of one view, and the frame itself."""
    whole = [Tile(0, 0, st.width, st.height)]
    b = frame(prepared, layout, camera, st, whole)
    again = frame(prepared, layout, camera, st, whole)
    a = frame(prepared, layout, camera, RenderSettings(**{**st.__dict__, "traversal": "skip"}), whole)
    tiled = frame(prepared, layout, camera, st, uneven_tiles(st.width, st.height))
    return {"deterministic": b.tobytes() == again.tobytes(), "a_equals_b": a.tobytes() == b.tobytes(),
            "a_b_pixels": int(np.count_nonzero(np.any(a != b, axis=-1))),
            "tile_invariant": b.tobytes() == tiled.tobytes(), "image": b,
            "hit_pixels": int(np.count_nonzero(b[..., 0] != MISS))}


def aimed_rays(local32: np.ndarray, n: int, rng, eye) -> tuple:
    """float32 rays in the mesh's frame from ``eye`` (and from random points) at the triangles'
    corners, edge midpoints and random interior points."""
    pick = local32[rng.integers(0, len(local32), n)].astype(np.float64)
    kind = rng.integers(0, 3, n)
    bary = rng.dirichlet((1, 1, 1), n)
    bary[kind == 0] = np.eye(3)[rng.integers(0, 3, np.count_nonzero(kind == 0))]
    bary[kind == 1] = np.array([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])[
        rng.integers(0, 3, np.count_nonzero(kind == 1))]
    target = np.einsum("ij,ijk->ik", bary, pick)
    origin = np.where(rng.random((n, 1)) < 0.5, np.asarray(eye, dtype=np.float64),
                      target + rng.normal(size=(n, 3)) * np.abs(local32).max())
    d = target - origin
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    return origin.astype(np.float32), d.astype(np.float32)


def ray_checks(buffers, o, d, instances=None) -> dict:
    """A against B, and B twice, on (t, leaf, instance) of given rays."""
    kw = dict(instances=instances, with_instance=True)
    b = render.closest_hit(buffers, o, d, traversal="ordered", **kw)
    b2 = render.closest_hit(buffers, o, d, traversal="ordered", **kw)
    a = render.closest_hit(buffers, o, d, traversal="skip", **kw)
    differ = (a[0] != b[0]) | (a[1] != b[1]) | (a[3] != b[3])
    same = all(np.array_equal(x, y) for x, y in zip(b, b2))
    return {"rays": len(o), "a_ne_b": int(np.count_nonzero(differ)), "deterministic": same,
            "hits": int(np.count_nonzero(b[1] != render.NO_HIT))}


# ------------------------------------------------------------------ scenes


def prepare_mesh(mesh: Mesh, keep: dict = None):
    """(PreparedScene, single-level layout) of a mesh; ``keep['bvh']`` gets its BVH."""
    def bvh_for(m):
        bvh = build_bvh(m.local)
        if keep is not None:
            keep["bvh"] = bvh
        return bvh

    # the seed layout: A against B is what these cases measure
    return prepare_scene(None, [mesh], bvh_for, bvh_layout="seed"), SceneLayout.single(mesh.content_hash())


FLOOR_CAMERA = Camera((0.5, 3.0, 6.0), (0.0, -0.5, 0.0), (0.0, 1.0, 0.0), 60.0)


def scene_case(name: str, mesh: Mesh, camera: Camera, n_rays: int, rng, st: RenderSettings = None) -> dict:
    """Image and ray checks of one degenerate scene, and its tree depth."""
    keep = {}
    prepared, layout = prepare_mesh(mesh, keep)
    out = image_checks(prepared, layout, camera, st or settings())
    eye = np.asarray(camera.position, dtype=np.float64) - np.asarray(mesh.centre)
    o, d = aimed_rays(mesh.local, n_rays, rng, eye)
    out.update({f"ray_{k}": v for k, v in ray_checks(prepared.buffers, o, d).items()})
    out.update(name=name, triangles=len(mesh), depth=tree_depth(keep["bvh"].nodes))
    return out


def with_floor(tris64) -> Mesh:
    """A mesh of ``tris64`` above the floor."""
    return Mesh.from_world(np.concatenate([floor(), np.asarray(tris64, dtype=np.float64)]))


def overlap_views() -> list:
    """Cameras over the coplanar overlaps, 1e-3 to 10 of their half-size above the plane."""
    return [Camera((0.1, h, 0.2), (0.1 + h, 0.0, 0.2 + 0.5 * h), (0.0, 1.0, 0.0), 60.0)
            for h in (1e-3, 1e-2, 1e-1, 1.0)]


def degenerate_cases(quick: bool, rng) -> list:
    """Every scene's checks (one dict each)."""
    n_each, n_rays = (4, 4000) if quick else (24, 40000)
    point = 10_000 if quick else ONE_POINT
    cases = [
        scene_case("slivers, thin side on the centre line", with_floor(slivers(rng, n_each)), FLOOR_CAMERA, n_rays,
                   rng),
        scene_case("slivers, turned at random", with_floor(slivers(rng, n_each, centre_line=False)), FLOOR_CAMERA,
                   n_rays, rng),
        scene_case("needles", with_floor(needles(rng, n_each)), FLOOR_CAMERA, n_rays, rng),
        # a ray at the stack ties with every copy and tests them all: few rays
        scene_case(f"{point:,} copies of one triangle in the floor", with_floor(coincident(point)), FLOOR_CAMERA,
                   n_rays // 100, rng),
    ]
    bare = scene_case("the bare floor", Mesh.from_world(floor()), FLOOR_CAMERA, n_rays // 4, rng)
    dots = scene_case(f"{point:,} zero-area triangles at one point of the floor", with_floor(point_triangles(point)),
                      FLOOR_CAMERA, n_rays // 100, rng)  # each ray at the point walks all of them
    dots["same_as_bare_floor"] = dots["image"].tobytes() == bare["image"].tobytes()
    cases.append(dots)
    mesh = overlap_mesh()
    views = overlap_views()[::3] if quick else overlap_views()
    for camera in views:
        case = scene_case(f"coplanar overlaps, camera {camera.position[1]:g} above", mesh, camera, n_rays // 4, rng)
        cases.append(case)
    return cases


def case_row(case: dict) -> Row:
    """One scene's row: all of its checks."""
    checks = ["deterministic", "a_equals_b", "tile_invariant", "ray_deterministic"]
    ok = all(case[c] for c in checks) and case["ray_a_ne_b"] == 0 and case.get("same_as_bare_floor", True)
    extra = ""
    if "same_as_bare_floor" in case:
        extra = f"; image {'=' if case['same_as_bare_floor'] else '!='} the bare floor's"
    figure = (f"A=B {'yes' if case['a_equals_b'] else 'no (%d px)' % case['a_b_pixels']}, tiles "
              f"{'yes' if case['tile_invariant'] else 'no'}, repeat {'yes' if case['deterministic'] else 'no'}; "
              f"rays A!=B {case['ray_a_ne_b']}/{case['ray_rays']:,}{extra}")
    return Row(f"degenerate: {case['name']}", figure, "bit-identical; 0 rays A!=B", ok, command=COMMAND,
               notes=f"{case['triangles']:,} triangles, tree depth {case['depth']}, {case['hit_pixels']} of "
                     f"{case['image'].shape[0] * case['image'].shape[1]} subpixels hit; rays at corners, edge "
                     "midpoints and interiors")


# ------------------------------------------------------------------ RF_CULL_SCALE


def rays_at_plane(n: int, height: float, half: float, rng) -> tuple:
    """float32 rays from ``height`` above the plane y = 0 down at random points of it near below."""
    o = np.c_[rng.uniform(-half / 2, half / 2, n), np.full(n, height), rng.uniform(-half / 2, half / 2, n)]
    target = o + np.c_[rng.normal(size=n) * 2 * height, np.full(n, -height), rng.normal(size=n) * 2 * height]
    d = target - o
    return o.astype(np.float32), (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def instanced_overlaps(rng, count: int = 6):
    """Two-level: the overlaps' layers as separate meshes, ``count`` coplanar instances in a tilted
    plane; returns (PreparedScene, layout, plane rotation)."""
    from rayfarm.scene.instancing import layout_for

    q, _ = np.linalg.qr(np.random.default_rng(9).normal(size=(3, 3)))
    q = q * np.sign(np.linalg.det(q))
    tris, index = overlaps(3, half=10.0)
    meshes = [Mesh.from_world(tris[index == k]) for k in range(3)]
    items = []
    for k in range(count):
        a = rng.uniform(0, 2 * np.pi)
        turn = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        shift = np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)])
        items.append((k % 3, np.hstack([q @ turn, (q @ shift)[:, None]])))
    layout = layout_for([m.content_hash() for m in meshes], {0: items}, force_two_level=True)
    return prepare_scene(None, meshes, lambda m: build_bvh(m.local), bvh_layout="seed"), layout, q


def shared_rays(mesh: Mesh, n: int, rng) -> tuple:
    """float32 rays in a shared mesh's frame: origins in its box, half aimed at its triangles."""
    local = mesh.local.astype(np.float64)
    lo, hi = local.reshape(-1, 3).min(axis=0), local.reshape(-1, 3).max(axis=0)
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    half = n // 2
    pick = local[rng.integers(0, len(local), half)]
    d[:half] = np.einsum("ij,ijk->ik", rng.dirichlet((1, 1, 1), half), pick) - o[:half]
    return o.astype(np.float32), (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def cull_fixtures(quick: bool, rng) -> dict:
    """The scenes and rays every variant is measured on (built once)."""
    n = 5000 if quick else 80000
    tris, index = overlaps(4, half=100.0)
    big = Mesh.from_world(tris, material_index=index, materials=LAYER_COLOURS)
    single = prepare_mesh(big)[0]
    single_rays = [rays_at_plane(n, h, 100.0, rng) for h in (1e-3, 1e-2, 1e-1, 1.0)]
    two_level, layout, q = instanced_overlaps(rng)
    frames = []
    for h in (1e-2, 1e-1, 1.0, 10.0):
        eye = q @ np.array([rng.uniform(-2, 2), h, rng.uniform(-2, 2)])
        camera = Camera(tuple(eye), tuple(eye - q[:, 1]), tuple(q[:, 0]), 60.0)
        instances, _ = two_level.frame_setup(layout, 0, camera)
        _, d = rays_at_plane(n, h, 2.0, rng)
        o = rng.normal(size=d.shape) * h * 0.3  # camera-relative: near the camera at 0
        frames.append((instances, o.astype(np.float32), (d.astype(np.float64) @ q.T).astype(np.float32)))
    shared = []
    if (SCENES / "manifest.json").exists():
        for name in SHARED_SCENES[-1:] if quick else SHARED_SCENES:
            mesh = load_mesh(SCENES / name)
            shared.append((name, prepare_mesh(mesh)[0], *shared_rays(mesh, 4 * n, rng)))
    image = prepare_mesh(overlap_mesh())[0]
    return {"single": single, "single_rays": single_rays, "two_level": two_level, "frames": frames,
            "shared": shared, "image": image, "views": overlap_views()}


def cull_measure(fix: dict, variant) -> dict:
    """A != B counts for one kernel variant on every fixture."""
    out = {"single": [0, 0], "two_level": [0, 0], "shared": [0, 0], "pixels": [0, 0]}
    with kernel_variant(variant):
        for o, d in fix["single_rays"]:
            r = ray_checks(fix["single"].buffers, o, d)
            out["single"][0] += r["a_ne_b"]
            out["single"][1] += r["rays"]
        for instances, o, d in fix["frames"]:
            r = ray_checks(fix["two_level"].buffers, o, d, instances)
            out["two_level"][0] += r["a_ne_b"]
            out["two_level"][1] += r["rays"]
        for _, prepared, o, d in fix["shared"]:
            r = ray_checks(prepared.buffers, o, d)
            out["shared"][0] += r["a_ne_b"]
            out["shared"][1] += r["rays"]
        layout = SceneLayout.single("overlaps")
        for camera in fix["views"]:
            st = settings()
            b = frame(fix["image"], layout, camera, st, [Tile(0, 0, st.width, st.height)])
            a = frame(fix["image"], layout, camera, RenderSettings(**{**st.__dict__, "traversal": "skip"}),
                      [Tile(0, 0, st.width, st.height)])
            out["pixels"][0] += int(np.count_nonzero(np.any(a != b, axis=-1)))
            out["pixels"][1] += a.shape[0] * a.shape[1]
    return out


# ------------------------------------------------------------------ the loader


def old_rule(t64: np.ndarray, local32: np.ndarray) -> np.ndarray:
    """The zero-area rule before this suite: area <= 1e-12 of the longest edge squared (float64),
    or exactly collinear float32 local corners."""
    edges = np.stack([t64[:, 1] - t64[:, 0], t64[:, 2] - t64[:, 1], t64[:, 0] - t64[:, 2]], axis=1)
    longest_sq = (edges * edges).sum(axis=2).max(axis=1)
    return (triangle_areas_x2(t64) <= 1e-12 * longest_sq) | (triangle_areas_x2(local32) == 0.0)


def collinear_controls(rng, n: int) -> np.ndarray:
    """Triangles the loader must drop: corners on a line in decimals (not exactly in binary),
    exactly on a line, and with a repeated corner."""
    out = []
    for i in range(n):
        a, step = np.round(rng.uniform(-3, 3, 3), 1), np.round(rng.uniform(0.1, 0.9, 3), 1)
        out.append([a, a + step, a + 3 * step])  # decimal-collinear: 0.1 is not a binary fraction
        b = np.array([i * 0.25, 1.0, -2.0])
        out.append([b, b + (0.5, 0.25, 0.0), b + (1.0, 0.5, 0.0)])  # exactly collinear
        out.append([b, b, b + (1.0, 0.5, 0.25)])  # a repeated corner
    return np.array(out, dtype=np.float64)


# A sliver turned at random has float64 corners rounded by ~1e-16 of their size (coordinates
# up to 5 here): thinner than 1e-20 its thin side is rounding, not geometry, and from 1e-12
# up it is geometry; in between (1e-15, 1e-13 here) either answer is right.
MUST_DROP_BELOW, MUST_KEEP_FROM = 1e-20, 1e-12
KEEP, DROP, EITHER = 0, 1, 2


def loader_family(name: str, tris64: np.ndarray, expect: np.ndarray) -> dict:
    """One family through an OBJ file and load_mesh, beside a real triangle (y from -1 to 1, so
    the box is symmetric about y = 0) that keeps the mesh non-empty. ``expect`` is KEEP, DROP
    or EITHER per triangle by construction; a KEEP whose float32 local corners are collinear
    is expected dropped (the renderer sees no area there) and counted apart."""
    from rayfarm.scene.mesh import box_centre, zero_area_mask

    shift = np.array([tris64[..., 0].mean(), 0.0, tris64[..., 2].mean()])
    anchor = np.array([[[-5.0, -1.0, -5.0], [5.0, 1.0, -5.0], [0.0, 0.0, 5.0]]]) + shift
    tris = np.concatenate([tris64, anchor])
    with tempfile.TemporaryDirectory() as tmp:
        path = _scenes.write_soup_obj(pathlib.Path(tmp) / "family.obj", tris)
        mesh = load_mesh(path)
    local32 = (tris - np.asarray(box_centre(tris))).astype(np.float32)
    dropped = zero_area_mask(tris, local32)[:-1]  # what load_mesh decided, triangle by triangle
    t64, local32 = tris[:-1], local32[:-1]
    f32_collinear = (triangle_areas_x2(local32) == 0.0) & (expect == KEEP)
    wrong = ((expect == KEEP) & ~f32_collinear & dropped) | ((expect == DROP) & ~dropped)
    return {"name": name, "n": len(t64), "dropped": int(dropped.sum()),
            "load_mesh_dropped": mesh.stats.zero_area_dropped,
            "wrong": int(wrong.sum()), "either": int(np.count_nonzero(expect == EITHER)),
            "must_drop": int(np.count_nonzero(expect == DROP)), "f32_collinear": int(f32_collinear.sum()),
            "old_dropped": int(np.count_nonzero(old_rule(t64, local32))),
            "old_wrong_keep": int(np.count_nonzero((expect == KEEP) & ~f32_collinear & old_rule(t64, local32)))}


def loader_cases(quick: bool, rng) -> list:
    """The families: valid slivers and needles (near the centre, and 1e7 away along x and z),
    slivers turned at random, and collinear controls."""
    n_each = 2 if quick else 8
    far = np.array([1e7, 0.0, 1e7])
    areas = family_areas(n_each)
    keep = np.full(len(areas), KEEP)
    turned = np.where(areas < MUST_DROP_BELOW, DROP, np.where(areas >= MUST_KEEP_FROM, KEEP, EITHER))
    controls = collinear_controls(rng, 3 * n_each)
    return [
        loader_family("slivers, relative area 1e-3..1e-30, thin side on the centre line", slivers(rng, n_each), keep),
        loader_family("the same slivers 1e7 away along x and z", slivers(rng, n_each) + far, keep),
        loader_family("needles, short edge 1e-3..1e-30", needles(rng, n_each), keep),
        loader_family("slivers turned at random", slivers(rng, n_each, centre_line=False), turned),
        loader_family("collinear controls (decimal, exact, repeated corner)", controls,
                      np.full(len(controls), DROP)),
    ]


def loader_row(case: dict) -> Row:
    """One family's row: no valid triangle dropped, no invalid one kept."""
    ok = case["wrong"] == 0 and case["dropped"] == case["load_mesh_dropped"]
    either = f", {case['either']} within rounding either way" if case["either"] else ""
    return Row(f"degenerate: loader zero-area rule, {case['name']}",
               f"dropped {case['dropped']} of {case['n']}, {case['wrong']} wrongly ({case['must_drop']} must go"
               f"{either}, {case['f32_collinear']} collinear only in float32 local corners); the old 1e-12 rule "
               f"dropped {case['old_dropped']}, {case['old_wrong_keep']} of them valid", "0 wrong", ok,
               command=COMMAND, notes="written with repr() to OBJ and read by load_mesh; rayfarm/scene/mesh.py "
                                      "decimal_noise")


# ------------------------------------------------------------------ rows


def cull_rows(quick: bool, rng) -> list:
    """A against B for the kernel as built and the three measurement-only variants."""
    fix = cull_fixtures(quick, rng)
    shared = ", ".join(name.split("/")[-1] for name, *_ in fix["shared"]) or "none (no ../shared)"
    rows = []
    for name, variant in CULL_VARIANTS.items():
        m = cull_measure(fix, variant)
        built = not variant
        figure = "; ".join(f"{label} {m[key][0]:,}/{m[key][1]:,}" for key, label in
                           (("single", "single-level rays"), ("two_level", "two-level rays"),
                            ("shared", "shared-scene rays"), ("pixels", "overlap subpixels")))
        rows.append(Row(f"degenerate: RF_CULL_SCALE, A != B, {name}", figure, "0 everywhere" if built else "-",
                        all(v[0] == 0 for v in m.values()) if built else True, command=COMMAND,
                        notes=f"coplanar overlaps 1e-3..1 of their size below the origin (single-level: 100-wide "
                              f"squares; two-level: 6 instances in a tilted plane, camera-relative origins near 0); "
                              f"shared: {shared}; subpixels of 4 views of the overlaps, 80x60 each"))
    return rows


def run(quick: bool) -> list:
    """Every row of the group."""
    rng = np.random.default_rng(11)
    rows = [case_row(case) for case in degenerate_cases(quick, rng)]
    rows += [loader_row(case) for case in loader_cases(quick, rng)]
    rows += cull_rows(quick, rng)
    return rows
