"""Frames: frames announced ready, claimed for assembly, marked written once, rerendered,
and frames whose write failed, waiting for a retry.

A failed write leaves the frame unwritten: its announcement stays pending, its claim is
released, and :meth:`FramesMixin.record_frame_error` keeps ``{error, attempts, at,
retry_at, entry}`` in the job's :func:`frame_errors_key` hash, ``retry_at`` backing off
``FRAME_RETRY_BASE_S · 2^(attempts-1)`` up to ``FRAME_RETRY_CAP_S``. A scheduler retries
it once due (:meth:`FramesMixin.due_frame_errors`); after ``FRAME_WRITE_ATTEMPTS``
failures the scheduler fails the job. Writing the frame deletes its record.
"""

from dataclasses import dataclass

import redis

from rayfarm.failure import FRAME_RETRY_BASE_S, FRAME_RETRY_CAP_S, FRAME_WRITE_ATTEMPTS, frame_retry_s  # noqa: F401
from rayfarm.queue.codec import decode, encode, text
from rayfarm.queue.keys import (
    ASSEMBLERS_GROUP, FRAME_CLAIM_S, WORKERS_GROUP, attempts_key, drained_streams_key, ensure_group,
    frame_claim_key, frame_errors_key, frame_quality_key, frame_tiles_key, frames_stream, job_key, outputs_key, stores_key,
    tile_id, tile_result_key, tiles_stream, written_key
)
from rayfarm.queue.tiles import count_queued, tile_entry



@dataclass(frozen=True)
class ReadyFrame:
    """A frame whose tiles are all stored, as announced on :func:`frames_stream`."""

    entry_id: str
    job_id: str
    frame: int


