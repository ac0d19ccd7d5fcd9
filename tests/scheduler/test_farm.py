"""The farm end to end with a numpy stand-in renderer (tests/scheduler/farm_helpers.py):
frames match a single-process render, tiling and worker count do not change them,
poison tiles die and retry, cancel and priorities, bad specs, corrupt scene blobs."""

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.scheduler.service import MIN_AFFINITY_S, Scheduler
from rayfarm.scheduler.submit import submit_job
from rayfarm.worker.loop import Worker
from tests.scheduler.farm_helpers import (
    StandInRenderer,
    connect,
    make_job,
    npy_writer,
    reference_downsample,
    run_farm,
    standin_reference,
    write_scene,
)


def _frames(out_root, name, frames):
    return {f: np.load(out_root / "out" / name / f"f_{f:04d}.npy") for f in frames}


def _submit(url, tmp_path, max_attempts=3, **kw):
    farm = q.FarmQueue(connect(url))
    job = make_job(tmp_path, **kw)
    return farm, submit_job(farm, job, max_attempts=max_attempts), job


def test_three_frames_equal_the_single_process_render(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path)
    run_farm(redis_url, [job_id], [StandInRenderer()], tmp_path)
    meta = farm.job(job_id)
    got = _frames(tmp_path, "t", job.frames)
    for f in job.frames:
        assert np.array_equal(got[f], standin_reference(meta, f)), f
    p = farm.progress(job_id)
    assert (p["state"], p["frames_done"], p["tiles_done"], p["dead"]) == (q.DONE, 3, 18, 0)
    # Results are deleted once their frame is written.
    assert not list(farm.r.scan_iter(match=f"{q.PREFIX}:job:{job_id}:tile:*"))


@pytest.mark.parametrize("tile,workers", [(16, 1), (64, 2), (4096, 1), (16, 2)])
def test_tiling_and_worker_count_do_not_change_the_frames(redis_url, tmp_path, tile, workers):
    farm, job_id, job = _submit(redis_url, tmp_path, frames="1-2", width=72, height=40, tile=tile)
    run_farm(redis_url, [job_id], [StandInRenderer() for _ in range(workers)], tmp_path)
    meta = farm.job(job_id)
    for f, img in _frames(tmp_path, "t", job.frames).items():
        assert np.array_equal(img, standin_reference(meta, f))


def test_two_schedulers_write_each_frame_once(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path, frames="1-4")
    scheds, _ = run_farm(redis_url, [job_id], [StandInRenderer(), StandInRenderer()], tmp_path, schedulers=2)
    written = sorted(f for s in scheds for (_, f, _) in s.written)
    assert written == job.frames
    stores = farm.r.hvals(q.stores_key(job_id))
    assert len(stores) == 24 and all(int(v) == 1 for v in stores)


def test_poison_tile_is_dead_lettered_others_finish_and_retry_requeues(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path)
    poisoned = StandInRenderer(poison={(2, 1)})
    run_farm(redis_url, [job_id], [poisoned], tmp_path)
    p = farm.progress(job_id)
    assert (p["state"], p["frames_done"], p["dead"]) == (q.INCOMPLETE, 2, 1)
    dead = farm.dead_tiles(job_id)
    assert list(dead) == ["2:1"] and dead["2:1"]["attempts"] == 3
    assert "poisoned tile 2:1" in dead["2:1"]["error"]
    assert not (tmp_path / "out" / "t" / "f_0002.npy").exists()
    assert farm.retry(job_id) == 1
    assert farm.state(job_id) == q.QUEUED
    run_farm(redis_url, [job_id], [StandInRenderer()], tmp_path)
    assert farm.state(job_id) == q.DONE
    img = np.load(tmp_path / "out" / "t" / "f_0002.npy")
    assert np.array_equal(img, standin_reference(farm.job(job_id), 2))


def test_cancel_stops_the_job_at_a_tile_boundary(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path)
    Scheduler(connect(redis_url), out_root=tmp_path).step()  # expand
    renderer = StandInRenderer(delay_s=0.05)
    worker = Worker(connect(redis_url), renderer, worker_id="w", poll_s=0.01, downsample=reference_downsample)
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    while farm.progress(job_id)["tiles_done"] < 2:
        time.sleep(0.01)
    assert farm.cancel(job_id)
    rendered_at_cancel = len(renderer.rendered)
    time.sleep(0.4)
    worker.stop.set()
    t.join(5)
    assert len(renderer.rendered) <= rendered_at_cancel + 1  # at most the tile in flight
    p = farm.progress(job_id)
    assert p["state"] == q.CANCELLED and p["queued"] == 0 and p["running"] == 0
    assert not farm.r.exists(q.tiles_stream(job_id))
    assert not list(farm.r.scan_iter(match=f"{q.PREFIX}:job:{job_id}:tile:*"))


