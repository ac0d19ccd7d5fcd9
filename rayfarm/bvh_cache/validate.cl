// The structural check of a flat BVH on the build device (PoCL's CPU device):
// the fast path of rayfarm/bvh_cache/validate.py, whose numpy reference states
// the same rules and names the first failing node when a rule fails here.
//
// The tree is untrusted: every index is bounds-checked before it is read. A
// broken rule sets its slot in `fail` (any work-item may; all write 1).
// Prepended: the layout defines (opencl_defines), RF_MAX_DEPTH and the RF_RULE_*
// slot numbers. The rules that need the nodes in order run as one sequential
// scan per block (rf_scan_blocks, no random reads); the random reads of order and
// leaf_triangle are kept in short straight-line kernels (a loop in the same
// kernel made PoCL's leaf-triangle check four times slower).
//
// The host arrays are used in place (a cache entry's arrays are views into its
// bytes, 4-byte aligned, not 16): each buffer starts at an aligned address at or
// before its array and the kernels get the array's offset in elements; nodes are
// read with vload4, which needs only 4-byte alignment.

inline uint4 rf_lo_words(__global const uint* w, uint i) { return vload4(2u * i, w); }
inline uint4 rf_hi_words(__global const uint* w, uint i) { return vload4(2u * i + 1u, w); }
inline uint rf_count_at(__global const uint* w, uint i) { return w[8u * i + RF_NODE_WORD_COUNT]; }

// inner's box inside outer's; false for any NaN
inline int rf_inside(float4 olo, float4 ohi, float4 ilo, float4 ihi)
{
    return olo.x <= ilo.x && olo.y <= ilo.y && olo.z <= ilo.z && ihi.x <= ohi.x && ihi.y <= ohi.y && ihi.z <= ohi.z;
}

inline void rf_flag(__global volatile uint* fail, int rule) { fail[rule] = 1u; }

// Rules count, root, links (right and balance), depth, axis, leaf_index, box and
// contain in one pass: a block of nodes per work-item, scanned in array
// (depth-first) order with a stack of the subtrees that cover the current node:
// node index, end (i + node_count[i]) and where its right child must start
// (i + 1 + node_count[i + 1]). After popping the subtrees that end at or before
// node j, the top is j's parent p, and j must be p's left child (p + 1, leaving room
// for a right child) or its right child (at p's recorded start, ending where p
// ends): with the counts in range that is exactly the right and balance rules.
// j's box must lie in p's, and the stack's height is j's depth. The stack at a
// block's first node holds its ancestors, found by walking down from the root,
// which also counts the leaves before it, so the j-th leaf can be checked to hold
// index j. A tree with a broken node is caught by the block holding the first
// one: every node before it is sound, so that block's walk down is right.
// Leaves record their node by leaf index for rf_check_triangles (when asked).
__kernel void rf_scan_blocks(__global const uint* base, uint off, uint n_nodes, uint n_leaves, uint block,
                             uint with_leaf_node, __global uint* leaf_node, __global int* block_depth,
                             __global volatile uint* fail)
{
    __global const uint* w = base + off;
    uint start = get_global_id(0) * block;
    block_depth[get_global_id(0)] = 0;
    if (start >= n_nodes)
        return;
    uint end = min(start + block, n_nodes);
    uint s_node[RF_MAX_DEPTH + 2], s_end[RF_MAX_DEPTH + 2], s_right[RF_MAX_DEPTH + 2];
    int sp = 0;
    uint leaf = 0u, i = 0u;
    while (i != start) {  // down from the root to the block's first node
        uint c = rf_count_at(w, i);
        if (i > start || c < 3u || c > n_nodes - i)
            return;  // a broken node before this block: the block holding it reports it
        uint left = i + 1u, cl = rf_count_at(w, left);
        uint right = cl < n_nodes - left ? left + cl : n_nodes;  // broken: left is reported by its block
        if (sp > RF_MAX_DEPTH) {
            rf_flag(fail, RF_RULE_DEPTH);
            return;
        }
        s_node[sp] = i;
        s_end[sp] = i + c;
        s_right[sp] = right;
        sp++;
        if (start < right) {
            i = left;
        } else {
            leaf += (cl + 1u) / 2u;
            i = right;
        }
    }
    int deepest = 0;
    for (uint j = start; j < end; ++j) {
        uint4 a = rf_lo_words(w, j), b = rf_hi_words(w, j);
        uint c = a.w;
        if (c == 0u || c > n_nodes - j || (c & 1u) == 0u) {
            rf_flag(fail, RF_RULE_COUNT);
            break;
        }
        if (j == 0u && c != n_nodes)
            rf_flag(fail, RF_RULE_ROOT);
        float4 lo = as_float4(a), hi = as_float4(b);
        if (!(lo.x <= hi.x && lo.y <= hi.y && lo.z <= hi.z))  // false for NaN too
            rf_flag(fail, RF_RULE_BOX);
        while (sp > 0 && s_end[sp - 1] <= j)
            sp--;
        if (sp > 0) {
            uint p = s_node[sp - 1];
            int as_left = j == p + 1u && j + c < s_end[sp - 1];
            int as_right = j == s_right[sp - 1] && j + c == s_end[sp - 1];
            if (!(as_left || as_right))
                rf_flag(fail, RF_RULE_LINKS);
            if (!rf_inside(as_float4(rf_lo_words(w, p)), as_float4(rf_hi_words(w, p)), lo, hi))
                rf_flag(fail, RF_RULE_CONTAIN);
        } else if (j != 0u) {
            rf_flag(fail, RF_RULE_LINKS);  // outside the root's subtree
        }
        if (sp > RF_MAX_DEPTH) {
            rf_flag(fail, RF_RULE_DEPTH);
            break;
        }
        deepest = max(deepest, sp);
        if (c == 1u) {
            if (b.w != leaf)
                rf_flag(fail, RF_RULE_LEAF_INDEX);
            if (with_leaf_node && leaf < n_leaves)
                leaf_node[leaf] = j;
            leaf++;
            continue;
        }
        if (b.w > 2u)
            rf_flag(fail, RF_RULE_AXIS);
        s_node[sp] = j;  // c >= 3 and fits, so j + 1 < n_nodes
        s_end[sp] = j + c;
        s_right[sp] = j + 1u + rf_count_at(w, j + 1u);
        sp++;
    }
    block_depth[get_global_id(0)] = deepest;
}

