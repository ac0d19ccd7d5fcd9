"""The wide BVH layout: 4 children per node, up to 4 triangles per leaf, for SIMD tests.

Built by collapsing the same SAH binary tree the seed layout stores (the builders are
unchanged), so both layouts see the same triangles in the same leaf order:

* **Collapse.** Each wide node starts from a binary node's two children and opens,
  twice, the child with the largest surface area that is not a leaf (the SAH's
  probability of being entered is proportional to the area, so opening the largest
  box removes the most expected box tests). A binary subtree of at most
  ``LEAF_TRIANGLES`` triangles is a wide leaf: its triangles are consecutive in the
  leaf order (a subtree's leaves are), so a leaf is (first leaf index, count).
* **Nodes** are ``NODE_FLOAT4S`` float4 rows, structure of arrays over the 4 child
  slots: rows ``ROW_LO_X .. ROW_HI_Z`` hold the children's box planes (lo x, hi x,
  lo y, hi y, lo z, hi z), so the ray's sign on an axis picks a whole row as the near
  plane and one float4 slab test covers all four children. Row ``ROW_CHILD`` holds
  each slot's child word: a node index, or ``LEAF_BIT | block`` for a leaf, or
  ``EMPTY`` for an unused slot, whose box (+inf, -inf) no ray enters.
* **Leaf blocks** follow the nodes in the same buffer, ``BLOCK_FLOAT4S`` rows each:
  a header (first leaf index, triangle count, 0, 0) and the 9 vertex coordinates as
  rows of 4 lanes (v0.x, v0.y, v0.z, v1.x, ...), one lane per triangle, so one float4
  watertight test covers the leaf. A block's row offset is
  ``n_nodes * NODE_FLOAT4S + block * BLOCK_FLOAT4S``.

The kernels (kernels/wide.cl) test each triangle's own box, computed from its float32
vertices exactly as the builders compute leaf boxes (sah.triangle_boxes), so a hit's key
max(t, box entry) and the tie rule are the seed layout's: on the builders' trees both
layouts return the same closest hit and the same any-hit answer for every ray
(tests/kernels/test_wide.py). (A tree whose leaf boxes are looser than their triangles,
which check_bvh allows, still traverses correctly: the wide walk's keys then come from
the tight boxes, so ties may resolve differently from the seed walk on that tree.)
"""

import functools
from dataclasses import dataclass

import numpy as np

from rayfarm.bvh_cache import layout as seed_layout
from rayfarm.errors import CacheIntegrityError

# Children per node (the kernels read 4). An 8-wide variant (float8 lanes) measured slower on PoCL's
# AVX-512 CPU device, Sibenik standard view, 2 threads: primary 6.2 vs 8.4 Mrays/s, AO 8.0
# vs 11.3; sorting up to 8 children per node costs more than the shallower tree saves.
WIDTH = 4
LEAF_TRIANGLES = 4
NODE_ROWS = 8  # rows of WIDTH lanes: 6 box planes, the child words, padding
NODE_FLOAT4S = NODE_ROWS * WIDTH // 4
ROW_LO_X, ROW_HI_X, ROW_LO_Y, ROW_HI_Y, ROW_LO_Z, ROW_HI_Z, ROW_CHILD = range(7)
BLOCK_FLOAT4S = 10  # header + 9 coordinate rows
LEAF_BIT = 0x80000000
EMPTY = 0xFFFFFFFF
# The collapse writes the wide rows this many wide nodes or leaf blocks at a time: their
# binary nodes or triangles are gathered whole into a buffer (0.5 / 0.75 MB, in cache) and
# laid out into the rows by one np.take with a fixed index table (numpy's strided copies
# loop over 4 lanes at a time and cost more than the copy). 2**11 to 2**13 measured alike
# at 4M triangles.
CHUNK_NODES = 1 << 12
CHUNK_BLOCKS = 1 << 12
# The seed node words of the box planes in row order (ROW_LO_X .. ROW_HI_Z).
_PLANE_WORDS = [word + axis for axis in range(3) for word in (seed_layout.NODE_WORD_BMIN, seed_layout.NODE_WORD_BMAX)]
_V_NODE, _V_TRIANGLE = np.dtype("V32"), np.dtype("V48")  # a binary node, a padded triangle, as raw bytes
# An empty slot's node words, as one item (assigning whole items is 3x faster than 8 floats).
_UNUSED_BOX = np.array([np.inf] * 4 + [-np.inf] * 4, dtype=np.float32).view(_V_NODE)[0]
WIDE_VERSION = 1  # bump when the byte layout above changes (part of the cache key)
# A binary subtree of at most LEAF_TRIANGLES triangles (2 t - 1 nodes) is a wide leaf.
LEAF_NODE_COUNT = 2 * LEAF_TRIANGLES - 1


