"""Batched job expansion and farm admission (rayfarm.queue.jobs), on real Redis."""

import pytest

from rayfarm import queue as q
from rayfarm.errors import QueueError
from rayfarm.kernels.settings import RenderSettings
from rayfarm.redisconn import connect
from rayfarm.scheduler.service import tile_payloads
from rayfarm.scheduler.submit import submit_job
from tests.scheduler.farm_helpers import StandInRenderer, make_job, run_farm


def _submitted(redis_url, tmp_path, frames="1-3"):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, frames=frames))
    [(entry_id, taken)] = [(e, j) for e, j in farm.take_submitted("s0")]
    assert taken == job_id
    meta = farm.job(job_id)
    payloads = tile_payloads(meta["frames"], RenderSettings.from_dict(meta["settings"]))
    return farm, job_id, entry_id, payloads


def _entries(farm, job_id):
    return [q.decode(fields[b"tile"]) for _, fields in farm.r.xrange(q.tiles_stream(job_id))]


def test_expansion_in_batches_queues_every_tile_once(redis_url, tmp_path):
    farm, job_id, entry_id, payloads = _submitted(redis_url, tmp_path)
    assert len(payloads) == 18
    assert farm.expand(job_id, entry_id, payloads, {"tiles_per_frame": 6}, batch=5)
    assert _entries(farm, job_id) == payloads
    assert farm.state(job_id) == q.QUEUED and int(farm.r.hget(q.job_key(job_id), "expanded")) == 18


def test_a_scheduler_dying_mid_expansion_leaves_no_duplicate(redis_url, tmp_path):
    """The first scheduler adds one batch and dies; the one that takes over resumes after it.
    Until the job is queued, no worker can take its tiles."""
    farm, job_id, entry_id, payloads = _submitted(redis_url, tmp_path)
    stream = q.tiles_stream(job_id)
    q.ensure_group(farm.r, stream, q.WORKERS_GROUP)
    assert farm._expand_batch(job_id, stream, payloads, 0, 7) == 7
    assert farm.state(job_id) == q.SUBMITTED and farm.claim_next([job_id], "w") is None
    assert farm.expand(job_id, entry_id, payloads, {"tiles_per_frame": 6}, batch=4)
    assert _entries(farm, job_id) == payloads  # 18 entries, each once, in order
    # a late batch from the dead scheduler's view of the old count adds nothing
    assert farm._expand_batch(job_id, stream, payloads, 0, 7) is None
    assert len(_entries(farm, job_id)) == 18


def test_admission_refuses_a_job_past_the_farm_cap(redis_url, tmp_path):
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, name="a", frames="1-3"))  # 18 tiles to render
    assert farm.unfinished_tiles() == 18
    with pytest.raises(QueueError, match="18 tiles to render.*MAX_QUEUED_TILES"):
        farm.check_admission(10, cap=20)
    farm.check_admission(2, cap=20)
    run_farm(redis_url, [job_id], [StandInRenderer()], tmp_path)
    assert farm.unfinished_tiles() == 0
    farm.check_admission(20, cap=20)
