"""Is this flat BVH structurally sound? The one check before a tree is trusted.

A cache entry's digest says its bytes are the bytes that were written; it says
nothing about whether the writer wrote a sound tree (a bug, or anyone with write
access to Redis or the cache directory). The traversals index memory with the
tree's own numbers (``node_count`` skips, child indices, the leaf index in
``extra``, the leaf counter ``(node_count + 1) / 2``) and size traversal B's stack
from the tree's depth, so a wrong number reads out of bounds or overflows the
stack. :func:`check_bvh` proves every fact the layout
(:mod:`rayfarm.bvh_cache.layout`) and the kernels rely on, as these rules, checked
in this order (:data:`RULES` names them):

``sizes``
    ``2n - 1`` nodes of ``NODE_DTYPE`` and ``n >= 1`` entries in ``tri_order``.
``count``
    Every ``node_count`` is odd and in ``[1, N - i]``: the subtree fits in the array.
``root``
    The root's ``node_count`` is ``N``.
``right``, ``balance``
    For each inner node ``i``, ``left = i + 1`` and ``right = i + 1 + node_count[left]``
    lie in the array and ``node_count[i] == 1 + node_count[left] + node_count[right]``.
    By induction on ``node_count`` each subtree is then exactly
    ``[i, i + node_count[i])`` with ``(node_count + 1) / 2`` leaves: traversal A's skip
    and leaf counter and traversal B's child indices stay inside the arrays and agree.
``depth``
    At most :data:`MAX_DEPTH` levels (traversal B's stack is sized from the depth).
``axis``, ``leaf_index``
    Inner nodes' ``extra`` (the split axis) is 0, 1 or 2; the j-th leaf in array
    (depth-first) order has ``extra == j``: the leaf index traversal A counts and
    traversal B reads, and what every builder writes.
``box``, ``root_finite``, ``contain``
    ``bmin <= bmax`` everywhere (false for NaN), the root's box is finite, and each
    inner box contains both children's (so every box is finite).
``order``
    ``tri_order`` is a permutation of ``0 .. n-1``.
``leaf_triangle``
    Only when the triangles are given (float32, input order, what the tree was
    built on): each leaf's box contains its triangle ``triangles[tri_order[j]]``.
    With ``contain``, every box on the way down contains it, so no hit is culled.

A tree that passes cannot make a kernel read outside its buffers, and (with the
triangles checked) no box on the way to a triangle misses it, so every hit is
found. It may still be another sound tree than the builder's (a slower one): the
integrity hash is no defence against someone who may write the cache
(docs/farm.md, "Trust boundary").

Two implementations, side by side: :func:`check_bvh_reference` states the rules
in numpy and names the first failing node; ``validate.cl`` checks the same rules
on the build device (PoCL's CPU device), one sequential scan per block of nodes
plus two short kernels for the leaf order and the leaf triangles, about ten times
faster. :func:`check_bvh` uses the kernels for trees of :data:`DEVICE_MIN_NODES`
nodes or more (numpy if OpenCL is unavailable) and, when they find a problem,
runs the reference for the message. Either raises :class:`BVHStructureError`, a
:class:`~rayfarm.errors.CacheIntegrityError`.
"""

import ctypes
import dataclasses
import logging
import pathlib
import threading

import numpy as np

from rayfarm.bvh_cache.layout import NODE_DTYPE, opencl_defines
from rayfarm.errors import CacheIntegrityError, DeviceError

log = logging.getLogger(__name__)

RULES = ("sizes", "count", "root", "right", "balance", "depth", "axis", "leaf_index", "box", "root_finite",
         "contain", "order", "leaf_triangle")
