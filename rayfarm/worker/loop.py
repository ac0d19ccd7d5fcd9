"""The worker loop: claim a tile, render it, store it, acknowledge it; heartbeat meanwhile.

``run_worker(client, renderer, clock=...)`` is the whole worker. The renderer is
injected (the CLI wires :class:`rayfarm.worker.renderer.OpenCLRenderer`), so the
queue protocol is tested on its own. A renderer has three methods:

* ``prepare(meta, scene_blobs) -> Prepared``: load the scene's meshes (blobs in
  :func:`rayfarm.queue.scene_hashes` order, verified, from this worker's disk copies
  or Redis after the memory check: :mod:`rayfarm.worker.scenes`) and their BVHs once
  per scene and build setting (the worker keeps the result);
* optionally ``prefetch_bvh(key) -> context manager or None``: start reading a BVH entry
  whose key the farm learned for this scene before, while ``prepare`` decodes the blobs;
  its value goes to ``prepare(..., early=...)`` (:meth:`Worker._early_bvh`);
* ``render(handle, meta, frame, tile) -> (rgba, stats)``: ``rgba`` is float32
  ``(h*k, w*k, 4)``, the supersampled tile (5 channels with an error target: the
  last is each pixel's error estimate); ``stats`` a dict with ``rays``;
* ``held_keys() -> list``: the BVH keys this worker holds (memory and disk), which
  it reports in its heartbeat for affinity (optionally ``held_keys_by_tier()``).

Jobs are tried in priority order (higher first, then submit order). A job whose
BVH another live worker holds is left to the holders until ``affinity_until``.
Tiles are box-downsampled here, before they travel: tile edges are on output
pixels, so this equals downsampling the whole frame, with k^2 fewer bytes. The
filter, compression and store run on a finisher thread while the next tile renders
(and claim the tile after that in the same round trip), so the farm's per-tile cost
stays off the render's critical path. Every tile in hand (rendering, prefetched,
being stored) has its lease extended by the heartbeat until it is released.
"""

import contextlib
import logging
import os
import queue
import socket
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, is_dataclass

import redis

from rayfarm import failure
from rayfarm import queue as q
from rayfarm.kernels.settings import Tile
from rayfarm import passes
from rayfarm.procmetrics import TILE_RENDER_SECONDS
from rayfarm.tileformat import encode_tile
from rayfarm.worker.scenes import SceneSource, available_memory_bytes

log = logging.getLogger("rayfarm.worker")

PREPARED_KEEP = 4  # scenes kept prepared per worker (the BVH cache bounds bytes itself)
JOBS_REFRESH_S = 0.5  # how often a busy worker re-reads the list of active jobs
# A prefetched claim older than this is re-checked for cancellation before it starts;
# a younger one is as fresh as a claim made now (about one round trip).
PREFETCH_RECHECK_S = 0.005
# How often a render loop waiting for the finisher's claim looks at the stop flag.
PREFETCH_WAIT_S = 0.05
# Tiles rendered faster than this are stored on the render thread (no hand-off).
INLINE_FINISH_S = 0.002
REDIS_RETRY_S = 2.0  # wait between attempts while Redis is unreachable
STOPPED_TTL_S = 300.0  # a stopped worker's last record stays in `status` this long
# Read a scene's BVH entry on a thread while its blobs are decoded (Worker._early_bvh).
# When redis-py parsed the entry's chunks in Python (GIL held) it made a 4M-triangle Redis
# hit slower on the 2-core dev machine (fetch to BVH ready 2.3 -> 2.7 s). Since the chunks
# are received straight into the buffer (queue.chunks, recv_into without the GIL) it pays
# there: scene blob fetched, then decode + BVH from Redis, interleaved, quiet, medians of
# 12 / 15 rounds: 4M 0.785 -> 0.733 s (best 0.740 -> 0.625), 1M 0.217 -> 0.206 s.
EARLY_BVH = True


