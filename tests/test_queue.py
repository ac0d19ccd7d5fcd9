"""The Redis protocol in rayfarm.queue, against a real Redis: leases, idempotent
stores, dead letters, verified blobs, the job state machine, connections by URL."""

import time

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.errors import CacheIntegrityError, QueueError
from rayfarm.redisconn import connect, redact
from rayfarm.tileformat import MAGIC, decode_tile, encode_tile


def _client(url):
    return connect(url)


def _queued_job(farm, tiles=2, frame=1, max_attempts=3):
    """A job expanded by hand into ``tiles`` tiles of one frame."""
    job_id = farm.submit({"name": "unit", "priority": 50, "max_attempts": max_attempts})
    [(entry, jid)] = farm.take_submitted("s0")
    payloads = [{"frame": frame, "index": i, "x0": 4 * i, "y0": 0, "w": 4, "h": 4} for i in range(tiles)]
    assert farm.expand(jid, entry, payloads, {"tiles_per_frame": tiles})
    return job_id


def _blob(value):
    return encode_tile(np.full((4, 4, 4), value, dtype=np.float32), {"rays": 16})


def test_every_job_key_is_distinct_and_prefixed():
    keys = [q.job_key("j"), q.tiles_stream("j"), q.attempts_key("j"), q.errors_key("j"), q.dead_key("j"),
            q.stores_key("j"), q.renders_key("j"), q.tile_result_key("j", "1:0"), q.frame_tiles_key("j", 1),
            q.frame_claim_key("j", 1), q.written_key("j"), q.outputs_key("j"), q.job_bvh_key("j")]
    assert len(set(keys)) == len(keys)
    assert all(k.startswith(q.PREFIX + ":") for k in keys)


def test_tile_blob_round_trips_exactly_and_detects_damage():
    rgba = np.random.default_rng(1).random((5, 7, 4), dtype=np.float32)
    blob = encode_tile(rgba, {"rays": 3})
    back, header = decode_tile(blob)
    assert np.array_equal(back, rgba) and header["stats"]["rays"] == 3
    damaged = bytearray(blob)
    damaged[-3] ^= 0xFF
    with pytest.raises(CacheIntegrityError):
        decode_tile(bytes(damaged))
    with pytest.raises(CacheIntegrityError):
        decode_tile(blob[:-10])
    with pytest.raises(CacheIntegrityError):
        decode_tile(b"XXXX" + blob[4:])
    assert blob.startswith(MAGIC)