# Far deeper than the builders' trees (a million random triangles: 24 levels;
# coincident triangles are split by index, never chained), shallow enough that
# traversal B's per-work-item stacks (8 bytes per entry, bucketed to a power of two:
# 2048 entries, 16 KiB) fit any device's private memory.
MAX_DEPTH = 1024
# Below this many nodes numpy is about as fast as the kernels (measured: 2.4k
# triangles) and a small entry costs no OpenCL compile (~0.5 s once per process).
DEVICE_MIN_NODES = 1 << 13
_SOURCE = pathlib.Path(__file__).with_name("validate.cl")
# The kernels' rule slots: "links" is right and balance together (the scan cannot
# tell them apart; the reference, run on any failure, names which).
_DEVICE_RULES = ("count", "root", "links", "depth", "axis", "leaf_index", "box", "contain", "order", "leaf_triangle")
_SCAN_BLOCKS = 256  # work-items of rf_scan_blocks
_launch_lock = threading.Lock()  # the kernels hold their arguments
_kernels = {}
_no_device = []  # the DeviceError that sent every check to numpy, once logged


class BVHStructureError(CacheIntegrityError):
    """A BVH whose bytes are intact but whose tree is not sound: discard it and rebuild.

    ``rule`` is one of :data:`RULES`; ``node`` the first node index breaking it, or
    None for whole-array rules.
    """

    def __init__(self, what: str, rule: str, problem: str, node=None):
        self.rule = rule
        self.node = None if node is None else int(node)
        where = "" if node is None else f" at node {int(node)}"
        super().__init__(f"{what}: unsound tree{where}: {problem}; rebuild it")


def check_bvh(nodes, tri_order, n_triangles: int, triangles=None, what: str = "BVH") -> int:
    """The tree's depth; :class:`BVHStructureError` unless ``nodes``/``tri_order`` are a sound flat BVH.

    ``nodes`` is the ``NODE_DTYPE`` array, ``tri_order`` the leaf order, ``n_triangles``
    the mesh's triangle count; ``triangles`` (optional, ``(n, 3, 3)``, the input order)
    adds the ``leaf_triangle`` rule. ``what`` starts the message (e.g. the cache key).

    Speed on the 2-core dev container (PoCL, best of 11), against the sha256 digest
    entries carried before blob format RFBLOB2: Conference (331k triangles, a 22.5 MB
    entry) 8 ms for the nodes, 10.5 ms with the triangles, sha256 11 ms; a million
    random triangles (68 MB) 20 and 36 ms, sha256 31 ms (random triangles make the
    leaf check a random gather). The XXH3-128 digest that replaced sha256 takes 1-2 ms
    on Conference's entry, so this check is now most of a disk hit. The numpy
    reference is 10-20 times slower.
    """
    _check_sizes(nodes, tri_order, n_triangles, what)
    if len(nodes) >= DEVICE_MIN_NODES and not _no_device:
        try:
            failed, depth = device_failures(nodes, tri_order, n_triangles, triangles)
        except DeviceError as exc:
            _no_device.append(exc)
            log.warning("BVH check: the OpenCL check cannot run (%s); checking in numpy from now on", exc)
        else:
            if not failed:
                return depth
            check_bvh_reference(nodes, tri_order, n_triangles, triangles, what)  # names the node
            raise BVHStructureError(what, failed[0], f"the device check failed rule {failed[0]!r}")
    return check_bvh_reference(nodes, tri_order, n_triangles, triangles, what)


@dataclasses.dataclass(frozen=True, eq=False)
class CheckedTree:
    """A record that :func:`check_bvh` passed on these very arrays, made read-only for it.

    A cache hit is checked when it is read (with its triangles); the upload then needs
    the same proof again, nodes only. The record lets it skip that second pass (1-4 ms
    a hit on Sibenik and Conference) without trusting anything in the data: it covers
    only the array objects it was made for, which nothing can write through any more.
    """

    nodes: np.ndarray
    tri_order: np.ndarray
    n_triangles: int
    depth: int
    with_triangles: bool = False  # the leaf_triangle rule was checked too (what a seal needs)

    def depth_of(self, nodes, tri_order, n_triangles: int):
        """The checked depth if ``nodes`` and ``tri_order`` are the arrays this record
        is for, still read-only, and the mesh size is the same; else None."""
        same = nodes is self.nodes and tri_order is self.tri_order and n_triangles == self.n_triangles
        return self.depth if same and not (nodes.flags.writeable or tri_order.flags.writeable) else None


