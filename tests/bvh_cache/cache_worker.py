"""A stand-alone cache client for the multi-process tests: one "worker" getting one BVH.

Run as ``python -m tests.bvh_cache.cache_worker --redis URL --cache-dir DIR ...``; it
prints one JSON line: the tier that answered, its counters, and a digest of the tree.
The build is the float64 reference builder (optionally slowed by ``--build-sleep``
so the others arrive while it runs), so no OpenCL start-up is paid per process.
"""

import argparse
import hashlib
import json
import time

import numpy as np
import redis

from rayfarm.bvh_cache.builders import FlatBVH
from rayfarm.bvh_cache.cache import BVHCache
from rayfarm.bvh_cache.reference import reference_build


def random_mesh(n: int, seed: int) -> np.ndarray:
    """``n`` random small triangles in the unit cube, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0, 1, size=(n, 1, 3))
    return (centres + rng.normal(0, 0.02, size=(n, 3, 3))).astype(np.float32)


def slow_reference_build(sleep_s: float):
    """A builder that sleeps, then builds with the float64 reference (real trees)."""

    def build(triangles, builder, bins):
        start = time.perf_counter()
        time.sleep(sleep_s)
        nodes, tri_order = reference_build(triangles, builder, bins)
        return FlatBVH(nodes, tri_order, builder, {}, time.perf_counter() - start)

    return build


def tree_digest(bvh) -> str:
    """sha256 of the nodes and leaf order: equal digests mean identical trees."""
    return hashlib.sha256(np.ascontiguousarray(bvh.nodes).tobytes() + np.asarray(bvh.tri_order).tobytes()).hexdigest()


def main(argv=None) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--redis", required=True)
    p.add_argument("--cache-dir", required=True)
    p.add_argument("--triangles", type=int, default=300)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--builder", default="median")
    p.add_argument("--build-sleep", type=float, default=0.0)
    p.add_argument("--estimate", type=float, default=5.0)
    p.add_argument("--ttl", type=float, default=10.0)
    p.add_argument("--wait-factor", type=float, default=2.0)
    args = p.parse_args(argv)
    cache = BVHCache(
        memory_bytes=2**28, cache_dir=args.cache_dir, redis_client=redis.Redis.from_url(args.redis),
        lock_ttl_s=args.ttl, wait_factor=args.wait_factor, estimate_build_seconds=lambda n, b: args.estimate,
        build=slow_reference_build(args.build_sleep),
    )
    bvh, event = cache.get(random_mesh(args.triangles, args.seed), args.builder, 32)
    print(json.dumps({"tier": event.tier, "counters": cache.counters(), "wait_seconds": event.wait_seconds,
                      "digest": tree_digest(bvh)}), flush=True)


if __name__ == "__main__":
    main()
