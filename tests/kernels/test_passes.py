"""Alpha and the AOV passes on real OpenCL, against geometry computed here in float64.

Every expected value comes from the scene's own numbers and the camera convention
(``Camera.ray_directions``, docs/camera.md): which subpixel rays hit a plane, where,
at what camera-space depth, and which instance. Scenes sit far from the origin
(single-level) or are instanced with rotation and scale (two-level), so the frame
offsets and transforms are part of what is checked. The edges are placed so that no
subpixel ray passes within float32 reach of them (asserted), so every comparison of
coverage is exact.
"""

import math

import numpy as np
import pytest

from rayfarm import passes
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.cli import main
from rayfarm.kernels.pipeline import prepare_scene, render_tiles
from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene.camera import Camera
from rayfarm.scene.instancing import SceneLayout, layout_for
from rayfarm.scene.mesh import Mesh
from rayfarm.tiling import split_tiles
from tests.kernels import _scenes

ALL = ("ao", "albedo", "depth", "normal", "position", "instance")
BG = (0.2, 0.3, 0.4)
W, H = 24, 16

# A plane z = Z0 far from the origin, seen straight on from D above it; its right edge is
# the slanted line x = CX + EDGE_A + EDGE_B (y - CY).
CX, CY, Z0, D = 1000.25, -499.5, 200.0, 5.0
EDGE_A, EDGE_B = 0.59, 0.36
HALF = 20.0
STRAIGHT_ON = Camera((CX, CY, Z0 + D), (CX, CY, Z0), (0.0, 1.0, 0.0), 60.0)


def _facing_away(tris):
    """``tris`` wound so their geometric normal points -z (away from a camera above):
    the renderer must turn it to face the camera."""
    tris = np.asarray(tris, dtype=np.float64)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return np.where((n[:, 2] > 0)[:, None, None], tris[:, ::-1], tris)


def _slanted_plane() -> Mesh:
    def edge(y):
        return CX + EDGE_A + EDGE_B * (y - CY)

    lo, hi = CY - HALF, CY + HALF
    corners = [(CX - HALF, lo, Z0), (edge(lo), lo, Z0), (edge(hi), hi, Z0), (CX - HALF, hi, Z0)]
    return Mesh.from_world(_facing_away(_scenes.quad(*corners)))


def _subpixel_rays(camera, w, h, k):
    """float64 (h·k, w·k, 3) unit directions through every subpixel centre."""
    Y, X = np.mgrid[0 : h * k, 0 : w * k]
    return camera.ray_directions((X + 0.5) / (w * k), (Y + 0.5) / (h * k), w / h)


def _on_plane(camera, d, z):
    """float64 hit points of rays ``d`` from the camera on the plane at height z."""
    o = np.asarray(camera.position, dtype=np.float64)
    return o + ((z - o[2]) / d[..., 2])[..., None] * d


def _slanted_truth(k):
    """(hit mask, hit points) of every subpixel of the slanted plane, in float64."""
    p = _on_plane(STRAIGHT_ON, _subpixel_rays(STRAIGHT_ON, W, H, k), Z0)
    beyond = p[..., 0] - (CX + EDGE_A + EDGE_B * (p[..., 1] - CY))
    margin = np.abs(beyond).min()
    assert margin > 1e-3, f"a subpixel ray passes {margin:.2g} from the edge: float32 could flip it"
    return beyond < 0, p