def check_and_record(nodes, tri_order, n_triangles: int, triangles=None, what: str = "BVH") -> CheckedTree:
    """:func:`check_bvh`, then a :class:`CheckedTree` for the arrays, which are made
    read-only (they must be numpy arrays: a record of a copy would prove nothing)."""
    depth = check_bvh(nodes, tri_order, n_triangles, triangles, what)
    return _record(nodes, tri_order, n_triangles, depth, triangles is not None)


def record_sealed(nodes, tri_order, n_triangles: int, depth: int, what: str = "BVH") -> CheckedTree:
    """The :class:`CheckedTree` of a disk entry whose seal vouches that :func:`check_bvh`
    with its triangles passed on these bytes before (:mod:`rayfarm.bvh_cache.seal`): only
    the sizes and the depth's bound are checked again."""
    _check_sizes(nodes, tri_order, n_triangles, what)
    if not 0 <= depth <= MAX_DEPTH:
        _fail(what, "depth", f"the sealed depth {depth} is outside 0..{MAX_DEPTH}")
    return _record(nodes, tri_order, n_triangles, depth, True)


def _record(nodes, tri_order, n_triangles: int, depth: int, with_triangles: bool) -> CheckedTree:
    for array in (nodes, tri_order):
        array.flags.writeable = False
    return CheckedTree(nodes, tri_order, int(n_triangles), int(depth), with_triangles)


def checked_depth(bvh, n_triangles: int, what: str = "BVH") -> int:
    """The depth of ``bvh`` (a FlatBVH) once it is known sound: from its
    :class:`CheckedTree` record when that covers its arrays, else by :func:`check_bvh`
    (nodes only)."""
    record = getattr(bvh, "checked", None)
    depth = None if record is None else record.depth_of(bvh.nodes, bvh.tri_order, n_triangles)
    if depth is not None:
        return depth
    return check_bvh(np.ascontiguousarray(bvh.nodes), np.asarray(bvh.tri_order), n_triangles, what=what)


# ------------------------------------------------------------------ numpy reference


def check_bvh_reference(nodes, tri_order, n_triangles: int, triangles=None, what: str = "BVH") -> int:
    """:func:`check_bvh` in numpy: the rules in order, naming the first failing node."""
    n = _check_sizes(nodes, tri_order, n_triangles, what)
    words = np.ascontiguousarray(nodes).view(np.uint32).reshape(-1, 8)
    count = words[:, 3].copy()
    inner_at = _check_counts(count, what)
    depth = _check_depth(count, inner_at, what)
    leaf_at = _check_extra(words[:, 7], count, inner_at, n, what)
    boxes = words.view(np.float32)
    _check_boxes(boxes, count, inner_at, what)
    order = _check_tri_order(tri_order, n, what)
    if triangles is not None:
        _check_leaf_triangles(boxes, leaf_at, order, triangles, n, what)
    return depth


def _fail(what: str, rule: str, problem: str, bad=None):
    """Raise for ``rule``; ``bad`` is a bool array (its first True is the node) or an index."""
    node = None
    if bad is not None:
        node = int(np.argmax(bad)) if isinstance(bad, np.ndarray) else int(bad)
    raise BVHStructureError(what, rule, problem, node)


def _check_sizes(nodes, tri_order, n_triangles: int, what: str) -> int:
    """dtype, shapes and ``2n - 1`` nodes; returns n."""
    n = int(n_triangles)
    if not isinstance(nodes, np.ndarray) or nodes.dtype != NODE_DTYPE or nodes.ndim != 1:
        _fail(what, "sizes", f"nodes must be a 1-D NODE_DTYPE array, not {getattr(nodes, 'dtype', type(nodes))}")
    order = np.asarray(tri_order)
    if order.ndim != 1 or order.dtype.kind not in "iu":
        _fail(what, "sizes", f"tri_order must be a 1-D integer array, not {order.dtype} {order.shape}")
    if n < 1:
        _fail(what, "sizes", f"a tree needs at least one triangle, got {n}")
    if len(nodes) != 2 * n - 1:
        _fail(what, "sizes", f"{len(nodes)} nodes for {n} triangles (expected 2n - 1 = {2 * n - 1})")
    if len(order) != n:
        _fail(what, "sizes", f"tri_order has {len(order)} entries for {n} triangles")
    return n


