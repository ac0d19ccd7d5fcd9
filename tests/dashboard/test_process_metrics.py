"""``--metrics-port`` on ``rayfarm worker`` and ``rayfarm scheduler`` (rayfarm.procmetrics):
their histograms count every tile rendered and frame written of a real job, and their
sums agree with the seconds the job recorded in Redis."""

import os
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from rayfarm import queue as q
from rayfarm.redisconn import connect
from tests.conftest import REPO
from tests.dashboard.helpers import TILES_PER_FRAME, submit_job

DEADLINE_S = 120.0

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(condition, what: str, procs=()):
    """Poll ``condition()`` until true, failing after DEADLINE_S or if a process exited."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        assert all(p.poll() is None for p in procs), f"a process exited while waiting for {what}"
        value = condition()
        if value:
            return value
        time.sleep(0.05)  # between two polls of the condition, not a wait for an outcome
    pytest.fail(f"no {what} within {DEADLINE_S}s")


def _scrape(port: int):
    """{sample name: value} from a process's /metrics, or None while it does not answer."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=1) as r:
            text = r.read().decode()
    except OSError:
        return None
    return {s.name: s.value for f in text_string_to_metric_families(text) for s in f.samples if not s.labels
            or set(s.labels) == {"le"} and s.labels["le"] == "+Inf"}


def test_worker_and_scheduler_histograms_count_a_real_job(redis_url, tmp_path):
    env = dict(os.environ, RAYFARM_REDIS=redis_url, POCL_MAX_PTHREAD_COUNT="2", POCL_CPU_MAX_CU_COUNT="2")
    wport, sport = _free_port(), _free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, env=env,
                              stdout=open(tmp_path / f"{name}.log", "wb"), stderr=subprocess.STDOUT)
             for name, args in (
                 ("worker", ["worker", "--metrics-port", str(wport), "--cache-dir", str(tmp_path)]),
                 ("scheduler", ["scheduler", "--metrics-port", str(sport), "--out-root", str(tmp_path)]))]
    try:
        job_id = submit_job(redis_url, tmp_path, "timed")
        farm = q.FarmQueue(connect(redis_url))
        _until(lambda: farm.state(job_id) == q.DONE, "job done", procs)
        worker = _until(lambda: _scrape(wport), "worker metrics", procs)
        sched = _until(lambda: _scrape(sport), "scheduler metrics", procs)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=60)
    p = farm.progress(job_id)
    assert worker["rayfarm_tile_render_seconds_count"] == p["tiles_done"] == 2 * TILES_PER_FRAME
    assert worker["rayfarm_tile_render_seconds_bucket"] == p["tiles_done"]  # le="+Inf"
    assert worker["rayfarm_tile_render_seconds_sum"] == pytest.approx(p["render_seconds"], rel=1e-6, abs=1e-6)
    assert sched["rayfarm_frame_assembly_seconds_count"] == 2
    assert 0 < sched["rayfarm_frame_assembly_seconds_sum"] == pytest.approx(p["assemble_seconds"], rel=1e-3, abs=1e-4)
    # each process times only its own work
    assert worker["rayfarm_frame_assembly_seconds_count"] == 0 and sched["rayfarm_tile_render_seconds_count"] == 0