def test_a_tile_stored_twice_is_stored_once_and_its_frame_announced_once(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    job_id = _queued_job(farm, tiles=2)
    first = farm.claim(job_id, "a")
    farm.requeue(first)  # as if its lease expired: a second copy goes to the end
    other = farm.claim(job_id, "b")
    second = farm.claim(job_id, "b")
    assert second.tile_id == first.tile_id
    assert farm.store(first, _blob(1.0), 2, 16, 0.1) == 1
    assert farm.store(second, _blob(2.0), 2, 16, 0.1) == 3  # duplicate: refused
    assert farm.store(other, _blob(3.0), 2, 16, 0.1) == 1
    r = farm.r
    assert {k.decode(): int(v) for k, v in r.hgetall(q.stores_key(job_id)).items()} == {"1:0": 1, "1:1": 1}
    assert int(r.hget(q.renders_key(job_id), "1:0")) == 2
    ready = farm.take_ready_frames("s0")
    assert [(f.job_id, f.frame) for f in ready] == [(job_id, 1)]
    pixels, _ = decode_tile(farm.tile_results(job_id, ["1:0"])[0])
    assert pixels[0, 0, 0] == 1.0  # the first result won
    assert farm.progress(job_id)["tiles_done"] == 2
    assert r.xlen(q.tiles_stream(job_id)) == 0  # acknowledged entries are deleted


def test_results_for_a_written_frame_are_refused_and_deleted(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    job_id = _queued_job(farm, tiles=1)
    claim = farm.claim(job_id, "a")
    farm.requeue(claim)
    late = farm.claim(job_id, "b")
    assert farm.store(claim, _blob(1.0), 1, 1, 0.0) == 1
    [ready] = farm.take_ready_frames("s0")
    assert farm.claim_frame(job_id, 1, "s0")
    assert not farm.claim_frame(job_id, 1, "s1")  # held by s0
    assert farm.mark_written(ready, ["1:0"], ["/x.exr"], 0.1)
    assert not farm.r.exists(q.tile_result_key(job_id, "1:0"))
    assert farm.store(late, _blob(2.0), 1, 1, 0.0) == 2
    assert not farm.r.exists(q.tile_result_key(job_id, "1:0"))
    assert not farm.claim_frame(job_id, 1, "s1")  # written: nobody claims it again
    assert farm.outputs(job_id) == {1: ["/x.exr"]}


def test_expired_lease_is_requeued_and_a_heartbeat_keeps_it(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    job_id = _queued_job(farm, tiles=2)
    dead_worker = farm.claim(job_id, "dead")
    live_worker = farm.claim(job_id, "live")
    lease = 1.0
    for _ in range(5):  # the live worker beats every lease/4; the dead one never does
        time.sleep(lease / 4 + 0.01)
        assert farm.extend(live_worker, "live")
    assert farm.reclaim_expired(job_id, lease, max_attempts=3) == (1, 0)
    again = farm.claim(job_id, "other")
    assert again.tile_id == dead_worker.tile_id
    assert farm.claim(job_id, "other") is None  # the live worker's tile was not duplicated
    assert "lease expired" in farm.last_error(again)


def test_leased_frames_are_the_frames_of_tiles_in_workers_hands(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    job_id = _queued_job(farm, tiles=2, frame=7)
    assert farm.leased_frames(job_id) == [] and farm.leased_frames("no-such-job") == []
    claim = farm.claim(job_id, "w")
    assert farm.leased_frames(job_id) == [7]
    farm.requeue(claim)
    assert farm.leased_frames(job_id) == []


def test_a_tile_past_its_attempts_is_dead_lettered_with_its_error(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    job_id = _queued_job(farm, tiles=1, max_attempts=2)
    for n in (1, 2):
        claim = farm.claim(job_id, "w")
        assert claim.attempts == n
        if n == 1:
            farm.requeue(claim, error="RuntimeError: boom")
    time.sleep(0.12)
    assert farm.reclaim_expired(job_id, 0.1, max_attempts=2) == (0, 1)
    dead = farm.dead_tiles(job_id)
    assert dead["1:0"]["error"] == "RuntimeError: boom" and dead["1:0"]["attempts"] == 2
    assert farm.progress(job_id)["dead"] == 1
    assert farm.retry(job_id) == 1
    assert farm.dead_tiles(job_id) == {}
    assert farm.claim(job_id, "w").attempts == 1  # attempts start over


def test_scene_blob_is_stored_once_and_verified(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    digest = farm.put_scene(b"scene bytes")
    assert farm.put_scene(b"scene bytes") == digest
    assert farm.get_scene(digest) == b"scene bytes"
    farm.r.hset(q.scene_key(digest), "c0", b"scene bytez")
    with pytest.raises(CacheIntegrityError, match="corrupt"):
        farm.get_scene(digest)
    assert farm.put_scene(b"scene bytes") == digest  # a resubmit repairs it
    assert farm.get_scene(digest) == b"scene bytes"
    with pytest.raises(QueueError, match="not in Redis"):
        farm.get_scene("0" * 64)


def test_state_machine_refuses_moves_it_does_not_allow(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    job_id = farm.submit({"name": "sm", "priority": 1})
    assert not farm.transition(job_id, q.DONE)  # submitted -> done is not a move
    assert farm.transition(job_id, q.QUEUED)
    assert farm.settle(job_id, q.DONE)
    assert not farm.transition(job_id, q.QUEUED)
    assert not farm.cancel(job_id)  # done jobs cannot be cancelled
    assert farm.state(job_id) == q.DONE


def test_urls_are_checked_and_passwords_redacted():
    with pytest.raises(QueueError, match="must start with"):
        connect("http://localhost:6379")
    with pytest.raises(QueueError, match="cannot reach"):
        connect("redis://127.0.0.1:1/0")
    assert redact("rediss://alice:s3cret@host:6380/0") == "rediss://alice:***@host:6380/0"


def test_user_and_password_in_the_url(redis_url):
    if not redis_url.startswith("unix://"):
        pytest.skip("creates an ACL user: only on the embedded server")
    admin = _client(redis_url)
    admin.acl_setuser("rayfarm-test", enabled=True, passwords=["+s3cret"], keys=["*"], commands=["+@all"])
    try:
        path = redis_url[len("unix://"):]
        assert connect(f"unix://rayfarm-test:s3cret@{path}").ping()
        with pytest.raises(QueueError, match="refused the credentials|cannot reach"):
            connect(f"unix://rayfarm-test:wrong@{path}")
    finally:
        admin.acl_deluser("rayfarm-test")


def test_claims_follow_the_given_job_order_and_skip_cancelled_jobs(redis_url):
    farm = q.FarmQueue(_client(redis_url))
    a, b = _queued_job(farm, tiles=1), _queued_job(farm, tiles=1)
    assert farm.claim_next(["nope", b, a], "w").job_id == b
    assert farm.cancel(a)
    assert farm.claim_next([a, b], "w") is None  # b is empty, a cancelled

