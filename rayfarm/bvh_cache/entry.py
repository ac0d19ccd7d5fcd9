"""The bytes of one BVH cache entry, the same in every tier (disk file, Redis value).

An entry is a :mod:`rayfarm.blob` of kind ``rayfarm-bvh``: the ``nodes`` (NODE_DTYPE)
and ``tri_order`` (int32) arrays raw, plus a JSON header with its cache key,
builder, parameters, layout version and build seconds. The blob's sha256 is checked
on every load; after that the tree's shape is checked too (node count ``2n - 1``,
root ``node_count``, ``tri_order`` a permutation), so an entry for the wrong mesh
or a buggy writer is refused as well. Loading is one ``np.frombuffer`` per array.
"""

import numpy as np

from rayfarm import blob
from rayfarm.bvh_cache.layout import LAYOUT_VERSION, NODE_DTYPE
from rayfarm.errors import CacheIntegrityError

BLOB_KIND = "rayfarm-bvh"


def encode_entry(key: str, bvh, n_triangles: int) -> bytes:
    """The verified blob for ``bvh`` (a FlatBVH) under cache ``key``."""
    meta = {
        "key": key,
        "builder": bvh.builder,
        "params": dict(bvh.params),
        "layout_version": LAYOUT_VERSION,
        "triangles": int(n_triangles),
        "build_seconds": float(bvh.build_seconds),
    }
    return blob.pack(BLOB_KIND, meta, {"nodes": bvh.nodes, "tri_order": np.asarray(bvh.tri_order, dtype=np.int32)})


def _check_shape(key, meta, nodes, tri_order, n_triangles):
    """Refuse an entry whose tree cannot belong to ``key``'s mesh."""
    problems = []
    if meta.get("key") != key:
        problems.append(f"it is stored for key {str(meta.get('key'))[:16]}")
    if meta.get("layout_version") != LAYOUT_VERSION:
        problems.append(f"layout version {meta.get('layout_version')} != {LAYOUT_VERSION}")
    if nodes.dtype != NODE_DTYPE:
        problems.append("node dtype differs from NODE_DTYPE")
    elif len(nodes) != 2 * n_triangles - 1 or (len(nodes) and int(nodes["node_count"][0]) != len(nodes)):
        problems.append(f"{len(nodes)} nodes for {n_triangles} triangles")
    if len(tri_order) != n_triangles:
        problems.append(f"tri_order has {len(tri_order)} entries for {n_triangles} triangles")
    elif n_triangles and (tri_order.min() < 0 or tri_order.max() >= n_triangles
                          or np.bincount(tri_order, minlength=n_triangles).max() != 1):
        problems.append("tri_order is not a permutation")
    if problems:
        raise CacheIntegrityError(f"BVH entry {key[:16]}: " + "; ".join(problems))


def decode_entry(data, key: str, n_triangles: int, make_bvh):
    """Verify ``data`` and rebuild the BVH with ``make_bvh(nodes=..., tri_order=..., ...)``.

    Raises :class:`CacheIntegrityError` when the hash, the header or the tree shape is
    wrong. The arrays are read-only views of ``data`` (no copy).
    """
    meta, arrays = blob.unpack(data, BLOB_KIND, what=f"BVH entry {key[:16]}")
    nodes, tri_order = arrays.get("nodes"), arrays.get("tri_order")
    if nodes is None or tri_order is None:
        raise CacheIntegrityError(f"BVH entry {key[:16]}: missing nodes or tri_order")
    _check_shape(key, meta, nodes, tri_order, n_triangles)
    return make_bvh(
        nodes=nodes,
        tri_order=tri_order,
        builder=meta["builder"],
        params=meta["params"],
        build_seconds=float(meta["build_seconds"]),
    )
