"""The leases a worker holds and its heartbeat (rayfarm.worker.loop.Worker.beat_now), on
real Redis: a lease taken from the worker is reported, one the worker itself has just
ended (stored, requeued) is not. The demo logged "taken over" for tiles its own finisher
had stored while a heartbeat was extending them."""

import logging

from rayfarm import queue as q
from rayfarm.kernels.settings import Tile
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from rayfarm.tileformat import encode_tile
from rayfarm.worker.loop import Worker
from tests.scheduler.farm_helpers import StandInRenderer, connect, make_job, reference_downsample, standin_pixels

TAKEN = "was taken over"


def _holding(redis_url, tmp_path):
    """A worker holding the first tile of a one-frame job."""
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames="1"))
    Scheduler(connect(redis_url), out_root=tmp_path).step()
    worker = Worker(connect(redis_url), StandInRenderer(), worker_id="w", poll_s=0.01, downsample=reference_downsample)
    claim = worker.next_claim()
    assert claim is not None and claim.entry_id in worker.held
    return farm, worker, claim


def test_a_lease_the_reaper_took_is_reported(redis_url, tmp_path, caplog):
    farm, worker, claim = _holding(redis_url, tmp_path)
    farm.requeue(claim, error="lease expired")  # what the scheduler's reaper does to an expired lease
    with caplog.at_level(logging.WARNING, logger="rayfarm.worker"):
        worker.beat_now()
    assert f"lease on {claim.tile_id} of {claim.job_id} {TAKEN}" in caplog.text


def test_a_lease_the_worker_is_storing_is_not_reported(redis_url, tmp_path, caplog):
    """Stored (acknowledged) and not yet released: the heartbeat's extend finds it gone."""
    farm, worker, claim = _holding(redis_url, tmp_path)
    meta = farm.job(claim.job_id)
    t = claim.tile
    rgba = standin_pixels(meta, t["frame"], Tile(t["x0"], t["y0"], t["w"], t["h"]))
    blob = encode_tile(reference_downsample(rgba, int(meta["settings"]["supersampling"])), {})
    worker.settle(claim)  # what the finisher does before its store
    farm.store(claim, blob, int(meta["tiles_per_frame"]), 0, 0.0)
    assert farm.extend(claim, worker.id) is False  # gone from Redis: acknowledged by the store
    with caplog.at_level(logging.WARNING, logger="rayfarm.worker"):
        worker.beat_now()
    assert TAKEN not in caplog.text
    worker.release(claim)
    assert claim.entry_id not in worker.held and claim.entry_id not in worker.settling
