"""The scheduler: expand submitted jobs, reclaim expired leases, assemble frames.

One :meth:`Scheduler.step` does each duty once; :meth:`Scheduler.run` loops it. Any
number of schedulers may run against one Redis: expansion is one WATCH/MULTI
transaction per job, XAUTOCLAIM hands an expired lease to one scheduler only, a
ready frame is announced once on a stream read by one consumer group, and a
per-frame SET NX claim plus the "written" set make each frame written once.

A frame is assembled as soon as its last tile lands (the store that completes it
announces it), not at the end of the job. The scheduler that settles a job done writes
its contact sheet (:meth:`Scheduler.write_contact_sheet`). What it does to a job's tiles
and frames goes in the job's event log (``rayfarm logs``), and once a minute it repairs
the farm's queue depth, KEDA's signal (:meth:`Scheduler.recount_queued`).

Errors never stop the process. Each job's step (expanding it, reclaiming its leases,
assembling and writing one of its frames, settling it) handles its own errors:

* **permanent** — the job cannot work as stored: a :class:`JobSpecError` (an output path
  that leaves the output root, e.g. through a symlink made after submit), a
  ``ValueError`` (a NUL in the output template), unreadable metadata, an output path
  that is not a directory or too long. The job is failed with the reason
  (``FarmQueue.fail_job``); other jobs go on.
* **a frame write that failed** (:class:`OutputError`: disk full, read-only, no
  permission, a read-back that differs): the frame stays unwritten, the reason is
  recorded (``FarmQueue.record_frame_error``), and it is written again after 1 s, 2 s,
  4 s ... (at most 60 s); the 8th failure fails the job.
* **transient** — Redis unreachable, timing out, loading or out of memory: the step
  stops, what it had taken is kept for the next one, and :meth:`Scheduler.tick` waits
  1 s, 2 s, 4 s ... (at most 30 s) before trying again.
"""

import errno
import logging
import os
import socket
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import redis

from rayfarm import queue as q
from rayfarm.errors import CacheIntegrityError, JobSpecError, OutputError, QueueError, RayfarmError
from rayfarm.failure import TRANSIENT, backoff_s, classify
from rayfarm.kernels.adaptive import error_summary
from rayfarm.kernels.settings import RenderSettings
from rayfarm.metadata import frame_metadata
from rayfarm.procmetrics import FRAME_ASSEMBLY_SECONDS
from rayfarm.queue.frames import FRAME_WRITE_ATTEMPTS, ReadyFrame
from rayfarm import passes as aov
from rayfarm.tileformat import decode_tile
from rayfarm.tiling import split_tiles

log = logging.getLogger("rayfarm.scheduler")

# How long non-holders of a job's BVH leave its tiles to workers that hold it, when
# the last build time is not known.
DEFAULT_AFFINITY_S = 2.0
# Bounds on the window: at least a few worker polls and heartbeats, at most half a minute.
MIN_AFFINITY_S = 0.5
MAX_AFFINITY_S = 30.0
REDIS_RETRY_S = 1.0  # first wait after a transient Redis error; doubles while it lasts
REDIS_RETRY_MAX_S = 30.0
# An output path failing with one of these can never be written, whatever is retried
# (EEXIST: mkdir found a file where a directory of the path must be).
PERMANENT_OUTPUT_ERRNOS = frozenset({errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.ELOOP})
WRITTEN_KEEP = 10_000  # how many recent writes a scheduler remembers (for tests and logs)
# Tile results fetched per MGET while a frame is assembled: the scheduler holds one batch
# of blobs beside the frame, not the whole frame's again (at most 16 x the tile cap).
TILE_FETCH_BATCH = 16


def tile_payload(frame: int, index: int, tile) -> dict:
    """The queue payload of one tile."""
    return {"frame": int(frame), "index": index, "x0": tile.x0, "y0": tile.y0, "w": tile.w, "h": tile.h}


def tile_payloads(frames, settings: RenderSettings) -> list:
    """The queue payload of every tile of every frame, frame by frame."""
    tiles = split_tiles(settings.width, settings.height, settings.tile)
    return [tile_payload(f, i, t) for f in frames for i, t in enumerate(tiles)]


