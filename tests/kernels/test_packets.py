"""Packets (kernels/packets.cl): 16 rays per work-item give the single-ray walk's closest
hits bit for bit and its any-hit answers exactly, and render_tile with packets (primary
rays by 4 x 4 blocks, AO rays 16 at a time) renders the same subpixels bit for bit.

The packet walk tests each node and triangle against 16 rays in float16 lanes, each lane
doing the single-ray arithmetic, so (t, leaf) must be identical on every ray: coherent
packets (camera-like 4 x 4 blocks), packets whose rays disagree in sign or permutation
(traced ray by ray), packets that thin out below two rays (finished ray by ray from a
node), a last packet with fewer than 16 rays, and ties. The single-ray walk itself is
held against the float64 brute force in test_wide.py and test_intersect.py; the packets
are held against it here too.
"""

import dataclasses
import tomllib

import numpy as np
import pytest

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.errors import JobSpecError
from rayfarm.kernels import render
from rayfarm.kernels.features import KernelFeatures
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from tests.conftest import REPO, SCENES, requires_shared
from tests.kernels import _scenes
from tests.kernels.test_intersect import check_closest, random_rays


def _packets_problem() -> str:
    from rayfarm.kernels import device

    return device.packets_problem(device.get_device())


# Where the default device cannot run packets, scene_features turns them off, and a
# packet-against-single comparison would compare single rays with themselves.
requires_packets = pytest.mark.skipif(bool(_packets_problem()), reason=f"no packets here: {_packets_problem()}")


def _wide(mesh, builder="sweep"):
    return render.upload_scene(None, mesh, build_bvh(mesh.triangles, builder), "wide")


def block_rays(origin, look, width, height, fov_deg, rng=None):
    """Pinhole rays of a (width x height) grid in 4 x 4 block order (the packets' order):
    rays 16 g .. 16 g + 15 are one block. ``rng`` jitters each ray inside its pixel."""
    origin, look = np.asarray(origin, float), np.asarray(look, float)
    f = (look - origin) / np.linalg.norm(look - origin)
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    x, y = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    if rng is not None:
        x, y = x + rng.uniform(-0.5, 0.5, x.shape), y + rng.uniform(-0.5, 0.5, y.shape)
    s = np.tan(np.radians(fov_deg) / 2)
    d = (f + ((2 * x / width - 1) * s * width / height)[..., None] * r + ((1 - 2 * y / height) * s)[..., None] * u)
    d = d.reshape(height // 4, 4, width // 4, 4, 3).transpose(0, 2, 1, 3, 4).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(origin, d.shape)
    return o.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)


def assert_packets_match(scene, o, d):
    """Packets and single rays: the same (t, leaf) on every ray, bit for bit; the leaves."""
    t1, leaf1, _ = render.closest_hit(scene, o, d)
    t16, leaf16, _ = render.closest_hit(scene, o, d, packets=True)
    assert np.array_equal(leaf1, leaf16), f"{np.count_nonzero(leaf1 != leaf16)} of {len(o)} leaves differ"
    assert np.array_equal(t1.view(np.uint32), t16.view(np.uint32)), f"{np.count_nonzero(t1 != t16)} t differ"
    return leaf16


@requires_packets
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_coherent_blocks_on_random_soups(seed):
    """Camera blocks over a soup of 600 triangles, from outside and from inside it, with and
    without jitter; also held against the float64 brute force."""
    rng = np.random.default_rng(seed)
    tris = _scenes.random_soup(600, rng)
    mesh = _scenes.soup(tris)
    scene = _wide(mesh, ["sweep", "binned", "median"][seed - 1])
    tris64 = mesh.triangles.astype(np.float64)
    for origin in ((0.3, 0.4, 2.5), (0.1, 0.2, 0.1)):  # outside the cube [-1, 1]^3, and inside
        o, d = block_rays(origin, (0.0, 0.0, 0.0), 64, 48, 60.0, rng if seed == 2 else None)
        leaf = assert_packets_match(scene, o, d)
        assert np.count_nonzero(leaf != render.NO_HIT) > len(o) // 4
        assert check_closest(scene, tris64, o, d, "ordered", packets=True) > len(o) // 4


@requires_packets
def test_incoherent_packets_and_a_short_last_packet():
    """Isotropic rays (packets mixing signs and permutations go ray by ray) and a ray count
    that leaves the last packet with 5 rays."""
    rng = np.random.default_rng(7)
    mesh = _scenes.soup(_scenes.random_soup(400, rng))
    scene = _wide(mesh)
    o, d = random_rays(mesh.triangles.astype(np.float64), 16 * 200 + 5, rng)
    leaf = assert_packets_match(scene, o, d)
    assert np.count_nonzero(leaf != render.NO_HIT) > 1000


