"""AOV passes through the whole farm: workers downsample each channel by its rule and send
the channels by name, the scheduler assembles them and writes them as EXR channels. The
files must equal a single-process render of the same frames, whatever the tile size and
the number of workers; the PNG stays the beauty."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO
from tests.kernels import _scenes

ALL = ["instance", "position", "normal", "depth", "albedo", "ao"]
JOB = """
[job]
name = "aov"
frames = [1, 2]

[scene]
mesh = "floor.obj"

[render]
width = 30
height = 20
supersampling = 2
tile = {tile}
samples = 4
sampler = "cosine"
ao_radius = 0.5

[camera]
fov = 50.0
interpolation = "linear"
keys = [
  {{ frame = 1, position = [0.0, 1.6, 2.4], look_at = [0.0, 0.2, 0.0] }},
  {{ frame = 2, position = [0.4, 1.6, 2.4], look_at = [0.0, 0.2, 0.0] }},
]

[[object]]
name = "cube"
mesh = "cube.obj"
keys = [{{ frame = 1, translate = [0.0, 0.25, 0.0], rotate = [0.0, 30.0, 0.0], scale = 0.5 }}]

[[object]]
name = "cube-2"
mesh = "cube.obj"
keys = [{{ frame = 1, translate = [0.7, 0.15, -0.4], scale = 0.3 }}]

[output]
passes = {passes}
"""


def _write_job(tmp_path, tile):
    _scenes.write_soup_obj(tmp_path / "floor.obj", _scenes.floor_square(1.5))
    _scenes.write_soup_obj(tmp_path / "cube.obj", _scenes.box(0.5))
    path = tmp_path / f"aov-{tile}.toml"
    path.write_text(JOB.format(tile=tile, passes=json.dumps(ALL)))
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """frame -> {channel: float32 (H, W)}: each frame rendered as one tile in this process
    through the render pipeline, its channels reduced by the documented rules written out
    here (the box mean for R G B A ao albedo; subpixel (k // 2, k // 2) for the rest)."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.kernels.settings import Tile
    from rayfarm.passes import channel_names
    from rayfarm.scene.instancing import load_scene
    from rayfarm.scene.jobspec import load_job

    tmp = tmp_path_factory.mktemp("ref")
    job = load_job(_write_job(tmp, 4096), out_root=tmp)
    meshes, layout = load_scene(job)
    scene = prepare_scene(None, meshes, lambda m: build_bvh(m.local, job.bvh["builder"], job.bvh["bins"]))
    s = job.render
    k = s.supersampling
    names = channel_names(s.passes)
    boxed = ("R", "G", "B", "A", "ao", "albedo.R", "albedo.G", "albedo.B")
    out = {}
    for f in job.frames:
        sub, _ = scene.render(layout, job.camera_at(f), s, Tile(0, 0, s.width, s.height), f)
        out[f] = {n: box_downsample(sub[..., i : i + 1], k)[..., 0] if n in boxed else sub[k // 2 :: k, k // 2 :: k, i]
                  for i, n in enumerate(names)}
    return out


@pytest.mark.parametrize("tile,workers", [(7, 2), (4096, 1)])
def test_passes_through_the_farm_equal_one_process(tmp_path, reference, tile, workers):
    from rayfarm.images import png_codes, read_channels, read_png

    cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(_write_job(tmp_path, tile)), "--workers", str(workers),
           "--out-root", str(tmp_path), "--cache-dir", str(tmp_path / "cache")]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stderr
    for f, ref in reference.items():
        base = tmp_path / "out" / "aov" / f"frame_{f:04d}"
        got = read_channels(base.with_suffix(".exr"))
        assert set(got) == set(ref)  # every pass's channels, and no error channel
        for name, want in ref.items():
            assert np.array_equal(got[name], want), f"frame {f} channel {name} differs"
        rgba = np.stack([ref[c] for c in "RGBA"], axis=-1)
        assert np.array_equal(read_png(base.with_suffix(".png")), png_codes(rgba))  # the beauty only
        assert set(np.unique(ref["instance"])) == {-1.0, 0.0, 1.0, 2.0}  # sky, floor, both cubes
        assert np.isinf(ref["Z"]).any() and ((ref["A"] > 0.0) & (ref["A"] < 1.0)).any()  # sky and its edge
