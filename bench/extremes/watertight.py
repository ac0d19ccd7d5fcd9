"""Watertightness: no ray gets out of a closed mesh, and none aimed at its inside gets past it.

Issue 11, item 1. A **leak** is a ray that must hit and does not: a ray from inside a
closed mesh, or a ray from outside aimed at a point of its inside. Each is asked four
ways, closest hit by traversal B (``ordered``, the renderer's default) and A
(``skip``), any hit (tmax = inf) by A (the renderer's AO) and B, and Embree is asked
the same float32 rays against the same float32 corners, in robust and default mode
(``embreex.rtcore_scene.EmbreeScene(robust=...)`` sets ``RTC_SCENE_FLAG_ROBUST``).

Meshes are closed only if :func:`open_edges` finds every edge of the float32 corners
the renderer sees shared by exactly two triangles, once each way: an icosphere, a
torus, a cube, and the one closed scene of ../shared/scenes (the teapot; the bunny,
Suzanne and the rooms have open edges). Each is scaled to a bounding radius of
``scale`` and moved to ``offset * OFFSET_AXES`` (all three axes, with digits float32
cannot hold) in float64, for every offset and scale, and then takes the renderer's
path: :meth:`Mesh.from_world` (float32 corners about the float64 box centre),
``build_bvh``, ``upload_meshes``; rays are made in float64 world space and moved into
the mesh's frame in float64, as ``render.kernel_origin`` does, then rounded once.

Rays in each (offset, scale) cell:

* camera inside: ``export_rays`` of cube-map cameras (six 90° faces) at two points of
  a ball inside the mesh, their primary rays and their AO rays (fibonacci, sky: every
  AO ray from the inside must hit), and synthetic rays from that ball aimed at
  vertices, at edge midpoints and in random directions;
* camera outside: ``export_rays`` of cameras beyond the bounding sphere whose whole
  frustum passes through the inner ball, and synthetic rays from there aimed at
  random points of the ball. (AO rays from the outside surface may escape: no leak
  is defined for them.)

Informational rows repeat the icosphere in raw float32 world coordinates
(``upload_scene``, every 4th ray), the path the renderer never takes, to show what the
local frame buys. The figure (docs/robustness_watertight.png) is the grid of leaks by offset and
scale for every mesh, side and path.
"""

import math
import pathlib
import sys
from dataclasses import dataclass, field

import numpy as np

from . import Row

REPO = pathlib.Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from rayfarm.bvh_cache.builders import build_bvh  # noqa: E402
from rayfarm.bvh_cache.reference import intersect_rays_triangles  # noqa: E402
from rayfarm.kernels import render  # noqa: E402
from rayfarm.kernels.settings import RenderSettings, Tile  # noqa: E402
from rayfarm.scene.camera import Camera  # noqa: E402
from rayfarm.scene.mesh import Mesh, load_mesh  # noqa: E402
from tests.conftest import SCENES  # noqa: E402
from tests.kernels import _scenes  # noqa: E402

OFFSETS = (1.0, 1e3, 1e5, 1e6, 1e7)
SCALES = (1e-6, 1e-3, 1.0, 1e3, 1e6)
QUICK_OFFSETS = (1.0, 1e7)
QUICK_SCALES = (1e-6, 1.0, 1e6)
OFFSET_AXES = np.array([1.000123456789, -1.000987654321, 1.000314159265])
# The four ways we ask, then Embree's: (label, kind, traversal).
QUERIES = (("closest B", "closest", "ordered"), ("closest A", "closest", "skip"),
           ("any A", "any", "skip"), ("any B", "any", "ordered"))
EMBREE_QUERIES = ("embree robust closest", "embree robust any", "embree default closest", "embree default any")
RAW_EVERY = 4  # the raw float32 world rows trace every 4th ray of each set
PNG = "robustness_watertight.png"
COMMAND = ".venv/bin/python bench/bench_extremes.py --only watertight"


# ------------------------------------------------------------------- meshes


