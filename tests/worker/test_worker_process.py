"""Worker processes as real subprocesses: ``kill -9`` mid-job and SIGTERM.

The workers run the numpy stand-in renderer (tests/scheduler/farm_helpers.py) with a
per-tile delay, so a tile is in flight when the signal lands.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rayfarm import queue as q
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from tests.scheduler.farm_helpers import connect, make_job, npy_writer, standin_reference

REPO = Path(__file__).resolve().parents[2]
LEASE_S = 1.0


def _spawn(url, wid, delay=0.08):
    cmd = [sys.executable, "-m", "tests.scheduler.farm_helpers", url, "--delay", str(delay),
           "--lease", str(LEASE_S), "--id", wid]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for(predicate, timeout_s=30.0, step=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step:
            step()
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("timed out waiting")


def _rendering(farm, job_id, wid):
    """The tile id leased to consumer ``wid`` now (XPENDING), or None."""
    stream = q.tiles_stream(job_id)
    if not farm.r.exists(stream):
        return None
    pending = farm.r.xpending_range(stream, q.WORKERS_GROUP, "-", "+", 1, consumername=wid)
    if not pending:
        return None
    entries = farm.r.xrange(stream, pending[0]["message_id"], pending[0]["message_id"])
    return q.Claim(job_id, "", q.decode(entries[0][1][b"tile"])).tile_id if entries else None


def test_kill_9_one_of_two_workers_the_job_still_completes_identically(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job = make_job(tmp_path, frames="1-3", width=32, height=24, tile=8)  # 36 tiles
    job_id = submit_job(farm, job)
    sched = Scheduler(connect(redis_url), out_root=tmp_path, lease_s=LEASE_S, write_frame=npy_writer)
    victim, survivor = _spawn(redis_url, "victim"), _spawn(redis_url, "survivor")
    try:
        lost_tile = _wait_for(lambda: _rendering(farm, job_id, "victim"), step=sched.step)
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(10)
        _wait_for(lambda: farm.state(job_id) in q.SETTLED_STATES, timeout_s=60, step=sched.step)
    finally:
        for proc in (victim, survivor):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(10)
    assert farm.state(job_id) == q.DONE
    stores = {k.decode(): int(v) for k, v in farm.r.hgetall(q.stores_key(job_id)).items()}
    assert len(stores) == 36 and set(stores.values()) == {1}  # every tile stored once
    meta = farm.job(job_id)
    for f in job.frames:
        img = np.load(tmp_path / "out" / "t" / f"f_{f:04d}.npy")
        assert np.array_equal(img, standin_reference(meta, f))
    # The killed worker's tile was taken back when its lease expired, and delivered again.
    assert "lease expired" in farm.r.hget(q.errors_key(job_id), lost_tile).decode()


def test_sigterm_finishes_the_current_tile_and_exits(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1-3"))
    sched = Scheduler(connect(redis_url), out_root=tmp_path, lease_s=LEASE_S, write_frame=npy_writer)
    sched.step()
    worker = _spawn(redis_url, "w", delay=0.3)
    try:
        tile = _wait_for(lambda: _rendering(farm, job_id, "w"))
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(15) == 0, worker.stderr.read().decode()
    finally:
        if worker.poll() is None:
            worker.kill()
    stores = {k.decode(): int(v) for k, v in farm.r.hgetall(q.stores_key(job_id)).items()}
    assert stores.get(tile) == 1  # the tile in flight was finished and stored
    p = farm.progress(job_id)
    assert p["running"] == 0 and p["queued"] == 18 - p["tiles_done"]  # nothing left leased
    [rec] = [w for w in farm.workers() if w["id"] == "w"]
    assert rec["state"] == "stopped"


def test_a_tile_slower_than_its_lease_is_not_duplicated(redis_url, tmp_path):
    """The heartbeat (every lease/3) keeps resetting the lease of a 1.5 s tile under a
    0.9 s lease, so the scheduler's reclaim, run every 0.2 s, never takes it away."""
    import threading

    from rayfarm.worker.loop import Worker
    from tests.scheduler.farm_helpers import StandInRenderer, reference_downsample

    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1", width=16, height=8, tile=8))  # 2 tiles
    sched = Scheduler(connect(redis_url), out_root=tmp_path, lease_s=0.9, write_frame=npy_writer,
                      reclaim_every_s=0.2)
    worker = Worker(connect(redis_url), StandInRenderer(delay_s=1.5), worker_id="slow", lease_s=0.9,
                    poll_s=0.01, downsample=reference_downsample)
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    try:
        _wait_for(lambda: farm.state(job_id) in q.SETTLED_STATES, timeout_s=30, step=sched.step)
    finally:
        worker.stop.set()
        thread.join(10)
    assert farm.state(job_id) == q.DONE
    attempts = {k.decode(): int(v) for k, v in farm.r.hgetall(q.attempts_key(job_id)).items()}
    renders = {k.decode(): int(v) for k, v in farm.r.hgetall(q.renders_key(job_id)).items()}
    assert attempts == renders == {"1:0": 1, "1:1": 1}
    assert farm.r.hgetall(q.errors_key(job_id)) == {}  # no lease ever expired
