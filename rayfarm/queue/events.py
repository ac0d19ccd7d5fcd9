"""The per-job event log: what workers and schedulers did to each tile and frame.

One capped stream per job (:func:`~rayfarm.queue.keys.events_stream`, XADD MAXLEN ~
:data:`~rayfarm.queue.keys.EVENTS_MAXLEN`), read by ``rayfarm logs``. The entry id is
the Redis server's time of the event, so events from many machines sort on one clock.
Each entry has an ``event`` name and the fields below (flat strings in Redis; the
numeric ones are decoded by :data:`NUMERIC_FIELDS`):

==================  ======================================================================
``expanded``        the job was queued: ``tiles``, ``frames``, ``scheduler``
``prepared``        ``worker`` got the job's scene ready: ``<stage>_seconds`` (``fetch``,
                    ``verify``, ``bvh``, ``upload``) and ``bvh_source`` (built or the cache
                    tier it came from); ``render --json`` reads its stages from it
``claimed``         ``tile`` taken by ``worker`` on ``attempt`` (the CLAIM_TILE script)
``rendered``        ``tile`` rendered by ``worker`` in ``seconds`` (``rays``); ``stored`` is
                    STORE_TILE's code: 1 stored, 2 frame already written, 3 duplicate,
                    0 job cancelled (the STORE_TILE script)
``failed``          ``tile`` failed on ``worker`` (``attempt``, ``kind``, ``error``) and
                    what followed: ``outcome`` requeued, dead-lettered, handed back, job failed
``lease-expired``   ``tile``'s lease ran out on ``attempt`` (its worker died or hung);
                    ``outcome`` requeued or dead-lettered
``rerender``        ``tile`` of a ready frame was damaged: queued again (``scheduler``)
``written``         ``frame`` written by ``scheduler`` in ``seconds``: ``paths`` (JSON list)
``write-failed``    writing ``frame`` failed on ``attempt``: ``error``
``contact-sheet``   the done job's contact sheet was written at ``path``
``cancelled`` / ``retried`` / ``resumed`` / ``settled`` / ``job-failed``
                    the job's own transitions (``state``, ``tiles``, ``reason``)
``priority``        the job's priority was set to ``priority`` (``rayfarm priority``, the
                    dashboard)
==================  ======================================================================

Recording never raises: a log that cannot be written (Redis full, a blip) must not
fail the tile or frame it describes. Events ride along with the claim and the store
(inside their scripts); the rarer ones are one XADD each.
"""

import logging

import redis

from rayfarm.queue.codec import decode, encode, text
from rayfarm.queue.keys import EVENTS_MAXLEN, EVENTS_TTL_S, events_stream, split_tile_id

log = logging.getLogger("rayfarm.queue.events")

NUMERIC_FIELDS = {"attempt": int, "rays": int, "stored": int, "tiles": int, "frames": int, "frame": int,
                  "priority": int, "seconds": float}
JSON_FIELDS = ("paths",)
# STORE_TILE's codes, as ``rayfarm logs`` says them.
STORED_TEXT = {1: "stored", 2: "not stored: frame already written", 3: "not stored: a duplicate",
               0: "not stored: job cancelled"}


def event_fields(event: str, fields: dict) -> dict:
    """The flat stream fields of one event (None values left out, lists as JSON)."""
    out = {"event": event}
    for name, value in fields.items():
        if value is None:
            continue
        out[name] = encode(value) if name in JSON_FIELDS else str(value)
    return out


def decode_event(entry_id, raw: dict) -> dict:
    """One stream entry as a dict: ``id``, ``at`` (server time, seconds), ``event``, its
    fields typed, and ``frame`` (from the tile id for tile events)."""
    rec = {"id": text(entry_id), "at": int(text(entry_id).split("-")[0]) / 1000.0}
    for k, v in raw.items():
        name, value = text(k), text(v)
        if value == "":
            continue
        try:
            if name in NUMERIC_FIELDS:
                value = NUMERIC_FIELDS[name](value)
            elif name in JSON_FIELDS:
                value = decode(value)
        except ValueError:
            pass  # shown as recorded
        rec[name] = value
    if "tile" in rec and "frame" not in rec:
        rec["frame"] = split_tile_id(rec["tile"])[0]
    return rec


def matches(rec: dict, frame=None, tile=None) -> bool:
    """Whether an event is about ``frame`` (the frame's or one of its tiles') and tile
    index ``tile`` (that tile's, or its frame's own, such as ``written``); None: any."""
    if frame is not None and rec.get("frame") != int(frame):
        return False
    if tile is not None and "tile" in rec:
        return split_tile_id(rec["tile"])[1] == int(tile)
    if tile is not None:
        return "frame" in rec  # the frame's own events, not the job's
    return True


class EventsMixin:
    """FarmQueue's event log operations."""

    def record_event(self, job_id: str, event: str, **fields) -> bool:
        """Append one event to the job's log; False (logged, never raised) if Redis refused."""
        key = events_stream(job_id)
        try:
            pipe = self.r.pipeline(transaction=False)
            pipe.xadd(key, event_fields(event, fields), maxlen=EVENTS_MAXLEN, approximate=True)
            pipe.expire(key, int(EVENTS_TTL_S))
            pipe.execute()
            return True
        except (redis.RedisError, OSError) as exc:
            log.debug("event %s of %s not recorded: %s", event, job_id, exc)
            return False

    def events(self, job_id: str, frame=None, tile=None, count: int = None) -> list:
        """The job's events oldest first, those about ``frame`` / tile index ``tile`` only
        (see :func:`matches`); the last ``count`` of them with ``count``."""
        out = []
        for entry_id, raw in self.r.xrange(events_stream(job_id)):
            rec = decode_event(entry_id, raw)
            if matches(rec, frame, tile):
                out.append(rec)
        return out[-count:] if count else out
