"""The BVH cache on real Redis and real files: keys, tiers, integrity, bounds, waiting.

Builds are counted by a wrapper around the real builder (independent of the cache's
own counters, which are checked against it). "Identical" means the nodes and leaf
order equal a fresh build's byte for byte.
"""

import hashlib
import logging
import os
import threading
import time

import numpy as np
import pytest

from rayfarm import blob, queue
from rayfarm.bvh_cache import cache as cache_mod
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.cache import BVHCache, bvh_key, key_params, should_build_locally
from rayfarm.bvh_cache.entry import encode_entry
from rayfarm.bvh_cache.seal import SEAL_BYTES
from tests.bvh_cache.cache_worker import random_mesh


class CountingBuild:
    """The real builder, recording each call."""

    def __init__(self):
        self.calls = []

    def __call__(self, triangles, builder, bins):
        self.calls.append(builder)
        return build_bvh(triangles, builder, bins)


@pytest.fixture(scope="module")
def mesh():
    return random_mesh(500, seed=3)


def make_cache(tmp_path, name="w", client=None, **kwargs):
    build = kwargs.pop("build", None) or CountingBuild()
    kwargs.setdefault("memory_bytes", 2**26)
    cache = BVHCache(cache_dir=tmp_path / name, redis_client=client, build=build, **kwargs)
    return cache, build


def assert_same_tree(a, b):
    np.testing.assert_array_equal(np.asarray(a.nodes).view(np.uint32), np.asarray(b.nodes).view(np.uint32))
    np.testing.assert_array_equal(a.tri_order, b.tri_order)


# --- key -------------------------------------------------------------------------


def test_key_changes_with_every_input(mesh):
    base = bvh_key(mesh, "binned", {"bins": 32})
    nudged = mesh.copy()
    nudged[7, 2, 1] = np.nextafter(nudged[7, 2, 1], np.float32(2))
    assert bvh_key(nudged, "binned", {"bins": 32}) != base
    assert bvh_key(mesh, "sweep", {}) != base
    assert bvh_key(mesh, "binned", {"bins": 16}) != base
    assert bvh_key(mesh, "binned", {"bins": 32}, layout_version=999) != base
    assert bvh_key(mesh.copy(), "binned", {"bins": 32}) == base  # content, not identity
    assert bvh_key(mesh.astype(np.float64), "binned", {"bins": 32}) == base  # same float32 bytes


def test_bins_are_only_in_the_key_when_the_builder_uses_them(mesh):
    assert key_params("sweep", 8) == key_params("sweep", 64) == {}
    assert key_params("binned", 8) == {"bins": 8}


# --- tiers -----------------------------------------------------------------------


def test_second_get_builds_nothing_and_another_builder_builds_once(tmp_path, client, mesh):
    cache, build = make_cache(tmp_path, client=client)
    first, e1 = cache.get(mesh, "sweep", 32)
    second, e2 = cache.get(mesh, "sweep", 32)
    assert (e1.tier, e2.tier) == ("built", "memory") and build.calls == ["sweep"]
    assert second is first
    other, e3 = cache.get(mesh, "binned", 32)
    assert e3.tier == "built" and build.calls == ["sweep", "binned"] and e3.key != e1.key
    counters = cache.counters()
    assert counters["builds"] == 2 and counters["hits_memory"] == 1 and counters["build_seconds"] > 0
    assert_same_tree(first, build_bvh(mesh, "sweep"))
    assert_same_tree(other, build_bvh(mesh, "binned", 32))


def test_restarted_cache_reuses_its_disk(tmp_path, mesh):
    cache, build = make_cache(tmp_path)
    built, _ = cache.get(mesh, "median")
    cache.flush()  # the disk copy is written in the background
    restarted, build2 = make_cache(tmp_path)  # same directory, new process state
    loaded, event = restarted.get(mesh, "median")
    assert event.tier == "disk" and build2.calls == [] and restarted.counters()["hits_disk"] == 1
    assert_same_tree(loaded, built)
    assert loaded.builder == "median" and loaded.build_seconds == built.build_seconds


