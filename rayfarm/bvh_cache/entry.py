"""The bytes of one BVH cache entry, the same in every tier (disk file, Redis value).

An entry is a :mod:`rayfarm.blob` of kind ``rayfarm-bvh``: the ``nodes`` (NODE_DTYPE)
and ``tri_order`` (int32) arrays raw, plus a JSON header with its cache key,
builder, parameters, layout version and build seconds. The blob's digest
(XXH3-128, see :mod:`rayfarm.blob`) is checked on every load. It detects
corruption, not tampering: whoever can write a tier can write a matching digest.
So the header is checked field by field and the whole tree by
:func:`rayfarm.bvh_cache.validate.check_bvh` (every node, and each leaf against its
triangle when the triangles are given): an entry for the wrong mesh, from a buggy
writer or forged is refused with a :class:`CacheIntegrityError`, never traced. An
entry in a retired blob format (written by an older rayfarm) is refused the same
way and rebuilt. A disk entry this machine checked itself carries a seal after the
blob (:mod:`rayfarm.bvh_cache.seal`) that stands for the tree check. Loading is one
``np.frombuffer`` per array. The BVH it gives carries
the check's :class:`~rayfarm.bvh_cache.validate.CheckedTree` record (its arrays made
read-only), so the upload does not check the same tree a second time.
"""

import math

import numpy as np

from rayfarm import blob
from rayfarm.bvh_cache.layout import LAYOUT_VERSION
from rayfarm.bvh_cache.validate import check_and_record, record_sealed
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


def _check_meta(key, meta, n_triangles):
    """Refuse a header that is not this key's: the fields decode_entry reads, typed."""
    if not isinstance(meta, dict):
        return ["its header meta is not an object"]
    problems = []
    if meta.get("key") != key:
        problems.append(f"it is stored for key {str(meta.get('key'))[:16]}")
    if meta.get("layout_version") != LAYOUT_VERSION:
        problems.append(f"layout version {meta.get('layout_version')} != {LAYOUT_VERSION}")
    if meta.get("triangles", n_triangles) != n_triangles:
        problems.append(f"it is for {meta.get('triangles')} triangles, not {n_triangles}")
    if not isinstance(meta.get("builder"), str) or not isinstance(meta.get("params"), dict):
        problems.append("builder or params missing")
    seconds = meta.get("build_seconds")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        problems.append("build_seconds is not a number")
    return problems


def decode_entry(data, key: str, n_triangles: int, make_bvh, triangles=None):
    """Verify ``data`` and rebuild the BVH with ``make_bvh(nodes=..., tri_order=..., ...)``.

    Raises :class:`CacheIntegrityError` when the hash, the header or the tree is
    wrong (:class:`~rayfarm.bvh_cache.validate.BVHStructureError` for the tree);
    ``triangles`` (the mesh's, float32 ``(n, 3, 3)``) adds the leaf-box check. The
    arrays are read-only views of ``data`` (no copy). The same as :func:`open_entry`
    then :func:`finish_entry`.
    """
    return finish_entry(open_entry(data, key), key, n_triangles, make_bvh, triangles)


def open_entry(data, key: str):
    """``(meta, nodes, tri_order)`` of ``data`` once its digest and arrays check out: what can
    be checked before the mesh is known (a worker's early read does it while the scene blob
    is decoded). :class:`CacheIntegrityError` when the bytes are damaged or an array is missing."""
    what = f"BVH entry {key[:16]}"
    try:
        meta, arrays = blob.unpack(data, BLOB_KIND, what=what)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:  # a header blob.unpack did not foresee
        raise CacheIntegrityError(f"{what}: malformed header ({exc!r})") from None
    nodes, tri_order = arrays.get("nodes"), arrays.get("tri_order")
    if nodes is None or tri_order is None:
        raise CacheIntegrityError(f"{what}: missing nodes or tri_order")
    return meta, nodes, tri_order


def finish_entry(opened, key: str, n_triangles: int, make_bvh, triangles=None, sealed_depth=None):
    """The BVH of an :func:`open_entry` result once its header names this key and mesh size
    and its tree is sound (against ``triangles`` when given); :class:`CacheIntegrityError`
    otherwise. ``sealed_depth``: a valid seal's depth (:mod:`rayfarm.bvh_cache.seal`),
    which stands for the tree check this machine ran when it wrote the entry."""
    what = f"BVH entry {key[:16]}"
    meta, nodes, tri_order = opened
    problems = _check_meta(key, meta, n_triangles)
    if problems:
        raise CacheIntegrityError(f"{what}: " + "; ".join(problems))
    if sealed_depth is not None:
        record = record_sealed(nodes, tri_order, n_triangles, sealed_depth, what=what)
    else:
        record = check_and_record(nodes, tri_order, n_triangles, triangles, what=what)
    bvh = make_bvh(
        nodes=nodes,
        tri_order=tri_order,
        builder=meta["builder"],
        params=meta["params"],
        build_seconds=float(meta["build_seconds"]),
    )
    if hasattr(bvh, "checked"):  # a FlatBVH (the tests' fakes keep no record)
        bvh.checked = record
    return bvh
