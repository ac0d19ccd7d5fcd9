"""Edges and vertices: rays aimed exactly at the shared edges and vertices of a closed mesh.

Issue 11, item 3. Every ray here has one right answer: its first hit is the vertex
or edge point it is aimed at, on one of the triangles that contain that point (the
*incident* triangles), at the t it is aimed at. Per ray and query we count:

* a **miss**: no hit (closest hit by B ``ordered`` and A ``skip``; any hit by A and B
  with tmax = inf);
* a **wrong hit** (closest hit): a triangle that is not incident, or t off by more
  than the float32 reach (the ray slipped through the edge and hit something else,
  or hit something that is not there);
* **double counts**: how many incident triangles the triangle test itself accepts.
  Closest and any hit return one hit whatever, so this is informational: the
  watertight test (Woop et al. 2013) counts an edge function of exactly 0 as inside
  for both neighbours, so a ray exactly through an edge in float32 is accepted by both
  triangles. It is measured by splitting the mesh into classes of triangles that
  share no vertex (greedy colouring), one scene per class: the incident triangles of
  one feature sit in different classes, and each class's closest hit says whether its
  incident triangle accepted the ray.

Embree (embreex, robust and default mode) is asked the same float32 rays against the
same float32 corners: misses, wrong hits and double counts. Embree's interval is
[tnear = 0, tfar], ours (0, tmax]: a ray that starts on the surface hits it at t = 0
in Embree, which is counted as a wrong hit and named ("at t = 0").

Ray sets (every mesh through the renderer's path, ``Mesh.from_world`` and
``upload_meshes``, placed at the origin so the float32 aim is exact in the kernel's
frame):

* at vertices and at edge points (midpoints and random points along each edge), from
  inside (origins in a ball inside the mesh) and from outside (beyond the point, on
  the line from the ball's centre), for an icosphere, the cube [-1, 1]^3 and a rotated
  cube (generic float32 corners);
* axis-parallel rays with +0 and -0 in their zero components: a grid of origins
  through the cube's faces, edges and corners (inside, on and outside), the exact
  answer known in float32 (hit t, or a miss where the ray leaves or never meets it);
  and rays along x, y, z through the icosphere's vertices, from inside and outside;
* grazing rays: exact float32 rays that cross the cube's face diagonals (the edge the
  two triangles of a face share) and its boundary edges at angles 2^-2 .. 2^-21 to the
  face, from inside and outside, with ±0 components; and rays along the icosphere's
  edges at 1e-1 .. 1e-3 rad to both faces, from inside and outside;
* AO from a crease: the AO rays render_tile traces from primary hits exactly on the
  exact cube's inside edges and corners (camera at its centre): all must hit.
"""

import math
from dataclasses import dataclass

import numpy as np

from . import Row
from .watertight import QUERIES, ClosedMesh, cube_vf, embree_scenes, leaks, place, unit, vertices_faces
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.kernels import render
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from rayfarm.scene.mesh import Mesh
from tests.kernels import _scenes

CLOSEST = (("closest B", "ordered"), ("closest A", "skip"))
ANY = (("any A", "skip"), ("any B", "ordered"))
T_REACH = 1e-4  # |t - t_aimed| / t_aimed allowed: far above float32 rounding, far below any other triangle
COMMAND = ".venv/bin/python bench/bench_extremes.py --only edges"
GRAZE_K = (2, 6, 10, 14, 18, 21)  # cube grazing angles 2^-k
GRAZE_THETA = (1e-1, 1e-2, 1e-3)  # icosphere grazing angles (rad)


@dataclass
class Aimed:
    """Rays with one right answer: float32 (o, d), the aimed t (inf: must miss), and the
    incident triangles (n, k) of input indices, -1 padded."""

    o: np.ndarray
    d: np.ndarray
    t: np.ndarray
    incident: np.ndarray

    def __len__(self):
        return len(self.o)

    @staticmethod
    def join(parts) -> "Aimed":
        """One Aimed of several (incident padded to the widest)."""
        k = max(p.incident.shape[1] for p in parts)
        pad = [np.pad(p.incident, ((0, 0), (0, k - p.incident.shape[1])), constant_values=-1) for p in parts]
        return Aimed(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("o", "d", "t")),
                     np.concatenate(pad))