def _block_mean(a, k):
    """float64 mean of each k×k block (the test's own box filter)."""
    a = np.asarray(a, dtype=np.float64)
    return a.reshape(a.shape[0] // k, k, a.shape[1] // k, k, *a.shape[2:]).mean(axis=(1, 3))


def _single(mesh, settings, camera=STRAIGHT_ON):
    prepared = prepare_scene(None, [mesh], lambda m: build_bvh(m.local))
    layout = SceneLayout.single(mesh.content_hash())
    image, _ = render_tiles(prepared, layout, camera, settings)
    return image


def _channel(image, settings, name):
    """One named channel of a tile/frame rendered with ``settings``."""
    return image[..., passes.channel_names(settings.passes, settings.target_error).index(name)]


def _vector(image, settings, prefix):
    """The three channels ``prefix.X/Y/Z`` (or ``.R/.G/.B``) as (..., 3)."""
    names = passes.channel_names(settings.passes, settings.target_error)
    return image[..., [i for i, n in enumerate(names) if n.startswith(prefix + ".")]]


@pytest.fixture(scope="module")
def slanted():
    return _slanted_plane()


# ------------------------------------------------------------------ alpha


@pytest.mark.parametrize("k", [1, 4])
def test_alpha_is_the_covered_fraction_of_subpixels_at_a_slanted_edge(slanted, k):
    hit, _ = _slanted_truth(k)
    settings = RenderSettings(width=W, height=H, supersampling=k, samples=4, sampler="cosine", background=BG,
                              tile=7)
    image = _single(slanted, settings)
    assert np.array_equal(image[..., 3], hit.astype(np.float32))  # 1 on a hit, 0 on a miss
    assert np.array_equal(image[~hit][:, :3], np.tile(np.float32(BG), (np.count_nonzero(~hit), 1)))
    pixels = passes.downsample(image, k, passes.channel_names())
    coverage = _block_mean(hit, k)
    assert np.array_equal(pixels[..., 3], coverage.astype(np.float32))  # m / k² is exact in float32
    assert len(np.unique(coverage)) >= (2 if k == 1 else 12)  # the edge crosses pixels at many fractions
    assert coverage.min() == 0.0 and coverage.max() == 1.0


def test_background_alpha_1_is_opaque_everywhere(slanted):
    hit, _ = _slanted_truth(2)
    settings = RenderSettings(width=W, height=H, supersampling=2, samples=4, sampler="cosine", background=BG,
                              background_alpha=1.0)
    image = _single(slanted, settings)
    assert (~hit).any() and np.all(image[..., 3] == 1.0)
    assert np.array_equal(image[~hit][:, :3], np.tile(np.float32(BG), (np.count_nonzero(~hit), 1)))


def test_alpha_with_an_error_target_is_coverage_too(slanted):
    hit, _ = _slanted_truth(2)
    base = dict(width=W, height=H, supersampling=2, samples=4, sampler="cosine", background=BG)
    image = _single(slanted, RenderSettings(**base, target_error=0.05))
    assert np.array_equal(image[..., 3], hit.astype(np.float32))
    opaque = _single(slanted, RenderSettings(**base, target_error=0.05, background_alpha=1.0))
    assert np.all(opaque[..., 3] == 1.0)


# ------------------------------------------------------------------ surface passes


def test_depth_normal_position_of_a_plane_seen_straight_on(slanted):
    k = 4
    hit, p = _slanted_truth(k)
    settings = RenderSettings(width=W, height=H, supersampling=k, samples=4, sampler="cosine", background=BG,
                              albedo=0.5, passes=ALL)
    image = _single(slanted, settings)
    z = _channel(image, settings, "Z")
    # Z is camera-space depth: D everywhere on the plane, though the rays' lengths differ
    np.testing.assert_allclose(z[hit], D, rtol=0, atol=5e-5)
    ray_length = np.linalg.norm(p - np.asarray(STRAIGHT_ON.position), axis=-1)
    assert (ray_length[hit] - D).max() > 1.0  # so a distance along the ray would fail here
    n = _vector(image, settings, "N")
    np.testing.assert_allclose(np.linalg.norm(n[hit].astype(np.float64), axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(n[hit], np.tile([0.0, 0.0, 1.0], (hit.sum(), 1)), atol=1e-7)  # faces the camera
    np.testing.assert_allclose(_vector(image, settings, "P")[hit], p[hit], rtol=0, atol=2e-4)
    assert np.all(_channel(image, settings, "instance")[hit] == 0.0)  # single level: the one mesh
    assert np.all(_channel(image, settings, "ao")[hit] == 1.0)  # an open plane under the sky
    assert np.all(_vector(image, settings, "albedo")[hit] == np.float32(0.5))
    # misses: +inf depth, zero vectors, -1 instance, zero ao and albedo
    assert np.all(z[~hit] == np.inf)
    for prefix in ("N", "P", "albedo"):
        assert np.all(_vector(image, settings, prefix)[~hit] == 0.0)
    assert np.all(_channel(image, settings, "instance")[~hit] == -1.0)
    assert np.all(_channel(image, settings, "ao")[~hit] == 0.0)


@pytest.mark.parametrize("k", [2, 3])
def test_centre_passes_come_from_the_centre_subpixel_and_box_passes_are_premultiplied(slanted, k):
    hit, p = _slanted_truth(k)
    settings = RenderSettings(width=W, height=H, supersampling=k, samples=4, sampler="cosine", background=BG,
                              albedo=0.5, passes=ALL)
    names = passes.channel_names(settings.passes)
    pixels = passes.downsample(_single(slanted, settings), k, names)
    c = k // 2  # written out: subpixel (k // 2, k // 2) of each block
    centre_hit, centre_p = hit[c::k, c::k], p[c::k, c::k]
    np.testing.assert_allclose(_vector(pixels, settings, "P")[centre_hit], centre_p[centre_hit], atol=2e-4)
    assert np.all(_channel(pixels, settings, "Z")[~centre_hit] == np.inf)
    assert np.all(_channel(pixels, settings, "instance") == np.where(centre_hit, 0.0, -1.0))
    # the pixel-centre ray lands measurably elsewhere for even k: the rule is visible
    centre_ray = _on_plane(STRAIGHT_ON, _subpixel_rays(STRAIGHT_ON, W, H, 1), Z0)
    offset = np.abs(centre_ray - centre_p)[..., :2].max()
    assert offset > 0.01 if k % 2 == 0 else offset < 1e-9
    coverage = _block_mean(hit, k).astype(np.float32)
    assert np.array_equal(_channel(pixels, settings, "ao"), coverage)  # ao 1 on hits, box-filtered
    assert np.array_equal(_channel(pixels, settings, "A"), coverage)
    np.testing.assert_allclose(_vector(pixels, settings, "albedo"), 0.5 * coverage[..., None].repeat(3, -1),
                               rtol=1e-6)


def test_ao_times_albedo_is_the_beauty_and_albedo_is_the_material():
    """A box on a floor (AO < 1 in the corners), material Kd: at k = 1 each pixel's beauty
    is its albedo times its ao, exactly (the same float32 product)."""
    kd = (0.9, 0.25, 0.1)
    scene = _scenes.soup(_scenes.floor_square(3.0) + _scenes.box(0.5, (0.0, 0.5, 0.0)), kd=kd)
    mesh = Mesh.from_world(scene.triangles.astype(np.float64), scene.material_index, scene.materials)
    camera = Camera((1.5, 2.0, 2.5), (0.0, 0.3, 0.0), (0.0, 1.0, 0.0), 50.0)
    settings = RenderSettings(width=20, height=14, supersampling=1, samples=16, sampler="cosine", ao_radius=1.0,
                              passes=("ao", "albedo"))
    image = _single(mesh, settings, camera)
    hit = image[..., 3] == 1.0
    ao, albedo = _channel(image, settings, "ao"), _vector(image, settings, "albedo")
    assert hit.sum() > 100 and (ao[hit] < 1.0).any() and (ao[hit] > 0.0).all()
    assert np.all(albedo[hit] == np.float32(kd)) and np.all(albedo[~hit] == 0.0)
    assert np.array_equal(image[..., :3], albedo * ao[..., None])  # misses: black background, 0 x 0


# ------------------------------------------------------------------ instances


def _rot_z(deg, translate, scale=1.0):
    """float64 (3, 4) [scale · Rz(deg) | translate], written out."""
    a = math.radians(deg)
    m = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]) * scale
    return np.hstack([m, np.asarray(translate, dtype=np.float64)[:, None]])


GROUND_HALF = 50.0
TWO_LEVEL_CAMERA = Camera((0.1, 0.05, 8.0), (0.1, 0.05, 0.0), (0.0, 1.0, 0.0), 50.0)
OBJECTS = [_rot_z(30.0, (-1.5, 0.2, 1.0)), _rot_z(-10.0, (1.6, -0.3, 2.0), 0.8)]  # instances 1 and 2


@pytest.fixture(scope="module")
def instanced():
    """A ground plane (the static scene: instance 0) and two instances of one unit
    square (|x|, |y| <= 1 in its own frame) above it, one rotated, one also scaled."""
    g = GROUND_HALF
    ground = Mesh.from_world(_facing_away(_scenes.quad((-g, -g, 0.0), (g, -g, 0.0), (g, g, 0.0), (-g, g, 0.0))))
    square = Mesh.from_world(np.array(_scenes.quad((-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)), np.float64))
    items = [(0, np.hstack([np.eye(3), np.zeros((3, 1))]))] + [(1, a) for a in OBJECTS]
    layout = layout_for([ground.content_hash(), square.content_hash()], {0: items}, force_two_level=True)
    assert layout.two_level and layout.affine
    return prepare_scene(None, [ground, square], lambda m: build_bvh(m.local)), layout


def _instanced_truth(k):
    """(instance id, hit point, far from every edge) per subpixel, in float64: the nearest
    (highest) plane whose shape contains the ray's point on it."""
    d = _subpixel_rays(TWO_LEVEL_CAMERA, 32, 24, k)
    ids = np.zeros(d.shape[:2], dtype=np.float64)
    points = _on_plane(TWO_LEVEL_CAMERA, d, 0.0)
    clear = np.ones(d.shape[:2], dtype=bool)
    for i, a in enumerate(OBJECTS, start=1):  # ascending height: a later one is in front
        p = _on_plane(TWO_LEVEL_CAMERA, d, a[2, 3])
        local = (p - a[:, 3]) @ np.linalg.inv(a[:, :3]).T
        reach = np.abs(local[..., :2]).max(axis=-1)
        clear &= np.abs(reach - 1.0) > 1e-2
        inside = reach < 1.0
        ids[inside], points[inside] = i, p[inside]
    return ids, points, clear


@pytest.mark.parametrize("k", [1, 2])
def test_instance_ids_depth_and_position_of_an_instanced_scene(instanced, k):
    prepared, layout = instanced
    settings = RenderSettings(width=32, height=24, supersampling=k, samples=4, sampler="cosine", passes=ALL,
                              tile=9)
    image, _ = render_tiles(prepared, layout, TWO_LEVEL_CAMERA, settings)
    ids, points, clear = _instanced_truth(k)
    assert set(np.unique(ids[clear])) == {0.0, 1.0, 2.0}
    got = _channel(image, settings, "instance")
    assert np.array_equal(got[clear], ids[clear])
    depth = TWO_LEVEL_CAMERA.position[2] - points[..., 2]
    np.testing.assert_allclose(_channel(image, settings, "Z")[clear], depth[clear], atol=2e-5)
    np.testing.assert_allclose(_vector(image, settings, "P")[clear], points[clear], atol=2e-5)
    n = _vector(image, settings, "N")[clear]
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (len(n), 1)), atol=1e-6)
    pixels = passes.downsample(image, k, passes.channel_names(settings.passes))
    c = k // 2
    centre_clear = clear[c::k, c::k]
    assert np.array_equal(_channel(pixels, settings, "instance")[centre_clear], ids[c::k, c::k][centre_clear])