@dataclass
class ClosedMesh:
    """A closed mesh of bounding radius 1 about its box centre: float64 vertices, int faces."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    ball: tuple = None  # (centre, radius) of a ball inside it, from inner_ball()

    def world(self, scale: float, offset: float) -> np.ndarray:
        """float64 (n, 3, 3) corners scaled by ``scale`` and moved to ``offset * OFFSET_AXES``."""
        return (scale * self.vertices + offset * OFFSET_AXES)[self.faces]


def unit(name, vertices, faces) -> ClosedMesh:
    """A ClosedMesh with its vertices moved to their box centre and scaled to radius 1."""
    v = np.asarray(vertices, dtype=np.float64)
    v = v - 0.5 * (v.min(0) + v.max(0))
    mesh = ClosedMesh(name, v / np.linalg.norm(v, axis=1).max(), np.asarray(faces, dtype=np.int64))
    mesh.ball = inner_ball(mesh.vertices[mesh.faces])
    return mesh


def torus_vf(major=1.0, minor=0.4, around=48, tube=24):
    """A closed torus about the y axis: float64 vertices and faces with shared vertices."""
    u = 2 * np.pi * np.arange(around) / around
    v = 2 * np.pi * np.arange(tube) / tube
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = major + minor * np.cos(vv)
    verts = np.stack([ring * np.cos(uu), minor * np.sin(vv), ring * np.sin(uu)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(around), np.arange(tube), indexing="ij")
    a, b = i * tube + j, ((i + 1) % around) * tube + j
    c, d = ((i + 1) % around) * tube + (j + 1) % tube, i * tube + (j + 1) % tube
    faces = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])
    return verts, faces


def cube_vf():
    """The cube [-1, 1]^3 as 8 vertices and 12 triangles (two per face)."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


def vertices_faces(triangles) -> tuple:
    """Shared vertices and faces of a triangle soup, by exact equality of corners."""
    flat = np.ascontiguousarray(np.asarray(triangles).reshape(-1, 3))
    verts, ids = np.unique(flat, axis=0, return_inverse=True)
    return verts, ids.reshape(-1, 3)


def open_edges(triangles) -> int:
    """Edges of the soup not shared by exactly two triangles, once each way (0 = closed)."""
    _, f = vertices_faces(triangles)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, undirected = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    _, once = np.unique(directed, axis=0, return_counts=True)
    return int(np.count_nonzero(undirected != 2) + np.count_nonzero(once != 1))


def shared_closed_meshes() -> tuple:
    """(ClosedMesh list, note): the closed scenes of ../shared/scenes, checked here."""
    manifest = SCENES / "manifest.json"
    if not manifest.exists():
        return [], f"no shared scenes at {SCENES}: the closed shared scene (teapot) is skipped"
    path = SCENES / "teapot" / "teapot.obj"
    local = load_mesh(path).local
    if open_edges(local):
        return [], f"{path.name} has {open_edges(local)} open edges here: skipped"
    return [unit("teapot", *vertices_faces(local))], ""


def closed_meshes(shared=True) -> tuple:
    """The meshes of the group, each checked closed, and a note on what was skipped."""
    meshes = [unit("icosphere", *_scenes.icosphere_vf(4)), unit("torus", *torus_vf()), unit("cube", *cube_vf())]
    extra, note = shared_closed_meshes() if shared else ([], "")
    for m in meshes + extra:
        assert open_edges(m.vertices[m.faces].astype(np.float32)) == 0, f"{m.name} is not closed"
    return meshes + extra, note


