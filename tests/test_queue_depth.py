"""The farm-wide queue depth (``rayfarm:queued-tiles``, what KEDA scales workers on)
equals the real number of queued tiles at every step of a job's life, and across a
real farm run sampled atomically while workers claim and store.

"Real" is counted here from the streams themselves: entries of each job's tiles stream
not delivered to any consumer (XLEN less the group's pending count; the farm deletes
what it acknowledges)."""

import threading

import numpy as np
import redis

from rayfarm import queue as q
from rayfarm.redisconn import connect
from rayfarm.tileformat import encode_tile


def _streams(r) -> list:
    return [k.decode() for k in r.scan_iter(match=f"{q.PREFIX}:job:*:tiles", count=1000)]


def real_queued(r) -> int:
    """Undelivered entries over every tiles stream that has the workers group."""
    total = 0
    for stream in _streams(r):
        try:
            pending = r.xpending(stream, q.WORKERS_GROUP)["pending"]
        except redis.ResponseError:  # no group: nothing a worker could take
            continue
        total += r.xlen(stream) - pending
    return total


def signal(r) -> int:
    """What KEDA's `redis` scaler reads: LLEN of the list."""
    return r.llen("rayfarm:queued-tiles")


def _job(farm, tiles, frame=1, max_attempts=3):
    job_id = farm.submit({"name": "depth", "priority": 50, "max_attempts": max_attempts})
    [(entry, jid)] = farm.take_submitted("s0")
    payloads = [{"frame": frame, "index": i, "x0": 4 * i, "y0": 0, "w": 4, "h": 4} for i in range(tiles)]
    assert farm.expand(jid, entry, payloads, {"tiles_per_frame": tiles}, batch=3)  # several batches
    return job_id


def _blob():
    return encode_tile(np.zeros((4, 4, 4), np.float32), {"rays": 1})


def test_the_key_name_is_the_one_the_manifests_give_keda():
    assert q.queued_tiles_key() == "rayfarm:queued-tiles"


def test_queue_depth_follows_a_job_through_its_life(redis_url):
    r = connect(redis_url)
    farm = q.FarmQueue(r)

    def check(expected):
        assert signal(r) == real_queued(r) == expected, (signal(r), real_queued(r), expected)
        assert farm.queued_tiles() == expected

    job = _job(farm, 8)
    check(8)
    a, b, c = (farm.claim(job, "w") for _ in range(3))
    check(5)
    farm.requeue(a, error="boom")  # a failed tile goes back to the queue
    check(6)
    assert farm.store(b, _blob(), 8, 1, 0.1, consumer="w") == 1  # a stored tile was not queued any more
    check(6)
    farm.dead_letter(c, "poison", 3)  # a dead tile leaves no queued copy
    check(6)
    d = farm.claim(job, "dies")  # its worker dies: the lease expires, a scheduler requeues it
    check(5)
    assert farm.reclaim_expired(job, lease_s=0.0, max_attempts=3) == (1, 0)
    check(6)
    assert d is not None
    other = _job(farm, 4, frame=2)
    check(10)
    assert farm.cancel(other)  # its queued tiles are dropped with its stream
    check(6)
    assert farm.retry(job) == 1  # the dead tile is queued again
    check(7)
    for left in range(6, -1, -1):  # each claim takes one queued tile, the store none
        claim = farm.claim(job, "w")
        check(left)
        assert farm.store(claim, _blob(), 8, 1, 0.1, consumer="w") == 1
        check(left)
    assert farm.claim(job, "w") is None
    check(0)

    failing = _job(farm, 5, frame=3)
    check(5)
    assert farm.fail_job(failing, "bad scene")
    check(0)


def test_a_done_job_leaves_no_queued_copies(redis_url):
    """A lease that expired on a tile still rendering queues a copy; when the original
    is stored and the job is done, nobody will take the copy: it must leave the count."""
    r = connect(redis_url)
    farm = q.FarmQueue(r)
    job = _job(farm, 2)
    slow, fast = farm.claim(job, "slow"), farm.claim(job, "fast")
    assert farm.reclaim_expired(job, lease_s=0.0, max_attempts=3) == (2, 0)  # both copied back
    assert signal(r) == real_queued(r) == 2
    assert farm.store(slow, _blob(), 2, 1, 0.1) == 1 and farm.store(fast, _blob(), 2, 1, 0.1) == 1
    assert signal(r) == real_queued(r) == 2  # the copies are still queued...
    assert farm.settle(job, q.DONE)
    assert signal(r) == real_queued(r) == 0  # ...until the job is done


def test_recount_repairs_a_signal_that_a_client_bypassed(redis_url):
    """A client from before the list existed takes tiles with a bare XREADGROUP (and a
    Redis restored from an old snapshot has no list at all): the recount puts the list
    back to the streams' count."""
    r = connect(redis_url)
    farm = q.FarmQueue(r)
    job = _job(farm, 6)
    r.xreadgroup(q.WORKERS_GROUP, "old-client", {q.tiles_stream(job): ">"}, count=2)
    assert (signal(r), real_queued(r)) == (6, 4)
    assert farm.recount_queued() == (6, 4)
    assert signal(r) == real_queued(r) == 4
    r.delete(q.queued_tiles_key())
    assert farm.recount_queued() == (0, 4) and signal(r) == 4


def test_queue_depth_equals_the_streams_throughout_a_real_farm_run(redis_url, tmp_path):
    """Two workers and a scheduler finish two jobs while a thread samples the list and
    every stream in one MULTI (an atomic snapshot): every sample agrees."""
    from rayfarm.scheduler.submit import submit_job
    from tests.scheduler.farm_helpers import StandInRenderer, make_job, run_farm

    r = connect(redis_url)
    farm = q.FarmQueue(r)
    jobs = [submit_job(farm, make_job(tmp_path, name=f"d{i}", frames="1-3")) for i in range(2)]
    streams = [q.tiles_stream(j) for j in jobs]
    samples, stop = [], threading.Event()

    def sample():
        client = connect(redis_url)
        while not stop.is_set():
            pipe = client.pipeline(transaction=True)
            pipe.llen(q.queued_tiles_key())
            for stream in streams:
                pipe.xlen(stream)
                pipe.xpending(stream, q.WORKERS_GROUP)
            reply = pipe.execute(raise_on_error=False)
            real = 0
            for length, pending in zip(reply[1::2], reply[2::2]):
                if not isinstance(pending, Exception):  # not expanded yet, or dropped
                    real += length - pending["pending"]
            samples.append((reply[0], real))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        run_farm(redis_url, jobs, [StandInRenderer(delay_s=0.01), StandInRenderer(delay_s=0.01)], tmp_path)
    finally:
        stop.set()
        sampler.join(10)
    assert all(farm.state(j) == q.DONE for j in jobs)
    assert len({real for _, real in samples}) > 5, "the sampler saw too little of the run"
    assert max(real for _, real in samples) > 0
    assert [s for s in samples if s[0] != s[1]] == []
    assert signal(r) == 0
