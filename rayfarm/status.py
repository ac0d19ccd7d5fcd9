"""The status read model: what a job, a worker and a finished render look like to people.

One module read by every view: ``rayfarm status`` (text and ``--json``), the
``render --json`` summary, and the dashboard to come. Each function takes the
FarmQueue's raw records and returns plain JSON-safe dicts or text; nothing here
writes to Redis.
"""

from rayfarm import queue as q


def job_summary(farm, job_id: str) -> dict:
    """A job's progress plus its dead tiles' errors and its frames by state, for ``status``."""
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
    return p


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


def format_status(jobs: list, workers: list) -> str:
    """The human-readable status table."""
    lines = [f"jobs ({len(jobs)}):"]
    for p in jobs:
        lines.append(
            f"  {p['job']:<24} {p.get('activity', p['state']):<10} frames {p['frames_done']}/{p['frames_total']} "
            f"(queued {p['frames_queued']} running {p['frames_running']} dead {p['frames_dead']}) "
            f"tiles {p['tiles_done']}/{p['tiles_total']} queued {p['queued']} running {p['running']} "
            f"dead {p['dead']}  {_bvh_text(p['bvh'])}"
        )
        if p.get("quality"):
            qa = p["quality"]
            lines.append(f"      error estimate over {qa['frames']} frame(s): rms {qa['error_rms']:.4f} "
                         f"mean {qa['error_mean']:.4f} p95 {qa['error_p95']:.4f}, "
                         f"{qa['rays_per_frame']:,} rays per frame")
        if p.get("failure"):
            lines.append(f"      failed: {p['failure']}")
        for warning in p.get("warnings") or []:
            lines.append(f"      warning: {warning}")
        if p.get("blocklisted"):
            lines.append(f"      blocklisted workers: {', '.join(p['blocklisted'])}")
        for frame, rec in list(p.get("frame_errors", {}).items())[:5]:
            lines.append(f"      frame {frame} not written (attempt {rec['attempts']}): {rec['error']}")
        for tid, err in list(p["dead_tiles"].items())[:5]:
            lines.append(f"      dead tile {tid}: {err}")
    lines.append(f"workers ({len(workers)}):")
    for w in workers:
        lines.append(
            f"  {w['id']:<28} {w.get('state', '?'):<9} heartbeat {w['heartbeat_age_s']:.1f}s ago "
            f"tiles {int(w.get('tiles_done', 0))} current {w.get('current') or '-'}  "
            f"{_bvh_text(w)} keys {w['bvh_keys']} "
            f"({', '.join(f'{t} {n}' for t, n in sorted((w.get('bvh_keys_by_tier') or {}).items())) or '-'})"
        )
    return "\n".join(lines)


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
    }