@requires_packets
def test_packets_that_split_and_thin_out():
    """Blocks straddling a box's silhouette and corners: packets whose rays part at nodes,
    some lanes miss everything, others go on alone (the ray-by-ray finish)."""
    mesh = _scenes.soup(np.concatenate([_scenes.box(0.3, (x, y, 0.0)) for x in (-1, 0, 1) for y in (-1, 0, 1)]))
    scene = _wide(mesh)
    o, d = block_rays((0.05, 0.1, 4.0), (0.0, 0.0, 0.0), 96, 64, 50.0)
    leaf = assert_packets_match(scene, o, d)
    hits = np.count_nonzero(leaf != render.NO_HIT)
    assert 0.1 * len(o) < hits < 0.9 * len(o)


@requires_packets
def test_ties_go_to_the_same_leaf():
    """Twenty copies of one square seen through coherent blocks: every hit is a tie in t."""
    mesh = _scenes.soup(np.concatenate([np.array(_scenes.floor_square(1.0))] * 20))
    scene = _wide(mesh)
    o, d = block_rays((0.3, 2.0, 0.9), (0.0, 0.0, 0.0), 32, 32, 45.0)
    leaf = assert_packets_match(scene, o, d)
    assert np.count_nonzero(leaf != render.NO_HIT) > 0.5 * len(o)


@requires_packets
def test_axis_parallel_packets():
    """Every ray along -z (inv_d = +-inf on x and y, NaN slabs in the face planes)."""
    mesh = _scenes.soup(_scenes.box(1.0))
    scene = _wide(mesh)
    g = np.linspace(-1.0, 1.0, 32)
    x, y = np.meshgrid(g, g)
    o = np.c_[x.ravel(), y.ravel(), np.full(x.size, 3.0)]
    d = np.broadcast_to([0.0, 0.0, -1.0], o.shape)
    leaf = assert_packets_match(scene, o, d)
    assert np.all(leaf != render.NO_HIT)


def assert_any_packets_match(scene, o, d, tmax):
    """Packets and single rays: the same any-hit answer on every ray; the answers."""
    single = render.any_hit(scene, o, d, tmax)
    packed = render.any_hit(scene, o, d, tmax, packets=True)
    assert np.array_equal(single, packed), f"{np.count_nonzero(single != packed)} of {len(o)} answers differ"
    return packed


def hemisphere_rays(points, normals, per_point, rng):
    """AO-like rays: ``per_point`` cosine-ish directions around each normal, consecutive
    per point (render_tile's order), from points pushed off the surface."""
    o = np.repeat(points + 1e-4 * normals, per_point, axis=0)
    n = np.repeat(normals, per_point, axis=0)
    d = rng.normal(size=o.shape)
    d = np.where((d * n).sum(1, keepdims=True) < 0, -d, d) + n
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@requires_packets
@pytest.mark.parametrize("seed", [1, 2])
def test_any_hit_packets_on_random_soups(seed):
    """Random rays with random tmax (0 included) and a short last packet; also held
    against the float64 brute force, as the single-ray any hit is."""
    from rayfarm.bvh_cache.reference import brute_any_hit
    from tests.kernels.test_intersect import _ambiguous_any

    rng = np.random.default_rng(seed)
    mesh = _scenes.soup(_scenes.random_soup(500, rng))
    scene = _wide(mesh)
    o, d = random_rays(mesh.triangles.astype(np.float64), 16 * 150 + 11, rng)
    tmax = rng.uniform(0.0, 2.0, len(o)).astype(np.float32).astype(np.float64)
    tmax[:50] = 0.0
    packed = assert_any_packets_match(scene, o, d, tmax)
    assert 0.1 * len(o) < np.count_nonzero(packed) < 0.9 * len(o)
    assert not packed[:50].any()
    tris64 = mesh.triangles.astype(np.float64)
    reference = brute_any_hit(tris64, o, d, tmax)
    for i in np.nonzero(packed != reference)[0]:  # only where float32 cannot decide, as test_intersect allows
        assert _ambiguous_any(tris64, o[i], d[i], tmax[i]), f"ray {i}"


