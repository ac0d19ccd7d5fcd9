"""The scheduler stays up through every per-job and per-frame error (issue 9).

* A frame whose write fails (a full tmpfs, a read-only one, an injected writer error) is
  not recorded written, leaves no file, has its reason in ``frame_errors``, and is
  written (verified) by a later retry; retries back off 1, 2, 4 ... 60 s on the
  injected clock, and the 8th failure fails the job with the reason.
* A job that can never work (its output redirected outside the root by a symlink made
  after submit, a NUL in its template, unreadable settings) is failed with the reason;
  a good job on the same scheduler completes.
* Redis out of memory (``CONFIG SET maxmemory`` on the embedded server) makes
  ``Scheduler.run`` wait with backoff (injected sleep), never raise; the job completes
  once memory is back, each frame written once.

Real Redis, the numpy stand-in renderer; no sleeps: workers run a fixed number of tiles
in this thread, and the scheduler is stepped by hand on an injected clock.
"""

import errno
import os

import numpy as np
import pytest
import redis

from rayfarm import queue as q
from rayfarm.errors import OutputError
from rayfarm.images import png_codes, read_exr, read_png
from rayfarm.queue.frames import FRAME_WRITE_ATTEMPTS
from rayfarm.scheduler.output import write_frame
from rayfarm.scheduler.service import Scheduler, check_out_root
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker.loop import Worker
from tests.scheduler.farm_helpers import (
    StandInRenderer, connect, make_job, npy_writer, reference_downsample, standin_reference
)
from tests.scheduler.mounts import PAGE, pages, small_tmpfs


class Clock:
    """A clock the test moves by hand."""

    def __init__(self, now=1_000.0):
        self.now = now

    def __call__(self):
        return self.now

    def advance(self, seconds):
        self.now += seconds


def _submit(url, tmp_path, **kw):
    farm = q.FarmQueue(connect(url))
    job = make_job(tmp_path, **kw)
    return farm, submit_job(farm, job), job


def _render(url, tiles):
    """Render and store exactly ``tiles`` queued tiles in this thread (no waiting)."""
    worker = Worker(connect(url), StandInRenderer(), worker_id="w", poll_s=0.0, downsample=reference_downsample)
    counters = worker.run(max_tiles=tiles, idle_exit_s=30.0)
    assert counters["tiles_done"] == tiles, counters


def _scheduler(url, out_root, clock, **kw):
    return Scheduler(connect(url), out_root=out_root, clock=clock, scheduler_id="s", **kw)


def _listing(directory):
    """Every file under ``directory`` (relative names), the hidden ones too."""
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*") if p.is_file())


# --- frames whose write fails ---------------------------------------------------------


FRAME_KW = dict(frames="1-1", width=80, height=64, tile=32, samples=1)  # 6 tiles, files of tens of kB


@pytest.fixture
def out_fs(tmp_path):
    """A 1 MiB tmpfs to write frames to (skipped where mounting is not permitted)."""
    with small_tmpfs(tmp_path / "outfs", 2**20) as mount:
        yield mount


def _assert_frame_is_verified(farm, job_id, out_root):
    """The written frame equals the single-process reference, EXR bit for bit, PNG as sRGB."""
    reference = standin_reference(farm.job(job_id), 1)
    base = out_root / "out" / "t" / "f_0001"
    assert np.array_equal(read_exr(f"{base}.exr"), reference)
    assert np.array_equal(read_png(f"{base}.png"), png_codes(reference))
    assert farm.outputs(job_id) == {1: [f"{base}.exr", f"{base}.png"]}


def test_a_full_disk_leaves_the_frame_unwritten_and_a_retry_writes_it_after_space_is_freed(
        redis_url, tmp_path, out_fs):
    farm, job_id, _ = _submit(redis_url, tmp_path, **FRAME_KW)
    clock = Clock()
    sched = _scheduler(redis_url, out_fs.path, clock)
    sched.step()  # expand
    _render(redis_url, 6)
    # Room for about the EXR and a page: the EXR or (silently, in OpenImageIO) the PNG is cut short.
    exr_bytes = write_frame(standin_reference(farm.job(job_id), 1), tmp_path / "probe" / "f", {})[0].stat().st_size
    (out_fs.path / "out" / "t").mkdir(parents=True)
    out_fs.fill(leave=pages(exr_bytes) + PAGE)

    sched.step()  # the write fails: no exception, nothing recorded as written
    assert not farm.frame_written(job_id, 1) and farm.outputs(job_id) == {}
    assert _listing(out_fs.path / "out") == []  # no truncated EXR, no 0-byte PNG, no temp file
    record = farm.frame_errors(job_id)[1]
    assert record["attempts"] == 1 and record["retry_at"] == clock.now + 1.0
    assert "f_0001" in record["error"] and ("disk full" in record["error"] or "No space" in record["error"])
    p = farm.progress(job_id)
    assert (p["state"], p["frames_done"], p["tiles_done"]) == (q.QUEUED, 0, 6)

    sched.step()  # not due yet: no second attempt
    assert farm.frame_errors(job_id)[1]["attempts"] == 1

    out_fs.unfill()
    clock.advance(1.0)
    sched.step()  # due: written, verified, recorded; the job settles
    assert farm.frame_written(job_id, 1) and farm.frame_errors(job_id) == {}
    assert farm.state(job_id) == q.DONE
    _assert_frame_is_verified(farm, job_id, out_fs.path)
    # the frame, and the done job's contact sheet beside it (written by the scheduler)
    assert _listing(out_fs.path / "out") == ["t/f_0001.exr", "t/f_0001.png", "t/t_contact_sheet.png"]


