"""float64 numpy ground truth for BVHs: brute-force ray casting, flat-array traversal,
and reference builders.

Everything here is deliberately simple and independent of the OpenCL code, so the
tests can hold the fast paths against it:

* :func:`intersect_rays_triangles`, :func:`brute_closest_hit`, :func:`brute_any_hit`:
  Möller–Trumbore in float64 over *all* triangles, vectorised over triangles and
  chunked over rays (memory stays ~100 MB whatever the scene).
* :func:`traverse_flat`: a plain-Python walk over the flat node array with the
  seed's rule: a box miss skips ``node_count`` nodes and ``(node_count + 1) // 2``
  triangles; a leaf advances the triangle index by one. :func:`traverse_flat_batch`
  runs the same walk for many rays in lock step (numpy), for big scenes.
* :func:`reference_build`: the three builders' split rules written out in numpy
  (``sweep``, ``binned``, ``median``) for small inputs. They use the same float64
  cost arithmetic and the same tie-break as ``build.cl``, so on inputs without
  identical centroids they build the very same tree.

Conventions: a ray is ``origin + t * direction`` with ``t > 0``; a miss is triangle
``-1`` and ``t = inf``. Closest-hit ties (equal t) go to the lowest triangle index
in brute force and to the first leaf visited in traversal. Any hit counts hits in
``(0, tmax]``, closed at tmax, as the device's ``rf_triangle`` does (intersect.cl)
and Embree's ``tfar`` does: a triangle exactly at the AO radius occludes.
"""

import numpy as np

from rayfarm.bvh_cache.layout import empty_nodes
from rayfarm.bvh_cache.sah import box_centroids, surface_area, triangle_boxes

# Rays per chunk are chosen so that one chunk's (rays x triangles) arrays hold
# about this many elements (8 bytes each, a dozen temporaries).
PAIRS_PER_CHUNK = 1 << 20

# Relative slack on the box interval in traversal. The triangle's t and the box's
# slab t are rounded differently; without slack an axis-aligned triangle (a box of
# zero thickness) can be culled by one ulp. 1e-9 is far above float64 rounding and
# far below any real gap, so traversal never misses what brute force finds.
BOX_SLACK = 1e-9


# --------------------------------------------------------------------------- rays


def _as_rays(origins, dirs):
    o = np.atleast_2d(np.asarray(origins, dtype=np.float64))
    d = np.atleast_2d(np.asarray(dirs, dtype=np.float64))
    if o.shape != d.shape or o.shape[1] != 3:
        raise ValueError(f"origins {o.shape} and dirs {d.shape} must both be (m, 3)")
    return o, d


def _edges(tris):
    tris = np.asarray(tris, dtype=np.float64).reshape(-1, 3, 3)
    v0 = tris[:, 0]
    return v0, tris[:, 1] - v0, tris[:, 2] - v0