def test_fresh_cache_with_empty_disk_uses_redis(tmp_path, client, mesh):
    first, _ = make_cache(tmp_path, "a", client=client)
    built, _ = first.get(mesh, "binned", 16)
    fresh, build = make_cache(tmp_path, "b", client=client)
    loaded, event = fresh.get(mesh, "binned", 16)
    assert event.tier == "redis" and build.calls == []
    assert_same_tree(loaded, built)
    assert fresh.held_keys_by_tier()["disk"] == [event.key]  # copied down to the local disk


def test_held_keys_list_a_disk_write_on_its_way_without_waiting_for_it(tmp_path, mesh):
    """The worker's heartbeat lists these keys right after extending its leases: a large
    entry's write must not hold it up."""
    cache, _ = make_cache(tmp_path)
    release, store = threading.Event(), cache.disk.store

    def held_store(*args):
        assert release.wait(10), "the listing waited for the write"
        return store(*args)

    cache.disk.store = held_store
    _, event = cache.get(mesh, "sweep")
    assert cache.held_keys_by_tier()["disk"] == [event.key]  # on its way, listed, not waited for
    release.set()
    cache.flush()
    assert cache.held_keys_by_tier()["disk"] == [event.key]  # and on disk now


def test_shared_tier_off_keeps_redis_out(tmp_path, client, mesh):
    first, _ = make_cache(tmp_path, "a", client=client, shared_tier=False)
    first.get(mesh, "median")
    assert list(client.scan_iter(match=queue.bvh_entry_pattern())) == []
    second, build = make_cache(tmp_path, "b", client=client, shared_tier=False)
    assert second.get(mesh, "median")[1].tier == "built" and build.calls == ["median"]


def test_upload_value_is_what_memory_keeps(tmp_path, mesh):
    cache, _ = make_cache(tmp_path)
    uploads = []

    def upload(bvh):
        uploads.append(bvh)
        return ("device-buffers", len(uploads))

    v1, _ = cache.get(mesh, "median", upload=upload)
    v2, e2 = cache.get(mesh, "median", upload=upload)
    assert v1 == v2 == ("device-buffers", 1) and e2.tier == "memory" and len(uploads) == 1
    # same triangles, other materials: the BVH is shared, the uploaded buffers are not
    v3, e3 = cache.get(mesh, "median", upload=upload, upload_key="other-materials")
    assert v3 == ("device-buffers", 2) and e3.tier == "disk" and e3.key == e2.key


# --- integrity -------------------------------------------------------------------


def _entry_path(cache, key):
    return cache.disk.path(key)


@pytest.mark.parametrize("damage", ["flip-digest", "flip-length", "flip-header", "flip-middle", "flip-last",
                                    "truncate", "empty"])
