"""The BVH builders, by name: ``sweep``, ``binned`` and ``median``, all one triangle per leaf.

``build_bvh(triangles, builder="sweep", bins=32) -> FlatBVH`` builds the seed's flat
depth-first layout (see :mod:`rayfarm.bvh_cache.layout`).

Builders
--------
``sweep``
    The seed's SAH: at every node, every split position between the centroid-sorted
    triangles on each of the three axes is costed, ``area(L) * |L| + area(R) * |R|``,
    and the cheapest is taken. Parameters: none.
``binned``
    Binned SAH (Wald 2007): the centroid range of the node is cut into ``bins``
    equal bins per axis and only the ``bins - 1`` planes between them are costed.
    Parameters: ``bins`` (2..256, default 32).
``median``
    Object median on the longest axis of the centroid bounds: the baseline for the
    seed's "~1.5x speedup on Sibenik". Parameters: none.

All three run as compiled code (``build.cl``) on the OpenCL CPU device (PoCL).
The centroid is the centre of the triangle's box (:func:`sah.box_centroids`).
A node whose triangles all share one centroid cannot be separated by any split
plane; it is split in the middle of its index range, so 100,000 coincident
triangles give a balanced tree, not a chain.

How the build runs
------------------
With one triangle per leaf a range of n triangles is exactly a subtree of 2n - 1
nodes, so each child's node index follows from the partition alone. A wave of
tasks (disjoint ranges) runs as one kernel launch whose work-items take the tasks
one at a time, biggest first (:func:`_pull`); a task splits its range and builds
every child smaller than ``cutoff`` to the end, emitting bigger children as the
next wave. The first waves split the top of
the tree; once a wave's ranges share out evenly over the cores it builds them all
to the end (:func:`_wave_cutoff`). Ranges are disjoint, so the tree does not
depend on the order work-items run in, nor on the schedule.

``binned`` splits the top of the tree before the waves, in rounds: a range of
more than n / (TOP_SPLIT * cores) triangles (and at least TOP_MIN) is cut into
chunks and split by one work-item per chunk (binning, then the partition, in
``build.cl``'s top_* kernels), so that no core waits while one splits the root;
the ranges left are the first wave.

The kernels never reach a triangle through an index: each primitive is a 32-byte
reference (float32 box and input index, :data:`REF_DTYPE`, made on the device by
``make_refs``), and the reference arrays themselves are partitioned, so every pass
over a node streams memory in order; centroids are recomputed from the boxes
exactly as :func:`sah.box_centroids` computes them. ``sweep`` and ``median`` keep
three reference arrays, sorted once per axis by (centroid, index) with a radix sort
on the device (``sort_refs``: numpy's stable argsort order); a split stably
partitions the other two, so every range stays sorted on every axis (O(n) per
level). ``binned`` partitions one reference array in place, with the swap sequence
of the seed's kernel (it decides the leaf order and the middle split of coincident
centroids); the partition also yields each child's box and centroid bounds, so a
child needs no bounds pass, and it reads each reference's side from the bins the
node's binning kept for it (4 bytes a reference). Ranges of at most ``SMALL_RANGE`` triangles are built in
private memory, and a node of two triangles is written by its rule at once.

Node boxes are the exact float32 unions, folded in the order the seed's kernels
used (it decides which of -0.0 and 0.0 a tied corner gets), so trees are bit for
bit the seed's. ``reference.reference_build`` is the float64 numpy statement of the
same rules.
"""

import dataclasses
import pathlib
import threading
import time

import numpy as np

from rayfarm.bvh_cache.layout import NODE_DTYPE, opencl_defines
from rayfarm.bvh_cache.sah import sah_cost, tree_depth
from rayfarm.errors import DeviceError, SceneError