# ----------------------------------------------------------------- geometry


@dataclass
class Target:
    """A mesh in the kernel's frame: its scene, float32 corners, shared vertices and
    faces, and the incidence of vertices and edges."""

    name: str
    scene: object
    local: np.ndarray  # float32 (n, 3, 3), input order (= the device's ``tri``)
    verts: np.ndarray  # float64 of the float32 shared vertices
    faces: np.ndarray
    ball: tuple  # (centre, radius) inside, local frame

    def vertex_fans(self) -> np.ndarray:
        """(n_verts, k) incident faces per vertex, -1 padded."""
        rows = [[] for _ in range(len(self.verts))]
        for f, tri in enumerate(self.faces):
            for v in tri:
                rows[v].append(f)
        return _pad(rows)

    def edges(self) -> tuple:
        """(edges (m, 2) vertex indices, incident (m, 2) faces) of the closed mesh."""
        directed = np.concatenate([self.faces[:, [0, 1]], self.faces[:, [1, 2]], self.faces[:, [2, 0]]])
        face = np.tile(np.arange(len(self.faces)), 3)
        key = np.sort(directed, axis=1)
        order = np.lexsort((key[:, 1], key[:, 0]))
        key, face = key[order], face[order]
        return key[0::2], np.stack([face[0::2], face[1::2]], axis=1)


def _pad(rows) -> np.ndarray:
    k = max(len(r) for r in rows)
    return np.array([r + [-1] * (k - len(r)) for r in rows], dtype=np.int64)


def target(cm: ClosedMesh) -> Target:
    """``cm`` at scale 1 about the origin, through Mesh.from_world and upload_meshes."""
    placed = place(cm, 1.0, 0.0, with_embree=False)
    verts, faces = vertices_faces(placed.mesh.local)
    centre = np.asarray(placed.mesh.centre)
    return Target(cm.name, placed.scene, placed.mesh.local, verts.astype(np.float64), faces,
                  (cm.ball[0] - centre, cm.ball[1]))


def exact_cube() -> Target:
    """The cube [-1, 1]^3 with its corners exact in float32 (local frame = world)."""
    v, f = cube_vf()
    mesh = Mesh.from_world(v[f], centre=(0.0, 0.0, 0.0))
    scene = render.upload_meshes(None, [mesh], [build_bvh(mesh.local)])
    verts, faces = vertices_faces(mesh.local)
    return Target("cube", scene, mesh.local, verts.astype(np.float64), faces, (np.zeros(3), 1.0))


def meshes() -> list:
    """The convex closed meshes of the aim tests: icosphere, exact cube, rotated cube."""
    q, _ = np.linalg.qr(np.random.default_rng(4).normal(size=(3, 3)))
    v, f = cube_vf()
    return [target(unit("icosphere", *_scenes.icosphere_vf(3))), exact_cube(),
            target(unit("rotated cube", v @ q.T, f))]


# --------------------------------------------------------------------- rays


def _aim(points, origins, incident) -> Aimed:
    """Rays o -> p with d = p - o (float64, rounded once), so the aimed t is 1."""
    o = np.asarray(origins, dtype=np.float32)
    d = (np.asarray(points, dtype=np.float64) - o.astype(np.float64)).astype(np.float32)
    return Aimed(o, d, np.ones(len(o)), incident)


def _from_inside(tg: Target, points, incident, rng) -> Aimed:
    """Rays from random points of the inner ball (half its radius) to ``points``."""
    c, r = tg.ball
    u = rng.normal(size=(len(points), 3))
    u *= (0.5 * r * rng.uniform(0, 1, (len(points), 1)) ** (1 / 3)) / np.linalg.norm(u, axis=1, keepdims=True)
    return _aim(points, c + u, incident)


def _from_outside(tg: Target, points, incident, rng) -> Aimed:
    """Rays to ``points`` from beyond them, on lines from random points of the inner ball:
    on a convex mesh the line leaves the solid at the point, so nothing comes first."""
    c, r = tg.ball
    u = rng.normal(size=(len(points), 3))
    inner = c + 0.5 * r * u / np.linalg.norm(u, axis=1, keepdims=True)
    away = points - inner
    origins = points + away / np.linalg.norm(away, axis=1, keepdims=True) * rng.uniform(0.5, 2.0, (len(points), 1))
    return _aim(points, origins, incident)


