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
  (:mod:`rayfarm.tileformat`), stored once by the ``STORE_TILE`` script,
  deleted when its frame is written.
* ``rayfarm:job:J:frame:F:tiles`` (set): the tiles of frame F stored so far. The store
  that completes the set announces the frame on ``rayfarm:frames`` (group
  ``assemblers``), exactly once.

Global: ``rayfarm:jobs`` (zset of job ids by submit order), ``rayfarm:active``
(zset of jobs with tiles to render), ``rayfarm:drained-streams`` (set of the tiles
streams a claim found with every entry leased: claims skip them until tiles are queued
again), ``rayfarm:submitted`` (stream, group
``schedulers``: jobs to expand into tiles), ``rayfarm:scene:H`` (scene blobs by the
sha256 of their bytes, stored once, as a hash of 8 MiB chunks and a manifest:
:mod:`.scenes`), ``rayfarm:worker:W`` (heartbeat hash with a TTL)
and ``rayfarm:workers`` (zset of worker ids by last heartbeat), ``rayfarm:queued-tiles``
(list, one element per queued tile of every job: the queue depth KEDA scales workers on).
Per job also ``rayfarm:job:J:events`` (capped stream): what workers and schedulers did
to its tiles and frames, for ``rayfarm logs``.

The package, by concern: :mod:`.keys` (every key, stream and group; lease defaults),
:mod:`.codec` (JSON payloads, no pickle), :mod:`.scripts` (the Lua steps),
:mod:`.chunks` (big values as hashes of chunks), :mod:`.scenes` (scene blobs: chunked,
verified, stored once), :mod:`.jobs` (state machine, submit, expand, control, progress), :mod:`.tiles`
(claims, leases, store once), :mod:`.frames` (assembly hand-off), :mod:`.workers`
(heartbeats, BVH bookkeeping), :mod:`.events` (the per-job event log) and :mod:`.farm`
(``FarmQueue``, all of them on one client). Everything is re-exported here, so callers
write ``q.FarmQueue``, ``q.tiles_stream(job)``.
"""

from rayfarm.failure import DEFAULT_MAX_ATTEMPTS  # noqa: F401
from rayfarm.queue.codec import decode, encode, sha256_hex, text  # noqa: F401
from rayfarm.queue.farm import FarmQueue  # noqa: F401
from rayfarm.queue.frames import ReadyFrame  # noqa: F401
from rayfarm.queue.jobs import (  # noqa: F401
    CANCELLED, DONE, FAILED, INCOMPLETE, PROGRESS_FIELDS, QUEUED, SETTLED_STATES, SUBMITTED, TRANSITIONS,
)
from rayfarm.queue.keys import *  # noqa: F401,F403
from rayfarm.queue.keys import ensure_group  # noqa: F401
from rayfarm.queue.events import decode_event, event_fields  # noqa: F401
from rayfarm.queue.scripts import (  # noqa: F401
    CLAIM_TILE, DROP_TILES, MARK_WRITTEN, RECOUNT_QUEUED, STORE_TILE, TRANSITION
)
from rayfarm.queue.tiles import Claim, tile_entry  # noqa: F401

_ensure_group = ensure_group  # the name tests and older callers use
