"""A worker's early BVH read (Worker(early_bvh=True), issue 15 "Time to first tile") on
real Redis with the real renderer: the BVH entry the farm learned for the scene is read
on a thread while the blobs are decoded. It renders exactly what the plain path renders,
and a damaged entry read that way is still discarded, logged and rebuilt."""

import logging
import threading

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.kernels.settings import Tile
from rayfarm.scene.jobspec import parse_job
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker.loop import Worker
from rayfarm.worker.renderer import OpenCLRenderer
from tests.scheduler.farm_helpers import connect, job_data


def _grid_obj(path, n=24):
    """An OBJ of an n x n waved grid (2 n^2 triangles): a tree with some depth."""
    xs = np.linspace(-1.0, 1.0, n + 1)
    lines = [f"v {x:.5f} {0.1 * np.sin(5 * x) * np.cos(4 * z):.5f} {z:.5f}" for z in xs for x in xs]
    for r in range(n):
        for c in range(n):
            a = r * (n + 1) + c + 1
            lines += [f"f {a} {a + 1} {a + n + 2}", f"f {a} {a + n + 2} {a + n + 1}"]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def job(redis_url, tmp_path):
    """(farm, meta) of a one-frame job on the grid, stored in Redis."""
    _grid_obj(tmp_path / "grid.obj")
    farm = q.FarmQueue(connect(redis_url))
    spec = parse_job(job_data(mesh="grid.obj", frames="1"), base_dir=tmp_path, out_root=tmp_path)
    return farm, farm.job(submit_job(farm, spec))


def _prepare_and_render(redis_url, cache_dir, meta, early_bvh):
    """A fresh worker's prepare and first tile: (rgba, Prepared)."""
    renderer = OpenCLRenderer(cache_dir=cache_dir, redis_client=connect(redis_url))
    worker = Worker(connect(redis_url), renderer, worker_id=f"w-{cache_dir.name}", scene_cache_dir=cache_dir,
                    early_bvh=early_bvh)
    prepared = worker.prepare(meta, 1)
    rgba, _ = renderer.render(prepared.handle, meta, 1, Tile(0, 0, 24, 16))  # the whole frame
    renderer.cache.flush()
    worker.scenes.flush()
    return rgba, prepared


def _no_early_threads():
    return not [t for t in threading.enumerate() if t.name.startswith("bvh-early")]


def test_the_early_read_renders_what_the_plain_path_renders(redis_url, tmp_path, job):
    farm, meta = job
    built, first = _prepare_and_render(redis_url, tmp_path / "first", meta, early_bvh=True)
    assert first.bvh_source == "built" and "bvh_early" not in first.stages  # nothing learned yet
    assert farm.known_bvh_key(meta["bvh_field"])[0] == first.bvh_key
    plain, sequential = _prepare_and_render(redis_url, tmp_path / "plain", meta, early_bvh=False)
    early, overlapped = _prepare_and_render(redis_url, tmp_path / "early", meta, early_bvh=True)
    assert (sequential.bvh_source, overlapped.bvh_source) == ("redis", "redis")
    assert "bvh_early" in overlapped.stages and "bvh_early" not in sequential.stages
    assert overlapped.bvh_key == sequential.bvh_key == first.bvh_key
    assert overlapped.bvh_counters["hits_redis"] == 1 and overlapped.bvh_counters["builds"] == 0
    np.testing.assert_array_equal(early, plain)
    np.testing.assert_array_equal(early, built)
    assert 0.0 < float(early[..., :3].mean()) < 1.0 and _no_early_threads()
    again, from_disk = _prepare_and_render(redis_url, tmp_path / "early", meta, early_bvh=True)
    assert from_disk.bvh_source == "disk" and "bvh_early" in from_disk.stages
    np.testing.assert_array_equal(again, plain)


def test_a_damaged_entry_read_early_is_discarded_and_rebuilt(redis_url, tmp_path, job, caplog):
    farm, meta = job
    clean, first = _prepare_and_render(redis_url, tmp_path / "first", meta, early_bvh=True)
    name = q.bvh_entry_key(first.bvh_key)
    chunk = bytearray(farm.r.hget(name, "c0"))
    chunk[len(chunk) // 2] ^= 0x10
    farm.r.hset(name, "c0", bytes(chunk))
    with caplog.at_level(logging.WARNING, logger="rayfarm.bvh_cache.cache"):
        rgba, prepared = _prepare_and_render(redis_url, tmp_path / "early", meta, early_bvh=True)
    assert prepared.bvh_source == "built" and "bvh_early" in prepared.stages
    assert prepared.bvh_counters["corrupt_discarded"] == 1 and prepared.bvh_counters["builds"] == 1
    assert f"discarding corrupt redis entry {first.bvh_key}" in caplog.text and "digest mismatch" in caplog.text
    np.testing.assert_array_equal(rgba, clean)
    assert bytes(farm.r.hget(name, "c0")) != bytes(chunk)  # a sound entry was published again
    assert _no_early_threads()