def _moller_trumbore(o, d, v0, e1, e2):
    """t of each ray/triangle pair (broadcast shapes, last axis xyz); inf = miss."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p = np.cross(d, e2)
        det = np.sum(e1 * p, axis=-1)
        inv = 1.0 / det
        s = o - v0
        u = np.sum(s * p, axis=-1) * inv
        q = np.cross(s, e1)
        v = np.sum(d * q, axis=-1) * inv
        t = np.sum(e2 * q, axis=-1) * inv
        hit = (det != 0.0) & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0)
    return np.where(hit, t, np.inf)


def intersect_rays_triangles(tris, origins, dirs):
    """Yield ``(ray_slice, t)`` chunks: ``t[r, k]`` is ray r's hit distance on triangle k."""
    o, d = _as_rays(origins, dirs)
    v0, e1, e2 = _edges(tris)
    n = max(len(v0), 1)
    step = max(1, PAIRS_PER_CHUNK // n)
    for start in range(0, len(o), step):
        sl = slice(start, min(start + step, len(o)))
        t = _moller_trumbore(o[sl, None, :], d[sl, None, :], v0[None], e1[None], e2[None])
        yield sl, t


def brute_closest_hit(tris, origins, dirs):
    """Closest hit of every ray over all triangles: ``(tri int64 (m,), t float64 (m,))``.

    ``tri`` is -1 and ``t`` inf where a ray hits nothing; equal t goes to the lowest index.
    """
    o, _ = _as_rays(origins, dirs)
    tri = np.full(len(o), -1, dtype=np.int64)
    best = np.full(len(o), np.inf)
    if len(np.asarray(tris).reshape(-1, 9)) == 0:
        return tri, best
    for sl, t in intersect_rays_triangles(tris, origins, dirs):
        k = np.argmin(t, axis=1)
        tk = t[np.arange(len(k)), k]
        tri[sl] = np.where(np.isfinite(tk), k, -1)
        best[sl] = tk
    return tri, best


def brute_any_hit(tris, origins, dirs, tmax):
    """Does each ray hit any triangle with ``0 < t <= tmax``? bool (m,).

    The interval is closed at tmax, the device's (``rf_triangle``: ``t <= tmax``).
    """
    o, _ = _as_rays(origins, dirs)
    tmax = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (len(o),))
    out = np.zeros(len(o), dtype=bool)
    if len(np.asarray(tris).reshape(-1, 9)) == 0:
        return out
    for sl, t in intersect_rays_triangles(tris, origins, dirs):
        out[sl] = (np.isfinite(t) & (t <= tmax[sl, None])).any(axis=1)  # a miss is t = inf
    return out


# ---------------------------------------------------------------------- traversal


def _slab_py(lo, hi, o, d, inv, tmax):
    """Scalar slab test with slack; a zero direction component tests containment."""
    tnear, tfar = -np.inf, np.inf
    for a in range(3):
        if d[a] == 0.0:
            if o[a] < lo[a] or o[a] > hi[a]:
                return False
            continue
        t1 = (lo[a] - o[a]) * inv[a]
        t2 = (hi[a] - o[a]) * inv[a]
        if t1 > t2:
            t1, t2 = t2, t1
        tnear = max(tnear, t1)
        tfar = min(tfar, t2)
    tnear -= BOX_SLACK * abs(tnear)
    tfar += BOX_SLACK * abs(tfar)
    return tnear <= tfar and tfar >= 0.0 and tnear <= tmax


def _traverse_one(count, lo, hi, v0, e1, e2, o, d):
    """The seed's walk for one ray over the flat array: (leaf-order tri, t)."""
    with np.errstate(divide="ignore"):
        inv = tuple(1.0 / x if x != 0.0 else np.inf for x in d)
    i, tri, n_nodes = 0, 0, len(count)
    best_t, best = np.inf, -1
    while i < n_nodes:
        if _slab_py(lo[i], hi[i], o, d, inv, best_t):
            if count[i] == 1:
                t = float(_moller_trumbore(o, d, v0[tri], e1[tri], e2[tri]))
                if t < best_t:
                    best_t, best = t, tri
                tri += 1
            i += 1  # descend: the first child follows its parent
        else:
            skip = count[i]
            i += skip  # skip the whole subtree ...
            tri += (skip + 1) // 2  # ... and the triangles its leaves hold
    return best, best_t


def traverse_flat(nodes, tris_sorted, origins, dirs):
    """Closest hit by walking the flat BVH in plain Python (the seed's skip rule).

    ``tris_sorted`` are the triangles in leaf order (``triangles[bvh.tri_order]``).
    Returns the leaf-order triangle index (-1 = miss) and t: scalars for one ray
    (``origins`` of shape (3,)), arrays for (m, 3). Slow: for small scenes or few rays.
    """
    single = np.ndim(origins) == 1
    o, d = _as_rays(origins, dirs)
    count = [int(c) for c in nodes["node_count"]]
    lo = nodes["bmin"].astype(np.float64).tolist()
    hi = nodes["bmax"].astype(np.float64).tolist()
    v0, e1, e2 = _edges(tris_sorted)
    tri = np.full(len(o), -1, dtype=np.int64)
    best = np.full(len(o), np.inf)
    for r in range(len(o)):
        tri[r], best[r] = _traverse_one(count, lo, hi, v0, e1, e2, o[r], d[r])
    if single:
        return int(tri[0]), float(best[0])
    return tri, best


