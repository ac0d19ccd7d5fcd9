"""The status read model: what a job, a worker and a finished render look like to people.

One module read by every view: ``rayfarm status`` (text and ``--json``), ``rayfarm
logs``, the ``render --json`` summary, and ``rayfarm dashboard`` (pages, API, ``/metrics``).
Each function takes the FarmQueue's raw records and returns plain JSON-safe dicts or
text; nothing here writes to Redis.

Times: ``elapsed_s`` runs from submit to settling (or now); ``tiles_per_s`` is the
job's measured rate, tiles done over the time since its first tile was claimed; and
``eta_s`` is the tiles left (not done, not dead) at that rate, None (shown ``—``)
before the first tile is done and once the job settled. Text lines are shorter than
100 characters (:data:`LINE_WIDTH`): free text (errors, warnings) is cut with ``…``;
``--json`` has it whole.
"""

import time

from rayfarm import queue as q
from rayfarm.queue.events import STORED_TEXT
from rayfarm.scheduler.progress import format_seconds

LINE_WIDTH = 99  # the longest status line
UNKNOWN = "—"  # a time that cannot be known yet
ID_WIDTH = (12, 36)  # the id column: at least, at most (longer ids push the line out)


def snapshot(farm, job_ids: list, now: float = None) -> dict:
    """What ``status`` shows: {"jobs": [job_summary...], "workers": [worker_summary...]}."""
    now = farm.clock() if now is None else now
    return {"jobs": [job_summary(farm, j, now) for j in job_ids],
            "workers": [worker_summary(w, now) for w in farm.workers()]}


def job_summary(farm, job_id: str, now: float = None) -> dict:
    """A job's progress plus its dead tiles' errors, its frames by state and its times
    (:func:`job_times`), for ``status``."""
    p = farm.progress(job_id)
    dead = farm.dead_tiles(job_id)
    p["dead_tiles"] = {t: rec["error"] for t, rec in dead.items()}
    dead_frames = {rec["tile"]["frame"] for rec in dead.values()}  # cannot be written until `retry`
    running_frames = set(farm.leased_frames(job_id)) - dead_frames
    p["frames_dead"], p["frames_running"] = len(dead_frames), len(running_frames)
    p["frames_queued"] = max(p["frames_total"] - p["frames_done"] - len(dead_frames) - len(running_frames), 0)
    p["blocklisted"] = sorted(farm.blocklisted(job_id))
    # a queued job with tiles leased is rendering: say so (the state machine has no such state)
    p["activity"] = "rendering" if p["state"] == q.QUEUED and p["running"] > 0 else p["state"]
    # frames whose write failed (disk full, read-only, ...): retried with backoff, reason shown
    p["frame_errors"] = {str(f): rec for f, rec in sorted(farm.frame_errors(job_id).items())}
    p["quality"] = quality_summary(farm.frame_quality(job_id))
    p["tiles_failed"] = farm.failed_tiles(job_id)  # failed at least once (requeued or dead since)
    p.update(job_times(p, farm.clock() if now is None else now))
    return p


def job_times(p: dict, now: float) -> dict:
    """``elapsed_s``, ``tiles_per_s`` and ``eta_s`` of a progress dict (module doc); None
    where unknown."""
    settled = p["state"] in q.SETTLED_STATES
    end = p["settled_at"] if settled and p.get("settled_at") else now
    elapsed = max(end - p["submitted_at"], 0.0) if p.get("submitted_at") else None
    rate = None
    if p.get("started_at") and p["tiles_done"] > 0 and end > p["started_at"]:
        rate = p["tiles_done"] / (end - p["started_at"])
    left = max(p["tiles_total"] - p["tiles_done"] - p["dead"], 0)
    eta = left / rate if rate and not settled else None
    return {"elapsed_s": None if elapsed is None else round(elapsed, 3),
            "tiles_per_s": None if rate is None else round(rate, 3),
            "eta_s": None if eta is None else round(eta, 1)}


