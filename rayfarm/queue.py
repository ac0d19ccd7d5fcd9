"""The farm's Redis protocol: every key name, stream, consumer group and lease rule.

Nothing outside this module formats a Redis key. The data model, per job ``J``:

* ``rayfarm:job:J`` (hash): the job's metadata (name, priority, frames, settings,
  cameras, scene hash, state) and its counters (tiles_done, frames_done, rays, ...).
* ``rayfarm:job:J:tiles`` (stream, group ``workers``): the queued tiles, one entry each.
  A worker takes one with XREADGROUP; the entry is *pending* (leased to it) until it
  is acknowledged. A live worker's heartbeat re-claims its entry with XCLAIM JUSTID,
  which resets the entry's idle time; an entry idle longer than the lease (its worker
  died, even by ``kill -9``) is taken over by a scheduler with XAUTOCLAIM and queued
  again. Acknowledged entries are deleted, so XLEN = queued + running.
* ``rayfarm:job:J:attempts`` / ``:errors`` / ``:dead`` (hashes by tile id): how often a
  tile was started, its last error, and the dead-lettered tiles with their error text.
* ``rayfarm:job:J:tile:T`` (string): one finished tile, compressed float32
  (:mod:`rayfarm.scheduler.tileresult`), stored once by the ``STORE_TILE`` script,
  deleted when its frame is written.
* ``rayfarm:job:J:frame:F:tiles`` (set): the tiles of frame F stored so far. The store
  that completes the set announces the frame on ``rayfarm:frames`` (group
  ``assemblers``), exactly once.

Global: ``rayfarm:jobs`` (zset of job ids by submit order), ``rayfarm:active``
(zset of jobs with tiles to render), ``rayfarm:submitted`` (stream, group
``schedulers``: jobs to expand into tiles), ``rayfarm:scene:H`` (scene blobs by the
sha256 of their bytes, stored once), ``rayfarm:worker:W`` (heartbeat hash with a TTL)
and ``rayfarm:workers`` (zset of worker ids by last heartbeat).

Other parts add their key builders here as plain functions (``*_key``).
"""

import hashlib
import json
import re
import time
from dataclasses import dataclass

import redis

from rayfarm.errors import CacheIntegrityError, QueueError

PREFIX = "rayfarm"

# Consumer groups.
WORKERS_GROUP = "workers"
SCHEDULERS_GROUP = "schedulers"
ASSEMBLERS_GROUP = "assemblers"
# The consumer name a scheduler uses when it takes over expired leases.
REAPER_CONSUMER = "reaper"

# Lease and failure defaults (seconds / counts); every one is configurable.
DEFAULT_LEASE_S = 30.0  # an entry idle this long has lost its worker
DEFAULT_MAX_ATTEMPTS = 3  # a tile started this many times without success is dead
HEARTBEAT_FRACTION = 1 / 3  # heartbeat every lease/3, so two may be missed
WORKER_TTL_FACTOR = 3  # a worker key lives 3 heartbeats past the last one
FRAME_CLAIM_S = 120.0  # one scheduler's hold on assembling a frame
MAX_SCENE_BYTES = 400 * 2**20  # Redis strings cap at 512 MiB; stay clear of it
DONE_RETENTION_S = 7 * 24 * 3600  # per-tile audit hashes of a done job are kept a week

# Job states and the transitions allowed between them (the one state machine).
SUBMITTED, QUEUED, DONE, INCOMPLETE, CANCELLED = "submitted", "queued", "done", "incomplete", "cancelled"
TRANSITIONS = {
    SUBMITTED: {QUEUED, CANCELLED},
    QUEUED: {DONE, INCOMPLETE, CANCELLED},
    INCOMPLETE: {QUEUED, CANCELLED},  # retry requeues the dead tiles
    DONE: set(),
    CANCELLED: set(),
}
SETTLED_STATES = {DONE, INCOMPLETE, CANCELLED}

# Job hash fields that FarmQueue.progress reports.
PROGRESS_FIELDS = ("state", "name", "frames_total", "frames_done", "tiles_total", "tiles_done", "rays",
                   "render_seconds", "assemble_seconds", "write_seconds", "submitted_at")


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
    return f"{PREFIX}:job:{job_id}"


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


def outputs_key(job_id: str) -> str:
    """Hash frame -> JSON list of the files written for it."""
    return f"{PREFIX}:job:{job_id}:outputs"