def test_corrupt_disk_entry_is_discarded_and_rebuilt(tmp_path, mesh, caplog, damage):
    cache, _ = make_cache(tmp_path)
    good, event = cache.get(mesh, "sweep")
    cache.flush()
    path = _entry_path(cache, event.key)
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "empty":
        data = b""
    else:
        pos = {"flip-digest": len(blob.MAGIC) + 3, "flip-length": blob.PREFIX_BYTES - 8, "flip-header": 60,
               "flip-middle": len(data) // 2, "flip-last": len(data) - SEAL_BYTES - 1}[damage]  # the blob's last
        data[pos] ^= 0x01
    path.write_bytes(bytes(data))
    restarted, build = make_cache(tmp_path)
    with caplog.at_level(logging.WARNING, logger="rayfarm.bvh_cache.cache"):
        again, e2 = restarted.get(mesh, "sweep")
    restarted.flush()
    assert e2.tier == "built" and build.calls == ["sweep"] and e2.discarded == ("disk",)
    assert any(event.key in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    assert_same_tree(again, good)
    assert restarted.counters()["corrupt_discarded"] == 1
    # the rebuilt entry replaced the bad file and now loads cleanly
    third, e3 = make_cache(tmp_path)[0].get(mesh, "sweep")
    assert e3.tier == "disk"


def _retired_format(data: bytes) -> bytes:
    """An entry as the previous rayfarm wrote it: RFBLOB1 and a sha256 tree digest over
    2 MiB segments (made here, independently of rayfarm.blob)."""
    body = data[len(blob.MAGIC) + blob.DIGEST_BYTES:]
    segments = [body[i:i + 2 * 2**20] for i in range(0, max(len(body), 1), 2 * 2**20)]
    return b"RFBLOB1\n" + hashlib.sha256(b"".join(hashlib.sha256(s).digest() for s in segments)).digest() + body


def test_entry_of_the_retired_blob_format_is_rebuilt_not_misread(tmp_path, client, mesh, caplog):
    """A cache dir and a Redis filled by the previous version: same keys, old format."""
    first, _ = make_cache(tmp_path, "a", client=client)
    good, event = first.get(mesh, "sweep")
    first.flush()
    path = _entry_path(first, event.key)
    old = _retired_format(path.read_bytes())
    path.write_bytes(old)
    first.redis.store(event.key, old)
    restarted, build = make_cache(tmp_path, "a", client=client)
    with caplog.at_level(logging.WARNING, logger="rayfarm.bvh_cache.cache"):
        again, e2 = restarted.get(mesh, "sweep")
    restarted.flush()
    assert e2.tier == "built" and build.calls == ["sweep"] and e2.discarded == ("disk", "redis")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and all("blob format RFBLOB1" in w and "older rayfarm" in w for w in warnings)
    assert_same_tree(again, good)
    assert path.read_bytes().startswith(blob.MAGIC)  # rewritten in the current format
    assert make_cache(tmp_path, "b", client=client)[0].get(mesh, "sweep")[1].tier == "redis"  # republished


@pytest.mark.parametrize("damage", ["flip", "truncate", "drop-chunk"])
def test_corrupt_redis_chunk_is_discarded_and_rebuilt(tmp_path, client, mesh, caplog, damage):
    first, _ = make_cache(tmp_path, "a", client=client, redis_chunk_bytes=4096)
    good, event = first.get(mesh, "sweep")
    name = queue.bvh_entry_key(event.key)
    assert queue.decode(client.hget(name, "meta"))["chunks"] > 3
    chunk = bytearray(client.hget(name, "c2"))
    if damage == "flip":
        chunk[100] ^= 0x80
        client.hset(name, "c2", bytes(chunk))
    elif damage == "truncate":
        client.hset(name, "c2", bytes(chunk[:-10]))
    else:
        client.hdel(name, "c2")
    fresh, build = make_cache(tmp_path, "b", client=client, redis_chunk_bytes=4096)
    with caplog.at_level(logging.WARNING, logger="rayfarm.bvh_cache.cache"):
        again, e2 = fresh.get(mesh, "sweep")
    assert e2.tier == "built" and build.calls == ["sweep"] and e2.discarded == ("redis",)
    assert any(event.key in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert_same_tree(again, good)
    # the rebuild republished a good entry
    third, build3 = make_cache(tmp_path, "c", client=client)
    assert third.get(mesh, "sweep")[1].tier == "redis" and build3.calls == []


def test_entry_for_other_triangles_is_refused(tmp_path, mesh, caplog):
    """A valid blob under the wrong key (or for another mesh size) is not trusted."""
    cache, build = make_cache(tmp_path)
    key = bvh_key(mesh, "median", {})
    other = random_mesh(200, seed=9)
    cache.disk.store(key, encode_entry(key, build_bvh(other, "median"), len(other)))
    with caplog.at_level(logging.WARNING):
        _, event = cache.get(mesh, "median")
    assert event.tier == "built" and event.discarded == ("disk",)


# --- bounds ----------------------------------------------------------------------


def test_memory_bound_is_respected_in_lru_order(tmp_path):
    meshes = [random_mesh(400, seed=s) for s in range(4)]
    per_entry = 400 * (32 * 2 + 4 + 48) - 32  # nodes + tri_order + packed triangles
    cache, build = make_cache(tmp_path, memory_bytes=2 * per_entry + 10)  # room for two
    k = [cache.get(m, "median")[1].key for m in meshes[:2]]
    cache.get(meshes[0], "median")  # 0 is now more recent than 1
    k.append(cache.get(meshes[2], "median")[1].key)  # evicts 1
    assert cache.held_keys_by_tier()["memory"] == sorted([k[0], k[2]])
    assert cache.memory.nbytes <= cache.memory.max_bytes
    assert cache.get(meshes[1], "median")[1].tier == "disk"  # still on disk
    assert cache.get(meshes[2], "median")[1].tier == "memory"


def test_disk_bound_is_respected_in_lru_order(tmp_path):
    now = [1000.0]
    meshes = [random_mesh(300, seed=10 + s) for s in range(4)]
    cache, _ = make_cache(tmp_path)
    cache.disk.clock = lambda: now[0]
    keys = []
    for m in meshes[:3]:
        now[0] += 10
        keys.append(cache.get(m, "median")[1].key)
        cache.flush()
    entry_bytes = max(size for _, size, _ in cache.disk.entries())
    cache.disk.max_bytes = 3 * entry_bytes + 100
    now[0] += 10
    cache.memory = type(cache.memory)(2**26)  # forget memory so the next get reads disk
    assert cache.get(meshes[0], "median")[1].tier == "disk"  # touch 0: now 1 is the LRU
    now[0] += 10
    keys.append(cache.get(meshes[3], "median")[1].key)
    cache.flush()
    held = cache.disk.keys()
    assert keys[1] not in held and set(held) == {keys[0], keys[2], keys[3]}
    assert cache.disk.nbytes() <= cache.disk.max_bytes
    assert cache.held_keys() == sorted(set(held) | {k for k, _ in cache.memory.keys()})


def test_redis_size_cap_keeps_big_entries_local(tmp_path, client, mesh):
    cache, _ = make_cache(tmp_path, "a", client=client, redis_max_entry_bytes=1000)
    _, event = cache.get(mesh, "median")
    cache.flush()
    assert event.tier == "built" and not client.exists(queue.bvh_entry_key(event.key))
    assert make_cache(tmp_path, "a")[0].get(mesh, "median")[1].tier == "disk"


# --- one build per key: waiting ---------------------------------------------------


def test_should_build_locally():
    # tiny mesh: two polls plus the holder's start-up grace
    assert not should_build_locally(1.03, 0.001, poll_s=0.02, grace_s=1.0)
    assert should_build_locally(1.04, 0.001, poll_s=0.02, grace_s=1.0)
    assert not should_build_locally(1.0, 5.0, poll_s=0.02, grace_s=1.0)
    assert not should_build_locally(10.9, 5.0, poll_s=0.02, wait_factor=2.0, grace_s=1.0)
    assert should_build_locally(11.0, 5.0, poll_s=0.02, wait_factor=2.0, grace_s=1.0)


class FakeTime:
    """An injected clock whose sleep advances it, with an optional action per sleep."""

    def __init__(self):
        self.now, self.sleeps, self.on_sleep = 0.0, 0, None

    def clock(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds
        self.sleeps += 1
        if self.on_sleep:
            self.on_sleep(self.sleeps)


def test_waiter_takes_the_holders_result(tmp_path, client, mesh):
    """Someone holds the lock; when their result lands the waiter uses it: no build."""
    t = FakeTime()
    cache, build = make_cache(tmp_path, "w", client=client, clock=t.clock, sleep=t.sleep,
                              estimate_build_seconds=lambda n, b: 5.0, poll_s=0.5)
    key = bvh_key(mesh, "sweep", {})
    holder = cache.redis.try_lock(key)
    assert holder is not None
    reference = build_bvh(mesh, "sweep")

    def publish(sleeps):
        if sleeps == 3:
            cache.redis.store(key, encode_entry(key, reference, len(mesh)))
            cache.redis.release(key, holder)

    t.on_sleep = publish
    bvh, event = cache.get(mesh, "sweep")
    assert event.tier == "waited" and build.calls == [] and event.wait_seconds == pytest.approx(1.5)
    assert cache.counters()["hits_waited"] == 1 and cache.counters()["wait_seconds"] == pytest.approx(1.5)
    assert_same_tree(bvh, reference)


def test_waiter_builds_locally_when_waiting_clearly_loses(tmp_path, client, mesh):
    """The holder never finishes (lock held, long TTL): after 2x our estimate + grace we build."""
    t = FakeTime()
    cache, build = make_cache(tmp_path, "w", client=client, clock=t.clock, sleep=t.sleep,
                              estimate_build_seconds=lambda n, b: 1.0, poll_s=0.25, wait_factor=2.0,
                              wait_grace_s=0.5)
    key = bvh_key(mesh, "median", {})
    client.set(queue.bvh_lock_key(key), "someone-else|{}", px=600_000)
    bvh, event = cache.get(mesh, "median")
    assert event.tier == "built" and build.calls == ["median"]
    assert event.wait_seconds == pytest.approx(2.5) and t.sleeps == 10
    assert client.exists(queue.bvh_entry_key(key))  # published for the others
    assert client.get(queue.bvh_lock_key(key)).startswith(b"someone-else")  # not ours to drop


def test_lock_is_released_only_by_its_owner(client):
    tier = BVHCache(cache_dir="/nonexistent", redis_client=client).redis
    key = "ab" * 32
    token = tier.try_lock(key, estimate_s=3.0)
    assert token and tier.try_lock(key) is None
    assert tier.lock_note(key)["estimate_s"] == 3.0
    assert not tier.release(key, "not-the-owner") and tier.try_lock(key) is None
    assert tier.refresh(key, token) and tier.release(key, token)
    assert tier.lock_note(key) is None and tier.try_lock(key) is not None


def test_a_failed_build_releases_the_lock(tmp_path, client, mesh):
    def broken(triangles, builder, bins):
        raise RuntimeError("builder crashed")

    cache, _ = make_cache(tmp_path, client=client, build=broken)
    with pytest.raises(RuntimeError):
        cache.get(mesh, "median")
    assert client.keys(queue.bvh_lock_key("*")) == []


def test_default_cache_dir_follows_xdg(monkeypatch, tmp_path):
    from rayfarm.bvh_cache.disk_tier import default_cache_dir

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "rayfarm"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/dir")  # ignored per the XDG spec
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "rayfarm"


def test_estimate_learns_from_real_builds(tmp_path):
    cache, _ = make_cache(tmp_path)
    assert cache.estimate_build_seconds(10_000, "median") == pytest.approx(
        cache_mod.DEFAULT_SECONDS_PER_TRIANGLE["median"] * 10_000)
    big = random_mesh(5000, seed=2)
    bvh, _ = cache.get(big, "median")
    assert cache.estimate_build_seconds(10_000, "median") == pytest.approx(bvh.build_seconds / 5000 * 10_000)


def test_unreadable_redis_meta_is_discarded(tmp_path, client, mesh, caplog):
    first, _ = make_cache(tmp_path, "a", client=client)
    _, event = first.get(mesh, "median")
    client.hset(queue.bvh_entry_key(event.key), "meta", b"{not json")
    fresh, build = make_cache(tmp_path, "b", client=client)
    with caplog.at_level(logging.WARNING):
        _, e2 = fresh.get(mesh, "median")
    assert e2.tier == "built" and e2.discarded == ("redis",) and build.calls == ["median"]


def test_stale_temp_files_are_swept(tmp_path):
    from rayfarm.bvh_cache import disk_tier

    disk = disk_tier.DiskTier(tmp_path, max_bytes=2**20)
    disk.dir.mkdir(parents=True)
    old, new = disk.dir / ".abc.123.tmp", disk.dir / ".def.456.tmp"
    old.write_bytes(b"x" * 10)
    new.write_bytes(b"y" * 10)
    stale = old.stat().st_mtime - disk_tier.STALE_TEMP_S - 10
    os.utime(old, (stale, stale))
    disk.evict()
    assert not old.exists() and new.exists()  # a live writer's temp file is left alone
    assert disk.keys() == []  # temp files are never entries


def test_lock_is_kept_alive_while_building(client):
    """With a 1 s TTL, a 3 s build keeps its lock (refreshed every TTL/3); then it lapses."""
    from rayfarm.bvh_cache.redis_tier import RedisTier

    tier = RedisTier(client, lock_ttl_s=1.0)
    key = "cd" * 32
    token = tier.try_lock(key)
    with tier.keep_alive(key, token):
        time.sleep(3.0)
        assert tier.lock_note(key)["owner"] == token
    time.sleep(1.5)  # no refresher now: the TTL runs out
    assert tier.lock_note(key) is None
