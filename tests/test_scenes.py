"""Scene blobs in Redis (rayfarm.queue.scenes), against a real Redis: chunks, manifests,
verification chunk by chunk, repair on resubmit, all-or-nothing puts, room, gc."""

import json
import os
import subprocess
import sys

import pytest
import redis

from rayfarm import queue as q
from rayfarm.errors import CacheIntegrityError, QueueError, SceneError
from rayfarm.queue import retention
from rayfarm.queue.scenes import manifest_for
from rayfarm.redisconn import connect
from rayfarm.scheduler.submit import submit_job
from tests.scheduler.farm_helpers import make_job
from tests.test_retention import Clock

CHUNK = 1000  # small chunks: a few KiB of scene cut in many pieces
DATA = os.urandom(7 * CHUNK + 123)  # 8 chunks, the last one short


def _farm(url, clock=None):
    farm = q.FarmQueue(connect(url), clock=clock) if clock else q.FarmQueue(connect(url))
    farm.scene_chunk_bytes = CHUNK
    return farm


def _flip(farm, digest, field="c3"):
    """Flip one byte of one stored chunk."""
    chunk = bytearray(farm.r.hget(q.scene_key(digest), field))
    chunk[len(chunk) // 2] ^= 0x40
    farm.r.hset(q.scene_key(digest), field, bytes(chunk))


def _scene_keys(farm) -> set:
    return {k.decode() for k in farm.r.scan_iter(match=f"{q.PREFIX}:scene:*")}


def _hset_calls(farm) -> int:
    return int(farm.r.info("commandstats").get("cmdstat_hset", {}).get("calls", 0))


def test_a_scene_is_one_hash_of_chunks_and_a_manifest_named_by_its_sha256(redis_url):
    import hashlib

    farm = _farm(redis_url)
    digest = farm.put_scene(DATA, triangles=42)
    assert digest == hashlib.sha256(DATA).hexdigest()
    stored = farm.r.hgetall(q.scene_key(digest))
    assert sorted(stored) == sorted([b"meta"] + [f"c{i}".encode() for i in range(8)])
    assert b"".join(stored[f"c{i}".encode()] for i in range(8)) == DATA
    meta = json.loads(stored[b"meta"])
    assert (meta["scene"], meta["bytes"], meta["chunk_bytes"], meta["triangles"]) == (digest, len(DATA), CHUNK, 42)
    assert meta["digests"] == list(manifest_for(DATA, 42, CHUNK).digests)
    back = farm.get_scene(digest)
    assert back == DATA and back.readonly  # one buffer, handed out read-only
    assert farm.scene_manifest(digest).triangles == 42


def test_a_flipped_byte_in_one_chunk_names_the_scene_and_the_chunk(redis_url):
    farm = _farm(redis_url)
    digest = farm.put_scene(DATA)
    _flip(farm, digest, "c3")
    with pytest.raises(CacheIntegrityError, match=rf"scene {digest[:12]} in Redis is corrupt: chunk 3 of 8 .*"
                                                  r"resubmit the job"):
        farm.get_scene(digest)


@pytest.mark.parametrize("damage", ["missing", "truncated", "manifest"])
def test_a_missing_chunk_a_short_one_or_a_damaged_manifest_is_an_integrity_error(redis_url, damage):
    farm = _farm(redis_url)
    digest = farm.put_scene(DATA)
    name = q.scene_key(digest)
    if damage == "missing":
        farm.r.hdel(name, "c5")
        expected = "chunk 5 of 8 is missing"
    elif damage == "truncated":
        farm.r.hset(name, "c7", farm.r.hget(name, "c7")[:-1])
        expected = "chunk 7 of 8 does not match"
    else:
        farm.r.hset(name, "meta", farm.r.hget(name, "meta").replace(b'"triangles":0', b'"triangles":9'))
        expected = "its manifest: ValueError: its check digest does not match"
    with pytest.raises(CacheIntegrityError, match=f"scene {digest[:12]} .*{expected}.*resubmit the job"):
        farm.get_scene(digest)


def test_a_manifest_under_another_scenes_key_is_refused(redis_url):
    farm = _farm(redis_url)
    a, b = farm.put_scene(DATA), farm.put_scene(DATA[::-1])
    farm.r.hset(q.scene_key(b), "meta", farm.r.hget(q.scene_key(a), "meta"))
    with pytest.raises(CacheIntegrityError, match=f"it names scene {a[:12]}"):
        farm.get_scene(b)


def test_resubmit_repairs_only_the_corrupt_chunks_and_keeps_an_intact_copy(redis_url):
    farm = _farm(redis_url)
    digest = farm.put_scene(DATA)
    embedded = redis_url.startswith("unix://")  # command counts are only ours on the embedded server
    before = _hset_calls(farm)
    assert farm.put_scene(DATA) == digest
    if embedded:
        assert _hset_calls(farm) - before == 1  # only the manifest: every chunk was intact
    _flip(farm, digest, "c2")
    farm.r.hdel(q.scene_key(digest), "c6")
    before = _hset_calls(farm)
    assert farm.put_scene(DATA) == digest
    if embedded:
        assert _hset_calls(farm) - before == 3  # c2, c6 and the manifest
    assert farm.get_scene(digest) == DATA


def test_a_scene_from_an_older_rayfarm_is_refused_then_replaced_on_resubmit(redis_url):
    farm = _farm(redis_url)
    digest = manifest_for(DATA).scene
    farm.r.set(q.scene_key(digest), DATA)  # the one-string format before chunks
    with pytest.raises(CacheIntegrityError, match="older rayfarm"):
        farm.get_scene(digest)
    assert farm.put_scene(DATA) == digest and farm.get_scene(digest) == DATA


def test_a_put_that_fails_half_way_leaves_no_chunks(redis_url, monkeypatch):
    farm = _farm(redis_url)
    real = farm.r.pipeline

    def failing_pipeline(*args, **kwargs):
        pipe = real(*args, **kwargs)
        first = pipe.execute

        def execute(*a, **k):
            first(*a, **k)  # the first batch lands, then the connection drops
            raise redis.ConnectionError("connection lost mid-put")

        pipe.execute = execute
        return pipe

    monkeypatch.setattr(farm.r, "pipeline", failing_pipeline)
    with pytest.raises(redis.ConnectionError):
        farm.put_scene(DATA)
    monkeypatch.undo()
    digest = manifest_for(DATA, 0, CHUNK).scene
    assert _scene_keys(farm) == set()  # the unpublished chunks were deleted
    with pytest.raises(QueueError, match="not in Redis"):
        farm.get_scene(digest)
    assert farm.put_scene(DATA) == digest and farm.get_scene(digest) == DATA


def test_gc_removes_every_chunk_of_a_scene_and_of_a_put_that_died(redis_url):
    clock = Clock()
    farm = _farm(redis_url, clock)
    digest = farm.put_scene(DATA)
    died = manifest_for(DATA[::-1], 0, CHUNK).scene  # a submitter killed after two chunks
    farm.r.zadd(q.scenes_seen_key(), {died: clock()})
    farm.r.hset(q.scene_key(died), mapping={"c0": DATA[:CHUNK], "c1": DATA[CHUNK:2 * CHUNK]})
    assert _scene_keys(farm) == {q.scene_key(digest), q.scene_key(died)}
    clock.t += retention.SCENE_GRACE_S + 1
    report = retention.collect(farm)
    assert sorted(report.scenes) == sorted([digest, died])
    assert _scene_keys(farm) == set() and farm.r.zcard(q.scenes_seen_key()) == 0


def test_a_scene_over_redis_maxmemory_is_refused_before_anything_is_written(redis_url, redis_memory, tmp_path):
    farm = _farm(redis_url)
    used = int(farm.r.info("memory")["used_memory"])
    redis_memory(used + 4 * 2**20)
    big = os.urandom(8 * 2**20)
    with pytest.raises(QueueError, match=r"is 8 MiB but Redis has \d+ MiB free under its maxmemory"):
        farm.put_scene(big)
    assert _scene_keys(farm) == set() and farm.r.zcard(q.scenes_seen_key()) == 0
    assert farm.put_scene(DATA)  # a small one still fits


def test_submit_refuses_a_scene_redis_cannot_hold_with_exit_6_and_queues_nothing(redis_url, redis_memory, tmp_path):
    make_job(tmp_path)  # writes the tiny mesh
    job = tmp_path / "job.toml"
    job.write_text('[job]\nname = "j"\nframes = "1"\n[scene]\nmesh = "tiny.obj"\n[render]\nwidth = 8\nheight = 8\n'
                   '[camera]\nkeys = [{ frame = 1, position = [0.0, 1.0, 3.0], look_at = [0.0, 0.0, 0.0] }]\n')
    client = connect(redis_url)
    redis_memory(int(client.info("memory")["used_memory"]) // 2)  # full already: no room even for a tiny blob
    proc = subprocess.run([sys.executable, "-m", "rayfarm.cli", "submit", str(job), "--redis", redis_url,
                           "--out-root", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 6, proc.stderr
    assert "maxmemory" in proc.stderr and "free" in proc.stderr, proc.stderr
    farm = q.FarmQueue(client)
    assert farm.job_ids() == [] and _scene_keys(farm) == set()


def test_submit_refuses_a_mesh_over_max_scene_triangles_before_writing(redis_url, tmp_path, monkeypatch):
    import rayfarm.limits

    monkeypatch.setattr(rayfarm.limits, "MAX_SCENE_TRIANGLES", 2)  # the tiny mesh has 3
    farm = q.FarmQueue(connect(redis_url))
    with pytest.raises(SceneError, match="3 triangles is over the 2 MAX_SCENE_TRIANGLES limit"):
        submit_job(farm, make_job(tmp_path))
    assert farm.r.dbsize() == 0
