"""Every Redis key name, stream and consumer group of the farm, built in one place.

Nothing outside :mod:`rayfarm.queue` formats a Redis key; see the package doc for
the data model. Also here: the farm's lease and retention defaults, which the key
lifetimes follow.
"""

import hashlib

import redis


PREFIX = "rayfarm"

# Consumer groups.
WORKERS_GROUP = "workers"
SCHEDULERS_GROUP = "schedulers"
ASSEMBLERS_GROUP = "assemblers"
# The consumer name a scheduler uses when it takes over expired leases.
REAPER_CONSUMER = "reaper"

# Lease and failure defaults (seconds / counts); every one is configurable.
DEFAULT_LEASE_S = 30.0  # an entry idle this long has lost its worker
HEARTBEAT_FRACTION = 1 / 3  # heartbeat every lease/3, so two may be missed
WORKER_TTL_FACTOR = 3  # a worker that missed 3 heartbeats is lost
LOST_VISIBLE_S = 120.0  # a lost worker's record stays in `status` this long
FRAME_CLAIM_S = 120.0  # one scheduler's hold on assembling a frame
DONE_RETENTION_S = 7 * 24 * 3600  # per-tile audit hashes of a done job are kept a week


# --- key builders -----------------------------------------------------------------


def jobs_key() -> str:
    """Zset of every job id, scored by submit sequence."""
    return f"{PREFIX}:jobs"


def active_key() -> str:
    """Zset of job ids whose tiles workers should look at, scored by submit sequence."""
    return f"{PREFIX}:active"


def job_seq_key() -> str:
    """Counter giving each submitted job its sequence number."""
    return f"{PREFIX}:seq"


def submitted_stream() -> str:
    """Stream of job ids waiting to be expanded into tiles."""
    return f"{PREFIX}:submitted"


def frames_stream() -> str:
    """Stream of (job, frame) whose last tile has landed: ready to assemble."""
    return f"{PREFIX}:frames"


def job_key(job_id: str) -> str:
    """Hash of one job's metadata and counters."""
    return job_key_prefix() + job_id


def tiles_stream(job_id: str) -> str:
    """Stream of one job's queued tiles (group :data:`WORKERS_GROUP`)."""
    return f"{PREFIX}:job:{job_id}:tiles"


def attempts_key(job_id: str) -> str:
    """Hash tile id -> times a worker started it."""
    return f"{PREFIX}:job:{job_id}:attempts"


def errors_key(job_id: str) -> str:
    """Hash tile id -> the last error text."""
    return f"{PREFIX}:job:{job_id}:errors"


def dead_key(job_id: str) -> str:
    """Hash tile id -> JSON {tile, error, attempts} of dead-lettered tiles."""
    return f"{PREFIX}:job:{job_id}:dead"


def stores_key(job_id: str) -> str:
    """Hash tile id -> times its result was stored (audit: must stay 1)."""
    return f"{PREFIX}:job:{job_id}:stores"


def renders_key(job_id: str) -> str:
    """Hash tile id -> times a worker finished rendering it (may exceed 1)."""
    return f"{PREFIX}:job:{job_id}:renders"


def tile_result_key(job_id: str, tile_id: str) -> str:
    """String: one finished tile's compressed result."""
    return f"{PREFIX}:job:{job_id}:tile:{tile_id}"


def frame_tiles_key(job_id: str, frame: int) -> str:
    """Set of the tile ids of ``frame`` stored so far."""
    return f"{PREFIX}:job:{job_id}:frame:{frame}:tiles"


def frame_claim_key(job_id: str, frame: int) -> str:
    """String (SET NX PX): the scheduler assembling ``frame`` right now."""
    return f"{PREFIX}:job:{job_id}:frame:{frame}:claim"


def written_key(job_id: str) -> str:
    """Set of frames written to disk (a frame is written once)."""
    return f"{PREFIX}:job:{job_id}:written"