def _check_counts(count: np.ndarray, what: str) -> np.ndarray:
    """Rules count, root, right, balance; returns the inner nodes' indices."""
    total = len(count)
    remaining = np.arange(total, 0, -1, dtype=np.uint32)  # N - i
    bad = ((count - np.uint32(1)) >= remaining) | ((count & np.uint32(1)) == 0)  # 0 wraps round: caught
    if bad.any():
        _fail(what, "count", "node_count is 0, even, or runs past the end of the array", bad)
    if int(count[0]) != total:
        _fail(what, "root", f"the root's node_count {int(count[0])} does not cover the {total} nodes", 0)
    inner_at = np.flatnonzero(count > 1)
    left_count = count[inner_at + 1]  # in the array: count[i] >= 3 and fits
    right = inner_at + 1 + left_count
    past_end = right >= total
    if past_end.any():
        _fail(what, "right", "the right child i + 1 + node_count[i + 1] is past the end", inner_at[np.argmax(past_end)])
    unbalanced = count[inner_at] != np.uint32(1) + left_count + count[right]
    if unbalanced.any():
        _fail(what, "balance", "node_count != 1 + node_count[left] + node_count[right]",
              inner_at[np.argmax(unbalanced)])
    return inner_at


def node_depth_deltas(count: np.ndarray, inner_at: np.ndarray) -> np.ndarray:
    """+1 at i + 1 and -1 at i + count[i] per inner node i: the prefix sums are the depths.

    In depth-first order node j's ancestors are the inner i with i < j < i + count[i].
    """
    total = len(count)
    delta = np.zeros(total + 1, dtype=np.int32)
    delta[inner_at + 1] = 1  # distinct starts
    delta -= np.bincount(inner_at + count[inner_at], minlength=total + 1).astype(np.int32)
    return delta


def _check_depth(count: np.ndarray, inner_at: np.ndarray, what: str) -> int:
    """Rule depth: no node has more than MAX_DEPTH ancestors; returns the deepest's."""
    depth = np.cumsum(node_depth_deltas(count, inner_at)[: len(count)], dtype=np.int32)
    too_deep = depth > MAX_DEPTH
    if too_deep.any():
        _fail(what, "depth", f"deeper than {MAX_DEPTH} levels (traversal B's stack is sized from the depth)", too_deep)
    return int(depth.max())


def _check_extra(extra: np.ndarray, count: np.ndarray, inner_at: np.ndarray, n: int, what: str) -> np.ndarray:
    """Rules axis and leaf_index; returns the leaves' node indices in leaf order."""
    bad_axis = extra[inner_at] > 2
    if bad_axis.any():
        _fail(what, "axis", "an inner node's extra (split axis) is not 0, 1 or 2", inner_at[np.argmax(bad_axis)])
    leaf_at = np.flatnonzero(count == 1)
    wrong = extra[leaf_at] != np.arange(n, dtype=np.uint32)
    if wrong.any():
        j = int(np.argmax(wrong))
        _fail(what, "leaf_index", f"leaf {j}'s extra is {int(extra[leaf_at[j]])}, not its leaf index {j}", leaf_at[j])
    return leaf_at


def _check_boxes(boxes: np.ndarray, count: np.ndarray, inner_at: np.ndarray, what: str) -> None:
    """Rules box, root_finite and contain."""
    lo, hi = boxes[:, 0:3], boxes[:, 4:7]
    inverted = ~(lo <= hi).all(axis=1)
    if inverted.any():
        _fail(what, "box", "the box has bmin > bmax or a NaN", inverted)
    if not np.isfinite(boxes[0, [0, 1, 2, 4, 5, 6]]).all():
        _fail(what, "root_finite", "the root box is not finite", 0)
    parent_lo, parent_hi = lo[inner_at], hi[inner_at]
    for child in (inner_at + 1, inner_at + 1 + count[inner_at + 1]):
        outside = ~((parent_lo <= lo[child]).all(axis=1) & (hi[child] <= parent_hi).all(axis=1))
        if outside.any():
            k = int(np.argmax(outside))
            _fail(what, "contain", f"child {int(child[k])}'s box is outside its parent's", inner_at[k])