DEFAULT_BINS = 32
from rayfarm.limits import MAX_BINS, MIN_BINS  # noqa: E402  (one definition with the job spec)
# Explicit stack per work-item: the smaller child is always built first, so the
# stack holds at most log2(n) + 1 entries; 64 covers any n that fits in memory.
STACK_ENTRIES = 64
# Ranges at least this big (or n / WAVE_SPLIT, if larger) are run as their own
# task in the next wave instead of inside their parent's work-item.
MIN_CUTOFF = 2048
WAVE_SPLIT = 256
# A wave builds its ranges to the end once none has more than 1 / (balance * cores)
# of its triangles (:func:`_wave_cutoff`). binned's waves start from the ranges its
# top rounds leave (at most 1 / (TOP_SPLIT * cores) each) and split them once more
# in parallel, one range a work-item, for finer tasks in the last wave.
WAVE_BALANCE = 2
BINNED_WAVE_BALANCE = 4
# binned builds ranges of at most this many triangles to the end in private
# memory, walking centroid-sorted lists instead of filling 3 * bins bins per node
# (the same tree). Of 8..48, 12 and 16 ran the fewest instructions on Conference.
# At most 32: build.cl keeps the sides of a small split as a 32-bit mask by id.
SMALL_RANGE = 16
# binned splits the ranges too big for one core with many work-items each (the
# top_* kernels in build.cl): a range of more than n / (TOP_SPLIT * cores) and at
# least TOP_MIN triangles; what is left goes to the waves. A range is cut into
# chunks of at least TOP_CHUNK references, at most TOP_CHUNKS of them.
TOP_MIN = 16384
TOP_SPLIT = 2
TOP_CHUNK = 4096
TOP_CHUNKS = 64

# Work-items a core for a launch whose work-items take its tasks (or chunks) one at
# a time (:func:`_pull`).
PULL_ITEMS = 4

_SOURCE = pathlib.Path(__file__).with_name("build.cl")
# One build at a time per process: a build already uses every core, and the
# kernel objects (their arguments) are shared.
_build_lock = threading.Lock()
_kernels = {}


@dataclasses.dataclass
class FlatBVH:
    """A built BVH in the seed's flat layout.

    ``nodes``: NODE_DTYPE, depth first, 2n - 1 nodes. ``tri_order``: int32 (n,),
    leaf j holds input triangle ``tri_order[j]``.
    """

    nodes: np.ndarray
    tri_order: np.ndarray
    builder: str
    params: dict
    build_seconds: float
    # The validate.CheckedTree of a cache hit's check (its arrays made read-only): the
    # upload takes it instead of checking the same tree again. None for a fresh build. A
    # record covers only the arrays it was made for, so a copy with other arrays (e.g.
    # dataclasses.replace) is checked again.
    checked: object = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def triangle_count(self) -> int:
        """Triangles (= leaves) in the tree."""
        return len(self.tri_order)

    def sah_cost(self) -> float:
        """SAH cost, C_trav = C_isect = 1, normalised by the root's area."""
        return sah_cost(self.nodes)

    def depth(self) -> int:
        """Edges on the longest root-to-leaf path."""
        return tree_depth(self.nodes)

    def sorted_triangles(self, triangles) -> np.ndarray:
        """The input triangles in leaf order: what the traversal indexes."""
        return np.asarray(triangles)[self.tri_order]


# ------------------------------------------------------------------ validation


def _check_triangles(triangles) -> np.ndarray:
    """float32 (n, 3, 3), finite, non-empty; else a SceneError saying what is wrong."""
    tris = np.asarray(triangles)
    if tris.ndim != 3 or tris.shape[1:] != (3, 3):
        raise SceneError(f"BVH build needs an (n, 3, 3) triangle array, got shape {tris.shape}")
    if len(tris) == 0:
        raise SceneError("BVH build got 0 triangles: the mesh is empty")
    if len(tris) > np.iinfo(np.int32).max // 2:
        raise SceneError(f"{len(tris)} triangles is more than one flat BVH can index")
    tris = np.ascontiguousarray(tris, dtype=np.float32)
    bad = ~np.isfinite(tris).all(axis=(1, 2))
    if bad.any():
        raise SceneError(
            f"BVH build: {int(bad.sum())} triangle(s) have NaN/Inf vertices "
            f"(first is triangle {int(np.argmax(bad))})"
        )
    return tris


def _check_bins(bins) -> int:
    if not isinstance(bins, (int, np.integer)) or not MIN_BINS <= bins <= MAX_BINS:
        raise ValueError(f"bins must be an integer in {MIN_BINS}..{MAX_BINS}, got {bins!r}")
    return int(bins)


