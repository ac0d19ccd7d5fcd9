"""The early read of a BVH entry (BVHCache.prefetch, issue 15 "Time to first tile"), on
real Redis and real files: the same tree as a plain get, damaged and forged entries read
on the thread still discarded, logged, counted and rebuilt, the thread's errors raised by
get, and no thread left once it is taken or closed."""

import logging
import threading

import pytest
import redis

from rayfarm import queue
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.cache import EarlyFetch, bvh_key
from rayfarm.bvh_cache.entry import encode_entry
from tests.bvh_cache.cache_worker import random_mesh
from tests.bvh_cache.forgeries import forged_bvh
from tests.bvh_cache.test_cache import assert_same_tree, make_cache

LOGGER = "rayfarm.bvh_cache.cache"


@pytest.fixture(scope="module")
def mesh():
    return random_mesh(600, seed=15)


@pytest.fixture(scope="module")
def good(mesh):
    return build_bvh(mesh, "sweep")


def _published(tmp_path, client, mesh, **kwargs):
    """A first worker's cache that built the mesh's entry (in Redis and on its disk): its key."""
    first, _ = make_cache(tmp_path, "first", client=client, **kwargs)
    _, event = first.get(mesh, "sweep")
    first.flush()
    return event.key


def _early_get(cache, key, mesh):
    """``get`` with an early read of ``key`` started first; the early fetch is returned too."""
    early = cache.prefetch(key)
    with early:
        bvh, event = cache.get(mesh, "sweep", early=early)
    return bvh, event, early


def _warnings(caplog, key):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and key in r.getMessage()]


def _no_early_threads():
    return not [t for t in threading.enumerate() if t.name.startswith("bvh-early")]


@pytest.mark.parametrize("tier", ["redis", "disk"])
def test_an_early_read_gives_the_tree_a_plain_get_gives(tmp_path, client, mesh, good, tier):
    key = _published(tmp_path, client, mesh)
    plain_dir, early_dir = ("first", "first") if tier == "disk" else ("plain", "fresh")  # its disk, or Redis
    plain, plain_event = make_cache(tmp_path, plain_dir, client=client)[0].get(mesh, "sweep")
    cache, build = make_cache(tmp_path, early_dir, client=client)
    bvh, event, early = _early_get(cache, key, mesh)
    assert (event.tier, plain_event.tier, event.discarded, build.calls) == (tier, tier, (), [])
    assert_same_tree(bvh, plain)
    assert_same_tree(bvh, good)
    assert not bvh.nodes.flags.owndata  # views of the entry's bytes: one copy
    assert early.seconds > 0 and not early._thread.is_alive() and _no_early_threads()
    assert cache.get(mesh, "sweep")[1].tier == "memory"


def test_no_early_read_when_memory_holds_the_key(tmp_path, mesh):
    cache, _ = make_cache(tmp_path)
    _, event = cache.get(mesh, "sweep")
    assert cache.prefetch(event.key) is None


@pytest.mark.parametrize("damage", ["flip", "drop-chunk"])
def test_a_damaged_redis_entry_read_early_is_discarded_and_rebuilt(tmp_path, client, mesh, good, caplog, damage):
    key = _published(tmp_path, client, mesh, redis_chunk_bytes=4096)
    name = queue.bvh_entry_key(key)
    if damage == "flip":
        chunk = bytearray(client.hget(name, "c2"))
        chunk[100] ^= 0x80
        client.hset(name, "c2", bytes(chunk))
    else:
        client.hdel(name, "c2")
    cache, build = make_cache(tmp_path, "fresh", client=client, redis_chunk_bytes=4096)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event, _ = _early_get(cache, key, mesh)
    assert event.tier == "built" and build.calls == ["sweep"] and event.discarded == ("redis",)
    assert len(_warnings(caplog, key)) == 1 and "discarding corrupt redis entry" in _warnings(caplog, key)[0]
    assert cache.counters()["corrupt_discarded"] == 1
    assert_same_tree(bvh, good)
    third, build3 = make_cache(tmp_path, "third", client=client)
    assert third.get(mesh, "sweep")[1].tier == "redis" and build3.calls == []  # republished, sound