# ------------------------------------------------------------------ invariance


def _tiles_then_downsample(prepared, layout, camera, settings, tile):
    """The farm's path: each tile rendered and downsampled alone, placed in the frame."""
    names = passes.channel_names(settings.passes, settings.target_error)
    k = settings.supersampling
    frame = np.full((settings.height, settings.width, len(names)), np.nan, np.float32)
    for t in split_tiles(settings.width, settings.height, tile):
        sub, _ = prepared.render(layout, camera, settings, t, 0)
        frame[t.y0 : t.y0 + t.h, t.x0 : t.x0 + t.w] = passes.downsample(sub, k, names)
    return frame


@pytest.mark.parametrize("target", [0.0, 0.05])
@pytest.mark.parametrize("scene", ["single", "instanced"])
def test_every_pass_is_invariant_to_tiles(slanted, instanced, scene, target):
    if scene == "single":
        prepared = prepare_scene(None, [slanted], lambda m: build_bvh(m.local))
        layout, camera = SceneLayout.single(slanted.content_hash()), STRAIGHT_ON
    else:
        (prepared, layout), camera = instanced, TWO_LEVEL_CAMERA
    settings = RenderSettings(width=21, height=13, supersampling=2, samples=4, sampler="cosine", passes=ALL,
                              target_error=target, pixel_jitter=True)
    whole = _tiles_then_downsample(prepared, layout, camera, settings, 4096)
    split = _tiles_then_downsample(prepared, layout, camera, settings, 5)
    assert whole.tobytes() == split.tobytes()
    assert np.isinf(_channel(whole, settings, "Z")).any() == (scene == "single")


