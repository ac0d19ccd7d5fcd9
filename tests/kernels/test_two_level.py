"""The two-level pipeline (objects, instancing, camera-relative precision) on real OpenCL.

Every reference here is independent of the code under test:

* instance transforms are written out from the documented convention
  (``p_world = t + Rz·Ry·Rx·(s ⊙ p)``, docs/jobs.md) and *baked* into float64 world
  triangles, which the single-level path renders as a static mesh;
* ray hits are float64 brute force over the baked triangles
  (:mod:`rayfarm.bvh_cache.reference`);
* image coverage comes from the camera convention (``Camera.ray_directions``) and
  float64 brute force.

Both sides of an image comparison use the same seed and frame, so they can only
differ where float32 rounding flips a ray at an edge: the checks allow that at
silhouettes and nowhere else.
"""

import tomllib

import numpy as np
import pytest

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.reference import brute_any_hit, brute_closest_hit
from rayfarm.bvh_cache.sah import tree_depth
from rayfarm.bvh_cache.tlas import frame_instances
from rayfarm.kernels import render
from rayfarm.kernels.features import MIN_STACK, stack_bucket
from rayfarm.kernels.pipeline import prepare_scene, render_tiles
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from rayfarm.scene.instancing import SceneLayout, layout_for, load_scene
from rayfarm.scene.jobspec import parse_job
from rayfarm.scene.mesh import Mesh, load_mesh
from tests.conftest import EXAMPLES, SCENES, requires_shared
from tests.kernels import _scenes

TEAPOT = EXAMPLES / "teapot" / "teapot.obj"
CORNELL = EXAMPLES / "cornell-box" / "CornellBox-Original.obj"
BG = (0.123, 0.456, 0.789)  # no grey or Kd-times-AO shade equals it: a pixel is a miss iff it is BG
IDENTITY = np.hstack([np.eye(3), np.zeros((3, 1))])

# ------------------------------------------------------------------ references


def _affine(translate, rotate_deg, scale) -> np.ndarray:
    """float64 (3, 4) ``[Rz·Ry·Rx·diag(s) | t]`` written out from docs/jobs.md (not compose_affine)."""
    ax, ay, az = np.radians(np.asarray(rotate_deg, dtype=np.float64))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(ax), -np.sin(ax)], [0.0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0.0, np.sin(ay)], [0.0, 1.0, 0.0], [-np.sin(ay), 0.0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0.0], [np.sin(az), np.cos(az), 0.0], [0.0, 0.0, 1.0]])
    out = np.empty((3, 4))
    out[:, :3] = rz @ ry @ rx @ np.diag(np.broadcast_to(np.asarray(scale, dtype=np.float64), 3))
    out[:, 3] = translate
    return out


def _bake(mesh, affine) -> np.ndarray:
    """float64 world corners of ``mesh`` (its object coordinates: local + centre) under ``affine``."""
    obj = mesh.local.astype(np.float64) + np.asarray(mesh.centre, dtype=np.float64)
    return obj @ affine[:, :3].T + affine[:, 3]


def _bvh(mesh):
    """The bottom level the pipeline expects: built on the mesh's local corners."""
    return build_bvh(mesh.local)


# The walks: the seed layout by traversal B (ordered) or A (skip), and the wide layout.
WALKS = ["ordered", "skip", "wide"]


def _walk(walk) -> tuple:
    """(traversal, BVH layout) of a walk name."""
    return ("ordered", "wide") if walk == "wide" else (walk, "seed")


def _render(meshes, layout, camera, settings, frame=0, bvh_layout="seed"):
    """A whole frame through the pipeline: prepare_scene + render_tiles (supersampled)."""
    prepared = prepare_scene(None, meshes, _bvh, bvh_layout=bvh_layout)
    image, _ = render_tiles(prepared, layout, camera, settings, frame)
    return image


def _render_static(mesh, camera, settings, frame=0, bvh_layout="seed"):
    """``mesh`` as the static single-level scene."""
    return _render([mesh], SceneLayout.single(mesh.content_hash(), frames=(frame,)), camera, settings, frame,
                   bvh_layout)


def _hit_mask(image, background=BG) -> np.ndarray:
    """Subpixels whose primary ray hit something (anything but exactly the background)."""
    return ~np.all(image[..., :3] == np.float32(background), axis=-1)


def _near_boundary(mask) -> np.ndarray:
    """Pixels within 1 px (8-neighbourhood) of a hit/miss boundary of ``mask``."""
    h, w = mask.shape
    padded = np.pad(mask, 1, mode="edge")
    out = np.zeros_like(mask)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out |= padded[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] != mask
    return out


def _mean_diff(a, b) -> float:
    """Mean |a - b| over the RGB channels, in float64."""
    return float(np.abs(a[..., :3].astype(np.float64) - b[..., :3]).mean())