@requires_packets
def test_any_hit_packets_of_ao_rays():
    """Sixteen hemisphere rays per point on the floor of a box of boxes: packets share an
    origin, mix signs and permutations, and leave the packet as they are occluded."""
    rng = np.random.default_rng(3)
    boxes = [_scenes.box(0.2, (x, 0.2, z)) for x in (-0.6, 0.0, 0.6) for z in (-0.6, 0.0, 0.6)]
    mesh = _scenes.soup(np.concatenate([np.array(_scenes.floor_square(1.0))] + boxes))
    scene = _wide(mesh)
    points = np.c_[rng.uniform(-1, 1, 300), np.zeros(300), rng.uniform(-1, 1, 300)]
    normals = np.broadcast_to([0.0, 1.0, 0.0], points.shape)
    for per_point, radius in ((16, 0.5), (8, np.inf), (5, 0.3)):
        o, d = hemisphere_rays(points, normals, per_point, rng)
        packed = assert_any_packets_match(scene, o, d, np.full(len(o), radius))
        assert 0.05 * len(o) < np.count_nonzero(packed) < 0.95 * len(o)


@requires_packets
def test_any_hit_packets_with_tmax_at_the_hit():
    """Short segments ending at their first hit, one float32 step before it, at it and one
    step past it: where the packets skip nodes outside the box of their segments
    (rf_segment_bounds), the answers still equal the single-ray walk's on every ray."""
    from rayfarm.bvh_cache.reference import brute_closest_hit

    rng = np.random.default_rng(5)
    mesh = _scenes.soup(_scenes.random_soup(400, rng))
    scene = _wide(mesh)
    o, d = random_rays(mesh.triangles.astype(np.float64), 16 * 120, rng)
    _, t = brute_closest_hit(mesh.triangles.astype(np.float64), o, d)
    hit = np.isfinite(t)
    o, d, t = o[hit], d[hit], t[hit].astype(np.float32)
    answers = []
    for tmax in (np.nextafter(t, np.float32(0)), t, np.nextafter(t, np.float32(np.inf))):
        answers.append(assert_any_packets_match(scene, o, d, tmax.astype(np.float64)))
    assert answers[0].mean() < answers[1].mean() <= answers[2].mean() and answers[2].mean() > 0.9  # ends at hits


@requires_packets
def test_any_hit_packets_inside_a_closed_sphere():
    """Every ray from inside a watertight icosphere is occluded, packets included."""
    rng = np.random.default_rng(11)
    scene = _wide(_scenes.soup(_scenes.icosphere(4)))
    o = np.repeat(rng.uniform(-0.3, 0.3, (2000, 3)), 16, axis=0)
    d = rng.normal(size=o.shape)
    packed = assert_any_packets_match(scene, o, d, np.full(len(o), np.inf))
    assert packed.all()


@requires_packets
def test_render_tile_with_packets_is_bit_identical():
    """The Cornell box through render_tile, packets on and off: every channel of every
    subpixel, AOV passes included, on whole frames and on ragged tiles (edges that cut
    4 x 4 blocks), at k = 1 and 2, with and without pixel jitter, at one AO sample and more."""
    from rayfarm.scene.mesh import load_mesh

    scene = _wide(load_mesh(REPO / "examples/cornell-box/CornellBox-Original.obj"))
    camera = Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0)
    cases = [
        (RenderSettings(width=48, height=40, supersampling=2, samples=6, sampler="cosine", ao_radius=0.5,
                        passes=("depth", "normal", "albedo", "ao")), Tile(0, 0, 48, 40)),
        (RenderSettings(width=50, height=37, supersampling=1, samples=4, sampler="fibonacci", pixel_jitter=True),
         Tile(7, 5, 23, 19)),
        (RenderSettings(width=50, height=37, supersampling=3, samples=2, sampler="ring"), Tile(30, 20, 1, 1)),
        (RenderSettings(width=30, height=22, supersampling=1, samples=20, sampler="uniform", ao_radius=0.8,
                        background_alpha=1.0), Tile(0, 0, 30, 22)),
        (RenderSettings(width=30, height=22, supersampling=2, samples=16, sampler="ring-jittered"),
         Tile(3, 2, 9, 7)),
        (RenderSettings(width=50, height=37, supersampling=1, samples=1, sampler="cosine", ao_radius=0.5,
                        passes=("ao", "albedo")), Tile(3, 4, 41, 29)),  # one AO ray: the lanes as they stand
    ]
    for settings, tile in cases:
        on, stats_on = render.render_tile(scene, camera, settings, tile)
        off, stats_off = render.render_tile(scene, camera, dataclasses.replace(settings, packets=False), tile)
        assert on.tobytes() == off.tobytes()
        assert stats_on.rays == stats_off.rays
        assert np.count_nonzero(on[..., 3] == 1.0) > 0


