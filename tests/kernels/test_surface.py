"""Textures and vertex colours on the device (rayfarm/kernels/surface.cl, surface.py).

A unit quad in z = 0 under an open sky (AO radius inf, so AO = 1 and a pixel is its
albedo), seen straight on so that it fills a 12x12 image exactly: pixel (3i + 1, 3j + 1)
looks at the centre of texel (i, j) of a 4x4 texture. Expected colours come from the
texture's sRGB codes through the IEC 61966-2-1 formula written out in the tests
(tests/scene/_assets.py), and elsewhere from the float64 reference sampler
(rayfarm.scene.textures) at the hit point computed here in float64.
"""

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.kernels import render
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.kernels.surface import reference_albedo
from rayfarm.scene.camera import Camera
from rayfarm.scene.mesh import load_mesh
from rayfarm.scene.textures import sample_texture_bilinear
from tests.scene._assets import srgb_decode, write_image
from tests.scene.test_gltf import FLOAT, Gltf

SIZE = 12  # pixels across; the texture is 4x4, so 3 pixels per texel
CAMERA = Camera((0.5, 0.5, 2.0), (0.5, 0.5, 0.0), (0.0, 1.0, 0.0), math.degrees(2 * math.atan(0.25)))
SETTINGS = RenderSettings(width=SIZE, height=SIZE, supersampling=1, samples=8, sampler="fibonacci",
                          ao_radius=math.inf, seed=1, background_alpha=1.0)
CODES = np.random.default_rng(7).integers(0, 256, size=(4, 4, 3), dtype=np.uint8)  # row 0 = the image's top

QUAD_OBJ = """mtllib quad.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl painted
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""

QUAD_PLY = """ply
format ascii 1.0
comment TextureFile tex.png
element vertex 4
property float x
property float y
property float z
property float s
property float t
element face 2
property list uchar int vertex_indices
end_header
0 0 0 0 0
1 0 0 1 0
1 1 0 1 1
0 1 0 0 1
3 0 1 2
3 0 2 3
"""


def _obj(tmp_path):
    write_image(tmp_path / "tex.png", CODES)
    (tmp_path / "quad.mtl").write_text("newmtl painted\nKd 1 1 1\nmap_Kd tex.png\n")
    (tmp_path / "quad.obj").write_text(QUAD_OBJ)
    return tmp_path / "quad.obj"


def _ply(tmp_path):
    write_image(tmp_path / "tex.png", CODES)
    (tmp_path / "quad.ply").write_text(QUAD_PLY)
    return tmp_path / "quad.ply"


def _glb(tmp_path):
    g = Gltf()  # its quad: (0,0,0) (1,0,0) (0,1,0) (1,1,0)
    png = write_image(tmp_path / "tex.png", CODES).read_bytes()
    image = {"bufferView": g.view(png), "mimeType": "image/png"}
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 0.0], [1.0, 0.0]], np.float32)  # glTF: v = 0 at the top
    g.mesh({"TEXCOORD_0": g.accessor(uv, FLOAT, "VEC2")}, g.material("painted", factor=[1, 1, 1, 1], image=image))
    return g.write_glb(tmp_path / "quad.glb")


def _render(mesh, settings=SETTINGS):
    scene = render.upload_scene(None, mesh, build_bvh(mesh.triangles))
    rgba, _ = render.render_tile(scene, CAMERA, settings, Tile(0, 0, settings.width, settings.height))
    return rgba, scene


def _linear_texels():
    return np.vectorize(lambda c: srgb_decode(int(c), 8))(CODES)


@pytest.mark.parametrize("writer", [_obj, _ply, _glb], ids=["obj+mtl", "ply s/t", "glb"])
def test_texel_centres_render_the_textures_linear_colour(tmp_path, writer):
    mesh = load_mesh(writer(tmp_path))
    rgba, scene = _render(mesh)
    assert scene.textured and not scene.coloured
    centres = rgba[1::3, 1::3, :3]  # pixel (3i + 1, 3j + 1) -> texel (i, j)
    expected = _linear_texels()
    assert np.abs(centres - expected).max() <= 1 / 255
    from rayfarm.images import encode_srgb8

    codes = encode_srgb8(np.concatenate([centres, np.ones((4, 4, 1), np.float32)], axis=-1))[..., :3]
    assert np.abs(codes.astype(int) - CODES.astype(int)).max() <= 1  # the sRGB round trip


def test_every_pixel_matches_the_float64_bilinear_reference_with_repeat_wrap(tmp_path):
    """Off the texel centres too: pixels near the quad's edges sample across the wrap."""
    mesh = load_mesh(_obj(tmp_path))
    rgba, _ = _render(mesh)
    px = (np.arange(SIZE) + 0.5) / SIZE
    u, v = np.meshgrid(px, 1.0 - px)  # the quad fills the frame: x right, y up, uv = (x, y)
    expected = sample_texture_bilinear(mesh.textures[0], np.stack([u, v], axis=-1))[..., :3]
    assert np.abs(rgba[..., :3] - expected).max() <= 1e-4
    # the wrap is exercised: an edge pixel's reference mixes the opposite edge's texel
    plain = np.asarray(mesh.textures[0].pixels[0, 0, :3], dtype=np.float64)
    assert np.abs(expected[0, 0] - plain).max() > 1e-3


