"""render_tile and render-still: traversals agree, tiles do not matter, the still
matches a float64 numpy render, AO origins never self-intersect, programs compile once."""

import math
import os

import numpy as np
import pytest

from rayfarm.cli import main
from rayfarm.errors import JobSpecError
from rayfarm.images import read_exr
from rayfarm.kernels import device as devmod
from rayfarm.kernels import render
from rayfarm.kernels.reference import reference_pixels
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scene.camera import Camera
from rayfarm.downsample import box_downsample
from tests.conftest import EXAMPLES, SCENES, requires_shared
from tests.kernels import _scenes

CORNELL = EXAMPLES / "cornell-box" / "CornellBox-Original.obj"
CORNELL_CAMERA = Camera((0.0, 1.0, 3.4), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 45.0)


@pytest.fixture(scope="module")
def cornell():
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(CORNELL)
    return mesh, render.upload_scene(None, mesh, build_bvh(mesh.triangles))


def _tiles(xs, ys):
    return [Tile(x0, y0, x1 - x0, y1 - y0) for y0, y1 in zip(ys, ys[1:]) for x0, x1 in zip(xs, xs[1:])]


def _assemble(scene, camera, settings, tiles):
    k = settings.supersampling
    image = np.full((settings.height * k, settings.width * k, 4), np.nan, dtype=np.float32)
    for t in tiles:
        rgba, _ = render.render_tile(scene, camera, settings, t)
        image[t.y0 * k:(t.y0 + t.h) * k, t.x0 * k:(t.x0 + t.w) * k] = rgba
    return image


@pytest.mark.parametrize("sampler", ["ring-jittered", "cosine", "fibonacci"])
def test_tile_split_invariance(cornell, sampler):
    _, scene = cornell
    settings = RenderSettings(width=37, height=23, supersampling=2, samples=12, sampler=sampler, ao_radius=0.5)
    whole = _assemble(scene, CORNELL_CAMERA, settings, [Tile(0, 0, 37, 23)])
    split = _assemble(scene, CORNELL_CAMERA, settings, _tiles([0, 5, 6, 17, 37], [0, 3, 11, 23]))
    assert whole.tobytes() == split.tobytes()


def test_traversals_a_and_b_give_the_same_image(cornell):
    _, scene = cornell
    for sampler in ("cosine", "ring"):
        settings = RenderSettings(width=40, height=30, supersampling=1, samples=8, sampler=sampler, ao_radius=0.5)
        a = _assemble(scene, CORNELL_CAMERA, RenderSettings(**{**settings.__dict__, "traversal": "skip"}),
                      [Tile(0, 0, 40, 30)])
        b = _assemble(scene, CORNELL_CAMERA, settings, [Tile(0, 0, 40, 30)])
        assert a.tobytes() == b.tobytes()


@requires_shared
def test_traversals_agree_on_a_shared_scene():
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(SCENES / "teapot" / "teapot.obj")
    scene = render.upload_scene(None, mesh, build_bvh(mesh.triangles))
    camera = Camera((0.0, 110.0, 220.0), (5.0, 35.0, 0.0), (0.0, 1.0, 0.0), 50.0)
    base = dict(width=48, height=32, supersampling=1, samples=4, sampler="cosine", ao_radius=10.0)
    a = _assemble(scene, camera, RenderSettings(**base, traversal="skip"), [Tile(0, 0, 48, 32)])
    b = _assemble(scene, camera, RenderSettings(**base, traversal="ordered"), [Tile(0, 0, 48, 32)])
    assert a.tobytes() == b.tobytes()
    assert np.count_nonzero(a[..., 0] > 0) > 100