def job_bvh_layout(meta: dict) -> str:
    """The job's device BVH layout; jobs submitted before layouts existed used the seed's."""
    return (meta.get("bvh") or {}).get("layout", "seed")


def tile_channels(meta: dict) -> tuple:
    """The channel names of the job's tiles (:func:`rayfarm.passes.channel_names`)."""
    settings = meta["settings"]
    return passes.channel_names(settings.get("passes", ()), settings.get("target_error"))


@dataclass
class Prepared:
    """A scene ready to trace, with what the BVH cache did to get it there."""

    handle: object
    bvh_key: str = None
    bvh_counters: dict = field(default_factory=dict)  # builds, hits_<tier>, build_seconds, wait_seconds
    build_seconds: float = None
    jobs: set = field(default_factory=set)  # jobs whose BVH counters already count this scene
    # seconds of each stage of the prepare (verify, bvh, upload; the worker adds fetch)
    # and where the BVH came from: the job's "prepared" event (rayfarm.queue.events)
    stages: dict = field(default_factory=dict)
    bvh_source: str = None


def stats_dict(stats) -> dict:
    """A renderer's TileStats (dataclass, dict or object) as a JSON-safe dict."""
    if stats is None:
        return {}
    if hasattr(stats, "to_dict"):
        d = stats.to_dict()
    elif is_dataclass(stats):
        d = asdict(stats)
    elif isinstance(stats, dict):
        d = dict(stats)
    else:
        d = dict(vars(stats))
    rays = getattr(stats, "rays", None)
    if rays is not None and "rays" not in d:
        d["rays"] = int(rays)
    return {k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v)) for k, v in d.items()}


def error_text(exc: BaseException, worker_id: str) -> str:
    """One line naming the error, where it was raised and on which worker."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno}" if tb else ""
    return f"{type(exc).__name__}: {exc}{where} (worker {worker_id})"


def default_worker_id() -> str:
    """host-pid-random: unique across machines and restarts."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:4]}"


