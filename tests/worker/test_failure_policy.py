"""The failure policy (rayfarm.failure) on real Redis with real worker loops.

The renderers are stand-ins that fail the way real parts do: a device that raises on
every tile, a scene error, a poisoned tile. Each test failed on the code before the
policy existed: attempts counted against the tile only, so one bad worker dead-lettered
a job beside healthy ones.
"""

import threading

import numpy as np
import pytest
import redis

from rayfarm import failure
from rayfarm import queue as q
from rayfarm.errors import CacheIntegrityError, DeviceError, JobSpecError, OutputError, SceneError, TooSmallError
from rayfarm.redisconn import connect
from rayfarm.scheduler.submit import submit_job
from tests.scheduler.farm_helpers import StandInRenderer, make_job, run_farm, standin_reference


class FailingDevice(StandInRenderer):
    """A worker whose device fails every tile (as a lost GPU does); ``failed`` is set once
    it has failed ``enough`` tiles."""

    def __init__(self, enough=None, **kw):
        super().__init__(**kw)
        self.enough, self.failures, self.failed = enough, 0, threading.Event()

    def render(self, handle, meta, frame, tile):
        with self.lock:
            self.failures += 1
            if self.enough is not None and self.failures >= self.enough:
                self.failed.set()
        raise DeviceError("OpenCL device lost: CL_OUT_OF_RESOURCES")


class WaitsFor(StandInRenderer):
    """A healthy worker that renders only once ``event`` is set: the failing worker beside
    it then meets the tiles it must fail, however the threads are scheduled."""

    def __init__(self, event, **kw):
        super().__init__(**kw)
        self.event = event

    def render(self, *args):
        assert self.event.wait(30), "the failing worker never failed enough tiles"
        return super().render(*args)


class BrokenScene(StandInRenderer):
    """Every tile finds the scene unusable: a permanent error."""

    def render(self, handle, meta, frame, tile):
        raise SceneError("the scene has no triangles to render")


# --- the rules ------------------------------------------------------------------------


@pytest.mark.parametrize("exc, kind", [
    (JobSpecError("bad"), failure.PERMANENT),
    (SceneError("bad mesh"), failure.PERMANENT),
    (OutputError("disk full"), failure.PERMANENT),
    (CacheIntegrityError("scene blob corrupt"), failure.PERMANENT),
    (TooSmallError("scene needs 30 GiB, 8 GiB available"), failure.UNFIT),
    (DeviceError("lost"), failure.WORKER),
    (NotADirectoryError(20, "Not a directory"), failure.WORKER),
    (PermissionError(13, "denied"), failure.WORKER),
    (MemoryError(), failure.WORKER),
    (redis.ConnectionError("gone"), failure.TRANSIENT),
    (redis.TimeoutError("slow"), failure.TRANSIENT),
    (redis.exceptions.OutOfMemoryError("OOM command not allowed"), failure.TRANSIENT),
    (ValueError("renderer returned (2, 2, 4)"), failure.TILE),
    (RuntimeError("poisoned"), failure.TILE),
])
def test_classify(exc, kind):
    assert failure.classify(exc) == kind


def test_attempt_rule_is_one_rule():
    # a start numbered max_attempts is the last; a claim numbered past it has none left
    assert not failure.is_last_attempt(2, 3) and failure.is_last_attempt(3, 3)
    assert not failure.exhausted_before_start(3, 3) and failure.exhausted_before_start(4, 3)


def test_backoff_doubles_and_caps():
    assert [failure.backoff_s(n, 0.5, 4.0) for n in range(6)] == [0.0, 0.5, 1.0, 2.0, 4.0, 4.0]


# --- through the farm -------------------------------------------------------------------


def _submit(url, tmp_path, **kw):
    farm = q.FarmQueue(connect(url))
    return farm, submit_job(farm, make_job(tmp_path, **kw))


