"""The ``rayfarm bvh stats`` subcommand: build one BVH and print what it is like.

``rayfarm bvh stats SCENE... [--builder sweep|binned|median] [--bins N] [--json]``
loads the mesh file(s), builds the BVH and prints the triangle count, the
degenerate (zero-area) triangles the loader dropped, the exact duplicates it kept,
the node count, depth, SAH cost, bytes per triangle and the build time. With
``--json`` the last line is one JSON object with the keys ``triangles``, ``nodes``,
``depth``, ``sah_cost``, ``bytes_per_triangle``, ``build_seconds`` and ``builder``
(plus ``params``, ``dropped_degenerate``, ``duplicates`` and ``source_triangles``).

Bytes per triangle is what the renderer keeps on the device per triangle: the
nodes (2n - 1 of NODE_BYTES) plus the padded triangle itself (TRIANGLE_BYTES).
"""

import argparse
import json

from rayfarm.bvh_cache.builders import BUILDERS, DEFAULT_BINS, MAX_BINS, MIN_BINS, build_bvh
from rayfarm.bvh_cache.layout import TRIANGLE_BYTES


def register(subparsers) -> None:
    """Add ``bvh stats`` to the CLI."""
    bvh = subparsers.add_parser("bvh", help="BVH tools")
    sub = bvh.add_subparsers(dest="bvh_command", metavar="COMMAND", required=True)
    p = sub.add_parser("stats", help="build a BVH over a scene and print its statistics")
    p.add_argument("scene", nargs="+", help="mesh file(s): OBJ, PLY, glTF/GLB, STL, OFF")
    p.add_argument("--builder", default="sweep", choices=sorted(BUILDERS), help="default: sweep")
    p.add_argument("--bins", type=_bins, default=DEFAULT_BINS, help=f"bins for binned (default {DEFAULT_BINS})")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    p.set_defaults(func=cmd_stats)


def _bins(text: str) -> int:
    """argparse type for --bins: an integer in MIN_BINS..MAX_BINS."""
    try:
        bins = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not MIN_BINS <= bins <= MAX_BINS:
        raise argparse.ArgumentTypeError(f"must be in {MIN_BINS}..{MAX_BINS}, got {bins}")
    return bins


def bvh_stats(mesh, bvh) -> dict:
    """The statistics of one built BVH over one loaded mesh, JSON-safe."""
    n = bvh.triangle_count
    return {
        "triangles": n,
        "source_triangles": mesh.stats.source_triangles,
        "dropped_degenerate": mesh.stats.zero_area_dropped,
        "duplicates": mesh.stats.duplicates,
        "nodes": len(bvh.nodes),
        "depth": bvh.depth(),
        "sah_cost": round(bvh.sah_cost(), 6),
        "bytes_per_triangle": round((bvh.nodes.nbytes + n * TRIANGLE_BYTES) / n, 3),
        "build_seconds": round(bvh.build_seconds, 6),
        "builder": bvh.builder,
        "params": bvh.params,
    }


def format_stats(stats: dict) -> str:
    """The human-readable lines of :func:`bvh_stats`."""
    params = ", ".join(f"{k}={v}" for k, v in stats["params"].items())
    return "\n".join(
        [
            f"builder              {stats['builder']}" + (f" ({params})" if params else ""),
            f"triangles            {stats['triangles']}",
            f"dropped degenerate   {stats['dropped_degenerate']} (zero-area, of {stats['source_triangles']} in the file)",
            f"duplicates (kept)    {stats['duplicates']}",
            f"nodes                {stats['nodes']}",
            f"depth                {stats['depth']}",
            f"SAH cost             {stats['sah_cost']:.4f}",
            f"bytes per triangle   {stats['bytes_per_triangle']:.2f}",
            f"build seconds        {stats['build_seconds']:.4f}",
        ]
    )


def cmd_stats(args) -> int:
    """Load, build, print; SceneError on bad files comes from the loader."""
    from rayfarm.scene.mesh import load_mesh

    mesh = load_mesh(args.scene)
    bvh = build_bvh(mesh.local, args.builder, bins=args.bins)
    stats = bvh_stats(mesh, bvh)
    print(format_stats(stats))
    if args.json:
        print(json.dumps(stats, sort_keys=True))
    return 0