def quality_summary(frames: dict):
    """The achieved error estimate over a job's written frames rendered to a target, or
    None: frames counted, mean of their RMS error estimates, the worst p95, mean of the
    per-pixel means, and rays per frame."""
    if not frames:
        return None
    recs = list(frames.values())
    n = len(recs)
    return {
        "frames": n,
        "error_rms": round(sum(r["error_rms"] for r in recs) / n, 6),
        "error_mean": round(sum(r["error_mean"] for r in recs) / n, 6),
        "error_p95": round(max(r["error_p95"] for r in recs), 6),
        "rays_per_frame": int(round(sum(r["rays"] for r in recs) / n)),
    }


def worker_summary(rec: dict, now: float) -> dict:
    """A worker's heartbeat record with its age in seconds."""
    out = dict(rec)
    out["heartbeat_age_s"] = round(now - float(rec.get("last_seen") or 0.0), 2)
    out["bvh_keys"] = len(rec.get("bvh_keys") or [])
    out["lost"] = rec.get("state") == "lost"  # missed WORKER_TTL_FACTOR heartbeats (rayfarm.queue.workers)
    return out


def _bvh_text(c: dict) -> str:
    """``bvh builds 1 (2.10s) hits mem/disk/redis/waited 3/0/1/0 wait 0.40s`` from BVH counters.

    Job counters are named ``builds``...; worker counters ``bvh_builds``...
    """
    def get(name):
        return float(c.get(name, c.get("bvh_" + name, 0)) or 0)

    hits = "/".join(str(int(get(f"hits_{t}"))) for t in ("memory", "disk", "redis", "waited"))
    tlas = int(float(c.get("tlas_builds", 0) or 0))
    return (f"bvh builds {int(get('builds'))} ({get('build_seconds'):.2f}s) "
            f"hits mem/disk/redis/waited {hits} wait {get('wait_seconds'):.2f}s tlas builds {tlas}")


def duration_text(seconds) -> str:
    """``4m05s``, or ``—`` when unknown."""
    return UNKNOWN if seconds is None else format_seconds(seconds)


def fit(line: str, width: int = LINE_WIDTH) -> str:
    """``line`` cut to ``width`` characters, ending in ``…`` when it was cut."""
    return line if len(line) <= width else line[: width - 1] + "…"


def _id_width(ids) -> int:
    """The id column's width for these ids (within :data:`ID_WIDTH`)."""
    lo, hi = ID_WIDTH
    return min(max([len(i) for i in ids] + [lo]), hi)


def job_lines(p: dict, width: int) -> list:
    """A job: id, state, priority and times; frame and tile counts; BVH (once it has a
    count); then what went wrong."""
    lines = [
        f"  {p['job']:<{width}} {p.get('activity', p['state']):<10} pri {p.get('priority', 0):>3}  "
        f"elapsed {duration_text(p.get('elapsed_s')):>7}  ETA {duration_text(p.get('eta_s'))}",
        f"    frames {p['frames_done']}/{p['frames_total']} running {p['frames_running']} dead {p['frames_dead']}"
        f"  tiles {p['tiles_done']}/{p['tiles_total']} queued {p['queued']} running {p['running']} dead {p['dead']}",
    ]
    if any(float(v or 0) for v in p["bvh"].values()):  # nothing built or fetched yet: no line of zeros
        lines.append("    " + _bvh_text(p["bvh"]))
    if p.get("quality"):
        qa = p["quality"]
        lines.append(f"    error estimate over {qa['frames']} frame(s): rms {qa['error_rms']:.4f} "
                     f"mean {qa['error_mean']:.4f} p95 {qa['error_p95']:.4f}, "
                     f"{qa['rays_per_frame']:,} rays per frame")
    if p.get("failure"):
        lines.append(f"    failed: {p['failure']}")
    for warning in p.get("warnings") or []:
        lines.append(f"    warning: {warning}")
    if p.get("blocklisted"):
        lines.append(f"    blocklisted workers: {', '.join(p['blocklisted'])}")
    for frame, rec in list(p.get("frame_errors", {}).items())[:5]:
        lines.append(f"    frame {frame} not written (attempt {rec['attempts']}): {rec['error']}")
    for tid, err in list(p["dead_tiles"].items())[:5]:
        lines.append(f"    dead tile {tid}: {err}")
    return lines