def test_box_downsample_is_the_subpixel_mean():
    rng = np.random.default_rng(3)
    for k in (1, 2, 3, 4):
        img = rng.random((5 * k, 7 * k, 4)).astype(np.float32)
        out = box_downsample(img, k)
        for y in range(5):
            for x in range(7):
                block = img[y * k:(y + 1) * k, x * k:(x + 1) * k].astype(np.float64)
                assert np.allclose(out[y, x], block.reshape(-1, 4).mean(axis=0), rtol=0, atol=1e-7)
    with pytest.raises(ValueError):
        box_downsample(np.zeros((5, 4, 4)), 2)


PIXELS = [(3, 16), (16, 28), (16, 3), (10, 20), (22, 22), (28, 10)]


def test_render_still_matches_float64_reference(cornell, tmp_path):
    """render-still of the Cornell box vs the float64 numpy render of a few pixels."""
    from rayfarm.scheduler.output import read_exr

    mesh, _ = cornell
    out = tmp_path / "cornell.exr"
    args = ["render-still", str(CORNELL), "--position", "0", "1", "3.4", "--look-at", "0", "1", "0", "--fov", "45",
            "--width", "32", "--height", "32", "--supersampling", "2", "--samples", "256", "--sampler", "cosine",
            "--radius", "0.5", "--seed", "11", "-o", str(out)]
    assert main(args) == 0
    image = read_exr(out)
    kd = np.array([m.kd for m in mesh.materials])[mesh.material_index]
    settings = RenderSettings(width=32, height=32, supersampling=2, samples=256, sampler="cosine", ao_radius=0.5,
                              seed=11)
    same_seed = reference_pixels(mesh.triangles, kd, CORNELL_CAMERA, settings, PIXELS)
    got = np.array([image[py, px, :3] for px, py in PIXELS], dtype=np.float64)
    # same directions, float64 geometry: only rays grazing an edge may differ
    assert np.allclose(got, same_seed, atol=0.01), np.c_[got, same_seed]
    # an independent sample (another seed): within 4 standard errors of the pixel mean
    other = reference_pixels(mesh.triangles, kd, CORNELL_CAMERA,
                             RenderSettings(**{**settings.__dict__, "seed": 12345}), PIXELS)
    se = np.sqrt(0.25 / (256 * 4)) * np.sqrt(2)  # binomial variance <= 1/4, 4 subpixels, two estimates
    assert np.all(np.abs(got - other) <= 4 * se + 1e-3)