class FramesMixin:
    """FarmQueue's frame operations."""

    # frames (scheduler) ---------------------------------------------------------

    def take_ready_frames(self, consumer: str, count: int = 10, block_s: float = 0.0) -> list:
        """Frames ready to assemble, including ones an assembling scheduler abandoned.

        With ``block_s``, waits up to that long for an announcement (XREADGROUP BLOCK)
        instead of returning empty at once, so an idle scheduler does not poll.
        """
        ensure_group(self.r, frames_stream(), ASSEMBLERS_GROUP)
        _, stale, *_ = self.r.xautoclaim(
            frames_stream(), ASSEMBLERS_GROUP, consumer, int(FRAME_CLAIM_S * 1000), "0-0", count=count
        )
        stale = [e for e in stale if e[0] is not None and e[1] is not None]
        block = int(block_s * 1000) if block_s > 0 and not stale else None
        fresh = self.r.xreadgroup(ASSEMBLERS_GROUP, consumer, {frames_stream(): ">"}, count=count, block=block)
        out = []
        for entry_id, fields in stale + [e for _, es in fresh or () for e in es]:
            out.append(ReadyFrame(text(entry_id), text(fields[b"job"]), int(fields[b"frame"])))
        return out

    def claim_frame(self, job_id: str, frame: int, owner: str) -> bool:
        """Hold the right to assemble ``frame`` (SET NX with a TTL); False if written or held
        by another owner."""
        if self.r.sismember(written_key(job_id), frame):
            return False
        key = frame_claim_key(job_id, frame)
        if self.r.set(key, owner, nx=True, px=int(FRAME_CLAIM_S * 1000)):
            return True
        return text(self.r.get(key)) == owner  # ours already: releasing it after an error did not reach Redis

    def frame_written(self, job_id: str, frame: int) -> bool:
        """Whether ``frame`` has been written."""
        return bool(self.r.sismember(written_key(job_id), frame))

    def release_ready(self, ready: ReadyFrame) -> None:
        """Acknowledge a frame announcement that needs no work (cancelled, written)."""
        self.r.xack(frames_stream(), ASSEMBLERS_GROUP, ready.entry_id)
        self.r.xdel(frames_stream(), ready.entry_id)

    def tile_results(self, job_id: str, tile_ids: list) -> list:
        """The stored result blobs of ``tile_ids`` (None where missing)."""
        return self.r.mget([tile_result_key(job_id, t) for t in tile_ids])

    def mark_written(self, ready: ReadyFrame, tile_ids: list, outputs: list, seconds: float,
                     write_seconds: float = 0.0, quality: dict = None) -> bool:
        """Record a written frame once (with its achieved error estimate, ``quality``,
        when it was rendered to a target) and delete its tile results."""
        job_id, frame = ready.job_id, ready.frame
        keys = [
            written_key(job_id),
            job_key(job_id),
            outputs_key(job_id),
            frame_tiles_key(job_id, frame),
            frames_stream(),
            frame_claim_key(job_id, frame),
            frame_quality_key(job_id),
        ]
        args = [frame, encode(outputs), ready.entry_id, ASSEMBLERS_GROUP, float(seconds), float(write_seconds),
                encode(quality) if quality else ""]
        args += [tile_result_key(job_id, t) for t in tile_ids]
        written = bool(self._mark_written(keys=keys, args=args))
        self.clear_frame_error(job_id, frame)  # written now (or before): nothing to retry
        return written

    def rerender(self, ready: ReadyFrame, payloads: list) -> None:
        """Queue damaged tiles of a ready frame again; the frame is announced again when
        they are stored (their results and set members are removed first)."""
        job_id, frame = ready.job_id, ready.frame
        stream = tiles_stream(job_id)
        pipe = self.r.pipeline(transaction=True)
        for payload in payloads:
            tid = tile_id(payload["frame"], payload["index"])
            pipe.srem(frame_tiles_key(job_id, frame), tid)
            pipe.delete(tile_result_key(job_id, tid))
            pipe.hdel(stores_key(job_id), tid)
            pipe.hdel(attempts_key(job_id), tid)
            pipe.hincrby(job_key(job_id), "tiles_done", -1)
            pipe.xadd(stream, tile_entry(payload))
        count_queued(pipe, len(payloads))
        pipe.srem(drained_streams_key(), stream)  # claims take them at once (CLAIM_TILE)
        pipe.delete(frame_claim_key(job_id, frame))
        pipe.hdel(frame_errors_key(job_id), frame)  # announced again when rendered: a fresh start
        pipe.xack(frames_stream(), ASSEMBLERS_GROUP, ready.entry_id)
        pipe.xdel(frames_stream(), ready.entry_id)
        pipe.execute()

    def release_frame(self, job_id: str, frame: int) -> None:
        """Give up the claim on assembling ``frame`` (after a failure), so that any
        scheduler may retry it at once instead of after :data:`FRAME_CLAIM_S`."""
        self.r.delete(frame_claim_key(job_id, frame))

    # failed writes ----------------------------------------------------------------

    def record_frame_error(self, job_id: str, frame: int, error, entry_id=None, retry_s=frame_retry_s) -> dict:
        """Record that writing ``frame`` failed with ``error``; return the record
        ``{error, attempts, at, retry_at, entry}``.

        ``attempts`` counts the failures so far (this one included), ``retry_at`` is
        ``now + retry_s(attempts)`` and ``entry`` the frame's pending announcement. Called
        while holding the frame's claim, so no other scheduler updates it meanwhile.
        """
        previous = self.frame_error(job_id, frame) or {}
        attempts = int(previous.get("attempts", 0)) + 1
        now = float(self.clock())
        record = {"error": str(error), "attempts": attempts, "at": now, "retry_at": now + float(retry_s(attempts)),
                  "entry": entry_id or previous.get("entry")}
        self.r.hset(frame_errors_key(job_id), frame, encode(record))
        return record

    def frame_error(self, job_id: str, frame: int):
        """The failed-write record of ``frame``, or None."""
        return decode(self.r.hget(frame_errors_key(job_id), frame))

    def frame_errors(self, job_id: str) -> dict:
        """frame -> {error, attempts, at, retry_at, entry} for the job's frames whose write failed."""
        return {int(k): decode(v) for k, v in self.r.hgetall(frame_errors_key(job_id)).items()}

    def clear_frame_error(self, job_id: str, frame: int) -> None:
        """Forget ``frame``'s failed writes (it was written)."""
        self.r.hdel(frame_errors_key(job_id), frame)

    def due_frame_errors(self, job_ids: list, now: float) -> list:
        """(job id, frame, record) of failed writes whose ``retry_at`` has come, for
        ``job_ids`` (one round trip), oldest retry first."""
        if not job_ids:
            return []
        pipe = self.r.pipeline(transaction=False)
        for job_id in job_ids:
            pipe.hgetall(frame_errors_key(job_id))
        due = []
        for job_id, raw in zip(job_ids, pipe.execute()):
            for frame, value in raw.items():
                record = decode(value)
                if float(record.get("retry_at", 0.0)) <= now:
                    due.append((job_id, int(frame), record))
        return sorted(due, key=lambda d: d[2]["retry_at"])

    def leased_frames(self, job_id: str) -> list:
        """Frames with a tile leased to a worker now (XPENDING, then those entries' payloads)."""
        stream = tiles_stream(job_id)
        try:
            pending = self.r.xpending_range(stream, WORKERS_GROUP, "-", "+", 10_000)
        except redis.ResponseError:  # no group: not expanded yet, or cancelled
            return []
        pipe = self.r.pipeline(transaction=False)
        for entry in pending:
            pipe.xrange(stream, entry["message_id"], entry["message_id"])
        return sorted({decode(reply[0][1][b"tile"])["frame"] for reply in pipe.execute() if reply})

    def stored_tiles(self, job_id: str, frames: list) -> dict:
        """frame -> the ids of its tiles stored so far, for each of ``frames`` (empty once
        the frame is written: the set goes with its tiles)."""
        pipe = self.r.pipeline(transaction=False)
        for frame in frames:
            pipe.smembers(frame_tiles_key(job_id, frame))
        return {int(f): {text(t) for t in tids} for f, tids in zip(frames, pipe.execute())}

    def leased_tiles(self, job_id: str) -> dict:
        """tile id -> the consumer (worker) holding its lease now (XPENDING, then those
        entries' tile ids)."""
        stream = tiles_stream(job_id)
        try:
            pending = self.r.xpending_range(stream, WORKERS_GROUP, "-", "+", 10_000)
        except redis.ResponseError:  # no group: not expanded yet, or cancelled
            return {}
        pipe = self.r.pipeline(transaction=False)
        for entry in pending:
            pipe.xrange(stream, entry["message_id"], entry["message_id"])
        return {text(reply[0][1][b"id"]): text(entry["consumer"])
                for entry, reply in zip(pending, pipe.execute()) if reply}

    def frame_quality(self, job_id: str) -> dict:
        """{frame: {error_rms, error_mean, error_p95, rays}} of the frames written with an
        error target."""
        return {int(text(f)): decode(v) for f, v in self.r.hgetall(frame_quality_key(job_id)).items()}

    def outputs(self, job_id: str) -> dict:
        """frame -> list of files written, for the frames written so far."""
        raw = self.r.hgetall(outputs_key(job_id))
        return {int(k): decode(v) for k, v in raw.items()}
