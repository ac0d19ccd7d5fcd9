"""Jobs: the job state machine, submission, expansion into tiles, control and progress.

A job moves through :data:`TRANSITIONS` only (the one state machine); the scheduler
expands a submitted job into its tile stream in one transaction.
"""

import hashlib
import json
import re

import redis

from rayfarm.errors import CacheIntegrityError, QueueError  # noqa: F401
from rayfarm.limits import MAX_SCENE_BYTES
from rayfarm.queue.codec import decode, encode, sha256_hex, text
from rayfarm.queue.keys import (
    DONE_RETENTION_S, PREFIX, SCHEDULERS_GROUP, WORKERS_GROUP, active_key,
    attempts_key, dead_key, ensure_group, errors_key, job_bvh_key, job_key, job_seq_key, jobs_key,
    renders_key, scene_key, stores_key, submitted_stream, tiles_stream
)
from rayfarm.queue.tiles import tile_entry

# Job states and the transitions allowed between them (the one state machine).
SUBMITTED, QUEUED, DONE, INCOMPLETE, CANCELLED = "submitted", "queued", "done", "incomplete", "cancelled"
FAILED = "failed"  # a permanent error (spec, scene, output): the reason is the job's `failure`
TRANSITIONS = {
    SUBMITTED: {QUEUED, CANCELLED, FAILED},
    QUEUED: {DONE, INCOMPLETE, CANCELLED, FAILED},
    INCOMPLETE: {QUEUED, CANCELLED, FAILED},  # retry requeues the dead tiles
    DONE: set(),
    CANCELLED: {QUEUED},  # retry (resume) requeues its unfinished tiles
    FAILED: set(),
}
SETTLED_STATES = {DONE, INCOMPLETE, CANCELLED, FAILED}

# Job hash fields that FarmQueue.progress reports.
PROGRESS_FIELDS = ("state", "name", "frames_total", "frames_done", "tiles_total", "tiles_done", "rays",
                   "render_seconds", "assemble_seconds", "write_seconds", "submitted_at", "failure")