# ---------------------------------------------------------------------- OpenCL


def _build_device():
    """PoCL's CPU device (the build is CPU code), whatever RAYFARM_DEVICE names for rendering."""
    from rayfarm.kernels.device import default_device, list_devices

    return default_device(list_devices())


_programs = {}


def _program(bins: int):
    """The build program for this bins value: (device, program), built once per
    process (making the source and hashing it costs ~0.3 ms a build otherwise)."""
    if bins not in _programs:
        _programs[bins] = _make_program(bins)
    return _programs[bins]


def _make_program(bins: int):
    """Compile (or fetch from the device module's cache) the build program for ``bins``."""
    from rayfarm.kernels.device import build_program

    device = _build_device()
    if "cl_khr_fp64" not in device.extensions:
        raise DeviceError(f"BVH build needs double precision (cl_khr_fp64), which {device.name} lacks")
    source = (
        opencl_defines()
        + f"#define RF_BINS {bins}\n#define RF_STACK {STACK_ENTRIES}\n#define RF_SMALL {SMALL_RANGE}\n"
        + f"#define RF_TOP_CHUNKS {TOP_CHUNKS}\n#define RF_PART_BYTES {PART_BYTES}\n"
        + f"#define RF_BINS_BYTES {_bins_bytes(bins)}\n#define RF_SPLIT_BYTES {SPLIT_DTYPE.itemsize}\n"
        + f"#define RF_TOP_TASK_BYTES {4 * len(TOP_TASK_FIELDS)}\n"
        + f"#define RF_TOP_CHUNK_BYTES {4 * len(TOP_CHUNK_FIELDS)}\n"
        + _SOURCE.read_text()
    )
    # arg info: _kernel reads which arguments are scalars
    return device, build_program(device, source, options=("-cl-kernel-arg-info",))


def _kernel(program, name):
    """The kernel object for ``name``, made once per program, with its scalar
    arguments' types declared: pyopencl then packs a scalar in about a microsecond,
    where working out an untyped one's type took ~15 us (~0.5 ms a Sibenik build)."""
    import pyopencl as cl

    key = (id(program), name)
    if key not in _kernels:
        kernel = cl.Kernel(program, name)
        kernel.set_scalar_arg_dtypes([_arg_dtype(kernel, i) for i in range(kernel.num_args)])
        _kernels[key] = (program, kernel)  # keep program alive with it
    return _kernels[key][1]


def _arg_dtype(kernel, i: int):
    """None for a buffer argument, int32 for a scalar: every scalar of build.cl is an int."""
    import pyopencl as cl

    info = cl.kernel_arg_info
    if kernel.get_arg_info(i, info.ADDRESS_QUALIFIER) != cl.kernel_arg_address_qualifier.PRIVATE:
        return None
    type_name = kernel.get_arg_info(i, info.TYPE_NAME)
    if type_name != "int":
        raise DeviceError(f"build kernel {kernel.function_name} argument {i} is a {type_name}, not an int")
    return np.int32


def _pull(queue, kernel, count: int, *args):
    """Launch ``kernel`` over ``count`` tasks (or chunks) that its work-items take one
    at a time from a counter, the last two arguments: PULL_ITEMS work-items a core.

    One work-item a task would leave the balance to PoCL's pthread device, which
    deals work-groups to its threads in chunks of 1 + (groups left) / threads: with
    a wave's tasks biggest first, the first thread took the biggest half of them and
    more (5 of 8 equal ones), and the other core idled at the end.
    """
    import pyopencl as cl

    mf = cl.mem_flags
    counter = cl.Buffer(queue.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.zeros(1, dtype=np.int32))
    items = PULL_ITEMS * queue.device.max_compute_units
    return kernel(queue, (items,), (1,), *args, counter, int(count))