def test_a_read_only_out_root_leaves_the_frame_unwritten_until_it_is_writable_again(redis_url, tmp_path, out_fs):
    farm, job_id, _ = _submit(redis_url, tmp_path, **FRAME_KW)
    clock = Clock()
    sched = _scheduler(redis_url, out_fs.path, clock)
    sched.step()
    _render(redis_url, 6)
    out_fs.remount("ro")
    try:
        sched.step()
        clock.advance(1.0)
        sched.step()  # retried once, still read-only
        assert not farm.frame_written(job_id, 1)
        record = farm.frame_errors(job_id)[1]
        assert record["attempts"] == 2 and record["retry_at"] == clock.now + 2.0
        assert "Read-only file system" in record["error"]
        assert farm.state(job_id) == q.QUEUED
    finally:
        out_fs.remount("rw")
    assert _listing(out_fs.path) == []
    clock.advance(2.0)
    sched.step()
    assert farm.state(job_id) == q.DONE and farm.frame_errors(job_id) == {}
    _assert_frame_is_verified(farm, job_id, out_fs.path)


def test_a_write_that_keeps_failing_backs_off_then_fails_the_job(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path, frames="1-2")
    calls = []

    def broken_disk(rgba, base, metadata, output=None):
        calls.append(base.name)
        if base.name == "f_0002":
            raise OutputError(f"cannot write {base}.exr: [Errno 5] Input/output error")
        return npy_writer(rgba, base, metadata)

    clock = Clock()
    sched = _scheduler(redis_url, tmp_path, clock, write_frame=broken_disk)
    sched.step()
    _render(redis_url, 12)
    delays = []
    for attempt in range(1, FRAME_WRITE_ATTEMPTS):
        sched.step()
        record = farm.frame_errors(job_id)[2]
        assert record["attempts"] == attempt and farm.state(job_id) == q.QUEUED
        delays.append(record["retry_at"] - record["at"])
        clock.advance(delays[-1] - 0.5)
        sched.step()  # half a second early: nothing happens
        assert farm.frame_errors(job_id)[2]["attempts"] == attempt
        clock.advance(0.5)
    assert delays == [1, 2, 4, 8, 16, 32, 60]
    sched.step()  # the 8th failure fails the job with the reason
    assert farm.state(job_id) == q.FAILED
    failure = farm.failure(job_id)
    assert f"frame 2 could not be written in {FRAME_WRITE_ATTEMPTS} attempts" in failure
    assert "Input/output error" in failure and farm.progress(job_id)["failure"] == failure
    assert farm.frame_written(job_id, 1) and not farm.frame_written(job_id, 2)
    assert calls.count("f_0002") == FRAME_WRITE_ATTEMPTS
    clock.advance(3600)
    sched.step()  # a failed job is not retried
    assert calls.count("f_0002") == FRAME_WRITE_ATTEMPTS
    assert job_id not in farm.active_jobs()


def test_an_output_path_that_can_never_be_a_file_fails_the_job_at_once(redis_url, tmp_path):
    farm, job_id, _ = _submit(redis_url, tmp_path)
    clock = Clock()
    sched = _scheduler(redis_url, tmp_path, clock, write_frame=write_frame)
    sched.step()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "t").write_text("a file where the frames' directory should be")
    _render(redis_url, 18)
    sched.step()
    assert farm.state(job_id) == q.FAILED
    assert "cannot create the output directory" in farm.failure(job_id)
    assert farm.frame_errors(job_id)[1]["attempts"] == 1  # no retries for ENOTDIR


# --- jobs that can never work, beside a good one -------------------------------------


def test_a_symlink_made_after_submit_fails_that_job_and_the_other_job_completes(redis_url, tmp_path,
                                                                                 tmp_path_factory):
    outside = tmp_path_factory.mktemp("outside")
    farm = q.FarmQueue(connect(redis_url))
    bad = submit_job(farm, make_job(tmp_path, name="bad"))
    good = submit_job(farm, make_job(tmp_path, name="good"))
    clock = Clock()
    sched = _scheduler(redis_url, tmp_path, clock, write_frame=npy_writer)
    sched.step()  # both expanded: their outputs were inside the root then
    _render(redis_url, 36)
    (tmp_path / "out").mkdir(exist_ok=True)
    (tmp_path / "out" / "bad").symlink_to(outside, target_is_directory=True)
    for _ in range(3):
        sched.step()
    assert farm.state(bad) == q.FAILED
    assert "outside the output root" in farm.failure(bad)
    assert farm.state(good) == q.DONE and farm.progress(good)["frames_done"] == 3
    assert list(outside.iterdir()) == []  # nothing written through the symlink
    assert bad not in farm.active_jobs()