def inner_ball(tris64, n_lines=48, seed=5) -> tuple:
    """(centre, radius): a ball inside the closed mesh, the largest of some candidates.

    Candidates are the midpoints of the inside stretches of random lines through the
    mesh (between crossings 1-2, 3-4, ...), kept where the crossings of three more rays
    are odd too. The radius is a lower bound of the distance to every triangle: per
    triangle the larger of its plane's and its box's distance.
    """
    rng = np.random.default_rng(seed)
    flat = tris64.reshape(-1, 3)
    lo, hi = flat.min(0), flat.max(0)
    far = 2.0 * float(np.linalg.norm(hi - lo)) + 1.0
    o = 0.5 * (lo + hi) + far * _unit_vectors(rng, n_lines)
    d = rng.uniform(lo, hi, (n_lines, 3)) - o
    pts = []
    for sl, t in intersect_rays_triangles(tris64, o, d):
        for i, ts in zip(range(sl.start, sl.stop), t):
            ts = np.sort(ts[np.isfinite(ts)])
            pts += [o[i] + 0.5 * (a + b) * d[i] for a, b in zip(ts[0::2], ts[1::2])]
    pts = np.array(pts)
    pts = pts[_inside(tris64, pts)]
    radius = _clearance(tris64, pts)
    best = int(np.argmax(radius))
    return pts[best], float(radius[best])


def _inside(tris64, pts) -> np.ndarray:
    """Odd crossings along three fixed skew directions (all three must agree)."""
    dirs = np.array([[0.31, 0.87, 0.38], [-0.72, 0.15, 0.68], [0.11, -0.43, 0.9]])
    odd = []
    for d in dirs:
        crossings = np.zeros(len(pts), dtype=np.int64)
        for sl, t in intersect_rays_triangles(tris64, pts, np.broadcast_to(d, pts.shape)):
            crossings[sl] = np.isfinite(t).sum(axis=1)
        odd.append(crossings % 2 == 1)
    return np.logical_and.reduce(odd)


def _clearance(tris64, pts) -> np.ndarray:
    """A lower bound of each point's distance to the surface (see inner_ball)."""
    n = np.cross(tris64[:, 1] - tris64[:, 0], tris64[:, 2] - tris64[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    lo, hi = tris64.min(1), tris64.max(1)
    out = np.empty(len(pts))
    for i, p in enumerate(pts):
        plane = np.abs(np.sum((p - tris64[:, 0]) * n, axis=1))
        box = np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi)), axis=1)
        out[i] = np.maximum(plane, box).min()
    return out


# ---------------------------------------------------------------- placement


@dataclass
class Placed:
    """One mesh in one cell: the renderer's Mesh and scene, and the ball in world space."""

    mesh: object  # rayfarm Mesh (local float32 + float64 centre)
    scene: object  # SceneBuffers from upload_meshes
    centre: np.ndarray  # float64 origin of the kernel's frame
    ball_centre: np.ndarray  # float64 world
    ball_radius: float
    scale: float
    world: np.ndarray  # float64 world corners
    embree: dict = field(default_factory=dict)


def place(cm: ClosedMesh, scale: float, offset: float, with_embree=True) -> Placed:
    """Build and upload ``cm`` at (scale, offset) the renderer's way."""
    world = cm.world(scale, offset)
    mesh = Mesh.from_world(world)
    scene = render.upload_meshes(None, [mesh], [build_bvh(mesh.local)])
    placed = Placed(mesh, scene, np.asarray(mesh.centre), scale * cm.ball[0] + offset * OFFSET_AXES,
                    scale * cm.ball[1], scale, world)
    if with_embree:
        placed.embree = embree_scenes(mesh.local)
    return placed


def embree_scenes(triangles32) -> dict:
    """{'robust': scene, 'default': scene} over the float32 corners; {} without embreex."""
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError:
        return {}
    out = {}
    for mode in ("robust", "default"):
        scene = rtcore_scene.EmbreeScene(robust=mode == "robust")
        TriangleMesh(scene, np.ascontiguousarray(triangles32, dtype=np.float32))
        out[mode] = scene
    return out


def to_frame(placed: Placed, origins64, dirs64) -> tuple:
    """World float64 rays into the kernel's frame, in float64, then float32 (kernel_origin's way)."""
    o = (np.asarray(origins64, dtype=np.float64) - placed.centre).astype(np.float32)
    d = np.asarray(dirs64, dtype=np.float64)
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    return o, d


def _unit_vectors(rng, n) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _in_ball(rng, n, centre, radius) -> np.ndarray:
    return centre + radius * _unit_vectors(rng, n) * rng.uniform(0, 1, (n, 1)) ** (1 / 3)


