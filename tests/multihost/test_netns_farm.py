"""The farm across hosts (network namespaces, see hosts.py) with the real OpenCL renderer,
real Redis, real processes and real files:

* a worker whose link is cut mid-tile loses its leases to the scheduler and the job
  completes without it; when the link heals, its late results are stored once or
  refused: every tile is stored exactly once and every frame written once;
* Redis restarted with AOF (SIGTERM, then started again on the same dir and port)
  mid-job loses nothing, and the job completes;
* either way the frames equal a single-process render bit for bit.

The tiles are slow on purpose (k = 3, 4096 samples: 9.4 M AO rays a tile) so that a
cut lands while a worker renders. Every wait polls Redis with a deadline.
"""

import time
from pathlib import Path

import numpy as np
import pytest

from rayfarm import queue as q
from tests.multihost.hosts import wait_until

pytestmark = pytest.mark.slow

FRAMES = 6
TILES = FRAMES * 6  # 48x32 in 16-px tiles: 3 x 2 per frame
LEASE_EXPIRED = "lease expired"  # the error text a reclaimed tile gets (queue.tiles.reclaim_expired)

# A floor, a box and a leaning triangle: corners for the AO rays to find.
SCENE_OBJ = """v -2 0 -2
v 2 0 -2
v 2 0 2
v -2 0 2
v -0.5 0 -0.5
v 0.5 0 -0.5
v 0.5 1 -0.5
v -0.5 1 -0.5
v 0 0 0.5
v 0 1.5 0
f 1 2 3
f 1 3 4
f 5 6 7
f 5 7 8
f 5 9 10
f 6 9 10
"""

JOB_TOML = """
[job]
name = "lan"
frames = "1-6"
output = "frames/{name}/{frame:04d}"

[scene]
mesh = "scene.obj"

[render]
width = 48
height = 32
supersampling = 3
tile = 16
samples = 4096
sampler = "cosine"
ao_radius = 1.0

[camera]
fov = 50.0
interpolation = "linear"
keys = [
  { frame = 1, position = [-1.0, 1.2, 3.5], look_at = [0.0, 0.5, 0.0] },
  { frame = 6, position = [1.0, 1.2, 3.5], look_at = [0.0, 0.5, 0.0] },
]
"""


def write_job(directory: Path) -> Path:
    """The job and its scene in ``directory``; the job file's path."""
    (directory / "scene.obj").write_text(SCENE_OBJ)
    path = directory / "job.toml"
    path.write_text(JOB_TOML)
    return path


def frame_base(out_root: Path, frame: int) -> Path:
    """Where the job's frame ``frame`` is written (without extension)."""
    return out_root / "frames" / "lan" / f"{frame:04d}"


@pytest.fixture(scope="module")
def reference(namespaces, tmp_path_factory):
    """frame -> float32 (H, W, 4): render_tile of the whole frame + box_downsample, in this
    process (as tests/scheduler/test_farm_real.py's reference)."""
    from rayfarm.scene.jobspec import load_job
    from tests.scheduler.farm_helpers import single_process_frames

    job = load_job(write_job(tmp_path_factory.mktemp("lan-ref")))
    out = single_process_frames(job)
    assert sorted(out) == list(range(1, FRAMES + 1))
    return out


def check_frames(out_root: Path, reference: dict) -> None:
    """Every frame's EXR equals the reference bit for bit; its PNG is the reference's sRGB."""
    from rayfarm.images import png_codes
    from rayfarm.scheduler.output import read_exr, read_png

    for f, ref in reference.items():
        base = frame_base(out_root, f)
        exr = read_exr(base.with_suffix(".exr"))
        assert exr.dtype == np.float32 and np.array_equal(exr, ref), f"frame {f} EXR differs from one process's"
        assert np.array_equal(read_png(base.with_suffix(".png")), png_codes(ref)), f"frame {f} PNG differs"


def file_stamps(out_root: Path) -> dict:
    """path -> (inode, mtime_ns) of every frame file (and the contact sheet): a rewrite changes them."""
    return {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted((out_root / "frames").rglob("*.*"))}