def test_an_error_target_gives_the_surface_passes_of_a_fixed_count_render(instanced):
    prepared, layout = instanced
    base = dict(width=24, height=16, supersampling=2, samples=4, sampler="cosine", passes=ALL)
    fixed, _ = render_tiles(prepared, layout, TWO_LEVEL_CAMERA, RenderSettings(**base))
    settings = RenderSettings(**base, target_error=0.05)
    target, _ = render_tiles(prepared, layout, TWO_LEVEL_CAMERA, settings)
    for name in ("Z", "N.X", "N.Y", "N.Z", "P.X", "P.Y", "P.Z", "instance", "albedo.R", "A"):
        assert np.array_equal(_channel(target, settings, name), _channel(fixed, RenderSettings(**base), name)), name
    ao = _channel(target, settings, "ao")
    assert 0.0 < ao.min() and ao.max() <= 1.0  # every subpixel hits the ground here


# ------------------------------------------------------------------ render-still files


@pytest.fixture(scope="module")
def plane_obj(tmp_path_factory):
    mesh = _slanted_plane()
    path = tmp_path_factory.mktemp("obj") / "plane.obj"
    return _scenes.write_soup_obj(path, mesh.local.astype(np.float64) + np.asarray(mesh.centre))


def _still(plane_obj, out, *extra):
    cam = ["--position", str(CX), str(CY), str(Z0 + D), "--look-at", str(CX), str(CY), str(Z0), "--fov", "60"]
    return main(["render-still", str(plane_obj), *cam, "--width", str(W), "--height", str(H), "--samples", "4",
                 "--sampler", "cosine", "-o", str(out), *extra])