# --------------------------------------------------------------------- rays


CUBE_FACES = (((1, 0, 0), (0, 1, 0)), ((-1, 0, 0), (0, 1, 0)), ((0, 1, 0), (0, 0, 1)),
              ((0, -1, 0), (0, 0, 1)), ((0, 0, 1), (0, 1, 0)), ((0, 0, -1), (0, 1, 0)))


def camera_rays(placed: Placed, cameras, size: int, seed: int) -> tuple:
    """(primary (o, d), AO (o, d)) that render_tile traces for these cameras, kernel frame."""
    settings = RenderSettings(width=size, height=size, supersampling=1, samples=2, sampler="fibonacci",
                              ao_radius=float("inf"), seed=seed)
    po, pd, ao, ad = [], [], [], []
    for camera in cameras:
        rays = render.export_rays(placed.scene, camera, settings, Tile(0, 0, size, size))
        pd.append(rays["primary_dir"])
        po.append(np.broadcast_to(rays["primary_origin"], rays["primary_dir"].shape))
        ao.append(rays["ao_origin"])
        ad.append(rays["ao_dir"])
    return (np.concatenate(po), np.concatenate(pd)), (np.concatenate(ao), np.concatenate(ad))


def inside_rays(placed: Placed, counts, rng) -> dict:
    """Camera inside: {'primary', 'aimed', 'AO'}: (o, d) in the kernel frame.

    primary: two cube-map cameras in the inner ball (its centre and a point halfway
    out) and ``counts.inside_random`` rays from the ball in random directions; aimed:
    ``counts.inside_aimed`` rays from the ball at vertices (half) and edge midpoints;
    AO: the cameras' AO rays.
    """
    r = placed.ball_radius
    eyes = [placed.ball_centre, placed.ball_centre + 0.5 * r * _unit_vectors(rng, 1)[0]]
    cameras = [Camera(tuple(e), tuple(e + np.array(f)), up, 90.0) for e in eyes for f, up in CUBE_FACES]
    (po, pd), ao_rays = camera_rays(placed, cameras, counts.inside_size, int(rng.integers(1 << 31)))
    o = _in_ball(rng, counts.inside_random, placed.ball_centre, 0.5 * r)
    ro, rd = to_frame(placed, o, _unit_vectors(rng, len(o)))
    o = _in_ball(rng, counts.inside_aimed, placed.ball_centre, 0.5 * r)
    corners = placed.world.reshape(-1, 3)
    mids = 0.5 * (placed.world[:, 0] + placed.world[:, 1])
    k = len(o) // 2
    aim = np.concatenate([corners[rng.integers(0, len(corners), k)], mids[rng.integers(0, len(mids), len(o) - k)]])
    return {"primary": (np.concatenate([po, ro]), np.concatenate([pd, rd])), "aimed": to_frame(placed, o, aim - o),
            "AO": ao_rays}


def outside_rays(placed: Placed, counts, rng) -> tuple:
    """Camera outside: primary (o, d) in the kernel frame, all through the inner ball.

    Two cameras 3 radii from the ball, looking at it with a frustum whose corner rays
    pass within half the ball's radius of its centre; ``n_synthetic`` rays from 3 radii
    away aimed at random points of the ball (sizes from ``counts``).
    """
    n_synthetic, size = counts.outside_synthetic, counts.outside_size
    r, c, dist = placed.ball_radius, placed.ball_centre, 3.0 * placed.scale
    fov = math.degrees(2 * math.atan(0.5 * r / (math.sqrt(2) * dist)))
    cameras = []
    for u in _unit_vectors(rng, 2):
        up = (0.0, 1.0, 0.0) if abs(u[1]) < 0.9 else (1.0, 0.0, 0.0)
        cameras.append(Camera(tuple(c + dist * u), tuple(c), up, fov))
    (po, pd), _ = camera_rays(placed, cameras, size, int(rng.integers(1 << 31)))
    o = c + dist * _unit_vectors(rng, n_synthetic)
    aim = _in_ball(rng, n_synthetic, c, 0.9 * r)
    so, sd = to_frame(placed, o, aim - o)
    return np.concatenate([po, so]), np.concatenate([pd, sd])


