"""Status and CLI faults from issue 9's trial: each failed on the code before."""

import socket
import subprocess
import sys
import threading

import pytest

from rayfarm import queue as q
from rayfarm.errors import QueueError
from rayfarm.redisconn import connect
from rayfarm.scheduler.commands import spawn_workers, stop_workers
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from rayfarm.status import job_summary
from tests.scheduler.farm_helpers import make_job


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def test_a_worker_that_stopped_beating_shows_lost(redis_url):
    """A kill -9ed worker used to show 'rendering' until its key expired."""
    clock = Clock()
    farm = q.FarmQueue(connect(redis_url), clock=clock)
    farm.heartbeat("w-dead", {"state": "rendering", "beat_every_s": 1.0}, ttl_s=300)
    farm.heartbeat("w-live", {"state": "rendering", "beat_every_s": 1.0}, ttl_s=300)
    clock.t += 2.5
    farm.heartbeat("w-live", {"state": "rendering", "beat_every_s": 1.0}, ttl_s=300)
    clock.t += 1.0  # w-dead is 3.5 beats late, w-live 1
    states = {w["id"]: w["state"] for w in farm.workers()}
    assert states == {"w-dead": "lost", "w-live": "rendering"}
    assert [w["id"] for w in farm.live_workers()] == ["w-live"]


def test_a_job_with_leased_tiles_shows_rendering(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"))
    Scheduler(connect(redis_url), out_root=tmp_path).step()
    assert job_summary(farm, job_id)["activity"] == q.QUEUED
    claim = farm.claim_next([job_id], "w")
    assert claim is not None
    assert job_summary(farm, job_id)["activity"] == "rendering"


def test_status_into_a_closed_pipe_ends_quietly(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    for i in range(40):  # enough output to overrun the pipe once the reader is gone
        submit_job(farm, make_job(tmp_path, name=f"j{i}", frames="1"))
    status = subprocess.Popen([sys.executable, "-m", "rayfarm.cli", "status", "--redis", redis_url],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    status.stdout.readline()
    status.stdout.close()  # `| head -1`
    err = status.stderr.read().decode()
    assert status.wait(60) == 0 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_a_url_that_is_not_redis_is_a_clear_error():
    """Something listening that is not Redis (a web server on the port, say)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)
    port = server.getsockname()[1]

    def answer():
        for _ in range(4):
            try:
                conn, _ = server.accept()
            except OSError:
                return
            conn.recv(1024)
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")
            conn.close()

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        with pytest.raises(QueueError, match="did not answer like a Redis server"):
            connect(f"redis://127.0.0.1:{port}/0")
    finally:
        server.close()


def test_render_gives_workers_the_redis_url_in_the_environment_not_argv(tmp_path, monkeypatch):
    """argv is visible to every user in `ps`; the URL may hold a password."""
    from rayfarm.scheduler import commands

    started = []

    class Recorder:
        def __init__(self, cmd, env=None, **kw):
            started.append((cmd, env))

        def poll(self):
            return 0

        def wait(self, timeout=None):
            return 0

    monkeypatch.setattr(commands.subprocess, "Popen", Recorder)
    url = "redis://:s3cret@127.0.0.1:6379/0"
    stop_workers(spawn_workers(url, 2, tmp_path))
    assert len(started) == 2
    for cmd, env in started:
        assert not any("s3cret" in str(a) for a in cmd) and env["RAYFARM_REDIS"] == url


def test_status_shows_the_achieved_error_of_frames_written_to_a_target(redis_url, tmp_path):
    """The frames' records (as mark_written stores them) summarised in the read model
    and printed by `status`: mean RMS and mean error, the worst p95, rays per frame."""
    from rayfarm.queue.codec import encode
    from rayfarm.queue.keys import frame_quality_key
    from rayfarm.status import format_status

    client = connect(redis_url)
    farm = q.FarmQueue(client)
    job_id = submit_job(farm, make_job(tmp_path, frames="1-2"))
    assert job_summary(farm, job_id)["quality"] is None
    client.hset(frame_quality_key(job_id), mapping={
        1: encode({"error_rms": 0.01, "error_mean": 0.008, "error_p95": 0.02, "rays": 1000}),
        2: encode({"error_rms": 0.02, "error_mean": 0.012, "error_p95": 0.03, "rays": 3001}),
    })
    p = job_summary(farm, job_id)
    assert p["quality"] == {"frames": 2, "error_rms": 0.015, "error_mean": 0.01, "error_p95": 0.03,
                            "rays_per_frame": 2000}
    text = format_status([p], [])
    assert "error estimate over 2 frame(s): rms 0.0150 mean 0.0100 p95 0.0300, 2,000 rays per frame" in text
