"""A scene over the old 400 MiB cap goes through the farm (issue 15, "No size cap from Redis strings").

SLOW AND MEMORY-HUNGRY (marked ``slow``, runs in the normal suite): the smallest waved
plane whose mesh blob passes 400 MiB (10.5M triangles at 40 B a triangle), rendered
at 8x8, one sample, by one worker, must equal a direct render of the same triangles
bit for bit. The direct render goes first and keeps only its pixels, so the process
holds one BVH at a time. Builder ``median`` and the ``seed`` layout keep the two
builds and uploads short; the transport under test does not depend on them.
Measured on 2 shared cores: see docs/farm.md, "Scene size".
"""

import dataclasses
import resource
import time

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.scheduler.submit import submit_job
from tests.scheduler.farm_helpers import connect, job_data, run_opencl_worker, write_scene

pytestmark = pytest.mark.slow

OLD_CAP = 400 * 2**20  # the MAX_SCENE_BYTES this replaced: one Redis string
BLOB_BYTES_PER_TRIANGLE = 9 * 4 + 4  # float32 corners + int32 material index (Mesh.to_blob)
TRIANGLES = OLD_CAP // BLOB_BYTES_PER_TRIANGLE + 2048  # just over, whatever the header


def waved_plane(n_triangles: int):
    """A Mesh of ``n_triangles`` (rounded up to whole quads): a rows x 1024 grid of quads
    over [-1, 1]^2 with y = 0.05 sin 8x cos 8z, float32 corners built in place."""
    from rayfarm.scene.mesh import Mesh, MeshStats, default_material

    cols = 1024
    rows = -(-n_triangles // (2 * cols))
    x = np.linspace(-1.0, 1.0, cols + 1, dtype=np.float32)[None, :]
    z = np.linspace(-1.0, 1.0, rows + 1, dtype=np.float32)[:, None]
    grid = np.empty((rows + 1, cols + 1, 3), dtype=np.float32)
    grid[..., 0], grid[..., 2] = x, z
    grid[..., 1] = 0.05 * np.sin(8.0 * x) * np.cos(8.0 * z)
    a, b, c, d = grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]  # quad corners
    local = np.empty((rows, cols, 2, 3, 3), dtype=np.float32)
    local[:, :, 0, 0], local[:, :, 0, 1], local[:, :, 0, 2] = a, b, c
    local[:, :, 1, 0], local[:, :, 1, 1], local[:, :, 1, 2] = a, c, d
    local = local.reshape(-1, 3, 3)
    return Mesh(local, np.zeros(len(local), np.int32), [default_material()], MeshStats(len(local), 0, 0))


def _job(tmp_path):
    """An 8x8, one-sample job over the tiny scene file, whose mesh is replaced below."""
    from rayfarm.scene.jobspec import parse_job

    write_scene(tmp_path)
    data = job_data(frames="1", width=8, height=8, k=1, tile=8, samples=1, builder="median")
    data["bvh"]["layout"] = "seed"
    data["camera"]["keys"] = [{"frame": 1, "position": [0.0, 1.2, 1.6], "look_at": [0.0, 0.0, 0.0]}]
    return parse_job(data, base_dir=tmp_path, out_root=tmp_path)


def _direct_render(job, mesh):
    """Frame 1 of ``job`` over ``mesh`` in this process: its own build, upload and render."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.kernels.settings import Tile
    from rayfarm.scene.instancing import load_scene

    _, layout = load_scene(job)
    scene = prepare_scene(None, [mesh], lambda m: build_bvh(m.local, "median"), "median", 32, None, "seed")
    s = job.render
    rgba, _ = scene.render(layout, job.camera_at(1), s, Tile(0, 0, s.width, s.height), 1)
    return box_downsample(rgba, s.supersampling)


def test_a_scene_over_the_old_400_mib_cap_renders_like_a_direct_render(redis_url, tmp_path):
    if not redis_url.startswith("unix://"):
        pytest.skip("a 400 MiB scene runs once, on the embedded Redis, never on a shared redis-server")
    from rayfarm.scene.instancing import load_scene
    from rayfarm.scheduler.output import read_exr

    t0 = time.perf_counter()
    job = _job(tmp_path)
    mesh = waved_plane(TRIANGLES)
    reference = _direct_render(job, mesh)
    t_direct = time.perf_counter()
    _, layout = load_scene(job)
    layout = dataclasses.replace(layout, mesh_triangles=[len(mesh)])
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, job, scene=([mesh], layout))
    manifest = farm.scene_manifest(farm.job(job_id)["scene"])
    assert manifest.nbytes > OLD_CAP and manifest.chunks > 1 and manifest.triangles == len(mesh)
    del mesh  # the worker gets its triangles from Redis only
    t_submit = time.perf_counter()
    run_opencl_worker(redis_url, [job_id], tmp_path, tmp_path / "cache", timeout_s=300.0)
    p = farm.progress(job_id)
    assert p["state"] == q.DONE, p
    frame = read_exr(tmp_path / "out" / "t" / "f_0001.exr")
    assert frame.dtype == np.float32 and np.array_equal(frame, reference)
    assert 0.0 < float(reference[..., 0].mean()) < 1.0  # the plane is in view, lit and occluded
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(f"\nbig scene: {manifest.nbytes / 2**20:.0f} MiB blob, {manifest.triangles:,} triangles in "
          f"{manifest.chunks} chunks; direct {t_direct - t0:.1f} s, submit {t_submit - t_direct:.1f} s, "
          f"farm {time.perf_counter() - t_submit:.1f} s; peak RSS of this process {peak / 2**30:.2f} GiB")