def test_render_still_writes_the_requested_passes_as_named_exr_channels(plane_obj, tmp_path):
    from rayfarm.images import read_channels

    assert _still(plane_obj, tmp_path / "aov.exr", "--passes", "depth,instance") == 0
    channels = read_channels(tmp_path / "aov.exr")
    assert set(channels) == {"R", "G", "B", "A", "Z", "instance"}  # ao, albedo, N, P not asked for: absent
    hit, _ = _slanted_truth(2)  # the still's k is 2: its centre subpixel is (1, 1)
    centre = hit[1::2, 1::2]
    np.testing.assert_allclose(channels["Z"][centre], D, atol=5e-5)
    assert np.all(channels["Z"][~centre] == np.inf)
    assert np.array_equal(channels["instance"], np.where(centre, 0.0, -1.0).astype(np.float32))
    assert np.array_equal(channels["A"], _block_mean(hit, 2).astype(np.float32))
    assert _still(plane_obj, tmp_path / "plain.exr") == 0
    assert set(read_channels(tmp_path / "plain.exr")) == {"R", "G", "B", "A"}


def test_render_still_background_alpha_flag(plane_obj, tmp_path):
    from rayfarm.images import read_channels

    assert _still(plane_obj, tmp_path / "opaque.exr", "--background-alpha", "1") == 0
    assert np.all(read_channels(tmp_path / "opaque.exr")["A"] == 1.0)


@pytest.mark.parametrize("flags, words", [
    (["--passes", "depth,dpeth"], "unknown pass 'dpeth'; the passes are ao, albedo, depth, normal, position, instance"),
    (["--passes", "depth"], "write an .exr"),  # with -o x.png below
    (["--background-alpha", "2"], "--background-alpha"),
])
def test_render_still_refuses_bad_pass_options_with_exit_2(plane_obj, tmp_path, capsys, flags, words):
    out = tmp_path / ("x.png" if words == "write an .exr" else "x.exr")
    assert _still(plane_obj, out, *flags) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()
