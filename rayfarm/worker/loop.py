"""The worker loop: claim a tile, render it, store it, acknowledge it; heartbeat meanwhile.

``run_worker(client, renderer, clock=...)`` is the whole worker. The renderer is
injected (the CLI wires :class:`rayfarm.worker.renderer.OpenCLRenderer`), so the
queue protocol is tested on its own. A renderer has three methods:

* ``prepare(meta, scene_blob) -> Prepared``: load the scene and its BVH once per
  scene and build setting (the worker keeps the result);
* ``render(handle, meta, frame, tile) -> (rgba, stats)``: ``rgba`` is float32
  ``(h*k, w*k, 4)``, the supersampled tile; ``stats`` a dict with ``rays``;
* ``held_keys() -> list``: the BVH keys this worker holds (memory and disk), which
  it reports in its heartbeat for affinity.

Jobs are tried in priority order (higher first, then submit order). A job whose
BVH another live worker holds is left to the holders until ``affinity_until``.
Tiles are box-downsampled here, before they travel: tile edges are on output
pixels, so this equals downsampling the whole frame, with k^2 fewer bytes.
"""

import logging
import os
import socket
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, is_dataclass

from rayfarm import queue as q
from rayfarm.kernels.settings import Tile
from rayfarm.scheduler.tileresult import encode_tile

log = logging.getLogger("rayfarm.worker")

PREPARED_KEEP = 4  # scenes kept prepared per worker (the BVH cache bounds bytes itself)
JOBS_REFRESH_S = 0.5  # how often the list of active jobs is re-read
STOPPED_TTL_S = 300.0  # a stopped worker's last record stays in `status` this long


