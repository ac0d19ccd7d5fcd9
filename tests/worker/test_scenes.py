"""A worker's scene blobs (rayfarm.worker.scenes), on real Redis: the memory limit before
any chunk is read, disk copies that spare Redis, corrupt copies discarded and refetched."""

import hashlib
import logging
import threading

import pytest

from rayfarm import queue as q
from rayfarm.errors import CacheIntegrityError, TooSmallError
from rayfarm.limits import WORKER_BYTES_PER_TRIANGLE
from rayfarm.queue.scenes import manifest_for
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker import scenes
from rayfarm.worker.loop import Worker
from tests.scheduler.farm_helpers import StandInRenderer, connect, make_job, run_farm


def _job(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"))
    return farm, farm.job(job_id)


def _drop_chunks(farm, scene_hash):
    """Delete a scene's chunks, keep its manifest: any chunk read now fails."""
    name = q.scene_key(scene_hash)
    fields = [f for f in farm.r.hkeys(name) if f != b"meta"]
    farm.r.hdel(name, *fields)


def _worker(redis_url, cache_dir, **kw):
    return Worker(connect(redis_url), StandInRenderer(), worker_id="w", scene_cache_dir=cache_dir, **kw)


def test_a_second_worker_with_the_scene_on_disk_reads_no_chunk_from_redis(redis_url, tmp_path):
    farm, meta = _job(redis_url, tmp_path)
    first = _worker(redis_url, tmp_path / "cache")
    handle = first.prepare(meta, 1).handle
    assert (first.counters["scene_fetches_redis"], first.counters["scene_hits_disk"]) == (1, 0)
    first.scenes.flush()  # the copy is written in the background
    assert (tmp_path / "cache" / "scenes" / f"{meta['scene']}.rfscene").exists()
    _drop_chunks(farm, meta["scene"])
    second = _worker(redis_url, tmp_path / "cache")  # a fresh worker: nothing in memory
    assert second.prepare(meta, 1).handle == handle  # the same verified bytes
    assert (second.counters["scene_fetches_redis"], second.counters["scene_hits_disk"]) == (0, 1)
    without_disk = _worker(redis_url, None)
    with pytest.raises(CacheIntegrityError, match="chunk 0 of 1 is missing"):  # so nothing came from Redis above
        without_disk.prepare(meta, 1)


def test_a_corrupt_disk_copy_is_discarded_with_a_log_line_and_fetched_again(redis_url, tmp_path, caplog):
    farm, meta = _job(redis_url, tmp_path)
    first = _worker(redis_url, tmp_path / "cache")
    first.prepare(meta, 1)
    first.scenes.flush()
    path = tmp_path / "cache" / "scenes" / f"{meta['scene']}.rfscene"
    good = path.read_bytes()
    damaged = bytearray(good)
    damaged[len(damaged) // 2] ^= 0x01
    path.write_bytes(bytes(damaged))
    worker = _worker(redis_url, tmp_path / "cache")
    with caplog.at_level(logging.WARNING, logger="rayfarm.worker"):
        worker.prepare(meta, 1)
    assert f"scene {meta['scene'][:12]} on disk: chunk 0 of 1 does not match" in caplog.text
    assert "fetching the scene from Redis again" in caplog.text
    assert worker.counters["scene_fetches_redis"] == 1 and worker.counters["scene_disk_discarded"] == 1
    worker.scenes.flush()
    assert path.read_bytes() == good  # the fresh copy replaced it


def test_a_scene_over_every_workers_memory_fails_the_job_before_any_chunk_is_read(redis_url, tmp_path):
    farm, meta = _job(redis_url, tmp_path)
    _drop_chunks(farm, meta["scene"])  # a fetch would fail with "missing": the check comes first
    renderer = StandInRenderer()
    _, (worker,) = run_farm(redis_url, [meta["id"]], [renderer], tmp_path, worker_kw={"available_memory": lambda: 100})
    p = farm.progress(meta["id"])
    assert p["state"] == q.FAILED and p["dead"] == 0 and renderer.rendered == []
    manifest = farm.scene_manifest(meta["scene"])
    assert "every live worker (1) is blocklisted for this job or too small for it" in p["failure"], p["failure"]
    assert f"scene {meta['scene'][:12]}: 3 triangles in" in p["failure"], p["failure"]
    assert f"need about {scenes.peak_bytes(manifest) / 2**30:.2f} GiB" in p["failure"]
    assert "WORKER_BYTES_PER_TRIANGLE" in p["failure"] and "over the 0.00 GiB this worker has available" in p["failure"]
    # too small is not a fault: nothing counted toward its quarantine
    assert worker.unfit == {meta["id"]} and worker.blocklisted == set() and not worker.quarantined


def test_a_scene_too_big_for_one_worker_is_rendered_by_a_bigger_one(redis_url, tmp_path):
    """The small worker hands its tile back uncounted and leaves the job; the big one
    renders every tile, each stored once, on its first counted attempt."""
    farm, meta = _job(redis_url, tmp_path)
    small_has_a_tile = threading.Event()  # the small worker asks its memory only once it holds a tile

    def small_memory():
        small_has_a_tile.set()
        return 100

    class WaitsForTheSmallWorker(StandInRenderer):
        """Renders only once the small worker holds a tile: else the big one may finish the
        job before the small one claims anything, and there is nothing to test."""

        def render(self, *args):
            assert small_has_a_tile.wait(30), "the small worker never claimed a tile"
            return super().render(*args)

    small, big = StandInRenderer(), WaitsForTheSmallWorker()
    _, (w_small, w_big) = run_farm(redis_url, [meta["id"]], [small, big], tmp_path,
                                   worker_kws=[{"available_memory": small_memory}, {"available_memory": lambda: None}])
    p = farm.progress(meta["id"])
    assert p["state"] == q.DONE, p
    assert small.rendered == [] and len(big.rendered) == p["tiles_total"] == p["tiles_done"]
    assert len(set(big.rendered)) == len(big.rendered)  # no tile rendered twice
    assert w_small.unfit == {meta["id"]} and not w_small.quarantined and w_big.unfit == set()
    assert p["dead"] == 0


def test_the_estimate_is_the_blob_plus_the_per_triangle_peak():
    m = manifest_for(b"x" * 1000, triangles=10)
    assert scenes.peak_bytes(m) == 1000 + 10 * WORKER_BYTES_PER_TRIANGLE
    scenes.check_fits([m, m], 2 * scenes.peak_bytes(m))  # exactly at the limit: fits
    with pytest.raises(TooSmallError, match="20 triangles in 0.00 GiB need about"):
        scenes.check_fits([m, m], 2 * scenes.peak_bytes(m) - 1)
    scenes.check_fits([m], None)  # unknown memory: no check


def test_available_memory_is_read_from_the_kernel():
    available = scenes.available_memory_bytes()
    assert available is None or 0 < available < 2**50


def test_an_unwritable_cache_dir_only_costs_the_disk_copies(redis_url, tmp_path, caplog):
    farm, meta = _job(redis_url, tmp_path)
    (tmp_path / "file").write_text("not a directory")
    worker = _worker(redis_url, tmp_path / "file" / "cache")
    with caplog.at_level(logging.WARNING, logger="rayfarm.worker"):
        handle = worker.prepare(meta, 1).handle
    assert handle == hashlib.sha256(bytes(farm.get_scene(meta["scene"]))).hexdigest()
    assert "scene cache:" in caplog.text and "carrying on without it" in caplog.text
