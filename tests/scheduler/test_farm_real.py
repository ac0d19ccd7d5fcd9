"""The farm with the real parts: OpenCL render_tile on PoCL, the BVH cache, EXR/PNG
files through OpenImageIO. The files must equal a single-process render of the
same frames (render_tile of the whole frame + box_downsample), bit for bit, for any
tile size and worker count."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from tests.conftest import EXAMPLES, REPO
from tests.scheduler.farm_helpers import connect, run_opencl_worker

MESH = EXAMPLES / "cornell-box" / "CornellBox-Original.obj"

JOB_TOML = """
[job]
name = "real"
frames = "1-3"
output = "out/{{name}}/frame_{{frame:04d}}"

[scene]
mesh = "{mesh}"

[render]
width = 40
height = 28
supersampling = 2
tile = {tile}
samples = {samples}
sampler = "cosine"
ao_radius = 0.5

[camera]
fov = 45.0
interpolation = "linear"
keys = [
  {{ frame = 1, position = [-0.3, 1.0, 3.4], look_at = [0.0, 1.0, 0.0] }},
  {{ frame = 3, position = [0.3, 1.0, 3.4], look_at = [0.0, 1.0, 0.0] }},
]
"""


def _write_job(tmp_path: Path, tile: int, samples: int = 4) -> Path:
    path = tmp_path / f"real-{tile}-{samples}.toml"
    path.write_text(JOB_TOML.format(mesh=MESH.as_posix(), tile=tile, samples=samples))
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """frame -> float32 (H, W, 4): whole-frame render_tile + box_downsample, in this process."""
    return _reference(tmp_path_factory.mktemp("ref"), samples=4)


@pytest.fixture(scope="module")
def reference_slow(tmp_path_factory):
    """The same with 256 samples: tiles slow enough to kill a worker mid-job."""
    return _reference(tmp_path_factory.mktemp("ref-slow"), samples=256)


def _reference(tmp: Path, samples: int) -> dict:
    """frame -> float32 (H, W, 4): whole-frame render_tile + box_downsample, in this process."""
    from rayfarm.scene.jobspec import load_job
    from tests.scheduler.farm_helpers import single_process_frames

    return single_process_frames(load_job(_write_job(tmp, 4096, samples)))


def _check_files(out_root: Path, reference: dict):
    """Every frame's EXR equals the reference bit for bit; its PNG is the reference's sRGB."""
    from rayfarm.images import png_codes
    from rayfarm.scheduler.output import read_exr, read_png

    for f, ref in reference.items():
        base = out_root / "out" / "real" / f"frame_{f:04d}"
        exr = read_exr(base.with_suffix(".exr"))
        assert exr.dtype == np.float32 and np.array_equal(exr, ref), f"frame {f} EXR differs"
        assert np.array_equal(read_png(base.with_suffix(".png")), png_codes(ref)), f"frame {f} PNG differs"


def test_three_frame_job_files_equal_single_process_render(redis_url, tmp_path, reference):
    from rayfarm.scene.jobspec import load_job

    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, load_job(_write_job(tmp_path, 16), out_root=tmp_path))
    run_opencl_worker(redis_url, [job_id], tmp_path, tmp_path / "cache")
    p = farm.progress(job_id)
    assert p["state"] == q.DONE, p
    assert p["rays"] >= 3 * 40 * 28 * 4  # at least the primary rays
    _check_files(tmp_path, reference)
    from rayfarm.scheduler.output import read_attributes

    header = read_attributes(tmp_path / "out" / "real" / "frame_0002.exr")
    assert json.loads(header["frame"]) == 2 and json.loads(header["tiles"]) == 6  # 40x28 in 16-px tiles
    assert json.loads(header["rays"]) >= 40 * 28 * 4 and json.loads(header["render_seconds"]) > 0
    assert json.loads(header["settings"])["samples"] == 4


@pytest.mark.parametrize("tile,workers", [(16, 1), (64, 2), (4096, 1)])
def test_render_command_is_invariant_to_tiles_and_workers(tmp_path, reference, tile, workers):
    job = _write_job(tmp_path, tile)
    cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(job), "--workers", str(workers),
           "--out-root", str(tmp_path), "--json", "--cache-dir", str(tmp_path / "cache")]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("job", "frames", "tiles", "seconds", "rays", "mrays_per_s", "dead_tiles", "bvh_builds", "outputs"):
        assert key in summary
    per_frame = -(-40 // tile) * -(-28 // tile)
    assert (summary["frames"], summary["tiles"], summary["dead_tiles"]) == (3, 3 * per_frame, 0)
    assert 1 <= summary["bvh_builds"] <= workers
    assert len(summary["workers"]) == workers  # per worker: its tiles and BVH counters
    assert sum(w["tiles_done"] for w in summary["workers"]) == summary["tiles"]
    assert sum(w["bvh_builds"] for w in summary["workers"]) == summary["bvh_builds"]
    assert len(summary["outputs"]) == 6 and all(Path(p).exists() for p in summary["outputs"])
    assert "frames 3/3" in proc.stderr  # the progress bar
    _check_files(tmp_path, reference)


def test_an_error_target_job_equals_one_process_and_reports_its_achieved_error(tmp_path):
    """A job with [render] target_error through two workers and 16-px tiles: the files
    equal the single-process render, and the EXR headers, the --json summary and the
    written frames' records carry the achieved error of the frames that were written."""
    from rayfarm.kernels.adaptive import error_summary
    from rayfarm.scene.jobspec import load_job
    from rayfarm.scheduler.output import read_attributes
    from tests.scheduler.farm_helpers import single_process_frames

    job = tmp_path / "target.toml"
    job.write_text(JOB_TOML.format(mesh=MESH.as_posix(), tile=16, samples=4)
                   .replace('sampler = "cosine"', 'sampler = "sobol"\ntarget_error = 0.05'))
    reference = single_process_frames(load_job(job))
    assert all(ref.shape[-1] == 5 for ref in reference.values())
    cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(job), "--workers", "2", "--out-root", str(tmp_path),
           "--json", "--cache-dir", str(tmp_path / "cache")]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    _check_files(tmp_path, {f: ref[..., :4] for f, ref in reference.items()})
    rays, rms, means, p95 = 0, [], [], []
    for f, ref in reference.items():
        header = read_attributes(tmp_path / "out" / "real" / f"frame_{f:04d}.exr")
        want = error_summary(ref[..., 4])
        for key in ("error_rms", "error_mean", "error_p95"):
            assert json.loads(header[key]) == pytest.approx(want[key], abs=1e-6), (f, key)
        assert 0 < want["error_rms"] <= 0.05
        rays += json.loads(header["rays"])
        rms.append(want["error_rms"])
        means.append(want["error_mean"])
        p95.append(want["error_p95"])
    quality = summary["quality"]
    assert quality["frames"] == 3
    assert quality["error_rms"] == pytest.approx(np.mean(rms), abs=2e-6)
    assert quality["error_mean"] == pytest.approx(np.mean(means), abs=2e-6)
    assert quality["error_p95"] == pytest.approx(max(p95), abs=2e-6)
    assert quality["rays_per_frame"] == round(rays / 3) and rays == summary["rays"]