def _poison_meta(farm, job_id, how):
    """Damage a stored job the way submit cannot: straight in its Redis hash."""
    if how == "nul-in-template":
        meta = farm.job(job_id)
        meta["spec"]["output"] = "out/{name}\x00/f_{frame:04d}"
        farm.r.hset(q.job_key(job_id), "spec", q.encode(meta["spec"]))
    else:
        farm.r.hset(q.job_key(job_id), "settings", q.encode("not a settings table"))


@pytest.mark.parametrize("how, reason", [("nul-in-template", "null byte"), ("bad-settings", "cannot expand")])
def test_a_job_with_bad_stored_metadata_fails_at_expansion_and_the_other_job_completes(
        redis_url, tmp_path, how, reason):
    farm = q.FarmQueue(connect(redis_url))
    bad = submit_job(farm, make_job(tmp_path, name="bad"))
    good = submit_job(farm, make_job(tmp_path, name="good"))
    _poison_meta(farm, bad, how)
    sched = _scheduler(redis_url, tmp_path, Clock(), write_frame=npy_writer)
    sched.step()
    assert farm.state(bad) == q.FAILED and reason in farm.failure(bad)
    assert not farm.r.exists(q.tiles_stream(bad))  # nothing queued for it, no attempts burned
    assert farm.r.xlen(q.submitted_stream()) == 0
    _render(redis_url, 18)
    sched.step()
    assert farm.state(good) == q.DONE


def test_the_out_root_check_refuses_a_file_and_accepts_a_new_directory(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not writable") as info:
        check_out_root(tmp_path / "file" / "frames")
    assert info.value.__cause__.errno == errno.ENOTDIR
    assert check_out_root(tmp_path / "new" / "frames") == (tmp_path / "new" / "frames").resolve()
    assert os.listdir(tmp_path / "new" / "frames") == []  # the probe is gone


# --- Redis out of memory ------------------------------------------------------------


def test_redis_out_of_memory_never_stops_the_scheduler(redis_url, tmp_path, redis_memory):
    farm, job_id, job = _submit(redis_url, tmp_path)
    sleeps = []
    clock = Clock()
    sched = _scheduler(redis_url, tmp_path, clock, write_frame=npy_writer, sleep=sleeps.append)

    redis_memory(1)  # every write that needs memory is refused
    sched.run(until=lambda: len(sleeps) >= 4)  # old code: OutOfMemoryError out of run()
    assert sleeps == [1.0, 2.0, 4.0, 8.0]  # backing off
    assert farm.state(job_id) == q.SUBMITTED
    redis_memory(0)
    sched.run(until=lambda: farm.state(job_id) == q.QUEUED)
    assert len(sleeps) == 4
    _render(redis_url, 18)

    redis_memory(1)  # frames ready, Redis full again
    sched.run(until=lambda: len(sleeps) >= 6)
    assert sleeps[4:] == [1.0, 2.0]  # the count started again after the good steps
    redis_memory(0)
    sched.run(until=lambda: farm.state(job_id) in q.SETTLED_STATES)
    assert farm.state(job_id) == q.DONE
    assert sorted(f for _, f, _ in sched.written) == job.frames  # each frame written once
    meta = farm.job(job_id)
    for f in job.frames:
        assert np.array_equal(np.load(tmp_path / "out" / "t" / f"f_{f:04d}.npy"), standin_reference(meta, f))


def test_out_of_memory_mid_frame_hands_the_frame_to_the_next_step(redis_url, tmp_path, monkeypatch):
    # Redis refuses the record of a written frame: the claim is released and the frame is
    # retried on the next step, not after the 120 s claim and announcement timeouts.
    farm, job_id, job = _submit(redis_url, tmp_path, frames="1-1")
    sleeps = []
    sched = _scheduler(redis_url, tmp_path, Clock(), write_frame=npy_writer, sleep=sleeps.append)
    sched.step()
    _render(redis_url, 6)
    real = sched.farm.mark_written

    def out_of_memory_once(*args, **kw):
        monkeypatch.setattr(sched.farm, "mark_written", real)
        raise redis.exceptions.OutOfMemoryError("command not allowed when used memory > 'maxmemory'.")

    monkeypatch.setattr(sched.farm, "mark_written", out_of_memory_once)
    assert sched.tick() == 0 and sleeps == [1.0]
    assert not farm.frame_written(job_id, 1)
    assert not farm.r.exists(q.frame_claim_key(job_id, 1))  # released at once
    assert sched.tick() >= 1
    assert farm.state(job_id) == q.DONE and [f for _, f, _ in sched.written] == [1]