def tile_results_in_batches(farm, job_id: str, tile_ids: list, batch: int = None):
    """The result blobs of ``tile_ids`` in order (None where missing), fetched ``batch``
    (default :data:`TILE_FETCH_BATCH`) at a time: assembling a 16384 x 16384 frame holds
    the frame and one batch of blobs, not every blob of the frame."""
    batch = batch or TILE_FETCH_BATCH
    for start in range(0, len(tile_ids), batch):
        yield from farm.tile_results(job_id, tile_ids[start : start + batch])


def assemble_frame(settings: RenderSettings, tiles: list, blobs):
    """The float32 ``(H, W, C)`` frame from its tiles' result blobs (already downsampled),
    ``blobs`` a list or an iterable in tile order (:func:`tile_results_in_batches`); its
    channels are :func:`rayfarm.passes.file_channels` (RGBA, then the AOV passes').

    Returns (frame, totals, damaged): the summed tile stats (render seconds, rays; with
    an error target also the frame's achieved error estimate, ``error_rms``,
    ``error_mean``, ``error_p95``) and the indices of tiles whose blob is missing, fails
    its checks or holds other channels than the job's (never placed).
    """
    names = list(aov.channel_names(settings.passes, settings.target_error))
    frame = np.zeros((settings.height, settings.width, len(aov.file_channels(settings.passes))), dtype=np.float32)
    errors = np.zeros((settings.height, settings.width), dtype=np.float32) if settings.target_error > 0 else None
    passes_from = len(names) - (frame.shape[2] - 4)  # the tile channel the passes start at
    totals = {"seconds": 0.0, "rays": 0}
    damaged = []
    for index, (tile, blob) in enumerate(zip(tiles, blobs)):
        try:
            pixels, header = decode_tile(blob)
        except CacheIntegrityError as exc:
            log.warning("tile %d at (%d,%d): %s; rendering it again", index, tile.x0, tile.y0, exc)
            damaged.append(index)
            continue
        expected = (tile.h, tile.w, len(names))
        if pixels.shape != expected or header["names"] != names:
            log.warning("tile %d is %s with channels %s, expected %s with %s; rendering it again", index,
                        pixels.shape, " ".join(header["names"]), expected, " ".join(names))
            damaged.append(index)
            continue
        at = (slice(tile.y0, tile.y0 + tile.h), slice(tile.x0, tile.x0 + tile.w))
        frame[at][..., :4] = pixels[..., :4]
        frame[at][..., 4:] = pixels[..., passes_from:]
        if errors is not None:
            errors[at] = pixels[..., 4]
        stats = header.get("stats") or {}
        totals["seconds"] += float(stats.get("seconds", 0.0) or 0.0)
        totals["rays"] += int(stats.get("rays", 0) or 0)
    if errors is not None and not damaged:
        totals.update(error_summary(errors))
    return frame, totals, damaged


def is_transient(exc: BaseException) -> bool:
    """Whether ``exc`` is Redis trouble that passes (unreachable, timeout, loading, out of
    memory, also as an error inside a script): retry later, blame no job."""
    return classify(exc) == TRANSIENT


def is_permanent(exc: BaseException) -> bool:
    """Whether an error while assembling or writing a frame means the job can never work.

    Output errors are retried (a disk can be freed, a volume remounted) unless their
    cause is a path that cannot be a file (:data:`PERMANENT_OUTPUT_ERRNOS`).
    """
    if isinstance(exc, OutputError):
        cause = exc.__cause__
        return isinstance(cause, OSError) and cause.errno in PERMANENT_OUTPUT_ERRNOS
    return isinstance(exc, (JobSpecError, ValueError, KeyError, TypeError))


def reason_text(exc: BaseException) -> str:
    """One line saying what went wrong, for ``status`` and the log."""
    if isinstance(exc, JobSpecError):
        text = "; ".join(exc.problems)
    elif isinstance(exc, RayfarmError):
        text = str(exc)
    else:
        text = f"{type(exc).__name__}: {exc}"
    return " ".join(text.split())