// Rule order in two passes: each j writes its index at slot order[j]; then each
// j must find its own index there (a duplicate leaves one of the two; a missing
// value implies a duplicate).
__kernel void rf_order_scatter(__global const int* order_base, uint order_off, uint n, __global uint* slot,
                               __global volatile uint* fail)
{
    uint j = get_global_id(0);
    __global const int* order = order_base + order_off;
    if (j >= n)
        return;
    int t = order[j];
    if (t < 0 || (uint)t >= n)
        rf_flag(fail, RF_RULE_ORDER);
    else
        slot[t] = j;
}

__kernel void rf_order_check(__global const int* order_base, uint order_off, uint n, __global const uint* slot,
                             __global volatile uint* fail)
{
    uint j = get_global_id(0);
    __global const int* order = order_base + order_off;
    if (j >= n)
        return;
    int t = order[j];
    if (t >= 0 && (uint)t < n && slot[t] != j)
        rf_flag(fail, RF_RULE_ORDER);
}

// Rule leaf_triangle: leaf j's box holds the three vertices of triangle order[j]
// (triangles in input order, 9 floats each); and rf_order_check's test, in the
// same pass over order.
__kernel void rf_check_triangles(__global const uint* base, uint off, uint n_nodes, uint n,
                                 __global const uint* leaf_node, __global const uint* slot,
                                 __global const int* order_base, uint order_off,
                                 __global const float* tris_base, uint tris_off, __global volatile uint* fail)
{
    uint j = get_global_id(0);
    __global const uint* w = base + off;
    __global const int* order = order_base + order_off;
    __global const float* tris = tris_base + tris_off;
    if (j >= n)
        return;
    int t = order[j];
    if (t < 0 || (uint)t >= n)
        return;  // reported by rf_order_scatter
    if (slot[t] != j)
        rf_flag(fail, RF_RULE_ORDER);
    uint node = leaf_node[j];
    if (node >= n_nodes)
        return;  // no leaf holds index j: reported by rf_scan_blocks
    float4 lo = as_float4(rf_lo_words(w, node)), hi = as_float4(rf_hi_words(w, node));
    __global const float* v = tris + 9u * (uint)t;
    int ok = 1;
    for (int k = 0; k < 3; ++k) {
        float x = v[3 * k], y = v[3 * k + 1], z = v[3 * k + 2];
        ok &= lo.x <= x && x <= hi.x && lo.y <= y && y <= hi.y && lo.z <= z && z <= hi.z;
    }
    if (!ok)
        rf_flag(fail, RF_RULE_LEAF_TRIANGLE);
}
