"""``rayfarm status`` as people read it: short lines, priority, elapsed time and ETA from
the measured tile rate, lost workers marked, ``--watch``, and ``--json`` keeping its keys.

The farm state is real (jobs submitted, expanded, claimed and stored in a real Redis
through the queue) with an injected clock, so the times are known to the second."""

import json
import re
import subprocess
import sys
import time

import numpy as np

from rayfarm import queue as q
from rayfarm.redisconn import connect
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from rayfarm.status import format_status, snapshot
from rayfarm.tileformat import encode_tile
from tests.conftest import REPO
from tests.scheduler.farm_helpers import make_job, npy_writer

# Worker ids as they come: `rayfarm render`'s, a Kubernetes pod's, a plain host's.
RENDER_WORKER = "render-orbit-shot-12-9f3a-48211-0"
POD_WORKER = "rayfarm-worker-7d9f8c6b5-x2k4p-1-ab12"
HOST_WORKER = "farm-node-07-3321-c0de"
LONG_ERROR = ("RuntimeError: clBuildProgram failed: CL_BUILD_PROGRAM_FAILURE: error: use of undeclared identifier "
              "'sample_ring' in render.cl:412; the device's compiler refused the kernel at render.py:220 "
              f"(worker {HOST_WORKER})")


NOW = 47.0  # seconds after the submits that the farm state is looked at


class Clock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


def _blob(tile: dict) -> bytes:
    return encode_tile(np.zeros((tile["h"], tile["w"], 4), np.float32), {"rays": 64})


def _render_tiles(farm, job_id, worker, n):
    """Claim and store ``n`` tiles of the job as ``worker``; the claims they took."""
    claims = []
    for _ in range(n):
        claim = farm.claim_next([job_id], worker)
        assert claim is not None
        per_frame = int(farm.job(job_id)["tiles_per_frame"])
        assert farm.store(claim, _blob(claim.tile), per_frame, 64, 0.5, consumer=worker) == 1
        claims.append(claim)
    return claims


def _farm_state(redis_url, tmp_path, t0):
    """Three jobs (rendering with 6 of 24 tiles done, waiting behind it, incomplete with a
    dead tile and a long error) and three workers (rendering, idle, lost mid-tile)."""
    clock = Clock(t0)
    client = connect(redis_url)
    farm = q.FarmQueue(client, clock=clock)
    shot = submit_job(farm, make_job(tmp_path, name="orbit-shot", frames="1-4", priority=80), max_attempts=1)
    behind = submit_job(farm, make_job(tmp_path, name="turntable-preview", frames="1-2", priority=20))
    broken = submit_job(farm, make_job(tmp_path, name="broken", frames="1"), max_attempts=1)
    sched = Scheduler(client, out_root=tmp_path, clock=clock, write_frame=npy_writer, lease_s=30)
    sched.step()  # all three expanded (queued) at t0
    clock.t = t0 + 5.0  # the first tile of `shot` is claimed 5 s after its submit
    _render_tiles(farm, shot, RENDER_WORKER, 6)  # frame 1 complete
    bad = farm.claim_next([broken], HOST_WORKER)
    farm.dead_letter(bad, LONG_ERROR, 1)
    _render_tiles(farm, broken, HOST_WORKER, 5)
    clock.t = t0 + 17.0  # 6 tiles done in the 12 s since the first claim: 0.5 tiles/s
    sched.step()  # frame 1 of `shot` written; `broken` settles incomplete
    lost = farm.claim_next([shot], POD_WORKER)  # then the pod dies, holding the tile
    farm.heartbeat(POD_WORKER, {"state": "rendering", "current": f"{shot}/{lost.tile_id}", "beat_every_s": 5.0,
                                "tiles_done": 0, "bvh_keys": ["k"]}, ttl_s=300)
    clock.t = t0 + NOW  # the pod missed 6 beats (lost after 3); the others beat now
    farm.heartbeat(RENDER_WORKER, {"state": "rendering", "current": f"{shot}/2:1", "beat_every_s": 5.0,
                                   "tiles_done": 6, "bvh_builds": 1, "bvh_build_seconds": 0.5,
                                   "bvh_keys": ["k"], "bvh_keys_by_tier": {"memory": 1}}, ttl_s=300)
    farm.heartbeat(HOST_WORKER, {"state": "idle", "beat_every_s": 5.0, "tiles_done": 5}, ttl_s=300)
    return farm, clock, (shot, behind, broken)