def worker_lines(w: dict, width: int) -> list:
    """A worker: id, state and heartbeat age (``LOST`` when it stopped beating), tiles and
    BVH keys held; the tile it is on (or was, when lost); its BVH counters (once any)."""
    lost = w.get("lost", w.get("state") == "lost")
    age = w["heartbeat_age_s"]
    beat = f"silent {format_seconds(age)}" if lost else f"beat {age:.1f}s ago"
    lines = [f"  {w['id']:<{width}} {'LOST' if lost else w.get('state', '?'):<11} {beat}  "
             f"tiles {int(w.get('tiles_done', 0))}  keys {w['bvh_keys']}"]
    if w.get("current"):
        job, _, tile = str(w["current"]).rpartition("/")
        lines.append(f"    was on {job} tile {tile}: requeued once its lease expires" if lost
                     else f"    on {job} tile {tile}")
    counters = [k for k in w if k.startswith(("bvh_", "tlas_")) and k not in ("bvh_keys", "bvh_keys_by_tier")]
    if any(float(w[k] or 0) for k in counters):
        lines.append("    " + _bvh_text(w))
    return lines


def format_status(jobs: list, workers: list) -> str:
    """The human-readable status: each job and worker in a few lines under 100 characters."""
    lines = [f"jobs ({len(jobs)}):"]
    width = _id_width(p["job"] for p in jobs)
    for p in jobs:
        lines += job_lines(p, width)
    lost = sum(1 for w in workers if w.get("lost", w.get("state") == "lost"))
    lines.append(f"workers ({len(workers)}{f', {lost} LOST' if lost else ''}):")
    width = _id_width(w["id"] for w in workers)
    for w in workers:
        lines += worker_lines(w, width)
    return "\n".join(fit(line) for line in lines)


# --- rayfarm logs --------------------------------------------------------------------


def event_text(e: dict) -> str:
    """What one event (rayfarm.queue.events) says, in words."""
    kind, get = e.get("event"), e.get
    if kind == "claimed":
        return f"claimed by {get('worker', '?')} (attempt {get('attempt', '?')})"
    if kind == "rendered":
        seconds, rays = get("seconds"), get("rays")
        took = f" in {seconds:.3f}s" if isinstance(seconds, float) else ""
        traced = f", {rays:,} rays" if isinstance(rays, int) else ""
        return f"rendered by {get('worker') or '?'}{took}{traced}: {STORED_TEXT.get(get('stored'), get('stored'))}"
    if kind == "failed":
        return (f"failed on {get('worker', '?')} (attempt {get('attempt', '?')}, {get('kind', '?')} error), "
                f"{get('outcome', '?')}: {get('error', '')}")
    if kind == "lease-expired":
        return f"lease expired on attempt {get('attempt', '?')} (its worker died or hung): {get('outcome', '?')}"
    if kind == "rerender":
        return f"damaged when its frame was assembled: queued again by {get('scheduler', '?')}"
    if kind == "written":
        seconds = get("seconds")
        took = f" in {seconds:.3f}s" if isinstance(seconds, float) else ""
        return f"written by {get('scheduler', '?')}{took}: {', '.join(get('paths') or [])}"
    if kind == "write-failed":
        return f"not written (attempt {get('attempt', '?')}), retried later: {get('error', '')}"
    if kind == "expanded":
        return f"queued as {get('tiles', '?')} tile(s) of {get('frames', '?')} frame(s) by {get('scheduler', '?')}"
    if kind == "contact-sheet":
        return f"contact sheet written: {get('path', '?')}"
    if kind == "settled":
        return f"settled: {get('state', '?')}"
    if kind in ("retried", "resumed"):
        return f"{kind}: {get('tiles', '?')} tile(s) queued again"
    if kind == "priority":
        return f"priority set to {get('priority', '?')}"
    if kind == "job-failed":
        return f"job failed: {get('reason', '')}"
    rest = " ".join(f"{k}={v}" for k, v in sorted(e.items()) if k not in ("id", "at", "event", "tile", "frame"))
    return f"{kind} {rest}".strip()