def _run_waves(queue, kernel, fixed_args, tasks, cutoff, balance=WAVE_BALANCE):
    """Launch waves of tasks, from ``tasks`` (int32 (k, 4): s, e, node, 0), until no
    range is left; returns the number of waves.

    ``fixed_args`` is (buffers before the task buffers, scalars after them); the
    first two scalars are n and the cutoff, which :func:`_wave_cutoff` may lower
    to 0 (build to the end) for a wave whose tasks already share out evenly.
    """
    import pyopencl as cl

    ctx = queue.context
    mf = cl.mem_flags
    cores = queue.device.max_compute_units
    waves = 0
    while len(tasks):
        waves += 1
        task_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=tasks)
        out, whole, count_buf, out_buf = _wave_output(queue, 2 * len(tasks))
        scalars = list(fixed_args[1])
        scalars[1] = _wave_cutoff(tasks, cutoff, cores, balance)
        _pull(queue, kernel, len(tasks), *fixed_args[0], task_buf, out_buf, count_buf, *scalars)
        cl.enqueue_copy(queue, out, whole)  # the count and the tasks in one read
        count, emitted = int(out[0]), out[-8 * len(tasks):].reshape(-1, 4)
        # order of the next wave is irrelevant to the result (disjoint ranges); sort
        # anyway so big tasks start first and the launch is reproducible
        tasks = _by_size(emitted[:count])
    return waves