def frame_quality_key(job_id: str) -> str:
    """Hash frame -> JSON {error_rms, error_mean, error_p95, rays} of each written frame
    rendered to an error target (its achieved error estimate)."""
    return f"{PREFIX}:job:{job_id}:quality"


def outputs_key(job_id: str) -> str:
    """Hash frame -> JSON list of the files written for it."""
    return f"{PREFIX}:job:{job_id}:outputs"


def job_bvh_key(job_id: str) -> str:
    """Hash of the job's BVH counters (builds, hits per tier, seconds)."""
    return f"{PREFIX}:job:{job_id}:bvh"


def scene_key(scene_hash: str) -> str:
    """Hash: a scene blob, content-addressed by the sha256 of its bytes, in chunks ``c0..cN``
    with its manifest in ``meta``, written last (:mod:`rayfarm.queue.scenes`)."""
    return f"{PREFIX}:scene:{scene_hash}"


def workers_key() -> str:
    """Zset worker id -> time of its last heartbeat."""
    return f"{PREFIX}:workers"


def worker_key(worker_id: str) -> str:
    """Hash of one worker's heartbeat (expires when the worker stops beating)."""
    return f"{PREFIX}:worker:{worker_id}"


def scene_bvh_key() -> str:
    """Hash "scene_hash:builder:bins" -> the BVH cache key a worker got for it."""
    return f"{PREFIX}:scene-bvh"


def bvh_build_seconds_key() -> str:
    """Hash BVH key -> seconds its last build took (sizes the affinity delay)."""
    return f"{PREFIX}:bvh-build-seconds"


def bvh_entry_key(bvh_key: str) -> str:
    """Hash: one shared-tier BVH cache entry, fields ``meta`` (JSON) and chunks ``c0..cN``."""
    return f"{PREFIX}:bvh:{bvh_key}"


def bvh_entry_pattern() -> str:
    """SCAN pattern matching every :func:`bvh_entry_key` (and nothing else)."""
    return f"{PREFIX}:bvh:*"


def bvh_lock_key(bvh_key: str) -> str:
    """String (SET NX PX, refreshed while building): the worker building ``bvh_key`` now."""
    return f"{PREFIX}:bvh-lock:{bvh_key}"


def tile_id(frame: int, index: int) -> str:
    """The id of tile ``index`` of ``frame``, unique within a job."""
    return f"{frame}:{index}"


def scene_mesh_ids(meta: dict, frame: int) -> list:
    """Indices into the layout's meshes that a worker prepares for ``frame``: every mesh,
    or, when frames use different meshes (sequences), just that frame's."""
    layout = meta.get("scene_layout")
    if not layout:
        return [0]
    placements = layout["placements"]
    sets = {tuple(sorted(set(p["mesh"]))) for p in placements}
    if len(sets) == 1:
        return list(range(len(layout["meshes"])))
    return sorted(set(placements[int(layout["frames"][str(int(frame))])]["mesh"]))


def scene_hashes(meta: dict, mesh_ids=None) -> list:
    """The scene blobs a job's workers fetch: the layout's meshes (``mesh_ids`` of them)."""
    layout = meta.get("scene_layout")
    hashes = list(layout["meshes"]) if layout else [meta["scene"]]
    return hashes if mesh_ids is None else [hashes[i] for i in mesh_ids]


def scene_id(mesh_hashes) -> str:
    """One name for a scene's list of mesh blobs: the blob hash itself for one mesh."""
    hashes = list(mesh_hashes)
    if len(hashes) == 1:
        return hashes[0]
    return hashlib.sha256(":".join(hashes).encode()).hexdigest()


def scene_bvh_field(scene_hash: str, builder: str, bins: int) -> str:
    """Field of :func:`scene_bvh_key` for one scene and build setting."""
    return f"{scene_hash}:{builder}:{bins}"



def outputs_index_key() -> str:
    """Hash relative output base -> the job that writes it (collisions are refused at submit)."""
    return f"{PREFIX}:outputs-index"