@pytest.mark.parametrize("scale,offset", [(1e-4, 0.0), (1e-2, 1e3), (1.0, 0.0), (1.0, 1e5), (1e4, 0.0), (1e3, 1e6)])
def test_ao_origins_never_self_intersect(scale, offset):
    """An open tilted plane at any scale and distance from the origin: AO exactly 1."""
    rng = np.random.default_rng(int(math.log10(scale) + 10))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    normal = q[:, 0] if q[1, 0] > 0 else -q[:, 0]
    u, v = q[:, 1], q[:, 2]
    c = np.full(3, offset)
    h = 100.0 * scale
    corners = [c + h * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    scene = _scenes.upload(_scenes.soup(_scenes.quad(*corners)))
    camera = Camera(tuple(c + scale * (normal + 0.3 * u)), tuple(c), (0.0, 0.0, 1.0), 60.0)
    for sampler in ("ring", "cosine"):
        settings = RenderSettings(width=24, height=24, supersampling=1, samples=64, sampler=sampler, albedo=1.0)
        rgba, stats = render.render_tile(scene, camera, settings, Tile(0, 0, 24, 24))
        assert stats.ao_rays == 24 * 24 * stats.samples_per_hit
        assert np.all(rgba[..., 0] == 1.0), f"self-intersection at scale {scale}, offset {offset} ({sampler})"


def test_program_is_compiled_once(cornell):
    _, scene = cornell
    settings = RenderSettings(width=8, height=8, supersampling=1, samples=4, sampler="cosine")
    render.render_tile(scene, CORNELL_CAMERA, settings, Tile(0, 0, 4, 4))
    before = len(devmod._programs)
    for t in _tiles([0, 4, 8], [0, 4, 8]):
        render.render_tile(scene, CORNELL_CAMERA, settings, t)
    assert len(devmod._programs) == before


def test_stats_count_rays(cornell):
    _, scene = cornell
    settings = RenderSettings(width=20, height=20, supersampling=2, samples=32, sampler="ring", ao_radius=0.5)
    rgba, stats = render.render_tile(scene, CORNELL_CAMERA, settings, Tile(2, 3, 10, 7))
    assert rgba.shape == (14, 20, 4) and rgba.dtype == np.float32
    assert stats.primary_rays == 14 * 20
    assert stats.samples_per_hit == 23  # 32 requested -> 3 rings of 12 + 8 + 3
    assert stats.ao_rays % 23 == 0 and 0 < stats.ao_rays <= 14 * 20 * 23
    assert stats.seconds > 0


def test_bad_settings_and_tiles_are_jobspec_errors(cornell):
    _, scene = cornell
    with pytest.raises(JobSpecError, match="outside"):
        render.render_tile(scene, CORNELL_CAMERA, RenderSettings(width=8, height=8), Tile(4, 4, 5, 4))
    with pytest.raises(JobSpecError, match="sampler"):
        render.render_tile(scene, CORNELL_CAMERA, RenderSettings(sampler="nope"), Tile(0, 0, 4, 4))
    with pytest.raises(JobSpecError, match="ao_radius"):
        render.render_tile(scene, CORNELL_CAMERA, RenderSettings(ao_radius=-1.0), Tile(0, 0, 4, 4))


def test_render_still_errors(tmp_path, capsys):
    out = tmp_path / "x.png"
    assert main(["render-still", str(CORNELL), "--position", "0", "1", "3", "--look-at", "0", "1", "3",
                 "-o", str(out)]) == 2
    assert main(["render-still", str(tmp_path / "missing.obj"), "--position", "0", "1", "3", "--look-at", "0", "1",
                 "0", "-o", str(out)]) == 3
    assert main(["render-still", "--camera", "nope", "--cameras", str(tmp_path / "none.toml"), "-o", str(out)]) == 2
    assert main(["render-still", str(CORNELL), "--position", "0", "1", "3", "--look-at", "0", "1", "0",
                 "-o", str(tmp_path / "x.jpg")]) == 2
    # options a job spec rejects are rejected here too (same [render] rules)
    view = [str(CORNELL), "--position", "0", "1", "3", "--look-at", "0", "1", "0", "--width", "4", "--height", "4"]
    for bad in (["--albedo", "-3"], ["--albedo", "nan"], ["--background", "1", "nan", "0"], ["--seed", "-1"],
                ["--tile", "0"], ["--up", "nan", "1", "0"], ["--radius", "nan"]):
        assert main(["render-still", *view, *bad, "-o", str(out)]) == 2, bad
        assert bad[0] in capsys.readouterr().err or bad[0] == "--up"
    assert not out.exists()


def test_image_is_upright_and_not_mirrored():
    """A quad up and to the right of the view axis (+x, +y, looking down -z with y up)
    lands in the top-right quadrant of the image: row 0 is the top, column 0 the left."""
    scene = _scenes.upload(_scenes.soup(_scenes.quad((0.4, 0.3, -2.0), (3.0, 0.3, -2.0), (3.0, 3.0, -2.0),
                                                     (0.4, 3.0, -2.0))))
    camera = Camera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 90.0)
    settings = RenderSettings(width=16, height=8, supersampling=1, samples=4, sampler="cosine", albedo=1.0)
    rgba, _ = render.render_tile(scene, camera, settings, Tile(0, 0, 16, 8))
    hit = rgba[..., 0] > 0
    assert hit.sum() > 10
    rows, cols = np.nonzero(hit)
    assert rows.max() < 4 and cols.min() >= 8


