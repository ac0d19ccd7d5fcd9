"""The dashboard's JSON API (rayfarm.dashboard.app) on a real Redis holding real jobs:
what it reads matches ``rayfarm status --json``, files come only from the job's records,
and every action needs the bearer token."""

import json

import pytest
from starlette.testclient import TestClient

from rayfarm import queue as q
from rayfarm.dashboard.app import create_app
from rayfarm.redisconn import connect
from tests.dashboard.helpers import TILES_PER_FRAME, TOKEN, rayfarm, render_job, submit_job, tile_blob

AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def rendered(redis_url, tmp_path):
    """A Redis holding job ``dash`` rendered to the end (2 frames) by ``rayfarm render``."""
    render_job(redis_url, tmp_path, "dash")
    return redis_url, tmp_path


def _client(url, token=TOKEN) -> TestClient:
    return TestClient(create_app(q.FarmQueue(connect(url)), token=token))


def test_the_reads_show_a_rendered_job_as_status_does(rendered):
    url, out = rendered
    api = _client(url)
    status = json.loads(rayfarm("status", "--redis", url, "--json").stdout)
    [job] = api.get("/api/jobs").json()["jobs"]
    [expected] = status["jobs"]
    assert job["job"] == expected["job"] and job["job"].startswith("dash-")
    for key in ("state", "tiles_done", "tiles_total", "frames_done", "rays", "dead", "priority", "dead_tiles",
                "quality", "contact_sheet", "elapsed_s", "tiles_per_s", "eta_s"):
        assert job[key] == expected[key], key  # a settled job's times no longer move
    assert (job["state"], job["tiles_done"], job["frames_done"]) == ("done", 2 * TILES_PER_FRAME, 2)

    one = api.get("/api/jobs/dash").json()  # by name, as the CLI resolves it
    assert one["job"] == job["job"] and one["frames"] == [1, 2]
    assert one["size"] == {"width": 40, "height": 28, "tile": 16}

    frames = api.get(f"/api/jobs/{job['job']}/frames").json()["frames"]
    assert [f["frame"] for f in frames] == [1, 2] and {f["state"] for f in frames} == {"written"}
    assert [len(f["tiles"]) for f in frames] == [TILES_PER_FRAME] * 2
    assert {t["state"] for f in frames for t in f["tiles"]} == {"done"}
    png = out / "out" / "dash" / "frame_0002.png"
    assert str(png) in frames[1]["outputs"]
    got = api.get(f"/api/jobs/{job['job']}/frames/2.png")
    assert got.status_code == 200 and got.headers["content-type"] == "image/png"
    assert got.content == png.read_bytes() and got.content[:8] == b"\x89PNG\r\n\x1a\n"

    sheet = api.get(f"/api/jobs/{job['job']}/contact-sheet.png")
    assert sheet.status_code == 200 and sheet.content == (out / "out" / "dash" / "dash_contact_sheet.png").read_bytes()

    events = api.get(f"/api/jobs/{job['job']}/events", params={"frame": 2, "tile": 3}).json()["events"]
    assert [e["event"] for e in events] == ["claimed", "rendered", "written"]
    assert events[0]["text"].startswith("claimed by render-dash-") and events[1]["text"].endswith(": stored")

    [worker] = api.get("/api/workers").json()["workers"]
    assert worker["id"] == status["workers"][0]["id"] and worker["activity"] == "stopped"
    assert worker["tiles_done"] == 2 * TILES_PER_FRAME
    assert status["workers"][0]["bvh_builds"] == 1
    rates = worker["cache_hit_rates"]  # one job, one BVH, built once: no tier served it
    assert rates == {"memory": 0.0, "disk": 0.0, "redis": 0.0, "waited": 0.0}


def test_only_files_the_records_name_are_served(rendered):
    url, out = rendered
    api = _client(url)
    (out / "secret.png").write_bytes(b"\x89PNG not yours")
    for path in ("/api/jobs/dash/frames/3.png",  # not a frame of the job
                 "/api/jobs/dash/frames/..%2F..%2Fsecret.png", "/api/jobs/dash/frames/%2E%2E.png",
                 "/static/../secret.png", "/api/jobs/nope/frames/1.png"):
        got = api.get(path)
        assert got.status_code in (400, 404), (path, got.status_code)
        assert b"not yours" not in got.content
    (out / "out" / "dash" / "frame_0001.png").unlink()  # recorded, then deleted from disk
    assert api.get("/api/jobs/dash/frames/1.png").status_code == 404


def test_unknown_jobs_are_404(redis_url):
    api = _client(redis_url)
    for path in ("/api/jobs/nope", "/api/jobs/nope/frames", "/api/jobs/nope/events",
                 "/api/jobs/nope/contact-sheet.png"):
        got = api.get(path)
        assert got.status_code == 404 and "no job 'nope'" in got.json()["error"], path
    for action in ("cancel", "retry"):
        assert api.post(f"/api/jobs/nope/{action}", headers=AUTH).status_code == 404
    assert api.post("/api/jobs/nope/priority", headers=AUTH, json={"priority": 10}).status_code == 404