class Watch:
    """One job's state in the hub's Redis, read by the test process through the unix socket."""

    def __init__(self, farm, job_id: str):
        self.client = farm.redis.client()
        self.farm = q.FarmQueue(self.client)
        self.job_id = job_id

    def progress(self) -> dict:
        """FarmQueue.progress of the job."""
        return self.farm.progress(self.job_id)

    def done(self) -> bool:
        """Whether the job is done (every frame written)."""
        return self.farm.state(self.job_id) == q.DONE

    def held(self, worker_id: str) -> dict:
        """entry id -> tile id of every tile leased to ``worker_id`` now (its pending entries)."""
        stream = q.tiles_stream(self.job_id)
        if not self.client.exists(stream):
            return {}
        out = {}
        for p in self.client.xpending_range(stream, q.WORKERS_GROUP, "-", "+", 100, consumername=worker_id):
            for entry_id, fields in self.client.xrange(stream, p["message_id"], p["message_id"]):
                out[q.text(entry_id)] = q.text(fields[b"id"])
        return out

    def counts(self, key: str) -> dict:
        """tile id -> count, of the job's ``stores`` or ``renders`` hash."""
        return {q.text(k): int(v) for k, v in self.client.hgetall(key).items()}

    def stores(self) -> dict:
        """tile id -> how often its result was stored (must end as 1 for every tile)."""
        return self.counts(q.stores_key(self.job_id))

    def renders(self) -> dict:
        """tile id -> how many results for it reached STORE_TILE (stored or refused)."""
        return self.counts(q.renders_key(self.job_id))

    def errors(self) -> dict:
        """tile id -> its last error text."""
        return {q.text(k): q.text(v) for k, v in self.client.hgetall(q.errors_key(self.job_id)).items()}

    def worker(self, worker_id: str) -> dict:
        """The worker's heartbeat record (state ``lost`` once silent for 3 beats), or {}."""
        return next((w for w in self.farm.workers() if w["id"] == worker_id), {})

    def stored_a_tile_and_holds_a_lease(self, worker_id: str) -> bool:
        """Whether the worker has stored at least one tile and holds a lease now."""
        return int(self.worker(worker_id).get("tiles_done") or 0) >= 1 and bool(self.held(worker_id))

    def reclaimed(self, held: dict, worker_id: str) -> bool:
        """Whether none of ``held`` is leased to the worker any more, and at least one of
        them came back to the queue with the lease-expired error."""
        errors = self.errors()
        return not set(held) & set(self.held(worker_id)) and any(LEASE_EXPIRED in (errors.get(t) or "")
                                                              for t in held.values())

    def results_for(self, tiles) -> int:
        """How many results for ``tiles`` reached STORE_TILE so far."""
        renders = self.renders()
        return sum(renders.get(t, 0) for t in tiles)

    def beating_since(self, worker_id: str, t: float) -> bool:
        """Whether the worker's heartbeat is live again and newer than wall time ``t``."""
        rec = self.worker(worker_id)
        return rec.get("state") not in (None, "lost") and float(rec.get("last_seen") or 0) > t


def assert_stored_once_written_once(watch: Watch) -> None:
    """Every tile stored exactly once, none dead, every frame written once."""
    stores = watch.stores()
    assert len(stores) == TILES and set(stores.values()) == {1}, stores
    p = watch.progress()
    assert (p["state"], p["tiles_done"], p["tiles_total"], p["dead"]) == (q.DONE, TILES, TILES, 0), p
    assert (p["frames_done"], p["frames_total"]) == (FRAMES, FRAMES), p
    assert watch.farm.written_frames(watch.job_id) == set(range(1, FRAMES + 1))


def cut_mid_tile(farm, watch: Watch, workers) -> dict:
    """Once each of ``workers`` has stored a tile and holds a lease, cut their links (they
    are rendering: a tile takes ~1000 times longer than a store). Returns worker id ->
    {entry id: tile id} of what Redis saw leased to it just after the cut."""
    wait_until(lambda: all(watch.stored_a_tile_and_holds_a_lease(w) for w in workers), 60,
               f"{', '.join(workers)} have each stored a tile and hold a lease", farm.procs.tails)
    for w in workers:
        farm.lan.cut(farm.host_of(w))
    held = {w: watch.held(w) for w in workers}
    assert all(held.values()), f"a cut-off worker held no lease: {held}"
    assert not watch.done(), "the job ended before the cut: make the tiles slower"
    return held


