"""Retention: what the farm keeps in Redis, for how long, and ``rayfarm gc`` that collects it.

The policy (every number here; ``rayfarm gc`` takes overrides):

* **Running jobs are never collected.** A job in state submitted or queued keeps
  everything, however old.
* **Settled jobs** (done, incomplete, cancelled, failed) are kept
  :data:`JOB_RETENTION_S` (30 days) after they settled, so ``status`` and ``retry``
  still work; then every key of the job goes (its hash, streams, per-tile hashes,
  stored tile results, frame sets, counters) and it leaves the job list and the
  output-path index. A done job's per-tile audit hashes already expire after a week.
  Its event log (``rayfarm logs``) goes with the rest; the log's own TTL
  (:data:`~rayfarm.queue.keys.EVENTS_TTL_S`, renewed by every event) drops one a late
  worker wrote after the job was collected.
* **Scene blobs** go when no remaining job names them and they were last stored more
  than :data:`SCENE_GRACE_S` (1 hour) ago (a submit in progress stores its blobs
  before its job record). A scene is one key, its chunks and manifest together
  (:mod:`rayfarm.queue.scenes`); the chunks of a submit that died before publishing
  its manifest go the same way, since a put records the scene before its first chunk.
* **BVH entries in Redis** (the cache's shared tier) go when no client read or wrote
  them for :data:`BVH_IDLE_S` (7 days), by Redis's own per-key idle time; a worker
  that needs one again rebuilds it once for the farm.
* Tile results are deleted as soon as their frame is written, and at cancel.
"""

from dataclasses import dataclass, field

import redis

from rayfarm.queue.codec import decode, text
from rayfarm.queue.jobs import SETTLED_STATES
from rayfarm.queue.keys import (  # noqa: F401 - JOB_RETENTION_S is this policy's, defined with the keys
    JOB_RETENTION_S, bvh_entry_pattern, job_key, job_keys_pattern, jobs_key, outputs_index_key, scene_key,
    scenes_seen_key,
)

SCENE_GRACE_S = 3600.0
BVH_IDLE_S = 7 * 24 * 3600


@dataclass
class GcReport:
    """What one collection removed (or would remove, dry run)."""

    jobs: list = field(default_factory=list)
    scenes: list = field(default_factory=list)
    bvh_entries: list = field(default_factory=list)
    keys_deleted: int = 0

    def summary(self) -> str:
        """One line for the CLI."""
        return (f"{len(self.jobs)} job(s), {len(self.scenes)} scene blob(s), {len(self.bvh_entries)} BVH entr(ies); "
                f"{self.keys_deleted} key(s)")


def collectable_jobs(farm, now: float, job_retention_s: float = JOB_RETENTION_S) -> list:
    """Ids of settled jobs whose retention has passed (never a running job)."""
    out = []
    for job_id in farm.job_ids():
        state, settled_at = farm.r.hmget(job_key(job_id), "state", "settled_at")
        state = text(state)
        if state not in SETTLED_STATES:
            continue
        if settled_at is not None and now - float(settled_at) >= job_retention_s:
            out.append(job_id)
    return out


def _job_scenes(farm, job_id: str) -> set:
    """The scene blob hashes a job's metadata names."""
    raw_layout, raw_scene = farm.r.hmget(job_key(job_id), "scene_layout", "scene")
    layout = decode(raw_layout)
    hashes = set(layout["meshes"]) if layout else set()
    if raw_scene is not None:
        hashes.add(decode(raw_scene))
    return hashes


def _delete_job(farm, job_id: str, dry_run: bool) -> int:
    """Every key of one job, its list entry and its output-path claims; returns keys deleted."""
    keys = [job_key(job_id)] + [text(k) for k in farm.r.scan_iter(match=job_keys_pattern(job_id), count=500)]
    owned = [text(base) for base, owner in farm.r.hgetall(outputs_index_key()).items() if text(owner) == job_id]
    if dry_run:
        return len(keys)
    pipe = farm.r.pipeline(transaction=False)
    for start in range(0, len(keys), 500):
        pipe.delete(*keys[start:start + 500])
    pipe.zrem(jobs_key(), job_id)
    if owned:
        pipe.hdel(outputs_index_key(), *owned)
    pipe.execute()
    return len(keys)


def collect(farm, now: float = None, job_retention_s: float = JOB_RETENTION_S, scene_grace_s: float = SCENE_GRACE_S,
            bvh_idle_s: float = BVH_IDLE_S, dry_run: bool = False) -> GcReport:
    """Collect what the policy (module doc) lets go; ``now`` defaults to the farm's clock."""
    now = farm.clock() if now is None else now
    report = GcReport()
    for job_id in collectable_jobs(farm, now, job_retention_s):
        report.keys_deleted += _delete_job(farm, job_id, dry_run)
        report.jobs.append(job_id)
    kept = set()
    for job_id in farm.job_ids():
        if job_id not in report.jobs:
            kept |= _job_scenes(farm, job_id)
    for raw, seen in farm.r.zrange(scenes_seen_key(), 0, -1, withscores=True):
        digest = text(raw)
        if digest in kept or now - float(seen) < scene_grace_s:
            continue
        report.scenes.append(digest)
        if not dry_run:
            farm.r.delete(scene_key(digest))
            farm.r.zrem(scenes_seen_key(), digest)
    for raw in farm.r.scan_iter(match=bvh_entry_pattern(), count=500):
        name = text(raw)
        try:
            idle = farm.r.object("idletime", name)
        except redis.ResponseError:  # an LFU maxmemory-policy keeps no idle times: keep the entry
            continue
        if idle is not None and float(idle) >= bvh_idle_s:
            report.bvh_entries.append(name)
            if not dry_run:
                farm.r.delete(name)
    report.keys_deleted += 0 if dry_run else len(report.scenes) + len(report.bvh_entries)
    return report