@dataclass
class Prepared:
    """A scene ready to trace, with what the BVH cache did to get it there."""

    handle: object
    bvh_key: str = None
    bvh_counters: dict = field(default_factory=dict)  # builds, hits_<tier>, build_seconds, wait_seconds
    build_seconds: float = None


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
    """One worker: a claim loop in the caller's thread, a heartbeat thread beside it."""

    def __init__(self, client, renderer, clock=time.time, sleep=time.sleep, worker_id=None,
                 lease_s=q.DEFAULT_LEASE_S, poll_s=0.05, stop=None, downsample=None):
        self.farm = q.FarmQueue(client, clock)
        self.renderer = renderer
        self.clock = clock
        self.sleep = sleep
        self.id = worker_id or default_worker_id()
        self.lease_s = float(lease_s)
        self.heartbeat_s = self.lease_s * q.HEARTBEAT_FRACTION
        self.poll_s = poll_s
        self.stop = stop or threading.Event()
        self.current = None  # the Claim being rendered
        self.prepared = OrderedDict()  # bvh_field -> Prepared
        self.metas = {}
        self._jobs = []
        self._jobs_at = -1e18
        self.counters = {"tiles_done": 0, "tiles_failed": 0, "rays": 0, "render_seconds": 0.0,
                         "busy_seconds": 0.0, "filter_seconds": 0.0, "bvh_builds": 0, "bvh_build_seconds": 0.0, "bvh_wait_seconds": 0.0}
        self.state = "starting"
        self._downsample = downsample

    # the loop -----------------------------------------------------------------

    def run(self, max_tiles=None, idle_exit_s=None) -> dict:
        """Work until stopped (or ``max_tiles`` done, or idle ``idle_exit_s``); return counters."""
        beat = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        self.beat_now()
        beat.start()
        idle_since = self.clock()
        done = 0
        try:
            while not self.stop.is_set():
                t0 = time.perf_counter()
                claim = self.next_claim()
                if claim is None:
                    self.state = "idle"
                    if idle_exit_s is not None and self.clock() - idle_since >= idle_exit_s:
                        break
                    self.sleep(self.poll_s)
                    continue
                self.process(claim)
                # Claim to acknowledgement; minus render_seconds it is the farm's cost per tile.
                self.counters["busy_seconds"] += time.perf_counter() - t0
                idle_since = self.clock()
                done += 1
                if max_tiles is not None and done >= max_tiles:
                    break
        finally:
            self.stop.set()
            beat.join(timeout=5)
            self.state = "stopped"
            self.beat_now(ttl_s=STOPPED_TTL_S)  # final counters stay visible a while
        return dict(self.counters)

    def jobs(self) -> list:
        """Active job metadata in the order to try: priority high first, then oldest."""
        now = self.clock()
        if now - self._jobs_at >= JOBS_REFRESH_S:
            self._jobs_at = now
            ids = self.farm.active_jobs()
            for job_id in ids:
                if job_id not in self.metas:
                    try:
                        self.metas[job_id] = self.farm.job(job_id)
                    except q.QueueError:
                        continue
            self._jobs = sorted((self.metas[j] for j in ids if j in self.metas),
                                key=lambda m: (-int(m["priority"]), int(m["seq"])))
        return self._jobs

    def may_take(self, meta: dict) -> bool:
        """Affinity: take a job's tiles if we hold its BVH, nobody does, or the delay passed."""
        key = meta.get("bvh_key")
        if not key or self.clock() >= float(meta.get("affinity_until") or 0):
            return True
        return key in set(self.held_keys())

    def next_claim(self):
        """The next tile to render, by priority and affinity; None if there is none."""
        for meta in self.jobs():
            if not self.may_take(meta):
                continue
            claim = self.farm.claim(meta["id"], self.id)
            if claim is not None:
                return claim
        return None

    def process(self, claim) -> str:
        """Render and store one claimed tile, or hand it back / requeue / dead-letter it."""
        meta = self.metas.get(claim.job_id) or self.farm.job(claim.job_id)
        attempts, state = self.farm.start_attempt(claim)
        max_attempts = int(meta.get("max_attempts", q.DEFAULT_MAX_ATTEMPTS))
        if state != q.QUEUED:
            self.farm.drop(claim)  # cancelled: stop at this tile boundary
            return "dropped"
        if attempts > max_attempts:
            self.farm.dead_letter(claim, self.farm.last_error(claim) or "too many attempts", attempts - 1)
            return "dead"
        if self.stop.is_set():
            self.farm.requeue(claim, uncount=True)  # hand it back untouched
            return "handed back"
        self.current, self.state = claim, "rendering"
        try:
            blob, rays, seconds = self.render_claim(meta, claim)
        except Exception as exc:  # any failure of this tile: record it, retry or give up
            err = error_text(exc, self.id)
            log.warning("tile %s of %s failed (attempt %d/%d): %s", claim.tile_id, claim.job_id,
                        attempts, max_attempts, err)
            self.counters["tiles_failed"] += 1
            if attempts >= max_attempts:
                self.farm.dead_letter(claim, err, attempts)
                return "dead"
            self.farm.requeue(claim, error=err)
            return "requeued"
        finally:
            self.current, self.state = None, "idle"
        self.farm.store(claim, blob, int(meta["tiles_per_frame"]), rays, seconds)
        self.counters["tiles_done"] += 1
        self.counters["rays"] += rays
        self.counters["render_seconds"] += seconds
        return "stored"

    def render_claim(self, meta: dict, claim):
        """(result blob, rays, render seconds) for one tile."""
        prepared = self.prepare(meta)
        t = claim.tile
        frame = int(t["frame"])
        t0 = time.perf_counter()
        rgba, stats = self.renderer.render(prepared.handle, meta, frame, Tile(t["x0"], t["y0"], t["w"], t["h"]))
        seconds = time.perf_counter() - t0
        k = int(meta["settings"]["supersampling"])
        expected = (t["h"] * k, t["w"] * k, 4)
        if tuple(rgba.shape) != expected:
            raise ValueError(f"renderer returned {tuple(rgba.shape)} for a tile needing {expected}")
        stats = stats_dict(stats)
        stats["seconds"] = seconds
        t1 = time.perf_counter()
        filtered = self.downsample(rgba, k)
        self.counters["filter_seconds"] += time.perf_counter() - t1
        blob = encode_tile(filtered, stats)
        return blob, int(stats.get("rays", 0) or 0), seconds

    def downsample(self, rgba, k):
        """The box filter (``rayfarm.scheduler.downsample`` unless one was injected)."""
        if self._downsample is None:
            from rayfarm.scheduler.downsample import box_downsample

            self._downsample = box_downsample
        return self._downsample(rgba, k)

    def prepare(self, meta: dict) -> Prepared:
        """The prepared scene for this job (fetched by hash, verified, BVH from the cache)."""
        field_ = meta["bvh_field"]
        if field_ in self.prepared:
            self.prepared.move_to_end(field_)
            return self.prepared[field_]
        blob = self.farm.get_scene(meta["scene"])  # raises CacheIntegrityError if corrupt
        prepared = self.renderer.prepare(meta, blob)
        self.prepared[field_] = prepared
        while len(self.prepared) > PREPARED_KEEP:
            self.prepared.popitem(last=False)
        counters = dict(prepared.bvh_counters)
        if counters:
            self.farm.record_bvh(meta["id"], counters)
            self.counters["bvh_builds"] += counters.get("builds", 0)
            self.counters["bvh_build_seconds"] += counters.get("build_seconds", 0.0)
            self.counters["bvh_wait_seconds"] += counters.get("wait_seconds", 0.0)
            for name, value in counters.items():
                if name.startswith("hits_"):
                    self.counters["bvh_" + name] = self.counters.get("bvh_" + name, 0) + value
        if prepared.bvh_key:
            self.farm.learn_bvh_key(field_, prepared.bvh_key, prepared.build_seconds)
        self.beat_now()  # publish the new key at once, for affinity
        return prepared

    # heartbeat ----------------------------------------------------------------

    def held_keys(self) -> list:
        """BVH keys held here: the renderer's (memory and disk) and the prepared ones."""
        keys = list(getattr(self.renderer, "held_keys", lambda: [])() or [])
        keys += [p.bvh_key for p in self.prepared.values() if p.bvh_key]
        return sorted(set(keys))

    def beat_now(self, ttl_s=None) -> None:
        """Publish this worker's state and extend the lease on its current tile."""
        claim = self.current
        if claim is not None and not self.farm.extend(claim, self.id):
            log.warning("lease on %s of %s was taken over; its result will be stored once anyway",
                        claim.tile_id, claim.job_id)
        fields = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "state": self.state,
            "current": f"{claim.job_id}/{claim.tile_id}" if claim else None,
            "bvh_keys": self.held_keys(),
            **self.counters,
        }
        self.farm.heartbeat(self.id, fields, ttl_s=ttl_s or self.heartbeat_s * q.WORKER_TTL_FACTOR)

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