def _check_tri_order(tri_order, n: int, what: str) -> np.ndarray:
    """Rule order: tri_order is a permutation of 0..n-1; returns it as int64."""
    order = np.asarray(tri_order).astype(np.int64, copy=False)
    out = (order < 0) | (order >= n)
    if out.any():
        j = int(np.argmax(out))
        _fail(what, "order", f"tri_order[{j}] = {int(order[j])} is outside 0..{n - 1}")
    seen = np.zeros(n, dtype=bool)
    seen[order] = True
    if not seen.all():
        _fail(what, "order", f"tri_order is not a permutation (triangle {int(np.argmin(seen))} is in no leaf)")
    return order


def _check_leaf_triangles(boxes, leaf_at, order, triangles, n: int, what: str) -> None:
    """Rule leaf_triangle: each leaf's box contains the three vertices of its triangle."""
    tris = _triangles(triangles, n, what)
    leaf = boxes[leaf_at]
    lo, hi = leaf[:, None, 0:3], leaf[:, None, 4:7]
    verts = tris[order]
    outside = ~((lo <= verts) & (verts <= hi)).all(axis=(1, 2))
    if outside.any():
        j = int(np.argmax(outside))
        _fail(what, "leaf_triangle", f"leaf {j}'s box does not contain its triangle {int(order[j])}", leaf_at[j])


def _triangles(triangles, n: int, what: str) -> np.ndarray:
    """The triangles as contiguous float32 (n, 3, 3)."""
    tris = np.ascontiguousarray(np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3))
    if len(tris) != n:
        _fail(what, "sizes", f"{len(tris)} triangles given for a tree of {n} leaves")
    return tris


# ---------------------------------------------------------------------- OpenCL


