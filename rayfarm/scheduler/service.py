"""The scheduler: expand submitted jobs, reclaim expired leases, assemble frames.

One :meth:`Scheduler.step` does each duty once; :meth:`Scheduler.run` loops it. Any
number of schedulers may run against one Redis: expansion is one WATCH/MULTI
transaction per job, XAUTOCLAIM hands an expired lease to one scheduler only, a
ready frame is announced once on a stream read by one consumer group, and a
per-frame SET NX claim plus the "written" set make each frame written once.

A frame is assembled as soon as its last tile lands (the store that completes it
announces it), not at the end of the job.
"""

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
from rayfarm.errors import CacheIntegrityError, RayfarmError
from rayfarm.kernels.settings import RenderSettings
from rayfarm.tileformat import decode_tile
from rayfarm.tiling import split_tiles

log = logging.getLogger("rayfarm.scheduler")

# How long non-holders of a job's BVH leave its tiles to workers that hold it, when
# the last build time is not known.
DEFAULT_AFFINITY_S = 2.0
# Bounds on the window: at least a few worker polls and heartbeats, at most half a minute.
MIN_AFFINITY_S = 0.5
MAX_AFFINITY_S = 30.0
REDIS_RETRY_S = 2.0  # wait between attempts while Redis is unreachable
WRITTEN_KEEP = 10_000  # how many recent writes a scheduler remembers (for tests and logs)


def tile_payload(frame: int, index: int, tile) -> dict:
    """The queue payload of one tile."""
    return {"frame": int(frame), "index": index, "x0": tile.x0, "y0": tile.y0, "w": tile.w, "h": tile.h}


def tile_payloads(frames, settings: RenderSettings) -> list:
    """The queue payload of every tile of every frame, frame by frame."""
    tiles = split_tiles(settings.width, settings.height, settings.tile)
    return [tile_payload(f, i, t) for f in frames for i, t in enumerate(tiles)]


def assemble_frame(settings: RenderSettings, tiles: list, blobs: list):
    """The float32 ``(H, W, 4)`` frame from its tiles' result blobs (already downsampled).

    Returns (frame, totals, damaged): the summed tile stats (render seconds, rays) and
    the indices of tiles whose blob is missing or fails its checks (never placed).
    """
    frame = np.zeros((settings.height, settings.width, 4), dtype=np.float32)
    totals = {"seconds": 0.0, "rays": 0}
    damaged = []
    for index, (tile, blob) in enumerate(zip(tiles, blobs)):
        try:
            pixels, header = decode_tile(blob)
        except CacheIntegrityError as exc:
            log.warning("tile %d at (%d,%d): %s; rendering it again", index, tile.x0, tile.y0, exc)
            damaged.append(index)
            continue
        if pixels.shape[:2] != (tile.h, tile.w):
            log.warning("tile %d is %s, expected %s; rendering it again", index, pixels.shape[:2], (tile.h, tile.w))
            damaged.append(index)
            continue
        frame[tile.y0 : tile.y0 + tile.h, tile.x0 : tile.x0 + tile.w] = pixels
        stats = header.get("stats") or {}
        totals["seconds"] += float(stats.get("seconds", 0.0) or 0.0)
        totals["rays"] += int(stats.get("rays", 0) or 0)
    return frame, totals, damaged


def default_write_frame(rgba, base_path, metadata):
    """Write EXR + PNG with the output module (imported late: OpenImageIO is heavy)."""
    from rayfarm.scheduler.output import write_frame

    return write_frame(rgba, base_path, metadata)


def output_base(meta: dict, frame: int, out_root) -> Path:
    """Where ``frame`` of the job goes under this scheduler's ``out_root``."""
    from rayfarm.scene.jobspec import Job

    job = Job.from_dict(meta["spec"]).with_out_root(out_root)
    return Path(job.output_base(frame))