def test_no_shared_cache_keeps_bvhs_out_of_redis(redis_url, tmp_path, reference):
    client = connect(redis_url)
    # the second run writes the first's frames again: that takes --overwrite
    for flag, cache, expected in ((["--no-shared-cache"], "off", 0), (["--overwrite"], "on", 1)):
        cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(_write_job(tmp_path, 64)), "--redis", redis_url,
               "--out-root", str(tmp_path), "--cache-dir", str(tmp_path / cache), *flag]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=150)
        assert proc.returncode == 0, proc.stderr
        assert len(list(client.scan_iter(match=q.bvh_entry_pattern()))) == expected, flag
        _check_files(tmp_path, reference)


def test_render_reports_a_corrupt_disk_entry_rebuilds_it_and_the_frames_are_unchanged(tmp_path, reference):
    cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(_write_job(tmp_path, 64)), "--out-root", str(tmp_path),
           "--json", "--cache-dir", str(tmp_path / "cache")]
    assert subprocess.run(cmd, cwd=REPO, capture_output=True, timeout=150).returncode == 0
    (entry,) = (tmp_path / "cache" / "bvh").glob("*.rfbvh")
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0x01
    entry.write_bytes(bytes(data))
    proc = subprocess.run(cmd + ["--overwrite"], cwd=REPO, capture_output=True, text=True, timeout=150)  # same frames
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["bvh"]["corrupt_discarded"] >= 1 and summary["bvh_builds"] == 1
    assert "WARNING" in proc.stderr and entry.stem in proc.stderr  # the warning names the key
    _check_files(tmp_path, reference)


def test_render_never_overwrites_frames_without_overwrite(tmp_path, reference):
    def render(job, *flags):
        cmd = [sys.executable, "-m", "rayfarm.cli", "render", str(job), "--out-root", str(tmp_path),
               "--cache-dir", str(tmp_path / "cache"), *flags]
        return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=150)

    assert render(_write_job(tmp_path, 64)).returncode == 0
    frames = sorted((tmp_path / "out" / "real").glob("frame_*"))
    assert len(frames) == 6  # 3 frames, .exr and .png
    before = {p: p.read_bytes() for p in frames}
    other = _write_job(tmp_path, 64, samples=8)  # the same job name and frames, other pixels
    refused = render(other)
    assert refused.returncode == 7, refused.stderr
    [line] = [line for line in refused.stderr.splitlines() if "error" in line]
    assert "frame_0001.exr" in line and "already exist" in line and "--overwrite" in line
    assert "rayfarm: job " not in refused.stderr  # refused before submitting: no worker started, nothing rendered
    assert {p: p.read_bytes() for p in frames} == before
    _check_files(tmp_path, reference)
    replaced = render(other, "--overwrite")
    assert replaced.returncode == 0, replaced.stderr
    assert all(p.read_bytes() != before[p] for p in frames if p.suffix == ".exr")
    from rayfarm.scheduler.output import read_attributes

    assert json.loads(read_attributes(frames[0])["settings"])["samples"] == 8


