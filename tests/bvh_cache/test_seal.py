"""Seals on disk entries (rayfarm.bvh_cache.seal): a disk hit skips the tree check only
for an entry this machine checked itself, and checks everything else in full.

"Checked in full" is observed by counting calls of the real ``validate.check_bvh``;
trees are compared byte for byte with a fresh build; forged entries come from
tests/bvh_cache/forgeries.py.
"""

import os

import numpy as np
import pytest

from rayfarm.bvh_cache import seal as seal_mod
from rayfarm.bvh_cache import validate
from rayfarm.bvh_cache.builders import build_bvh
from rayfarm.bvh_cache.cache import bvh_key
from rayfarm.bvh_cache.disk_tier import DiskTier
from rayfarm.bvh_cache.entry import encode_entry
from rayfarm.bvh_cache.seal import SEAL_BYTES, SEAL_MAGIC, Sealer
from tests.bvh_cache.cache_worker import random_mesh
from tests.bvh_cache.forgeries import forged_bvh
from tests.bvh_cache.test_cache import assert_same_tree, make_cache


@pytest.fixture(scope="module")
def mesh():
    return random_mesh(600, seed=11)


@pytest.fixture
def checks(monkeypatch):
    """Every call of the real tree check, by whether the triangles were given."""
    calls, real = [], validate.check_bvh

    def counting(nodes, tri_order, n_triangles, triangles=None, what="BVH"):
        calls.append(triangles is not None)
        return real(nodes, tri_order, n_triangles, triangles, what)

    monkeypatch.setattr(validate, "check_bvh", counting)
    return calls


def _written(tmp_path, mesh, name="w"):
    """A cache that built ``mesh`` and wrote its disk entry; ``(cache, key, path)``."""
    cache, _ = make_cache(tmp_path, name)
    _, event = cache.get(mesh, "sweep")
    cache.flush()
    return cache, event.key, cache.disk.path(event.key)


def test_a_built_entry_is_written_sealed_and_its_hit_skips_the_tree_check(tmp_path, mesh, checks):
    _, key, path = _written(tmp_path, mesh)
    assert checks == [True]  # the fresh build was checked once, with its triangles
    raw = path.read_bytes()
    assert raw[-SEAL_BYTES:].startswith(SEAL_MAGIC)
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    restarted, build = make_cache(tmp_path)
    bvh, event = restarted.get(mesh, "sweep")
    assert event.tier == "disk" and build.calls == [] and checks == [True]  # no second check
    assert_same_tree(bvh, build_bvh(mesh, "sweep"))
    record = bvh.checked
    expected_depth = validate.check_bvh_reference(bvh.nodes, bvh.tri_order, len(mesh), mesh)
    assert record.with_triangles and record.depth == expected_depth
    # the upload takes the record: still no check
    assert validate.checked_depth(bvh, len(mesh)) == expected_depth and checks == [True]
    assert not bvh.nodes.flags.writeable and not bvh.tri_order.flags.writeable


def test_an_early_read_of_a_sealed_entry_skips_the_check_too(tmp_path, mesh, checks):
    _, key, _ = _written(tmp_path, mesh)
    restarted, build = make_cache(tmp_path)
    with restarted.prefetch(key) as early:
        bvh, event = restarted.get(mesh, "sweep", early=early)
    assert event.tier == "disk" and build.calls == [] and checks == [True]
    assert_same_tree(bvh, build_bvh(mesh, "sweep"))


def test_an_unsealed_entry_is_checked_in_full_then_sealed(tmp_path, mesh, checks):
    """An entry written without a seal (another writer, an older rayfarm) is checked
    with its triangles once; the hit writes it back sealed, and the next hit is cheap."""
    good = build_bvh(mesh, "sweep")
    key = bvh_key(mesh, "sweep", {})
    disk = DiskTier(tmp_path / "w")
    disk.store(key, encode_entry(key, good, len(mesh)))
    cache, build = make_cache(tmp_path)
    bvh, event = cache.get(mesh, "sweep")
    cache.flush()
    assert event.tier == "disk" and build.calls == [] and checks == [True]
    assert disk.path(key).read_bytes()[-SEAL_BYTES:].startswith(SEAL_MAGIC)
    again, e2 = make_cache(tmp_path)[0].get(mesh, "sweep")
    assert e2.tier == "disk" and checks == [True]
    assert_same_tree(again, good)


def _forged_entry(mesh, name="inner node_count"):
    good = build_bvh(mesh, "sweep")
    key = bvh_key(mesh, "sweep", {})
    return key, encode_entry(key, forged_bvh(good, name), len(mesh)), good