def test_malformed_cameras_file_is_a_jobspec_error(tmp_path, capsys):
    cameras = tmp_path / "cams.toml"
    cameras.write_text('x = 3\n[a]\nposition = "abc"\nlook_at = [0, 0, 0]\n[b]\nposition = [1, 2]\n'
                       'look_at = [0, 0, 0]\n[c]\nposition = [1, 2, 3]\nlook_at = [0, 0, 0]\nfov = "wide"\n')
    for name, words in (("x", "must be a table"), ("a", "position must be 3 numbers"),
                        ("b", "position must be 3 numbers"), ("c", "fov must be a number")):
        assert main(["render-still", str(CORNELL), "--camera", name, "--cameras", str(cameras),
                     "-o", str(tmp_path / "o.png")]) == 2, name
        assert words in capsys.readouterr().err
    assert not (tmp_path / "o.png").exists()


def test_albedo_kd_grey_and_background():
    """An open plane (AO exactly 1): a hit is its Kd, or the one grey albedo, alpha 1; a miss
    the background, alpha 0 (or 1 with background_alpha = 1, the look from before alpha)."""
    kd = (0.9, 0.25, 0.1)
    scene = _scenes.upload(_scenes.soup(_scenes.floor_square(1.0), kd=kd))
    camera = Camera((0.0, 1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 120.0)
    n = 16
    # which pixels hit the square |x|, |z| <= 1, from the camera convention in float64
    s, t = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n)
    d = camera.ray_directions(s, t, 1.0)
    reach = np.maximum(np.abs(d[..., 0]), np.abs(d[..., 2])) / -d[..., 1]  # max(|x|, |z|) on the plane
    inside, outside = reach < 0.999, reach > 1.001
    assert inside.sum() > 20 and outside.sum() > 20
    background = (0.2, 0.4, 0.6)
    base = dict(width=n, height=n, supersampling=1, samples=16, sampler="cosine", background=background)
    for settings, expect in ((RenderSettings(**base), kd), (RenderSettings(**base, albedo=0.5), (0.5, 0.5, 0.5))):
        rgba, _ = render.render_tile(scene, camera, settings, Tile(0, 0, n, n))
        assert np.array_equal(rgba[inside][:, :3], np.tile(np.float32(expect), (inside.sum(), 1)))
        assert np.array_equal(rgba[outside][:, :3], np.tile(np.float32(background), (outside.sum(), 1)))
        assert np.all(rgba[inside][:, 3] == 1.0) and np.all(rgba[outside][:, 3] == 0.0)
    opaque, _ = render.render_tile(scene, camera, RenderSettings(**base, background_alpha=1.0), Tile(0, 0, n, n))
    assert np.all(opaque[..., 3] == 1.0)


def _per_leaf_albedo(scene, mesh):
    """``scene`` with its one albedo row replaced by a row per leaf (albedo_step 1)."""
    import dataclasses

    cl = render._cl()
    rows = np.ascontiguousarray(render._leaf_albedo(mesh, np.asarray(scene.tri_order)))
    buf = cl.Buffer(scene.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=rows)
    return dataclasses.replace(scene, albedo=buf, one_albedo=False)