# -------------------------------------------------------------------- leaks


def leaks(scene, o, d, embree=None, inside_of=None) -> dict:
    """Rays that should hit and did not, per query: {label: count}, with 'rays': n.

    ``inside_of`` (float64 corners in the rays' frame, for rays that start inside):
    up to ORIGIN_CHECKS of traversal B's leaks have their origins checked, and
    'origins checked' / 'origins not inside' count those that are not strictly inside
    the mesh in float64 (an origin problem, not a traversal one).
    """
    out = {"rays": len(o)}
    for label, kind, traversal in QUERIES:
        if kind == "closest":
            _, leaf, _ = render.closest_hit(scene, o, d, traversal)
            out[label] = int(np.count_nonzero(leaf == render.NO_HIT))
            if inside_of is not None and label == "closest B" and out[label]:
                out.update(origins_not_inside(inside_of, o[leaf == render.NO_HIT][:ORIGIN_CHECKS]))
        else:
            out[label] = int(np.count_nonzero(~render.any_hit(scene, o, d, np.inf, traversal)))
    for mode, es in (embree or {}).items():
        out[f"embree {mode} closest"] = int(np.count_nonzero(es.run(o, d) < 0))
        out[f"embree {mode} any"] = int(np.count_nonzero(es.run(o, d, query="OCCLUDED") < 0))
    return out


ORIGIN_CHECKS = 50  # leaking rays per set and cell whose origins are checked in float64


def origins_not_inside(tris64, origins) -> dict:
    """Of these origins, how many are on or outside the closed mesh in float64 (odd
    crossings on three rays and a positive clearance = strictly inside)."""
    pts = np.asarray(origins, dtype=np.float64)
    inside = _inside(tris64, pts) & (_clearance(tris64, pts) > 0)
    return {"origins checked": len(pts), "origins not inside": int(np.count_nonzero(~inside))}


def raw_world(placed: Placed, o, d) -> tuple:
    """The same rays and corners in float32 world coordinates: (scene, o, d, embree)."""
    tris = placed.world.astype(np.float32)
    scene = render.upload_scene(None, _scenes.soup(tris), build_bvh(tris))
    wo = (o.astype(np.float64) + placed.centre).astype(np.float32)
    return scene, wo, d, embree_scenes(tris)


def add(total: dict, part: dict) -> None:
    """Sum the counts of ``part`` into ``total``."""
    for k, v in part.items():
        total[k] = total.get(k, 0) + v


# ------------------------------------------------------------------ the grid


@dataclass
class Counts:
    """Rays per cell: synthetic rays and camera image edges (inside: 12 views, outside: 2)."""

    inside_random: int
    inside_aimed: int
    inside_size: int
    outside_synthetic: int
    outside_size: int


# Per cell: inside 20,000 primary (19,200 camera) + 20,000 aimed + 38,400 AO; outside 40,000.
FULL = Counts(800, 20_000, 40, 27_200, 80)
QUICK = Counts(200, 1_000, 8, 1_000, 16)


def measure_cell(cm: ClosedMesh, scale, offset, counts: Counts, rng, raw=False) -> dict:
    """{(side, rays, path): leak counts} for one mesh in one (offset, scale) cell."""
    placed = place(cm, scale, offset)
    sets = {("inside", kind): rays for kind, rays in inside_rays(placed, counts, rng).items()}
    sets[("outside", "primary")] = outside_rays(placed, counts, rng)
    out = {}
    local64 = placed.mesh.local.astype(np.float64)
    for (side, kind), (o, d) in sets.items():
        out[(side, kind, "local")] = leaks(placed.scene, o, d, placed.embree, local64 if side == "inside" else None)
        if raw:  # informational: every RAW_EVERY-th ray is enough to show it
            scene, wo, wd, embree = raw_world(placed, o[::RAW_EVERY], d[::RAW_EVERY])
            out[(side, kind, "raw float32")] = leaks(scene, wo, wd, embree)
    return out