def test_cut_off_workers_lose_their_leases_and_their_late_results_are_stored_once(farm, tmp_path, reference):
    """w1 and w2 are cut off mid-tile. w1 heals as soon as its leases are taken back (its
    late results race their re-renders), w2 only after the job is done (they arrive for
    written frames)."""
    job_id = farm.submit(write_job(tmp_path))
    watch = Watch(farm, job_id)
    early, late = "w1", "w2"
    held = cut_mid_tile(farm, watch, (early, late))
    cut_at = time.monotonic()

    wait_until(lambda: watch.reclaimed(held[early], early), 30, f"w1's leases {held[early]} reclaimed",
               farm.procs.tails)
    reclaim_s = time.monotonic() - cut_at
    farm.lan.heal(farm.host_of(early))
    healed_at = time.time()
    wait_until(lambda: watch.reclaimed(held[late], late), 30, f"w2's leases {held[late]} reclaimed", farm.procs.tails)
    wait_until(lambda: watch.beating_since(early, healed_at), 30, "w1 beating again", farm.procs.tails)
    wait_until(watch.done, 90, "the job done while w2 is cut off", farm.procs.tails)
    done_s = time.monotonic() - cut_at
    wait_until(lambda: watch.worker(late).get("state") == "lost", 30, "w2 shown lost while cut off")
    assert_stored_once_written_once(watch)
    check_frames(farm.out_root, reference)

    stamps = file_stamps(farm.out_root)
    assert len(stamps) == 2 * FRAMES + 1, stamps  # EXR and PNG of each frame, and the job's contact sheet
    before = watch.results_for(held[late].values())
    farm.lan.heal(farm.host_of(late))
    healed_at, heal_t0 = time.time(), time.monotonic()
    wait_until(lambda: watch.results_for(held[late].values()) > before, 60,
               f"w2's late result for one of {sorted(held[late].values())} reached Redis", farm.procs.tails)
    late_s = time.monotonic() - heal_t0
    wait_until(lambda: watch.beating_since(late, healed_at), 30, "w2 beating again", farm.procs.tails)

    assert_stored_once_written_once(watch)  # the late results were refused ...
    assert file_stamps(farm.out_root) == stamps  # ... and no frame was written again
    check_frames(farm.out_root, reference)
    # Only w2 can have sent results for its tiles since the job was done: at least one of
    # them was rendered twice (by w2 when cut off, again after the reclaim) and stored once.
    renders = watch.renders()
    assert any(renders.get(t, 0) >= 2 for t in held[late].values()), (held, renders)
    print(f"\nlease reclaimed {reclaim_s:.1f} s after the cut (lease {farm.lease_s:g} s); job done "
          f"{done_s:.1f} s after it; w2's late result in {late_s:.1f} s after healing; results per tile "
          f"held at the cut: w1 {[renders.get(t, 0) for t in held[early].values()]}, "
          f"w2 {[renders.get(t, 0) for t in held[late].values()]}")


def test_redis_restarted_with_aof_mid_job_loses_nothing(farm, tmp_path, reference):
    """SIGTERM Redis with a third of the tiles stored and keep it down for a lease, until
    every worker has reported the outage; start it again on the same dir and port: every
    store made before is still there, the job completes, the frames are identical."""
    job_id = farm.submit(write_job(tmp_path))
    watch = Watch(farm, job_id)
    wait_until(lambda: watch.progress()["tiles_done"] >= TILES // 3, 60, f"{TILES // 3} tiles stored",
               farm.procs.tails)
    stored = watch.stores()
    written = watch.farm.written_frames(job_id)
    assert watch.progress()["tiles_done"] < TILES, "the job ended before the restart: make the tiles slower"
    quiet = {w: farm.procs.log_size(w) for w in farm.worker_ids}  # workers log only trouble
    assert farm.redis.stop() == 0, farm.procs.tails()  # a clean shutdown: the AOF is fsynced
    down_t0 = time.monotonic()
    # Down for longer than a lease: every lease in hand has lapsed when Redis is back
    # (the heartbeats renew them or the scheduler reclaims them, whichever comes first).
    wait_until(lambda: all(farm.procs.log_size(w) > n for w, n in quiet.items()) and
               time.monotonic() - down_t0 > farm.lease_s, 60, "every worker reports Redis unreachable",
               farm.procs.tails)
    farm.redis.start()
    down_s = time.monotonic() - down_t0
    kept = watch.stores()
    assert all(kept.get(t) == 1 for t in stored), (stored, kept)  # nothing stored was lost
    assert written <= watch.farm.written_frames(job_id)
    wait_until(watch.done, 90, "the job done after the restart", farm.procs.tails)
    done_s = time.monotonic() - down_t0
    assert_stored_once_written_once(watch)
    check_frames(farm.out_root, reference)
    lapsed = sum(LEASE_EXPIRED in e for e in watch.errors().values())
    print(f"\nRedis down {down_s:.1f} s with {len(stored)}/{TILES} tiles stored; {lapsed} lapsed lease(s) "
          f"reclaimed; job done {done_s:.1f} s after the stop")
