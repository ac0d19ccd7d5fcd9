"""Test geometry for the renderer: analytic AO scenes, closed spheres, random soups.

Meshes here are plain namespaces with the fields upload_scene reads
(triangles, material_index, materials), so tests can build any geometry.
"""

import pathlib
from types import SimpleNamespace

import numpy as np

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.kernels.render import upload_scene


def soup(triangles, kd=None):
    """A mesh namespace: float32 triangles, one material (Kd white unless given)."""
    tris = np.ascontiguousarray(np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3))
    material = SimpleNamespace(name="m", kd=tuple(kd or (1.0, 1.0, 1.0)), texture=None)
    return SimpleNamespace(triangles=tris, material_index=np.zeros(len(tris), np.int32), materials=[material])


def upload(mesh, builder="sweep"):
    """Build the real BVH (H1's builder) and upload it to the default device."""
    return upload_scene(None, mesh, build_bvh(mesh.triangles, builder))


def quad(a, b, c, d):
    """Two triangles for the planar quad a-b-c-d (in order around it)."""
    return [[a, b, c], [a, c, d]]


def floor_square(half, y=0.0):
    """A square of half-size ``half`` in the plane y = const."""
    h = half
    return quad((-h, y, -h), (h, y, -h), (h, y, h), (-h, y, h))


def well(radius, height, segments=256, floor_half=None):
    """A floor with a cylindrical well wall of ``radius`` and ``height`` around the origin.

    The wall polygon is circumscribed about the circle (its edges touch it), so the
    opening seen from the centre lies between the cones of R and R / cos(pi/segments).
    """
    r = radius / np.cos(np.pi / segments)
    phi = 2 * np.pi * np.arange(segments + 1) / segments
    tris = list(floor_square(floor_half or 2 * r))
    for a, b in zip(phi[:-1], phi[1:]):
        p0 = (r * np.cos(a), 0.0, r * np.sin(a))
        p1 = (r * np.cos(b), 0.0, r * np.sin(b))
        tris += quad(p0, p1, (p1[0], height, p1[2]), (p0[0], height, p0[2]))
    return tris


def wedge(psi, extent=1e4):
    """Floor x in [0, L] (y = 0) and a wall from the crease (x = 0) at angle psi to it."""
    L = extent
    wall = np.array([np.cos(psi), np.sin(psi), 0.0]) * L
    floor = quad((0, 0, -L), (0, 0, L), (L, 0, L), (L, 0, -L))
    side = quad((0, 0, -L), (0, 0, L), (wall[0], wall[1], L), (wall[0], wall[1], -L))
    return floor + side


def box(half, center=(0.0, 0.0, 0.0)):
    """A closed axis-aligned cube of half-size ``half``."""
    c = np.asarray(center, dtype=np.float64)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * half + c
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return [t for f in faces for t in quad(*(v[i] for i in f))]


def icosphere(subdivisions=4, radius=1.0):
    """A closed, watertight sphere mesh with shared vertices (trimesh's icosphere)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64)[np.asarray(m.faces)]


def random_soup(n, rng, size=1.0):
    """n random triangles of random sizes inside a cube of edge 2*size."""
    centers = rng.uniform(-size, size, (n, 1, 3))
    edges = rng.normal(0.0, size * 0.15, (n, 3, 3)) * rng.uniform(0.05, 1.0, (n, 1, 1))
    return centers + edges


ICOSAHEDRON_FACES = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
                     (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
                     (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]


def icosphere_vf(subdivisions=3):
    """A unit icosphere in numpy: float64 vertices (on the sphere) and int faces (CCW seen
    from outside). Shared vertices, each edge split once: the mesh is watertight."""
    g = (1.0 + 5.0**0.5) / 2.0
    base = [(-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0), (0, -1, g), (0, 1, g), (0, -1, -g), (0, 1, -g),
            (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1)]
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in base]
    faces = list(ICOSAHEDRON_FACES)
    for _ in range(subdivisions):
        midpoint = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in midpoint:
                p = verts[a] + verts[b]
                verts.append(p / np.linalg.norm(p))
                midpoint[key] = len(verts) - 1
            return midpoint[key]

        split = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            split += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = split
    return np.array(verts), np.array(faces, dtype=np.int64)


def write_obj(path, vertices, faces):
    """An OBJ of float64 ``vertices`` written with repr() (exact round trip) and 0-based ``faces``."""
    lines = ["v %r %r %r" % tuple(float(x) for x in v) for v in np.asarray(vertices, dtype=np.float64)]
    lines += ["f %d %d %d" % tuple(int(i) + 1 for i in f) for f in faces]
    pathlib.Path(path).write_text("\n".join(lines) + "\n")
    return pathlib.Path(path)


def write_soup_obj(path, triangles):
    """An OBJ of float64 (n, 3, 3) triangle corners, three vertices per face, repr() precision."""
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    return write_obj(path, tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3))