def test_a_one_material_scene_uploads_one_albedo_row_and_renders_the_same_bits():
    """16 bytes of albedo for the scene, not 16 a triangle; every pixel (colour, AO, the
    albedo pass) as with the row per leaf."""
    rng = np.random.default_rng(7)
    tris = list(_scenes.floor_square(1.0)) + list(rng.uniform(-0.8, 0.8, (200, 3, 3)) * [1, 0.3, 1] + [0, 0.35, 0])
    mesh = _scenes.soup(tris, kd=(0.9, 0.25, 0.1))
    scene = _scenes.upload(mesh)
    assert scene.one_albedo and scene.albedo.size == 16
    camera = Camera((0.0, 1.5, -1.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0)
    settings = RenderSettings(width=24, height=16, supersampling=2, samples=8, sampler="cosine", passes=("albedo",))
    rows = _per_leaf_albedo(scene, mesh)
    assert render.scene_features(scene) == render.scene_features(rows)  # one program for both: a step, not a define
    one, _ = render.render_tile(scene, camera, settings, Tile(0, 0, 24, 16))
    per_leaf, _ = render.render_tile(rows, camera, settings, Tile(0, 0, 24, 16))
    assert one.tobytes() == per_leaf.tobytes()
    hit = one[..., 3] == 1.0
    assert hit.sum() > 100 and np.all(one[hit][:, 4:7] == np.float32((0.9, 0.25, 0.1)))  # the albedo pass: Kd


def test_one_albedo_row_only_where_every_leaf_has_it():
    kd = [(0.9, 0.25, 0.1), (0.2, 0.3, 0.4)]
    two = _scenes.soup(_scenes.floor_square(1.0) + _scenes.floor_square(0.5, y=0.5), kd=kd[0])
    two.materials = two.materials + [type(two.materials[0])(name="n", kd=kd[1], texture=None)]
    two.material_index = np.array([0, 0, 1, 1], np.int32)
    scene = _scenes.upload(two)
    assert not scene.one_albedo and scene.albedo.size == 16 * 4
    white = _scenes.soup(_scenes.floor_square(1.0))
    white.materials = []
    bare = _scenes.upload(white)
    assert bare.one_albedo and render._one_albedo([white], [2]).tobytes() == np.ones(4, np.float32).tobytes()
    a, b = _scenes.soup(_scenes.floor_square(1.0), kd=kd[0]), _scenes.soup(_scenes.floor_square(1.0), kd=kd[1])
    assert render._one_albedo([a, a], [2, 2]) is not None and render._one_albedo([a, b], [2, 2]) is None
    a.material_index = np.array([0, -1], np.int32)  # -1: the gather's rule (the last material), not assumed
    assert render._one_albedo([a], [2]) is None


@requires_shared
def test_render_still_with_named_camera(tmp_path):
    from rayfarm.scheduler.output import read_png

    out = tmp_path / "cb.png"
    assert main(["render-still", "--camera", "cornell-box", "--cameras", str(SCENES / "cameras.toml"),
                 "--width", "24", "--height", "24", "--samples", "8", "-o", str(out)]) == 0
    img = read_png(out)
    assert img.shape[:2] == (24, 24) and img[..., :3].max() > 0


def test_devices_lists_the_default(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("* 0:") or "\n* " in out


def test_devices_still_lists_when_rayfarm_device_is_wrong(monkeypatch, capsys):
    """A bad RAYFARM_DEVICE is reported, after the list the user needs to fix it."""
    from rayfarm.errors import DeviceError

    monkeypatch.setenv("RAYFARM_DEVICE", "no-such-device")
    assert main(["devices"]) == DeviceError.exit_code
    captured = capsys.readouterr()
    assert "  0: " in captured.out and "no-such-device" in captured.err


def test_layout_mismatch_fails_the_build_with_its_log():
    """The compile-time sizeof(rf_node) check: a wrong RF_NODE_BYTES cannot build."""
    from rayfarm.errors import DeviceError

    source = render.kernel_source().replace("#define RF_NODE_BYTES 32", "#define RF_NODE_BYTES 48")
    assert source != render.kernel_source()
    with pytest.raises(DeviceError, match="rf_check_node_bytes"):
        devmod.build_program(devmod.get_device(None), source, render.BUILD_OPTIONS)
    # the float4 reads of (bmin, node_count) and (bmax, extra) are tied to the word offsets
    source = render.kernel_source().replace("#define RF_NODE_WORD_COUNT 3", "#define RF_NODE_WORD_COUNT 0")
    with pytest.raises(DeviceError, match="rf_check_node_words"):
        devmod.build_program(devmod.get_device(None), source, render.BUILD_OPTIONS)


# --- render-still's output: the farm's header keys, half precision, no silent overwrite --------

# The rayfarm:* keys of a farm frame's header (docs/jobs.md "Output files";
# tests/scheduler/test_job_identity.py checks them on a scheduler's frame).
FRAME_KEYS = {"job", "name", "frame", "settings", "camera", "bvh", "scene", "tiles", "render_seconds", "rays"}
STILL = [str(CORNELL), "--position", "0", "1", "3.4", "--look-at", "0", "1", "0", "--fov", "45", "--width", "16",
         "--height", "12", "--tile", "8", "--samples", "4", "--sampler", "cosine", "--radius", "0.5", "--frame", "3",
         "--seed", "7"]


def _header_and_pixels(path, pixel_type):
    """(spec, pixels in ``pixel_type``), read with OpenImageIO directly."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        return inp.spec(), inp.read_image(pixel_type)
    finally:
        inp.close()


def test_render_still_exr_carries_the_farm_frame_keys(tmp_path):
    import hashlib
    import json

    import OpenImageIO as oiio

    from rayfarm.scene.mesh import load_mesh

    out = tmp_path / "cornell.exr"
    assert main(["render-still", *STILL, "-o", str(out)]) == 0
    spec, _ = _header_and_pixels(out, oiio.FLOAT)
    header = {p.name[len("rayfarm:"):]: p.value for p in spec.extra_attribs if p.name.startswith("rayfarm:")}
    assert set(header) >= FRAME_KEYS
    assert header["job"] == "render-still" and header["name"] == "cornell" and header["frame"] == "3"
    assert header["tiles"] == "4"  # 16x12 in 8-pixel tiles: 2 x 2
    assert json.loads(header["camera"]) == {"position": [0.0, 1.0, 3.4], "look_at": [0.0, 1.0, 0.0],
                                            "up": [0.0, 1.0, 0.0], "fov": 45.0}
    settings = json.loads(header["settings"])
    assert (settings["width"], settings["height"], settings["samples"], settings["seed"]) == (16, 12, 4, 7)
    assert json.loads(header["bvh"])["builder"] == "sweep"
    assert json.loads(header["rays"]) >= 16 * 12 * 4 and json.loads(header["render_seconds"]) > 0
    # the hash the farm would store this mesh under
    assert header["scene"] == hashlib.sha256(load_mesh(CORNELL).to_blob()).hexdigest()
    assert spec.get_string_attribute("oiio:ColorSpace") == "lin_rec709_scene"
    assert np.allclose(spec.getattribute("chromaticities"), (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290))


def test_render_still_half_is_the_float_render_rounded(tmp_path):
    import OpenImageIO as oiio

    assert main(["render-still", *STILL, "-o", str(tmp_path / "f.exr")]) == 0
    assert main(["render-still", *STILL, "--exr", "half", "-o", str(tmp_path / "h.exr")]) == 0
    float_spec, full = _header_and_pixels(tmp_path / "f.exr", oiio.FLOAT)
    half_spec, half = _header_and_pixels(tmp_path / "h.exr", oiio.HALF)
    assert float_spec.format == oiio.FLOAT and half_spec.format == oiio.HALF
    assert full.dtype == np.float32 and np.array_equal(half, full.astype(np.float16))  # same seed: same render


def test_render_still_refuses_an_existing_file_before_rendering(tmp_path, capsys):
    out = tmp_path / "still.exr"
    out.write_bytes(b"an earlier still")
    # The mesh does not exist: a 7, not the missing mesh's 3, shows the check comes first.
    missing = ["render-still", str(tmp_path / "missing.obj"), *STILL[1:], "-o", str(out)]
    assert main(missing) == 7
    assert main(["render-still", *STILL, "-o", str(out)]) == 7
    err = capsys.readouterr().err
    assert f"rayfarm: error: {out} already exists; pass --overwrite to replace it" in err
    assert out.read_bytes() == b"an earlier still"
    assert main(["render-still", *STILL, "--overwrite", "-o", str(out)]) == 0
    assert read_exr(out).shape == (12, 16, 4)
    assert os.listdir(tmp_path) == ["still.exr"]  # no temp file left beside it
