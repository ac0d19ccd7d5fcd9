"""The claim path that stays fast as jobs pile up (``CLAIM_TILE`` and the drained set),
against a real Redis: the order given is kept, jobs not queued are skipped, a job found
with every tile leased is skipped until tiles are queued in it again, and concurrent
claimers never take one entry twice. No timing assertions."""

import threading
import time

import numpy as np

from rayfarm import queue as q
from rayfarm.redisconn import connect
from rayfarm.tileformat import encode_tile

BLOB = encode_tile(np.zeros((4, 4, 4), np.float32), {"rays": 0})


def _job(farm, tiles: int, priority: int = 50, max_attempts: int = 3) -> str:
    """A queued job of ``tiles`` tiles in one frame, expanded by hand."""
    job_id = farm.submit({"name": "scale", "priority": priority, "max_attempts": max_attempts})
    [(entry, _)] = [e for e in farm.take_submitted("s0") if e[1] == job_id]
    payloads = [{"frame": 1, "index": i, "x0": 4 * i, "y0": 0, "w": 4, "h": 4} for i in range(tiles)]
    assert farm.expand(job_id, entry, payloads, {"tiles_per_frame": tiles})
    return job_id


def _drained(farm, job_id: str) -> bool:
    """Whether claims skip ``job_id`` as having every tile leased."""
    return bool(farm.r.sismember(q.drained_streams_key(), q.tiles_stream(job_id)))


