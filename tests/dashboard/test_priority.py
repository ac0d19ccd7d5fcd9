"""A priority changed while jobs run (``rayfarm priority``, the dashboard's POST) reorders
the jobs a running worker takes tiles from, at its next refresh of the job list."""

from rayfarm import queue as q
from rayfarm.redisconn import connect
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker.loop import JOBS_REFRESH_S, Worker
from tests.scheduler.farm_helpers import StandInRenderer, make_job


def test_a_running_worker_follows_a_new_priority(redis_url, tmp_path):
    client = connect(redis_url)
    farm = q.FarmQueue(client)
    (tmp_path / "lo").mkdir()
    (tmp_path / "hi").mkdir()
    low = submit_job(farm, make_job(tmp_path / "lo", name="lo", frames="1", priority=10))
    high = submit_job(farm, make_job(tmp_path / "hi", name="hi", frames="1", priority=90))
    Scheduler(client, out_root=tmp_path).tick()
    now = [1000.0]
    worker = Worker(client, StandInRenderer(), clock=lambda: now[0], worker_id="w-pri")
    assert [m["id"] for m in worker.jobs()] == [high, low]

    farm.set_priority(low, 95)
    assert [m["id"] for m in worker.jobs()] == [high, low]  # until its next refresh
    now[0] += JOBS_REFRESH_S
    assert [m["id"] for m in worker.jobs()] == [low, high]
    claim = worker.farm.claim_next([m["id"] for m in worker.jobs()], "w-pri")
    assert claim.job_id == low
    assert [e["priority"] for e in farm.events(low) if e["event"] == "priority"] == [95]