def test_vertex_colours_render_as_the_interpolated_colour(tmp_path):
    """PLY float colours (linear) at the corners; each pixel's reference colour is the
    barycentric blend of its triangle's corners, found here in float64."""
    ply = QUAD_PLY.replace("comment TextureFile tex.png\n", "").replace(
        "property float t\n", "property float t\nproperty float red\nproperty float green\nproperty float blue\n")
    rows = ["0 0 0 0 0 1 0 0", "1 0 0 1 0 0 1 0", "1 1 0 1 1 0 0 1", "0 1 0 0 1 0.25 0.5 0.75"]
    body = ply.split("end_header\n")
    (tmp_path / "c.ply").write_text(body[0] + "end_header\n" + "\n".join(rows) + "\n3 0 1 2\n3 0 2 3\n")
    mesh = load_mesh(tmp_path / "c.ply")
    rgba, scene = _render(mesh)
    assert scene.coloured and not scene.textured
    worst = 0.0
    for py in range(SIZE):
        for px in range(SIZE):
            point = np.array([(px + 0.5) / SIZE, 1.0 - (py + 0.5) / SIZE])
            tri, bary = _containing(mesh.triangles[:, :, :2], point)
            worst = max(worst, np.abs(rgba[py, px, :3] - reference_albedo(mesh, tri, bary)).max())
    assert worst <= 1e-5


def _containing(triangles_2d, point):
    """(index, barycentric weights) of the triangle holding ``point``, float64."""
    for i, (a, b, c) in enumerate(np.asarray(triangles_2d, dtype=np.float64)):
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        s, t = np.linalg.solve(m, point - a)
        if s >= -1e-12 and t >= -1e-12 and s + t <= 1 + 1e-12:
            return i, np.array([1 - s - t, s, t])
    raise AssertionError(f"no triangle holds {point}")


def test_a_grey_albedo_overrides_textures_and_compiles_no_texture_code(tmp_path):
    mesh = load_mesh(_obj(tmp_path))
    grey = dataclasses.replace(SETTINGS, albedo=0.5)
    rgba, scene = _render(mesh, grey)
    np.testing.assert_allclose(rgba[..., :3], 0.5, atol=1e-6)
    chosen = render.scene_features(scene, None, **render.settings_features(grey))
    assert not chosen.textures and not chosen.vertex_colours
    assert render.scene_features(scene, None, **render.settings_features(SETTINGS)).textures


def test_an_untextured_scene_compiles_no_surface_code(tmp_path):
    (tmp_path / "plain.obj").write_text(QUAD_OBJ.replace("mtllib quad.mtl\n", "").replace("usemtl painted\n", ""))
    mesh = load_mesh(tmp_path / "plain.obj")  # UVs but no texture: nothing to sample
    _, scene = _render(mesh)
    features = render.scene_features(scene, None, **render.settings_features(SETTINGS))
    assert not (features.textures or features.vertex_colours) and scene.surface == []


def test_render_still_renders_the_texture(tmp_path):
    """The CLI path (prepare_scene, upload_meshes: the mesh in its local frame, as workers do)."""
    obj = _obj(tmp_path)
    out = tmp_path / "still.exr"
    cmd = [sys.executable, "-m", "rayfarm.cli", "render-still", str(obj), "--position", "0.5", "0.5", "2",
           "--look-at", "0.5", "0.5", "0", "--up", "0", "1", "0", "--fov", str(CAMERA.fov), "--width", str(SIZE),
           "--height", str(SIZE), "--samples", "8", "--sampler", "fibonacci", "--radius", "inf", "--supersampling", "1",
           "-o", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    from rayfarm.images import read_exr

    image = read_exr(out)
    assert np.abs(image[1::3, 1::3, :3] - _linear_texels()).max() <= 1 / 255


def test_a_textured_job_through_the_farm_renders_the_texture(tmp_path):
    """`rayfarm render`: the textures travel in the scene blob through Redis to a worker,
    which renders 3x3-pixel tiles of them (the tile grid does not line up with texels)."""
    obj = _obj(tmp_path)
    job = tmp_path / "tex.toml"
    job.write_text(f"""
[job]
name = "tex"
frames = [1]
output = "out/{{name}}/frame_{{frame:04d}}"

[scene]
mesh = "{obj.as_posix()}"

[render]
width = {SIZE}
height = {SIZE}
supersampling = 1
tile = 5
samples = 8
sampler = "fibonacci"
ao_radius = inf
background_alpha = 1.0

[camera]
fov = {CAMERA.fov!r}
keys = [{{ frame = 1, position = [0.5, 0.5, 2.0], look_at = [0.5, 0.5, 0.0] }}]
""")
    done = subprocess.run([sys.executable, "-m", "rayfarm.cli", "render", str(job), "--workers", "1",
                           "--out-root", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    from rayfarm.images import read_exr

    image = read_exr(tmp_path / "out" / "tex" / "frame_0001.exr")
    assert np.abs(image[1::3, 1::3, :3] - _linear_texels()).max() <= 1 / 255