def job_key_prefix() -> str:
    """The prefix of every :func:`job_key` (for the Lua scripts that build job keys)."""
    return f"{PREFIX}:job:"


def scenes_seen_key() -> str:
    """Zset scene hash -> when it was last stored: rayfarm gc keeps recent ones."""
    return f"{PREFIX}:scenes-seen"


def job_keys_pattern(job_id: str) -> str:
    """SCAN pattern of every key that belongs to job ``job_id`` (besides its hash)."""
    return f"{PREFIX}:job:{job_id}:*"


def worker_failures_key(job_id: str, worker_id: str) -> str:
    """Set of the failures counted against ``worker_id`` on job ``job_id`` (rayfarm.failure)."""
    return f"{PREFIX}:job:{job_id}:worker-failures:{worker_id}"


def blocklist_key(job_id: str) -> str:
    """Set of worker ids blocklisted for job ``job_id``: they take none of its tiles."""
    return f"{PREFIX}:job:{job_id}:blocklist"


def ensure_group(client, stream: str, group: str) -> None:
    """Create ``group`` on ``stream`` (and the stream) unless it exists."""
    try:
        client.xgroup_create(stream, group, id="0", mkstream=True)
    except redis.ResponseError as exc:
        if "BUSYGROUP" not in str(exc):
            raise


def frame_errors_key(job_id: str) -> str:
    """Hash frame -> JSON {error, attempts, at, retry_at, entry}: frames whose write failed
    and wait for a retry (deleted when the frame is written)."""
    return f"{PREFIX}:job:{job_id}:frame-errors"


DRAINED_S = 0.25  # the drained set (below) is dropped this long after its first member


def drained_streams_key() -> str:
    """Set of tiles streams whose job a claim found queued with every tile leased; claims
    skip them. Whatever queues tiles in a stream removes it; the set expires
    :data:`DRAINED_S` after it is created, so a path that forgot would delay its tiles by
    that much at most, never lose them."""
    return f"{PREFIX}:drained-streams"


# --- the per-job event log and the farm-wide queue depth ---------------------------

JOB_RETENTION_S = 30 * 24 * 3600  # a settled job is kept this long (rayfarm.queue.retention)
EVENTS_MAXLEN = 10_000  # events kept per job (XADD MAXLEN ~): about 1 MiB of Redis memory
# An event log outlives its job by at most this after its last event: gc deletes it with
# the job (it matches job_keys_pattern), and the TTL, refreshed by every event, drops the
# log of a job already collected that a late worker wrote to.
EVENTS_TTL_S = JOB_RETENTION_S
RECOUNT_EVERY_S = 60.0  # how often a scheduler repairs queued_tiles_key from the streams
EXPAND_BATCH_QUEUED = 10_000  # elements added to queued_tiles_key per RPUSH


def events_stream(job_id: str) -> str:
    """Stream of what happened to one job's tiles and frames (``rayfarm logs``), capped at
    :data:`EVENTS_MAXLEN`; fields in :mod:`rayfarm.queue.events`."""
    return f"{PREFIX}:job:{job_id}:events"


def lease_expiries_key() -> str:
    """Farm-wide count of tile leases that ran out (INCR per expiry, never reset: a
    Prometheus counter; kept when jobs are collected)."""
    return f"{PREFIX}:stats:lease-expiries"


def queued_tiles_key() -> str:
    """List with one element per queued tile (not yet delivered to a worker) of every job:
    LLEN is the farm's queue depth, the signal KEDA's ``redis`` scaler reads (tiles live in
    one stream per job, which no scaler can sum). Kept in step with the streams by the
    same script or transaction that queues, claims or drops tiles."""
    return f"{PREFIX}:queued-tiles"


def split_tile_id(tid: str) -> tuple:
    """(frame, index) of a :func:`tile_id`."""
    frame, index = str(tid).split(":")
    return int(frame), int(index)