@requires_packets
@requires_shared
def test_render_tile_with_packets_on_sibenik_is_bit_identical():
    """Sibenik's standard view through render_tile, packets on and off: the shading in
    lanes (barycentrics, hit point, AO origin, normal, frame) and the primary rays in lanes
    meet every orientation of a real scene's triangles; with AOV passes and pixel jitter."""
    from rayfarm.scene.mesh import load_mesh

    entry = tomllib.loads((SCENES / "cameras.toml").read_text())["sibenik"]
    scene = _wide(load_mesh(SCENES.parent / entry["mesh"]))
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), entry["fov"])
    for settings in (RenderSettings(width=96, height=54, supersampling=2, samples=2, sampler="fibonacci",
                                    ao_radius=float(entry["ao_radius"]), passes=("depth", "normal", "position", "ao")),
                     RenderSettings(width=90, height=50, supersampling=1, samples=1, sampler="fibonacci",
                                    pixel_jitter=True)):
        tile = Tile(0, 0, settings.width, settings.height)
        on, _ = render.render_tile(scene, camera, settings, tile)
        off, _ = render.render_tile(scene, camera, dataclasses.replace(settings, packets=False), tile)
        assert on.tobytes() == off.tobytes()
        assert np.count_nonzero(on[..., 3] == 1.0) > on[..., 3].size // 2


@requires_packets
@requires_shared
@pytest.mark.parametrize("name", ["sibenik", "conference"])
def test_standard_views_in_packets(name):
    """Every camera ray of the standard view, in 4 x 4 blocks, packets against single rays."""
    from rayfarm.scene.mesh import load_mesh

    entry = tomllib.loads((SCENES / "cameras.toml").read_text())[name]
    scene = _wide(load_mesh(SCENES.parent / entry["mesh"]))
    camera = Camera(tuple(entry["position"]), tuple(entry["look_at"]), tuple(entry["up"]), entry["fov"])
    settings = RenderSettings(width=160, height=96, supersampling=1, samples=1, sampler="cosine")
    rays = render.export_rays(scene, camera, settings, Tile(0, 0, 160, 96))
    d = rays["primary_dir"].reshape(24, 4, 40, 4, 3).transpose(0, 2, 1, 3, 4).reshape(-1, 3)
    o = np.broadcast_to(rays["primary_origin"], d.shape)
    leaf = assert_packets_match(scene, o, d)
    assert np.count_nonzero(leaf != render.NO_HIT) > len(d) // 2


def test_packets_only_where_the_kernels_have_them():
    """The seed layout and two-level scenes have no packet walk: asking is a ValueError in
    KernelFeatures, and scene_features turns the setting off for them."""
    with pytest.raises(ValueError, match="packets need the wide layout"):
        KernelFeatures(layout="seed", packets=True)
    with pytest.raises(ValueError, match="single-level"):
        KernelFeatures(layout="wide", two_level=True, packets=True)
    mesh = _scenes.soup(_scenes.box(1.0))
    bvh = build_bvh(mesh.triangles)
    seed = render.upload_scene(None, mesh, bvh)
    wide = render.upload_scene(None, mesh, bvh, "wide")
    assert not render.scene_features(seed, packets=True).packets
    assert render.scene_features(wide, packets=True).packets == render.packets_supported(wide.device)
    assert not render.scene_features(wide, packets=False).packets


def test_job_spec_packets_must_be_a_bool():
    from rayfarm.scene.jobspec import render_settings

    assert render_settings({"packets": False}).packets is False
    assert render_settings({}).packets is True
    with pytest.raises(JobSpecError, match="packets"):
        render_settings({"packets": "yes"})


class _Platform:
    def __init__(self, version):
        self.version = version


class _Device:
    """What packets_problem reads of an OpenCL device: its type and its platform's version."""

    def __init__(self, cpu, version):
        import pyopencl as cl

        self.type = cl.device_type.CPU if cpu else cl.device_type.GPU
        self.platform = _Platform(version)


def test_packets_need_a_cpu_and_pocl_3_1():
    """PoCL 3.0 miscompiles the packet kernels (device.MIN_PACKET_POCL): no packets there,
    nor on GPUs; PoCL 3.1 and later and other CPU runtimes get them."""
    from rayfarm.kernels.device import packets_problem

    assert "PoCL 3.0 miscompiles" in packets_problem(_Device(True, "OpenCL 3.0 PoCL 3.0-rc2  Linux, Release"))
    assert "CPU" in packets_problem(_Device(False, "OpenCL 3.0 PoCL 3.1 Linux"))
    assert packets_problem(_Device(True, "OpenCL 3.0 PoCL 3.1+debian  Linux, None+Asserts")) == ""
    assert packets_problem(_Device(True, "OpenCL 3.0 PoCL 4.0 Linux")) == ""
    assert packets_problem(_Device(True, "OpenCL 3.0 LINUX")) == ""  # another vendor's CPU runtime
