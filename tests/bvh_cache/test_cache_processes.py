"""One build per key across processes, on a real Redis: four workers, and a dead builder.

Each worker is a separate Python process (``tests/bvh_cache/cache_worker.py``) with
its own cache directory, as on separate machines; they share only Redis.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import redis

from rayfarm import queue
from rayfarm.bvh_cache.cache import bvh_key
from tests.bvh_cache.cache_worker import random_mesh
from tests.conftest import REPO

TIMEOUT_S = 120
# These tests run for seconds. On a machine Redis shared by several developers'
# concurrent test runs, the conftest DB (15) is flushed by the others mid-test, which
# wipes locks and entries; a DB of our own keeps the result about this code.
PRIVATE_DB = 13


@pytest.fixture
def farm_url(redis_url):
    """``redis_url``, moved to a private DB when it is the machine's redis-server."""
    if not redis_url.startswith("redis://"):
        yield redis_url
        return
    url = redis_url.rsplit("/", 1)[0] + f"/{PRIVATE_DB}"
    client = redis.Redis.from_url(url)
    client.flushdb()
    yield url
    client.flushdb()
    client.close()


def start_worker(redis_url, cache_dir, *extra):
    cmd = [sys.executable, "-m", "tests.bvh_cache.cache_worker", "--redis", redis_url, "--cache-dir", str(cache_dir),
           *map(str, extra)]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def result(proc):
    out, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_four_workers_on_a_new_scene_build_once(farm_url, tmp_path):
    """The build takes 1.5 s; all four start together; exactly one builds, three wait."""
    procs = [start_worker(farm_url, tmp_path / f"w{i}", "--build-sleep", 1.5, "--estimate", 5.0, "--seed", 21)
             for i in range(4)]
    results = [result(p) for p in procs]
    assert sum(r["counters"]["builds"] for r in results) == 1
    tiers = sorted(r["tier"] for r in results)
    # the others waited on the lock, or (started after the result landed) found it in Redis
    assert tiers.count("built") == 1 and set(tiers) - {"built"} <= {"waited", "redis"}
    assert "waited" in tiers  # with a 1.5 s build, somebody really waited
    assert len({r["digest"] for r in results}) == 1


def _wait_for(predicate, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_a_killed_builder_does_not_block_the_others_past_the_ttl(farm_url, tmp_path):
    """SIGKILL the lock holder mid-build; the waiters take over once its TTL runs out.

    The waiters never build on their own (wait factor 1e9), so finishing at all proves
    the dead holder's lock expired; the holder's build would have taken an hour.
    """
    ttl = 3.0
    client = redis.Redis.from_url(farm_url)
    key = bvh_key(random_mesh(300, 5), "median", {})
    lock = queue.bvh_lock_key(key)
    holder = start_worker(farm_url, tmp_path / "dead", "--build-sleep", 3600, "--ttl", ttl, "--seed", 5)
    try:
        assert _wait_for(lambda: client.exists(lock)), "the holder never took the lock"
        waiters = [start_worker(farm_url, tmp_path / f"w{i}", "--ttl", ttl, "--wait-factor", 1e9, "--seed", 5)
                   for i in range(2)]
        time.sleep(1.0)  # let the waiters find the lock held
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait(timeout=TIMEOUT_S)
        results = [result(p) for p in waiters]
    finally:
        if holder.poll() is None:
            holder.kill()
        client.close()
    assert sum(r["counters"]["builds"] for r in results) == 1, results
    assert {r["tier"] for r in results} <= {"built", "waited"}
    assert all(r["wait_seconds"] > 0 for r in results)  # both really waited on the dead lock
    # generous: TTL plus start-up on a loaded 2-core machine, far below the holder's hour
    assert max(r["wait_seconds"] for r in results) < ttl + 30
    assert len({r["digest"] for r in results}) == 1
