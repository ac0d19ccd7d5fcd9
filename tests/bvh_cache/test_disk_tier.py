"""The disk tier never fails a tile: unusable cache dirs, I/O errors, read-only and full disks.

Real files and real mounts: a ``--cache-dir`` under a regular file, a read-only bind
mount (as root a chmod does not stop writes) and a tiny full tmpfs. Mounting needs
root and mount permission; where it is missing those tests skip with the reason. The
cache must answer every ``get`` (from memory, Redis or a build), warn once with the
directory and the error, and go on without the disk tier.
"""

import errno
import logging

import pytest

from rayfarm.bvh_cache.disk_tier import DiskTier, check_cache_dir
from rayfarm.errors import SetupError
from tests.bvh_cache.cache_worker import random_mesh
from tests.bvh_cache.test_cache import make_cache
from tests.scheduler.mounts import _mount, small_tmpfs

LOGGER = "rayfarm.bvh_cache.cache"


def disk_warnings(caplog):
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and "disk tier" in r.getMessage()]


def test_cache_dir_under_a_regular_file_costs_no_tile(tmp_path, client, caplog):
    """The issue's case: NotADirectoryError on load used to fail every tile."""
    (tmp_path / "file").write_text("x")
    bad = tmp_path / "file" / "cache"
    a, b = random_mesh(200, seed=1), random_mesh(250, seed=2)
    cache, build = make_cache(tmp_path, "unused", client=client)
    cache.disk = DiskTier(bad)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert cache.get(a, "sweep")[1].tier == "built"
        assert cache.get(b, "sweep")[1].tier == "built"
        cache.flush()
        assert cache.get(a, "sweep")[1].tier == "memory"
        assert cache.held_keys_by_tier()["disk"] == []
    (message,) = disk_warnings(caplog)  # once, naming the directory and the error
    assert str(bad / "bvh") in message and "Not a directory" in message
    assert isinstance(cache.disk_error, NotADirectoryError)
    # Redis still works: a second worker with the same bad directory gets it from there
    other, build2 = make_cache(tmp_path, "unused2", client=client)
    other.disk = DiskTier(bad)
    assert other.get(a, "sweep")[1].tier == "redis" and build2.calls == []


@pytest.mark.parametrize("code", [errno.EIO, errno.EACCES])
def test_an_io_error_on_load_turns_the_disk_tier_off(tmp_path, monkeypatch, caplog, code):
    """EIO and permission errors (root ignores chmod, so they are injected here)."""
    mesh = random_mesh(200, seed=3)
    cache, build = make_cache(tmp_path)

    def failing_load(key):
        raise OSError(code, "injected", str(cache.disk.path(key)))

    monkeypatch.setattr(cache.disk, "load_owned", failing_load)  # what the cache reads with
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert cache.get(mesh, "sweep")[1].tier == "built"
        assert cache.get(random_mesh(210, seed=4), "sweep")[1].tier == "built"
    cache.flush()
    assert len(disk_warnings(caplog)) == 1 and cache.disk_error.errno == code
    assert cache.disk.keys() == []  # off: nothing more is written there either


@pytest.fixture
def read_only_dir(tmp_path):
    """A cache directory holding one entry, then bind-mounted read-only over itself."""
    root = tmp_path / "ro"
    with small_tmpfs(root, 4 * 2**20):
        mesh = random_mesh(200, seed=5)
        cache, _ = make_cache(tmp_path, "ro")
        cache.get(mesh, "sweep")
        cache.flush()
        try:
            _mount(["-o", "remount,ro", str(root)])
        except OSError as exc:
            pytest.skip(f"cannot remount read-only here: {exc}")
        yield root, mesh


def test_read_only_cache_dir_serves_its_entries_and_costs_no_tile(tmp_path, read_only_dir, caplog):
    root, mesh = read_only_dir
    cache, build = make_cache(tmp_path, "ro")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert cache.get(mesh, "sweep")[1].tier == "disk"  # touching its mtime fails: still a hit
        assert cache.get(random_mesh(220, seed=6), "sweep")[1].tier == "built"
        assert cache.get(random_mesh(230, seed=7), "sweep")[1].tier == "built"
        cache.flush()
    (message,) = disk_warnings(caplog)
    assert "Read-only file system" in message and str(root / "bvh") in message
    with pytest.raises(SetupError, match="write failed.*Read-only file system"):
        check_cache_dir(root)


def test_full_cache_disk_warns_once_and_costs_no_tile(tmp_path, caplog):
    root = tmp_path / "full"
    with small_tmpfs(root, 64 * 1024) as fs:
        fs.fill(leave=0)
        cache, build = make_cache(tmp_path, "full")
        with caplog.at_level(logging.WARNING, logger=LOGGER):
            for seed in (8, 9, 10):
                assert cache.get(random_mesh(400, seed=seed), "sweep")[1].tier == "built"
                cache.flush()
        (message,) = disk_warnings(caplog)
        assert "No space left" in message
        folder = root / "bvh"
        assert not (folder.exists() and [p for p in folder.iterdir() if p.suffix == ".tmp"])  # no leftovers
        with pytest.raises(SetupError, match="No space left"):
            check_cache_dir(root)


def test_check_cache_dir(tmp_path):
    folder = check_cache_dir(tmp_path / "new" / "cache")
    assert folder == tmp_path / "new" / "cache" / "bvh" and list(folder.iterdir()) == []  # probe removed
    (tmp_path / "file").write_text("x")
    with pytest.raises(SetupError, match=r"cache.bvh is not usable \(create failed: .*Not a directory"):
        check_cache_dir(tmp_path / "file" / "cache")


def test_check_cache_dir_message_is_one_line_for_the_cli(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SetupError) as caught:
        check_cache_dir(tmp_path / "file")
    assert "\n" not in str(caught.value) and "--cache-dir" in str(caught.value)
