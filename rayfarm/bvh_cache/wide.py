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
# The collapse gathers whole binary nodes and whole triangles this many wide nodes or leaf
# blocks at a time (~0.5 MB each, in cache while written out; measured fastest of 2**12..2**15).
CHUNK_NODES = 1 << 12
CHUNK_BLOCKS = 1 << 12
CHUNK_FACTS = 1 << 15  # binary nodes (1 MB) whose counts and areas are read in one go
# The seed node words of the box planes in row order (ROW_LO_X .. ROW_HI_Z).
_PLANE_WORDS = [word + axis for axis in range(3) for word in (seed_layout.NODE_WORD_BMIN, seed_layout.NODE_WORD_BMAX)]
_UNUSED_BOX = np.array([np.inf] * 4 + [-np.inf] * 4, dtype=np.float32)  # an empty slot's node words
WIDE_VERSION = 1  # bump when the byte layout above changes (part of the cache key)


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


def _binary_facts(nodes: np.ndarray):
    """Per binary node: its subtree's node count (2 t - 1 for t triangles), whether it is
    openable (more than LEAF_TRIANGLES triangles), its opening key (its area if openable,
    else -1), and the (n, 8) float32 view of the nodes (bmin in 0:3, bmax in 4:7). An inner
    node ``i``'s children are ``i + 1`` and ``i + 1 + count[i + 1]`` (layout.py), found where
    a node is opened (:func:`_children`), not stored for every node.

    ``openable`` and ``key`` have one entry more, at index -1: (False, -1), what an empty
    slot (node id -1) reads, so the collapse looks slots up without masking them first.

    Counts are int32 (a tree has 2n - 1 < 2**31 nodes: MAX_SCENE_TRIANGLES) and the
    area is summed axis by axis: these arrays are per binary node, two per triangle,
    and int64 with an (n, 3) extent array made the collapse the worker's peak
    (~250 B a triangle at 2M triangles; issue 15, "Memory").
    """
    words = nodes.view(np.float32).reshape(-1, 8)
    n = len(words)
    count = np.empty(n, dtype=np.int32)
    openable = np.zeros(n + 1, dtype=bool)
    key = np.full(n + 1, -1.0, dtype=np.float32)
    for s in range(0, n, CHUNK_FACTS):  # one pass over the nodes, each block in cache for all columns
        e = min(s + CHUNK_FACTS, n)
        block = words[s:e]
        count[s:e] = block[:, 3].view(np.uint32)
        np.greater(count[s:e], LEAF_NODE_COUNT, out=openable[s:e])
        np.copyto(key[s:e], _half_areas(block), where=openable[s:e])
    return count, openable, key, words


def _children(inner: np.ndarray, count: np.ndarray):
    """(left, right) child ids of the inner binary nodes ``inner``."""
    left = inner + 1
    return left, left + count[left]


def _half_areas(words: np.ndarray) -> np.ndarray:
    """float32 xy + yz + zx of each node's box extent, the same sums in the same order
    as over an (n, 3) extent array, one axis pair at a time."""
    ex = words[:, 4] - words[:, 0]
    ey = words[:, 5] - words[:, 1]
    area = ex * ey
    ez = words[:, 6] - words[:, 2]
    area += ey * ez
    del ey
    area += ez * ex
    return area


def _wide_children(candidates: np.ndarray, count, openable, key) -> np.ndarray:
    """(m, 4) binary node ids (-1 for none): each row's two children opened, largest area
    first, while a row has an openable child and a free slot (``openable`` and ``key`` as
    :func:`_binary_facts` gives them: index -1 reads as not openable)."""
    m = len(candidates)
    slots = np.full((m, WIDTH), -1, dtype=np.int32)
    slots[:, 0], slots[:, 1] = _children(candidates, count)
    every = np.arange(m)
    for filled in range(2, WIDTH):
        pick = np.argmax(key[slots], axis=1)
        best = slots[every, pick]
        rows = np.flatnonzero(openable[best])
        slots[rows, pick[rows]], slots[rows, filled] = _children(best[rows], count)
    return slots


# A binary subtree of at most LEAF_TRIANGLES triangles (2 t - 1 nodes) is a wide leaf.
LEAF_NODE_COUNT = 2 * LEAF_TRIANGLES - 1


def _wide_levels(nodes: np.ndarray):
    """(levels, slots, words, count): the binary node of each wide node, level by level
    (breadth first from the root), their (m, 4) child slots, and the node words and
    subtree node counts. The per-node keys live only in here, so they are gone before
    the wide rows are made."""
    count, openable, key, words = _binary_facts(nodes)
    if not openable[0]:  # a tiny mesh: one node holding one leaf
        return [np.array([0])], np.array([[0] + [-1] * (WIDTH - 1)], dtype=np.int32), words, count
    levels, slot_rows = [np.array([0], dtype=np.int32)], []
    while True:
        slots = _wide_children(levels[-1], count, openable, key)
        slot_rows.append(slots)
        nxt = slots[openable[slots]]
        if nxt.size == 0:
            return levels, np.concatenate(slot_rows), words, count
        levels.append(nxt)