def test_a_seal_made_with_another_secret_is_not_trusted(tmp_path, mesh, checks):
    key, data, good = _forged_entry(mesh)
    stranger = Sealer(tmp_path / "elsewhere")
    DiskTier(tmp_path / "w").store(key, data, stranger.seal(key, data, len(mesh), 9))
    cache, build = make_cache(tmp_path)
    bvh, event = cache.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("disk",) and build.calls == ["sweep"]
    assert_same_tree(bvh, good)


def test_a_file_others_may_write_is_checked_in_full_whatever_its_seal(tmp_path, mesh, checks):
    """The seal's MAC covers the blob's XXH3 digest, which is no defence against a
    writer; so a seal counts only in a file only this user may write."""
    key, data, good = _forged_entry(mesh, "leaf box misses its triangle")
    cache, build = make_cache(tmp_path)
    cache.disk.store(key, data, cache.sealer.seal(key, data, len(mesh), 9))  # a valid MAC
    os.chmod(cache.disk.path(key), 0o664)
    bvh, event = cache.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("disk",) and build.calls == ["sweep"]
    assert_same_tree(bvh, good)


def test_a_sound_entry_in_a_shared_file_is_used_but_not_rewritten(tmp_path, mesh, checks):
    cache, key, path = _written(tmp_path, mesh)
    os.chmod(path, 0o666)
    before = path.read_bytes()
    restarted, build = make_cache(tmp_path)
    _, event = restarted.get(mesh, "sweep")
    restarted.flush()
    assert event.tier == "disk" and build.calls == [] and checks == [True, True]
    assert path.read_bytes() == before and path.stat().st_mode & 0o777 == 0o666


def _damage(path, pos):
    raw = bytearray(path.read_bytes())
    raw[pos(len(raw))] ^= 0x01
    path.write_bytes(bytes(raw))
    os.chmod(path, 0o600)


@pytest.mark.parametrize("damage", ["mac", "version", "depth"])
def test_a_damaged_seal_means_a_full_check_not_a_failure(tmp_path, mesh, checks, damage):
    _, key, path = _written(tmp_path, mesh)
    field = len(SEAL_MAGIC) + {"version": 0, "depth": 4}.get(damage, 0)
    _damage(path, {"mac": lambda n: n - 1}.get(damage, lambda n: n - SEAL_BYTES + field))
    restarted, build = make_cache(tmp_path)
    bvh, event = restarted.get(mesh, "sweep")
    assert event.tier == "disk" and event.discarded == () and build.calls == [] and checks == [True, True]
    assert_same_tree(bvh, build_bvh(mesh, "sweep"))


def test_a_damaged_seal_magic_makes_the_file_a_damaged_blob(tmp_path, mesh, caplog):
    """Without its magic the seal reads as bytes of the blob: the digest fails, the file
    is dropped with a warning and the tree rebuilt (never a wrong seal trusted)."""
    _, key, path = _written(tmp_path, mesh)
    _damage(path, lambda n: n - SEAL_BYTES)
    restarted, build = make_cache(tmp_path)
    bvh, event = restarted.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("disk",) and build.calls == ["sweep"]
    assert any("digest mismatch" in r.getMessage() for r in caplog.records)


def test_a_new_version_of_the_rules_unseals_older_entries(tmp_path, mesh, checks, monkeypatch):
    _written(tmp_path, mesh)
    monkeypatch.setattr(seal_mod, "CHECKS_VERSION", seal_mod.CHECKS_VERSION + 1)
    _, event = make_cache(tmp_path)[0].get(mesh, "sweep")
    assert event.tier == "disk" and checks == [True, True]


def test_a_valid_seal_on_an_impossible_depth_is_refused(tmp_path, mesh):
    """The depth sizes traversal B's stack: even a seal of ours cannot claim one past the bound."""
    good = build_bvh(mesh, "sweep")
    key = bvh_key(mesh, "sweep", {})
    cache, build = make_cache(tmp_path)
    data = encode_entry(key, good, len(mesh))
    cache.disk.store(key, data, cache.sealer.seal(key, data, len(mesh), validate.MAX_DEPTH + 1))
    _, event = cache.get(mesh, "sweep")
    assert event.tier == "built" and event.discarded == ("disk",) and build.calls == ["sweep"]


def test_a_secret_others_may_read_turns_seals_off(tmp_path, mesh, checks):
    cache, key, path = _written(tmp_path, mesh)
    os.chmod(cache.disk.dir / seal_mod.SECRET_NAME, 0o644)
    restarted, build = make_cache(tmp_path)
    assert not restarted.sealer.usable() and "not private" in restarted.sealer.off_reason
    before = path.read_bytes()
    _, event = restarted.get(mesh, "sweep")
    restarted.flush()
    assert event.tier == "disk" and checks == [True, True]
    assert path.read_bytes() == before  # no rewrite on every hit while seals are off