def test_a_failing_device_beside_healthy_workers_loses_no_tile(redis_url, tmp_path):
    """The bad worker is blocklisted for the job after BLOCKLIST_AFTER failures; its
    failures burn no tile attempts, so the job finishes with nothing dead."""
    farm, job_id = _submit(redis_url, tmp_path, frames="1-2")
    bad = FailingDevice(enough=failure.BLOCKLIST_AFTER)
    _, workers = run_farm(redis_url, [job_id], [bad, WaitsFor(bad.failed), WaitsFor(bad.failed)], tmp_path)
    p = farm.progress(job_id)
    assert (p["state"], p["dead"], p["frames_done"]) == (q.DONE, 0, 2)
    assert farm.blocklisted(job_id) == {"w0"}
    assert workers[0].counters["tiles_failed"] == failure.BLOCKLIST_AFTER
    assert workers[0].counters["tiles_done"] == 0
    for f in (1, 2):
        assert np.array_equal(np.load(tmp_path / "out" / "t" / f"f_{f:04d}.npy"), standin_reference(farm.job(job_id), f))


def test_when_every_worker_is_blocklisted_the_job_fails_with_the_reason(redis_url, tmp_path):
    farm, job_id = _submit(redis_url, tmp_path, frames="1")
    run_farm(redis_url, [job_id], [FailingDevice()], tmp_path)
    p = farm.progress(job_id)
    assert p["state"] == q.FAILED and p["dead"] == 0
    assert "every live worker (1) is blocklisted" in p["failure"] and "CL_OUT_OF_RESOURCES" in p["failure"]


def test_a_permanent_error_fails_the_job_at_once_burning_no_attempts(redis_url, tmp_path):
    farm, job_id = _submit(redis_url, tmp_path, frames="1-3")
    _, (worker,) = run_farm(redis_url, [job_id], [BrokenScene()], tmp_path)
    p = farm.progress(job_id)
    assert p["state"] == q.FAILED and p["dead"] == 0 and p["tiles_done"] == 0
    assert "SceneError: the scene has no triangles" in p["failure"]
    assert worker.counters["tiles_failed"] == 1  # the first failure decided it
    assert farm.blocklisted(job_id) == set()


def test_one_poisoned_tile_is_dead_lettered_without_blocklisting_anyone(redis_url, tmp_path):
    """A tile that fails on every worker is the tile's fault: it is dead-lettered on its
    last attempt, and the workers that tried it (once each per tile) stay eligible."""
    farm, job_id = _submit(redis_url, tmp_path, frames="1-2")
    renderers = [StandInRenderer(poison={(1, 3)}) for _ in range(3)]
    run_farm(redis_url, [job_id], renderers, tmp_path)
    p = farm.progress(job_id)
    assert (p["state"], p["dead"], p["frames_done"]) == (q.INCOMPLETE, 1, 1)
    assert farm.dead_tiles(job_id)["1:3"]["attempts"] == failure.DEFAULT_MAX_ATTEMPTS
    assert farm.blocklisted(job_id) == set()


def test_a_worker_blocklisted_on_quarantine_after_jobs_is_quarantined(redis_url, tmp_path):
    """Blocklisted on QUARANTINE_AFTER jobs, a worker stops claiming and says so in its
    heartbeat, while a healthy worker finishes every job."""
    farm = q.FarmQueue(connect(redis_url))
    ids = [submit_job(farm, make_job(tmp_path, name=f"j{i}", frames="1")) for i in range(failure.QUARANTINE_AFTER + 1)]
    failing = FailingDevice(enough=failure.QUARANTINE_AFTER * failure.BLOCKLIST_AFTER)
    _, (bad, good) = run_farm(redis_url, ids, [failing, WaitsFor(failing.failed)], tmp_path)
    assert all(farm.state(j) == q.DONE for j in ids)
    assert bad.quarantined and len(bad.blocklisted) == failure.QUARANTINE_AFTER
    assert bad.counters["tiles_failed"] == failure.QUARANTINE_AFTER * failure.BLOCKLIST_AFTER
    record = {w["id"]: w for w in farm.workers()}["w0"]
    assert sorted(record["blocklisted"]) == sorted(bad.blocklisted)
    assert bad.candidates() == []