def _check_same_image(reference, got, mean_tol):
    """``got`` matches ``reference`` up to silhouette flips: mean |diff| <= mean_tol, pixels off
    by more than 0.05 are under 2%, and hit/miss differs only next to a reference boundary."""
    mean = _mean_diff(reference, got)
    assert mean <= mean_tol, f"mean |diff| {mean:.3g} > {mean_tol}"
    big = np.abs(reference[..., :3].astype(np.float64) - got[..., :3]).max(axis=-1) > 0.05
    assert np.count_nonzero(big) < 0.02 * big.size, f"{np.count_nonzero(big)} of {big.size} pixels off by > 0.05"
    ref_hit, got_hit = _hit_mask(reference), _hit_mask(got)
    stray = (ref_hit != got_hit) & ~_near_boundary(ref_hit)
    assert not stray.any(), f"hit/miss differs away from silhouettes at {np.argwhere(stray)[:5].tolist()}"
    assert ref_hit.sum() > 0.1 * ref_hit.size, "the view should show the object"
    return mean


def _camera_at(tris64, offset, fov=50.0, up=(0.0, 1.0, 0.0)) -> Camera:
    """A camera at box centre + offset·(box extent), looking at the box centre."""
    flat = np.asarray(tris64, dtype=np.float64).reshape(-1, 3)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    centre = (lo + hi) / 2.0
    return Camera(tuple(centre + np.asarray(offset) * (hi - lo).max()), tuple(centre), up, fov)


@pytest.fixture(scope="module")
def teapot():
    return load_mesh(TEAPOT)


@pytest.fixture(scope="module")
def ground():
    """A square floor at y = 0 (a second mesh, placed by the identity)."""
    g = 150.0
    return Mesh.from_world(np.array(_scenes.floor_square(g), dtype=np.float64))


# ------------------------------------------------- 1. transforms vs baked world

TRANSFORMS = {
    "translate": ((40.0, -25.0, 12.5), (0.0, 0.0, 0.0), 1.0),
    "rotate": ((0.0, 10.0, 0.0), (25.0, 40.0, -15.0), 1.0),
    "scale": ((5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.5, 0.6, 1.2)),
    "mirror": ((0.0, 0.0, 0.0), (0.0, 30.0, 0.0), (-1.0, 1.0, 1.0)),
}


@pytest.mark.parametrize("walk", WALKS)
@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_instance_transform_matches_baked_float64_world(teapot, ground, name, walk):
    """A teapot instance (translated, rotated, scaled or mirrored) over a floor instance, on
    the two-level path, vs both baked into one float64 world mesh on the single-level path."""
    A = _affine(*TRANSFORMS[name])
    layout = layout_for([teapot.content_hash(), ground.content_hash()], {0: [(0, A), (1, IDENTITY)]},
                        force_two_level=True)
    assert layout.two_level and layout.affine == (name != "translate")
    world_teapot = _bake(teapot, A)
    baked = Mesh.from_world(np.concatenate([world_teapot, _bake(ground, IDENTITY)]))
    camera = _camera_at(world_teapot, (0.3, 0.5, 1.0))
    traversal, bvh_layout = _walk(walk)
    for radius in (50.0, float("inf")):
        settings = RenderSettings(width=48, height=32, supersampling=1, samples=8, sampler="fibonacci",
                                  ao_radius=radius, albedo=1.0, background=BG, seed=7, traversal=traversal)
        got = _render([teapot, ground], layout, camera, settings, bvh_layout=bvh_layout)
        reference = _render_static(baked, camera, settings, bvh_layout=bvh_layout)
        _check_same_image(reference, got, 2e-3)


@pytest.mark.parametrize("walk", WALKS)
def test_object_job_with_materials_matches_baked_float64_world(tmp_path, walk):
    """A real [[object]] job (parse_job + load_scene): the Cornell box rotated, scaled and
    mirrored in y, with its materials, vs the box baked into world space by hand."""
    translate, rotate, scale = (1.5, -0.5, 2.0), (10.0, 35.0, -20.0), (1.2, -0.8, 1.0)
    traversal, bvh_layout = _walk(walk)
    A = _affine(translate, rotate, scale)
    # the box's own camera, carried along by the same transform
    position, look_at = (A[:, :3] @ p + A[:, 3] for p in (np.array([0.0, 1.0, 3.4]), np.array([0.0, 1.0, 0.0])))
    up = A[:, :3] @ np.array([0.0, 1.0, 0.0])
    spec = {
        "job": {"name": "box", "frames": [1]},
        "render": {"width": 48, "height": 32, "supersampling": 1, "samples": 8, "sampler": "fibonacci",
                   "ao_radius": 0.5, "background": list(BG), "seed": 3, "traversal": traversal},
        "camera": {"fov": 45.0, "up": [float(x) for x in up / np.linalg.norm(up)],
                   "keys": [{"frame": 1, "position": [float(x) for x in position],
                             "look_at": [float(x) for x in look_at]}]},
        "object": [{"name": "box", "mesh": str(CORNELL),
                    "keys": [{"frame": 1, "translate": list(translate), "rotate": list(rotate),
                              "scale": list(scale)}]}],
    }
    job = parse_job(spec, tmp_path, tmp_path / "out")
    meshes, layout = load_scene(job)
    assert len(meshes) == 1 and layout.two_level and layout.affine
    camera, settings = job.camera_at(1), job.render
    got = _render(meshes, layout, camera, settings, frame=1, bvh_layout=bvh_layout)
    box = load_mesh(CORNELL)
    assert len({m.kd for m in box.materials}) >= 3, "the box should have several Kd colours"
    baked = Mesh.from_world(_bake(box, A), box.material_index, box.materials)
    reference = _render_static(baked, camera, settings, frame=1, bvh_layout=bvh_layout)
    _check_same_image(reference, got, 2e-3)
    # materials really are in play: the red and green walls show
    hit = reference[_hit_mask(reference)][:, :3]
    assert np.any(hit[:, 0] > 2 * hit[:, 1]) and np.any(hit[:, 1] > 2 * hit[:, 0])