def measure(meshes, offsets, scales, counts: Counts, seed=11, raw_for=("icosphere",)) -> dict:
    """{mesh: {(offset, scale): measure_cell(...)}} over the grid."""
    rng = np.random.default_rng(seed)
    return {cm.name: {(off, sc): measure_cell(cm, sc, off, counts, rng, raw=cm.name in raw_for)
                      for off in offsets for sc in scales} for cm in meshes}


# ---------------------------------------------------------------------- rows


def _total(cells: dict, key) -> dict:
    total = {}
    for cell in cells.values():
        if key in cell:
            add(total, cell[key])
    return total


def _ours(t: dict) -> str:
    return " · ".join(f"{label} {t[label]:,}" for label, _, _ in QUERIES)


def _embree(t: dict) -> str:
    if "embree robust closest" not in t:
        return "embreex not installed"
    return " · ".join(f"{mode}: closest {t[f'embree {mode} closest']:,}, any {t[f'embree {mode} any']:,}"
                      for mode in ("robust", "default"))


def _bad_cells(cells: dict, key) -> str:
    """'offset 1e+07 × scale 1e-06: 12' for the cells where any of our queries leaked."""
    bad = [(k, sum(c[key][label] for label, _, _ in QUERIES)) for k, c in cells.items() if key in c]
    bad = [f"offset {off:g} × scale {sc:g}: {n:,}" for (off, sc), n in bad if n]
    return "; ".join(bad[:6]) + (" …" if len(bad) > 6 else "")


RAY_SETS = {  # (side, rays) -> what the row calls them
    ("inside", "primary"): "camera inside, primary rays (cube-map cameras and random directions)",
    ("inside", "aimed"): "camera inside, rays aimed at vertices and edge midpoints",
    ("inside", "AO"): "camera inside, AO rays of the cube-map cameras",
    ("outside", "primary"): "camera outside, primary rays through the inside",
}


def rows_for(results: dict, offsets, scales) -> list:
    """One Row per (mesh, ray set) on the renderer's path, then the raw float32 ones."""
    grid = f"{len(offsets)} offsets ({', '.join(f'{o:g}' for o in offsets)}) × {len(scales)} scales " \
           f"({', '.join(f'{s:g}' for s in scales)})"
    rows = []
    for path in ("local", "raw float32"):
        for name, cells in results.items():
            for (side, kind), what in RAY_SETS.items():
                t = _total(cells, (side, kind, path))
                if t:
                    rows.append(_row(name, what, path, t, _bad_cells(cells, (side, kind, path)), grid, len(cells)))
    return rows


def _row(name, what, path, t: dict, where: str, grid: str, n_cells: int) -> Row:
    """The Row of one mesh and ray set, summed over the grid."""
    n = t["rays"]
    per = {k: _per_million(v, n) for k, v in t.items()}
    bad = sum(t[label] for label, _, _ in QUERIES)
    raw = path != "local"
    notes = f"{n:,} rays over {grid}, {n // n_cells:,} per cell; counts: {_ours(t)}"
    notes += f"; leaks by cell (ours, four queries summed): {where}" if where else ""
    if t.get("origins checked"):
        notes += (f"; of {t['origins checked']:,} leaking rays checked in float64, {t['origins not inside']:,} start "
                  "on or outside the surface (the ray's origin is at fault, not the traversal)")
    if raw:
        notes = "informational: float32 world coordinates, which the renderer never uses; " + notes
    return Row(
        case=f"watertight{' (raw float32 world)' if raw else ''}: {name}, {what}",
        figure=f"leaks per 10⁶ rays: {_ours(per)}",
        threshold="- (informational)" if raw else "0 leaks",
        passed=raw or bad == 0,
        embree=_embree(per) + " (per 10⁶)",
        command=COMMAND,
        notes=notes,
        figure_png=PNG,
    )


def _per_million(count, n):
    return int(round(count * 1e6 / n)) if n else 0