def check_out_root(out_root) -> Path:
    """The output root, resolved, created if missing and proven writable (a probe file is
    created and removed); :class:`OutputError` otherwise. For a scheduler's start."""
    root = Path(out_root).resolve()
    probe = root / f".rayfarm-probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        root.mkdir(parents=True, exist_ok=True)
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"the output root {root} is not writable: {exc}") from exc
    return root


def default_write_frame(rgba, base_path, metadata, output=None):
    """Write EXR + PNG with the output module (imported late: OpenImageIO is heavy).

    ``output`` is the job's ``[output]`` options (EXR precision, overwrite); every frame
    writer the scheduler is given takes it.
    """
    from rayfarm.scheduler.output import write_frame

    return write_frame(rgba, base_path, metadata, output)


def job_under(meta: dict, out_root):
    """The job's spec (a :class:`~rayfarm.scene.jobspec.Job`) writing under ``out_root``;
    JobSpecError if its outputs leave that root."""
    from rayfarm.scene.jobspec import Job

    return Job.from_dict(meta["spec"]).with_out_root(out_root)


def output_base(meta: dict, frame: int, out_root) -> Path:
    """Where ``frame`` of the job goes under this scheduler's ``out_root``."""
    return Path(job_under(meta, out_root).output_base(frame))


