"""Jobs: the job state machine, submission, expansion into tiles, control and progress.

A job moves through :data:`TRANSITIONS` only (the one state machine); the scheduler
expands a submitted job into its tile stream in one transaction.
"""

import json
import re
import secrets

import redis

from rayfarm.errors import CacheIntegrityError, JobSpecError, QueueError  # noqa: F401
from rayfarm.limits import EXPAND_BATCH, MAX_QUEUED_TILES
from rayfarm.queue.codec import decode, encode, text
from rayfarm.queue.keys import (
    DONE_RETENTION_S, PREFIX, SCHEDULERS_GROUP, WORKERS_GROUP, active_key, attempts_key, dead_key,
    drained_streams_key, ensure_group, errors_key, job_bvh_key, job_key, job_key_prefix, job_seq_key,
    jobs_key, lease_expiries_key, outputs_index_key, queued_tiles_key, renders_key,
    stores_key, submitted_stream, tiles_stream, written_key
)
from rayfarm.queue.tiles import count_queued, tile_entry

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
                   "render_seconds", "assemble_seconds", "write_seconds", "submitted_at", "failure", "warnings",
                   "priority", "started_at", "settled_at", "contact_sheet")


def new_job_id(name: str, seq: int) -> str:
    """``slug-seq-xxxx``: readable, ordered, and unique across a Redis that lost its data."""
    return f"{_slug(name)}-{seq}-{secrets.token_hex(2)}"


def job_name_part(job_id: str) -> str:
    """The name slug of a job id (ids from before the random part have one dash less)."""
    parts = job_id.rsplit("-", 2)
    return parts[0] if len(parts) == 3 and len(parts[2]) == 4 and parts[1].isdigit() else job_id.rsplit("-", 1)[0]