class Worker:
    """One worker: claims and renders in the caller's thread; a finisher thread filters,
    compresses and stores each rendered tile while the next one renders; a heartbeat
    thread publishes state and extends the leases of every tile in hand."""

    def __init__(self, client, renderer, clock=time.time, sleep=time.sleep, worker_id=None,
                 lease_s=q.DEFAULT_LEASE_S, poll_s=0.05, stop=None, downsample=None, scene_cache_dir=None,
                 available_memory=available_memory_bytes, early_bvh=EARLY_BVH):
        self.farm = q.FarmQueue(client, clock)
        self.renderer = renderer
        self.scenes = SceneSource(self.farm, scene_cache_dir, available_memory, count=self.count)
        self.clock = clock
        self.sleep = sleep
        self.id = worker_id or default_worker_id()
        self.lease_s = float(lease_s)
        self.heartbeat_s = self.lease_s * q.HEARTBEAT_FRACTION
        self.poll_s = poll_s
        self.stop = stop or threading.Event()
        self.current = None  # the Claim being rendered
        self.held = {}  # entry id -> Claim: every tile leased to us (rendering or being stored)
        # entry ids of held tiles being stored, requeued or dropped: a lease that Redis has just
        # acknowledged is not "taken over" when a heartbeat finds it gone (beat_now)
        self.settling = set()
        self.prefetched = []  # (claim, perf_counter at claim) the finisher took for the render loop (<= 1)
        self.prepared = OrderedDict()  # "bvh_field|layout" -> Prepared
        self.metas = {}
        self._jobs = []
        self._jobs_at = -1e18
        self._lock = threading.Lock()  # counters and ``held`` are touched by three threads
        # Set while the finisher's store also claims the next tile: the render loop waits
        # for that claim instead of racing it (a race let a lower-priority tile, claimed by
        # the render loop while the finisher's claim held the last higher one, go first).
        self._prefetching = threading.Condition(self._lock)
        self._prefetch_in_flight = False
        self._jobs_lock = threading.Lock()
        self._finish_q = queue.Queue(maxsize=1)  # rendered tiles waiting for the finisher
        self._finisher_busy = False
        self.blocklisted = set()  # jobs this worker failed too often (rayfarm.failure)
        self.unfit = set()  # jobs whose scenes are too big for this worker's memory
        self.quarantined = False
        self.transient_failures = 0
        self.counters = {"tiles_done": 0, "tiles_failed": 0, "rays": 0, "render_seconds": 0.0,
                         "busy_seconds": 0.0, "filter_seconds": 0.0, "finish_seconds": 0.0,
                         "bvh_builds": 0, "bvh_build_seconds": 0.0, "bvh_wait_seconds": 0.0,
                         "tlas_builds": 0, "scene_fetches_redis": 0, "scene_hits_disk": 0}
        self.state = "starting"
        self._downsample = downsample
        self.early_bvh = early_bvh

    # the loop -----------------------------------------------------------------

    def run(self, max_tiles=None, idle_exit_s=None) -> dict:
        """Work until stopped (or ``max_tiles`` done, or idle ``idle_exit_s``); return counters."""
        beat = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        finisher = threading.Thread(target=self._finish_loop, name="finisher", daemon=True)
        self.beat_now()
        beat.start()
        finisher.start()
        idle_since = self.clock()
        done = 0
        rendered = None  # the last rendered tile, handed to the finisher after the next claim
        try:
            while not self.stop.is_set():
                t0 = time.perf_counter()
                try:
                    claim = self.next_claim()
                except (redis.ConnectionError, redis.TimeoutError) as exc:
                    # Redis restarting: tiles in hand are redelivered if their leases lapse.
                    log.warning("Redis unavailable (%s); retrying in %.0f s", exc, REDIS_RETRY_S)
                    self.stop.wait(REDIS_RETRY_S)
                    continue
                if rendered is not None:
                    # Hand off only now, so this claim's round trip does not queue behind
                    # the store at the server.
                    self._finish_q.put(rendered)
                    rendered = None
                if claim is None:
                    self.state = "quarantined" if self.quarantined else "idle"
                    self._jobs_at = -1e18  # idle: look for new jobs on every poll, not every 0.5 s
                    if idle_exit_s is not None and self.clock() - idle_since >= idle_exit_s:
                        break
                    self.sleep(self.poll_s)
                    continue
                rendered = self.process(claim)
                if rendered is not None and self._finish_inline(rendered):
                    rendered = None
                # Claim to end of render on this thread; minus render time it is the farm's cost.
                self.count(busy_seconds=time.perf_counter() - t0)
                idle_since = self.clock()
                done += 1
                if max_tiles is not None and done >= max_tiles:
                    break
        finally:
            self.stop.set()  # no more prefetching
            if rendered is not None:
                self._finish_q.put(rendered)
            self._finish_q.put(None)  # the finisher stores what it holds, then ends
            finisher.join()
            for claim, _ in self.prefetched:  # claimed but never started: hand them back
                try:
                    self.settle(claim)
                    self.farm.requeue(claim, uncount=True)
                finally:
                    self.release(claim)
            self.prefetched = []
            beat.join(timeout=5)
            self.state = "stopped"
            self.beat_now(ttl_s=STOPPED_TTL_S)  # final counters stay visible a while
        return dict(self.counters)

    def count(self, **increments) -> None:
        """Add to the counters (thread-safe)."""
        with self._lock:
            for name, value in increments.items():
                self.counters[name] = self.counters.get(name, 0) + value

    def jobs(self) -> list:
        """Active job metadata in the order to try: priority high first, then oldest."""
        now = self.clock()
        with self._jobs_lock:  # the render loop and the finisher both ask
            return self._refresh_jobs(now)

    def _refresh_jobs(self, now) -> list:
        """Re-read the active jobs at most every JOBS_REFRESH_S."""
        if now - self._jobs_at >= JOBS_REFRESH_S:
            self._jobs_at = now
            ids = self.farm.active_jobs()
            for gone in set(self.metas) - set(ids):  # finished or cancelled: forget
                del self.metas[gone]
            for job_id in ids:
                if job_id not in self.metas:
                    try:
                        self.metas[job_id] = self.farm.job(job_id)
                    except q.QueueError:
                        continue
            # the one field that changes while a job runs (`rayfarm priority`, the dashboard)
            for job_id, priority in self.farm.priorities(list(self.metas)).items():
                self.metas[job_id]["priority"] = priority
            self._jobs = sorted((self.metas[j] for j in ids if j in self.metas),
                                key=lambda m: (-int(m["priority"]), int(m["seq"])))
        return self._jobs

    def may_take(self, meta: dict) -> bool:
        """Affinity: take a job's tiles if we hold its BVH, nobody does, or the delay passed."""
        key = meta.get("bvh_key")
        if not key or self.clock() >= float(meta.get("affinity_until") or 0):
            return True
        return key in set(self.held_keys())

    def _fail_if_nobody_left(self, job_id: str, err: str) -> None:
        """Fail the job when every live worker is blocklisted for it: nothing could finish it."""
        live = {w["id"] for w in self.farm.live_workers()} | {self.id}
        blocked = self.farm.blocklisted(job_id)
        if live <= blocked:
            self.farm.fail_job(job_id, f"every live worker ({len(live)}) is blocklisted for this job or too small "
                                       f"for it; last error: {err}")

    def candidates(self) -> list:
        """Ids of the jobs this worker may take tiles from now, in the order to try:
        none when quarantined, never a job it is blocklisted for."""
        if self.quarantined:
            return []
        left = self.blocklisted | self.unfit
        return [m["id"] for m in self.jobs() if m["id"] not in left and self.may_take(m)]

    def next_claim(self):
        """The next tile to render, by priority and affinity; None if there is none.

        Usually the finisher already claimed it, in the same round trip as its last store.
        """
        with self._lock:
            while self._prefetch_in_flight and not self.stop.is_set():
                self._prefetching.wait(timeout=PREFETCH_WAIT_S)
            ready, claimed_at = self.prefetched[0] if self.prefetched else (None, 0.0)
        if ready is not None:
            # Claimed while the last tile rendered: unless that was a moment ago, check
            # the job was not cancelled since (the cancel boundary is one tile). It stays
            # in ``prefetched`` until decided, so a Redis error here cannot orphan it.
            fresh = time.perf_counter() - claimed_at < PREFETCH_RECHECK_S
            keep = fresh or self.farm.state(ready.job_id) == q.QUEUED
            with self._lock:
                self.prefetched.pop(0)
            if keep:
                return ready
            try:
                self.settle(ready)
                self.farm.drop(ready)
            finally:
                self.release(ready)
        claim = self.farm.claim_next(self.candidates(), self.id)
        if claim is not None:
            with self._lock:
                self.held[claim.entry_id] = claim
        return claim

    def settle(self, claim) -> None:
        """Mark a held tile as about to be stored, requeued or dropped, before the Redis call
        that ends its lease (:meth:`release` forgets it after)."""
        with self._lock:
            self.settling.add(claim.entry_id)

    def release(self, claim) -> None:
        """Forget a tile that is stored, requeued or dead (its lease is no longer ours)."""
        with self._lock:
            self.held.pop(claim.entry_id, None)
            self.settling.discard(claim.entry_id)

    def _taken_over(self, claim) -> bool:
        """Whether a tile whose lease could not be extended was taken from us: still held
        and not being settled by this worker (then Redis acknowledged it for us)."""
        with self._lock:
            return claim.entry_id in self.held and claim.entry_id not in self.settling

    def process(self, claim):
        """Render one claimed tile; return it for the finisher, or None if handed back / failed."""
        meta = self.metas.get(claim.job_id) or self.farm.job(claim.job_id)
        max_attempts = int(meta.get("max_attempts", failure.DEFAULT_MAX_ATTEMPTS))
        exhausted = failure.exhausted_before_start(claim.attempts, max_attempts)
        if exhausted or self.stop.is_set():
            # A lease we hold but will not render must never be left to the heartbeat.
            try:
                self.settle(claim)
                if exhausted:  # counted at claim time, from queued jobs only
                    self.farm.dead_letter(claim, self.farm.last_error(claim) or "too many attempts",
                                          claim.attempts - 1)
                else:
                    self.farm.requeue(claim, uncount=True)  # stopping: hand it back untouched
            finally:
                self.release(claim)
            return None
        self.current, self.state = claim, "rendering"
        try:
            rgba, stats, seconds = self.render_claim(meta, claim)
        except Exception as exc:  # any failure of this tile: record it, retry or give up
            self.fail(claim, meta, exc)
            return None
        finally:
            self.current, self.state = None, "quarantined" if self.quarantined else "idle"
        self.transient_failures = 0
        return (claim, meta, rgba, stats, seconds)

    def fail(self, claim, meta: dict, exc: BaseException) -> None:
        """Handle a failed tile by the failure policy (rayfarm.failure): fail the job on a
        permanent error, hand the tile back uncounted on a worker-local or transient one,
        else count it against the tile (dead-lettered on its last attempt); worker-local
        and tile errors also count against this worker."""
        max_attempts = int(meta.get("max_attempts", failure.DEFAULT_MAX_ATTEMPTS))
        kind = failure.classify(exc)
        err = error_text(exc, self.id)
        log.warning("tile %s of %s failed (%s error, attempt %d/%d): %s", claim.tile_id, claim.job_id, kind,
                    claim.attempts, max_attempts, err, extra={"job": claim.job_id, "tile": claim.tile_id})
        self.count(tiles_failed=1)
        self.settle(claim)
        try:
            if kind == failure.PERMANENT:
                self.farm.drop(claim)
                self.farm.fail_job(claim.job_id, err)
                outcome = "job failed"
            elif kind in (failure.UNFIT, failure.WORKER, failure.TRANSIENT):
                self.farm.requeue(claim, error=err, uncount=True)
                outcome = "handed back"
            elif failure.is_last_attempt(claim.attempts, max_attempts):
                self.farm.dead_letter(claim, err, claim.attempts)
                outcome = "dead-lettered"
            else:
                self.farm.requeue(claim, error=err)
                outcome = "requeued"
            self.farm.record_event(claim.job_id, "failed", tile=claim.tile_id, worker=self.id, attempt=claim.attempts,
                                   kind=kind, error=err, outcome=outcome)
            if kind == failure.UNFIT:  # too small for this job, not at fault: leave it, count nothing
                self.leave_job(claim.job_id, err)
            elif kind == failure.WORKER:  # every one counts: the worker is at fault whatever the tile
                self.count_against_worker(claim.job_id, f"{claim.tile_id}@{claim.attempts}:{uuid.uuid4().hex[:8]}", err)
            elif kind == failure.TILE:  # once per tile: a poisoned tile is the tile's fault
                self.count_against_worker(claim.job_id, claim.tile_id, err)
        finally:
            self.release(claim)
        if kind == failure.TRANSIENT:
            self.transient_failures += 1
            self.stop.wait(failure.backoff_s(self.transient_failures))

    def leave_job(self, job_id: str, err: str) -> None:
        """Take no more tiles of ``job_id`` (too small for it): blocklisted for the job, so
        the job fails when no live worker is left for it, but not toward quarantine."""
        if job_id in self.unfit:
            return
        self.farm.blocklist(job_id, self.id)
        self.unfit.add(job_id)
        log.error("worker %s leaves job %s, too small for it: %s", self.id, job_id, err)
        self._fail_if_nobody_left(job_id, err)

    def count_against_worker(self, job_id: str, what: str, err: str) -> None:
        """Count failure ``what`` against this worker on ``job_id``: blocklist it for the job
        past BLOCKLIST_AFTER (failing the job if no live worker is left for it);
        quarantine it once blocklisted on QUARANTINE_AFTER jobs."""
        failures = self.farm.record_worker_failure(job_id, self.id, what)
        if not failure.should_blocklist(failures) or job_id in self.blocklisted:
            return
        self.farm.blocklist(job_id, self.id)
        self.blocklisted.add(job_id)
        log.error("worker %s blocklisted for job %s after %d failures", self.id, job_id, failures)
        self._fail_if_nobody_left(job_id, err)
        if failure.should_quarantine(len(self.blocklisted)):
            self.quarantined = True
            log.error("worker %s quarantined: blocklisted on %d jobs (%s); it takes no more tiles",
                      self.id, len(self.blocklisted), ", ".join(sorted(self.blocklisted)))

    def render_claim(self, meta: dict, claim):
        """(supersampled rgba, stats dict, render seconds) for one tile."""
        prepared = self.prepare(meta, int(claim.tile["frame"]))
        t = claim.tile
        t0 = time.perf_counter()
        built = getattr(prepared.handle, "tlas_builds", 0)
        rgba, stats = self.renderer.render(prepared.handle, meta, int(t["frame"]),
                                           Tile(t["x0"], t["y0"], t["w"], t["h"]))
        seconds = time.perf_counter() - t0
        TILE_RENDER_SECONDS.observe(seconds)
        self._record_tlas(meta, getattr(prepared.handle, "tlas_builds", 0) - built)
        k = int(meta["settings"]["supersampling"])
        expected = (t["h"] * k, t["w"] * k, len(tile_channels(meta)))
        if tuple(rgba.shape) != expected:
            raise ValueError(f"renderer returned {tuple(rgba.shape)} for a tile needing {expected}")
        stats = stats_dict(stats)
        stats["seconds"] = seconds
        return rgba, stats, seconds

    def _record_tlas(self, meta: dict, builds: int) -> None:
        """Count top-level builds (one per frame a worker renders tiles of) for the job."""
        if builds > 0:
            self.farm.record_bvh(meta["id"], {"tlas_builds": builds})
            self.count(tlas_builds=builds)

    def finish(self, claim, meta: dict, rgba, stats: dict, seconds: float) -> int:
        """Downsample (each channel by its rule: the box filter, or the pixel's centre
        subpixel), compress and store one rendered tile (on the finisher thread)."""
        t0 = time.perf_counter()
        names = tile_channels(meta)
        filtered = passes.downsample(rgba, int(meta["settings"]["supersampling"]), names, box=self.downsample)
        t1 = time.perf_counter()
        rays = int(stats.get("rays", 0) or 0)
        blob = encode_tile(filtered, stats, names)
        with self._lock:
            prefetch = self._prefetch_in_flight = not self.prefetched and not self.stop.is_set()
        try:
            then = self.candidates() if prefetch else None
            self.settle(claim)
            code = self.farm.store(claim, blob, int(meta["tiles_per_frame"]), rays, seconds, then_claim=then,
                                   consumer=self.id)
            if then:  # the next tile, claimed in the same round trip, for the render loop
                code, nxt = code
                if nxt is not None:
                    with self._lock:
                        self.held[nxt.entry_id] = nxt
                        self.prefetched.append((nxt, time.perf_counter()))
        finally:
            with self._lock:
                self._prefetch_in_flight = False
                self._prefetching.notify_all()
        self.count(tiles_done=1, rays=rays, render_seconds=seconds, filter_seconds=t1 - t0,
                   finish_seconds=time.perf_counter() - t1)
        return code

    def _finish_inline(self, item) -> bool:
        """Finish a tile on this thread when its render was shorter than a store and the
        finisher is idle: overlapping buys nothing then, and a hand-off costs a thread
        switch. Returns whether it did."""
        if item[4] >= INLINE_FINISH_S or self._finisher_busy or not self._finish_q.empty():
            return False
        self._finish_guarded(item)
        return True

    def _finish_loop(self) -> None:
        """Store rendered tiles until the sentinel None arrives."""
        while True:
            item = self._finish_q.get()
            if item is None:
                return
            self._finisher_busy = True
            try:
                self._finish_guarded(item)
            finally:
                self._finisher_busy = False

    def _finish_guarded(self, item) -> None:
        """:meth:`finish`, turning any failure into a retry of the tile."""
        claim, meta = item[0], item[1]
        try:
            self.finish(*item)
        except Exception as exc:  # the tile failed after rendering (filter, Redis): retry it
            try:
                self.fail(claim, meta, exc)
            except Exception as exc2:  # Redis is gone: the lease expires and it is redelivered
                log.error("cannot record failure of tile %s: %s", claim.tile_id, exc2)
        finally:
            self.release(claim)

    def downsample(self, rgba, k):
        """The box filter (``rayfarm.downsample`` unless one was injected)."""
        if self._downsample is None:
            from rayfarm.downsample import box_downsample

            self._downsample = box_downsample
        return self._downsample(rgba, k)

    def prepare(self, meta: dict, frame: int = None) -> Prepared:
        """The prepared scene for this job's ``frame`` (meshes fetched by hash, verified,
        BVHs from the cache): one per job, or per frame's mesh set for sequences."""
        mesh_ids = q.scene_mesh_ids(meta, frame)
        field_ = meta["bvh_field"]
        if len(mesh_ids) != len(q.scene_hashes(meta)):
            field_ += ":" + ",".join(map(str, mesh_ids))
        held = field_ + "|" + job_bvh_layout(meta)  # one upload per device layout
        with self._lock:
            prepared = self.prepared.get(held)
            if prepared is not None:
                self.prepared.move_to_end(held)
        if prepared is not None:
            if prepared.bvh_counters and meta["id"] not in prepared.jobs:
                # Another job's scene, already in this worker's memory: that is a memory
                # hit for this job too, else its status would show no BVH source at all.
                prepared.jobs.add(meta["id"])
                self.farm.record_bvh(meta["id"], {"hits_memory": 1})
                self.count(bvh_hits_memory=1)
            return prepared
        # SceneError if over this worker's memory, CacheIntegrityError if corrupt: both fail the job
        t0 = time.perf_counter()
        blobs = self.scenes.fetch(q.scene_hashes(meta, mesh_ids))
        fetch_s = time.perf_counter() - t0
        with self._early_bvh(field_) as early:  # the BVH entry comes while the blobs are decoded
            extra = {} if early is None else {"early": early}
            prepared = self.renderer.prepare(meta, blobs, mesh_ids, **extra)
        del blobs  # the device holds the scene now; the blobs go with the renderer's meshes
        self._record_stages(meta["id"], prepared, fetch_s)
        with self._lock:
            self.prepared[held] = prepared
            while len(self.prepared) > PREPARED_KEEP:
                self.prepared.popitem(last=False)
        counters = dict(prepared.bvh_counters)
        prepared.jobs.add(meta["id"])
        if counters:
            self.farm.record_bvh(meta["id"], counters)
            self.count(bvh_builds=counters.get("builds", 0), bvh_build_seconds=counters.get("build_seconds", 0.0),
                       bvh_wait_seconds=counters.get("wait_seconds", 0.0),
                       **{"bvh_" + n: v for n, v in counters.items() if n.startswith("hits_")})
        if prepared.bvh_key:
            self.farm.learn_bvh_key(field_, prepared.bvh_key, prepared.build_seconds)
        self.beat_now()  # publish the new key at once, for affinity
        return prepared

    def _early_bvh(self, field_: str):
        """The renderer's early read of the BVH entry that ``field_`` (scene and build setting)
        gave before, by the key the farm learned for it (``prefetch_bvh``: issue 15, "Time
        to first tile"); a null context when ``early_bvh`` is off (:data:`EARLY_BVH`), no
        key is known, the renderer has no early read, or it needs none (memory holds it).

        It starts once the blobs are here, not with the manifests: when redis-py parsed
        replies in Python, with the GIL held, a BVH entry read beside the scene's own read
        slowed both (4M triangles: fetch to BVH 1.6-1.8 s -> 2.0-2.2 s), and both reads
        share one socket's bandwidth anyway. After the fetch it overlaps the blob's decode
        and check and the triangles' key hash, which release the GIL."""
        start = getattr(self.renderer, "prefetch_bvh", None) if self.early_bvh else None
        key = self.farm.known_bvh_key(field_)[0] if start is not None else None
        early = start(key) if key else None
        return early if early is not None else contextlib.nullcontext()

    def _record_stages(self, job_id: str, prepared: Prepared, fetch_s: float) -> None:
        """One "prepared" event with the seconds of each stage of getting the scene onto the
        device (``render --json`` reports them: where a big scene's time goes)."""
        stages = {"fetch": fetch_s, **prepared.stages}
        fields = {f"{name}_seconds": round(float(v), 6) for name, v in stages.items()}
        self.farm.record_event(job_id, "prepared", worker=self.id, bvh_source=prepared.bvh_source, **fields)

    # heartbeat ----------------------------------------------------------------

    def held_keys(self) -> list:
        """BVH keys held here: the renderer's (memory and disk) and the prepared ones.

        Called from the heartbeat thread too, while the render thread changes
        ``prepared``: read a snapshot under the lock.
        """
        keys = list(getattr(self.renderer, "held_keys", lambda: [])() or [])
        with self._lock:
            prepared = list(self.prepared.values())
        keys += [p.bvh_key for p in prepared if p.bvh_key]
        return sorted(set(keys))

    def beat_now(self, ttl_s=None) -> None:
        """Publish this worker's state and extend the lease on every tile in hand."""
        with self._lock:
            in_hand = list(self.held.values())
            counters = dict(self.counters)
        for claim in in_hand:
            if not self.farm.extend(claim, self.id) and self._taken_over(claim):
                log.warning("lease on %s of %s was taken over; its result will be stored once anyway",
                            claim.tile_id, claim.job_id)
        current = self.current
        fields = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "state": self.state,
            "current": f"{current.job_id}/{current.tile_id}" if current else None,
            "bvh_keys": self.held_keys(),
            "blocklisted": sorted(self.blocklisted),
            "too_small_for": sorted(self.unfit),
            "bvh_keys_by_tier": {tier: len(keys) for tier, keys in
                                 getattr(self.renderer, "held_keys_by_tier", dict)().items()},
            **counters,
        }
        fields["beat_every_s"] = self.heartbeat_s
        self.farm.heartbeat(self.id, fields,
                            ttl_s=ttl_s or self.heartbeat_s * q.WORKER_TTL_FACTOR + q.LOST_VISIBLE_S)

    def _heartbeat_loop(self) -> None:
        """Beat every lease/3 until stopped; a failed beat is logged, not fatal."""
        while not self.stop.wait(self.heartbeat_s):
            try:
                self.beat_now()
            except Exception as exc:  # Redis blip: the next beat retries
                log.warning("heartbeat failed: %s", exc)


def run_worker(client, renderer, clock=time.time, **options) -> dict:
    """Run one worker until stopped; ``options`` go to :class:`Worker` and :meth:`Worker.run`."""
    run_opts = {k: options.pop(k) for k in ("max_tiles", "idle_exit_s") if k in options}
    return Worker(client, renderer, clock=clock, **options).run(**run_opts)