def test_status_lines_are_short_and_show_priority_elapsed_eta_and_the_lost_worker(redis_url, tmp_path):
    t0 = 1_700_000_000.0
    farm, clock, (shot, behind, broken) = _farm_state(redis_url, tmp_path, t0)
    state = snapshot(farm, farm.job_ids(), now=clock())
    text = format_status(state["jobs"], state["workers"])
    lines = text.splitlines()
    assert all(len(line) < 100 for line in lines), [line for line in lines if len(line) >= 100]

    head = {p: next(line for line in lines if line.startswith(f"  {p} ")) for p in (shot, behind, broken)}
    # `shot`: 6 of 24 tiles in the 42 s since its first claim (t0+5 .. t0+47): 18 left at 6/42 per s
    assert re.search(r"rendering\s+pri\s+80\s+elapsed\s+47s\s+ETA 2m06s$", head[shot]), head[shot]
    assert re.search(r"queued\s+pri\s+20\s+elapsed\s+47s\s+ETA —$", head[behind]), head[behind]  # not started
    assert re.search(r"incomplete\s+pri\s+50\s+elapsed\s+17s\s+ETA —$", head[broken]), head[broken]  # settled at t0+17
    assert f"    frames 1/4 running 1 dead 0  tiles 6/24 queued 17 running 1 dead 0" in lines
    dead_line = next(line for line in lines if line.startswith("    dead tile 1:0: "))
    assert len(dead_line) == 99 and dead_line.endswith("…") and LONG_ERROR.startswith(dead_line[19:-1])

    assert "workers (3, 1 LOST):" in lines
    pod = next(line for line in lines if line.startswith(f"  {POD_WORKER} "))
    assert re.search(r" LOST\s+silent 30s ", pod), pod
    lost = lines[lines.index(pod) + 1]
    assert lost.startswith(f"    was on {shot} tile 2:0:") and "requeued once its lease expires" in lost
    for wid, state_word in ((RENDER_WORKER, "rendering"), (HOST_WORKER, "idle")):
        line = next(line for line in lines if line.startswith(f"  {wid} "))
        assert re.search(rf" {state_word}\s+beat 0\.0s ago ", line) and "LOST" not in line, line

    [p_shot] = [p for p in state["jobs"] if p["job"] == shot]
    assert (p_shot["priority"], p_shot["elapsed_s"], p_shot["eta_s"]) == (80, 47.0, 126.0)
    assert p_shot["tiles_per_s"] == round(6 / 42, 3)
    assert {w["id"]: w["lost"] for w in state["workers"]} == {RENDER_WORKER: False, POD_WORKER: True,
                                                              HOST_WORKER: False}


def rayfarm(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_status_command_watch_count_and_json_keys(redis_url, tmp_path):
    """The real command on the same state, against this machine's clock: every line
    short, the lost worker marked; ``--watch 0.05 --count 2`` draws twice and exits 0;
    ``--json`` keeps every key it had and adds the new ones."""
    _farm_state(redis_url, tmp_path, time.time() - NOW)  # the last heartbeats are now
    once = rayfarm("status", "--redis", redis_url)
    assert once.returncode == 0, once.stderr
    assert all(len(line) < 100 for line in once.stdout.splitlines())
    assert "1 LOST" in once.stdout and "ETA " in once.stdout and "pri  80" in once.stdout

    watch = rayfarm("status", "--redis", redis_url, "--watch", "0.05", "--count", "2")
    assert watch.returncode == 0, watch.stderr
    assert watch.stdout.count("jobs (3):") == 2 and watch.stdout.count("workers (3, 1 LOST):") == 2
    assert "\x1b[" not in watch.stdout  # not a terminal: no screen clearing

    watch_json = rayfarm("status", "--redis", redis_url, "--watch", "0.05", "--count", "2", "--json")
    draws = [json.loads(line) for line in watch_json.stdout.splitlines()]
    assert watch_json.returncode == 0 and len(draws) == 2
    job = draws[-1]["jobs"][0]
    before = {"job", "name", "state", "activity", "frames_total", "frames_done", "frames_queued", "frames_running",
              "frames_dead", "tiles_total", "tiles_done", "queued", "running", "dead", "dead_tiles", "rays",
              "render_seconds", "submitted_at", "bvh", "failure", "warnings", "blocklisted", "frame_errors",
              "quality"}
    assert before <= set(job), before - set(job)
    assert {"priority", "elapsed_s", "eta_s", "tiles_per_s", "started_at", "settled_at"} <= set(job)
    worker = draws[-1]["workers"][0]
    assert {"id", "state", "heartbeat_age_s", "bvh_keys", "tiles_done", "lost"} <= set(worker)

    bad = rayfarm("status", "--redis", redis_url, "--watch", "0")
    assert bad.returncode == 2 and "positive number of seconds" in bad.stderr