# --------------------------------------------- 2. ray queries vs float64 brute force

FAR = np.array([1e6 + 0.123456, -1e6 - 0.654321, 1e6 + 0.314159])  # not float32-exact


def _barycentric_hit(tris, o, d):
    """float64 (inside, distance to the nearest edge, t) of each ray on its own triangle's plane."""
    v0, v1, v2 = tris[:, 0], tris[:, 1], tris[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    n = np.cross(e1, e2)
    with np.errstate(all="ignore"):
        t = np.sum(n * (v0 - o), axis=1) / np.sum(n * d, axis=1)
        p = o + t[:, None] * d
        dist = []
        for a, b in ((v0, v1), (v1, v2), (v2, v0)):
            ab = b - a
            s = np.clip(np.sum((p - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
            dist.append(np.linalg.norm(p - (a + s[:, None] * ab), axis=1))
        sides = [np.sum(np.cross(b - a, p - a) * n, axis=1) for a, b in ((v0, v1), (v1, v2), (v2, v0))]
    inside = np.all(np.array(sides) >= 0, axis=0)
    return inside, np.minimum.reduce(dist), t


@pytest.fixture(scope="module")
def far_instances():
    """Two meshes (a sphere and a box, off-centre in their files) as six instances 1e6 from
    the origin: rotated, scaled, mirrored, two of them overlapping, two coincident. Returns
    the prepared scene, the frame's buffers, and the camera-relative float64 world
    triangles with the instance and triangle index of each."""
    v, f = _scenes.icosphere_vf(2)
    sphere = Mesh.from_world(v[f] + np.array([0.3, -0.2, 0.1]))
    box = Mesh.from_world(np.array(_scenes.box(1.0), dtype=np.float64) * np.array([1.0, 0.5, 0.7]) + 2.0)
    meshes = [sphere, box]
    placed = [
        (0, _affine(FAR + [0.0, 0.0, 0.0], (10.0, 20.0, 30.0), 1.0)),
        (0, _affine(FAR + [1.2, 0.3, 0.0], (0.0, 50.0, 0.0), (1.5, 0.7, 1.0))),  # overlaps the first
        (1, _affine(FAR + [-4.0, -1.0, -1.5], (30.0, 0.0, 60.0), (-1.0, 1.0, 1.0))),  # mirrored
        (1, _affine(FAR + [-2.5, -5.0, -3.0], (5.0, 5.0, 5.0), (0.5, 2.0, -1.2))),
        (0, _affine(FAR + [-2.0, -1.0, 1.0], (0.0, 0.0, 0.0), (1.0, -1.0, 1.0))),
    ]
    placed.append(placed[0])  # a coincident copy of instance 0: every hit on it is a tie in t
    camera = Camera(tuple(FAR + [0.512345, 0.48321, 8.0123457]), tuple(FAR))
    layout = layout_for([m.content_hash() for m in meshes], {0: placed})
    prepared = prepare_scene(None, meshes, _bvh, bvh_layout="seed")
    frame, translate = prepared.frame_setup(layout, 0, camera)
    assert frame is not None and translate is None and frame.affine
    wide = prepare_scene(None, meshes, _bvh, bvh_layout="wide")
    wide_frame, _ = wide.frame_setup(layout, 0, camera)
    cam = np.asarray(camera.position, dtype=np.float64)
    world = [_bake(meshes[m], A) - cam for m, A in placed]
    tris = np.concatenate(world)
    instance = np.concatenate([np.full(len(w), i) for i, w in enumerate(world)])
    triangle = np.concatenate([np.arange(len(w)) for w in world])
    return prepared, frame, tris, instance, triangle, (wide, wide_frame)


def _far_rays(tris, n, rng):
    """float32-exact camera-relative rays: a quarter from the camera, the rest from around the
    instances; half aimed at random points of random triangles, half isotropic."""
    flat = tris.reshape(-1, 3)
    o = rng.uniform(flat.min(0) - 1.0, flat.max(0) + 1.0, (n, 3))
    o[: n // 4] = 0.0
    d = rng.normal(size=(n, 3))
    half = n // 2
    aim = np.einsum("ij,ijk->ik", rng.dirichlet((1, 1, 1), half), tris[rng.integers(0, len(tris), half)])
    d[:half] = aim - o[:half]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)


def _cos_incidence(tris, d) -> np.ndarray:
    """|cos| of the angle between each ray and its triangle's normal."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return np.abs(np.sum(n * d, axis=1)) / np.linalg.norm(n, axis=1)


def _check_closest(traversal, got, reference, tris, instance, triangle, o, d):
    """The device's closest hits (t, leaf, triangle, instance) vs the reference (instance,
    triangle, t, grazing, scale): the same instance and triangle unless the reference grazes
    an edge or the device's own triangle is hit in float64 at the same t; t within 1e-5 of
    the magnitudes float32 rounds (|origin| + t), over |cos| of the incidence."""
    t, leaf, tri, inst = got
    ref_inst, ref_tri, t_ref, grazes, scale = reference
    hit = ref_inst >= 0
    differ = (inst != ref_inst) | (tri != ref_tri)
    for i in np.nonzero(differ & ~grazes)[0]:
        assert inst[i] >= 0, f"{traversal}: ray {i} misses, the reference hits instance {ref_inst[i]}"
        j = np.nonzero((instance == inst[i]) & (triangle == tri[i]))[0][0]
        own_inside, own_edge, own_t = _barycentric_hit(tris[j:j + 1], o[i:i + 1], d[i:i + 1])
        tie = (own_inside[0] or own_edge[0] <= 1e-5 * scale[i]) and abs(own_t[0] - t_ref[i]) <= 1e-5 * scale[i]
        assert tie, (f"{traversal}: ray {i} hits instance {inst[i]} triangle {tri[i]} at t={t[i]}, "
                     f"the reference instance {ref_inst[i]} triangle {ref_tri[i]} at t={t_ref[i]}")
    assert np.count_nonzero(differ) <= len(o) // 200, f"{traversal}: {np.count_nonzero(differ)} mismatches"
    same = hit & ~differ
    index = np.nonzero((instance == ref_inst[same, None]) & (triangle == ref_tri[same, None]))[1]
    err = np.abs(t[same].astype(np.float64) - t_ref[same])
    tol = 1e-5 * scale[same] / np.maximum(_cos_incidence(tris[index], d[same]), 1e-2)
    assert np.all(err <= tol), f"{traversal}: t off by up to {(err / tol).max():.3g} x the tolerance"
    miss = ~hit & ~differ
    assert np.all(np.isinf(t[miss])) and np.all(leaf[miss] == render.NO_HIT) and np.all(inst[miss] == -1)


def test_ray_queries_on_far_instances_match_float64_brute_force(far_instances):
    prepared, frame, tris, instance, triangle, (wide, wide_frame) = far_instances
    rng = np.random.default_rng(11)
    o, d = _far_rays(tris, 3000, rng)
    ref_index, t_ref = brute_closest_hit(tris, o, d)
    hit = ref_index >= 0
    assert 0.3 * len(o) < hit.sum() < 0.9 * len(o)
    # brute force gives a tie to the lowest index: instance 0 over its coincident copy; the
    # kernels give it to the lower top-level slot
    copy = instance.max()
    slot_of = np.argsort(frame.instance_of_slot)
    winner = 0 if slot_of[0] < slot_of[copy] else copy
    ref_inst = np.where(hit, instance[ref_index], -1)
    assert np.count_nonzero(ref_inst == 0) > 100
    ref_inst[ref_inst == 0] = winner
    ref_tri = np.where(hit, triangle[ref_index], -1)
    scale = np.abs(o).max(axis=1) + np.where(hit, t_ref, 0.0)  # what float32 rounding is relative to
    _, edge, _ = _barycentric_hit(tris[np.maximum(ref_index, 0)], o, d)
    grazes = hit & (edge <= 1e-5 * scale)
    reference = (ref_inst, ref_tri, t_ref, grazes, scale)
    results = {}
    for traversal in ("ordered", "skip"):
        got = render.closest_hit(prepared.buffers, o, d, traversal, instances=frame, with_instance=True)
        _check_closest(traversal, got, reference, tris, instance, triangle, o, d)
        results[traversal] = (got[0], got[1], got[3])
    got = render.closest_hit(wide.buffers, o, d, instances=wide_frame, with_instance=True)
    _check_closest("wide", got, reference, tris, instance, triangle, o, d)
    results["wide"] = (got[0], got[1], got[3])
    # A, B and the wide walk: the same hit, bit for bit (t, global leaf, instance)
    for a, b, c in zip(results["ordered"], results["skip"], results["wide"]):
        assert a.tobytes() == b.tobytes() == c.tobytes()
    # any hit with a finite tmax: below the closest hit (no hit), beyond it (hit), on misses
    factor = np.where(rng.random(len(o)) < 0.5, rng.uniform(0.3, 0.9, len(o)), rng.uniform(1.1, 3.0, len(o)))
    tmax = np.where(hit, t_ref * factor, rng.uniform(0.1, 20.0, len(o))).astype(np.float32).astype(np.float64)
    expect = brute_any_hit(tris, o, d, tmax)
    assert 0.2 * len(o) < expect.sum() < 0.6 * len(o)
    for traversal in ("skip", "ordered", "wide"):
        if traversal == "wide":
            got = render.any_hit(wide.buffers, o, d, tmax, instances=wide_frame)
        else:
            got = render.any_hit(prepared.buffers, o, d, tmax, traversal=traversal, instances=frame)
        wrong = (got != expect) & ~grazes
        assert not wrong.any(), f"any hit ({traversal}) wrong on rays {np.nonzero(wrong)[0][:5].tolist()}"


# --------------------------------------------------------------- 3. instancing


def _rock_job(tmp_path, n, rng):
    """A job of ``n`` [[object]] tables naming one ellipsoid rock.obj, randomly rotated and
    placed; returns the job and the float64 affines written out here."""
    v, f = _scenes.icosphere_vf(1)
    _scenes.write_obj(tmp_path / "rock.obj", v * np.array([1.0, 0.6, 0.8]), f)
    position = rng.uniform(-12.0, 12.0, (n, 3))
    rotate = rng.uniform(-180.0, 180.0, (n, 3))
    objects = [{"name": f"rock{i}", "mesh": "rock.obj",
                "keys": [{"frame": 1, "translate": [float(x) for x in position[i]],
                          "rotate": [float(x) for x in rotate[i]]}]} for i in range(n)]
    spec = {
        "job": {"name": "rocks", "frames": [1]},
        "render": {"width": 48, "height": 32, "supersampling": 1, "tile": 16, "samples": 4,
                   "sampler": "fibonacci", "albedo": 1.0, "background": list(BG)},
        "camera": {"keys": [{"frame": 1, "position": [0.0, 5.0, 40.0], "look_at": [0.0, 0.0, 0.0]}]},
        "object": objects,
    }
    job = parse_job(spec, tmp_path, tmp_path / "out")
    return job, [_affine(position[i], rotate[i], 1.0) for i in range(n)]


def _coverage(mesh, affines, camera, width, height) -> np.ndarray:
    """float64 brute-force primary-hit mask of ``mesh`` under each affine (rays per the camera
    convention; an instance is tested only against rays through its bounding sphere)."""
    s, t = np.meshgrid((np.arange(width) + 0.5) / width, (np.arange(height) + 0.5) / height)
    d = camera.ray_directions(s, t, width / height).reshape(-1, 3)
    o = np.asarray(camera.position, dtype=np.float64)
    obj = mesh.local.astype(np.float64) + np.asarray(mesh.centre)
    radius = np.linalg.norm(obj.reshape(-1, 3), axis=1).max()  # the rock is centred on its origin
    hit = np.zeros(len(d), dtype=bool)
    for A in affines:
        r = radius * np.linalg.svd(A[:, :3], compute_uv=False).max()
        oc = A[:, 3] - o
        along = d @ oc
        rays = np.nonzero(oc @ oc - along**2 <= (r * 1.001) ** 2)[0]
        if len(rays):
            tri, _ = brute_closest_hit(obj @ A[:, :3].T + A[:, 3], np.broadcast_to(o, (len(rays), 3)), d[rays])
            hit[rays[tri >= 0]] = True
    return hit.reshape(height, width)


def test_thousand_instances_share_one_bottom_level(tmp_path):
    n = 1000
    job, affines = _rock_job(tmp_path, n, np.random.default_rng(5))
    meshes, layout = load_scene(job)
    assert len(meshes) == 1 and len(layout.placement(1).mesh) == n and layout.two_level
    built = []

    def counting_bvh(mesh):
        built.append(mesh)
        return _bvh(mesh)

    prepared = prepare_scene(None, meshes, counting_bvh, bvh_layout="seed")
    assert len(built) == 1, "1,000 instances of one mesh are one bottom-level build"
    (tmp_path / "one").mkdir()
    one_job, _ = _rock_job(tmp_path / "one", 1, np.random.default_rng(5))
    one_meshes, _ = load_scene(one_job)
    assert prepared.buffers.device_bytes == prepare_scene(None, one_meshes, _bvh, bvh_layout="seed").buffers.device_bytes
    tris = len(meshes[0])
    assert prepared.buffers.one_albedo  # one material: one Kd row, not one a triangle
    assert prepared.buffers.device_bytes == (2 * tris - 1) * 32 + tris * 48 + 16  # nodes, triangles, Kd
    # one frame, tiled 16x16 (6 tiles): one top level, kept on the device beside the bottom level
    camera, settings = job.camera_at(1), job.render
    image, stats = render_tiles(prepared, layout, camera, settings, frame=1)
    assert len(stats) == 6 and prepared.tlas_builds == 1
    assert prepared.device_bytes() - prepared.buffers.device_bytes == n * 7 * 16 + (2 * n - 1) * 32
    # coverage: the float64 brute force over all 80,000 world triangles
    expect = _coverage(meshes[0], affines, camera, settings.width, settings.height)
    got = _hit_mask(image)
    assert 0.1 * got.size < expect.sum() < 0.9 * got.size
    stray = (got != expect) & ~_near_boundary(expect)
    assert not stray.any(), f"coverage differs away from silhouettes at {np.argwhere(stray)[:5].tolist()}"
    assert np.count_nonzero(got != expect) <= 0.01 * got.size


# ------------------------------------------------ 4. precision inside a sphere

SPHERE_SETTINGS = RenderSettings(width=48, height=32, supersampling=1, samples=8, sampler="fibonacci",
                                 ao_radius=float("inf"), albedo=1.0, background=(0.3, 0.5, 0.7), seed=3)


def _leaks(meshes, layout, camera) -> int:
    """Pixels that are not exactly black: a primary ray escaped or an AO ray got out."""
    image = _render(meshes, layout, camera, SPHERE_SETTINGS)
    return int(np.count_nonzero(np.any(image[..., :3] != 0.0, axis=-1)))


@pytest.mark.parametrize("offset", [0.0, 1e3, 1e5, 1e6, 1e7])
def test_no_leaks_from_inside_a_closed_sphere(tmp_path, offset):
    """Camera inside a watertight icosphere (read from OBJ in float64) of radius 1e-4, 1 or
    1e4 centred near (o, -o, o): every primary ray hits and every AO ray is occluded, so every
    pixel is exactly 0, on every path. The camera sits at the centre and, once, off it; the
    rotated instance's mesh is off its own object origin, so that placing it cancels a
    large translation (what the camera-relative float64 affines are for)."""
    v, f = _scenes.icosphere_vf(3)
    # about (o, -o, o), with digits float32 cannot hold at any of these offsets
    centre = offset * np.array([1.000123456789, -1.000987654321, 1.000314159265])
    rotation = _affine((0.0, 0.0, 0.0), (33.0, -47.0, 71.0), 1.0)[:, :3]
    shift = np.array([0.5, 0.25, -0.3])  # the rotated sphere's centre in its own file, in radii
    leaks = {}
    for radius in (1e-4, 1.0, 1e4):
        there = load_mesh(_scenes.write_obj(tmp_path / f"there_{radius}.obj", centre + radius * v, f))
        here = load_mesh(_scenes.write_obj(tmp_path / f"here_{radius}.obj", radius * v, f))
        shifted = load_mesh(_scenes.write_obj(tmp_path / f"shifted_{radius}.obj", radius * (v + shift), f))
        placed = np.hstack([np.eye(3), centre[:, None]])
        turned = np.hstack([rotation, (centre - rotation @ (radius * shift))[:, None]])
        paths = {
            "single": ([there], SceneLayout.single(there.content_hash())),
            "single, translated": ([here], layout_for([here.content_hash()], {0: [(0, placed)]})),
            "two-level": ([there], layout_for([there.content_hash()], {0: [(0, IDENTITY)]}, force_two_level=True)),
            "two-level, rotated": ([shifted], layout_for([shifted.content_hash()], {0: [(0, turned)]})),
        }
        assert [p[1].two_level for p in paths.values()] == [False, False, True, True]
        inside = np.array([0.3, -0.15, 0.24]) * radius
        for where, eye in (("centre", centre), ("off centre", centre + inside)):
            camera = Camera(tuple(eye), tuple(eye + np.array([1.0, 0.3, -0.4])), fov=90.0)
            for name, (meshes, layout) in paths.items():
                leaks[(radius, name, where)] = _leaks(meshes, layout, camera)
    assert all(n == 0 for n in leaks.values()), {k: n for k, n in leaks.items() if n}


@pytest.mark.parametrize("scale,offset", [(1e-4, 0.0), (1e-2, 1e3), (1.0, 1e5), (1e4, 0.0), (1e3, 1e6), (1.0, 1e7)])
def test_ao_origins_on_transformed_instances_never_self_intersect(scale, offset):
    """An open quad in a tilted plane of its own object space, rotated and non-uniformly
    scaled as an instance at (o, -o, o), seen from close by: AO is exactly 1 everywhere
    (an AO origin inside the surface's rounding error would occlude itself)."""
    q, _ = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))
    normal, u, v = q[:, 0], q[:, 1], q[:, 2]
    anchor = np.array([30.0, -20.0, 10.0])  # a point of the plane, away from the object origin
    corners = [anchor + 100.0 * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    quad = Mesh.from_world(np.array(_scenes.quad(*corners), dtype=np.float64), centre=(0.0, 0.0, 0.0))
    centre = np.array([offset, -offset, offset])
    A = _affine(centre, (20.0, 35.0, -50.0), (scale, 1.5 * scale, 2.0 * scale))
    layout = layout_for([quad.content_hash()], {0: [(0, A)]})
    n = np.linalg.inv(A[:, :3]).T @ normal
    n /= np.linalg.norm(n)
    side = A[:, :3] @ u
    side /= np.linalg.norm(side)
    target = A[:, :3] @ anchor + centre
    camera = Camera(tuple(target + scale * (n + 0.3 * side)), tuple(target), tuple(np.cross(n, side)), 60.0)
    for sampler in ("ring", "cosine"):
        settings = RenderSettings(width=24, height=24, supersampling=1, samples=64, sampler=sampler, albedo=1.0)
        image = _render([quad], layout, camera, settings)
        assert np.all(image[..., 0] == 1.0), (
            f"{np.count_nonzero(image[..., 0] != 1.0)} self-occluded pixels ({sampler}), min {image[..., 0].min()}")


# ------------------------------------------------- 5. a real scene far away

BUNNY = SCENES / "bunny" / "stanford-bunny.obj"
BUNNY_CAMERA = Camera((-0.05, 0.15, 0.25), (-0.015, 0.11, 0.0), (0.0, 1.0, 0.0), 50.0)
BUNNY_SETTINGS = RenderSettings(width=48, height=32, supersampling=1, samples=8, sampler="fibonacci",
                                ao_radius=0.02, seed=5)


@requires_shared
def test_shared_scene_far_away_renders_as_at_the_origin(tmp_path):
    """The bunny moved by 1e6 on all axes, with its camera: as an OBJ written in full
    precision, and by [scene].transform in a job (single-level and forced two-level)."""
    off = np.array([1e6, 1e6, 1e6])
    bunny = load_mesh(BUNNY)
    at_origin = _render_static(bunny, BUNNY_CAMERA, BUNNY_SETTINGS, frame=1)
    assert np.count_nonzero(at_origin[..., 0] > 0) > 0.1 * at_origin[..., 0].size
    camera = Camera(tuple(np.asarray(BUNNY_CAMERA.position) + off), tuple(np.asarray(BUNNY_CAMERA.look_at) + off),
                    BUNNY_CAMERA.up, BUNNY_CAMERA.fov)
    far = load_mesh(_scenes.write_soup_obj(tmp_path / "far.obj", _bake(bunny, np.hstack([np.eye(3), off[:, None]]))))
    diffs = {"obj": _mean_diff(at_origin, _render_static(far, camera, BUNNY_SETTINGS, frame=1))}
    spec = {
        "job": {"name": "far", "frames": [1]},
        "scene": {"mesh": str(BUNNY), "transform": {"translate": [float(x) for x in off]}},
        "render": {k: getattr(BUNNY_SETTINGS, k) for k in ("width", "height", "supersampling", "samples",
                                                           "sampler", "ao_radius", "seed")},
        "camera": {"fov": BUNNY_CAMERA.fov, "keys": [{"frame": 1, "position": [float(x) for x in camera.position],
                                                      "look_at": [float(x) for x in camera.look_at]}]},
    }
    job = parse_job(spec, tmp_path, tmp_path / "out")
    for force in (False, True):
        meshes, layout = load_scene(job, force_two_level=force)
        assert layout.two_level == force
        diffs[f"job, two_level={force}"] = _mean_diff(at_origin, _render(meshes, layout, job.camera_at(1),
                                                                        job.render, frame=1))
    assert all(d <= 1e-3 for d in diffs.values()), diffs


# ------------------------------------- 6. static jobs against today's frames


@requires_shared
@pytest.mark.parametrize("name,width,height", [("cornell-box", 64, 48), ("sibenik", 40, 30)])
def test_static_scene_matches_todays_world_space_frames(name, width, height):
    """New pipeline (mesh in its local frame, SceneLayout.single) vs the old world-space
    upload_scene + render_tile; and the same scene forced through one identity instance.

    Geometry and AO match pixel for pixel under one grey albedo. With materials,
    Sibenik's textures are sampled at barycentrics computed in each frame's own
    coordinates, which differ in the last bits: there colours agree to 1e-4."""
    view = tomllib.loads((SCENES / "cameras.toml").read_text())[name]
    mesh = load_mesh(SCENES.parent / view["mesh"])
    camera = Camera(tuple(view["position"]), tuple(view["look_at"]), tuple(view["up"]), view["fov"])
    for albedo in (1.0, "materials"):
        settings = RenderSettings(width=width, height=height, supersampling=1, samples=8, sampler="fibonacci",
                                  ao_radius=view["ao_radius"], seed=2, albedo=albedo)
        _check_static_against_today(mesh, camera, settings, exact=albedo == 1.0 or not mesh.textures)


def _check_static_against_today(mesh, camera, settings, exact: bool):
    width, height = settings.width, settings.height
    today, _ = render.render_tile(render.upload_scene(None, mesh, build_bvh(mesh.triangles)), camera, settings,
                                  Tile(0, 0, width, height))
    single = _render_static(mesh, camera, settings)
    forced = _render([mesh], layout_for([mesh.content_hash()], {0: [(0, IDENTITY)]}, force_two_level=True),
                     camera, settings)
    assert np.count_nonzero(today[..., :3].max(axis=-1) > 0) > 0.5 * width * height
    for label, image, reference in (("single vs today", single, today), ("two-level vs single", forced, single)):
        mean = _mean_diff(reference, image)
        differ = np.count_nonzero(np.any(reference != image, axis=-1))
        assert mean <= 1e-3, f"{label}: mean |diff| {mean:.3g}"
        if exact:
            assert differ <= 0.01 * width * height, f"{label}: {differ} pixels differ"
        else:
            assert np.abs(reference - image).max() <= 1e-4, f"{label}: max |diff| {np.abs(reference - image).max()}"


# ------------------------------------------------ 7. tile invariance, two-level


def mixed_instances(teapot) -> tuple:
    """(meshes, layout, camera): rotated, scaled and mirrored instances of a teapot and a
    ball at frame 2, seen from above."""
    v, f = _scenes.icosphere_vf(2)
    ball = Mesh.from_world(30.0 * v[f])
    meshes = [teapot, ball]
    placed = [
        (0, _affine((0.0, 0.0, 0.0), (0.0, 20.0, 0.0), 1.0)),
        (0, _affine((150.0, 0.0, -60.0), (0.0, -70.0, 10.0), (0.7, 1.2, -0.9))),
        (1, _affine((-110.0, 30.0, 20.0), (0.0, 0.0, 0.0), (1.0, 0.5, 1.0))),
        (1, _affine((60.0, 90.0, 0.0), (45.0, 0.0, 0.0), 1.0)),
    ]
    layout = layout_for([m.content_hash() for m in meshes], {2: placed})
    return meshes, layout, Camera((20.0, 100.0, 160.0), (20.0, 40.0, 0.0), fov=70.0)


def test_two_level_tiles_are_bit_identical(teapot):
    """One whole-frame tile vs 16x16 tiles (partial at the right and bottom), each on a fresh
    prepared scene: every subpixel the same bit for bit."""
    meshes, layout, camera = mixed_instances(teapot)
    for traversal in ("ordered", "skip"):
        base = dict(width=40, height=28, supersampling=2, samples=6, sampler="cosine", ao_radius=40.0,
                    background=BG, seed=9, traversal=traversal)
        whole = _render(meshes, layout, camera, RenderSettings(**base, tile=64), frame=2)
        split = _render(meshes, layout, camera, RenderSettings(**base, tile=16), frame=2)
        assert np.count_nonzero(_hit_mask(whole)) > 0.2 * whole[..., 0].size
        assert whole.tobytes() == split.tobytes()


# --------------------------------------------------------- 8. kernel features


def test_stack_bucket_is_the_smallest_power_of_two_that_fits():
    for depth in range(201):
        b = stack_bucket(depth)
        assert b & (b - 1) == 0 and b >= depth + 2, (depth, b)
        assert b == MIN_STACK or b // 2 < depth + 2, (depth, b)  # no bigger than it needs
    assert stack_bucket(14) == 16 and stack_bucket(15) == 32 and stack_bucket(200) == 256


def test_scenes_in_one_stack_bucket_share_the_kernel_source():
    """Bottom levels of depth 6 and 11 (bucket 16) give one program; depth 16 (bucket 32)
    another. Top levels over 2 and 300 instances likewise share one."""
    rng = np.random.default_rng(4)
    soups = [_scenes.soup(_scenes.random_soup(n, rng)) for n in (30, 500, 5000)]
    bvhs = [build_bvh(m.triangles) for m in soups]
    depths = [tree_depth(b.nodes) for b in bvhs]
    assert depths[0] < depths[1] <= 14 < depths[2], depths
    scenes = [render.upload_scene(None, m, b) for m, b in zip(soups, bvhs)]
    sources = [render.kernel_source(render.scene_features(s)) for s in scenes]
    assert [s.stack_size for s in scenes] == [16, 16, 32]
    assert sources[0] == sources[1] and sources[1] != sources[2]
    # the same for the top level: 2 vs 300 instances of one small mesh
    mesh = Mesh.from_world(np.array(_scenes.box(0.5), dtype=np.float64))
    prepared = prepare_scene(None, [mesh], _bvh)
    slots = prepared.buffers.slots
    frames = []
    for m in (2, 300):
        t = rng.uniform(-20.0, 20.0, (m, 3))
        frames.append(frame_instances(slots, np.zeros(m, dtype=np.int64), np.tile(np.eye(3), (m, 1, 1)), t,
                                      (0.0, 0.0, 50.0)))
    assert frames[0].depth < frames[1].depth <= 14, [fi.depth for fi in frames]
    uploaded = [render.upload_frame(prepared.buffers, fi) for fi in frames]
    assert [fb.tlas_stack_size for fb in uploaded] == [16, 16]
    top = [render.kernel_source(render.scene_features(prepared.buffers, fb)) for fb in uploaded]
    assert top[0] == top[1] and "#define RF_TWO_LEVEL 1" in top[0]