def test_every_cache_on_a_directory_shares_one_secret(tmp_path):
    a, b = Sealer(tmp_path / "bvh"), Sealer(tmp_path / "bvh")
    data = encode_entry("ab" * 32, build_bvh(random_mesh(20, seed=1), "sweep"), 20)
    assert a.seal("ab" * 32, data, 20, 5) == b.seal("ab" * 32, data, 20, 5)
    assert b.sealed_depth("ab" * 32, data, a.seal("ab" * 32, data, 20, 5), 20) == 5
    assert b.sealed_depth("cd" * 32, data, a.seal("ab" * 32, data, 20, 5), 20) is None  # another key
    assert b.sealed_depth("ab" * 32, data, a.seal("ab" * 32, data, 20, 5), 21) is None  # another mesh size
    secret = (tmp_path / "bvh" / seal_mod.SECRET_NAME)
    assert secret.stat().st_mode & 0o777 == 0o600 and len(secret.read_bytes()) == seal_mod.SECRET_BYTES
    assert list((tmp_path / "bvh").glob("*.tmp")) == []


def test_a_big_sealed_tree_keeps_the_depth_the_device_check_found(tmp_path, checks):
    """Above DEVICE_MIN_NODES the check runs on the OpenCL device: the seal carries its depth."""
    big = random_mesh(5000, seed=12)
    _written(tmp_path, big)
    bvh, event = make_cache(tmp_path)[0].get(big, "sweep")
    assert event.tier == "disk" and checks == [True]
    assert bvh.checked.depth == validate.check_bvh_reference(bvh.nodes, bvh.tri_order, len(big), big)
    assert np.array_equal(bvh.nodes.view(np.uint32), build_bvh(big, "sweep").nodes.view(np.uint32))


def test_an_entry_sealed_by_a_newer_version_is_checked_but_not_rewritten(tmp_path, mesh, checks, monkeypatch):
    """Two versions at work on one directory must not rewrite each other's entries on
    every hit: the older one checks the newer one's entries in full and leaves them."""
    monkeypatch.setattr(seal_mod, "CHECKS_VERSION", seal_mod.CHECKS_VERSION + 1)
    _, key, path = _written(tmp_path, mesh)
    before = path.read_bytes()
    monkeypatch.setattr(seal_mod, "CHECKS_VERSION", seal_mod.CHECKS_VERSION - 1)
    older, build = make_cache(tmp_path)
    _, event = older.get(mesh, "sweep")
    older.flush()
    assert event.tier == "disk" and build.calls == [] and checks == [True, True]
    assert path.read_bytes() == before


def test_a_secret_cut_short_by_a_crash_is_made_anew(tmp_path, mesh, checks):
    cache, key, path = _written(tmp_path, mesh)
    secret = cache.disk.dir / seal_mod.SECRET_NAME
    secret.write_bytes(b"")  # what a crash before the data reached the disk can leave
    os.chmod(secret, 0o600)
    restarted, _ = make_cache(tmp_path)
    assert restarted.sealer.usable() and len(secret.read_bytes()) == seal_mod.SECRET_BYTES
    restarted.get(mesh, "sweep")
    restarted.flush()
    assert checks == [True, True]  # the old seal is a stranger's now: checked, then sealed again
    _, event = make_cache(tmp_path)[0].get(mesh, "sweep")
    assert event.tier == "disk" and checks == [True, True]


@pytest.mark.parametrize("how", ["symlink", "hard link", "shared folder"])
def test_a_secret_others_could_have_placed_turns_seals_off(tmp_path, mesh, checks, how):
    """A secret reached through a link, or in a folder others may write, could be a file of
    bytes somebody else knows: no seals then, every hit checked in full."""
    cache, key, path = _written(tmp_path, mesh)
    secret = cache.disk.dir / seal_mod.SECRET_NAME
    known = tmp_path / "known"
    known.write_bytes(secret.read_bytes())
    os.chmod(known, 0o600)
    if how == "shared folder":
        os.chmod(cache.disk.dir, 0o777)
    else:
        secret.unlink()
        (os.symlink if how == "symlink" else os.link)(known, secret)
    restarted, _ = make_cache(tmp_path)
    reason = {"symlink": "symbolic links", "hard link": "2 links", "shared folder": "folder is not private"}[how]
    assert not restarted.sealer.usable() and reason in restarted.sealer.off_reason
    _, event = restarted.get(mesh, "sweep")
    assert event.tier == "disk" and checks == [True, True]
