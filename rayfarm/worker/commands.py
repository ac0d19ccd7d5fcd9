"""``rayfarm worker``: run one worker against a Redis URL until stopped.

SIGTERM (and Ctrl-C) stop it at the next tile boundary: the tile being rendered is
finished and stored, a tile claimed but not started is handed back, then it exits 0.
"""

import logging
import os
import signal

from rayfarm import procmetrics
from rayfarm import queue as q
from rayfarm.errors import QueueError


def register(subparsers) -> None:
    """Add the ``worker`` subcommand."""
    p = subparsers.add_parser("worker", help="render tiles from a Redis queue until stopped")
    p.add_argument("--redis", default=os.environ.get("RAYFARM_REDIS"), metavar="URL",
                   help="redis://[user:pass@]host:port/db, rediss://... or unix:///path?db=0 (default $RAYFARM_REDIS)")
    p.add_argument("--device", default=None, metavar="D", help="OpenCL device index or name (default PoCL CPU)")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="BVH and scene disk cache (default ~/.cache/rayfarm)")
    p.add_argument("--lease", type=float, default=q.DEFAULT_LEASE_S, metavar="S",
                   help=f"lease seconds; heartbeat every lease/3 (default {q.DEFAULT_LEASE_S:g})")
    p.add_argument("--id", default=None, help="worker id (default host-pid-random)")
    p.add_argument("--no-shared-cache", action="store_true",
                   help="BVH cache without its Redis tier: memory and disk only, no farm-wide build lock")
    procmetrics.add_arguments(p)
    p.set_defaults(func=run)


def install_stop_handlers(stop) -> None:
    """SIGTERM / SIGINT set ``stop``: the loop exits at the next tile boundary."""
    def handler(signum, _frame):
        logging.getLogger("rayfarm.worker").info("signal %d: stopping after this tile", signum)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def run(args) -> int:
    """Connect, build the renderer, loop until a signal."""
    import threading

    from rayfarm.redisconn import connect
    from rayfarm.worker.loop import Worker
    from rayfarm.worker.renderer import OpenCLRenderer
    from rayfarm.worker.selfcheck import self_check

    from rayfarm.scene.jobspec import option_number

    # a NaN or infinite lease would stop the heartbeat (wait(nan / 3)) or never expire
    option_number("--lease", args.lease, "worker options", lo=0.0, lo_open=True)
    from rayfarm import logformat

    logformat.use_level(logging.INFO)
    if not args.redis:
        raise QueueError("no Redis given: pass --redis URL or set RAYFARM_REDIS")
    client = connect(args.redis)
    procmetrics.serve(args)  # --metrics-port: rayfarm_tile_render_seconds
    renderer = OpenCLRenderer(device=args.device, cache_dir=args.cache_dir, redis_client=client,
                              shared_tier=not args.no_shared_cache)
    # refuse to start, rather than fail every tile claimed (rayfarm.worker.selfcheck)
    self_check(renderer.queue, renderer.cache.disk.root)
    stop = threading.Event()
    install_stop_handlers(stop)
    # scene blobs are kept beside the BVH entries: <cache-dir>/scenes (rayfarm.worker.scenes)
    worker = Worker(client, renderer, worker_id=args.id, lease_s=args.lease, stop=stop,
                    scene_cache_dir=renderer.cache.disk.root)
    logformat.set_context(worker=worker.id)  # on every JSON log line
    worker.run()
    return 0