def test_claims_keep_the_given_order_and_skip_jobs_with_every_tile_leased(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    high, mid, low = _job(farm, 1, priority=90), _job(farm, 2, priority=50), _job(farm, 2, priority=10)
    order = [high, mid, low]
    assert farm.claim_next(order, "a").job_id == high
    assert farm.claim_next(order, "a").job_id == mid  # high has every tile leased: found so, skipped
    assert _drained(farm, high) and not _drained(farm, mid)
    assert farm.claim_next(order, "b").job_id == mid
    assert farm.claim_next(order, "b").job_id == low
    assert farm.claim_next([low, mid], "b").job_id == low  # the order given, whatever the priority
    assert farm.claim_next(order, "b") is None
    assert all(_drained(farm, j) for j in order)


def test_a_claim_counts_the_start_in_the_jobs_own_attempts_hash(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    job_id = _job(farm, 1)
    claim = farm.claim_next(["no-such-job", job_id], "w")  # keys derived in Lua, as keys.py builds them
    assert claim.job_id == job_id and claim.attempts == 1
    assert int(farm.r.hget(q.attempts_key(job_id), claim.tile_id)) == 1


def test_jobs_not_queued_are_skipped_and_never_marked_drained(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    cancelled, queued = _job(farm, 2), _job(farm, 1)
    # A cancel moves the state first, then deletes the stream: a claim in between must skip it.
    assert farm.transition(cancelled, q.CANCELLED)
    assert farm.claim_next([cancelled, queued], "w").job_id == queued
    assert not _drained(farm, cancelled)  # skipped for its state, not for its stream
    assert farm.claim_next([cancelled, queued], "w") is None
    assert farm.transition(cancelled, q.QUEUED)  # (a resume) its tiles are taken at once
    assert farm.claim_next([cancelled, queued], "w").job_id == cancelled


def test_a_drained_job_is_taken_at_once_when_it_leaves_the_drained_set(redis_url):
    # What every path that queues tiles does in its transaction (SREM the stream).
    farm = q.FarmQueue(connect(redis_url))
    first, second = _job(farm, 1), _job(farm, 3)
    taken = farm.claim_next([first, second], "a")
    assert farm.claim_next([first, second], "a").job_id == second and _drained(farm, first)
    farm.requeue(taken)
    farm.r.srem(q.drained_streams_key(), q.tiles_stream(first))
    again = farm.claim_next([first, second], "b")
    assert (again.job_id, again.tile_id, again.attempts) == (first, taken.tile_id, 2)


def test_a_drained_job_is_picked_up_again_when_its_tiles_are_requeued_reclaimed_or_retried(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    job_id = _job(farm, 1, max_attempts=3)
    claim = farm.claim_next([job_id], "w")
    assert farm.claim_next([job_id], "w") is None and _drained(farm, job_id)

    farm.requeue(claim, error="RuntimeError: boom")  # a failed tile
    claim = farm.claim_next([job_id], "w")
    assert claim is not None and claim.attempts == 2
    assert farm.claim_next([job_id], "w") is None and _drained(farm, job_id)

    time.sleep(0.06)  # the worker died holding it: its lease expires and a scheduler requeues it
    assert farm.reclaim_expired(job_id, 0.05, max_attempts=3) == (1, 0)
    claim = farm.claim_next([job_id], "w")
    assert claim is not None and claim.attempts == 3
    assert farm.claim_next([job_id], "w") is None and _drained(farm, job_id)

    farm.dead_letter(claim, "RuntimeError: boom", claim.attempts)
    assert farm.retry(job_id) == 1  # dead tiles queued again
    claim = farm.claim_next([job_id], "w")
    assert claim is not None and claim.attempts == 1


def test_a_new_job_behind_drained_ones_is_taken(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    held = [_job(farm, 2, priority=90) for _ in range(5)]
    for job_id in held:
        farm.r.xreadgroup(q.WORKERS_GROUP, "elsewhere", {q.tiles_stream(job_id): ">"}, count=2)
    assert farm.claim_next(held, "w") is None and all(_drained(farm, j) for j in held)
    fresh = _job(farm, 1, priority=10)  # expanded after the others were found drained
    assert farm.claim_next([*held, fresh], "w").job_id == fresh


def test_more_jobs_than_one_call_takes(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    job_id = _job(farm, 1)
    ids = [f"gone-{i}" for i in range(2500)] + [job_id]  # past the script's chunk of 1000 keys
    assert farm.claim_next(ids, "w").job_id == job_id
    assert farm.claim_next(ids, "w") is None


def test_the_claim_made_with_a_store_skips_drained_jobs(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    done, held, live = _job(farm, 1), _job(farm, 1), _job(farm, 1)
    farm.r.xreadgroup(q.WORKERS_GROUP, "elsewhere", {q.tiles_stream(held): ">"}, count=1)
    claim = farm.claim_next([done, held, live], "w")
    assert claim.job_id == done
    code, nxt = farm.store(claim, BLOB, 1, 0, 0.0, then_claim=[done, held, live], consumer="w")
    assert code == 1 and nxt.job_id == live
    assert _drained(farm, done) and _drained(farm, held)


def test_concurrent_claimers_never_take_an_entry_twice(redis_url):
    farm = q.FarmQueue(connect(redis_url))
    held = [_job(farm, 3, priority=90) for _ in range(4)]
    for job_id in held:
        farm.r.xreadgroup(q.WORKERS_GROUP, "elsewhere", {q.tiles_stream(job_id): ">"}, count=3)
    live = [_job(farm, 60, priority=p) for p in (70, 50, 50, 30)]
    order = held + live
    total = 60 * len(live)
    lock = threading.Lock()
    claims, stored, requeued, codes = [], set(), [], []

    def claimer(name: str) -> None:
        mine = q.FarmQueue(connect(redis_url))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with lock:
                if len(stored) == total:
                    return
            claim = mine.claim_next(order, name)
            if claim is None:
                time.sleep(0.002)
                continue
            with lock:
                claims.append(claim)
                fail = len(claims) % 17 == 0  # now and then a tile fails and goes back
                if fail:
                    requeued.append(claim)
            if fail:
                mine.requeue(claim, error="RuntimeError: flaky")
                continue
            code = mine.store(claim, BLOB, 60, 0, 0.0)
            with lock:
                codes.append(code)
                stored.add((claim.job_id, claim.tile_id))

    threads = [threading.Thread(target=claimer, args=(f"w{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    entries = [(c.job_id, c.entry_id) for c in claims]
    assert len(entries) == len(set(entries))  # no entry leased twice
    assert len(stored) == total and len(claims) == total + len(requeued)
    assert codes == [1] * total  # each tile stored once: none was rendered twice
    assert all(c.job_id in live for c in claims)  # the held jobs' leased tiles were never handed out
    for job_id in live:
        assert farm.r.xlen(q.tiles_stream(job_id)) == 0  # every entry stored (acknowledged, deleted)
        assert farm.progress(job_id)["tiles_done"] == 60