def _wave_output(queue, rows: int):
    """Where a wave's kernel emits the next wave: (host array, its buffer, count
    buffer, task buffer). The last two are regions of the first, which starts
    zeroed: the count, then room for ``rows`` int4 tasks at the device's sub-buffer
    alignment. So one read brings both back and no command zeroes the count (each
    command costs ~30 us of PoCL's time between two waves)."""
    import pyopencl as cl

    skip = queue.device.mem_base_addr_align // 8  # bytes
    out = np.zeros(skip // 4 + 4 * rows, dtype=np.int32)
    whole = cl.Buffer(queue.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=out)
    return out, whole, whole.get_sub_region(0, 4), whole.get_sub_region(skip, 16 * rows)


def _wave_cutoff(tasks: np.ndarray, cutoff: int, cores: int, balance: int = WAVE_BALANCE) -> int:
    """The cutoff for one wave: 0 (build every task to the end) once the biggest task
    is at most 1 / (balance * cores) of the wave's triangles, since such a wave,
    biggest first, already keeps every core busy to the end; else ``cutoff``.

    Without it the last waves are a few big ranges that an unbalanced split left
    over (on Sibenik, waves of 2 and 1 tasks: one core idle for ~10% of the build).
    The tree does not depend on the schedule.
    """
    sizes = tasks[:, 1] - tasks[:, 0]
    return 0 if int(sizes.max()) * balance * cores <= int(sizes.sum()) else cutoff


def _cutoff(n: int) -> int:
    return max(MIN_CUTOFF, n // WAVE_SPLIT)


def _by_size(tasks: np.ndarray) -> np.ndarray:
    """Tasks biggest first (then by start): the order of a wave's work-items."""
    return tasks[np.lexsort((tasks[:, 0], tasks[:, 0] - tasks[:, 1]))]


# One primitive reference as the kernels read it (``ref_t`` in build.cl): the
# float32 box and the input index, 32 bytes, so that every pass streams in order.
REF_DTYPE = np.dtype([("lo", "<f4", 3), ("tri", "<i4"), ("hi", "<f4", 3), ("pad", "<i4")])
assert REF_DTYPE.itemsize == 32

# What the top_* kernels share (build.cl checks each size): a range's split as
# top_choose leaves it (``split_t``); a chunk's bounds (``part_t``, never read
# here); a range and a chunk as the host hands them over (``top_task_t``,
# ``top_chunk_t``).
SPLIT_DTYPE = np.dtype([("nl", "<i4"), ("axis", "<i4"), ("plane", "<i4"), ("pad", "<i4")])
PART_BYTES = 192
TOP_TASK_FIELDS = ("s", "e", "ni", "chunk_first", "chunk_count", "part_first", "part_count", "side")
TOP_CHUNK_FIELDS = ("c0", "c1", "task", "pad")


def _bins_bytes(bins: int) -> int:
    """sizeof(bins_t): a float8 box and an int count per bin and axis, 32-byte aligned."""
    return -(-3 * bins * (32 + 4) // 32) * 32


def _build_cl(tris: np.ndarray, builder: str, bins: int):
    """Run one builder's kernels over triangles: returns (nodes, tri_order, waves)."""
    return _build_cl_from(lambda ctx: _refs_from_triangles(ctx, tris), len(tris), builder, bins)


def _build_cl_boxes(lo: np.ndarray, hi: np.ndarray, builder: str, bins: int):
    """Run one builder's kernels over (n, 3) float32 boxes: (nodes, order, waves)."""
    return _build_cl_from(lambda ctx: _refs_from_boxes(ctx, lo, hi), len(lo), builder, bins)


def _refs_from_triangles(ctx, tris: np.ndarray):
    """The reference buffer, made on the device (``make_refs``) from the triangles in place.

    Returns once ``make_refs`` is enqueued, not run, so the host sets up the top
    rounds meanwhile (on Sibenik the device's gap before their first kernel fell from
    ~0.35 to ~0.07 ms). ``tris`` must stay alive and unchanged until the queue is
    finished: the build finishes it before it returns.
    """
    import pyopencl as cl

    queue, program, mf = ctx
    n = len(tris)
    from rayfarm.kernels.device import host_ptr_usable

    in_place = host_ptr_usable(queue.device, tris)  # a mesh decoded from a blob may be unaligned
    tri_buf = cl.Buffer(queue.context, mf.READ_ONLY | (mf.USE_HOST_PTR if in_place else mf.COPY_HOST_PTR), hostbuf=tris)
    refs = cl.Buffer(queue.context, mf.READ_WRITE, n * REF_DTYPE.itemsize)
    _kernel(program, "make_refs")(queue, (n,), None, tri_buf, refs)
    tri_buf.release()  # OpenCL keeps the buffer until make_refs has run
    return refs


def _refs_from_boxes(ctx, lo: np.ndarray, hi: np.ndarray):
    """The reference buffer, packed on the host from boxes (the top level: few of them)."""
    import pyopencl as cl

    queue, _, mf = ctx
    refs = np.zeros(len(lo), dtype=REF_DTYPE)
    refs["lo"], refs["hi"], refs["tri"] = lo, hi, np.arange(len(lo), dtype=np.int32)
    return cl.Buffer(queue.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=refs)


def _sorted_refs(ctx, refs, n: int):
    """3 * n references, axis a's at a * n, sorted by (centroid on a, index): the
    order of numpy's stable argsort of the centroids (``sort_refs``, one axis a work-item)."""
    import pyopencl as cl

    queue, program, mf = ctx
    c = queue.context
    out = cl.Buffer(c, mf.READ_WRITE, 3 * n * REF_DTYPE.itemsize)
    keys = cl.Buffer(c, mf.READ_WRITE, 3 * 2 * n * 8)
    vals = cl.Buffer(c, mf.READ_WRITE, 3 * 2 * n * 4)
    _kernel(program, "sort_refs")(queue, (3,), (1,), refs, out, keys, vals, n)
    for b in (keys, vals, refs):  # freed once the sort is done (an in-order queue)
        b.release()
    return out


def _build_cl_from(make_refs, n: int, builder: str, bins: int):
    """Run one builder's kernels over the references ``make_refs`` puts on the device:
    (nodes, tri_order, waves).

    Memory: the device buffers are the references (for ``binned`` 32 B a primitive and
    4 B of its bins;
    for ``sweep`` and ``median`` 3 x 32 B sorted, 32 B of partition space and 8 B of
    sweep areas, and while sorting the unsorted 32 B and 72 B of keys and indices),
    and the nodes and leaf order, which the kernels write straight into the returned
    host arrays (PoCL's device memory is host memory), so nothing is copied back.
    Peak above the input, nodes included, at 4M triangles: ``sweep`` ~185 B a
    triangle (the index-array build took ~125 B: streaming costs memory), ``binned``
    ~84 B (~120 B), plus 36 B for its top rounds (room to save a reference and its
    position for every triangle) from ``TOP_MIN`` triangles up.
    """
    import pyopencl as cl

    from rayfarm.kernels.device import get_queue

    device, program = _program(bins if builder == "binned" else DEFAULT_BINS)
    queue = get_queue(device)
    mf = cl.mem_flags
    ctx = (queue, program, mf)
    try:
        return _run_build(ctx, make_refs, n, builder, bins)
    finally:
        # nothing may still read the caller's triangles (make_refs is not waited for) or
        # write the returned arrays once this returns, an error on the way included
        queue.finish()


def _run_build(ctx, make_refs, n: int, builder: str, bins: int):
    """:func:`_build_cl_from`'s body, on ``ctx`` = (queue, program, mem_flags)."""
    import pyopencl as cl

    queue, program, mf = ctx
    refs = make_refs(ctx)
    nodes = np.empty(max(2 * n - 1, 0), dtype=NODE_DTYPE)
    tri_order = np.empty(n, dtype=np.int32)
    nodes_buf = cl.Buffer(queue.context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=nodes)
    order_buf = cl.Buffer(queue.context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=tri_order)
    first, balance = np.array([[0, n, 0, 0]], dtype=np.int32), WAVE_BALANCE
    if builder == "binned":
        kept = cl.Buffer(queue.context, mf.READ_WRITE, 4 * n)  # each reference's bins, by binned_fill
        inputs = [refs, kept]
        kernel = _kernel(program, "build_binned")
        fixed = ([*inputs, nodes_buf, order_buf], [n, _cutoff(n)])
        first, balance = _split_top(ctx, refs, kept, nodes_buf, n, bins), BINNED_WAVE_BALANCE
    else:
        refs = _sorted_refs(ctx, refs, n)
        inputs = [refs, cl.Buffer(queue.context, mf.READ_WRITE, n * REF_DTYPE.itemsize),
                  cl.Buffer(queue.context, mf.READ_WRITE, 8 * n)]
        kernel = _kernel(program, "build_sorted")
        mode = 1 if builder == "median" else 0
        fixed = ([*inputs, nodes_buf, order_buf], [n, _cutoff(n), mode])
    waves = _run_waves(queue, kernel, fixed, first, _cutoff(n), balance)
    queue.finish()
    del fixed, refs
    for b in inputs:
        b.release()
    _sync_to_host(queue, [(nodes_buf, nodes), (order_buf, tri_order)])
    return nodes, tri_order, waves


def _top_limit(n: int, cores: int) -> int:
    """The fewest triangles of a range that binned splits with the top_* kernels."""
    return max(TOP_MIN, n // (TOP_SPLIT * cores) + 1)


def _top_tables(ranges, cores: int):
    """The task and chunk tables (int32 rows of TOP_TASK_FIELDS and TOP_CHUNK_FIELDS)
    of one top round: ``ranges`` are (s, e, ni, part_first, part_count, side), cut
    into about 4 chunks a core in all, each of at least TOP_CHUNK references."""
    total = sum(e - s for s, e, *_ in ranges)
    size = max(TOP_CHUNK, -(-total // (4 * cores)))
    tasks, chunks = [], []
    for t, (s, e, ni, part_first, part_count, side) in enumerate(ranges):
        k = min(TOP_CHUNKS, max(1, -(-(e - s) // size)))
        tasks.append((s, e, ni, len(chunks), k, part_first, part_count, side))
        chunks.extend((s + (e - s) * i // k, s + (e - s) * (i + 1) // k, t, 0) for i in range(k))
    return np.array(tasks, dtype=np.int32), np.array(chunks, dtype=np.int32)


def _top_children(tasks: np.ndarray, nl, limit: int):
    """The children of one top round's ranges split at ``nl``: (ranges to split in
    the next round, as :func:`_top_tables` takes them, with their bounds in this
    round's chunk parts; the rest as wave tasks (s, e, ni, 0))."""
    again, rest = [], []
    for (s, e, ni, first, k, *_), n_left in zip(tasks.tolist(), nl):
        for child in ((s, s + n_left, ni + 1, first, k, 0), (s + n_left, e, ni + 2 * n_left, first, k, 1)):
            if child[1] - child[0] >= limit:
                again.append(child)
            else:
                rest.append(child[:3] + (0,))
    return again, rest


class _TopRounds:
    """The device side of binned's top rounds: the kernels and the buffers every
    round shares (``saved`` and ``lists``: a reference and a position for every
    triangle, room for whatever changes sides)."""

    KERNELS = ("top_bounds", "top_bin", "top_choose", "top_save", "top_place")

    def __init__(self, ctx, refs, kept, nodes_buf, n: int, bins: int):
        import pyopencl as cl

        self.queue, program, self.mf = ctx
        self.cl, self.refs, self.kept, self.nodes_buf, self.bins = cl, refs, kept, nodes_buf, bins
        self.k = {name: _kernel(program, name) for name in self.KERNELS}
        self.saved = self._scratch(n * REF_DTYPE.itemsize)
        self.lists = self._scratch(n * 4)

    def _scratch(self, nbytes: int):
        return self.cl.Buffer(self.queue.context, self.mf.READ_WRITE, nbytes)

    def _upload(self, array: np.ndarray):
        return self.cl.Buffer(self.queue.context, self.mf.READ_ONLY | self.mf.COPY_HOST_PTR, hostbuf=array)

    def root_parts(self, chunks: np.ndarray):
        """The root's bounds, by chunk (side 0), for the first round."""
        parts = self._scratch(len(chunks) * PART_BYTES)
        _pull(self.queue, self.k["top_bounds"], len(chunks), self.refs, self._upload(chunks), parts)
        return parts

    def split(self, tasks: np.ndarray, chunks: np.ndarray, parts, limit: int):
        """Split every range of the tables once, its bounds in ``parts``; returns
        (each range's left size, the parts of this round's chunks). Only the split
        sizes come back to the host, and they come while the partition still runs."""
        nt, nc, q = len(tasks), len(chunks), self.queue
        task_buf, chunk_buf = self._upload(tasks), self._upload(chunks)
        bins = self._scratch(nc * _bins_bytes(self.bins))
        splits = np.empty(nt, dtype=SPLIT_DTYPE)
        split_buf = self._scratch(splits.nbytes)
        counts, edges = self._scratch(nc * 8), self._scratch(nc * REF_DTYPE.itemsize)
        parts_out = self._scratch(nc * PART_BYTES)
        _pull(q, self.k["top_bin"], nc, self.refs, self.kept, task_buf, chunk_buf, parts, bins)
        self.k["top_choose"](q, (nt,), (1,), task_buf, parts, bins, split_buf, self.nodes_buf)
        read = self.cl.enqueue_copy(q, splits, split_buf, is_blocking=False)
        _pull(q, self.k["top_save"], nc, self.refs, self.kept, self.saved, self.lists, task_buf, chunk_buf, split_buf,
              counts, edges)
        _pull(q, self.k["top_place"], nc, self.refs, self.kept, self.saved, task_buf, chunk_buf, split_buf, counts,
              edges, parts_out, limit)
        read.wait()
        return splits["nl"].tolist(), parts_out


def _split_top(ctx, refs, kept, nodes_buf, n: int, bins: int) -> np.ndarray:
    """Split binned's ranges that are too big for one core, each by many work-items
    (the top_* kernels), writing their nodes; returns the ranges left as the first
    wave's tasks (int32 (k, 4), biggest first).

    Each round splits every range of at least :func:`_top_limit` triangles once. A
    child's bounds stay on the device, as the parts of its parent's chunks.
    """
    cores = ctx[0].device.max_compute_units
    limit = _top_limit(n, cores)
    if n < limit:
        return np.array([[0, n, 0, 0]], dtype=np.int32)
    rounds = _TopRounds(ctx, refs, kept, nodes_buf, n, bins)
    ranges, rest, parts = [(0, n, 0, 0, 0, 0)], [], None
    while ranges:
        tasks, chunks = _top_tables(ranges, cores)
        if parts is None:
            tasks[0, TOP_TASK_FIELDS.index("part_count")] = len(chunks)
            parts = rounds.root_parts(chunks)
        nl, parts = rounds.split(tasks, chunks, parts, limit)
        ranges, done = _top_children(tasks, nl, limit)
        rest.extend(done)
    return _by_size(np.array(rest, dtype=np.int32))


def _sync_to_host(queue, pairs) -> None:
    """Map and unmap USE_HOST_PTR buffers, (buffer, array) pairs: the OpenCL way to make
    each array current (on PoCL's CPU device the map is the array itself, so no bytes
    move). One wait for all of them."""
    import pyopencl as cl

    maps = [cl.enqueue_map_buffer(queue, buf, cl.map_flags.READ, 0, a.shape, a.dtype, is_blocking=False)
            for buf, a in pairs]
    queue.finish()
    for mapped, _ in maps:
        mapped.base.release(queue)
    queue.finish()
    for buf, _ in pairs:
        buf.release()


_warmed = set()


def _warm_up(builder: str, bins: int) -> None:
    """Compile the program and launch its kernel once on 3 triangles (once per process)."""
    key = ("binned", bins) if builder == "binned" else ("sorted", 0)
    if key in _warmed:
        return
    tiny = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32) + np.arange(3, dtype=np.float32)[:, None, None]
    _build_cl(tiny, builder, bins)
    _warmed.add(key)


# ---------------------------------------------------------------------- registry


@dataclasses.dataclass(frozen=True)
class Builder:
    """A named builder: what it is and which parameters it takes."""

    name: str
    summary: str
    takes_bins: bool

    def params(self, bins: int) -> dict:
        """The parameters that change this builder's tree (part of the cache key)."""
        return {"bins": bins} if self.takes_bins else {}


BUILDERS = {
    "sweep": Builder("sweep", "full-sweep SAH over every split on 3 axes (the seed's)", False),
    "binned": Builder("binned", "binned SAH, Wald 2007", True),
    "median": Builder("median", "object median on the longest centroid axis", False),
}


def build_bvh(triangles, builder: str = "sweep", bins: int = DEFAULT_BINS) -> FlatBVH:
    """Build a flat BVH over ``triangles`` (n, 3, 3) with the named builder.

    ``build_seconds`` covers the host-side preparation (boxes, centroid sorts) and
    every kernel wave; the one-time OpenCL program compile and PoCL's first-launch
    JIT (~0.5 s and ~0.15 s on a cold cache) are paid by :func:`_warm_up` before the
    clock starts, once per process.
    """
    if builder not in BUILDERS:
        raise ValueError(f"unknown BVH builder {builder!r}; choose one of {', '.join(BUILDERS)}")
    spec = BUILDERS[builder]
    bins = _check_bins(bins) if spec.takes_bins else DEFAULT_BINS
    tris = _check_triangles(triangles)
    with _build_lock:
        _warm_up(builder, bins)
        start = time.perf_counter()
        nodes, tri_order, _ = _build_cl(tris, builder, bins)
        seconds = time.perf_counter() - start
    assert nodes.dtype == NODE_DTYPE
    return FlatBVH(nodes, tri_order, builder, spec.params(bins), seconds)


def build_bvh_boxes(lo, hi, builder: str = "sweep", bins: int = DEFAULT_BINS) -> FlatBVH:
    """A flat BVH over boxes (n, 3) ``lo``/``hi`` instead of triangles, one box per leaf.

    The same builders and rules as :func:`build_bvh` (the build only ever sees each
    primitive's box): the top level of a two-level scene is built with it, its
    leaves being instances. ``tri_order`` then maps leaf j to box ``tri_order[j]``.
    """
    if builder not in BUILDERS:
        raise ValueError(f"unknown BVH builder {builder!r}; choose one of {', '.join(BUILDERS)}")
    spec = BUILDERS[builder]
    bins = _check_bins(bins) if spec.takes_bins else DEFAULT_BINS
    lo = np.ascontiguousarray(lo, dtype=np.float32).reshape(-1, 3)
    hi = np.ascontiguousarray(hi, dtype=np.float32).reshape(-1, 3)
    if len(lo) == 0 or lo.shape != hi.shape:
        raise SceneError(f"BVH build over boxes needs matching non-empty (n, 3) arrays, got {lo.shape} and {hi.shape}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (lo > hi).any():
        raise SceneError("BVH build over boxes: a box is not finite or has lo > hi")
    with _build_lock:
        _warm_up(builder, bins)
        start = time.perf_counter()
        nodes, order, _ = _build_cl_boxes(lo, hi, builder, bins)
        seconds = time.perf_counter() - start
    return FlatBVH(nodes, order, builder, spec.params(bins), seconds)
