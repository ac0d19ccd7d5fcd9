"""Job identity: ids that never repeat, output paths owned by one job, resuming a cancel.

Each test failed on the code before: ids restarted at name-1 after Redis lost its data,
a second job of the same name silently overwrote the first's frames, and `retry` on a
cancelled job requeued nothing.
"""

import subprocess
import sys
import threading

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.errors import JobSpecError, QueueError
from rayfarm.redisconn import connect
from rayfarm.scheduler.service import Scheduler, tile_payloads
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker.loop import Worker
from tests.scheduler.farm_helpers import (
    StandInRenderer,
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
