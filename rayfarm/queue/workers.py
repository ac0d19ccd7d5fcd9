"""Workers: heartbeats, the worker list, and the BVH bookkeeping they report.
"""

from rayfarm.queue.codec import decode, encode, text
from rayfarm.queue.keys import (
    LOST_VISIBLE_S, WORKER_TTL_FACTOR, blocklist_key, bvh_build_seconds_key, job_bvh_key, scene_bvh_key, worker_failures_key, worker_key, workers_key
)


class WorkersMixin:
    """FarmQueue's worker operations."""

    def record_worker_failure(self, job_id: str, worker_id: str, what: str) -> int:
        """Count failure ``what`` against ``worker_id`` on a job, once per distinct ``what``;
        returns the worker's count on the job so far."""
        key = worker_failures_key(job_id, worker_id)
        pipe = self.r.pipeline(transaction=True)
        pipe.sadd(key, what)
        pipe.scard(key)
        return int(pipe.execute()[1])

    def blocklist(self, job_id: str, worker_id: str) -> None:
        """Keep ``worker_id`` off the job's tiles (shown by ``status``)."""
        self.r.sadd(blocklist_key(job_id), worker_id)

    def blocklisted(self, job_id: str) -> set:
        """The workers blocklisted for a job."""
        return {text(w) for w in self.r.smembers(blocklist_key(job_id))}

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
        """Workers' heartbeat records (expired ones are pruned). A worker that missed
        WORKER_TTL_FACTOR beats (killed, hung, cut off) shows state ``lost``; its record
        stays visible for LOST_VISIBLE_S more, then expires."""
        out = []
        now = self.clock()
        for wid in [text(w) for w in self.r.zrange(workers_key(), 0, -1)]:
            raw = self.r.hgetall(worker_key(wid))
            if not raw:
                self.r.zrem(workers_key(), wid)
                continue
            rec = {text(k): decode(v) for k, v in raw.items()}
            rec["id"] = wid
            every = float(rec.get("beat_every_s") or 0.0)
            silent = now - float(rec.get("last_seen") or now)
            if every > 0 and rec.get("state") != "stopped" and silent > WORKER_TTL_FACTOR * every:
                rec["state"] = "lost"
            out.append(rec)
        return out

    def live_workers(self) -> list:
        """The workers that are neither stopped nor lost."""
        return [w for w in self.workers() if w.get("state") not in ("stopped", "lost")]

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
