"""``/metrics`` (rayfarm.dashboard.metrics): Prometheus text whose values are the farm's
as ``rayfarm status --json`` reports it, with tiles in every state and workers idle,
active and lost."""

import json

from prometheus_client.parser import text_string_to_metric_families
from starlette.testclient import TestClient

from rayfarm import queue as q
from rayfarm.dashboard.app import create_app
from rayfarm.redisconn import connect
from tests.dashboard.helpers import rayfarm, tile_blob


def _farm_with_every_state(url, tmp_path):
    """Two expanded jobs (a tile stored, one leased, one dead, one failed and requeued),
    one job cancelled, and workers: one rendering, one idle, one lost."""
    from rayfarm.scheduler.service import Scheduler
    from rayfarm.scheduler.submit import submit_job
    from tests.scheduler.farm_helpers import make_job

    for name in "abc":
        (tmp_path / name).mkdir()
    client = connect(url)
    farm = q.FarmQueue(client)
    a = submit_job(farm, make_job(tmp_path / "a", name="a", frames="1-2"))  # 6 tiles a frame
    b = submit_job(farm, make_job(tmp_path / "b", name="b", frames="1"))
    c = submit_job(farm, make_job(tmp_path / "c", name="c", frames="1"))
    Scheduler(client, out_root=tmp_path).tick()
    assert farm.store(farm.claim(a, "w-busy"), tile_blob(rays=100), 6, 100, 0.1, consumer="w-busy") == 1
    assert farm.store(farm.claim(b, "w-busy"), tile_blob(rays=7), 6, 7, 0.1, consumer="w-busy") == 1
    farm.claim(a, "w-busy")  # leased
    farm.dead_letter(farm.claim(a, "w-busy"), "poisoned", 3)
    farm.requeue(farm.claim(b, "w-busy"), error="flaky")
    assert farm.cancel(c)
    farm.heartbeat("w-busy", {"state": "rendering", "current": f"{a}/1:1", "beat_every_s": 10.0}, ttl_s=60)
    farm.heartbeat("w-idle", {"state": "idle", "beat_every_s": 10.0}, ttl_s=60)
    past = q.FarmQueue(client, clock=lambda: farm.clock() - 100.0)  # its last beat: 100 s ago
    past.heartbeat("w-gone", {"state": "rendering", "beat_every_s": 1.0}, ttl_s=600)
    return farm


def _samples(text: str) -> dict:
    """{(name, labels...): value} of a Prometheus text exposition."""
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, *sorted(s.labels.items()))] = s.value
    return out


def test_metrics_parse_and_match_status_json(redis_url, tmp_path):
    farm = _farm_with_every_state(redis_url, tmp_path)
    got = TestClient(create_app(farm)).get("/metrics")
    assert got.status_code == 200 and got.headers["content-type"].startswith("text/plain")
    m = _samples(got.text)
    status = json.loads(rayfarm("status", "--redis", redis_url, "--json").stdout)
    jobs, workers = status["jobs"], status["workers"]

    def total(field):
        return sum(j[field] for j in jobs)

    assert m[("rayfarm_tiles_done_total",)] == total("tiles_done") == 2
    assert m[("rayfarm_tiles_failed_total",)] == total("tiles_failed") == 2  # the dead one and the flaky one
    assert m[("rayfarm_rays_total",)] == total("rays") == 107
    assert m[("rayfarm_tiles_dead",)] == total("dead") == 1
    assert m[("rayfarm_tiles_running",)] == total("running") == 1
    assert m[("rayfarm_tiles_queued",)] == total("queued") == (12 - 3) + (6 - 1)
    depth = connect(redis_url).llen("rayfarm:queued-tiles")
    assert m[("rayfarm_queue_depth",)] == depth == total("queued")
    for state in ("submitted", "queued", "done", "incomplete", "cancelled", "failed"):
        assert m[("rayfarm_jobs", ("state", state))] == sum(1 for j in jobs if j["state"] == state), state
    assert m[("rayfarm_jobs", ("state", "queued"))] == 2 and m[("rayfarm_jobs", ("state", "cancelled"))] == 1
    by_id = {w["id"]: w for w in workers}
    assert by_id["w-gone"]["lost"] and not by_id["w-idle"]["lost"] and by_id["w-busy"]["state"] == "rendering"
    assert {s: m[("rayfarm_workers", ("state", s))] for s in ("active", "idle", "lost", "stopped")} == \
        {"active": 1, "idle": 1, "lost": 1, "stopped": 0}


def test_metrics_of_an_empty_farm_are_zero(redis_url):
    m = _samples(TestClient(create_app(q.FarmQueue(connect(redis_url)))).get("/metrics").text)
    assert m[("rayfarm_tiles_done_total",)] == 0 and m[("rayfarm_queue_depth",)] == 0
    assert m[("rayfarm_workers", ("state", "active"))] == 0


def test_queue_depth_by_priority_lease_expiries_and_bvh_cache_counters(redis_url, tmp_path):
    """Queued tiles by job priority (two jobs, priorities written into the job hashes),
    lease expiries counted once per expired lease (a claim whose worker never extends
    it, reaped with lease 0), and the live workers' BVH counters summed by tier."""
    from rayfarm.scheduler.service import Scheduler
    from rayfarm.scheduler.submit import submit_job
    from tests.scheduler.farm_helpers import make_job

    for name in "ab":
        (tmp_path / name).mkdir()
    client = connect(redis_url)
    farm = q.FarmQueue(client)
    a = submit_job(farm, make_job(tmp_path / "a", name="a", frames="1-2", priority=80))  # 12 tiles
    b = submit_job(farm, make_job(tmp_path / "b", name="b", frames="1", priority=20))  # 6 tiles
    Scheduler(client, out_root=tmp_path).tick()
    before = _samples(TestClient(create_app(farm)).get("/metrics").text).get(("rayfarm_lease_expiries_total",))
    farm.claim(a, "w-dead")
    farm.claim(b, "w-dead")
    assert farm.reclaim_expired(a, lease_s=0.0, max_attempts=3) == (1, 0)
    assert farm.reclaim_expired(b, lease_s=0.0, max_attempts=3) == (1, 0)
    farm.heartbeat("w-1", {"state": "idle", "beat_every_s": 10.0, "bvh_hits_memory": 5, "bvh_hits_disk": 2,
                           "bvh_hits_redis": 1, "bvh_builds": 3}, ttl_s=60)
    farm.heartbeat("w-2", {"state": "idle", "beat_every_s": 10.0, "bvh_hits_memory": 4, "bvh_builds": 1}, ttl_s=60)
    m = _samples(TestClient(create_app(farm)).get("/metrics").text)
    assert m[("rayfarm_queue_depth_by_priority", ("priority", "80"))] == 12
    assert m[("rayfarm_queue_depth_by_priority", ("priority", "20"))] == 6
    assert m[("rayfarm_lease_expiries_total",)] == (before or 0) + 2
    assert m[("rayfarm_bvh_cache_hits_total", ("tier", "memory"))] == 9
    assert m[("rayfarm_bvh_cache_hits_total", ("tier", "disk"))] == 2
    assert m[("rayfarm_bvh_cache_hits_total", ("tier", "redis"))] == 1
    assert m[("rayfarm_bvh_builds_total",)] == 4