@dataclass
class WideBVH:
    """A collapsed tree: ``rows`` float32 (n_nodes * 8 + n_blocks * 10, 4), node 0 the root."""

    rows: np.ndarray
    n_nodes: int
    n_blocks: int
    depth: int  # wide levels on the longest root-to-leaf path (the root is level 1)

    @property
    def stack_entries(self) -> int:
        """Entries the traversal's stack can need: 3 per level below the root, plus slack."""
        return (WIDTH - 1) * self.depth + 2


@dataclass
class _Slots:
    """Each wide node's 4 slots (wide nodes breadth first, as :func:`_wide_slots` makes them):
    the binary node in the slot (-1: unused), its subtree's node count (0: unused) and the
    leaf index of its first leaf (leaves before it in depth-first order), int32 (n_nodes, 4)."""

    node: np.ndarray
    count: np.ndarray
    first: np.ndarray
    depth: int  # wide levels

    @property
    def leaf(self) -> np.ndarray:
        """Slots holding a wide leaf: a subtree of 1 to LEAF_TRIANGLES triangles."""
        return (self.count > 0) & (self.count <= LEAF_NODE_COUNT)


def _half_areas(words: np.ndarray) -> np.ndarray:
    """float32 xy + yz + zx of each node's box extent (``words``: (m, 8) node rows, bmin
    in 0:3, bmax in 4:7), the same sums in the same order as over an (m, 3) extent array."""
    ex = words[:, 4] - words[:, 0]
    ey = words[:, 5] - words[:, 1]
    area = ex * ey
    ez = words[:, 6] - words[:, 2]
    area += ey * ez
    del ey
    area += ez * ex
    return area