def test_kill_9_a_real_worker_mid_job_frames_still_identical(redis_url, tmp_path, reference_slow):
    import os
    import signal

    from rayfarm.scene.jobspec import load_job

    client = connect(redis_url)
    farm = q.FarmQueue(client)
    job_id = submit_job(farm, load_job(_write_job(tmp_path, 8, samples=256), out_root=tmp_path))  # 60 tiles
    sched = Scheduler(client, out_root=tmp_path, lease_s=1.0)
    cmd = [sys.executable, "-m", "rayfarm.cli", "worker", "--redis", redis_url, "--lease", "1",
           "--cache-dir", str(tmp_path / "cache")]
    env = dict(os.environ, POCL_MAX_PTHREAD_COUNT="1")
    victim = subprocess.Popen(cmd + ["--id", "victim"], cwd=REPO, env=env, stderr=subprocess.DEVNULL)
    survivor = subprocess.Popen(cmd + ["--id", "survivor"], cwd=REPO, env=env, stderr=subprocess.DEVNULL)
    stream = q.tiles_stream(job_id)
    try:
        deadline = time.monotonic() + 120
        killed = False
        while farm.state(job_id) not in q.SETTLED_STATES and time.monotonic() < deadline:
            sched.step(block_s=0.02)
            if not killed and client.exists(stream) and client.xpending_range(
                    stream, q.WORKERS_GROUP, "-", "+", 1, consumername="victim"):
                os.kill(victim.pid, signal.SIGKILL)  # it holds a leased tile right now
                killed = True
    finally:
        for proc in (victim, survivor):
            if proc.poll() is None:
                proc.terminate()
            proc.wait(30)
    assert killed and farm.state(job_id) == q.DONE
    stores = {k.decode(): int(v) for k, v in client.hgetall(q.stores_key(job_id)).items()}
    assert len(stores) == 60 and set(stores.values()) == {1}
    assert any(b"lease expired" in e for e in client.hvals(q.errors_key(job_id)))  # its tile came back
    _check_files(tmp_path, reference_slow)


def test_same_triangles_other_materials_are_not_mixed_up(redis_url, tmp_path):
    """Two scenes share triangles (one BVH) but not materials; one worker renders both:
    each job's frame equals its own single-process render."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.render import render_tile, upload_scene
    from rayfarm.kernels.settings import Tile
    from rayfarm.scene.jobspec import load_job
    from rayfarm.scene.mesh import load_mesh
    from rayfarm.downsample import box_downsample
    from rayfarm.scheduler.output import read_exr

    geometry = "v -2 0 -2\nv 2 0 -2\nv 2 0 2\nv -2 0 2\nv 0 0 0\nv 0 1.5 0\nv 1 0 0\n"
    jobs = []
    for name, kd in (("red", "0.9 0.1 0.1"), ("blue", "0.1 0.2 0.9")):
        d = tmp_path / name
        d.mkdir()
        (d / "m.mtl").write_text(f"newmtl paint\nKd {kd}\n")
        (d / "m.obj").write_text(f"mtllib m.mtl\n{geometry}usemtl paint\nf 1 2 3\nf 1 3 4\nf 5 6 7\n")
        toml = _write_job(d, 16).read_text().replace(MESH.as_posix(), (d / "m.obj").as_posix())
        toml = toml.replace('name = "real"', f'name = "{name}"').replace('frames = "1-3"', 'frames = "1"')
        (d / "job.toml").write_text(toml)
        jobs.append(load_job(d / "job.toml", out_root=tmp_path))
    farm = q.FarmQueue(connect(redis_url))
    ids = [submit_job(farm, job) for job in jobs]
    run_opencl_worker(redis_url, ids, tmp_path, tmp_path / "cache", worker_id="w")
    assert farm.job(ids[1])["bvh"] == farm.job(ids[0])["bvh"]
    assert farm.progress(ids[1])["bvh"].get("builds", 0) == 0  # the BVH was shared ...
    for job in jobs:  # ... the materials were not
        mesh = load_mesh(job.mesh_paths)
        scene = upload_scene(None, mesh, build_bvh(mesh.triangles, "sweep", 32))
        s = job.render
        rgba, _ = render_tile(scene, job.camera_at(1), s, Tile(0, 0, s.width, s.height), frame=1)
        got = read_exr(tmp_path / "out" / job.name / "frame_0001.exr")
        assert np.array_equal(got, box_downsample(rgba, s.supersampling)), job.name