def job_bvh_key(job_id: str) -> str:
    """Hash of the job's BVH counters (builds, hits per tier, seconds)."""
    return f"{PREFIX}:job:{job_id}:bvh"


def scene_key(scene_hash: str) -> str:
    """String: a scene blob, content-addressed by the sha256 of its bytes."""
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


# --- payloads ---------------------------------------------------------------------


def encode(obj) -> str:
    """JSON text for a Redis value (compact; no pickle anywhere)."""
    return json.dumps(obj, separators=(",", ":"), sort_keys=True)


def decode(raw):
    """Inverse of :func:`encode`; accepts bytes or str; None stays None."""
    if raw is None:
        return None
    if isinstance(raw, bytes):
        raw = raw.decode()
    return json.loads(raw)


def text(raw):
    """A Redis reply as str (None stays None)."""
    return raw.decode() if isinstance(raw, bytes) else raw


def sha256_hex(data: bytes) -> str:
    """The content address of a blob."""
    return hashlib.sha256(data).hexdigest()


# --- scripts ----------------------------------------------------------------------

# Store one finished tile, once. Atomic: acknowledge the entry, refuse results for a
# cancelled job or an already written frame, SET NX the result, count it, and when it
# completes its frame, announce the frame (the set only grows, so this fires once).
# KEYS: result, frame tiles set, written set, job hash, tiles stream, frames stream,
#       stores hash, renders hash
# ARGV: blob, tile id, frame, tiles per frame, entry id, group, rays, seconds, job id
# Returns 1 stored, 2 frame already written, 3 duplicate, 0 job cancelled/gone.
STORE_TILE = """
redis.call('XACK', KEYS[5], ARGV[6], ARGV[5])
redis.call('XDEL', KEYS[5], ARGV[5])
redis.call('HINCRBY', KEYS[8], ARGV[2], 1)
local state = redis.call('HGET', KEYS[4], 'state')
if (not state) or state == 'cancelled' then return 0 end
if redis.call('SISMEMBER', KEYS[3], ARGV[3]) == 1 then return 2 end
if not redis.call('SET', KEYS[1], ARGV[1], 'NX') then return 3 end
redis.call('SADD', KEYS[2], ARGV[2])
redis.call('HINCRBY', KEYS[7], ARGV[2], 1)
redis.call('HINCRBY', KEYS[4], 'tiles_done', 1)
redis.call('HINCRBY', KEYS[4], 'rays', ARGV[7])
redis.call('HINCRBYFLOAT', KEYS[4], 'render_seconds', ARGV[8])
if redis.call('SCARD', KEYS[2]) == tonumber(ARGV[4]) then
  redis.call('XADD', KEYS[6], '*', 'job', ARGV[9], 'frame', ARGV[3])
end
return 1
"""

# Take the next tile from the first job, in the order given, that has one, and count
# the start. One round trip whatever the number of jobs; a job not in state "queued"
# (cancelled) is skipped, which is how workers stop at the next tile boundary.
# KEYS: per job three keys: job hash, tiles stream, attempts hash
# ARGV: group, consumer
# Returns {job number (1-based), entry id, tile JSON, attempts} or nil.
CLAIM_TILE = """
for i = 1, #KEYS, 3 do
  if redis.call('HGET', KEYS[i], 'state') == 'queued' and redis.call('EXISTS', KEYS[i + 1]) == 1 then
    local reply = redis.pcall('XREADGROUP', 'GROUP', ARGV[1], ARGV[2], 'COUNT', 1, 'STREAMS', KEYS[i + 1], '>')
    if type(reply) == 'table' and reply[1] then
      local entry = reply[1][2][1]
      local fields, tile, id = entry[2], nil, nil
      for j = 1, #fields, 2 do
        if fields[j] == 'tile' then tile = fields[j + 1] elseif fields[j] == 'id' then id = fields[j + 1] end
      end
      local attempts = redis.call('HINCRBY', KEYS[i + 2], id, 1)
      return {(i + 2) / 3, entry[1], tile, attempts}
    end
  end
end
return nil
"""