def event_line(e: dict) -> str:
    """``2026-05-01 12:00:01.123  tile 1:3    claimed by w-1 (attempt 1)`` (local time)."""
    at = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(e["at"])) + f".{int(e['at'] * 1000) % 1000:03d}"
    where = f"tile {e['tile']}" if "tile" in e else f"frame {e['frame']}" if "frame" in e else "job"
    return f"{at}  {where:<12} {event_text(e)}"


def format_events(events: list) -> str:
    """``rayfarm logs``: one line per event, oldest first (errors whole, not cut)."""
    return "\n".join(event_line(e) for e in events)


def render_summary(farm, job_id: str, seconds: float, workers: list) -> dict:
    """The ``--json`` summary of a finished (or stopped) job."""
    p = farm.progress(job_id)
    outputs = [path for _, paths in sorted(farm.outputs(job_id).items()) for path in paths]
    bvh = p["bvh"]
    return {
        "job": job_id,
        "state": p["state"],
        "frames": p["frames_done"],
        "tiles": p["tiles_done"],
        "seconds": round(seconds, 3),
        "rays": p["rays"],
        "mrays_per_s": round(p["rays"] / seconds / 1e6, 3) if seconds > 0 else 0.0,
        "dead_tiles": p["dead"],
        "bvh_builds": int(bvh.get("builds", 0)),
        "tlas_builds": int(bvh.get("tlas_builds", 0)),
        "bvh": {k: (round(v, 3) if k.endswith("_seconds") else int(v)) for k, v in sorted(bvh.items())},
        "workers": [
            {"id": w["id"], "tiles_done": int(w.get("tiles_done", 0)), "registered": w.get("registered", True),
             # builds, hits per tier (memory/disk/redis/waited), build and wait seconds
             **{k: w[k] for k in sorted(w) if k.startswith(("bvh_", "tlas_")) and k != "bvh_keys"}}
            for w in workers
        ],
        "outputs": outputs,
        "failure": p["failure"],
        "quality": quality_summary(farm.frame_quality(job_id)),
        "contact_sheet": p["contact_sheet"],  # written by the scheduler when the job is done
    }


# --- the dashboard's views (rayfarm dashboard; same records as status) ----------------

WORKER_ACTIVITY = ("active", "idle", "lost", "stopped")  # what `dashboard` and /metrics group workers by
CACHE_TIERS = ("memory", "disk", "redis", "waited")  # BVH cache hits by tier (rayfarm.worker.loop)


def worker_activity(w: dict) -> str:
    """``lost`` (missed its heartbeats), ``stopped``, ``idle``, or ``active`` (rendering,
    starting, quarantined: anything else it says)."""
    state = w.get("state")
    if w.get("lost") or state == "lost":
        return "lost"
    return state if state in ("idle", "stopped") else "active"


def cache_hit_rates(c: dict):
    """{tier: share of BVH lookups served by that tier} from a worker's counters
    (``bvh_hits_<tier>``, ``bvh_builds``), or None before its first lookup."""
    hits = {t: float(c.get(f"bvh_hits_{t}", 0) or 0) for t in CACHE_TIERS}
    lookups = sum(hits.values()) + float(c.get("bvh_builds", 0) or 0)
    if lookups <= 0:
        return None
    return {t: round(n / lookups, 4) for t, n in hits.items()}


