"""``rayfarm cache ls|stats|clear``: look at and empty the BVH cache's disk and Redis tiers.

``--cache-dir DIR`` (default ``$XDG_CACHE_HOME/rayfarm`` or ``~/.cache/rayfarm``) names
the local tier; ``--redis URL`` (default ``$RAYFARM_REDIS``) adds the shared tier.
Without a Redis URL only the disk is shown or cleared. The same directory holds the
workers' scene copies (``scenes/``, tier ``scenes``): listed, counted and cleared with
the disk tier, since they are local copies of what Redis holds. The memory tier lives
inside each worker; ``rayfarm status`` shows its hits.
"""

import datetime
import json
import os

from rayfarm.bvh_cache.disk_tier import SCENE_FOLDER, SCENE_SUFFIX, DiskTier, default_cache_dir
from rayfarm.bvh_cache.redis_tier import RedisTier


def register(subparsers) -> None:
    """Add ``cache ls``, ``cache stats`` and ``cache clear``."""
    cache = subparsers.add_parser("cache", help="inspect or clear the BVH cache")
    sub = cache.add_subparsers(dest="cache_command", metavar="COMMAND", required=True)
    for name, func, summary in (("ls", cmd_ls, "list cached BVHs per tier"),
                                ("stats", cmd_stats, "entries and bytes per tier"),
                                ("clear", cmd_clear, "delete cached BVHs")):
        p = sub.add_parser(name, help=summary)
        p.add_argument("--cache-dir", default=None, metavar="DIR", help=f"disk tier (default {default_cache_dir()})")
        p.add_argument("--redis", default=os.environ.get("RAYFARM_REDIS"), metavar="URL",
                       help="shared tier (default $RAYFARM_REDIS; none: disk only)")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        if name == "clear":
            p.add_argument("--tier", choices=("disk", "redis", "all"), default="all",
                           help="what to clear (default all: disk, and Redis when given)")
        p.set_defaults(func=func)


def _scene_copies(args) -> DiskTier:
    """The workers' scene copies under the command's cache directory."""
    return DiskTier(args.cache_dir, folder=SCENE_FOLDER, suffix=SCENE_SUFFIX)


def _tiers(args):
    """(DiskTier, RedisTier or None) for the command's options."""
    disk = DiskTier(args.cache_dir)
    shared = None
    if args.redis:
        from rayfarm.redisconn import connect

        shared = RedisTier(connect(args.redis))
    return disk, shared


def _when(ts: float) -> str:
    return datetime.datetime.fromtimestamp(ts, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%SZ")


def cmd_ls(args) -> int:
    """One line per entry: tier, key, size, and last use (disk)."""
    disk, shared = _tiers(args)
    rows = [{"tier": "disk", "key": k, "bytes": size, "last_used": _when(t)} for k, size, t in disk.entries()]
    rows += [{"tier": "scenes", "key": k, "bytes": size, "last_used": _when(t)}
             for k, size, t in _scene_copies(args).entries()]
    if shared is not None:
        rows += [{"tier": "redis", "key": k, "bytes": size, "last_used": None} for k, size in shared.entries()]
    if args.json:
        print(json.dumps({"cache_dir": str(disk.root), "entries": rows}))
        return 0
    print(f"disk tier: {disk.root}" + ("" if shared is None else f"; redis tier: {args.redis}"))
    for r in rows:
        print(f"{r['tier']:6}  {r['key']}  {r['bytes'] / 2**20:9.2f} MiB  {r['last_used'] or ''}")
    if not rows:
        print("(empty)")
    return 0


def cmd_stats(args) -> int:
    """Entries and bytes per tier."""
    disk, shared = _tiers(args)
    entries = disk.entries()
    scenes = _scene_copies(args).entries()
    out = {"cache_dir": str(disk.root),
           "disk": {"entries": len(entries), "bytes": sum(e[1] for e in entries)},
           "scenes": {"entries": len(scenes), "bytes": sum(e[1] for e in scenes)}}
    if shared is not None:
        red = shared.entries()
        out["redis"] = {"entries": len(red), "bytes": sum(size for _, size in red)}
    if args.json:
        print(json.dumps(out))
        return 0
    for tier in ("disk", "scenes", "redis"):
        if tier in out:
            print(f"{tier:6}  {out[tier]['entries']:5d} entries  {out[tier]['bytes'] / 2**20:10.2f} MiB")
    return 0


def cmd_clear(args) -> int:
    """Delete entries from the chosen tiers."""
    disk, shared = _tiers(args)
    cleared = {}
    if args.tier in ("disk", "all"):
        cleared["disk"] = disk.clear()
        cleared["scenes"] = _scene_copies(args).clear()
    if args.tier in ("redis", "all"):
        if shared is None:
            if args.tier == "redis":
                from rayfarm.errors import QueueError

                raise QueueError("cache clear --tier redis needs --redis URL (or $RAYFARM_REDIS)")
        else:
            cleared["redis"] = shared.clear()
    if args.json:
        print(json.dumps({"cleared": cleared}))
    else:
        print(", ".join(f"{tier}: removed {n} entries" for tier, n in cleared.items()))
    return 0
