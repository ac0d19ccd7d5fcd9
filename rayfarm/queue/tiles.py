"""Tiles: claiming, lease extension, storing once, requeue, dead-lettering, expired leases.

A tile's stream entry is its lease: pending while a worker holds it, taken over with
XAUTOCLAIM by a scheduler once idle past the lease.
"""

from dataclasses import dataclass

import redis

from rayfarm.failure import is_last_attempt
from rayfarm.queue.codec import decode, encode, text
from rayfarm.queue.keys import (
    EXPAND_BATCH_QUEUED, REAPER_CONSUMER, WORKERS_GROUP, attempts_key, dead_key, drained_streams_key, errors_key,
    events_stream, frame_tiles_key, frames_stream, job_key, lease_expiries_key, queued_tiles_key, renders_key,
    stores_key, tile_id,
    tile_result_key, tiles_stream, written_key
)
from rayfarm.queue.scripts import CLAIM_TILE, STORE_TILE


@dataclass(frozen=True)
class Claim:
    """A tile a worker holds: its stream entry (the lease) and its payload."""

    job_id: str
    entry_id: str
    tile: dict  # {"frame", "index", "x0", "y0", "w", "h"}
    attempts: int = 0  # starts of this tile including this one

    @property
    def tile_id(self) -> str:
        """The tile's id within its job."""
        return tile_id(self.tile["frame"], self.tile["index"])


def tile_entry(payload: dict) -> dict:
    """The fields of a tile's stream entry: its id (for counting) and its JSON payload."""
    return {"id": tile_id(payload["frame"], payload["index"]), "tile": encode(payload)}


def count_queued(pipe, n: int) -> None:
    """Add ``n`` tiles to the farm's queue depth (:func:`queued_tiles_key`), in the
    pipeline or transaction that queues them, in commands of a bounded size."""
    for start in range(0, int(n), EXPAND_BATCH_QUEUED):
        pipe.rpush(queued_tiles_key(), *([1] * min(EXPAND_BATCH_QUEUED, int(n) - start)))