def _opened(words: np.ndarray, parents: np.ndarray, first: np.ndarray):
    """The two children of the inner binary nodes ``parents`` (first leaves ``first``):
    (left, right) pairs of their ids, subtree node counts, first leaves and opening keys
    (the box's area if the child can be opened, more than LEAF_TRIANGLES triangles, else -1).

    A child's node row is gathered whole (its count and box are one 32-byte row) only
    here, where the collapse meets it. The collapse used to make arrays over every binary
    node first (counts, keys, a leaf count prefix sum): a pass over all nodes and ~27 B a
    triangle of fresh memory, which costs more than these gathers at 4M triangles."""
    left = parents + 1  # layout.py: the left child follows its parent ...
    rows_left = np.take(words, left, axis=0)
    count_left = _node_counts(rows_left)
    right = left + count_left  # ... and the right child its left subtree
    rows_right = np.take(words, right, axis=0)
    count_right = _node_counts(rows_right)
    return ((left, right), (count_left, count_right), (first, first + (count_left + 1) // 2),
            (_opening_key(rows_left, count_left), _opening_key(rows_right, count_right)))


def _node_counts(rows: np.ndarray) -> np.ndarray:
    """The subtree node counts of (m, 8) node rows, as int32 (2 t - 1 < 2**31: MAX_SCENE_TRIANGLES)."""
    return rows[:, seed_layout.NODE_WORD_COUNT].view(np.int32)


def _opening_key(rows: np.ndarray, count: np.ndarray) -> np.ndarray:
    """float32 area of each node row's box where the node can be opened, else -1."""
    return np.where(count > LEAF_NODE_COUNT, _half_areas(rows), np.float32(-1.0))


def _wide_children(words: np.ndarray, parents: np.ndarray, first: np.ndarray):
    """(ids, counts, first leaves), each (m, 4), of the wide nodes made from the inner binary
    nodes ``parents``: each row's two children opened, largest area first (the first of
    equal keys, as np.argmax picks), while a row has an openable child and a free slot.

    Kept slot-major, (4, m), while they are filled: each slot's column is one contiguous
    array, so the updates are 1-D takes and stores (2-D fancy indexing over (m, 4) rows
    made this pass ~10 % slower at 4M triangles); returned as (m, 4) views."""
    m = len(parents)
    ids, count = np.full((WIDTH, m), -1, np.int32), np.zeros((WIDTH, m), np.int32)
    leaves_first, key = np.zeros((WIDTH, m), np.int32), np.full((WIDTH, m), -1.0, np.float32)
    columns = (ids, count, leaves_first, key)
    for array, (left, right) in zip(columns, _opened(words, parents, first)):
        array[0], array[1] = left, right
    flat = [array.reshape(-1) for array in columns]  # slot s of row r is flat index s * m + r
    every = np.arange(m, dtype=np.intp)
    for filled in range(2, WIDTH):
        at = np.argmax(key, axis=0) * m + every
        rows = np.flatnonzero(np.take(flat[1], at) > LEAF_NODE_COUNT)
        at = at[rows]
        children = _opened(words, np.take(flat[0], at), np.take(flat[2], at))
        for whole, array, (left, right) in zip(flat, columns, children):
            whole[at] = left  # the opened node's slot takes its left child, the free slot its right
            array[filled, rows] = right
    return ids.T, count.T, leaves_first.T


def _wide_slots(words: np.ndarray) -> _Slots:
    """The wide nodes level by level (breadth first from the root): level k + 1 is the
    openable slots of level k in row-major order, so the k-th inner slot (row-major, over
    all levels) is wide node k + 1."""
    root_count = int(_node_counts(words[:1])[0])
    if root_count <= LEAF_NODE_COUNT:  # a tiny mesh: one node holding one leaf
        one = np.array([[0] + [-1] * (WIDTH - 1)], dtype=np.int32)
        return _Slots(one, np.array([[root_count] + [0] * (WIDTH - 1)], np.int32), np.zeros_like(one), 1)
    parents, first, levels = np.zeros(1, np.int32), np.zeros(1, np.int32), []
    while parents.size:
        ids, count, leaves_first = _wide_children(words, parents, first)
        levels.append((ids, count, leaves_first))
        inner = count > LEAF_NODE_COUNT
        parents, first = ids[inner], leaves_first[inner]
    return _Slots(*(np.concatenate(parts) for parts in zip(*levels)), depth=len(levels))


def collapse(nodes: np.ndarray, triangles_leaf_order: np.ndarray) -> WideBVH:
    """The wide tree of a checked seed-layout binary tree (validate.check_bvh) and its
    leaf-ordered (n, 3, 3) triangles, or their padded (n, 3, 4) device rows
    (layout.pack_leaf_triangles; w is not read).

    Two passes: the wide nodes' slots level by level (:func:`_wide_slots`, which reads
    only the binary nodes it meets), then the rows, written a chunk at a time: the nodes
    (:func:`_fill_nodes`) and the leaf blocks (:func:`_fill_blocks`)."""
    tris = np.asarray(triangles_leaf_order, dtype=np.float32)
    if not (tris.ndim == 3 and tris.shape[1:] == (3, 4)):
        tris = seed_layout.pack_triangles(tris).reshape(-1, 3, 4)  # whole padded rows to gather
    tris = np.ascontiguousarray(tris)
    words = nodes.view(np.float32).reshape(-1, 8)
    root_triangles = (int(_node_counts(words[:1])[0]) + 1) // 2
    if len(tris) != root_triangles:
        raise CacheIntegrityError(f"wide collapse: {len(tris)} triangles for a tree of {root_triangles} leaves")
    slots = _wide_slots(words)
    n_nodes, leaf = len(slots.node), slots.leaf
    first, count = slots.first[leaf], (slots.count[leaf] + 1) // 2
    if len(first) and (first.min() < 0 or int((first + count).max()) > len(tris)):  # the blocks' gathers clip
        raise CacheIntegrityError("wide collapse: the tree's leaf blocks run past its triangles")
    rows = seed_layout.aligned_zeros((n_nodes * NODE_FLOAT4S + len(first) * BLOCK_FLOAT4S, 4), np.float32)
    _fill_nodes(rows[: n_nodes * NODE_FLOAT4S].reshape(n_nodes, -1), words, slots.node,
                _child_words(slots.count, leaf))
    _fill_blocks(rows[n_nodes * NODE_FLOAT4S:].reshape(len(first), -1), tris, first, count)
    return WideBVH(rows=rows, n_nodes=n_nodes, n_blocks=len(first), depth=slots.depth)


def _child_words(count, leaf_slot) -> np.ndarray:
    """(m, 4) uint32 child words: a wide node index, ``LEAF_BIT | block`` for a leaf,
    ``EMPTY`` for an unused slot. Blocks are numbered in slot order, and so are wide nodes
    (:func:`_wide_slots`: the k-th inner slot is wide node k + 1)."""
    child = np.full(count.shape, EMPTY, dtype=np.uint32)
    inner_slot = count > LEAF_NODE_COUNT
    child[inner_slot] = np.arange(1, int(inner_slot.sum()) + 1, dtype=np.uint32)
    child[leaf_slot] = LEAF_BIT | np.arange(int(leaf_slot.sum()), dtype=np.uint32)
    return child


@functools.lru_cache(maxsize=None)
def _layout_table(item_words: int, words_of_row: tuple, chunk: int) -> np.ndarray:
    """The np.take indices that lay out ``chunk`` outputs from their gathered items (flat,
    ``WIDTH`` items of ``item_words`` words an output): output ``i``'s word ``(row, lane)``
    is word ``words_of_row[row]`` of its item ``lane``. intp: np.take copies other index
    types to intp on every call. Read-only, shared by every collapse."""
    one = np.asarray(words_of_row, dtype=np.intp)[:, None] + np.arange(WIDTH, dtype=np.intp)[None, :] * item_words
    table = np.arange(chunk, dtype=np.intp)[:, None] * (WIDTH * item_words) + one.reshape(1, -1)
    table.flags.writeable = False
    return table


# A node's rows from its 4 slots' binary node rows: the six planes, then word 3 (where the
# child word is put) and word 7 (zeroed: the padding row).
_NODE_ROW_WORDS = tuple(_PLANE_WORDS) + (seed_layout.NODE_WORD_COUNT, seed_layout.NODE_WORD_EXTRA)


def _fill_nodes(node_words, words, ids, child) -> None:
    """Each wide node's 32 words: its slots' six box planes (+inf, -inf in unused slots),
    the child words and a zero row. ``CHUNK_NODES`` wide nodes at a time, their slots'
    binary nodes are gathered whole into a buffer, the child words put in their count
    words and their extra words zeroed, and the buffer laid out into the rows."""
    table = _layout_table(8, _NODE_ROW_WORDS, CHUNK_NODES)
    whole = words.view(_V_NODE)[:, 0]
    buffer = np.empty((CHUNK_NODES, WIDTH), _V_NODE)
    for s in range(0, len(ids), CHUNK_NODES):
        slot_ids = ids[s:s + CHUNK_NODES]
        k = len(slot_ids)
        boxes = buffer[:k]
        # mode="clip": an np.take into ``out`` with the default mode="raise" goes through a
        # copy; every id here was read by _wide_slots, which raises on a bad one.
        np.take(whole, np.maximum(slot_ids, 0), out=boxes, mode="clip")
        boxes[slot_ids < 0] = _UNUSED_BOX
        bits = boxes.view(np.uint32).reshape(k, WIDTH, 8)
        bits[:, :, seed_layout.NODE_WORD_COUNT] = child[s:s + CHUNK_NODES]
        bits[:, :, seed_layout.NODE_WORD_EXTRA] = 0
        np.take(bits.view(np.float32).reshape(-1), table[:k], out=node_words[s:s + k], mode="clip")


# A block's rows from its 4 lanes' padded triangles (12 words each): the header from the
# lanes' first w words (where first leaf, count, 0, 0 are put), then v0.x .. v2.z.
_BLOCK_ROW_WORDS = (3,) + tuple(4 * (c // 3) + c % 3 for c in range(9))
# By a block's triangle count: which lanes are unused, and each lane's leaf after the
# block's first (an unused lane gathers the first triangle, then is zeroed).
_LANE_UNUSED = np.arange(LEAF_TRIANGLES)[None, :] >= np.arange(LEAF_TRIANGLES + 1)[:, None]
_LANE_OFFSETS = np.where(_LANE_UNUSED, 0, np.arange(LEAF_TRIANGLES)).astype(np.int32)
_ZERO_TRIANGLE = np.zeros((), _V_TRIANGLE)


def _fill_blocks(block_words, tris, first, count) -> None:
    """Each leaf block's header (first leaf, count, 0, 0) and its 9 coordinate rows, one
    lane a triangle, unused lanes zero (``tris``: padded (n, 3, 4), C-contiguous). A block's
    triangles are gathered whole, ``CHUNK_BLOCKS`` blocks at a time, into a buffer where
    unused lanes are zeroed and the header put in the lanes' first w words, then laid out
    into the rows."""
    table = _layout_table(12, _BLOCK_ROW_WORDS, CHUNK_BLOCKS)
    whole = tris.reshape(-1, 12).view(_V_TRIANGLE)[:, 0]
    buffer = np.empty((CHUNK_BLOCKS, WIDTH), _V_TRIANGLE)
    for s in range(0, len(first), CHUNK_BLOCKS):
        block_first, block_count = first[s:s + CHUNK_BLOCKS], count[s:s + CHUNK_BLOCKS]
        k = len(block_first)
        lanes = buffer[:k]
        index = np.take(_LANE_OFFSETS, block_count, axis=0)
        index += block_first[:, None]
        np.take(whole, index, out=lanes, mode="clip")  # in range: collapse checked the blocks' ends
        lanes[np.take(_LANE_UNUSED, block_count, axis=0)] = _ZERO_TRIANGLE
        header = lanes.view(np.uint32).reshape(k, WIDTH, 12)[:, :, 3]
        header[:, 0], header[:, 1], header[:, 2:] = block_first, block_count, 0
        np.take(lanes.view(np.float32).reshape(-1), table[:k], out=block_words[s:s + k], mode="clip")


def opencl_defines() -> str:
    """The ``#define`` block wide.cl reads."""
    return "\n".join([
        f"#define RF_WIDE_WIDTH {WIDTH}",
        f"#define RF_WIDE_NODE_FLOAT4S {NODE_FLOAT4S}u",
        f"#define RF_WIDE_BLOCK_FLOAT4S {BLOCK_FLOAT4S}u",
        f"#define RF_WIDE_ROW_CHILD {ROW_CHILD}u",
        f"#define RF_WIDE_LEAF_BIT 0x{LEAF_BIT:08x}u",
        f"#define RF_WIDE_EMPTY 0x{EMPTY:08x}u",
    ]) + "\n"


assert seed_layout.TRIANGLE_FLOATS == 12


def check_wide(tree: WideBVH, triangles_leaf_order: np.ndarray) -> None:
    """Raise CacheIntegrityError unless ``tree`` is a sound wide tree over the (n, 3, 3)
    leaf-ordered triangles: every node but the root the child of exactly one slot, every
    leaf block used once, the blocks covering the leaf order once in order with 1 to
    LEAF_TRIANGLES triangles each and holding their coordinates, every used slot's box
    containing what the slot leads to, unused slots never entered.

    The device tree is derived at upload from a checked binary tree (bvh_cache/validate.py),
    so this is the check of :func:`collapse` itself (tests/bvh_cache/test_wide.py)."""
    tris = np.asarray(triangles_leaf_order, dtype=np.float32).reshape(-1, 9)
    n_nodes, n_blocks = tree.n_nodes, tree.n_blocks
    if tree.rows.shape != (n_nodes * NODE_FLOAT4S + n_blocks * BLOCK_FLOAT4S, 4):
        raise CacheIntegrityError(f"wide tree: {tree.rows.shape} rows for {n_nodes} nodes and {n_blocks} blocks")
    nodes = tree.rows[: n_nodes * NODE_FLOAT4S].reshape(n_nodes, NODE_ROWS, WIDTH)
    child = nodes.view(np.uint32)[:, ROW_CHILD]
    empty, leaf = child == EMPTY, (child & LEAF_BIT) != 0
    inner = ~empty & ~leaf
    if not np.array_equal(np.sort(child[inner]), np.arange(1, n_nodes)):
        raise CacheIntegrityError("wide tree: the nodes below the root are not each one slot's child")
    if not np.array_equal(np.sort(child[leaf & ~empty] & ~np.uint32(LEAF_BIT)), np.arange(n_blocks)):
        raise CacheIntegrityError("wide tree: the leaf blocks are not each one slot's child")
    lo = np.stack([nodes[:, 2 * a] for a in range(3)], axis=-1)  # (n_nodes, WIDTH, 3)
    hi = np.stack([nodes[:, 2 * a + 1] for a in range(3)], axis=-1)
    if not (np.all(lo[empty] == np.inf) and np.all(hi[empty] == -np.inf)):
        raise CacheIntegrityError("wide tree: an unused slot has a box a ray could enter")
    blocks = tree.rows[n_nodes * NODE_FLOAT4S:].reshape(n_blocks, BLOCK_FLOAT4S, 4)
    first, count = blocks.view(np.uint32)[:, 0, 0].astype(np.int64), blocks.view(np.uint32)[:, 0, 1].astype(np.int64)
    order = np.argsort(first)
    ends = np.concatenate([[0], (first + count)[order]])
    if np.any(count < 1) or np.any(count > LEAF_TRIANGLES) or not np.array_equal(first[order], ends[:-1]) \
            or ends[-1] != len(tris):
        raise CacheIntegrityError("wide tree: the leaf blocks do not cover the leaf order once, in order")
    lanes = first[:, None] + np.arange(LEAF_TRIANGLES)
    has = np.arange(LEAF_TRIANGLES) < count[:, None]
    coords = blocks[:, 1:].transpose(0, 2, 1)  # (n_blocks, lanes, 9)
    if not np.array_equal(coords[has], tris[lanes[has]]):
        raise CacheIntegrityError("wide tree: a leaf block's coordinates are not its triangles'")
    # what each slot leads to must lie inside its box
    verts = tris.reshape(-1, 3, 3)
    tri_lo, tri_hi = verts.min(axis=1), verts.max(axis=1)
    blo = np.full((n_blocks, 3), np.inf, dtype=np.float32)
    bhi = np.full((n_blocks, 3), -np.inf, dtype=np.float32)
    block_of_tri = np.repeat(np.arange(n_blocks)[order], count[order])
    np.minimum.at(blo, block_of_tri, tri_lo)
    np.maximum.at(bhi, block_of_tri, tri_hi)
    node_lo = np.where(empty[..., None], np.inf, lo).min(axis=1)
    node_hi = np.where(empty[..., None], -np.inf, hi).max(axis=1)
    target_lo = np.zeros_like(lo)
    target_hi = np.zeros_like(hi)
    target_lo[inner], target_hi[inner] = node_lo[child[inner]], node_hi[child[inner]]
    slot_block = (child & ~np.uint32(LEAF_BIT))[leaf & ~empty]
    target_lo[leaf & ~empty], target_hi[leaf & ~empty] = blo[slot_block], bhi[slot_block]
    used = ~empty
    if not (np.all(lo[used] <= target_lo[used]) and np.all(target_hi[used] <= hi[used])):
        raise CacheIntegrityError("wide tree: a slot's box does not contain what it leads to")


def reference_walk(tree: WideBVH, triangles_leaf_order, origins, dirs):
    """The float64 closest hit along the wide tree: (leaf index or -1, t) per ray.

    Per ray a plain stack walk: a node's slots by the float64 slab test with a little
    slack (bvh_cache/reference.py), a leaf's triangles by float64 Möller–Trumbore, the
    nearest kept (ties to the smaller leaf index). It checks that the tree leads every
    ray to its triangles, independently of the kernels' float32 arithmetic; slow, for
    tests."""
    from rayfarm.bvh_cache.reference import _as_rays, _edges, _moller_trumbore, _slab_batch

    o, d = _as_rays(origins, dirs)
    v0, e1, e2 = _edges(triangles_leaf_order)
    nodes = tree.rows[: tree.n_nodes * NODE_FLOAT4S].reshape(tree.n_nodes, NODE_ROWS, WIDTH).astype(np.float64)
    child = tree.rows[: tree.n_nodes * NODE_FLOAT4S].reshape(tree.n_nodes, NODE_ROWS, WIDTH).view(np.uint32)[:, ROW_CHILD]
    lo = np.stack([nodes[:, 2 * a] for a in range(3)], axis=-1)
    hi = np.stack([nodes[:, 2 * a + 1] for a in range(3)], axis=-1)
    blocks = tree.rows[tree.n_nodes * NODE_FLOAT4S:].reshape(tree.n_blocks, BLOCK_FLOAT4S, 4).view(np.uint32)
    first, count = blocks[:, 0, 0].astype(np.int64), blocks[:, 0, 1].astype(np.int64)
    best = np.full(len(o), -1, dtype=np.int64)
    best_t = np.full(len(o), np.inf)
    for r in range(len(o)):
        stack = [0]
        while stack:
            k = stack.pop()
            if k & LEAF_BIT:
                b = k & ~LEAF_BIT
                leaves = np.arange(first[b], first[b] + count[b])
                t = _moller_trumbore(o[r], d[r], v0[leaves], e1[leaves], e2[leaves])
                for leaf, tt in zip(leaves, t):
                    if tt < best_t[r] or (tt == best_t[r] and tt < np.inf and leaf < best[r]):
                        best_t[r], best[r] = tt, leaf
                continue
            used = child[k] != EMPTY
            m = int(used.sum())
            hit = _slab_batch(lo[k][used], hi[k][used], np.broadcast_to(o[r], (m, 3)), np.broadcast_to(d[r], (m, 3)),
                              np.full(m, best_t[r]))
            stack.extend(int(c) for c in child[k][used][hit])
    return best, best_t
