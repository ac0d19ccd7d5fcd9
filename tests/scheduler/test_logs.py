"""``rayfarm logs``: what workers and schedulers recorded about a job's tiles and frames,
in its capped per-job event stream, which goes when the job is collected."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from rayfarm import queue as q
from rayfarm.queue import retention
from rayfarm.redisconn import connect
from rayfarm.tileformat import encode_tile
from tests.conftest import EXAMPLES, REPO

MESH = EXAMPLES / "cornell-box" / "CornellBox-Original.obj"
JOB_TOML = f"""
[job]
name = "logged"
frames = "1-2"
output = "out/{{name}}/frame_{{frame:04d}}"

[scene]
mesh = "{MESH.as_posix()}"

[render]
width = 40
height = 28
supersampling = 1
tile = 16
samples = 1
sampler = "cosine"
ao_radius = 0.5

[camera]
fov = 45.0
keys = [{{ frame = 1, position = [-0.3, 1.0, 3.4], look_at = [0.0, 1.0, 0.0] }},
        {{ frame = 2, position = [0.3, 1.0, 3.4], look_at = [0.0, 1.0, 0.0] }}]
"""
STAMP = r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3}"


def rayfarm(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def _queued_job(farm, tiles=2, max_attempts=3):
    job_id = farm.submit({"name": "ev", "priority": 50, "max_attempts": max_attempts})
    [(entry, jid)] = farm.take_submitted("s0")
    payloads = [{"frame": 1, "index": i, "x0": 4 * i, "y0": 0, "w": 4, "h": 4} for i in range(tiles)]
    assert farm.expand(jid, entry, payloads, {"tiles_per_frame": tiles})
    return job_id


def _blob():
    return encode_tile(np.zeros((4, 4, 4), np.float32), {"rays": 16})


def test_logs_of_a_real_render_show_a_tiles_claim_render_and_its_frames_write(redis_url, tmp_path):
    job = tmp_path / "logged.toml"
    job.write_text(JOB_TOML)
    render = rayfarm("render", str(job), "--redis", redis_url, "--out-root", str(tmp_path), "--workers", "1",
                     "--cache-dir", str(tmp_path / "cache"))
    assert render.returncode == 0, render.stderr

    logs = rayfarm("logs", "logged", "--redis", redis_url, "--frame", "2", "--tile", "3")
    assert logs.returncode == 0, logs.stderr
    lines = logs.stdout.splitlines()
    frame_2 = tmp_path / "out" / "logged" / "frame_0002"
    patterns = [  # in this order: taken, rendered and stored, its frame written
        rf"{STAMP}  tile 2:3 +claimed by render-logged-\S+-0 \(attempt 1\)$",
        rf"{STAMP}  tile 2:3 +rendered by render-logged-\S+-0 in \d+\.\d{{3}}s, [\d,]+ rays: stored$",
        rf"{STAMP}  frame 2 +written by sched-\S+ in \d+\.\d{{3}}s: {re.escape(str(frame_2))}\.exr, "
        rf"{re.escape(str(frame_2))}\.png$",
    ]
    assert len(lines) == 3, logs.stdout
    for line, pattern in zip(lines, patterns):
        assert re.match(pattern, line), (line, pattern)

    every = rayfarm("logs", "logged", "--redis", redis_url, "--json")
    events = [json.loads(line) for line in every.stdout.splitlines()]
    tiles = {(e["event"], e["tile"]) for e in events if "tile" in e}
    assert tiles == {(kind, f"{f}:{i}") for kind in ("claimed", "rendered") for f in (1, 2) for i in range(6)}
    kinds = [e["event"] for e in events]
    assert kinds[0] == "expanded" and kinds.count("written") == 2 and kinds[-2:] == ["settled", "contact-sheet"]
    assert [e.get("state") for e in events if e["event"] == "settled"] == ["done"]
    sheet = tmp_path / "out" / "logged" / "logged_contact_sheet.png"
    assert events[-1]["path"] == str(sheet) and sheet.exists()  # written by the scheduler in `render`
    assert f"contact sheet: {sheet}" in render.stderr
    assert [e["at"] for e in events] == sorted(e["at"] for e in events)


def test_a_tile_whose_lease_expired_shows_the_requeue(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    job_id = _queued_job(farm)
    first = farm.claim(job_id, "w-dead")  # then the worker dies: nobody extends the lease
    assert first.tile_id == "1:0"
    assert farm.reclaim_expired(job_id, lease_s=0.0, max_attempts=3) == (1, 0)
    farm.claim(job_id, "w-live")  # tile 1:1
    again = farm.claim(job_id, "w-live")
    assert again.tile_id == "1:0" and farm.store(again, _blob(), 2, 16, 0.25, consumer="w-live") == 1

    logs = rayfarm("logs", job_id, "--redis", redis_url, "--frame", "1", "--tile", "0")
    assert logs.returncode == 0, logs.stderr
    said = [line.split(None, 4)[-1] for line in logs.stdout.splitlines()]  # after the stamp and "tile 1:0"
    assert said == ["claimed by w-dead (attempt 1)",
                    "lease expired on attempt 1 (its worker died or hung): requeued",
                    "claimed by w-live (attempt 2)",
                    "rendered by w-live in 0.250s, 16 rays: stored"], logs.stdout

    none = rayfarm("logs", job_id, "--redis", redis_url, "--frame", "7")
    assert none.returncode == 0 and none.stdout == "" and "no events recorded" in none.stderr


def test_a_failed_tile_shows_its_error_and_what_followed(redis_url, tmp_path):
    from tests.scheduler.farm_helpers import StandInRenderer, make_job, run_farm
    from rayfarm.scheduler.submit import submit_job

    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"), max_attempts=2)
    run_farm(redis_url, [job_id], [StandInRenderer(poison={(1, 2)})], tmp_path)
    failed = [e for e in farm.events(job_id, frame=1, tile=2) if e["event"] == "failed"]
    assert [(e["attempt"], e["outcome"], e["kind"]) for e in failed] == [(1, "requeued", "tile"),
                                                                        (2, "dead-lettered", "tile")]
    assert all("poisoned tile 1:2" in e["error"] and e["worker"] == "w0" for e in failed)


def test_the_log_is_capped_and_goes_with_its_job(redis_url):
    r = connect(redis_url)
    farm = q.FarmQueue(r)
    job_id = _queued_job(farm, tiles=1)
    key = q.events_stream(job_id)
    extra = 1500
    for i in range(q.EVENTS_MAXLEN + extra):
        assert farm.record_event(job_id, "rerender", tile=f"9:{i}", scheduler="s")
    # MAXLEN ~ trims whole stream nodes (100 entries by default): never far past the cap
    assert q.EVENTS_MAXLEN <= r.xlen(key) <= q.EVENTS_MAXLEN + 100
    newest = farm.events(job_id, count=1)[0]
    assert newest["tile"] == f"9:{q.EVENTS_MAXLEN + extra - 1}"  # the oldest went, not the newest
    assert 0 < r.ttl(key) <= q.EVENTS_TTL_S

    claim = farm.claim(job_id, "w")  # the claim's own event (CLAIM_TILE) keeps the cap too
    assert farm.store(claim, _blob(), 1, 16, 0.1, consumer="w") == 1
    assert r.xlen(key) <= q.EVENTS_MAXLEN + 100
    assert [e["event"] for e in farm.events(job_id, count=2)] == ["claimed", "rendered"]

    farm.settle(job_id, q.DONE)
    now = farm.clock()
    assert retention.collect(farm, now=now).jobs == []  # kept while the job is
    assert r.exists(key)
    report = retention.collect(farm, now=now + retention.JOB_RETENTION_S + 1)
    assert report.jobs == [job_id] and not r.exists(key)


def test_a_log_that_cannot_be_written_fails_no_tile(redis_url):
    """The event stream's key holding something else: every XADD to it fails. Claims and
    stores go on; record_event says False and raises nothing."""
    r = connect(redis_url)
    farm = q.FarmQueue(r)
    job_id = _queued_job(farm, tiles=1)
    r.set(q.events_stream(job_id), "not a stream")
    claim = farm.claim(job_id, "w")
    assert claim is not None and farm.store(claim, _blob(), 1, 16, 0.1, consumer="w") == 1
    assert farm.progress(job_id)["tiles_done"] == 1
    assert farm.record_event(job_id, "settled", state="done") is False
    assert r.get(q.events_stream(job_id)) == b"not a stream"


def test_logs_of_an_unknown_job_is_one_clear_error(redis_url):
    proc = rayfarm("logs", "nope", "--redis", redis_url)
    assert proc.returncode != 0 and "no job 'nope'" in proc.stderr and "Traceback" not in proc.stderr


def test_paths_in_written_events_round_trip(redis_url, tmp_path):
    """The ``paths`` of a written frame come back as the list that was recorded."""
    farm = q.FarmQueue(connect(redis_url))
    job_id = _queued_job(farm, tiles=1)
    paths = [str(Path(tmp_path) / "a b" / "f_0001.exr"), str(Path(tmp_path) / "f_0001.png")]
    farm.record_event(job_id, "written", frame=1, paths=paths, scheduler="s", seconds=0.5)
    [e] = farm.events(job_id, frame=1)
    assert (e["event"], e["frame"], e["paths"], e["seconds"]) == ("written", 1, paths, 0.5)
