"""Retention (rayfarm.queue.retention) and `rayfarm gc` on real Redis, with an injected clock."""

import subprocess
import sys

from rayfarm import queue as q
from rayfarm.queue import retention
from rayfarm.redisconn import connect
from rayfarm.scheduler.submit import submit_job
from tests.scheduler.farm_helpers import StandInRenderer, make_job, run_farm, write_scene


class Clock:
    """A settable clock for the queue (leases, settle times, gc)."""

    def __init__(self, t=1_000_000.0):
        self.t = t

    def __call__(self):
        return self.t


def _job_keys(farm, job_id):
    return {k.decode() for k in farm.r.scan_iter(match=f"{q.PREFIX}:job:{job_id}*")}


def test_gc_collects_old_settled_jobs_and_never_a_running_one(redis_url, tmp_path):
    clock = Clock()
    farm = q.FarmQueue(connect(redis_url), clock=clock)
    done = submit_job(farm, make_job(tmp_path, name="old", frames="1"))
    run_farm(redis_url, [done], [StandInRenderer()], tmp_path)
    assert farm.state(done) == q.DONE
    farm.r.hset(q.job_key(done), "settled_at", clock.t)  # it settled "now" on the injected clock
    from tests.scheduler.farm_helpers import TINY_OBJ

    write_scene(tmp_path, name="other.obj", text=TINY_OBJ.replace("v 0", "v 5"))
    running = submit_job(farm, make_job(tmp_path, name="new", frames="1", mesh="other.obj"))
    running_keys = _job_keys(farm, running)
    old_scene = farm.job(done)["scene"]
    new_scene = farm.job(running)["scene"]
    assert old_scene != new_scene

    clock.t += retention.JOB_RETENTION_S - 1  # not yet
    assert retention.collect(farm).jobs == []
    clock.t += 2
    dry = retention.collect(farm, dry_run=True)
    assert dry.jobs == [done] and farm.r.exists(q.job_key(done))
    report = retention.collect(farm)
    assert report.jobs == [done] and old_scene in report.scenes and new_scene not in report.scenes
    assert _job_keys(farm, done) == set() and done not in farm.job_ids()
    assert not farm.r.exists(q.scene_key(old_scene))
    # the running job is untouched, however old, and still renders
    clock.t += 10 * retention.JOB_RETENTION_S
    assert retention.collect(farm).jobs == []
    assert _job_keys(farm, running) == running_keys and farm.r.exists(q.scene_key(new_scene))
    run_farm(redis_url, [running], [StandInRenderer()], tmp_path)
    assert farm.state(running) == q.DONE
    # its output paths were released with the collected job: the old name may be used again
    submit_job(farm, make_job(tmp_path, name="old", frames="1"))


def test_a_scene_stored_moments_ago_survives_gc(redis_url):
    """A submit stores its blobs before its job record: gc must not race it."""
    clock = Clock()
    farm = q.FarmQueue(connect(redis_url), clock=clock)
    digest = farm.put_scene(b"not yet a job")
    clock.t += retention.SCENE_GRACE_S / 2
    assert retention.collect(farm).scenes == []
    clock.t += retention.SCENE_GRACE_S
    assert retention.collect(farm).scenes == [digest] and not farm.r.exists(q.scene_key(digest))


def test_rayfarm_gc_cli(redis_url):
    done = subprocess.run([sys.executable, "-m", "rayfarm.cli", "gc", "--redis", redis_url, "--dry-run"],
                          capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.startswith("would collect 0 job(s)"), done.stdout + done.stderr