class Scheduler:
    """One scheduler process's duties against one Redis database.

    ``clock`` (time) and ``sleep`` (waits after Redis errors) are injected so tests
    never sleep; ``max_write_attempts`` is how many failed writes of one frame fail its job.
    """

    def __init__(self, client, out_root=".", clock=time.time, lease_s=q.DEFAULT_LEASE_S,
                 write_frame=default_write_frame, scheduler_id=None, reclaim_every_s=None,
                 sleep=time.sleep, max_write_attempts=FRAME_WRITE_ATTEMPTS):
        self.farm = q.FarmQueue(client, clock)
        self.clock = clock
        self.sleep = sleep
        self.out_root = Path(out_root).resolve()
        self._root_warned = set()
        self.lease_s = float(lease_s)
        self.write_frame = write_frame
        self.max_write_attempts = int(max_write_attempts)
        self.id = scheduler_id or f"sched-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.reclaim_every_s = reclaim_every_s if reclaim_every_s is not None else self.lease_s / 4
        self._last_reclaim = -1e18
        self._last_recount = -1e18
        self._meta = {}
        self._jobs = {}  # job id -> its Job under this out_root
        self._transient_failures = 0  # consecutive steps cut short by Redis errors
        # Taken from a stream but cut short by a Redis error: done first in the next step
        # (their entries stay pending here, so no other reader would see them for a while).
        self._again_submitted = {}  # entry id -> job id
        self._again_frames = {}  # (job id, frame) -> ReadyFrame
        self.written = deque(maxlen=WRITTEN_KEEP)  # recent (job, frame, paths) written here

    def meta(self, job_id: str) -> dict:
        """The job's (immutable) metadata, cached."""
        if job_id not in self._meta:
            self._meta[job_id] = self.farm.job(job_id)
        return self._meta[job_id]

    def job_spec(self, job_id: str):
        """The job's :class:`~rayfarm.scene.jobspec.Job` under this scheduler's out_root, cached."""
        if job_id not in self._jobs:
            self._jobs[job_id] = job_under(self.meta(job_id), self.out_root)
        return self._jobs[job_id]

    def forget(self, job_id: str) -> None:
        """Drop what is cached about a job (it settled or failed)."""
        self._meta.pop(job_id, None)
        self._jobs.pop(job_id, None)

    def step(self, block_s: float = 0.0) -> int:
        """Do each duty once; return how many things happened (0 = idle).

        ``block_s`` lets the wait for a ready frame block that long (no busy polling).
        A job's own errors are handled here (see the module doc); a transient Redis
        error ends the step and is raised (:meth:`tick` waits and goes on).
        """
        n = self.expand_submitted()
        now = self.clock()
        if now - self._last_reclaim >= self.reclaim_every_s:
            self._last_reclaim = now
            n += self.reclaim()
        n += self.assemble_ready(block_s)
        n += self.retry_frames()
        n += self.settle_finished()
        n += self.recount_queued()
        return n

    def tick(self, block_s: float = 0.0) -> int:
        """One :meth:`step` that never raises: after an error it logs and waits
        1 s, 2 s, 4 s ... (at most :data:`REDIS_RETRY_MAX_S`) while the errors last."""
        try:
            n = self.step(block_s)
        except Exception as exc:  # noqa: BLE001 - a scheduler stays up; per-job errors never get here
            self._transient_failures += 1
            delay = backoff_s(self._transient_failures, REDIS_RETRY_S, REDIS_RETRY_MAX_S)
            if is_transient(exc):
                log.warning("Redis unavailable (%s); retrying in %.0f s", reason_text(exc), delay)
            else:
                log.exception("scheduler step failed; retrying in %.0f s", delay)
            self.sleep(delay)
            return 0
        self._transient_failures = 0
        return n

    def run(self, until=None, poll_s=0.1) -> None:
        """Loop :meth:`tick` until ``until()`` is true (forever if None)."""
        while until is None or not until():
            self.tick(block_s=poll_s)

    def fail(self, job_id: str, reason: str) -> bool:
        """Fail a job for a permanent reason (it leaves the active set, status shows why);
        False if it had settled meanwhile (cancelled, say) or its record is gone."""
        self.forget(job_id)
        if self.farm.fail_job(job_id, reason):
            log.error("job %s failed: %s", job_id, reason, extra={"job": job_id})
            return True
        state = self.farm.state(job_id)
        if state is None:  # its record is gone: stop looking at it
            self.farm.r.zrem(q.active_key(), job_id)
        log.warning("job %s (%s): %s", job_id, state or "gone", reason)
        return False

    # duties ---------------------------------------------------------------------

    def expand_submitted(self) -> int:
        """Turn submitted jobs into queued tiles (one transaction per job)."""
        fresh = self.farm.take_submitted(self.id)
        taken = list(self._again_submitted.items()) + [e for e in fresh if e[0] not in self._again_submitted]
        self._again_submitted = {}
        n = 0
        for i, (entry_id, job_id) in enumerate(taken):
            try:
                n += self.expand_guarded(entry_id, job_id)
            except Exception:  # Redis trouble: these stay pending here; next step first
                self._again_submitted.update(taken[i:])
                raise
        return n

    def expand_guarded(self, entry_id: str, job_id: str) -> int:
        """:meth:`expand_one`, failing the job (not the scheduler) if it cannot be expanded."""
        try:
            return self.expand_one(entry_id, job_id)
        except Exception as exc:
            if is_transient(exc):
                raise
            self.fail(job_id, f"cannot expand the job: {reason_text(exc)}")
            self.drop_submitted(entry_id)
            return 0

    def drop_submitted(self, entry_id: str) -> None:
        """Acknowledge and delete a job's entry on the submitted stream."""
        self.farm.r.xack(q.submitted_stream(), q.SCHEDULERS_GROUP, entry_id)
        self.farm.r.xdel(q.submitted_stream(), entry_id)

    def expand_one(self, entry_id: str, job_id: str) -> int:
        """Check one submitted job's outputs under this root, then queue its tiles."""
        try:
            meta = self.farm.job(job_id)
        except QueueError:  # its record is gone
            self.drop_submitted(entry_id)
            return 0
        self.forget(job_id)
        self._meta[job_id] = meta
        settings = RenderSettings.from_dict(meta["settings"])
        self.check_outputs(job_id)
        payloads = tile_payloads(meta["frames"], settings)
        extra = self.affinity(meta)
        extra["queued_at"] = self.clock()
        if self.farm.expand(job_id, entry_id, payloads, extra):
            log.info("expanded %s into %d tiles", job_id, len(payloads), extra={"job": job_id})
            self.farm.record_event(job_id, "expanded", tiles=len(payloads), frames=len(meta["frames"]),
                                   scheduler=self.id)
            return 1
        return 0

    def check_outputs(self, job_id: str) -> None:
        """Raise now, before any tile is rendered, if the job's first or last frame cannot
        be written under this out_root (JobSpecError, ValueError) or, unless the job may
        overwrite, if any of its frames' files exist here already (OutputError, EEXIST:
        permanent). Each frame's path is checked again when it is written (a symlink or
        a file may appear meanwhile)."""
        from rayfarm.scheduler.output import refuse_existing_frames

        job = self.job_spec(job_id)
        for frame in {job.frames[0], job.frames[-1]}:
            job.output_base(frame)
        if self.farm.state(job_id) == q.SUBMITTED:  # none of its own frames written yet
            refuse_existing_frames(job)

    def affinity(self, meta: dict) -> dict:
        """Affinity fields for a job: its BVH key and until when only holders take tiles.

        Only set when a live worker already holds the key; otherwise anyone starts.
        """
        key, build_s = self.farm.known_bvh_key(meta["bvh_field"])
        if key is None:
            return {"bvh_key": None, "affinity_until": 0.0}
        holders = [w for w in self.farm.workers() if key in (w.get("bvh_keys") or [])]
        if not holders:
            return {"bvh_key": key, "affinity_until": 0.0}
        delay = min(max(build_s if build_s else DEFAULT_AFFINITY_S, MIN_AFFINITY_S), MAX_AFFINITY_S)
        return {"bvh_key": key, "affinity_until": self.clock() + delay}

    def each_active_job(self, what: str, duty) -> int:
        """``duty(job_id)`` for every active job; a job whose duty fails (not transiently)
        is failed with the reason, the others go on."""
        n = 0
        for job_id in self.farm.active_jobs():
            try:
                n += duty(job_id)
            except Exception as exc:
                if is_transient(exc):
                    raise
                self.fail(job_id, f"{what}: {reason_text(exc)}")
        return n

    def reclaim(self) -> int:
        """Requeue (or dead-letter) tiles whose worker's lease expired."""
        return self.each_active_job("cannot reclaim its expired leases", self.reclaim_job)

    def reclaim_job(self, job_id: str) -> int:
        """Requeue (or dead-letter) one job's tiles whose lease expired."""
        meta = self.meta(job_id)
        requeued, dead = self.farm.reclaim_expired(job_id, self.lease_s, int(meta.get("max_attempts", 3)))
        if requeued or dead:
            log.warning("%s: %d expired lease(s) requeued, %d tile(s) dead", job_id, requeued, dead,
                        extra={"job": job_id})
        return requeued + dead

    def assemble_ready(self, block_s: float = 0.0) -> int:
        """Assemble and write every frame whose last tile has landed."""
        fresh = self.farm.take_ready_frames(self.id, block_s=0.0 if self._again_frames else block_s)
        todo = list(self._again_frames.values())
        todo += [r for r in fresh if (r.job_id, r.frame) not in self._again_frames]
        self._again_frames = {}
        n = 0
        for i, ready in enumerate(todo):
            try:
                n += self.assemble_one(ready)
            except Exception:  # Redis trouble: these stay pending here; next step first
                self._again_frames.update({(r.job_id, r.frame): r for r in todo[i:]})
                raise
        return n

    def retry_frames(self) -> int:
        """Write again the frames whose failed write is due (their announcement is
        still pending; any scheduler may take them)."""
        n = 0
        due = self.farm.due_frame_errors(self.farm.active_jobs(), self.clock())
        for job_id, frame, record in due:
            n += self.assemble_one(ReadyFrame(record.get("entry") or "0-0", job_id, frame))
        return n

    def assemble_one(self, ready) -> int:
        """Assemble, write and record one frame, exactly once across schedulers.

        Raises only transient Redis errors; anything else about the frame is recorded
        and retried, or fails its job (:meth:`write_failed`).
        """
        try:
            return self._assemble(ready)
        except Exception as exc:
            if is_transient(exc):
                raise
            self.fail(ready.job_id, f"frame {ready.frame}: {reason_text(exc)}")
            self.farm.release_ready(ready)
            return 0

    def _assemble(self, ready) -> int:
        """The body of :meth:`assemble_one`: skip, back off, or claim and write."""
        state = self.farm.state(ready.job_id)
        if state in (None, q.CANCELLED, q.FAILED) or self.farm.frame_written(ready.job_id, ready.frame):
            self.farm.release_ready(ready)
            self.farm.clear_frame_error(ready.job_id, ready.frame)
            return 0
        failed = self.farm.frame_error(ready.job_id, ready.frame)
        if failed and float(failed["retry_at"]) > self.clock():
            return 0  # backing off after a failed write: retry_frames takes it when due
        if not self.farm.claim_frame(ready.job_id, ready.frame, self.id):
            return 0  # another scheduler is on it; its entry stays pending until it finishes
        try:
            try:
                return self.write_claimed(ready)
            except Exception as exc:
                if is_transient(exc):
                    raise
                return self.write_failed(ready, exc)
        except Exception:
            self._release_quietly(ready)  # so that the next step (or any scheduler) may retry at once
            raise

    def write_claimed(self, ready) -> int:
        """Assemble a frame we hold the claim on, write it (verified), record it written."""
        t0 = time.perf_counter()
        meta = self.meta(ready.job_id)
        settings = RenderSettings.from_dict(meta["settings"])
        tiles = split_tiles(settings.width, settings.height, settings.tile)
        tile_ids = [q.tile_id(ready.frame, i) for i in range(len(tiles))]
        blobs = tile_results_in_batches(self.farm, ready.job_id, tile_ids)
        rgba, totals, damaged = assemble_frame(settings, tiles, blobs)
        if damaged:  # never write a frame with a bad tile: render those again
            payloads = [tile_payload(ready.frame, i, tiles[i]) for i in damaged]
            self.farm.rerender(ready, payloads)
            for i in damaged:
                self.farm.record_event(ready.job_id, "rerender", tile=q.tile_id(ready.frame, i), scheduler=self.id)
            return 0
        base = Path(self.job_spec(ready.job_id).output_base(ready.frame))
        self.check_one_out_root(ready.job_id)
        metadata = self.frame_metadata(meta, ready.frame, totals, len(tiles))
        output = self.output_options(ready.job_id, base)
        output["channels"] = aov.file_channels(settings.passes)  # the EXR's: RGBA and the passes
        t1 = time.perf_counter()
        paths = [str(p) for p in self.write_frame(rgba, base, metadata, output=output)]
        write_seconds = time.perf_counter() - t1
        seconds = time.perf_counter() - t0
        quality = {k: v for k, v in totals.items() if k.startswith("error_")}
        if quality:
            quality["rays"] = totals["rays"]
        if self.farm.mark_written(ready, tile_ids, paths, seconds, write_seconds, quality=quality):
            FRAME_ASSEMBLY_SECONDS.observe(seconds)
            self.written.append((ready.job_id, ready.frame, paths))
            self.farm.record_event(ready.job_id, "written", frame=ready.frame, paths=paths, scheduler=self.id,
                                   seconds=round(seconds, 4))
            return 1
        return 0

    def output_options(self, job_id: str, base: Path) -> dict:
        """The job's ``[output]`` options for writing the frame at ``base``.

        Without ``overwrite``, files there that this job wrote itself may still be
        replaced: a write that a crash or a Redis error kept from being recorded is
        written again, and is not someone else's frame.
        """
        from rayfarm.scheduler.output import frame_written_by

        options = dict(self.job_spec(job_id).output_options)
        if not options["overwrite"]:
            options["overwrite"] = frame_written_by(base, job_id)
        return options

    def check_one_out_root(self, job_id: str) -> None:
        """Warn (log and ``status``) when schedulers with different ``--out-root``s write
        frames of one job: its frames would end up split between two trees."""
        first = self.farm.claim_out_root(job_id, str(self.out_root))
        if first != str(self.out_root) and job_id not in self._root_warned:
            self._root_warned.add(job_id)
            warning = (f"scheduler {self.id} writes frames of {job_id} under {self.out_root}, another under {first}: "
                       "the job's frames are split between two output roots")
            log.warning("%s", warning)
            self.farm.add_warning(job_id, warning)

    def write_failed(self, ready, exc: BaseException) -> int:
        """A frame could not be written: record why and retry it later, or fail the job
        (a permanent error, or the last attempt). The frame stays unwritten."""
        job_id, frame = ready.job_id, ready.frame
        reason = reason_text(exc)
        record = self.farm.record_frame_error(job_id, frame, reason, entry_id=ready.entry_id)
        self.farm.release_frame(job_id, frame)
        self.farm.record_event(job_id, "write-failed", frame=frame, attempt=record["attempts"], error=reason,
                               scheduler=self.id)
        if is_permanent(exc):
            self.fail(job_id, f"frame {frame} cannot be written: {reason}")
        elif record["attempts"] >= self.max_write_attempts:
            self.fail(job_id, f"frame {frame} could not be written in {record['attempts']} attempts: {reason}")
        else:
            log.warning("%s: frame %d not written (attempt %d of %d), retrying in %.0f s: %s", job_id, frame,
                        record["attempts"], self.max_write_attempts, record["retry_at"] - record["at"], reason)
            return 0
        self.farm.release_ready(ready)
        return 0

    def _release_quietly(self, ready) -> None:
        """Give up a frame's claim after a Redis error, if Redis lets us (a DEL is
        allowed even when it is out of memory); otherwise the claim expires."""
        try:
            self.farm.release_frame(ready.job_id, ready.frame)
        except redis.RedisError:
            pass

    def frame_metadata(self, meta: dict, frame: int, totals: dict, n_tiles: int) -> dict:
        """What goes in the EXR header (:func:`rayfarm.metadata.frame_metadata`): job,
        frame, settings, camera, this frame's timings."""
        return frame_metadata(meta["id"], meta["name"], frame, meta["settings"], meta["cameras"][str(frame)],
                              meta["bvh"], meta["scene"], n_tiles, totals)

    def settle_finished(self) -> int:
        """Mark jobs done (every frame written) or incomplete (the rest blocked by dead tiles)."""
        return self.each_active_job("cannot settle the job", self.settle_job)

    def settle_job(self, job_id: str) -> int:
        """Mark one job done or incomplete if it is finished; 1 if it was."""
        p = self.farm.progress(job_id)
        if p["state"] != q.QUEUED:
            return 0
        if p["frames_done"] == p["frames_total"]:
            self.forget(job_id)
            done = self.farm.settle(job_id, q.DONE)
            if done:  # once: one scheduler's transition wins
                self.write_contact_sheet(job_id)
            return int(done)
        if p["dead"] and p["queued"] == 0 and p["running"] == 0:
            dead_frames = {rec["tile"]["frame"] for rec in self.farm.dead_tiles(job_id).values()}
            if p["frames_done"] + len(dead_frames) == p["frames_total"]:
                return int(self.farm.settle(job_id, q.INCOMPLETE))
        return 0

    def write_contact_sheet(self, job_id: str):
        """Write a done job's frames as one grid of thumbnails beside them
        (:func:`~rayfarm.scheduler.contact_sheet.write_job_contact_sheet`, from the PNGs
        recorded as written) and record its path with the job; return it, or None when
        the job wrote no PNG. The job is done whatever happens here: a sheet that cannot
        be written (a PNG on another scheduler's disk, a full disk) is logged."""
        from rayfarm.scheduler.contact_sheet import write_job_contact_sheet

        try:
            job = job_under(self.farm.job(job_id), self.out_root)
            outputs = [path for _, paths in sorted(self.farm.outputs(job_id).items()) for path in paths]
            sheet = write_job_contact_sheet(job, outputs)
            if sheet:
                self.farm.record_contact_sheet(job_id, str(sheet))
                log.info("%s: contact sheet %s", job_id, sheet, extra={"job": job_id})
            return sheet
        except Exception as exc:  # noqa: BLE001 - see the docstring
            log.warning("%s: no contact sheet: %s", job_id, reason_text(exc), extra={"job": job_id})
            return None

    def recount_queued(self) -> int:
        """Every :data:`~rayfarm.queue.keys.RECOUNT_EVERY_S`, repair the farm's queue depth
        (KEDA's signal) from the tiles streams, in case a client changed a stream without
        it (one from before it existed). Counts as no work done."""
        now = self.clock()
        if now - self._last_recount < q.RECOUNT_EVERY_S:
            return 0
        self._last_recount = now
        before, after = self.farm.recount_queued()
        if before != after:
            log.warning("queued-tiles signal was %d, the streams hold %d queued tiles: repaired", before, after)
        return 0