def vertex_rays(tg: Target, per_vertex: int, rng) -> dict:
    """{'inside', 'outside'}: ``per_vertex`` rays at every vertex from each side."""
    fans = tg.vertex_fans()
    idx = np.repeat(np.arange(len(tg.verts)), per_vertex)
    pts = tg.verts[idx]
    return {"inside": _from_inside(tg, pts, fans[idx], rng), "outside": _from_outside(tg, pts, fans[idx], rng)}


def edge_rays(tg: Target, per_edge: int, rng) -> dict:
    """{'inside', 'outside'}: rays at each edge's midpoint and at ``per_edge - 1`` random
    points in its middle 80 %, from each side."""
    edges, incident = tg.edges()
    idx = np.repeat(np.arange(len(edges)), per_edge)
    s = rng.uniform(0.1, 0.9, len(idx))
    s[::per_edge] = 0.5
    a, b = tg.verts[edges[idx, 0]], tg.verts[edges[idx, 1]]
    pts = a + s[:, None] * (b - a)
    return {"inside": _from_inside(tg, pts, incident[idx], rng), "outside": _from_outside(tg, pts, incident[idx], rng)}


def _signed_zero_variants(d: np.ndarray) -> np.ndarray:
    """Every choice of +0 / -0 for the zero components of each row of float32 ``d``: (n·2^z, 3)."""
    out = []
    for row in d:
        zeros = np.flatnonzero(row == 0)
        for bits in range(1 << len(zeros)):
            r = row.copy()
            for j, axis in enumerate(zeros):
                r[axis] = -0.0 if bits >> j & 1 else 0.0
            out.append(r)
    return np.array(out, dtype=np.float32)


def cube_axis_rays(cube: Target) -> Aimed:
    """Axis-parallel rays through the exact cube from a grid through its faces, edges and
    corners, with every ±0 choice: the float32-exact answer (t or inf)."""
    g = np.array([-2.0, -1.0, -0.5, 0.0, 0.25, 1.0, 2.0])
    pts = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    base = np.array([s * np.eye(3)[a] for a in range(3) for s in (1.0, -1.0)], dtype=np.float32)
    dirs = _signed_zero_variants(base)
    o = np.repeat(pts, len(dirs), axis=0).astype(np.float32)
    d = np.tile(dirs, (len(pts), 1))
    t, incident = _cube_axis_answer(cube, o.astype(np.float64), d.astype(np.float64))
    return Aimed(o, d, t, incident)