def test_a_damaged_disk_entry_read_early_is_discarded_and_redis_answers(tmp_path, client, mesh, good, caplog):
    key = _published(tmp_path, client, mesh)
    cache, build = make_cache(tmp_path, "first", client=client)
    path = cache.disk.path(key)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event, _ = _early_get(cache, key, mesh)
    assert (event.tier, event.discarded, build.calls) == ("redis", ("disk",), [])
    assert "discarding corrupt disk entry" in _warnings(caplog, key)[0]
    assert_same_tree(bvh, good)
    cache.flush()
    assert make_cache(tmp_path, "first")[0].get(mesh, "sweep")[1].tier == "disk"  # the copy is good again


@pytest.mark.parametrize("tier", ["redis", "disk"])
def test_a_forged_entry_read_early_is_refused_against_the_triangles(tmp_path, client, mesh, good, caplog, tier):
    """A digest-consistent entry whose leaf misses its triangle: only the check that needs
    the triangles, after the early read, can refuse it."""
    key = bvh_key(mesh, "sweep", {})
    cache, build = make_cache(tmp_path, "w", client=client)
    data = encode_entry(key, forged_bvh(good, "leaf box misses its triangle"), len(mesh))
    cache.disk.store(key, data) if tier == "disk" else cache.redis.store(key, data)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        bvh, event, _ = _early_get(cache, key, mesh)
    assert event.tier == "built" and build.calls == ["sweep"] and event.discarded == (tier,)
    assert "unsound tree" in _warnings(caplog, key)[0] and "leaf" in _warnings(caplog, key)[0]
    assert_same_tree(bvh, good)


def test_an_early_read_under_another_key_is_not_used(tmp_path, client, mesh, good):
    other = random_mesh(300, seed=2)
    other_key = _published(tmp_path, client, other)
    key = _published(tmp_path / "b", client, mesh)
    cache, build = make_cache(tmp_path, "fresh", client=client)
    with cache.prefetch(other_key) as early:
        bvh, event = cache.get(mesh, "sweep", early=early)
    assert (event.key, event.tier, build.calls) == (key, "redis", [])
    assert_same_tree(bvh, good)
    assert not early._thread.is_alive()


class HgetClient:
    """A chunk reader with HGET alone and no connection pool (read_into then reads each
    chunk through ``hget``): the seam where these tests put a fault or a gate."""

    def __init__(self, hget):
        self.hget = hget


def test_an_error_of_the_early_read_is_raised_by_get(tmp_path, client, mesh, monkeypatch):
    key = _published(tmp_path, client, mesh)
    cache, build = make_cache(tmp_path, "fresh", client=client)

    def unreachable(name, field):
        raise redis.ConnectionError("Error 111 connecting to redis:6379. Connection refused.")

    monkeypatch.setattr(cache.redis, "bulk", HgetClient(unreachable))
    early = cache.prefetch(key)
    with pytest.raises(redis.ConnectionError, match="Connection refused"), early:
        cache.get(mesh, "sweep", early=early)
    assert build.calls == [] and not early._thread.is_alive() and _no_early_threads()


def test_closing_an_early_read_nobody_took_stops_it_between_chunks(tmp_path, client, mesh, monkeypatch):
    key = _published(tmp_path, client, mesh, redis_chunk_bytes=4096)
    cache, _ = make_cache(tmp_path, "fresh", client=client, redis_chunk_bytes=4096)
    reached, go, fields = threading.Event(), threading.Event(), []
    real_hget = cache.redis.bulk.hget

    def gated(name, field):
        fields.append(field)
        if field == "c1":
            reached.set()
            assert go.wait(30), "the test never let the read go on"
        return real_hget(name, field)

    monkeypatch.setattr(cache.redis, "bulk", HgetClient(gated))
    early = cache.prefetch(key)
    assert reached.wait(30)
    early._stop.set()  # what close does first; the read is parked in chunk 1
    go.set()
    early.close()
    chunks = queue.decode(client.hget(queue.bvh_entry_key(key), "meta"))["chunks"]
    assert fields == ["c0", "c1"] and chunks > 3  # stopped after chunk 1, not read to the end
    assert not early._thread.is_alive() and early.take(key) == (None, ())
    assert cache.counters()["corrupt_discarded"] == 0 and client.exists(queue.bvh_entry_key(key))


def test_early_fetch_is_a_context_manager_that_joins(tmp_path, mesh):
    cache, _ = make_cache(tmp_path)
    with EarlyFetch(cache, bvh_key(mesh, "sweep", {})) as early:
        pass
    assert not early._thread.is_alive()