def _slug(name: str) -> str:
    """A job name made safe for ids and key names."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")[:40] or "job"


class JobsMixin:
    """FarmQueue's job operations (``self.r`` is the client)."""

    # scenes ---------------------------------------------------------------------

    def put_scene(self, blob: bytes) -> str:
        """Store a scene blob under the sha256 of its bytes, once (an intact copy is kept,
        a corrupt one replaced); return the hash."""
        if len(blob) > MAX_SCENE_BYTES:
            raise QueueError(
                f"scene blob is {len(blob) / 2**20:.0f} MiB, over the {MAX_SCENE_BYTES / 2**20:.0f} MiB cap"
            )
        digest = sha256_hex(blob)
        self._put_scene(keys=[scene_key(digest)], args=[blob, hashlib.sha1(blob).hexdigest()])
        return digest

    def get_scene(self, scene_hash: str) -> bytes:
        """The scene blob ``scene_hash``, verified against its hash."""
        blob = self.r.get(scene_key(scene_hash))
        if blob is None:
            raise QueueError(f"scene {scene_hash[:12]} is not in Redis; resubmit the job")
        actual = sha256_hex(blob)
        if actual != scene_hash:
            raise CacheIntegrityError(
                f"scene blob {scene_hash[:12]} in Redis is corrupt (its bytes hash to {actual[:12]}); "
                "resubmit the job to store it again"
            )
        return blob

    # jobs -----------------------------------------------------------------------

    def submit(self, meta: dict) -> str:
        """Record a validated job and queue it for expansion; return its id."""
        seq = int(self.r.incr(job_seq_key()))
        job_id = f"{_slug(meta['name'])}-{seq}"
        fields = {k: encode(v) for k, v in meta.items()}
        fields.update(id=encode(job_id), seq=seq, state=SUBMITTED, submitted_at=self.clock())
        fields.update(tiles_done=0, frames_done=0, rays=0, render_seconds=0.0)
        ensure_group(self.r, submitted_stream(), SCHEDULERS_GROUP)
        pipe = self.r.pipeline(transaction=True)
        pipe.hset(job_key(job_id), mapping=fields)
        pipe.zadd(jobs_key(), {job_id: seq})
        pipe.xadd(submitted_stream(), {"job": job_id})
        pipe.execute()
        return job_id

    def job(self, job_id: str) -> dict:
        """A job's metadata and counters, decoded; raises QueueError if unknown."""
        raw = self.r.hgetall(job_key(job_id))
        if not raw:
            raise QueueError(f"no job {job_id!r} in this Redis; see `rayfarm status`")
        out = {}
        for k, v in raw.items():
            k, v = text(k), text(v)
            if k in ("state",):
                out[k] = v
                continue
            try:
                out[k] = json.loads(v)
            except ValueError:
                out[k] = v
        return out

    def job_ids(self) -> list:
        """Every job id in submit order."""
        return [text(j) for j in self.r.zrange(jobs_key(), 0, -1)]

    def resolve(self, ref: str) -> str:
        """A job id from an id or a name (the latest job of that name)."""
        if self.r.exists(job_key(ref)):
            return ref
        for job_id in reversed(self.job_ids()):
            if job_id.rsplit("-", 1)[0] == _slug(ref):
                return job_id
        raise QueueError(f"no job {ref!r} in this Redis; see `rayfarm status`")

    def state(self, job_id: str):
        """The job's state string (None if it does not exist)."""
        return text(self.r.hget(job_key(job_id), "state"))

    def transition(self, job_id: str, new_state: str) -> bool:
        """Move the job to ``new_state`` if the state machine allows it from where it is."""
        allowed_from = [s for s, targets in TRANSITIONS.items() if new_state in targets]
        return bool(self._transition(keys=[job_key(job_id)], args=[new_state, *allowed_from]))

    def active_jobs(self) -> list:
        """Ids of jobs whose tiles are being rendered, in submit order."""
        return [text(j) for j in self.r.zrange(active_key(), 0, -1)]

    # expansion (scheduler) ------------------------------------------------------

    def take_submitted(self, consumer: str, count: int = 10, reclaim_idle_s: float = 60.0) -> list:
        """(entry id, job id) of submitted jobs to expand, including abandoned ones."""
        ensure_group(self.r, submitted_stream(), SCHEDULERS_GROUP)
        out = []
        _, stale, *_ = self.r.xautoclaim(
            submitted_stream(), SCHEDULERS_GROUP, consumer, int(reclaim_idle_s * 1000), "0-0", count=count
        )
        fresh = self.r.xreadgroup(SCHEDULERS_GROUP, consumer, {submitted_stream(): ">"}, count=count)
        entries = list(stale) + [e for _, es in fresh for e in es]
        for entry_id, fields in entries:
            if entry_id is None or fields is None:
                continue
            out.append((text(entry_id), text(fields[b"job"])))
        return out

    def expand(self, job_id: str, entry_id: str, tiles: list, extra: dict) -> bool:
        """Queue every tile of a submitted job in one transaction; False if not submitted.

        ``tiles`` are payload dicts; ``extra`` is merged into the job hash (totals,
        affinity). All or nothing: a scheduler dying mid-way leaves the job submitted.
        """
        stream = tiles_stream(job_id)
        ensure_group(self.r, stream, WORKERS_GROUP)
        with self.r.pipeline(transaction=True) as pipe:
            try:
                pipe.watch(job_key(job_id))
                if text(pipe.hget(job_key(job_id), "state")) != SUBMITTED:
                    pipe.unwatch()
                    self.r.xack(submitted_stream(), SCHEDULERS_GROUP, entry_id)
                    return False
                seq = pipe.hget(job_key(job_id), "seq")
                pipe.multi()
                for payload in tiles:
                    pipe.xadd(stream, tile_entry(payload))
                pipe.hset(job_key(job_id), mapping={k: encode(v) for k, v in extra.items()})
                pipe.hset(job_key(job_id), "state", QUEUED)
                pipe.zadd(active_key(), {job_id: int(seq)})
                pipe.xack(submitted_stream(), SCHEDULERS_GROUP, entry_id)
                pipe.xdel(submitted_stream(), entry_id)
                pipe.execute()
                return True
            except redis.WatchError:
                return False

    # control ----------------------------------------------------------------------

    def cancel(self, job_id: str) -> bool:
        """Cancel a job: drop its queued tiles and stored results; workers stop at the next tile."""
        if not self.transition(job_id, CANCELLED):
            return False
        pipe = self.r.pipeline(transaction=True)
        pipe.zrem(active_key(), job_id)
        pipe.delete(tiles_stream(job_id))
        pipe.execute()
        for key in self.r.scan_iter(match=f"{PREFIX}:job:{job_id}:tile:*", count=500):
            self.r.delete(key)
        for key in self.r.scan_iter(match=f"{PREFIX}:job:{job_id}:frame:*", count=500):
            self.r.delete(key)
        return True

    def dead_tiles(self, job_id: str) -> dict:
        """tile id -> {tile, error, attempts} for the dead-lettered tiles."""
        return {text(k): decode(v) for k, v in self.r.hgetall(dead_key(job_id)).items()}

    def retry(self, job_id: str) -> int:
        """Queue the dead tiles again with fresh attempt counts; return how many."""
        dead = self.dead_tiles(job_id)
        if not dead:
            return 0
        state = self.state(job_id)
        if state == CANCELLED:
            raise QueueError(f"job {job_id} was cancelled; submit it again instead")
        stream = tiles_stream(job_id)
        ensure_group(self.r, stream, WORKERS_GROUP)
        seq = self.r.hget(job_key(job_id), "seq")
        pipe = self.r.pipeline(transaction=True)
        for tid, record in dead.items():
            pipe.xadd(stream, tile_entry(record["tile"]))
            pipe.hdel(dead_key(job_id), tid)
            pipe.hdel(attempts_key(job_id), tid)
        pipe.zadd(active_key(), {job_id: int(seq)})
        pipe.execute()
        if state == INCOMPLETE:
            self.transition(job_id, QUEUED)
        return len(dead)

    def fail_job(self, job_id: str, reason: str) -> bool:
        """Fail a job for a permanent reason (it burns no tile attempts): it leaves the
        active set, its queued tiles are dropped, and ``status`` shows the reason."""
        ok = self.transition(job_id, FAILED)
        if ok:
            pipe = self.r.pipeline(transaction=False)
            pipe.hset(job_key(job_id), mapping={"failure": encode(str(reason)), "failed_at": self.clock()})
            pipe.zrem(active_key(), job_id)
            pipe.delete(tiles_stream(job_id))
            pipe.execute()
        return ok

    def failure(self, job_id: str):
        """Why a job failed, or None."""
        return decode(self.r.hget(job_key(job_id), "failure"))

    def settle(self, job_id: str, new_state: str) -> bool:
        """Finish a job (done or incomplete): it leaves the active set. A done job's
        per-tile bookkeeping expires after :data:`DONE_RETENTION_S`."""
        ok = self.transition(job_id, new_state)
        if ok:
            pipe = self.r.pipeline(transaction=False)
            pipe.zrem(active_key(), job_id)
            if new_state == DONE:
                for key in (attempts_key(job_id), errors_key(job_id), stores_key(job_id), renders_key(job_id)):
                    pipe.expire(key, int(DONE_RETENTION_S))
            pipe.execute()
        return ok

    # progress ---------------------------------------------------------------------

    def progress(self, job_id: str) -> dict:
        """Counts for one job: frames and tiles done, queued, running, dead; rays; BVH."""
        pipe = self.r.pipeline(transaction=False)
        pipe.hmget(job_key(job_id), PROGRESS_FIELDS)
        pipe.xlen(tiles_stream(job_id))
        pipe.hlen(dead_key(job_id))
        pipe.hgetall(job_bvh_key(job_id))
        pipe.xpending(tiles_stream(job_id), WORKERS_GROUP)
        values, length, dead, bvh, pending = pipe.execute(raise_on_error=False)
        f = dict(zip(PROGRESS_FIELDS, values))
        # No group yet (not expanded) or none any more (cancelled): nothing is leased.
        running = 0 if isinstance(pending, Exception) else int(pending["pending"])

        def number(name, kind=int):
            raw = f[name]
            return kind(decode(raw)) if raw is not None else kind(0)

        return {
            "job": job_id,
            "name": decode(f["name"]) if f["name"] else None,
            "state": text(f["state"]),
            "frames_total": number("frames_total"),
            "frames_done": number("frames_done"),
            "tiles_total": number("tiles_total"),
            "tiles_done": number("tiles_done"),
            "queued": max(int(length) - running, 0),
            "running": running,
            "dead": int(dead),
            "rays": number("rays"),
            "render_seconds": number("render_seconds", float),
            "assemble_seconds": number("assemble_seconds", float),
            "write_seconds": number("write_seconds", float),
            "submitted_at": number("submitted_at", float),
            "bvh": {text(k): float(v) for k, v in bvh.items()},
            "failure": decode(f["failure"]),
        }