def _slug(name: str) -> str:
    """A job name made safe for ids and key names."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")[:40] or "job"


class JobsMixin:
    """FarmQueue's job operations (``self.r`` is the client)."""

    # jobs -----------------------------------------------------------------------

    def submit(self, meta: dict, overwrite: bool = False) -> str:
        """Record a validated job and queue it for expansion; return its id.

        Ids are ``name-seq-xxxx`` with a random part, so they never repeat, even after
        Redis lost its data and the sequence restarted. The job's output paths
        (``meta["output_bases"]``) are claimed first, all or none: another job that is
        not failed owning one of them is a :class:`JobSpecError` naming it, unless
        ``overwrite``.
        """
        self.check_admission(int(meta.get("tiles_total") or 0))
        seq = int(self.r.incr(job_seq_key()))
        job_id = new_job_id(meta["name"], seq)
        self.claim_outputs(job_id, meta.get("output_bases") or [], overwrite)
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

    def unfinished_tiles(self) -> int:
        """Tiles of every unsettled job not yet stored: what the farm still has to render."""
        pipe = self.r.pipeline(transaction=False)
        ids = self.job_ids()
        for job_id in ids:
            pipe.hmget(job_key(job_id), "state", "tiles_total", "tiles_done")
        total = 0
        for state, tiles_total, tiles_done in pipe.execute():
            if text(state) not in SETTLED_STATES:
                total += max(int(decode(tiles_total) or 0) - int(tiles_done or 0), 0)
        return total

    def check_admission(self, tiles: int, cap: int = MAX_QUEUED_TILES) -> None:
        """Refuse a job that would take the farm past ``cap`` unfinished tiles (QueueError)."""
        waiting = self.unfinished_tiles()
        if waiting + tiles > cap:
            raise QueueError(
                f"the farm already has {waiting:,} tiles to render; this job's {tiles:,} would pass the "
                f"{cap:,}-tile cap (MAX_QUEUED_TILES): wait for jobs to finish, or cancel some")

    def claim_outputs(self, job_id: str, bases: list, overwrite: bool = False) -> None:
        """Make ``job_id`` the writer of its relative output ``bases``, or raise a
        :class:`JobSpecError` naming the jobs that already write them."""
        if not bases:
            return
        reply = self._claim_outputs(keys=[outputs_index_key(), job_key_prefix()],
                                    args=[job_id, int(bool(overwrite)), *bases])
        if reply:
            pairs = [(text(reply[i]), text(reply[i + 1])) for i in range(0, len(reply), 2)]
            owners = sorted({owner for _, owner in pairs})
            shown = ", ".join(base for base, _ in pairs[:3]) + (f" and {len(pairs) - 3} more" if len(pairs) > 3 else "")
            raise JobSpecError(
                [f"its frames would overwrite those of job(s) {', '.join(owners)} ({shown}); "
                 "change [job].name or [job].output, or pass --overwrite"], source="submit")

    def resolve(self, ref: str) -> str:
        """A job id from an id or a name (the latest job of that name)."""
        if self.r.exists(job_key(ref)):
            return ref
        for job_id in reversed(self.job_ids()):
            if job_name_part(job_id) == _slug(ref):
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

    def expand(self, job_id: str, entry_id: str, tiles: list, extra: dict, batch: int = EXPAND_BATCH) -> bool:
        """Queue every tile of a submitted job; False if it is not submitted (any more).

        ``tiles`` are payload dicts in a fixed order; ``extra`` is merged into the job
        hash (totals, affinity). Tiles go in batches of ``batch`` (a million-tile job
        neither blocks Redis in one MULTI nor builds one giant reply), each batch a
        transaction that also advances the job's ``expanded`` count, watched, so a
        scheduler that takes over after a crash resumes where the last batch ended and
        two schedulers never both add a batch. Workers take tiles only from queued jobs,
        so none is rendered before the job is fully expanded and queued.
        """
        stream = tiles_stream(job_id)
        ensure_group(self.r, stream, WORKERS_GROUP)
        tiles = list(tiles)
        done = int(self.r.hget(job_key(job_id), "expanded") or 0)
        while done < len(tiles):
            step = self._expand_batch(job_id, stream, tiles, done, batch)
            if step is None:
                self.r.xack(submitted_stream(), SCHEDULERS_GROUP, entry_id)
                return False
            done = step
        return self._finish_expand(job_id, entry_id, extra)

    def _expand_batch(self, job_id: str, stream: str, tiles: list, start: int, batch: int):
        """Add ``tiles[start:start + batch]`` if the job is still submitted and nobody else
        advanced it; returns the new count, None if the job is no longer submitted."""
        with self.r.pipeline(transaction=True) as pipe:
            try:
                pipe.watch(job_key(job_id))
                state, expanded = pipe.hmget(job_key(job_id), "state", "expanded")
                if text(state) != SUBMITTED:
                    pipe.unwatch()
                    return None
                if int(expanded or 0) != start:  # another scheduler moved on: follow it
                    pipe.unwatch()
                    return int(expanded or 0)
                end = min(start + batch, len(tiles))
                pipe.multi()
                for payload in tiles[start:end]:
                    pipe.xadd(stream, tile_entry(payload))
                count_queued(pipe, end - start)
                pipe.hset(job_key(job_id), "expanded", end)
                pipe.execute()
                return end
            except redis.WatchError:
                return int(self.r.hget(job_key(job_id), "expanded") or 0)

    def _finish_expand(self, job_id: str, entry_id: str, extra: dict) -> bool:
        """Queue a fully expanded job: totals and state in one transaction."""
        with self.r.pipeline(transaction=True) as pipe:
            try:
                pipe.watch(job_key(job_id))
                if text(pipe.hget(job_key(job_id), "state")) != SUBMITTED:
                    pipe.unwatch()
                    self.r.xack(submitted_stream(), SCHEDULERS_GROUP, entry_id)
                    return False
                seq = pipe.hget(job_key(job_id), "seq")
                pipe.multi()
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
        pipe.hset(job_key(job_id), "settled_at", self.clock())
        pipe.zrem(active_key(), job_id)
        self.drop_tiles(job_id, pipe)
        pipe.execute()
        for key in self.r.scan_iter(match=f"{PREFIX}:job:{job_id}:tile:*", count=500):
            self.r.delete(key)
        for key in self.r.scan_iter(match=f"{PREFIX}:job:{job_id}:frame:*", count=500):
            self.r.delete(key)
        self.record_event(job_id, "cancelled")
        return True

    def drop_tiles(self, job_id: str, pipe) -> None:
        """In ``pipe``: delete the job's tiles stream, its queued tiles leaving the farm's
        queue depth with it (:data:`~rayfarm.queue.scripts.DROP_TILES`)."""
        self._drop_tiles(keys=[tiles_stream(job_id), queued_tiles_key()], args=[WORKERS_GROUP], client=pipe)

    def lease_expiries(self) -> int:
        """Tile leases that ran out, farm-wide, since the farm's Redis began
        (:func:`lease_expiries_key`)."""
        return int(self.r.get(lease_expiries_key()) or 0)

    def queued_tiles(self) -> int:
        """The farm's queue depth: tiles of every job queued and not yet delivered (the
        length of :func:`queued_tiles_key`, which KEDA reads)."""
        return int(self.r.llen(queued_tiles_key()))

    def recount_queued(self) -> tuple:
        """Repair the queue depth from the streams themselves; (before, after)."""
        before, after = self._recount_queued(keys=[jobs_key(), queued_tiles_key()], args=[WORKERS_GROUP])
        return int(before), int(after)

    def dead_tiles(self, job_id: str) -> dict:
        """tile id -> {tile, error, attempts} for the dead-lettered tiles."""
        return {text(k): decode(v) for k, v in self.r.hgetall(dead_key(job_id)).items()}

    def resume(self, job_id: str, payloads: list) -> int:
        """Queue a cancelled job again: ``payloads`` are its tiles of unwritten frames
        (the scheduler's tiling); fresh attempt counts. Returns how many."""
        if self.state(job_id) != CANCELLED:
            raise QueueError(f"job {job_id} is {self.state(job_id)}, not cancelled; `retry` requeues dead tiles")
        stream = tiles_stream(job_id)
        ensure_group(self.r, stream, WORKERS_GROUP)
        seq = self.r.hget(job_key(job_id), "seq")
        per_frame = int(self.r.hget(job_key(job_id), "tiles_per_frame") or 0)
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(dead_key(job_id), attempts_key(job_id))
        # the cancel dropped the stored tiles of unwritten frames: count only written ones
        pipe.hset(job_key(job_id), "tiles_done", per_frame * len(self.written_frames(job_id)))
        for payload in payloads:
            pipe.xadd(stream, tile_entry(payload))
        count_queued(pipe, len(payloads))
        pipe.srem(drained_streams_key(), stream)  # claims take them at once (CLAIM_TILE)
        pipe.zadd(active_key(), {job_id: int(seq)})
        pipe.execute()
        self.transition(job_id, QUEUED)
        self.record_event(job_id, "resumed", tiles=len(payloads))
        return len(payloads)

    def written_frames(self, job_id: str) -> set:
        """The frames of a job written so far."""
        return {int(text(f)) for f in self.r.smembers(written_key(job_id))}

    def retry(self, job_id: str) -> int:
        """Queue the dead tiles again with fresh attempt counts; return how many."""
        state = self.state(job_id)
        if state == CANCELLED:
            raise QueueError(f"job {job_id} was cancelled: `rayfarm retry` resumes it (requeues its unfinished tiles)")
        dead = self.dead_tiles(job_id)
        if not dead:
            return 0
        stream = tiles_stream(job_id)
        ensure_group(self.r, stream, WORKERS_GROUP)
        seq = self.r.hget(job_key(job_id), "seq")
        pipe = self.r.pipeline(transaction=True)
        for tid, record in dead.items():
            pipe.xadd(stream, tile_entry(record["tile"]))
            pipe.hdel(dead_key(job_id), tid)
            pipe.hdel(attempts_key(job_id), tid)
        count_queued(pipe, len(dead))
        pipe.srem(drained_streams_key(), stream)  # claims take them at once (CLAIM_TILE)
        pipe.zadd(active_key(), {job_id: int(seq)})
        pipe.execute()
        if state == INCOMPLETE:
            self.transition(job_id, QUEUED)
        self.record_event(job_id, "retried", tiles=len(dead))
        return len(dead)

    def set_priority(self, job_id: str, priority: int) -> None:
        """Change a job's priority (higher is taken first); QueueError if it is unknown."""
        if not self.r.exists(job_key(job_id)):
            raise QueueError(f"no job {job_id!r} in this Redis; see `rayfarm status`")
        self.r.hset(job_key(job_id), "priority", int(priority))
        self.record_event(job_id, "priority", priority=int(priority))

    def priorities(self, job_ids: list) -> dict:
        """job id -> its priority now, in one round trip (workers re-read it while the job
        runs); unknown jobs are left out."""
        pipe = self.r.pipeline(transaction=False)
        for job_id in job_ids:
            pipe.hget(job_key(job_id), "priority")
        return {j: int(decode(v)) for j, v in zip(job_ids, pipe.execute()) if v is not None}

    def fail_job(self, job_id: str, reason: str) -> bool:
        """Fail a job for a permanent reason (it burns no tile attempts): it leaves the
        active set, its queued tiles are dropped, and ``status`` shows the reason."""
        ok = self.transition(job_id, FAILED)
        if ok:
            pipe = self.r.pipeline(transaction=False)
            pipe.hset(job_key(job_id), mapping={"failure": encode(str(reason)), "settled_at": self.clock()})
            pipe.zrem(active_key(), job_id)
            self.drop_tiles(job_id, pipe)
            pipe.execute()
            self.record_event(job_id, "job-failed", reason=str(reason))
        return ok

    def claim_out_root(self, job_id: str, root: str) -> str:
        """Record the output root a job's frames go to (the first scheduler's); return it."""
        self.r.hsetnx(job_key(job_id), "out_root_used", encode(root))
        return decode(self.r.hget(job_key(job_id), "out_root_used"))

    def add_warning(self, job_id: str, warning: str) -> None:
        """Keep a warning about a job for ``status`` (at most 20)."""
        key = job_key(job_id)
        warnings = decode(self.r.hget(key, "warnings")) or []
        if warning not in warnings and len(warnings) < 20:
            self.r.hset(key, "warnings", encode(warnings + [warning]))

    def record_contact_sheet(self, job_id: str, path: str) -> None:
        """Keep where a done job's contact sheet was written (``status``, ``render``)."""
        self.r.hset(job_key(job_id), "contact_sheet", encode(str(path)))
        self.record_event(job_id, "contact-sheet", path=str(path))

    def failure(self, job_id: str):
        """Why a job failed, or None."""
        return decode(self.r.hget(job_key(job_id), "failure"))

    def settle(self, job_id: str, new_state: str) -> bool:
        """Finish a job (done or incomplete): it leaves the active set. A done job's
        per-tile bookkeeping expires after :data:`DONE_RETENTION_S`, and its tiles stream
        goes: what is left there are copies of stored tiles (a lease that expired on a tile
        still rendering queued it again), which nobody takes from a done job."""
        ok = self.transition(job_id, new_state)
        if ok:
            pipe = self.r.pipeline(transaction=False)
            pipe.hset(job_key(job_id), "settled_at", self.clock())
            pipe.zrem(active_key(), job_id)
            if new_state == DONE:
                for key in (attempts_key(job_id), errors_key(job_id), stores_key(job_id), renders_key(job_id)):
                    pipe.expire(key, int(DONE_RETENTION_S))
                self.drop_tiles(job_id, pipe)
            pipe.execute()
            self.record_event(job_id, "settled", state=new_state)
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
            "priority": number("priority"),
            # the first claim (CLAIM_TILE) and the last settling; None before
            "started_at": number("started_at", float) if f["started_at"] is not None else None,
            "settled_at": number("settled_at", float) if f["settled_at"] is not None else None,
            "contact_sheet": decode(f["contact_sheet"]),
            "bvh": {text(k): float(v) for k, v in bvh.items()},
            "failure": decode(f["failure"]),
            "warnings": decode(f["warnings"]) or [],
        }
