"""The farm's commands as separate processes against one Redis URL: submit, a
``rayfarm scheduler`` process, a worker process, status with heartbeats, cancel, retry."""

import json
import signal
import subprocess
import sys
import time

import numpy as np

from rayfarm import queue as q
from rayfarm.scheduler.service import Scheduler
from tests.conftest import REPO
from tests.scheduler.farm_helpers import (
    StandInRenderer,
    connect,
    job_data,
    npy_writer,
    run_farm,
    standin_reference,
    write_scene,
)


def rayfarm(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def _job_file(tmp_path, name="cli", frames="1-2"):
    """A TOML job file for the tiny scene."""
    write_scene(tmp_path)
    d = job_data(name=name, frames=frames)
    lines = []
    for section, table in d.items():
        lines.append(f"[{section}]")
        for key, value in table.items():
            lines.append(f"{key} = {json.dumps(value)}" if key != "keys" else
                         "keys = [" + ", ".join("{ " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in item.items())
                                                + " }" for item in value) + "]")
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_scheduler_and_worker_processes_finish_a_submitted_job(redis_url, tmp_path):
    out = tmp_path / "frames"
    sub = rayfarm("submit", str(_job_file(tmp_path)), "--redis", redis_url, "--out-root", str(tmp_path))
    assert sub.returncode == 0, sub.stderr
    job_id = sub.stdout.strip()
    sched = subprocess.Popen([sys.executable, "-m", "rayfarm.cli", "scheduler", "--redis", redis_url,
                              "--out-root", str(out), "--lease", "2"], cwd=REPO, stderr=subprocess.PIPE)
    worker = subprocess.Popen([sys.executable, "-m", "tests.scheduler.farm_helpers", redis_url, "--lease", "2"],
                              cwd=REPO, stderr=subprocess.PIPE)
    farm = q.FarmQueue(connect(redis_url))
    try:
        deadline = time.monotonic() + 60
        while farm.state(job_id) != q.DONE and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        for proc in (sched, worker):
            proc.send_signal(signal.SIGTERM)
        assert sched.wait(20) == 0 and worker.wait(20) == 0
    # After the worker's last heartbeat (on exit), so its counters are final.
    status = rayfarm("status", job_id, "--redis", redis_url, "--json")
    assert farm.state(job_id) == q.DONE
    from rayfarm.scheduler.output import read_exr

    meta = farm.job(job_id)
    for f in (1, 2):
        # Written under the scheduler's own --out-root, not the submitter's.
        assert np.array_equal(read_exr(out / "out" / "cli" / f"f_{f:04d}.exr"), standin_reference(meta, f))
    report = json.loads(status.stdout)
    [job] = report["jobs"]
    assert (job["job"], job["state"], job["frames_done"], job["tiles_done"]) == (job_id, "done", 2, 12)
    [w] = report["workers"]
    assert w["tiles_done"] == 12 and 0 <= w["heartbeat_age_s"] < 10 and w["bvh_builds"] == 1
    assert w["state"] == "stopped"


def test_status_cancel_and_retry_by_name(redis_url, tmp_path):
    sub = rayfarm("submit", str(_job_file(tmp_path, name="ctl")), "--redis", redis_url, "--out-root", str(tmp_path))
    job_id = sub.stdout.strip()
    Scheduler(connect(redis_url), out_root=tmp_path).step()
    text = rayfarm("status", "--redis", redis_url)
    assert job_id in text.stdout and "queued 12" in text.stdout
    assert rayfarm("cancel", "ctl", "--redis", redis_url).returncode == 0
    again = rayfarm("cancel", "ctl", "--redis", redis_url)
    assert again.returncode == 1 and "cancelled" in again.stderr
    assert q.FarmQueue(connect(redis_url)).progress(job_id)["queued"] == 0

    sub = rayfarm("submit", str(_job_file(tmp_path, name="poison")), "--redis", redis_url,
                  "--out-root", str(tmp_path), "--max-attempts", "2")
    poison_id = sub.stdout.strip()
    run_farm(redis_url, [poison_id], [StandInRenderer(poison={(1, 0)})], tmp_path, write_frame=npy_writer)
    status = json.loads(rayfarm("status", poison_id, "--redis", redis_url, "--json").stdout)
    [job] = status["jobs"]
    assert job["state"] == "incomplete" and "poisoned tile 1:0" in job["dead_tiles"]["1:0"]
    frames = ("frames_done", "frames_queued", "frames_running", "frames_dead")
    assert tuple(job[k] for k in frames) == (1, 0, 0, 1)  # frame 2 written, frame 1 blocked by its dead tile
    retry = rayfarm("retry", poison_id, "--redis", redis_url)
    assert retry.returncode == 0 and "requeued 1" in retry.stdout
    assert q.FarmQueue(connect(redis_url)).progress(poison_id)["queued"] == 1
    [job] = json.loads(rayfarm("status", poison_id, "--redis", redis_url, "--json").stdout)["jobs"]
    assert tuple(job[k] for k in frames) == (1, 1, 0, 0)


def test_max_attempts_below_one_is_a_usage_error_and_nothing_is_queued(redis_url, tmp_path):
    proc = rayfarm("submit", str(_job_file(tmp_path)), "--redis", redis_url, "--max-attempts", "0")
    assert proc.returncode == 2 and "--max-attempts" in proc.stderr and "Traceback" not in proc.stderr
    assert connect(redis_url).dbsize() == 0


def test_unreachable_redis_is_one_clear_line(tmp_path):
    proc = rayfarm("status", "--redis", "redis://127.0.0.1:1/0")
    assert proc.returncode == 6 and "cannot reach Redis" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_render_lists_every_worker_it_started_even_one_that_never_registered():
    from rayfarm.scheduler.commands import spawned_workers

    records = [{"id": "r-1", "tiles_done": 3, "bvh_builds": 1}, {"id": "other-0", "tiles_done": 9}]
    listed = spawned_workers(records, "r", 2)
    assert [w["id"] for w in listed] == ["r-0", "r-1"]
    assert listed[0] == {"id": "r-0", "tiles_done": 0, "bvh_builds": 0, "registered": False}
    assert listed[1] is records[0]
