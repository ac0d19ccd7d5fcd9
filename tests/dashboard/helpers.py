"""What the dashboard tests share: a tiny real job, the CLI, and a farm with tiles in
every state made by the queue's own operations."""

import subprocess
import sys

import numpy as np

from tests.conftest import EXAMPLES, REPO

MESH = EXAMPLES / "cornell-box" / "CornellBox-Original.obj"
TOKEN = "s3cret-token"
# 40 x 28 in tiles of 16: 3 x 2 = 6 tiles a frame
TILES_PER_FRAME = 6


def job_toml(name: str, frames: str = "1-2", width: int = 40, height: int = 28, samples: int = 1) -> str:
    """A small real job on the Cornell box."""
    keys = ", ".join(f"{{ frame = {f}, position = [{-0.3 + 0.05 * f:.2f}, 1.0, 3.4], look_at = [0.0, 1.0, 0.0] }}"
                     for f in (1, 60))
    return f"""
[job]
name = "{name}"
frames = "{frames}"
output = "out/{{name}}/frame_{{frame:04d}}"

[scene]
mesh = "{MESH.as_posix()}"

[render]
width = {width}
height = {height}
supersampling = 1
tile = 16
samples = {samples}
sampler = "cosine"
ao_radius = 0.5

[camera]
fov = 45.0
keys = [{keys}]
"""


def rayfarm(*args, timeout=180, env=None):
    """Run the ``rayfarm`` CLI; its CompletedProcess."""
    return subprocess.run([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=env)


def render_job(redis_url: str, tmp_path, name: str) -> None:
    """``rayfarm render`` of :func:`job_toml` ``name`` to the end on ``redis_url``, one worker."""
    spec = tmp_path / f"{name}.toml"
    spec.write_text(job_toml(name))
    done = rayfarm("render", str(spec), "--redis", redis_url, "--out-root", str(tmp_path), "--workers", "1",
                   "--cache-dir", str(tmp_path / "cache"))
    assert done.returncode == 0, done.stderr


def submit_job(redis_url: str, tmp_path, name: str, **job) -> str:
    """``rayfarm submit`` of :func:`job_toml` ``name`` (``job``: its other arguments); the job id."""
    spec = tmp_path / f"{name}.toml"
    spec.write_text(job_toml(name, **job))
    submitted = rayfarm("submit", str(spec), "--redis", redis_url, "--out-root", str(tmp_path))
    assert submitted.returncode == 0, submitted.stderr
    return submitted.stdout.strip()


def tile_blob(rays: int = 16) -> bytes:
    """A stored tile's bytes (4 x 4 RGBA zeros)."""
    from rayfarm.tileformat import encode_tile

    return encode_tile(np.zeros((4, 4, 4), np.float32), {"rays": rays})