class TilesMixin:
    """FarmQueue's tile operations."""

    # claiming and finishing tiles (worker) --------------------------------------

    def claim(self, job_id: str, consumer: str):
        """Take the next queued tile of ``job_id`` (a lease), or None."""
        return self.claim_next([job_id], consumer)

    def claim_next(self, job_ids: list, consumer: str):
        """Take the next tile of the first of ``job_ids`` that has one (a lease), or None.

        The tile's start is counted (``Claim.attempts``); jobs not queued are skipped.
        A job whose every tile is leased costs next to nothing once a claim found it so
        (see :data:`CLAIM_TILE`), so claims stay fast as such jobs pile up.
        """
        if not job_ids:
            return None
        args = [WORKERS_GROUP, consumer, self.clock()]
        return self._claim_reply(job_ids, self._claim(keys=self._claim_keys(job_ids), args=args))

    @staticmethod
    def _claim_keys(job_ids: list) -> list:
        """KEYS of :data:`CLAIM_TILE` for these jobs: the drained set, the queued-tiles
        list, then each job's tiles stream, in order (the script derives the job's other
        keys from it)."""
        return [drained_streams_key(), queued_tiles_key(), *(tiles_stream(j) for j in job_ids)]

    @staticmethod
    def _claim_reply(job_ids: list, reply):
        """A Claim from :data:`CLAIM_TILE`'s reply (None for none)."""
        if not reply:
            return None
        number, entry_id, tile, attempts = reply
        return Claim(job_ids[int(number) - 1], text(entry_id), decode(tile), int(attempts))

    def extend(self, claim: Claim, consumer: str) -> bool:
        """Reset the lease on ``claim`` (XCLAIM JUSTID); False if it was taken away."""
        try:
            ids = self.r.xclaim(
                tiles_stream(claim.job_id), WORKERS_GROUP, consumer, 0, [claim.entry_id], justid=True
            )
        except redis.ResponseError:
            return False
        return bool(ids)

    def store(self, claim: Claim, blob: bytes, tiles_per_frame: int, rays: int, seconds: float,
              then_claim=None, consumer=None):
        """Store a finished tile once and acknowledge it (see :data:`STORE_TILE`).

        Returns the script's code; with ``then_claim`` (job ids), returns (code, next
        Claim or None), the next claim made in the same round trip.
        """
        job_id, tid, frame = claim.job_id, claim.tile_id, claim.tile["frame"]
        keys = [
            tile_result_key(job_id, tid),
            frame_tiles_key(job_id, frame),
            written_key(job_id),
            job_key(job_id),
            tiles_stream(job_id),
            frames_stream(),
            stores_key(job_id),
            renders_key(job_id),
            events_stream(job_id),
        ]
        args = [blob, tid, frame, tiles_per_frame, claim.entry_id, WORKERS_GROUP, int(rays), float(seconds), job_id,
                consumer or "", claim.attempts]
        if not then_claim:
            return int(self._store(keys=keys, args=args))
        claim_keys = self._claim_keys(then_claim)
        claim_args = [WORKERS_GROUP, consumer, self.clock()]
        try:
            code, reply = self._two_scripts(keys, args, claim_keys, claim_args)
        except redis.exceptions.NoScriptError:  # the server lost its script cache (restart)
            self._scripts_loaded = False
            code, reply = self._two_scripts(keys, args, claim_keys, claim_args)
        return int(code), self._claim_reply(then_claim, reply)

    def _two_scripts(self, store_keys, store_args, claim_keys, claim_args):
        """STORE_TILE then CLAIM_TILE in one round trip (EVALSHA; a pipeline of
        Script objects would add a SCRIPT EXISTS round trip)."""
        if not self._scripts_loaded:  # once per client, so EVALSHA finds them
            self.r.script_load(STORE_TILE)
            self.r.script_load(CLAIM_TILE)
            self._scripts_loaded = True
        pipe = self.r.pipeline(transaction=False)
        pipe.evalsha(self._store.sha, len(store_keys), *store_keys, *store_args)
        pipe.evalsha(self._claim.sha, len(claim_keys), *claim_keys, *claim_args)
        return pipe.execute()

    def requeue(self, claim: Claim, error: str = None, uncount: bool = False) -> None:
        """Put the tile back at the end of its queue now (after a failure or a hand-back)."""
        stream = tiles_stream(claim.job_id)
        pipe = self.r.pipeline(transaction=True)
        if self.r.exists(stream):  # a cancelled job's stream is gone: do not recreate it
            pipe.xadd(stream, tile_entry(claim.tile))
            pipe.srem(drained_streams_key(), stream)  # claims take it at once (CLAIM_TILE)
            count_queued(pipe, 1)
        pipe.xack(stream, WORKERS_GROUP, claim.entry_id)
        pipe.xdel(stream, claim.entry_id)
        if error is not None:
            pipe.hset(errors_key(claim.job_id), claim.tile_id, error)
        if uncount:
            pipe.hincrby(attempts_key(claim.job_id), claim.tile_id, -1)
        pipe.execute()

    def drop(self, claim: Claim) -> None:
        """Acknowledge a tile without a result (its job was cancelled)."""
        stream = tiles_stream(claim.job_id)
        pipe = self.r.pipeline(transaction=True)
        pipe.xack(stream, WORKERS_GROUP, claim.entry_id)
        pipe.xdel(stream, claim.entry_id)
        pipe.execute()

    def dead_letter(self, claim: Claim, error: str, attempts: int) -> None:
        """Give up on a tile: record it with its error; the job's other tiles go on."""
        stream = tiles_stream(claim.job_id)
        record = {"tile": claim.tile, "error": error, "attempts": attempts, "at": self.clock()}
        pipe = self.r.pipeline(transaction=True)
        pipe.hset(dead_key(claim.job_id), claim.tile_id, encode(record))
        pipe.hset(errors_key(claim.job_id), claim.tile_id, error)
        pipe.xack(stream, WORKERS_GROUP, claim.entry_id)
        pipe.xdel(stream, claim.entry_id)
        pipe.execute()

    def failed_tiles(self, job_id: str) -> int:
        """How many of the job's tiles failed at least once (their last error is kept)."""
        return int(self.r.hlen(errors_key(job_id)))

    def last_error(self, claim: Claim):
        """The last error text recorded for the tile, or None."""
        return text(self.r.hget(errors_key(claim.job_id), claim.tile_id))

    # leases (scheduler) ---------------------------------------------------------

    def reclaim_expired(self, job_id: str, lease_s: float, max_attempts: int) -> tuple:
        """Take over tiles whose lease expired; requeue them or dead-letter them.

        Returns (requeued, dead). XAUTOCLAIM is atomic, so two schedulers never take
        the same entry in one lease period.
        """
        requeued = dead = 0
        start = "0-0"
        while True:
            try:
                reply = self.r.xautoclaim(
                    tiles_stream(job_id), WORKERS_GROUP, REAPER_CONSUMER, int(lease_s * 1000), start, count=100
                )
            except redis.ResponseError as exc:
                if "NOGROUP" in str(exc):
                    return requeued, dead
                raise
            start, entries = text(reply[0]), reply[1]
            for entry_id, fields in entries:
                if entry_id is None or fields is None:
                    continue
                claim = Claim(job_id, text(entry_id), decode(fields[b"tile"]))
                attempts = int(self.r.hget(attempts_key(job_id), claim.tile_id) or 0)  # starts so far
                lost = f"lease expired on attempt {attempts} (worker died or hung)"
                if is_last_attempt(attempts, max_attempts):
                    self.dead_letter(claim, self.last_error(claim) or lost, attempts)
                    dead += 1
                    outcome = "dead-lettered"
                else:
                    self.requeue(claim, error=lost)
                    requeued += 1
                    outcome = "requeued"
                self.r.incr(lease_expiries_key())
                self.record_event(job_id, "lease-expired", tile=claim.tile_id, attempt=attempts, outcome=outcome)
            if start == "0-0":
                return requeued, dead