def _first_leaves(count: np.ndarray, subtrees: np.ndarray) -> np.ndarray:
    """The leaf index of each of ``subtrees``' first leaf: leaves before it in depth-first order."""
    is_leaf = count == 1
    return (np.cumsum(is_leaf, dtype=np.int32)[subtrees] - is_leaf[subtrees]).astype(np.int32)


def collapse(nodes: np.ndarray, triangles_leaf_order: np.ndarray) -> WideBVH:
    """The wide tree of a seed-layout binary tree and its leaf-ordered (n, 3, 3) triangles,
    or their padded (n, 3, 4) device rows (layout.pack_leaf_triangles; w is not read)."""
    tris = np.asarray(triangles_leaf_order, dtype=np.float32)
    tris = np.ascontiguousarray(tris if tris.ndim == 3 and tris.shape[1:] == (3, 4) else tris.reshape(-1, 3, 3))
    root_triangles = (int(nodes.view(np.float32).reshape(-1, 8)[0, 3:4].view(np.uint32)[0]) + 1) // 2
    if len(tris) != root_triangles:
        raise CacheIntegrityError(f"wide collapse: {len(tris)} triangles for a tree of {root_triangles} leaves")
    levels, slots, words, count = _wide_levels(nodes)
    n_nodes = sum(len(level) for level in levels)
    used = slots >= 0
    safe = np.maximum(slots, 0)
    leaf_slot = used & (count[safe] <= LEAF_NODE_COUNT)
    leaf_nodes = slots[leaf_slot]
    n_blocks = len(leaf_nodes)

    rows = seed_layout.aligned_zeros((n_nodes * NODE_FLOAT4S + n_blocks * BLOCK_FLOAT4S, 4), np.float32)
    node_rows = rows[: n_nodes * NODE_FLOAT4S].reshape(n_nodes, NODE_ROWS, WIDTH)
    _fill_planes(node_rows, words, safe, used)
    del safe
    node_rows.view(np.uint32)[:, ROW_CHILD] = _child_words(slots, used, leaf_slot)
    _fill_blocks(rows[n_nodes * NODE_FLOAT4S:].reshape(n_blocks, BLOCK_FLOAT4S, 4), tris,
                 _first_leaves(count, leaf_nodes), (count[leaf_nodes] + 1) // 2)
    return WideBVH(rows=rows, n_nodes=n_nodes, n_blocks=n_blocks, depth=len(levels))


def _fill_planes(node_rows, words, safe, used) -> None:
    """Each wide node's six box-plane rows (lo x, hi x, lo y, hi y, lo z, hi z of its 4
    slots), (+inf, -inf) in unused slots. The slots' binary nodes are gathered whole (one
    32-byte row each, not six strided columns over every node), ``CHUNK_NODES`` wide nodes
    at a time, so the gathered boxes stay in cache while their planes are written out."""
    for s in range(0, len(node_rows), CHUNK_NODES):
        boxes = np.take(words, safe[s:s + CHUNK_NODES], axis=0)  # (k, WIDTH, 8): bmin, count, bmax, extra
        boxes[~used[s:s + CHUNK_NODES]] = _UNUSED_BOX
        out = node_rows[s:s + CHUNK_NODES]
        for row, word in enumerate(_PLANE_WORDS):
            out[:, row] = boxes[:, :, word]


def _child_words(slots, used, leaf_slot) -> np.ndarray:
    """(m, 4) uint32 child words: a wide node index, ``LEAF_BIT | block`` for a leaf,
    ``EMPTY`` for an unused slot. Blocks are numbered in slot order, and so are wide nodes:
    :func:`_wide_levels` makes the inner slots of each level, in row-major order, the next
    level's nodes, so the k-th inner slot (row-major, over all levels) is wide node k + 1."""
    child = np.full(slots.shape, EMPTY, dtype=np.uint32)
    inner_slot = used & ~leaf_slot
    child[inner_slot] = np.arange(1, int(inner_slot.sum()) + 1, dtype=np.uint32)
    child[leaf_slot] = LEAF_BIT | np.arange(int(leaf_slot.sum()), dtype=np.uint32)
    return child


def _fill_blocks(blocks, tris, first, count) -> None:
    """Each leaf block's header (first leaf, count) and its 9 coordinate rows, one lane a
    triangle, unused lanes zero (``tris``: (n, 3, 3) or padded (n, 3, 4), C-contiguous, or
    np.take would copy it whole for every block). A block's triangles are gathered whole,
    ``CHUNK_BLOCKS`` blocks at a time, and written out row by row from the cached gather
    (no (n_blocks, 4, 9) copy, no strided column gathers over every triangle)."""
    header = blocks.view(np.uint32)[:, 0]
    header[:, 0], header[:, 1] = first, count
    lane = np.arange(LEAF_TRIANGLES, dtype=np.int32)
    for s in range(0, len(blocks), CHUNK_BLOCKS):
        has = lane < count[s:s + CHUNK_BLOCKS, None]
        lanes = np.take(tris, np.where(has, first[s:s + CHUNK_BLOCKS, None] + lane, 0), axis=0)  # (k, 4, 3, 3 or 4)
        lanes[~has] = 0.0
        out = blocks[s:s + CHUNK_BLOCKS]
        for c in range(9):  # coordinate rows v0.x .. v2.z
            out[:, 1 + c] = lanes[:, :, c // 3, c % 3]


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