def test_actions_need_the_token_and_do_what_the_cli_does(redis_url, tmp_path):
    job_id = submit_job(redis_url, tmp_path, "held")
    farm = q.FarmQueue(connect(redis_url))
    api = _client(redis_url)

    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN},
                    {"Authorization": f"Basic {TOKEN}"}):
        for action, body in (("cancel", None), ("retry", None), ("priority", {"priority": 90})):
            got = api.post(f"/api/jobs/{job_id}/{action}", headers=headers, json=body)
            assert got.status_code == 403, (headers, action)
    assert farm.state(job_id) == q.SUBMITTED and farm.job(job_id)["priority"] == 50  # nothing changed

    got = api.post(f"/api/jobs/{job_id}/priority", headers=AUTH, json={"priority": 90})
    assert got.status_code == 200 and farm.job(job_id)["priority"] == 90
    assert api.get(f"/api/jobs/{job_id}").json()["priority"] == 90
    for bad in ({"priority": 101}, {"priority": "high"}, {"priority": True}, {}):
        assert api.post(f"/api/jobs/{job_id}/priority", headers=AUTH, json=bad).status_code == 400, bad
    assert farm.job(job_id)["priority"] == 90

    got = api.post(f"/api/jobs/{job_id}/cancel", headers=AUTH)
    assert got.status_code == 200 and got.json() == {"job": job_id, "state": "cancelled"}
    assert farm.state(job_id) == q.CANCELLED
    again = api.post(f"/api/jobs/{job_id}/cancel", headers=AUTH)
    assert again.status_code == 409 and "nothing to cancel" in again.json()["error"]
    status = json.loads(rayfarm("status", job_id, "--redis", redis_url, "--json").stdout)
    assert status["jobs"][0]["state"] == "cancelled"

    resumed = api.post(f"/api/jobs/{job_id}/retry", headers=AUTH)  # as `rayfarm retry` resumes it
    assert resumed.status_code == 200
    assert resumed.json() == {"job": job_id, "state": "queued", "action": "resumed",
                              "tiles": 2 * TILES_PER_FRAME, "frames": 2}
    assert farm.progress(job_id)["queued"] == 2 * TILES_PER_FRAME


def test_the_cli_sets_the_priority_the_dashboard_shows(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    job_id = farm.submit({"name": "pri", "priority": 50})
    assert rayfarm("priority", "pri", "77", "--redis", redis_url).returncode == 0
    assert _client(redis_url).get(f"/api/jobs/{job_id}").json()["priority"] == 77
    refused = rayfarm("priority", "pri", "101", "--redis", redis_url)
    assert refused.returncode == 2 and "must be from 0 to 100" in refused.stderr
    assert farm.job(job_id)["priority"] == 77


def test_a_dashboard_without_a_token_refuses_every_action(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    job_id = farm.submit({"name": "open", "priority": 50})
    api = _client(redis_url, token=None)
    for headers in ({}, {"Authorization": "Bearer "}, {"Authorization": "Bearer None"}):
        got = api.post(f"/api/jobs/{job_id}/cancel", headers=headers)
        assert got.status_code == 403 and "--token" in got.json()["error"]
    assert farm.state(job_id) == q.SUBMITTED
    assert api.get("/api/jobs").status_code == 200  # reading needs no token


def test_the_tile_grid_shows_each_tile_as_the_queue_holds_it(redis_url, tmp_path):
    from rayfarm.scheduler.service import Scheduler
    from rayfarm.scheduler.submit import submit_job
    from tests.scheduler.farm_helpers import make_job

    client = connect(redis_url)
    farm = q.FarmQueue(client)
    job_id = submit_job(farm, make_job(tmp_path, frames="1-2"))  # 24 x 16 in tiles of 8: 6 a frame
    Scheduler(client, out_root=tmp_path).tick()
    stored = farm.claim(job_id, "w-a")
    assert farm.store(stored, tile_blob(), 6, 16, 0.1, consumer="w-a") == 1
    held = farm.claim(job_id, "w-b")
    dead = farm.claim(job_id, "w-a")
    farm.dead_letter(dead, "poisoned", 3)

    frames = _client(redis_url).get(f"/api/jobs/{job_id}/frames").json()["frames"]
    cells = {t["tile"]: t for f in frames for t in f["tiles"]}
    assert len(cells) == 12 and (stored.tile_id, held.tile_id, dead.tile_id) == ("1:0", "1:1", "1:2")
    assert cells["1:0"]["state"] == "done"
    assert (cells["1:1"]["state"], cells["1:1"]["worker"]) == ("leased", "w-b")
    assert (cells["1:2"]["state"], cells["1:2"]["error"]) == ("dead", "poisoned")
    queued = {t for t, c in cells.items() if c["state"] == "queued"}
    assert queued == {"1:3", "1:4", "1:5"} | {f"2:{i}" for i in range(6)}
    assert [(f["frame"], f["state"]) for f in frames] == [(1, "dead"), (2, "queued")]
    assert (cells["1:4"]["x0"], cells["1:4"]["y0"], cells["1:4"]["w"], cells["1:4"]["h"]) == (8, 8, 8, 8)