# Mark a frame written, once: record outputs, drop its tile results, count it.
# KEYS: written set, job hash, outputs hash, frame tiles set, frames stream, claim key
# ARGV: frame, outputs JSON, frames-stream entry id, group, frame seconds, of which writing
#       the files, then tile keys
# Returns 1 if this call marked it, 0 if it was already written.
MARK_WRITTEN = """
redis.call('XACK', KEYS[5], ARGV[4], ARGV[3])
redis.call('XDEL', KEYS[5], ARGV[3])
redis.call('DEL', KEYS[6])
if redis.call('SADD', KEYS[1], ARGV[1]) == 0 then return 0 end
redis.call('HSET', KEYS[3], ARGV[1], ARGV[2])
redis.call('HINCRBY', KEYS[2], 'frames_done', 1)
redis.call('HINCRBYFLOAT', KEYS[2], 'assemble_seconds', ARGV[5])
redis.call('HINCRBYFLOAT', KEYS[2], 'write_seconds', ARGV[6])
redis.call('DEL', KEYS[4])
for i = 7, #ARGV do redis.call('DEL', ARGV[i]) end
return 1
"""

# Store a scene blob unless an intact copy is already there (so a resubmit repairs a
# corrupt one). The check runs on the server: sha1 of the stored bytes vs the new ones'.
# KEYS: scene key; ARGV: blob, its sha1 hex. Returns 1 if written, 0 if already intact.
PUT_SCENE = """
local cur = redis.call('GET', KEYS[1])
if cur and redis.sha1hex(cur) == ARGV[2] then return 0 end
redis.call('SET', KEYS[1], ARGV[1])
return 1
"""

# Move a job from one state to another if the state machine allows it.
# KEYS: job hash; ARGV: new state, allowed-from states...
# Returns 1 on success, 0 if the current state is not one of the allowed ones.
TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'state')
for i = 2, #ARGV do
  if cur == ARGV[i] then
    redis.call('HSET', KEYS[1], 'state', ARGV[1])
    return 1
  end
end
return 0
"""


# --- operations -------------------------------------------------------------------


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


@dataclass(frozen=True)
class ReadyFrame:
    """A frame whose tiles are all stored, as announced on :func:`frames_stream`."""

    entry_id: str
    job_id: str
    frame: int


def tile_entry(payload: dict) -> dict:
    """The fields of a tile's stream entry: its id (for counting) and its JSON payload."""
    return {"id": tile_id(payload["frame"], payload["index"]), "tile": encode(payload)}


def _ensure_group(client, stream: str, group: str) -> None:
    """Create ``group`` on ``stream`` (and the stream) unless it exists."""
    try:
        client.xgroup_create(stream, group, id="0", mkstream=True)
    except redis.ResponseError as exc:
        if "BUSYGROUP" not in str(exc):
            raise