class Scheduler:
    """One scheduler process's duties against one Redis database."""

    def __init__(self, client, out_root=".", clock=time.time, lease_s=q.DEFAULT_LEASE_S,
                 write_frame=default_write_frame, scheduler_id=None, reclaim_every_s=None):
        self.farm = q.FarmQueue(client, clock)
        self.clock = clock
        self.out_root = Path(out_root).resolve()
        self.lease_s = float(lease_s)
        self.write_frame = write_frame
        self.id = scheduler_id or f"sched-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.reclaim_every_s = reclaim_every_s if reclaim_every_s is not None else self.lease_s / 4
        self._last_reclaim = -1e18
        self._meta = {}
        self.written = deque(maxlen=WRITTEN_KEEP)  # recent (job, frame, paths) written here

    def meta(self, job_id: str) -> dict:
        """The job's (immutable) metadata, cached."""
        if job_id not in self._meta:
            self._meta[job_id] = self.farm.job(job_id)
        return self._meta[job_id]

    def step(self, block_s: float = 0.0) -> int:
        """Do each duty once; return how many things happened (0 = idle).

        ``block_s`` lets the wait for a ready frame block that long (no busy polling).
        """
        n = self.expand_submitted()
        now = self.clock()
        if now - self._last_reclaim >= self.reclaim_every_s:
            self._last_reclaim = now
            n += self.reclaim()
        n += self.assemble_ready(block_s)
        n += self.settle_finished()
        return n

    def run(self, until=None, poll_s=0.1) -> None:
        """Loop :meth:`step` until ``until()`` is true (forever if None)."""
        while until is None or not until():
            try:
                self.step(block_s=poll_s)
            except (redis.ConnectionError, redis.TimeoutError) as exc:
                log.warning("Redis unavailable (%s); retrying in %.0f s", exc, REDIS_RETRY_S)
                time.sleep(REDIS_RETRY_S)

    # duties ---------------------------------------------------------------------

    def expand_submitted(self) -> int:
        """Turn submitted jobs into queued tiles (one transaction per job)."""
        n = 0
        for entry_id, job_id in self.farm.take_submitted(self.id):
            try:
                meta = self.farm.job(job_id)
            except RayfarmError:
                self.farm.r.xack(q.submitted_stream(), q.SCHEDULERS_GROUP, entry_id)
                continue
            settings = RenderSettings.from_dict(meta["settings"])
            payloads = tile_payloads(meta["frames"], settings)
            extra = self.affinity(meta)
            extra["queued_at"] = self.clock()
            if self.farm.expand(job_id, entry_id, payloads, extra):
                log.info("expanded %s into %d tiles", job_id, len(payloads))
                n += 1
        return n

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

    def reclaim(self) -> int:
        """Requeue (or dead-letter) tiles whose worker's lease expired."""
        n = 0
        for job_id in self.farm.active_jobs():
            meta = self.meta(job_id)
            requeued, dead = self.farm.reclaim_expired(job_id, self.lease_s, int(meta.get("max_attempts", 3)))
            if requeued or dead:
                log.warning("%s: %d expired lease(s) requeued, %d tile(s) dead", job_id, requeued, dead)
            n += requeued + dead
        return n

    def assemble_ready(self, block_s: float = 0.0) -> int:
        """Assemble and write every frame whose last tile has landed."""
        n = 0
        for ready in self.farm.take_ready_frames(self.id, block_s=block_s):
            n += self.assemble_one(ready)
        return n

    def assemble_one(self, ready) -> int:
        """Assemble, write and record one frame, exactly once across schedulers."""
        state = self.farm.state(ready.job_id)
        if state in (None, q.CANCELLED) or self.farm.frame_written(ready.job_id, ready.frame):
            self.farm.release_ready(ready)
            return 0
        if not self.farm.claim_frame(ready.job_id, ready.frame, self.id):
            return 0  # another scheduler is on it; its entry stays pending until it finishes
        t0 = time.perf_counter()
        meta = self.meta(ready.job_id)
        settings = RenderSettings.from_dict(meta["settings"])
        tiles = split_tiles(settings.width, settings.height, settings.tile)
        tile_ids = [q.tile_id(ready.frame, i) for i in range(len(tiles))]
        blobs = self.farm.tile_results(ready.job_id, tile_ids)
        rgba, totals, damaged = assemble_frame(settings, tiles, blobs)
        if damaged:  # never write a frame with a bad tile: render those again
            payloads = [tile_payload(ready.frame, i, tiles[i]) for i in damaged]
            self.farm.rerender(ready, payloads)
            return 0
        base = output_base(meta, ready.frame, self.out_root)
        metadata = self.frame_metadata(meta, ready.frame, totals, len(tiles))
        t1 = time.perf_counter()
        paths = [str(p) for p in self.write_frame(rgba, base, metadata)]
        write_seconds = time.perf_counter() - t1
        seconds = time.perf_counter() - t0
        if self.farm.mark_written(ready, tile_ids, paths, seconds, write_seconds):
            self.written.append((ready.job_id, ready.frame, paths))
            return 1
        return 0

    def frame_metadata(self, meta: dict, frame: int, totals: dict, n_tiles: int) -> dict:
        """What goes in the EXR header: job, frame, settings, camera, this frame's timings."""
        return {
            "rayfarm:job": meta["id"],
            "rayfarm:name": meta["name"],
            "rayfarm:frame": frame,
            "rayfarm:settings": q.encode(meta["settings"]),
            "rayfarm:camera": q.encode(meta["cameras"][str(frame)]),
            "rayfarm:bvh": q.encode(meta["bvh"]),
            "rayfarm:scene": meta["scene"],
            "rayfarm:tiles": n_tiles,
            "rayfarm:render_seconds": round(totals["seconds"], 6),  # summed over tiles, all workers
            "rayfarm:rays": totals["rays"],
        }

    def settle_finished(self) -> int:
        """Mark jobs done (every frame written) or incomplete (the rest blocked by dead tiles)."""
        n = 0
        for job_id in self.farm.active_jobs():
            p = self.farm.progress(job_id)
            if p["state"] != q.QUEUED:
                continue
            if p["frames_done"] == p["frames_total"]:
                n += self.farm.settle(job_id, q.DONE)
                self._meta.pop(job_id, None)
            elif p["dead"] and p["queued"] == 0 and p["running"] == 0:
                dead_frames = {rec["tile"]["frame"] for rec in self.farm.dead_tiles(job_id).values()}
                if p["frames_done"] + len(dead_frames) == p["frames_total"]:
                    n += self.farm.settle(job_id, q.INCOMPLETE)
        return n