def _slab_batch(lo, hi, o, d, tmax):
    """Vectorised :func:`_slab_py` for one node per ray."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    zero = d == 0.0
    inside = (o >= lo) & (o <= hi)
    tlo = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    thi = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    tnear = tlo.max(axis=1)
    tfar = thi.min(axis=1)
    with np.errstate(invalid="ignore"):
        tnear = tnear - BOX_SLACK * np.abs(tnear)
        tfar = tfar + BOX_SLACK * np.abs(tfar)
    return (tnear <= tfar) & (tfar >= 0.0) & (tnear <= tmax)


def traverse_flat_batch(nodes, tris_sorted, origins, dirs, counts=False):
    """:func:`traverse_flat` for many rays at once: every ray steps in lock step.

    The same walk and skip rule, one node per ray per step, so the result equals
    :func:`traverse_flat` ray for ray; the loop runs once per step of the longest walk.
    With ``counts=True`` it also returns, per ray, the box tests and the triangle
    tests the walk made: the traversal work a tree costs (used by the benchmark).
    """
    o, d = _as_rays(origins, dirs)
    count = nodes["node_count"].astype(np.int64)
    lo = nodes["bmin"].astype(np.float64)
    hi = nodes["bmax"].astype(np.float64)
    v0, e1, e2 = _edges(tris_sorted)
    m = len(o)
    i = np.zeros(m, dtype=np.int64)
    tri = np.zeros(m, dtype=np.int64)
    best = np.full(m, -1, dtype=np.int64)
    best_t = np.full(m, np.inf)
    box_tests = np.zeros(m, dtype=np.int64)
    tri_tests = np.zeros(m, dtype=np.int64)
    live = np.arange(m)
    while live.size:
        node = i[live]
        hit = _slab_batch(lo[node], hi[node], o[live], d[live], best_t[live])
        leaf = hit & (count[node] == 1)
        box_tests[live] += 1
        if leaf.any():
            r = live[leaf]
            tri_tests[r] += 1
            k = tri[r]
            t = _moller_trumbore(o[r], d[r], v0[k], e1[k], e2[k])
            closer = t < best_t[r]
            best_t[r[closer]] = t[closer]
            best[r[closer]] = k[closer]
        skip = np.where(hit, 1, count[node])
        i[live] = node + skip
        tri[live] += np.where(hit, leaf.astype(np.int64), (skip + 1) // 2)
        live = live[i[live] < len(count)]
    if counts:
        return best, best_t, box_tests, tri_tests
    return best, best_t


# ----------------------------------------------------------------------- builders


def _best(costs, dists, axes, positions):
    """Index of the lexicographically smallest (cost, dist, axis, position)."""
    return np.lexsort((positions, axes, dists, costs))[0]


def _sorted_orders(members, cents):
    """members sorted by centroid on each axis, ties by triangle index."""
    return [members[np.lexsort((members, cents[members, a]))] for a in range(3)]


def _split_sweep(members, lo, hi, cents, bins):
    """Full-sweep SAH: every split of the centroid-sorted order on every axis."""
    orders = _sorted_orders(members, cents)
    ext = [cents[o[-1], a] - cents[o[0], a] for a, o in enumerate(orders)]
    m = len(members)
    if ext[0] == 0.0 and ext[1] == 0.0 and ext[2] == 0.0:
        return orders[0][: m // 2], orders[0][m // 2 :], 0
    k = np.arange(1, m)
    cands = []
    for a, o in enumerate(orders):
        pl = np.minimum.accumulate(lo[o], axis=0)
        ph = np.maximum.accumulate(hi[o], axis=0)
        sl = np.minimum.accumulate(lo[o][::-1], axis=0)[::-1]
        sh = np.maximum.accumulate(hi[o][::-1], axis=0)[::-1]
        cost = surface_area(pl[:-1], ph[:-1]) * k + surface_area(sl[1:], sh[1:]) * (m - k)
        cands.append((cost, np.abs(2 * k - m), np.full(m - 1, a), k))
    cost, dist, axis, pos = (np.concatenate(c) for c in zip(*cands))
    b = _best(cost, dist, axis, pos)
    a, nl = int(axis[b]), int(pos[b])
    return orders[a][:nl], orders[a][nl:], a


def _split_median(members, lo, hi, cents, bins):
    """Object median on the longest centroid axis (first axis on ties)."""
    orders = _sorted_orders(members, cents)
    ext = np.array([cents[o[-1], a] - cents[o[0], a] for a, o in enumerate(orders)])
    a = int(np.argmax(ext))
    m = len(members)
    return orders[a][: m // 2], orders[a][m // 2 :], a


def _split_binned(members, lo, hi, cents, bins):
    """Binned SAH (Wald 2007): ``bins`` equal centroid bins per axis, planes between."""
    c = cents[members]
    cmin, cmax = c.min(axis=0), c.max(axis=0)
    m = len(members)
    cands, bin_of = [], {}
    for a in range(3):
        ext = cmax[a] - cmin[a]
        if not ext > 0.0:
            continue
        scale = bins / ext
        b = np.minimum(((c[:, a] - cmin[a]) * scale).astype(np.int64), bins - 1)
        bin_of[a] = b
        blo = np.full((bins, 3), np.inf, dtype=np.float32)
        bhi = np.full((bins, 3), -np.inf, dtype=np.float32)
        np.minimum.at(blo, b, lo[members])
        np.maximum.at(bhi, b, hi[members])
        counts = np.bincount(b, minlength=bins)
        with np.errstate(invalid="ignore", over="ignore"):
            al = surface_area(np.minimum.accumulate(blo)[:-1], np.maximum.accumulate(bhi)[:-1])
            ar = surface_area(np.minimum.accumulate(blo[::-1])[::-1][1:],
                              np.maximum.accumulate(bhi[::-1])[::-1][1:])
        nl = np.cumsum(counts)[:-1]
        p = np.arange(1, bins)
        ok = (nl > 0) & (nl < m)
        with np.errstate(invalid="ignore"):
            cost = al * nl + ar * (m - nl)
        cands.append((cost[ok], np.abs(2 * nl - m)[ok], np.full(ok.sum(), a), p[ok]))
    cands = [c for c in cands if len(c[0])]
    if not cands:
        return members[: m // 2], members[m // 2 :], 0
    cost, dist, axis, pos = (np.concatenate(x) for x in zip(*cands))
    best = _best(cost, dist, axis, pos)
    a, plane = int(axis[best]), int(pos[best])
    left = bin_of[a] < plane
    return members[left], members[~left], a


REFERENCE_SPLITS = {"sweep": _split_sweep, "binned": _split_binned, "median": _split_median}


def reference_build(triangles, builder="sweep", bins=32):
    """Build a flat BVH in float64 numpy: ``(nodes, tri_order)``, same layout as build_bvh.

    For small inputs (it sorts per node): the ground truth the fast builders are
    checked against.
    """
    lo, hi = triangle_boxes(triangles)
    cents = box_centroids(lo, hi)
    split = REFERENCE_SPLITS[builder]
    n = len(lo)
    nodes = empty_nodes(n)
    tri_order = np.empty(n, dtype=np.int32)
    stack = [(np.arange(n, dtype=np.int64), 0, 0)] if n else []
    while stack:
        members, s, ni = stack.pop()
        node = nodes[ni]
        node["bmin"] = lo[members].min(axis=0)
        node["bmax"] = hi[members].max(axis=0)
        node["node_count"] = 2 * len(members) - 1
        if len(members) == 1:
            node["extra"] = s
            tri_order[s] = members[0]
            continue
        left, right, axis = split(members, lo, hi, cents, bins)
        node["extra"] = axis
        stack.append((right, s + len(left), ni + 2 * len(left)))
        stack.append((left, s, ni + 1))
    return nodes, tri_order