def _slug(name: str) -> str:
    """A job name made safe for ids and key names."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")[:40] or "job"


class FarmQueue:
    """The farm's operations on one Redis database; every method is one named hop."""

    def __init__(self, client, clock=time.time):
        self.r = client
        self.clock = clock
        self._store = client.register_script(STORE_TILE)
        self._claim = client.register_script(CLAIM_TILE)
        self._scripts_loaded = False
        self._mark_written = client.register_script(MARK_WRITTEN)
        self._transition = client.register_script(TRANSITION)
        self._put_scene = client.register_script(PUT_SCENE)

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
        _ensure_group(self.r, submitted_stream(), SCHEDULERS_GROUP)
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
        _ensure_group(self.r, submitted_stream(), SCHEDULERS_GROUP)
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
        _ensure_group(self.r, stream, WORKERS_GROUP)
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

    # claiming and finishing tiles (worker) --------------------------------------

    def claim(self, job_id: str, consumer: str):
        """Take the next queued tile of ``job_id`` (a lease), or None."""
        return self.claim_next([job_id], consumer)

    def claim_next(self, job_ids: list, consumer: str):
        """Take the next tile of the first of ``job_ids`` that has one (a lease), or None.

        The tile's start is counted (``Claim.attempts``); jobs not queued are skipped.
        """
        if not job_ids:
            return None
        return self._claim_reply(job_ids, self._claim(keys=self._claim_keys(job_ids), args=[WORKERS_GROUP, consumer]))

    @staticmethod
    def _claim_keys(job_ids: list) -> list:
        """KEYS of :data:`CLAIM_TILE` for these jobs, in order."""
        return [k for j in job_ids for k in (job_key(j), tiles_stream(j), attempts_key(j))]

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
        ]
        args = [blob, tid, frame, tiles_per_frame, claim.entry_id, WORKERS_GROUP, int(rays), float(seconds), job_id]
        if not then_claim:
            return int(self._store(keys=keys, args=args))
        claim_keys = self._claim_keys(then_claim)
        try:
            code, reply = self._two_scripts(keys, args, claim_keys, [WORKERS_GROUP, consumer])
        except redis.exceptions.NoScriptError:  # the server lost its script cache (restart)
            self._scripts_loaded = False
            code, reply = self._two_scripts(keys, args, claim_keys, [WORKERS_GROUP, consumer])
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
                if attempts >= max_attempts:
                    self.dead_letter(claim, self.last_error(claim) or lost, attempts)
                    dead += 1
                else:
                    self.requeue(claim, error=lost)
                    requeued += 1
            if start == "0-0":
                return requeued, dead

    # frames (scheduler) ---------------------------------------------------------

    def take_ready_frames(self, consumer: str, count: int = 10, block_s: float = 0.0) -> list:
        """Frames ready to assemble, including ones an assembling scheduler abandoned.

        With ``block_s``, waits up to that long for an announcement (XREADGROUP BLOCK)
        instead of returning empty at once, so an idle scheduler does not poll.
        """
        _ensure_group(self.r, frames_stream(), ASSEMBLERS_GROUP)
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
        """Hold the right to assemble ``frame`` (SET NX with a TTL); False if held or written."""
        if self.r.sismember(written_key(job_id), frame):
            return False
        return bool(self.r.set(frame_claim_key(job_id, frame), owner, nx=True, px=int(FRAME_CLAIM_S * 1000)))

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
                     write_seconds: float = 0.0) -> bool:
        """Record a written frame once and delete its tile results."""
        job_id, frame = ready.job_id, ready.frame
        keys = [
            written_key(job_id),
            job_key(job_id),
            outputs_key(job_id),
            frame_tiles_key(job_id, frame),
            frames_stream(),
            frame_claim_key(job_id, frame),
        ]
        args = [frame, encode(outputs), ready.entry_id, ASSEMBLERS_GROUP, float(seconds), float(write_seconds)]
        args += [tile_result_key(job_id, t) for t in tile_ids]
        return bool(self._mark_written(keys=keys, args=args))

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
        pipe.delete(frame_claim_key(job_id, frame))
        pipe.xack(frames_stream(), ASSEMBLERS_GROUP, ready.entry_id)
        pipe.xdel(frames_stream(), ready.entry_id)
        pipe.execute()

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

    def outputs(self, job_id: str) -> dict:
        """frame -> list of files written, for the frames written so far."""
        raw = self.r.hgetall(outputs_key(job_id))
        return {int(k): decode(v) for k, v in raw.items()}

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
        _ensure_group(self.r, stream, WORKERS_GROUP)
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
        }

    # workers and BVH bookkeeping ----------------------------------------------------

    def heartbeat(self, worker_id: str, fields: dict, ttl_s: float) -> None:
        """Publish a worker's state; the key expires if the worker stops beating."""
        now = self.clock()
        pipe = self.r.pipeline(transaction=False)
        pipe.hset(worker_key(worker_id), mapping={k: encode(v) for k, v in fields.items()} | {"last_seen": now})
        pipe.pexpire(worker_key(worker_id), max(int(ttl_s * 1000), 1))
        pipe.zadd(workers_key(), {worker_id: now})
        pipe.execute()

    def workers(self) -> list:
        """Live workers' heartbeat records (expired ones are pruned)."""
        out = []
        for wid in [text(w) for w in self.r.zrange(workers_key(), 0, -1)]:
            raw = self.r.hgetall(worker_key(wid))
            if not raw:
                self.r.zrem(workers_key(), wid)
                continue
            rec = {text(k): decode(v) for k, v in raw.items()}
            rec["id"] = wid
            out.append(rec)
        return out

    def record_bvh(self, job_id: str, counters: dict) -> None:
        """Add a worker's BVH counters for one job (builds, hits per tier, seconds)."""
        pipe = self.r.pipeline(transaction=False)
        for name, value in counters.items():
            pipe.hincrbyfloat(job_bvh_key(job_id), name, float(value))
        pipe.execute()

    def learn_bvh_key(self, field: str, bvh_key: str, build_seconds=None) -> None:
        """Remember which BVH key a scene and build setting gave, and how long it took."""
        self.r.hset(scene_bvh_key(), field, bvh_key)
        if build_seconds:
            self.r.hset(bvh_build_seconds_key(), bvh_key, float(build_seconds))

    def known_bvh_key(self, field: str):
        """(BVH key, last build seconds) learned for a scene and build setting, or (None, None)."""
        key = text(self.r.hget(scene_bvh_key(), field))
        if key is None:
            return None, None
        secs = self.r.hget(bvh_build_seconds_key(), key)
        return key, (float(secs) if secs is not None else None)