def _cube_axis_answer(cube: Target, o, d) -> tuple:
    """First t > 0 where an axis-parallel ray meets a face of [-1, 1]^3 across its path
    (faces it runs in are coplanar: no hit), and the triangles containing that point."""
    axis = np.argmax(np.abs(d), axis=1)
    n = np.arange(len(o))
    s = d[n, axis]
    oa = o[n, axis]
    others = np.abs(o).copy()
    others[n, axis] = 0.0
    cand = np.stack([(1.0 - oa) * s, (-1.0 - oa) * s], axis=1)
    cand[cand <= 0] = np.inf
    t = np.where(others.max(axis=1) <= 1.0, cand.min(axis=1), np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    return t, _containing(cube, p, np.isfinite(t))


def _containing(tg: Target, p, which) -> np.ndarray:
    """(n, k) triangles whose closure contains p (float64 barycentrics within 1e-12), -1 padded."""
    tris = tg.local.astype(np.float64)
    rows = []
    for i, q in enumerate(p):
        if not which[i]:
            rows.append([])
            continue
        v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
        nrm = np.cross(e1, e2)
        inplane = np.abs(np.sum((q - v0) * nrm, axis=1)) <= 1e-12 * np.linalg.norm(nrm, axis=1)
        rel = q - v0
        g = np.stack([np.sum(e1 * e1, 1), np.sum(e1 * e2, 1), np.sum(e2 * e2, 1)], 1)
        b1, b2 = np.sum(rel * e1, 1), np.sum(rel * e2, 1)
        det = g[:, 0] * g[:, 2] - g[:, 1] ** 2
        u = (g[:, 2] * b1 - g[:, 1] * b2) / det
        v = (g[:, 0] * b2 - g[:, 1] * b1) / det
        ok = inplane & (u >= -1e-12) & (v >= -1e-12) & (u + v <= 1 + 1e-12)
        rows.append(list(np.flatnonzero(ok)))
    return _pad(rows + [[-1]])[:-1]


def sphere_axis_rays(tg: Target) -> dict:
    """{'inside', 'outside'}: rays along ±x, ±y, ±z (every ±0 choice) exactly through each
    vertex v with |v_axis| >= 0.5: from the plane axis = 0 and from axis = ±2."""
    fans = tg.vertex_fans()
    out = {"inside": [], "outside": []}
    for axis in range(3):
        for i in np.flatnonzero(np.abs(tg.verts[:, axis]) >= 0.5):
            v = tg.verts[i].astype(np.float32)
            s = np.float32(np.sign(v[axis]))
            for side, start, sign in (("inside", 0.0, s), ("outside", 2.0 * s, -s)):
                o = v.copy()
                o[axis] = start
                d = np.zeros(3, dtype=np.float32)
                d[axis] = sign
                dirs = _signed_zero_variants(d[None])
                t = abs(float(v[axis]) - float(start))
                out[side].append(Aimed(np.tile(o, (len(dirs), 1)), dirs, np.full(len(dirs), t),
                                       np.tile(fans[i], (len(dirs), 1))))
    return {side: Aimed.join(parts) for side, parts in out.items()}


def cube_graze_rays(cube: Target) -> dict:
    """{'inside', 'outside'}: exact float32 rays reaching a face diagonal or a boundary edge
    of the exact cube at t = 1, at angles 2^-k to the face(s), every ±0 choice.

    From outside d = w - δ n (o = p - d is above the face); from inside
    d = (±w + δ n) / 8 with the sign that puts o strictly inside the cube.
    """
    out = {"inside": [], "outside": []}
    for p, w, n, incident in _cube_features(cube):
        for k in GRAZE_K:
            delta = 2.0**-k
            inward = [0.125 * (sw * w + delta * n) for sw in (1.0, -1.0)]
            d_in = next(d for d in inward if np.all(np.abs(p - d) < 1.0))
            for side, d in (("inside", d_in), ("outside", w - delta * n)):
                dirs = _signed_zero_variants(d.astype(np.float32)[None])
                o = (p[None] - dirs.astype(np.float64)).astype(np.float32)
                assert np.array_equal(o.astype(np.float64) + dirs, np.tile(p, (len(dirs), 1))), "not exact"
                out[side].append(Aimed(o, dirs, np.ones(len(dirs)), np.tile(incident, (len(dirs), 1))))
    return {side: Aimed.join(parts) for side, parts in out.items()}


def _cube_features(cube: Target):
    """(point, in-plane direction w, normal n, incident faces) for the exact cube: the
    quarter, centre and three-quarter points of each face diagonal (the edge a face's two
    triangles share) with w along, across and between; and each boundary edge's midpoint
    with w along it (n = both normals) and across it from each face's side."""
    edges, incident = cube.edges()
    for (a, b), inc in zip(edges, incident):
        va, vb = cube.verts[a], cube.verts[b]
        n0, n1 = (_face_normal(cube, f) for f in inc)
        along = vb - va
        if np.allclose(n0, n1):
            side = np.cross(n0, along)
            for s in (0.25, 0.5, 0.75):
                for w in (along, side, along + side):
                    yield va + s * along, w, n0, inc
        else:
            mid = 0.5 * (va + vb)
            yield mid, 0.5 * along, n0 + n1, inc
            yield mid, -n1, n0, inc
            yield mid, -n0, n1, inc


def _face_normal(tg: Target, f) -> np.ndarray:
    """Outward unit normal of face ``f`` (the mesh is centred on its ball)."""
    a, b, c = tg.local[f].astype(np.float64)
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    return n if np.dot(n, a - tg.ball[0]) > 0 else -n


def sphere_graze_rays(tg: Target, per_edge: int, rng) -> dict:
    """{'inside', 'outside'}: rays along edges, at angle theta to both faces, reaching the
    edge's midpoint at t = 1 (float64, rounded once)."""
    edges, incident = tg.edges()
    pick = rng.choice(len(edges), min(per_edge, len(edges)), replace=False)
    out = {"inside": [], "outside": []}
    for e in pick:
        va, vb = tg.verts[edges[e, 0]], tg.verts[edges[e, 1]]
        n = _face_normal(tg, incident[e, 0]) + _face_normal(tg, incident[e, 1])
        n /= np.linalg.norm(n)
        w = (vb - va) / np.linalg.norm(vb - va)
        length = 0.4 * np.linalg.norm(vb - va)
        mid = 0.5 * (va + vb)
        for theta in GRAZE_THETA:
            for side, sign in (("inside", 1.0), ("outside", -1.0)):
                d = length * (math.cos(theta) * w + sign * math.sin(theta) * n)
                out[side].append(_aim(mid[None], (mid - d)[None], incident[e][None]))
    return {side: Aimed.join(parts) for side, parts in out.items()}


# ------------------------------------------------------------------ checking


def vertex_classes(faces) -> list:
    """Greedy colouring: lists of faces, no two in one list sharing a vertex."""
    colour = np.full(len(faces), -1)
    by_vertex = {}
    for f, tri in enumerate(faces):
        for v in tri:
            by_vertex.setdefault(v, []).append(f)
    for f, tri in enumerate(faces):
        taken = {colour[g] for v in tri for g in by_vertex[v]}
        colour[f] = next(c for c in range(len(faces)) if c not in taken)
    return [np.flatnonzero(colour == c) for c in range(colour.max() + 1)]


def _correct(tri, t, rays: Aimed) -> np.ndarray:
    """Hit an incident triangle at the aimed t (within T_REACH)."""
    inc = np.any(rays.incident == np.asarray(tri)[:, None], axis=1) & (np.asarray(tri) >= 0)
    with np.errstate(invalid="ignore"):
        near = np.abs(np.asarray(t, dtype=np.float64) - rays.t) <= T_REACH * rays.t
    return inc & near


def check_ours(tg: Target, rays: Aimed) -> dict:
    """Misses and wrong hits per query (a ray that must miss: any hit is wrong)."""
    must = np.isfinite(rays.t)
    out = {"rays": len(rays)}
    for label, traversal in CLOSEST:
        t, leaf, tri = render.closest_hit(tg.scene, rays.o, rays.d, traversal)
        hit = leaf != render.NO_HIT
        out[f"{label} miss"] = int(np.count_nonzero(must & ~hit))
        out[f"{label} wrong"] = int(np.count_nonzero(hit & ~(must & _correct(tri, t, rays))))
        out[f"{label} max dt"] = float(np.max(np.abs(t[must & hit] - rays.t[must & hit]), initial=0.0))
    for label, traversal in ANY:
        hit = render.any_hit(tg.scene, rays.o, rays.d, np.inf, traversal)
        out[f"{label} miss"] = int(np.count_nonzero(must & ~hit))
        out[f"{label} wrong"] = int(np.count_nonzero(~must & hit))
    return out


def check_embree(tg: Target, rays: Aimed, scenes: dict) -> dict:
    """The same counts for Embree per mode (closest = rtcIntersect1, any = rtcOccluded1)."""
    must = np.isfinite(rays.t)
    out = {}
    for mode, es in scenes.items():
        res = es.run(rays.o, rays.d, output=1)
        hit = res["primID"] >= 0
        out[f"{mode} closest miss"] = int(np.count_nonzero(must & ~hit))
        wrong = hit & ~(must & _correct(res["primID"], res["tfar"], rays))
        out[f"{mode} closest wrong"] = int(np.count_nonzero(wrong))
        out[f"{mode} closest at t=0"] = int(np.count_nonzero(wrong & (res["tfar"] == 0)))
        occluded = es.run(rays.o, rays.d, query="OCCLUDED") >= 0
        out[f"{mode} any miss"] = int(np.count_nonzero(must & ~occluded))
        out[f"{mode} any wrong"] = int(np.count_nonzero(~must & occluded))
    return out


@dataclass
class ClassScenes:
    """One scene per vertex-disjoint class of a mesh's triangles: ours and Embree's."""

    classes: list
    ours: list
    embree: list


def class_scenes(tg: Target) -> ClassScenes:
    """Upload every class (the local corners, as is) for us and for Embree."""
    classes = vertex_classes(tg.faces)
    ours, emb = [], []
    for members in classes:
        tris = np.ascontiguousarray(tg.local[members])
        ours.append(render.upload_scene(None, _scenes.soup(tris), build_bvh(tris)))
        emb.append(embree_scenes(tris))
    return ClassScenes(classes, ours, emb)


def acceptances(cs: ClassScenes, rays: Aimed) -> dict:
    """{who: (n_rays with 0, 1, >= 2 incident triangles accepting)} for us (traversal B)
    and each Embree mode, over the rays that must hit."""
    must = np.isfinite(rays.t)
    counts = {}
    for k, members in enumerate(cs.classes):
        t, leaf, tri = render.closest_hit(cs.ours[k], rays.o, rays.d, "ordered")
        counts["ours"] = counts.get("ours", 0) + _correct(np.where(tri >= 0, members[np.maximum(tri, 0)], -1), t, rays)
        for mode, es in cs.embree[k].items():
            res = es.run(rays.o, rays.d, output=1)
            got = np.where(res["primID"] >= 0, members[np.maximum(res["primID"], 0)], -1)
            counts[mode] = counts.get(mode, 0) + _correct(got, res["tfar"], rays)
    return {who: (int(np.sum((c == 0) & must)), int(np.sum((c == 1) & must)), int(np.sum((c >= 2) & must)))
            for who, c in counts.items()}


# ---------------------------------------------------------------------- rows


@dataclass
class Counts:
    """Rays per feature in the aim tests."""

    per_vertex: int
    per_edge: int
    graze_edges: int


FULL = Counts(per_vertex=160, per_edge=64, graze_edges=1920)
QUICK = Counts(per_vertex=2, per_edge=2, graze_edges=40)


def measure(counts: Counts, seed=17) -> list:
    """[(case, mesh name, side, Aimed, ours, embree, acceptances)] for every ray set."""
    rng = np.random.default_rng(seed)
    targets = meshes()
    out = []
    for tg in targets:
        embree = embree_scenes(tg.local)
        cs = class_scenes(tg)
        sets = [("vertices", vertex_rays(tg, counts.per_vertex, rng)),
                ("edge points", edge_rays(tg, counts.per_edge, rng))]
        if tg.name == "cube":
            sets += [("axis-parallel ±0 grid", {"inside, on and outside": cube_axis_rays(tg)}),
                     ("grazing 2^-2..2^-21, diagonals and boundary edges", cube_graze_rays(tg))]
        if tg.name == "icosphere":
            sets += [("axis-parallel ±0 through vertices", sphere_axis_rays(tg)),
                     ("grazing 1e-1..1e-3 rad along edges", sphere_graze_rays(tg, counts.graze_edges, rng))]
        for case, by_side in sets:
            for side, rays in by_side.items():
                out.append((case, tg.name, side, rays, check_ours(tg, rays), check_embree(tg, rays, embree),
                            acceptances(cs, rays)))
    return out


def _ours_text(r: dict) -> str:
    miss = " · ".join(f"{label} {r[f'{label} miss']}" for label, _ in CLOSEST + ANY)
    wrong = " · ".join(f"{label} {r[f'{label} wrong']}" for label, _ in CLOSEST + ANY)
    return f"misses: {miss}; wrong hits: {wrong}"


def _embree_text(e: dict, acc: dict) -> str:
    if not e:
        return "embreex not installed"
    parts = []
    for mode in ("robust", "default"):
        zero = e[f"{mode} closest at t=0"]
        parts.append(f"{mode}: misses closest {e[f'{mode} closest miss']}, any {e[f'{mode} any miss']}; "
                     f"wrong closest {e[f'{mode} closest wrong']}{f' ({zero} at t = 0)' if zero else ''}, "
                     f"any {e[f'{mode} any wrong']}; "
                     f"accepted by 0/1/2+ incident triangles {'/'.join(map(str, acc.get(mode, ())))}")
    return " · ".join(parts)


def rows_for(results) -> list:
    """One Row per (case, mesh, side)."""
    rows = []
    for case, name, side, rays, ours, emb, acc in results:
        bad = sum(v for k, v in ours.items() if k.endswith(" miss") or k.endswith(" wrong"))
        must = int(np.count_nonzero(np.isfinite(rays.t)))
        dt = max(ours[f"{label} max dt"] for label, _ in CLOSEST)
        zero, one, more = acc["ours"]
        rows.append(Row(
            case=f"edges: {name}, {case}, {side if side.startswith('inside,') else 'from ' + side}",
            figure=_ours_text(ours),
            threshold="0 misses, 0 wrong hits",
            passed=bad == 0,
            embree=_embree_text(emb, acc),
            command=COMMAND,
            notes=f"{len(rays):,} rays ({must:,} must hit, {len(rays) - must:,} must miss); max |t - t aimed| "
                  f"{dt:.2g}; our triangle test accepts {zero}/{one}/{more} rays by 0/1/2+ incident triangles "
                  f"(2+ = double count, harmless to closest and any hit, which keep one)",
        ))
    return rows


# ------------------------------------------------------- AO from a crease


def crease_cameras() -> list:
    """Cameras at the exact cube's centre whose one (1x1) primary ray hits an inside edge
    exactly (look_at with two equal components: y = z holds bit for bit along the ray)
    at its midpoint and quarter points, or a corner."""
    cameras = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for sb in (-1.0, 1.0):
            for sc in (-1.0, 1.0):
                for s in (-0.5, 0.0, 0.5):
                    look = np.zeros(3)
                    look[a], look[b], look[c] = s, sb, sc
                    cameras.append(Camera((0.0, 0.0, 0.0), tuple(look), tuple(np.eye(3)[a]), 30.0))
    for corner in np.array(np.meshgrid((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0))).reshape(3, -1).T:
        up = (1.0, 0.0, 0.0) if corner[1] == corner[0] else (0.0, 1.0, 0.0)
        cameras.append(Camera((0.0, 0.0, 0.0), tuple(corner), up, 30.0))
    return cameras


def crease_ao(cube: Target, samples: int) -> tuple:
    """(edge leaks, corner leaks): leaks (watertight.leaks) of the AO rays render_tile
    traces from primary hits exactly on the cube's inside edges and corners (sky: all
    must hit)."""
    settings = RenderSettings(width=1, height=1, supersampling=1, samples=samples, sampler="fibonacci",
                              ao_radius=float("inf"), albedo=1.0)
    embree = embree_scenes(cube.local)
    out = []
    cameras = crease_cameras()
    for group in (cameras[:-8], cameras[-8:]):
        rays = [render.export_rays(cube.scene, cam, settings, Tile(0, 0, 1, 1)) for cam in group]
        o = np.concatenate([r["ao_origin"] for r in rays])
        d = np.concatenate([r["ao_dir"] for r in rays])
        out.append(leaks(cube.scene, o, d, embree, cube.local.astype(np.float64)))
    return tuple(out)


def crease_rows(edge: dict, corner: dict, samples: int) -> list:
    """Rows of crease_ao: leaks per query, Embree beside."""
    rows = []
    for what, t in (("edges (36 hits)", edge), ("corners (8 hits)", corner)):
        bad = sum(t[label] for label, _, _ in QUERIES)
        checked = (f"; {t['origins not inside']} of {t['origins checked']} leaking AO origins checked in float64 lie "
                   "on or outside the surface: the hit point, moved along its own face's normal only, stays on "
                   "the plane of the face across the crease, and rays towards that face leave it at t = 0 "
                   "(Embree robust counts hits at t = 0, its interval being [0, tfar])"
                   ) if t.get("origins checked") else ""
        rows.append(Row(
            case=f"edges: cube, AO rays from primary hits exactly on its inside {what}",
            figure=" · ".join(f"{label} {t[label]:,}" for label, _, _ in QUERIES) + f" leaks of {t['rays']:,} AO rays",
            threshold="0 leaks",
            passed=bad == 0,
            embree=" · ".join(f"{mode}: closest {t[f'embree {mode} closest']:,}, any {t[f'embree {mode} any']:,}"
                              for mode in ("robust", "default") if f"embree {mode} closest" in t),
            command=COMMAND,
            notes=f"camera at the centre of the exact cube [-1, 1]^3, one primary ray along look_at, "
                  f"{samples} fibonacci AO samples, sky{checked}",
        ))
    return rows


def run(quick: bool) -> list:
    """The group's rows."""
    samples = 16 if quick else 256
    rows = rows_for(measure(QUICK if quick else FULL))
    return rows + crease_rows(*crease_ao(exact_cube(), samples), samples)