def test_higher_priority_tiles_go_first(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    low = submit_job(farm, make_job(tmp_path, name="low", priority=10))
    high = submit_job(farm, make_job(tmp_path, name="high", priority=90))
    Scheduler(connect(redis_url), out_root=tmp_path).step()  # both queued before any worker
    renderer = StandInRenderer()
    run_farm(redis_url, [low, high], [renderer], tmp_path)
    order = [job for job, *_ in renderer.rendered]
    assert order == [high] * 18 + [low] * 18


def test_a_second_job_on_a_prepared_scene_counts_a_memory_hit_not_a_build(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    first = submit_job(farm, make_job(tmp_path, name="first", frames="1"))
    second = submit_job(farm, make_job(tmp_path, name="second", frames="1"))
    _, (worker,) = run_farm(redis_url, [first, second], [StandInRenderer()], tmp_path)
    a, b = farm.progress(first)["bvh"], farm.progress(second)["bvh"]
    assert a.get("builds") == 1 and a.get("hits_memory", 0) == 0
    assert b.get("builds", 0) == 0 and b.get("hits_memory") == 1  # the worker's own prepared scene
    assert worker.counters["bvh_builds"] == 1 and worker.counters["bvh_hits_memory"] == 1


def test_bad_spec_is_rejected_with_every_problem_and_nothing_queued(redis_url, tmp_path):
    write_scene(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[job]\nname = "bad"\nframes = "1-3"\ncolour = 1\n'
        '[scene]\nmesh = "missing.obj"\n'
        '[render]\nwidth = 0\nsamples = -2\n'
        '[camera]\nkeys = [{ frame = 1, position = [0.0, 1.0, 3.0], look_at = [0.0, 0.0, 0.0] }]\n'
    )
    proc = subprocess.run([sys.executable, "-m", "rayfarm.cli", "submit", str(bad), "--redis", redis_url],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    for word in ("colour", "missing.obj", "width", "samples", "frame"):
        assert word in proc.stderr, (word, proc.stderr)
    assert connect(redis_url).dbsize() == 0


def test_corrupt_scene_blob_is_detected_and_never_rendered(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path, frames="1", max_attempts=2)
    scene_key = q.scene_key(farm.job(job_id)["scene"])
    blob = bytearray(farm.r.hget(scene_key, "c0"))  # the blob's one chunk (rayfarm.queue.scenes)
    blob[len(blob) // 2] ^= 0x01
    farm.r.hset(scene_key, "c0", bytes(blob))
    renderer = StandInRenderer()
    run_farm(redis_url, [job_id], [renderer], tmp_path)
    assert renderer.rendered == []
    p = farm.progress(job_id)
    # a permanent error (rayfarm.failure): the job fails at once with the reason, no tile
    # attempts are burned and nothing is dead-lettered
    assert p["state"] == q.FAILED and p["dead"] == 0 and p["tiles_done"] == 0
    assert "CacheIntegrityError" in p["failure"] and "corrupt" in p["failure"], p["failure"]


def test_affinity_leaves_a_scene_to_the_worker_holding_its_bvh(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    first = submit_job(farm, make_job(tmp_path, name="first", frames="1"))
    holder = StandInRenderer()
    _, (w0,) = run_farm(redis_url, [first], [holder], tmp_path)
    # The holder's key is learned; a second job on the same scene gets an affinity window.
    holder_worker = Worker(connect(redis_url), holder, worker_id="holder", poll_s=0.01,
                           downsample=reference_downsample)
    holder_worker.prepared.update(w0.prepared)
    holder_worker.beat_now()
    second = submit_job(farm, make_job(tmp_path, name="second", frames="1-2"))
    now = time.time()
    Scheduler(connect(redis_url), out_root=tmp_path, clock=lambda: now).step()
    meta = farm.job(second)
    assert meta["bvh_key"] in holder_worker.held_keys()
    assert meta["affinity_until"] >= now + MIN_AFFINITY_S
    before = meta["affinity_until"] - 0.5
    other = Worker(connect(redis_url), StandInRenderer(), worker_id="other", clock=lambda: before,
                   downsample=reference_downsample)
    assert not other.may_take(meta) and holder_worker.may_take(meta)
    assert other.next_claim() is None  # leaves it to the holder inside the window
    later = Worker(connect(redis_url), StandInRenderer(), worker_id="later",
                   clock=lambda: meta["affinity_until"] + 0.01, downsample=reference_downsample)
    assert later.may_take(meta)  # after about one build time anyone helps


def test_a_damaged_tile_result_is_rendered_again_never_written(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path, frames="1")
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=npy_writer)
    sched.step()
    renderer = StandInRenderer()
    worker = Worker(connect(redis_url), renderer, worker_id="w", poll_s=0.01, downsample=reference_downsample)
    worker.run(max_tiles=6)
    worker.stop.clear()
    key = q.tile_result_key(job_id, "1:4")
    blob = bytearray(farm.r.get(key))
    blob[-5] ^= 0x10
    farm.r.set(key, bytes(blob))
    sched.step()
    assert not (tmp_path / "out" / "t" / "f_0001.npy").exists()
    assert farm.progress(job_id)["queued"] == 1  # only the damaged tile
    run_farm(redis_url, [job_id], [renderer], tmp_path)
    assert np.array_equal(np.load(tmp_path / "out" / "t" / "f_0001.npy"), standin_reference(farm.job(job_id), 1))
    assert sum(1 for r in renderer.rendered if (r[2], r[3]) == (8, 8)) == 2  # tile 4 rendered twice


def test_a_frame_is_written_as_soon_as_its_last_tile_lands(redis_url, tmp_path):
    farm, job_id, job = _submit(redis_url, tmp_path)
    sched = Scheduler(connect(redis_url), out_root=tmp_path, write_frame=npy_writer)
    sched.step()
    worker = Worker(connect(redis_url), StandInRenderer(), worker_id="w", poll_s=0.01,
                    downsample=reference_downsample)
    worker.run(max_tiles=6)  # exactly frame 1's tiles (tiles are queued frame by frame)
    sched.step()
    p = farm.progress(job_id)
    assert (p["frames_done"], p["tiles_done"], p["queued"]) == (1, 6, 12)
    assert np.array_equal(np.load(tmp_path / "out" / "t" / "f_0001.npy"), standin_reference(farm.job(job_id), 1))
    assert not (tmp_path / "out" / "t" / "f_0002.npy").exists()