def _program():
    """(queue, kernels by name) for validate.cl on the build device, built once per process."""
    from rayfarm.bvh_cache.builders import _build_device
    from rayfarm.kernels.device import build_program, get_queue

    device = _build_device()
    if device.int_ptr not in _kernels:
        import pyopencl as cl

        rules = "".join(f"#define RF_RULE_{name.upper()} {i}\n" for i, name in enumerate(_DEVICE_RULES))
        rules += f"#define RF_MAX_DEPTH {MAX_DEPTH}\n"
        program = build_program(device, opencl_defines() + rules + _SOURCE.read_text())
        names = ("rf_scan_blocks", "rf_order_scatter", "rf_order_check", "rf_check_triangles")
        kernels = {name: cl.Kernel(program, name) for name in names}
        align = max(device.mem_base_addr_align // 8, 16)  # bits -> bytes
        _kernels[device.int_ptr] = (get_queue(device), kernels, align, program)
    return _kernels[device.int_ptr][:3]


def device_failures(nodes, tri_order, n_triangles: int, triangles=None):
    """``(rules broken, depth)`` as ``validate.cl`` finds them: rule names in :data:`RULES`
    order, [] exactly when the tree is sound, and the tree's depth (when sound).

    On an unsound tree the names are the rules broken at the first broken node of
    each block, not necessarily the reference's first rule (:func:`check_bvh` asks the
    reference for the message); right and balance are both reported as balance.

    The sizes must be right already (:func:`check_bvh` checks them first). Raises
    :class:`~rayfarm.errors.DeviceError` when there is no OpenCL device.
    """
    try:
        import pyopencl as cl
    except ImportError as exc:
        raise DeviceError(f"pyopencl is not importable: {exc}") from exc
    n = int(n_triangles)
    nodes = np.ascontiguousarray(nodes)
    order = _as_int32_order(tri_order, n)
    if order is None:
        return ["order"], 0
    tris = None if triangles is None else _triangles(triangles, n, "BVH")
    with _launch_lock:
        try:
            queue, kernels, align = _program()
            fail, depth = _launch(cl, queue, kernels, align, nodes, order, tris, n)
        except cl.Error as exc:
            raise DeviceError(f"BVH check kernel failed: {exc}") from exc
    failed = {("balance" if rule == "links" else rule) for i, rule in enumerate(_DEVICE_RULES) if fail[i]}
    if not (np.isfinite(nodes[0]["bmin"]).all() and np.isfinite(nodes[0]["bmax"]).all()):
        failed.add("root_finite")
    return [rule for rule in RULES if rule in failed], depth


def _as_int32_order(tri_order, n: int):
    """tri_order as contiguous int32 (no copy when it is), or None if it cannot be a permutation."""
    order = np.asarray(tri_order)
    if order.dtype == np.int32:
        return np.ascontiguousarray(order)
    if int(order.min()) < 0 or int(order.max()) >= n:
        return None
    return order.astype(np.int32)


def _host_view(array: np.ndarray, align: int):
    """``(buffer, array, offset)``: host memory from the ``align``-byte aligned address at
    or before ``array`` to its end, the array (kept alive with it), and the array's
    offset in the buffer in elements.

    PoCL uses a ``USE_HOST_PTR`` buffer in place and assumes it has the device's base
    alignment (an unaligned one crashed its vector loads). Aligning the start down
    stays inside the array's first page, so it is mapped memory. An array not aligned
    to its own element size (or an alignment above a page) is copied to an aligned one.
    """
    if array.ctypes.data % array.itemsize or align > 4096:
        raw = np.empty(array.nbytes + align, np.uint8)
        skip = -raw.ctypes.data % align
        aligned = raw[skip : skip + array.nbytes].view(array.dtype)
        aligned[...] = array
        return aligned, aligned, 0
    addr = array.ctypes.data
    start = addr - addr % align
    view = (ctypes.c_char * (addr - start + array.nbytes)).from_address(start)
    return view, array, (addr - start) // array.itemsize


def _launch(cl, queue, kernels, align: int, nodes, order, tris, n: int):
    """Run the kernels; returns (per-rule fail flags, the deepest node's depth)."""
    ctx, mf, total = queue.context, cl.mem_flags, len(nodes)
    use = mf.READ_ONLY | mf.USE_HOST_PTR  # the host arrays in place: no copy on a CPU device
    views = [_host_view(a, align) for a in (nodes.view(np.uint32).reshape(-1), order)]
    if tris is not None:
        views.append(_host_view(tris.reshape(-1), align))
    bufs = [cl.Buffer(ctx, use, hostbuf=view) for view, _, _ in views]
    offs = [np.uint32(off) for _, _, off in views]
    slot = cl.Buffer(ctx, mf.READ_WRITE, 4 * n)
    leaf_node = cl.Buffer(ctx, mf.READ_WRITE, 4 * n) if tris is not None else slot
    fail_buf = cl.Buffer(ctx, mf.READ_WRITE, 4 * len(_DEVICE_RULES))
    depth_buf = cl.Buffer(ctx, mf.WRITE_ONLY, 4 * _SCAN_BLOCKS)
    u32 = np.uint32
    cl.enqueue_fill_buffer(queue, fail_buf, np.zeros(1, np.uint32), 0, 4 * len(_DEVICE_RULES))
    if tris is not None:
        cl.enqueue_fill_buffer(queue, leaf_node, np.full(1, 0xFFFFFFFF, np.uint32), 0, 4 * n)
    kernels["rf_scan_blocks"](queue, (_SCAN_BLOCKS,), (1,), bufs[0], offs[0], u32(total), u32(n),
                              u32(-(-total // _SCAN_BLOCKS)), u32(tris is not None), leaf_node, depth_buf, fail_buf)
    kernels["rf_order_scatter"](queue, (n,), None, bufs[1], offs[1], u32(n), slot, fail_buf)
    if tris is None:
        kernels["rf_order_check"](queue, (n,), None, bufs[1], offs[1], u32(n), slot, fail_buf)
    else:
        kernels["rf_check_triangles"](queue, (n,), None, bufs[0], offs[0], u32(total), u32(n), leaf_node, slot,
                                      bufs[1], offs[1], bufs[2], offs[2], fail_buf)
    fail = np.empty(len(_DEVICE_RULES), np.uint32)
    depths = np.empty(_SCAN_BLOCKS, np.int32)
    cl.enqueue_copy(queue, fail, fail_buf)
    cl.enqueue_copy(queue, depths, depth_buf)
    queue.finish()  # the views (and the arrays they point into) are alive until here
    return fail, int(depths.max())