def dashboard_worker(rec: dict, now: float) -> dict:
    """:func:`worker_summary` plus its ``activity`` and ``cache_hit_rates``."""
    w = worker_summary(rec, now)
    w["activity"] = worker_activity(w)
    w["cache_hit_rates"] = cache_hit_rates(w)
    return w


def frame_state(tiles: list, written: bool) -> str:
    """A frame's state from its tiles': written, dead (a tile dead-lettered), rendering
    (a tile leased or done), else queued."""
    if written:
        return "written"
    states = {t["state"] for t in tiles}
    if "dead" in states:
        return "dead"
    return "rendering" if states & {"leased", "done"} else "queued"


def frame_grid(farm, job_id: str, meta: dict) -> list:
    """Each frame of a job with its tiles (x0, y0, w, h; state done, leased (``worker``),
    dead (``error``) or queued), its state (:func:`frame_state`), its written files and
    its failed write, if any."""
    from rayfarm.tiling import split_tiles

    s = meta["settings"]
    rects = split_tiles(int(s["width"]), int(s["height"]), int(s["tile"]))
    frames = [int(f) for f in meta.get("frames") or []]
    # Read in the order a tile moves (leased, then dead or stored, then its frame written:
    # the stored set goes when the frame is written), so a tile that moves on between two
    # reads is seen in its later state, never as queued.
    leased, dead = farm.leased_tiles(job_id), farm.dead_tiles(job_id)
    stored = farm.stored_tiles(job_id, frames)
    written = farm.written_frames(job_id)
    outputs, errors = farm.outputs(job_id), farm.frame_errors(job_id)
    out = []
    for f in frames:
        tiles = [_tile_cell(q.tile_id(f, i), r, f in written, stored.get(f, ()), leased, dead)
                 for i, r in enumerate(rects)]
        out.append({"frame": f, "state": frame_state(tiles, f in written), "tiles": tiles,
                    "outputs": outputs.get(f, []), "write_error": errors.get(f)})
    return out


def _tile_cell(tid: str, rect, written: bool, stored, leased: dict, dead: dict) -> dict:
    """One tile of :func:`frame_grid`."""
    cell = {"tile": tid, "x0": rect.x0, "y0": rect.y0, "w": rect.w, "h": rect.h}
    if written or tid in stored:
        cell["state"] = "done"
    elif tid in dead:
        cell.update(state="dead", error=dead[tid].get("error"))
    elif tid in leased:
        cell.update(state="leased", worker=leased[tid])
    else:
        cell["state"] = "queued"
    return cell


def farm_totals(jobs: list, workers: list) -> dict:
    """Farm-wide sums of a snapshot's jobs and workers, what ``/metrics`` exports: tiles
    done, failed (at least once), dead, queued and running; rays; jobs by state and
    workers by :func:`worker_activity`; queued tiles by job priority; the live workers'
    BVH cache hits by tier and builds."""
    totals = {name: sum(int(p.get(field) or 0) for p in jobs) for name, field in
              (("tiles_done", "tiles_done"), ("tiles_failed", "tiles_failed"), ("tiles_dead", "dead"),
               ("tiles_queued", "queued"), ("tiles_running", "running"), ("rays", "rays"))}
    totals["jobs"] = {s: sum(1 for p in jobs if p["state"] == s) for s in sorted(q.TRANSITIONS)}
    totals["queued_by_priority"] = {}
    for p in jobs:  # what the workers take first: higher priority
        key = str(p["priority"]) if p.get("priority") is not None else "unknown"
        totals["queued_by_priority"][key] = totals["queued_by_priority"].get(key, 0) + int(p.get("queued") or 0)
    totals["bvh_hits"] = {t: sum(int(w.get(f"bvh_hits_{t}") or 0) for w in workers) for t in CACHE_TIERS}
    totals["bvh_builds"] = sum(int(w.get("bvh_builds") or 0) for w in workers)
    totals["workers"] = {a: sum(1 for w in workers if worker_activity(w) == a) for a in WORKER_ACTIVITY}
    return totals
