"""``rayfarm cache ls|stats|clear`` against a real cache directory and a real Redis."""

import json

import pytest
import redis

from rayfarm import cli, queue
from rayfarm.bvh_cache.cache import BVHCache
from rayfarm.bvh_cache.seal import SEAL_BYTES
from tests.bvh_cache.cache_worker import random_mesh


@pytest.fixture
def populated(tmp_path, redis_url):
    client = redis.Redis.from_url(redis_url)
    cache = BVHCache(cache_dir=tmp_path / "c", redis_client=client)
    keys = [cache.get(random_mesh(200, seed=s), "median")[1].key for s in (1, 2)]
    cache.flush()
    yield tmp_path / "c", redis_url, sorted(keys), client
    client.close()


def run(capsys, *argv):
    code = cli.main(list(argv))
    return code, capsys.readouterr().out


def test_ls_lists_both_tiers(populated, capsys):
    cache_dir, url, keys, _ = populated
    code, out = run(capsys, "cache", "ls", "--cache-dir", str(cache_dir), "--redis", url, "--json")
    entries = json.loads(out)["entries"]
    assert code == 0
    assert sorted(e["key"] for e in entries if e["tier"] == "disk") == keys
    assert sorted(e["key"] for e in entries if e["tier"] == "redis") == keys
    for e in entries:
        if e["tier"] == "disk":
            assert e["bytes"] == (cache_dir / "bvh" / f"{e['key']}.rfbvh").stat().st_size


def test_stats_counts_bytes(populated, capsys):
    cache_dir, url, keys, _ = populated
    code, out = run(capsys, "cache", "stats", "--cache-dir", str(cache_dir), "--redis", url, "--json")
    stats = json.loads(out)
    files = list((cache_dir / "bvh").glob("*.rfbvh"))
    assert code == 0 and stats["disk"] == {"entries": 2, "bytes": sum(f.stat().st_size for f in files)}
    # the same blobs; each disk copy also carries this machine's seal (rayfarm.bvh_cache.seal)
    assert stats["redis"]["entries"] == 2 and stats["redis"]["bytes"] == stats["disk"]["bytes"] - 2 * SEAL_BYTES


def test_clear_disk_only_then_all(populated, capsys):
    cache_dir, url, keys, client = populated
    code, out = run(capsys, "cache", "clear", "--cache-dir", str(cache_dir), "--tier", "disk", "--json")
    assert code == 0 and json.loads(out)["cleared"] == {"disk": 2, "scenes": 0}
    assert list((cache_dir / "bvh").glob("*.rfbvh")) == []
    assert all(client.exists(queue.bvh_entry_key(k)) for k in keys)
    code, out = run(capsys, "cache", "clear", "--cache-dir", str(cache_dir), "--redis", url)
    assert code == 0 and "redis: removed 2" in out
    assert not any(client.exists(queue.bvh_entry_key(k)) for k in keys)


def test_clear_redis_without_url_is_an_error(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RAYFARM_REDIS", raising=False)
    code = cli.main(["cache", "clear", "--cache-dir", str(tmp_path), "--tier", "redis"])
    assert code != 0 and "--redis" in capsys.readouterr().err


def test_ls_on_an_empty_dir(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RAYFARM_REDIS", raising=False)
    code, out = run(capsys, "cache", "ls", "--cache-dir", str(tmp_path / "none"))
    assert code == 0 and "(empty)" in out


def test_scene_copies_are_listed_counted_and_cleared_with_the_disk(tmp_path, capsys, monkeypatch):
    """A worker's scene copies (``scenes/`` under the cache directory) are the cache's too."""
    from rayfarm.bvh_cache.disk_tier import SCENE_FOLDER, SCENE_SUFFIX, DiskTier

    monkeypatch.delenv("RAYFARM_REDIS", raising=False)
    copies = DiskTier(tmp_path, folder=SCENE_FOLDER, suffix=SCENE_SUFFIX)
    scene = "ab" * 32
    copies.store(scene, b"x" * 1000)
    code, out = run(capsys, "cache", "ls", "--cache-dir", str(tmp_path), "--json")
    assert code == 0 and json.loads(out)["entries"] == [
        {"tier": "scenes", "key": scene, "bytes": 1000, "last_used": json.loads(out)["entries"][0]["last_used"]}]
    code, out = run(capsys, "cache", "stats", "--cache-dir", str(tmp_path), "--json")
    assert json.loads(out)["scenes"] == {"entries": 1, "bytes": 1000}
    code, out = run(capsys, "cache", "clear", "--cache-dir", str(tmp_path), "--json")
    assert code == 0 and json.loads(out)["cleared"] == {"disk": 0, "scenes": 1}
    assert not (tmp_path / SCENE_FOLDER / f"{scene}{SCENE_SUFFIX}").exists()
