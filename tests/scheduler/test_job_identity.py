"""Job identity: ids that never repeat, output paths owned by one job, resuming a cancel,
and frame files on disk never overwritten without ``--overwrite``.

Each test failed on the code before: ids restarted at name-1 after Redis lost its data,
a second job of the same name silently overwrote the first's frames, `retry` on a
cancelled job requeued nothing, and a job replaced frame files already on disk.
"""

import subprocess
import sys
import threading

import numpy as np
import OpenImageIO as oiio
import pytest

from rayfarm import queue as q
from rayfarm.errors import JobSpecError, OutputError, QueueError
from rayfarm.images import read_exr
from rayfarm.redisconn import connect
from rayfarm.scene.jobspec import parse_job
from rayfarm.scheduler.output import write_frame
from rayfarm.scheduler.service import Scheduler, tile_payloads
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker.loop import Worker
from tests.scheduler.farm_helpers import (
    StandInRenderer,
    job_data,
    make_job,
    npy_writer,
    reference_downsample,
    run_farm,
    standin_reference,
    write_scene,
)


def test_a_second_job_writing_the_same_frames_is_refused_naming_the_first(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    first = submit_job(farm, make_job(tmp_path, name="shot", frames="1-3"))
    with pytest.raises(JobSpecError) as err:
        submit_job(farm, make_job(tmp_path, name="shot", frames="3-4"))
    assert first in str(err.value) and "--overwrite" in str(err.value)
    assert farm.job_ids() == [first]  # nothing of the refused job was recorded
    second = submit_job(farm, make_job(tmp_path, name="shot", frames="3-4"), overwrite=True)
    assert second != first and farm.job_ids() == [first, second]
    # other frames of the same name do not collide
    submit_job(farm, make_job(tmp_path, name="shot", frames="5"))


def test_a_failed_jobs_frames_may_be_written_again(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    first = submit_job(farm, make_job(tmp_path, name="shot", frames="1"))
    farm.fail_job(first, "SceneError: test")
    assert farm.state(first) == q.FAILED
    submit_job(farm, make_job(tmp_path, name="shot", frames="1"))


def test_the_cli_refuses_a_collision_with_exit_2(redis_url, tmp_path):
    write_scene(tmp_path)
    spec = tmp_path / "job.toml"
    spec.write_text(
        '[job]\nname = "shot"\nframes = [1]\n[scene]\nmesh = "tiny.obj"\n'
        '[render]\nwidth = 16\nheight = 8\ntile = 8\nsamples = 1\n'
        '[camera]\nkeys = [{ frame = 1, position = [0.0, 1.0, 3.0], look_at = [0.0, 0.3, 0.0] }]\n'
    )
    cmd = [sys.executable, "-m", "rayfarm.cli", "submit", str(spec), "--redis", redis_url, "--out-root", str(tmp_path)]
    first = subprocess.run(cmd, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 2 and first.stdout.strip() in again.stderr and "Traceback" not in again.stderr
    forced = subprocess.run(cmd + ["--overwrite"], capture_output=True, text=True)
    assert forced.returncode == 0 and forced.stdout.strip() != first.stdout.strip()


def test_ids_do_not_repeat_after_redis_lost_its_data(redis_url, tmp_path):
    """A long-running scheduler keeps its cached metadata by id: the new job of the same
    name after FLUSHALL gets another id, so the old metadata never applies to it."""
    farm = q.FarmQueue(connect(redis_url))
    old = submit_job(farm, make_job(tmp_path, name="shot", frames="1", width=64, height=32))
    sched = Scheduler(connect(redis_url), out_root=tmp_path)
    sched.step()  # expands and caches the old job's metadata
    farm.r.flushall()  # Redis restarted without AOF
    new = submit_job(farm, make_job(tmp_path, name="shot", frames="1", width=32, height=16))
    assert new != old and q.jobs.job_name_part(new) == q.jobs.job_name_part(old) == "shot"
    run_farm(redis_url, [new], [StandInRenderer()], tmp_path)
    p = farm.progress(new)
    assert (p["state"], p["dead"], p["frames_done"]) == (q.DONE, 0, 1)
    assert farm.resolve("shot") == new


def test_retry_resumes_a_cancelled_job(redis_url, tmp_path):
    """Cancelled after some frames were written, `retry` requeues the tiles of the other
    frames; the job then finishes with every frame equal to the reference."""
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1-3"))
    Scheduler(connect(redis_url), out_root=tmp_path).step()  # expand
    renderer = StandInRenderer(delay_s=0.02)
    worker = Worker(connect(redis_url), renderer, worker_id="w", poll_s=0.01, downsample=reference_downsample)
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=npy_writer)
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    try:
        while farm.progress(job_id)["frames_done"] < 1:
            sched.step(block_s=0.01)
        assert farm.cancel(job_id)
    finally:
        worker.stop.set()
        t.join(10)
    written = farm.written_frames(job_id)
    assert 1 <= len(written) < 3
    with pytest.raises(QueueError, match="resumes it"):
        farm.retry(job_id)
    meta = farm.job(job_id)
    from rayfarm.kernels.settings import RenderSettings

    todo = [f for f in meta["frames"] if f not in written]
    n = farm.resume(job_id, tile_payloads(todo, RenderSettings.from_dict(meta["settings"])))
    assert n == len(todo) * meta["tiles_per_frame"]
    assert farm.state(job_id) == q.QUEUED
    run_farm(redis_url, [job_id], [StandInRenderer()], tmp_path)
    p = farm.progress(job_id)
    assert (p["state"], p["frames_done"], p["tiles_done"]) == (q.DONE, 3, 3 * meta["tiles_per_frame"])
    for f in (1, 2, 3):
        img = np.load(tmp_path / "out" / "t" / f"f_{f:04d}.npy")
        assert np.array_equal(img, standin_reference(meta, f))


def test_schedulers_with_different_out_roots_on_one_job_warn(redis_url, tmp_path):
    """Two schedulers with other --out-roots would split a job's frames between two trees:
    the second one to write a frame says so (log and status)."""
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1-2"))
    first = Scheduler(connect(redis_url), out_root=tmp_path / "a", write_frame=npy_writer)
    second = Scheduler(connect(redis_url), out_root=tmp_path / "b", write_frame=npy_writer)
    first.step()  # expand
    worker = Worker(connect(redis_url), StandInRenderer(), worker_id="w", poll_s=0.01, downsample=reference_downsample)
    worker.run(max_tiles=farm.job(job_id)["tiles_per_frame"])  # frame 1's tiles
    first.step()
    assert farm.written_frames(job_id) == {1} and farm.progress(job_id)["warnings"] == []
    worker.stop.clear()
    worker.run(idle_exit_s=0.2)
    second.step()
    assert farm.written_frames(job_id) == {1, 2}
    [warning] = farm.progress(job_id)["warnings"]
    assert str(tmp_path / "a") in warning and str(tmp_path / "b") in warning


# --- existing frame files are never overwritten silently (issue 13) --------------------------

# The rayfarm:* keys every frame header carries (docs/jobs.md, "Output files"); render-still's
# stills carry the same (tests/kernels/test_render.py).
FRAME_KEYS = {"job", "name", "frame", "settings", "camera", "bvh", "scene", "tiles", "render_seconds", "rays"}


def _frame_file(tmp_path, frame=1, ext="exr"):
    """Where make_job's job "t" writes ``frame`` under the output root ``tmp_path``."""
    return tmp_path / "out" / "t" / f"f_{frame:04d}.{ext}"


def _someone_elses(path) -> bytes:
    """Put a file that is not this job's at ``path``; return its bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"another render's frame, not an image rayfarm wrote")
    return path.read_bytes()


def _render_all(redis_url, farm, job_id):
    """Render and store every tile of the job in this thread (the stand-in renderer)."""
    worker = Worker(connect(redis_url), StandInRenderer(), worker_id="w", poll_s=0.0, downsample=reference_downsample)
    tiles = farm.job(job_id)["tiles_total"]
    assert worker.run(max_tiles=tiles, idle_exit_s=30.0)["tiles_done"] == tiles


def test_submit_refuses_a_job_whose_frame_files_exist_and_stores_nothing(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    before = _someone_elses(_frame_file(tmp_path, 2, "png"))
    with pytest.raises(OutputError, match=r"f_0002\.png already exists; pass --overwrite") as err:
        submit_job(farm, make_job(tmp_path, frames="1-3"))
    assert err.value.exit_code == 7
    assert farm.job_ids() == [] and _frame_file(tmp_path, 2, "png").read_bytes() == before
    job_id = submit_job(farm, make_job(tmp_path, frames="1-3"), overwrite=True)
    # the choice travels with the job, for the scheduler that writes its frames
    assert farm.job(job_id)["spec"]["output_options"]["overwrite"] is True


def test_the_cli_refuses_existing_frames_with_exit_7_in_one_line(redis_url, tmp_path):
    write_scene(tmp_path)
    spec = tmp_path / "job.toml"
    spec.write_text(
        '[job]\nname = "t"\nframes = [1]\noutput = "out/{name}/f_{frame:04d}"\n[scene]\nmesh = "tiny.obj"\n'
        '[render]\nwidth = 16\nheight = 8\ntile = 8\nsamples = 1\n'
        '[camera]\nkeys = [{ frame = 1, position = [0.0, 1.0, 3.0], look_at = [0.0, 0.3, 0.0] }]\n'
    )
    before = _someone_elses(_frame_file(tmp_path))
    cmd = [sys.executable, "-m", "rayfarm.cli", "submit", str(spec), "--redis", redis_url, "--out-root", str(tmp_path)]
    refused = subprocess.run(cmd, capture_output=True, text=True)
    assert refused.returncode == 7, refused.stderr
    [line] = refused.stderr.splitlines()
    assert str(_frame_file(tmp_path)) in line and "--overwrite" in line and line.startswith("rayfarm: error: ")
    assert q.FarmQueue(connect(redis_url)).job_ids() == [] and _frame_file(tmp_path).read_bytes() == before
    spec.write_text(spec.read_text() + "[output]\noverwrite = true\n")  # the spec's way to say it
    assert subprocess.run(cmd, capture_output=True, text=True).returncode == 0


def test_the_scheduler_refuses_frames_that_appeared_after_submit_before_rendering(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1-2"))
    before = _someone_elses(_frame_file(tmp_path, 2))
    Scheduler(connect(redis_url), out_root=tmp_path, write_frame=write_frame).step()
    assert farm.state(job_id) == q.FAILED
    assert str(_frame_file(tmp_path, 2)) in farm.failure(job_id) and "--overwrite" in farm.failure(job_id)
    assert farm.job(job_id)["tiles_done"] == 0 and farm.progress(job_id)["queued"] == 0  # nothing to render
    assert _frame_file(tmp_path, 2).read_bytes() == before


def test_a_file_that_appears_before_the_frame_is_written_fails_the_job_and_stays(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"))
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=write_frame)
    sched.step()  # expand
    _render_all(redis_url, farm, job_id)
    before = _someone_elses(_frame_file(tmp_path, 1, "png"))
    sched.step()  # assemble and write: refused, at once (not retried 8 times)
    assert farm.state(job_id) == q.FAILED and "f_0001.png already exists" in farm.failure(job_id)
    assert farm.frame_errors(job_id)[1]["attempts"] == 1 and not farm.frame_written(job_id, 1)
    assert sorted(p.name for p in (tmp_path / "out" / "t").iterdir()) == ["f_0001.png"]  # no EXR without it
    assert _frame_file(tmp_path, 1, "png").read_bytes() == before


def test_with_overwrite_stored_in_the_job_the_scheduler_replaces_existing_frames(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    _someone_elses(_frame_file(tmp_path, 1))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"), overwrite=True)
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=write_frame)  # knows only the job
    sched.step()
    _render_all(redis_url, farm, job_id)
    sched.step()
    assert farm.state(job_id) == q.DONE
    assert np.array_equal(read_exr(_frame_file(tmp_path, 1)), standin_reference(farm.job(job_id), 1))


def test_a_frame_this_job_wrote_before_its_record_was_lost_is_written_again(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"))
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=write_frame)
    sched.step()
    _render_all(redis_url, farm, job_id)
    # What a scheduler killed between writing the frame and recording it leaves behind:
    write_frame(np.zeros((16, 24, 4), np.float32), _frame_file(tmp_path, 1).with_suffix(""), {"job": job_id})
    sched.step()
    assert farm.state(job_id) == q.DONE
    assert np.array_equal(read_exr(_frame_file(tmp_path, 1)), standin_reference(farm.job(job_id), 1))


def test_a_half_job_writes_half_frames_with_every_frame_key(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    write_scene(tmp_path)
    spec = {**job_data(frames="1"), "output": {"exr": "half"}}
    job_id = submit_job(farm, parse_job(spec, base_dir=tmp_path, out_root=tmp_path))
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=write_frame)
    sched.step()
    _render_all(redis_url, farm, job_id)
    sched.step()
    assert farm.state(job_id) == q.DONE
    inp = oiio.ImageInput.open(str(_frame_file(tmp_path, 1)))
    spec_read, pixels = inp.spec(), inp.read_image(oiio.HALF)
    inp.close()
    assert spec_read.format == oiio.HALF
    assert np.array_equal(pixels, standin_reference(farm.job(job_id), 1).astype(np.float16))
    keys = {p.name[len("rayfarm:"):] for p in spec_read.extra_attribs if p.name.startswith("rayfarm:")}
    assert keys >= FRAME_KEYS
    assert spec_read.get_string_attribute("rayfarm:job") == job_id