# -------------------------------------------------------------------- figure


def figure(results: dict, offsets, scales, path) -> None:
    """docs/robustness_watertight.png: leaks by offset (rows) and scale (columns), one panel
    per mesh, ray set and path. Each cell: ours, the four queries summed (green 0, red
    otherwise), then Embree robust (R) and default (D), closest and any hit summed."""
    from rayfarm.tradeoff.plot import draw_text, write_png

    panels = [(name, key) for name, cells in results.items() for key in next(iter(cells.values()))]
    panels.sort(key=lambda p: (p[1][2] != "local", list(results).index(p[0])))
    cw, ch, pad, head, left = 64, 46, 20, 42, 56
    pw, ph = left + cw * len(scales), head + ch * len(offsets)
    cols = 4
    canvas = np.full((80 + -(-len(panels) // cols) * (ph + pad), cols * (pw + pad) + pad, 3), 255, dtype=np.uint8)
    draw_text(canvas, pad, 12, "WATERTIGHT - LEAKS BY OFFSET ROWS AND SCALE COLUMNS", scale=3)
    draw_text(canvas, pad, 40, "EACH CELL - OURS WITH FOUR QUERIES SUMMED THEN EMBREE ROBUST R AND DEFAULT D", scale=2)
    draw_text(canvas, pad, 56, "PRIMARY = CAMERAS AND RANDOM DIRECTIONS  AIMED = AT VERTICES AND EDGE MIDPOINTS")
    for i, (name, key) in enumerate(panels):
        x0, y0 = pad + (i % cols) * (pw + pad), 80 + (i // cols) * (ph + pad)
        draw_text(canvas, x0, y0 + 4, f"{name} {key[0]} {key[1]}" + (" F32 WORLD" if key[2] != "local" else ""))
        for j, sc in enumerate(scales):
            draw_text(canvas, x0 + left + j * cw + 4, y0 + head - 14, _exp(sc))
        for r, off in enumerate(offsets):
            y = y0 + head + r * ch
            draw_text(canvas, x0, y + 14, _exp(off))
            for j, sc in enumerate(scales):
                _cell(canvas, x0 + left + j * cw, y, cw, ch, results[name][(off, sc)][key])
    write_png(canvas, path)


def _cell(canvas, x, y, w, h, t: dict) -> None:
    """One grid cell: our leaks, then Embree robust and default."""
    from rayfarm.tradeoff.plot import draw_text

    ours = sum(t[label] for label, _, _ in QUERIES)
    canvas[y + 1:y + h - 1, x + 1:x + w - 1] = (200, 235, 200) if ours == 0 else (245, 170, 160)
    draw_text(canvas, x + 4, y + 4, _short(ours))
    for k, mode in enumerate(("robust", "default")):
        if f"embree {mode} closest" in t:
            e = t[f"embree {mode} closest"] + t[f"embree {mode} any"]
            draw_text(canvas, x + 4, y + 17 + 12 * k, f"{mode[0]} {_short(e)}", colour=(100, 100, 100))


def _exp(x: float) -> str:
    """1e-6, 1e0, 1e7: a power of ten in the bitmap font's characters."""
    return f"1e{int(round(math.log10(x)))}"


def _short(n: int) -> str:
    return str(n) if n < 10_000 else f"{n / 1000:.0f}K"


# ----------------------------------------------------------------------- run


def run(quick: bool) -> list:
    """The group's rows; the full run also writes docs/robustness_watertight.png."""
    meshes, note = closed_meshes()
    offsets, scales = (QUICK_OFFSETS, QUICK_SCALES) if quick else (OFFSETS, SCALES)
    results = measure(meshes, offsets, scales, QUICK if quick else FULL)
    rows = rows_for(results, offsets, scales)
    if not quick:
        figure(results, offsets, scales, REPO / "docs" / PNG)
    else:
        rows = [Row(**{**r.__dict__, "figure_png": ""}) for r in rows]
    if note:
        rows.append(Row("watertight: closed shared scene", "skipped", "-", True, notes=note))
    return rows
