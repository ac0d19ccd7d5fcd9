// BVH builders as compiled code: sweep SAH, binned SAH and object median.
//
// Every build kernel here is a set of independent single-work-item tasks. A task
// is a range [s, e) of the primitive reference arrays plus the node index `ni` of
// the subtree root. With one triangle per leaf a range of n triangles is a subtree
// of exactly 2n - 1 nodes, so the partition alone fixes where every child goes:
// left child at ni + 1, right child at ni + 1 + (2 * nl - 1). Disjoint ranges are
// therefore built by different work-items without any coordination, and the tree
// does not depend on which work-item ran first.
//
// A wave's work-items take its tasks one at a time, in the host's order (biggest
// first), from the counter `next`, until none is left; the host launches a few
// work-items a core, not one a task. PoCL's pthread device deals work-groups to
// its threads in chunks of 1 + (groups left) / threads, so with one task a
// work-item the first thread took the biggest half of a wave's tasks and more
// (5 of 8 equal ones), and the other core idled for the last of them.
//
// A task builds its range with an explicit stack (OpenCL C has no recursion). It
// always continues with the smaller child and pushes the larger, so the stack
// never holds more than log2(n) + 1 entries. Children with at least `cutoff`
// triangles are not built here but emitted to `out_tasks`, so the host can run
// them as the next wave of parallel tasks (cutoff 0 builds everything).
//
// The builders never read a triangle through an index: each primitive is a
// 32-byte reference (its float32 box and its input index, `ref_t`) and the
// arrays of references themselves are partitioned, so every pass over a node
// streams memory in order. The centroid is recomputed from the reference as
// sah.box_centroids computes it, 0.5 * ((double)lo + (double)hi), bit for bit.
//
// Split choice, identical in rayfarm/bvh_cache/reference.py (the float64 numpy
// reference): costs are computed in double from the float32 boxes with
// FP_CONTRACT off, and ties are broken by (cost, |2 nl - n|, axis, position), so
// the reference and these kernels build the very same tree.
//
// The layout defines (rf_node, RF_*) are prepended from layout.opencl_defines();
// RF_BINS, RF_STACK and RF_SMALL come from builders.py.

#pragma OPENCL FP_CONTRACT OFF
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

typedef struct { float3 lo; float3 hi; } box_t;

// A primitive reference: its box and its index in the input, 32 bytes laid out
// lo xyz, tri, hi xyz, pad (builders.REF_DTYPE). The index rides in lo.w as raw
// bits (ref_tri), so a box is two aligned loads; w is never computed with.
typedef struct { float4 lo; float4 hi; } ref_t;

inline int ref_tri(ref_t r) { return as_int(r.lo.w); }

inline box_t box_empty(void)
{
    box_t b;
    b.lo = (float3)(INFINITY);
    b.hi = (float3)(-INFINITY);
    return b;
}

inline box_t ref_box(ref_t r)
{
    box_t b;
    b.lo = r.lo.xyz;
    b.hi = r.hi.xyz;
    return b;
}

// The split key of every builder, exactly sah.box_centroids.
inline double ref_cent(ref_t r, int axis)
{
    const float *lo = (const float *)&r.lo, *hi = (const float *)&r.hi;
    return 0.5 * ((double)lo[axis] + (double)hi[axis]);
}

inline double comp3(double3 v, int axis)
{
    return axis == 0 ? v.x : (axis == 1 ? v.y : v.z);
}

inline double3 ref_cent3(ref_t r)
{
    double3 lo = (double3)((double)r.lo.x, (double)r.lo.y, (double)r.lo.z);
    double3 hi = (double3)((double)r.hi.x, (double)r.hi.y, (double)r.hi.z);
    return 0.5 * (lo + hi);
}

// fmin and fmax as PoCL computes them for non-NaN operands (x < y ? x : y, and
// y when they are equal, so -0.0 against 0.0 gives the same bits), written with
// the vector ?: operator, a compare and a blend: PoCL calls its library fmin,
// fmax, select and abs out of line, which cost ~25% of a build.
inline float3 vmin3(float3 x, float3 y) { return x < y ? x : y; }
inline float3 vmax3(float3 x, float3 y) { return x > y ? x : y; }
inline double3 dvmin3(double3 x, double3 y) { return x < y ? x : y; }
inline double3 dvmax3(double3 x, double3 y) { return x > y ? x : y; }
inline int iabs(int x) { return x < 0 ? -x : x; }

inline void box_grow(box_t *b, box_t o)
{
    b->lo = vmin3(b->lo, o.lo);
    b->hi = vmax3(b->hi, o.hi);
}

// box_grow that keeps b's corner where they tie: the fold of box_grow over a
// sequence visited back to front.
inline void box_grow_first(box_t *b, box_t o)
{
    b->lo = vmin3(o.lo, b->lo);
    b->hi = vmax3(o.hi, b->hi);
}

// Surface area in double, in exactly the operation order of sah.surface_area.
// In vectors: p = (dx * dy, dy * dz, dz * dx), then (p.x + p.y) + p.z, the same
// IEEE operations (a product does not depend on its operands' order).
inline double box_area(box_t b)
{
    double3 lo = (double3)((double)b.lo.x, (double)b.lo.y, (double)b.lo.z);
    double3 hi = (double3)((double)b.hi.x, (double)b.hi.y, (double)b.hi.z);
    double3 d = hi - lo;
    double3 p = d * d.yzx;
    return 2.0 * (p.x + p.y + p.z);
}

// Is candidate (cost, dist, axis, pos) better than the best so far? Lexicographic.
// Written with & and | so that callers can take it as a select, not a branch.
inline bool better(double cost, int dist, int axis, int pos,
                   double bcost, int bdist, int baxis, int bpos)
{
    return (cost < bcost)
           | ((cost == bcost) & ((dist < bdist) | ((dist == bdist) & ((axis < baxis) | ((axis == baxis) & (pos < bpos))))));
}

// The best candidate so far, as `better` orders them (axis 3: none yet).
typedef struct { double cost; int dist, axis, pos; } cand_t;

inline cand_t cand_none(void)
{
    cand_t c = {INFINITY, INT_MAX, 3, INT_MAX};
    return c;
}

// Take (cost, dist, axis, pos) if it is valid and better, with selects.
inline void cand_take(cand_t *b, bool valid, double cost, int dist, int axis, int pos)
{
    bool take = valid & better(cost, dist, axis, pos, b->cost, b->dist, b->axis, b->pos);
    b->cost = take ? cost : b->cost;
    b->dist = take ? dist : b->dist;
    b->axis = take ? axis : b->axis;
    b->pos = take ? pos : b->pos;
}

// cand_take within one axis's sweep, which meets its planes in descending order:
// the axis ties and each position is smaller than the best's, so `better` comes
// down to the cost and then the distance (the first candidate beats the empty
// best by its finite cost). The full compare chain, in both sweeps that take
// this, was ~4 % of a Sibenik build.
inline void cand_take_down(cand_t *b, bool valid, double cost, int dist, int axis, int pos)
{
    bool take = valid & ((cost < b->cost) | ((cost == b->cost) & (dist <= b->dist)));
    b->cost = take ? cost : b->cost;
    b->dist = take ? dist : b->dist;
    b->axis = take ? axis : b->axis;
    b->pos = take ? pos : b->pos;
}

inline void write_leaf(__global rf_node *nodes, __global int *tri_order, int ni, int s, ref_t r)
{
    __global rf_node *nd = nodes + ni;
    nd->bmin[0] = r.lo.x; nd->bmin[1] = r.lo.y; nd->bmin[2] = r.lo.z;
    nd->bmax[0] = r.hi.x; nd->bmax[1] = r.hi.y; nd->bmax[2] = r.hi.z;
    nd->node_count = 1u;
    nd->extra = (uint)s;  // leaf-order triangle index: ordered traversal needs no counting
    tri_order[s] = ref_tri(r);
}

inline void write_inner(__global rf_node *nodes, int ni, int n, box_t b, int axis)
{
    __global rf_node *nd = nodes + ni;
    nd->bmin[0] = b.lo.x; nd->bmin[1] = b.lo.y; nd->bmin[2] = b.lo.z;
    nd->bmax[0] = b.hi.x; nd->bmax[1] = b.hi.y; nd->bmax[2] = b.hi.z;
    nd->node_count = (uint)(2 * n - 1);
    nd->extra = (uint)axis;  // split axis, for near-child-first traversal
}

// ---------------------------------------------------------------------------
// References: from triangles, and sorted by centroid per axis.
// ---------------------------------------------------------------------------

// numpy's minimum / maximum (a < b ? a : b), so that a box corner of -0.0 vs 0.0
// comes out with the very bits sah.triangle_boxes gives.
inline float np_min(float a, float b) { return a < b ? a : b; }
inline float np_max(float a, float b) { return a > b ? a : b; }

// One work-item per triangle: its box, exactly sah.triangle_boxes, and its index.
__kernel void make_refs(__global const float *tris, __global ref_t *refs)
{
    int t = get_global_id(0);
    __global const float *v = tris + 9 * t;
    float lo[3], hi[3];
    for (int a = 0; a < 3; ++a) {
        lo[a] = np_min(np_min(v[a], v[3 + a]), v[6 + a]);
        hi[a] = np_max(np_max(v[a], v[3 + a]), v[6 + a]);
    }
    ref_t r;
    r.lo = (float4)(lo[0], lo[1], lo[2], as_float(t));
    r.hi = (float4)(hi[0], hi[1], hi[2], 0.0f);
    refs[t] = r;
}

// The centroid as an unsigned key with the same order (-0.0 is 0.0, as in numpy).
inline ulong cent_key(ref_t r, int axis)
{
    double c = ref_cent(r, axis);
    if (c == 0.0) c = 0.0;
    ulong u = as_ulong(c);
    return (u >> 63) ? ~u : (u | 0x8000000000000000UL);
}

// One work-item per axis: LSD radix sort (8 bits a pass, stable) of the
// references by centroid, starting from input order, so ties go by triangle
// index: numpy's stable argsort of the centroids. Passes whose byte is the same
// for every key are skipped. keys/vals: 2 * n each for this axis (ping-pong).
__kernel void sort_refs(__global const ref_t *refs, __global ref_t *sorted,
                        __global ulong *keys, __global int *vals, int n)
{
    int axis = get_global_id(0);
    __global ulong *k0 = keys + (size_t)axis * 2 * n, *k1 = k0 + n;
    __global int *v0 = vals + (size_t)axis * 2 * n, *v1 = v0 + n;
    uint hist[8][256];
    for (int d = 0; d < 8; ++d)
        for (int b = 0; b < 256; ++b) hist[d][b] = 0;
    for (int j = 0; j < n; ++j) {
        ulong u = cent_key(refs[j], axis);
        k0[j] = u;
        v0[j] = j;
        for (int d = 0; d < 8; ++d) hist[d][(u >> (8 * d)) & 255] += 1;
    }
    for (int d = 0; d < 8; ++d) {
        if (hist[d][(k0[0] >> (8 * d)) & 255] == (uint)n) continue;  // one bucket: order unchanged
        uint sum = 0;
        for (int b = 0; b < 256; ++b) { uint c = hist[d][b]; hist[d][b] = sum; sum += c; }
        for (int j = 0; j < n; ++j) {
            ulong u = k0[j];
            uint o = hist[d][(u >> (8 * d)) & 255]++;
            k1[o] = u;
            v1[o] = v0[j];
        }
        __global ulong *kt = k0; k0 = k1; k1 = kt;
        __global int *vt = v0; v0 = v1; v1 = vt;
    }
    __global ref_t *out = sorted + (size_t)axis * n;
    for (int j = 0; j < n; ++j) out[j] = refs[v0[j]];
}

// ---------------------------------------------------------------------------
// Children and the task stack, shared by both build kernels.
// ---------------------------------------------------------------------------

// A stack entry: the range task and, for binned, the node's bounds when they are
// already known (from the parent's bins and partition; known == 0 otherwise).
typedef struct {
    int4 task;
    box_t box;
    double3 cmin, cmax;
    int known;
} entry_t;

// Builders, for the code they share: which rule a pair of triangles is split by.
#define RF_PAIR_SWEEP 0
#define RF_PAIR_MEDIAN 1
#define RF_PAIR_BINNED 2

// A node of two triangles, written at once with its two leaves: 44% of all inner
// nodes, whose general pass would cost far more than the rule. r0, r1 are the
// pair in leaf-array order (axis 0's order for sweep and median).
//  sweep: every axis costs area(r0) + area(r1) at k = 1, so the tie-break takes
//    axis 0 and axis 0's order.
//  median: the axis of the larger centroid extent (the first on ties), its order.
//  binned: on an axis whose two centroids differ they fall in bins 0 and
//    RF_BINS - 1, so plane 1 costs the same on each such axis and the first one
//    wins; the smaller centroid goes left (the partition's swap). With no such
//    axis, the middle split: axis 0, order kept.
// The node box is the union in leaf-array order, as the general pass makes it.
inline void write_pair(int rule, __global rf_node *nodes, __global int *tri_order,
                       int ni, int s, ref_t r0, ref_t r1)
{
    box_t b = box_empty();
    box_grow(&b, ref_box(r0));
    box_grow(&b, ref_box(r1));
    double3 c0 = ref_cent3(r0), c1 = ref_cent3(r1);
    int axis = 0;
    bool swap = false;
    if (rule == RF_PAIR_MEDIAN) {
        double3 d = c1 - c0;
        double3 ext = d < 0.0 ? -d : d;  // c(last) - c(first) on each axis's order
        double e0 = ext.x, e1 = ext.y, e2 = ext.z;
        axis = 0;
        if (e1 > e0) axis = 1;
        if (e2 > (axis == 0 ? e0 : e1)) axis = 2;
        double a0 = comp3(c0, axis), a1 = comp3(c1, axis);
        swap = a1 < a0 || (a1 == a0 && ref_tri(r1) < ref_tri(r0));
    } else if (rule == RF_PAIR_BINNED) {
        axis = c0.x != c1.x ? 0 : (c0.y != c1.y ? 1 : (c0.z != c1.z ? 2 : 3));
        if (axis == 3) axis = 0;
        else swap = comp3(c1, axis) < comp3(c0, axis);
    }
    write_inner(nodes, ni, 2, b, axis);
    write_leaf(nodes, tri_order, ni + 1, s, swap ? r1 : r0);
    write_leaf(nodes, tri_order, ni + 2, s + 1, swap ? r0 : r1);
}

// Queue one child: a leaf or a pair is written at once, a big range is emitted
// for the next wave, the rest goes on the stack.
inline void push_child(entry_t *stack, int *sp, entry_t k, int cutoff, int rule,
                       __global int4 *out_tasks, __global volatile int *out_count,
                       __global rf_node *nodes, __global int *tri_order, __global const ref_t *leaf_refs)
{
    int n = k.task.y - k.task.x;
    if (n == 1) {
        write_leaf(nodes, tri_order, k.task.z, k.task.x, leaf_refs[k.task.x]);
    } else if (n == 2) {
        write_pair(rule, nodes, tri_order, k.task.z, k.task.x, leaf_refs[k.task.x], leaf_refs[k.task.x + 1]);
    } else if (cutoff > 0 && n >= cutoff) {
        int slot = atomic_inc(out_count);
        out_tasks[slot] = k.task;
    } else {
        stack[(*sp)++] = k;
    }
}

// Queue both children of [s, e) split at s + nl, the larger first so that the
// smaller pops first.
inline void push_children(entry_t *stack, int *sp, entry_t *kids, int cutoff, int rule,
                          __global int4 *out_tasks, __global volatile int *out_count,
                          __global rf_node *nodes, __global int *tri_order, __global const ref_t *leaf_refs)
{
    int nl = kids[0].task.y - kids[0].task.x, nr = kids[1].task.y - kids[1].task.x;
    int big = nr >= nl ? 1 : 0;
    push_child(stack, sp, kids[big], cutoff, rule, out_tasks, out_count, nodes, tri_order, leaf_refs);
    push_child(stack, sp, kids[1 - big], cutoff, rule, out_tasks, out_count, nodes, tri_order, leaf_refs);
}

inline void child_tasks(entry_t *kids, int4 task, int nl)
{
    kids[0].task = (int4)(task.x, task.x + nl, task.z + 1, task.w + 1);
    kids[1].task = (int4)(task.x + nl, task.y, task.z + 2 * nl, task.w + 1);
    kids[0].known = kids[1].known = 0;
}

// ---------------------------------------------------------------------------
// sweep (mode 0) and median (mode 1) over three centroid-sorted reference arrays.
// refs holds 3 * n_tris references: axis a's order at refs + a * n_tris, sorted
// by (centroid on a, triangle index).
// ---------------------------------------------------------------------------

// Is r left of the split whose first right reference is p, on the split axis?
// The split axis's order is (centroid, index), so this is that order's test.
inline bool left_of(ref_t r, double pc, int pt, int axis)
{
    double c = ref_cent(r, axis);
    return c < pc || (c == pc && ref_tri(r) < pt);
}

// Stable partition of one axis's range: left references are compacted in place
// (the write never passes the read), right ones go through tmp.
inline void stable_partition(__global ref_t *rb, __global ref_t *tmp, int s, int e, int nl,
                             double pc, int pt, int axis)
{
    int l = s, r = s;
    for (int j = s; j < e; ++j) {
        ref_t x = rb[j];
        if (left_of(x, pc, pt, axis)) rb[l++] = x; else tmp[r++] = x;
    }
    for (int j = s; j < r; ++j) rb[s + nl + (j - s)] = tmp[j];
}

// Choose the split of [s, e): returns nl, sets *axis and *node_box.
inline int choose_sorted_split(int mode, int s, int e, int n_tris,
                               __global const ref_t *refs, __global double *scratch,
                               int *axis, box_t *node_box)
{
    int n = e - s;
    double ext[3];
    for (int a = 0; a < 3; ++a) {
        __global const ref_t *ra = refs + a * n_tris;
        ext[a] = ref_cent(ra[e - 1], a) - ref_cent(ra[s], a);
    }
    if (mode == 1 || (ext[0] == 0.0 && ext[1] == 0.0 && ext[2] == 0.0)) {
        // Object median on the longest centroid axis; identical centroids (all
        // extents 0) land here too and are split in the middle by index.
        box_t b = box_empty();
        for (int j = s; j < e; ++j) box_grow(&b, ref_box(refs[j]));
        *node_box = b;
        int best = 0;
        if (ext[1] > ext[best]) best = 1;
        if (ext[2] > ext[best]) best = 2;
        *axis = best;
        return n / 2;
    }
    double bcost = INFINITY;
    int bdist = INT_MAX, baxis = 3, bk = INT_MAX;
    for (int a = 0; a < 3; ++a) {
        __global const ref_t *ra = refs + a * n_tris;
        // forward: scratch[s + k - 1] = area of the first k boxes
        box_t l = box_empty();
        for (int j = s; j < e - 1; ++j) {
            box_grow(&l, ref_box(ra[j]));
            scratch[j] = box_area(l);
        }
        if (a == 0) {
            box_grow(&l, ref_box(ra[e - 1]));
            *node_box = l;
        }
        // backward: right box of the last n - k, cost for every k
        box_t r = box_empty();
        for (int j = e - 1; j > s; --j) {
            box_grow(&r, ref_box(ra[j]));
            int k = j - s;
            double cost = scratch[j - 1] * (double)k + box_area(r) * (double)(n - k);
            int dist = iabs(2 * k - n);
            if (better(cost, dist, a, k, bcost, bdist, baxis, bk)) {
                bcost = cost; bdist = dist; baxis = a; bk = k;
            }
        }
    }
    *axis = baxis;
    return bk;
}

// One task of build_sorted: the range `first`, built with its children below cutoff.
inline void sorted_task(__global ref_t *refs, __global ref_t *tmp, __global double *scratch,
                        __global rf_node *nodes, __global int *tri_order, int4 first,
                        __global int4 *out_tasks, __global volatile int *out_count,
                        int n_tris, int cutoff, int mode)
{
    entry_t stack[RF_STACK];
    int sp = 0;
    if (first.y - first.x == 1) {
        write_leaf(nodes, tri_order, first.z, first.x, refs[first.x]);
        return;
    }
    stack[sp].task = first;
    stack[sp++].known = 0;
    while (sp > 0) {
        int4 task = stack[--sp].task;
        int s = task.x, e = task.y, ni = task.z;
        int axis;
        box_t b;
        int nl = choose_sorted_split(mode, s, e, n_tris, refs, scratch, &axis, &b);
        write_inner(nodes, ni, e - s, b, axis);
        ref_t p = refs[axis * n_tris + s + nl];
        double pc = ref_cent(p, axis);
        for (int a = 0; a < 3; ++a)
            if (a != axis) stable_partition(refs + a * n_tris, tmp, s, e, nl, pc, ref_tri(p), axis);
        // all three orders now hold the same sets; leaves read axis 0's
        entry_t kids[2];
        child_tasks(kids, task, nl);
        push_children(stack, &sp, kids, cutoff, mode == 1 ? RF_PAIR_MEDIAN : RF_PAIR_SWEEP,
                      out_tasks, out_count, nodes, tri_order, refs);
    }
}

__kernel void build_sorted(__global ref_t *refs,           // 3 * n_tris, sorted per axis
                           __global ref_t *tmp,            // n_tris
                           __global double *scratch,       // n_tris
                           __global rf_node *nodes,        // 2 n_tris - 1
                           __global int *tri_order,        // n_tris
                           __global const int4 *tasks,
                           __global int4 *out_tasks,
                           __global volatile int *out_count,
                           int n_tris, int cutoff, int mode,
                           __global volatile int *next, int n_tasks)
{
    for (int t = atomic_inc(next); t < n_tasks; t = atomic_inc(next))
        sorted_task(refs, tmp, scratch, nodes, tri_order, tasks[t], out_tasks, out_count, n_tris, cutoff, mode);
}

// ---------------------------------------------------------------------------
// binned SAH (Wald 2007) over one reference array, partitioned in place.
// ---------------------------------------------------------------------------

// A bin's box is one float8, (lo xyz, -, -hi xyz, -), so that growing it is one
// 8-wide min: min(-a, -b) takes the same operand as max(a, b) does, ties
// included, and negation is exact both ways.
typedef struct {
    float8 box[3][RF_BINS];
    int count[3][RF_BINS];
} bins_t;

inline float8 bin_empty(void) { return (float8)(INFINITY); }

// A reference's box as a bin box: its 32 bytes as one float8 with the hi lanes'
// sign flipped (exact, as negation is). Lanes 3 and 7 (the index bits, the pad)
// are never read from a bin, so they are left as they come: no blend.
inline float8 bin_box(ref_t r)
{
    const uint8 hi_sign = (uint8)(0u, 0u, 0u, 0u, 0x80000000u, 0x80000000u, 0x80000000u, 0x80000000u);
    return as_float8(as_uint8((float8)(r.lo, r.hi)) ^ hi_sign);
}

inline box_t box_of_bin(float8 v)
{
    box_t b;
    b.lo = v.s012;
    b.hi = -v.s456;
    return b;
}

inline void bin_grow(float8 *v, float8 o) { *v = *v < o ? *v : o; }

// Empty bins: the boxes and the counts as two loops, each a run of wide stores.
inline void bins_clear(bins_t *bins)
{
    for (int a = 0; a < 3; ++a)
        for (int k = 0; k < RF_BINS; ++k) bins->box[a][k] = bin_empty();
    for (int a = 0; a < 3; ++a)
        for (int k = 0; k < RF_BINS; ++k) bins->count[a][k] = 0;
}

// Per axis, the bin scale (0 where all centroids share one coordinate: that axis
// cannot be split).
inline void bin_scales(double3 cmin, double3 cmax, double *scale)
{
    double3 ext = cmax - cmin;
    scale[0] = ext.x > 0.0 ? (double)RF_BINS / ext.x : 0.0;
    scale[1] = ext.y > 0.0 ? (double)RF_BINS / ext.y : 0.0;
    scale[2] = ext.z > 0.0 ? (double)RF_BINS / ext.z : 0.0;
}

// The bounds pass, for a range whose parent did not leave them: the node box and
// the centroid bounds per axis.
inline void binned_bounds(__global const ref_t *refs, int s, int e, entry_t *en)
{
    box_t b = box_empty();
    double3 cmin = (double3)(INFINITY), cmax = (double3)(-INFINITY);
    for (int j = s; j < e; ++j) {
        ref_t r = refs[j];
        box_grow(&b, ref_box(r));
        double3 c = ref_cent3(r);
        cmin = dvmin3(cmin, c);
        cmax = dvmax3(cmax, c);
    }
    en->box = b;
    en->cmin = cmin;
    en->cmax = cmax;
    en->known = 1;
}

// A reference's bin on each axis, (int)((c - cmin) * scale) and at most
// RF_BINS - 1 (reference.py's rule), on all three axes at once: the same IEEE
// operations, in vectors.
inline int3 ref_bins(ref_t r, double3 cmin3, double3 scale3)
{
    int3 k = convert_int3((ref_cent3(r) - cmin3) * scale3);
    return k < RF_BINS - 1 ? k : (int3)(RF_BINS - 1);
}

// Grow a reference's bins. An axis that cannot be split has scale 0: all its
// references land in bin 0, which binned_choose never reads, so no test here.
inline void bins_add(bins_t *bins, ref_t r, int3 k)
{
    float8 tb = bin_box(r);
    bin_grow(&bins->box[0][k.x], tb); bins->count[0][k.x] += 1;
    bin_grow(&bins->box[1][k.y], tb); bins->count[1][k.y] += 1;
    bin_grow(&bins->box[2][k.z], tb); bins->count[2][k.z] += 1;
}

// Bin every reference's box on every splittable axis, and keep its three bins
// at its position in `kept` (4 bytes a position; RF_BINS <= 256): the partition
// that follows reads each side from there (kept_bin) instead of working out the
// bin again.
inline void binned_fill(bins_t *bins, __global const ref_t *refs, __global uchar4 *kept,
                        int s, int e, double3 cmin3, const double *scale)
{
    bins_clear(bins);
    double3 scale3 = (double3)(scale[0], scale[1], scale[2]);
    for (int j = s; j < e; ++j) {
        ref_t r = refs[j];
        int3 k = ref_bins(r, cmin3, scale3);
        bins_add(bins, r, k);
        kept[j] = (uchar4)(convert_uchar3(k), 0);
    }
}

// The bin on `axis` that binned_fill kept for the reference at position p.
inline int kept_bin(__global const uchar4 *kept, int p, int axis)
{
    return ((__global const uchar *)(kept + p))[axis];
}

// Cost the planes between bins; plane p puts bins [0, p) left. Returns the best
// plane and sets *axis, or returns 0 when no plane has triangles on both sides.
// Only planes right after a non-empty bin are costed: the planes across a run of
// empty bins all have the same boxes and counts, so the same cost, and the
// tie-break (smallest p) picks the first of them anyway. So each axis first
// lists its non-empty bins (with no branch: every bin is written, only a
// non-empty one advances), and the sweeps walk that list: no branch on a count,
// which the sweeps mispredicted. Each axis keeps its own best (`better` is a
// total order on (axis, plane), so they merge to the same winner).
inline int binned_choose(const bins_t *bins, const double *scale, int n, int *axis)
{
    cand_t best[3] = {cand_none(), cand_none(), cand_none()};
    for (int a = 0; a < 3; ++a) {
        if (scale[a] == 0.0) continue;
        int full[RF_BINS], m = 0;
        for (int k = 0; k < RF_BINS; ++k) {
            full[m] = k;
            m += bins->count[a][k] != 0;
        }
        // plane full[q] + 1 for q < m - 1: bins full[0..q] left, the rest right
        double left_area[RF_BINS];
        int left_count[RF_BINS];
        float8 l = bin_empty();
        int nl = 0;
        for (int q = 0; q < m - 1; ++q) {
            bin_grow(&l, bins->box[a][full[q]]);
            nl += bins->count[a][full[q]];
            left_area[q] = box_area(box_of_bin(l));
            left_count[q] = nl;
        }
        float8 r = bin_empty();
        for (int q = m - 2; q >= 0; --q) {
            bin_grow(&r, bins->box[a][full[q + 1]]);
            int nlp = left_count[q];
            double cost = left_area[q] * (double)nlp + box_area(box_of_bin(r)) * (double)(n - nlp);
            cand_take_down(&best[a], true, cost, iabs(2 * nlp - n), a, full[q] + 1);
        }
    }
    cand_take(&best[0], true, best[1].cost, best[1].dist, best[1].axis, best[1].pos);
    cand_take(&best[0], true, best[2].cost, best[2].dist, best[2].axis, best[2].pos);
    *axis = best[0].axis;
    return best[0].axis == 3 ? 0 : best[0].pos;
}

// In-place partition, left = centroids in bins below the plane. Returns nl. It
// also leaves each side's box and centroid bounds in kids (each reference is
// classified exactly once), so the children need no bounds pass of their own.
// A box is the fold of box_grow over the child's final order, as a bounds pass
// would make it, bit for bit: where corners tie (-0.0 and 0.0) the last one in
// that order wins. Left references are classified in their final order; right
// ones in the reverse of it, so for them the earlier one wins (box_grow_first).
//
// A reference's side is its bin on the split axis as binned_fill kept it, at the
// position p it had before the partition began: the reference at i came from i
// after a left, and from the old j after a swap. A byte load and a compare put
// the branch, mispredicted often (on a soup about as often as a coin), on a
// short path, not behind the centroid's bin worked out again.
inline int binned_partition(__global ref_t *refs, __global const uchar4 *kept, int s, int e,
                            int axis, int plane, entry_t *kids)
{
    double3 lmin = (double3)(INFINITY), lmax = (double3)(-INFINITY);
    double3 rmin = lmin, rmax = lmax;
    box_t lbox = box_empty(), rbox = box_empty();
    int i = s, j = e - 1, p = s;
    while (i <= j) {
        ref_t r = refs[i];
        double3 c = ref_cent3(r);
        if (kept_bin(kept, p, axis) < plane) {
            box_grow(&lbox, ref_box(r));
            lmin = dvmin3(lmin, c);
            lmax = dvmax3(lmax, c);
            p = ++i;
        } else {
            box_grow_first(&rbox, ref_box(r));
            rmin = dvmin3(rmin, c);
            rmax = dvmax3(rmax, c);
            refs[i] = refs[j];
            refs[j] = r;
            p = j--;
        }
    }
    kids[0].cmin = lmin; kids[0].cmax = lmax; kids[0].box = lbox;
    kids[1].cmin = rmin; kids[1].cmax = rmax; kids[1].box = rbox;
    return i - s;
}

// A box in double, for the small-range sweeps: its corners converted once per
// reference instead of at every area. Converting a float to double is exact and
// keeps the order (and the tie of -0.0 with 0.0), so a fold of dvmin3 / dvmax3
// over converted corners is the converted fold of vmin3 / vmax3, and its area is
// box_area's, bit for bit.
typedef struct { double3 lo, hi; } dbox_t;

inline dbox_t dbox_empty(void)
{
    dbox_t b;
    b.lo = (double3)(INFINITY);
    b.hi = (double3)(-INFINITY);
    return b;
}

inline dbox_t ref_dbox(ref_t r)
{
    dbox_t b;
    b.lo = (double3)((double)r.lo.x, (double)r.lo.y, (double)r.lo.z);
    b.hi = (double3)((double)r.hi.x, (double)r.hi.y, (double)r.hi.z);
    return b;
}

inline void dbox_grow(dbox_t *b, dbox_t o)
{
    b->lo = dvmin3(b->lo, o.lo);
    b->hi = dvmax3(b->hi, o.hi);
}

// box_area's operations on a box already in double.
inline double dbox_area(dbox_t b)
{
    double3 d = b.hi - b.lo;
    double3 p = d * d.yzx;
    return 2.0 * (p.x + p.y + p.z);
}

// A small range (2..RF_SMALL references) is built to the end in private memory,
// by the same rules. A bin never decreases as the centroid grows, so a list of
// the node's references sorted by centroid on an axis is sorted by bin too: the
// planes after the non-empty bins are where the bin changes along it, and their
// prefix and suffix boxes and counts are the unions and counts binned_choose
// sees, without filling 3 * RF_BINS bins per node. Each axis's list is sorted
// once for the whole small subtree and stably partitioned with every split (as
// the sweep builder's arrays are). The references themselves are partitioned by
// binned_partition's swap sequence, so leaves come out in the same order.
// Every loop here runs a count fixed by the node's size, with selects instead
// of branches on the data: at these sizes the branches on centroids, bins and
// sides were mispredicted often enough to cost more than the work they skipped.
typedef struct {
    ref_t r[RF_SMALL];          // by id: the range as loaded
    dbox_t d[RF_SMALL];         // by id: the box in double, for the sweeps
    double3 c[RF_SMALL];        // centroids, by id
    double ca[3][RF_SMALL];     // the same, one array per axis, +inf past the range
    int4 bin[RF_SMALL];         // by id: its bins on the three axes in the current node
    uchar pos[RF_SMALL];        // id at each position of the range, swapped as refs would be
    uchar ord[3][RF_SMALL];     // ids sorted by centroid on each axis, node ranges contiguous
} small_t;
// the sides of a split are a bit mask by id
typedef char rf_check_small[(RF_SMALL <= 32) ? 1 : -1];

inline int comp4(int4 v, int axis)
{
    return axis == 0 ? v.x : (axis == 1 ? v.y : v.z);
}

// The best plane of node [s, e) (0 if none), its axis, the node box and the
// chosen axis's bin parameters; leaves every reference's bins in m->bin.
inline int small_choose(small_t *m, int s, int e, int *axis, box_t *node_box,
                        double *cmin_out, double *scale_out)
{
    int n = e - s;
    double3 cmin3 = (double3)(INFINITY), cmax3 = (double3)(-INFINITY);
    double scale[3];
    box_t b = box_empty();
    for (int j = s; j < e; ++j) {
        int id = m->pos[j];
        box_grow(&b, ref_box(m->r[id]));  // in position order, as a bounds pass
        cmin3 = dvmin3(cmin3, m->c[id]);
        cmax3 = dvmax3(cmax3, m->c[id]);
    }
    *node_box = b;
    bin_scales(cmin3, cmax3, scale);
    double3 scale3 = (double3)(scale[0], scale[1], scale[2]);
    for (int j = s; j < e; ++j) {  // ref_bins's rule on all three axes at once
        int id = m->pos[j];
        int3 k = convert_int3((m->c[id] - cmin3) * scale3);
        m->bin[id] = (int4)(k < RF_BINS - 1 ? k : (int3)(RF_BINS - 1), 0);
    }
    // An axis that cannot be split has all its references in bin 0, so no bin
    // changes along it and it has no candidate plane: no test of its scale.
    // The candidates are distinct (axis, plane) pairs and `better` is a total
    // order on them, so visiting the axes together picks the same plane.
    double left_area[3][RF_SMALL];
    dbox_t l[3] = {dbox_empty(), dbox_empty(), dbox_empty()};
    for (int j = 0; j < n - 1; ++j)
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            dbox_grow(&l[a], m->d[m->ord[a][s + j]]);
            left_area[a][j] = dbox_area(l[a]);
        }
    cand_t best[3] = {cand_none(), cand_none(), cand_none()};  // one chain of selects per axis
    dbox_t r[3] = {dbox_empty(), dbox_empty(), dbox_empty()};
    for (int j = n - 1; j >= 1; --j) {
        int dist = iabs(2 * j - n);
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            dbox_grow(&r[a], m->d[m->ord[a][s + j]]);
            // a candidate where the bin changes: the plane after bin `prev`
            int bin = comp4(m->bin[m->ord[a][s + j]], a), prev = comp4(m->bin[m->ord[a][s + j - 1]], a);
            double cost = left_area[a][j - 1] * (double)j + dbox_area(r[a]) * (double)(n - j);
            cand_take_down(&best[a], bin != prev, cost, dist, a, prev + 1);
        }
    }
    cand_take(&best[0], true, best[1].cost, best[1].dist, best[1].axis, best[1].pos);
    cand_take(&best[0], true, best[2].cost, best[2].dist, best[2].axis, best[2].pos);
    *axis = best[0].axis;
    if (best[0].axis == 3) return 0;
    *cmin_out = comp3(cmin3, best[0].axis);
    *scale_out = scale[best[0].axis];
    return best[0].pos;
}

// Stable partition of one axis's list over [s, e) by the side mask `left`:
// every id is written to both sides' next slot, and only its own side advances.
inline void small_partition(small_t *m, int a, int s, int e, int nl, uint left)
{
    uchar tmp[RF_SMALL];
    uchar *ord = m->ord[a];
    int l = s, r = 0;
    for (int j = s; j < e; ++j) {  // l <= j: a slot is written after it is read
        uchar id = ord[j];
        int side = (left >> id) & 1u;
        ord[l] = id;
        tmp[r] = id;
        l += side;
        r += 1 - side;
    }
    for (int j = 0; j < r; ++j) ord[s + nl + j] = tmp[j];
}

// binned_partition's swaps on m->pos, by the side mask: each step either keeps
// the id at i (left) or swaps it with the one at j (right), written as selects,
// so the loop runs exactly n steps.
inline void small_swaps(small_t *m, int s, int e, uint left)
{
    int i = s, j = e - 1;
    for (int step = s; step < e; ++step) {
        uchar id = m->pos[i], o = m->pos[j];
        int side = (left >> id) & 1u;
        m->pos[i] = side ? id : o;
        m->pos[j] = side ? o : id;
        i += side;
        j -= 1 - side;
    }
}

inline void build_small(__global const ref_t *refs, int4 task,
                        __global rf_node *nodes, __global int *tri_order)
{
    small_t m;
    int base = task.x, n0 = task.y - task.x;
    for (int j = 0; j < RF_SMALL; ++j) {
        m.ca[0][j] = m.ca[1][j] = m.ca[2][j] = INFINITY;
        m.pos[j] = (uchar)j;
    }
    for (int j = 0; j < n0; ++j) {
        m.r[j] = refs[base + j];
        m.d[j] = ref_dbox(m.r[j]);
        m.c[j] = ref_cent3(m.r[j]);
        m.ca[0][j] = m.c[j].x; m.ca[1][j] = m.c[j].y; m.ca[2][j] = m.c[j].z;
    }
    // Sort by centroid, ties by id, as ranks: an id's slot is the number of ids
    // before it in that order (the +inf padding is after every centroid).
    for (int a = 0; a < 3; ++a) {
        const double *ca = m.ca[a];
        for (int j = 0; j < n0; ++j) {
            double c = ca[j];
            int rank = 0;
            for (int q = 0; q < RF_SMALL; ++q) rank += (ca[q] < c) | ((ca[q] == c) & (q < j));
            m.ord[a][rank] = (uchar)j;
        }
    }
    int4 stack[RF_SMALL];
    int sp = 0;
    stack[sp++] = (int4)(0, n0, task.z, 0);
    while (sp > 0) {
        int4 t = stack[--sp];
        int s = t.x, e = t.y, n = e - s;
        if (n == 1) {
            write_leaf(nodes, tri_order, t.z, base + s, m.r[m.pos[s]]);
            continue;
        }
        if (n == 2) {
            write_pair(RF_PAIR_BINNED, nodes, tri_order, t.z, base + s, m.r[m.pos[s]], m.r[m.pos[s + 1]]);
            continue;
        }
        int axis;
        box_t b;
        double cmin = 0.0, scale = 0.0;
        int plane = small_choose(&m, s, e, &axis, &b, &cmin, &scale);
        uint left = 0;  // by id: in the left child
        int nl;
        if (plane == 0) {
            axis = 0;  // identical centroids: split in the middle
            nl = n / 2;
            for (int j = s; j < s + nl; ++j) left |= 1u << m.pos[j];
        } else {
            nl = 0;  // m.bin holds this node's bins
            for (int j = s; j < e; ++j) {
                int id = m.pos[j];
                int side = comp4(m.bin[id], axis) < plane;
                left |= (uint)side << id;
                nl += side;
            }
            small_swaps(&m, s, e, left);
        }
        write_inner(nodes, t.z, n, b, axis);
        for (int a = 0; a < 3; ++a)
            if (plane == 0 || a != axis) small_partition(&m, a, s, e, nl, left);  // the split axis's list is split already
        int4 lk = (int4)(s, s + nl, t.z + 1, 0), rk = (int4)(s + nl, e, t.z + 2 * nl, 0);
        if (n - nl >= nl) { stack[sp++] = rk; stack[sp++] = lk; }
        else { stack[sp++] = lk; stack[sp++] = rk; }
    }
}

// One task of build_binned: the range `first`, built with its children below cutoff.
inline void binned_task(__global ref_t *refs, __global uchar4 *kept, __global rf_node *nodes,
                        __global int *tri_order, int4 first,
                        __global int4 *out_tasks, __global volatile int *out_count, int cutoff)
{
    entry_t stack[RF_STACK];
    int sp = 0;
    if (first.y - first.x == 1) {
        write_leaf(nodes, tri_order, first.z, first.x, refs[first.x]);
        return;
    }
    stack[sp].task = first;
    stack[sp++].known = 0;
    bins_t bins;
    while (sp > 0) {
        entry_t en = stack[--sp];
        int4 task = en.task;
        int s = task.x, e = task.y, ni = task.z, n = e - s;
        if (n <= RF_SMALL) {
            build_small(refs, task, nodes, tri_order);
            continue;
        }
        if (!en.known) binned_bounds(refs, s, e, &en);
        double scale[3];
        bin_scales(en.cmin, en.cmax, scale);
        binned_fill(&bins, refs, kept, s, e, en.cmin, scale);
        int axis;
        int plane = binned_choose(&bins, scale, n, &axis);
        entry_t kids[2];
        int nl;
        if (plane == 0) {
            // identical centroids (no plane separates them): split in the middle
            axis = 0;
            nl = n / 2;
            child_tasks(kids, task, nl);
        } else {
            nl = binned_partition(refs, kept, s, e, axis, plane, kids);
            child_tasks(kids, task, nl);
            kids[0].known = kids[1].known = 1;
        }
        write_inner(nodes, ni, n, en.box, axis);
        push_children(stack, &sp, kids, cutoff, RF_PAIR_BINNED, out_tasks, out_count, nodes, tri_order, refs);
    }
}

__kernel void build_binned(__global ref_t *refs,           // n_tris, partitioned in place
                           __global uchar4 *kept,          // n_tris: each one's bins (binned_fill)
                           __global rf_node *nodes,        // 2 n_tris - 1
                           __global int *tri_order,        // n_tris
                           __global const int4 *tasks,
                           __global int4 *out_tasks,
                           __global volatile int *out_count,
                           int n_tris, int cutoff,
                           __global volatile int *next, int n_tasks)
{
    for (int t = atomic_inc(next); t < n_tasks; t = atomic_inc(next))
        binned_task(refs, kept, nodes, tri_order, tasks[t], out_tasks, out_count, cutoff);
}

// ---------------------------------------------------------------------------
// binned, the top of the tree: one range split by many work-items.
//
// A range too big for one core (builders.py decides which) is cut into chunks
// of contiguous references (which work-items take one at a time, like a wave's
// tasks) and split in four launches:
// top_bin (each chunk's bins, and each reference's bins kept, as binned_fill
// keeps them), top_choose (one work-item per range: the bins merged in chunk
// order, the plane, the node), top_save (each chunk saves what other chunks will
// need of it) and top_place (each chunk writes its slots of the partitioned range
// in place, and the bounds of what it wrote); the last two read each side from
// the kept bins, by the reference's position before the partition. The result
// is binned_partition's, bit for bit:
//  * bins: a bin's box is a fold of bin_grow (the later operand wins a tie),
//    which is associative, so chunk folds merged in chunk order give the serial
//    fold's bits; counts are sums.
//  * the partition: binned_partition's swaps end in a closed form. With
//    M = s + nl, let R be the right references in [s, M] in ascending position
//    and L the left ones in [M, e) in descending position (|R| = |L| or
//    |L| + 1). Then slot p < M keeps a left reference and gets L[k] for the k-th
//    right one; slot e - 1 gets R[0]; slot p in [M, e - 1) gets x[p + 1] when it
//    is right, and R[k + 1] when x[p + 1] is L[k]. (The swaps read the range from
//    both ends: a left reference is followed by the next from the front, a right
//    one by the next from the back, and each lands at the next free slot of its
//    side.) Each chunk finds the ranks it needs from the other chunks' counts.
//  * bounds: each chunk folds the slots it wrote in slot order, per side of M,
//    and a child's bounds are these folds merged in chunk order: the fold over
//    the child's order, as a bounds pass would make it. (binned_partition folds
//    the right centroids back to front, so a centroid bound may differ from its
//    in the sign of a zero; c - cmin, and so every bin, is the same either way.)
// ---------------------------------------------------------------------------

// Bounds of one chunk's slots on each side of the split (side 0: slots < M).
typedef struct {
    float4 lo[2], hi[2];
    double4 cmin[2], cmax[2];
} part_t;
typedef char rf_check_part_bytes[(sizeof(part_t) == RF_PART_BYTES) ? 1 : -1];
typedef char rf_check_bins_bytes[(sizeof(bins_t) == RF_BINS_BYTES) ? 1 : -1];

// One range's split, as top_choose leaves it (builders.SPLIT_DTYPE).
typedef struct {
    int nl, axis, plane, pad;  // plane 0: the middle split, no partition
} split_t;
typedef char rf_check_split_bytes[(sizeof(split_t) == RF_SPLIT_BYTES) ? 1 : -1];

// A range of the top (builders.TOP_TASK_FIELDS, in this order): its references,
// its node, its chunks, and where its bounds are: the parts of the chunks that
// made it, on one side of their split.
typedef struct {
    int s, e, ni, chunk_first, chunk_count, part_first, part_count, side;
} top_task_t;
typedef char rf_check_top_task_bytes[(sizeof(top_task_t) == RF_TOP_TASK_BYTES) ? 1 : -1];

// A chunk: its slots [c0, c1) and its range's index (builders.TOP_CHUNK_FIELDS).
typedef struct { int c0, c1, task, pad; } top_chunk_t;
typedef char rf_check_top_chunk_bytes[(sizeof(top_chunk_t) == RF_TOP_CHUNK_BYTES) ? 1 : -1];

inline void part_empty(part_t *p)
{
    for (int side = 0; side < 2; ++side) {
        p->lo[side] = (float4)(INFINITY);
        p->hi[side] = (float4)(-INFINITY);
        p->cmin[side] = (double4)(INFINITY);
        p->cmax[side] = (double4)(-INFINITY);
    }
}

// Grow one side of a part by a reference, as binned_bounds grows a node.
inline void part_grow(part_t *p, int side, ref_t r)
{
    p->lo[side].xyz = vmin3(p->lo[side].xyz, r.lo.xyz);
    p->hi[side].xyz = vmax3(p->hi[side].xyz, r.hi.xyz);
    double3 c = ref_cent3(r);
    p->cmin[side].xyz = dvmin3(p->cmin[side].xyz, c);
    p->cmax[side].xyz = dvmax3(p->cmax[side].xyz, c);
}

// A range's box and centroid bounds: its parts merged in chunk order.
inline void top_bounds_of(__global const part_t *parts, top_task_t t, entry_t *en)
{
    box_t b = box_empty();
    double3 cmin = (double3)(INFINITY), cmax = (double3)(-INFINITY);
    for (int i = 0; i < t.part_count; ++i) {
        __global const part_t *p = parts + t.part_first + i;
        box_t pb;
        pb.lo = p->lo[t.side].xyz;
        pb.hi = p->hi[t.side].xyz;
        box_grow(&b, pb);
        cmin = dvmin3(cmin, p->cmin[t.side].xyz);
        cmax = dvmax3(cmax, p->cmax[t.side].xyz);
    }
    en->box = b;
    en->cmin = cmin;
    en->cmax = cmax;
    en->known = 1;
}

// Is the reference at position p left of the split? Its bin on the split axis,
// as top_bin kept it.
inline bool kept_left(__global const uchar4 *kept, int p, split_t sp)
{
    return kept_bin(kept, p, sp.axis) < sp.plane;
}

// The bounds of each chunk of the root, side 0 (the root has no split yet).
inline void top_bounds_chunk(int c, __global const ref_t *refs, __global const top_chunk_t *chunks,
                             __global part_t *parts_out)
{
    top_chunk_t ch = chunks[c];
    part_t p;
    part_empty(&p);
    for (int j = ch.c0; j < ch.c1; ++j) part_grow(&p, 0, refs[j]);
    parts_out[c] = p;
}

__kernel void top_bounds(__global const ref_t *refs, __global const top_chunk_t *chunks,
                         __global part_t *parts_out,
                         __global volatile int *next, int n_chunks)
{
    for (int c = atomic_inc(next); c < n_chunks; c = atomic_inc(next))
        top_bounds_chunk(c, refs, chunks, parts_out);
}

// Each chunk's bins, with its range's bin scales.
inline void top_bin_chunk(int c, __global const ref_t *refs, __global uchar4 *kept,
                          __global const top_task_t *tasks, __global const top_chunk_t *chunks,
                          __global const part_t *parts_in, __global bins_t *bins_out)
{
    top_chunk_t ch = chunks[c];
    entry_t en;
    top_bounds_of(parts_in, tasks[ch.task], &en);
    double scale[3];
    bin_scales(en.cmin, en.cmax, scale);
    bins_t bins;
    binned_fill(&bins, refs, kept, ch.c0, ch.c1, en.cmin, scale);
    bins_out[c] = bins;
}

__kernel void top_bin(__global const ref_t *refs, __global uchar4 *kept, __global const top_task_t *tasks,
                      __global const top_chunk_t *chunks, __global const part_t *parts_in,
                      __global bins_t *bins_out,
                      __global volatile int *next, int n_chunks)
{
    for (int c = atomic_inc(next); c < n_chunks; c = atomic_inc(next))
        top_bin_chunk(c, refs, kept, tasks, chunks, parts_in, bins_out);
}

// One work-item per range: its bins merged in chunk order, its plane and its node.
__kernel void top_choose(__global const top_task_t *tasks, __global const part_t *parts_in,
                         __global const bins_t *bins_in, __global split_t *splits,
                         __global rf_node *nodes)
{
    int ti = get_global_id(0);
    top_task_t t = tasks[ti];
    int n = t.e - t.s;
    entry_t en;
    top_bounds_of(parts_in, t, &en);
    double scale[3];
    bin_scales(en.cmin, en.cmax, scale);
    bins_t bins;
    bins_clear(&bins);
    for (int i = 0; i < t.chunk_count; ++i) {
        __global const bins_t *g = bins_in + t.chunk_first + i;
        for (int a = 0; a < 3; ++a)
            for (int k = 0; k < RF_BINS; ++k) {
                bin_grow(&bins.box[a][k], g->box[a][k]);
                bins.count[a][k] += g->count[a][k];
            }
    }
    int axis;
    int plane = binned_choose(&bins, scale, n, &axis);
    split_t sp;
    sp.plane = plane;
    sp.pad = 0;
    if (plane == 0) {
        // identical centroids (no plane separates them): split in the middle
        sp.axis = 0;
        sp.nl = n / 2;
    } else {
        int nl = 0;
        for (int k = 0; k < plane; ++k) nl += bins.count[axis][k];
        sp.axis = axis;
        sp.nl = nl;
    }
    write_inner(nodes, t.ni, n, en.box, sp.axis);
    splits[ti] = sp;
}

// Each chunk saves the references that change sides, in its own slots of
// `saved`: its part of R from c0 up, its part of L from c1 - 1 down (both in
// ascending position), counts[c] = (|R|, |L|) of the chunk; and the first
// reference after it (edges[c]), which its last slot may take.
inline void top_save_chunk(int c, __global const ref_t *refs, __global const uchar4 *kept,
                           __global ref_t *saved, __global int *lists,
                           __global const top_task_t *tasks, __global const top_chunk_t *chunks,
                           __global const split_t *splits, __global int2 *counts, __global ref_t *edges)
{
    top_chunk_t ch = chunks[c];
    split_t sp = splits[ch.task];
    if (sp.plane == 0) return;  // the middle split moves nothing
    top_task_t t = tasks[ch.task];
    int m = t.s + sp.nl;
    // First their positions, with no branch on the data: p goes to both next
    // free slots of `lists` (the same slot when only one is left) and the
    // counts say which of them it holds. Then the references themselves.
    int nr = 0, nlc = 0;
    for (int p = ch.c0; p < ch.c1; ++p) {
        int left = kept_left(kept, p, sp);
        lists[ch.c0 + nr] = p;
        lists[ch.c1 - 1 - nlc] = p;
        nr += !left & (p <= m);
        nlc += left & (p >= m);
    }
    for (int i = 0; i < nr; ++i) saved[ch.c0 + i] = refs[lists[ch.c0 + i]];
    for (int i = ch.c1 - nlc; i < ch.c1; ++i) saved[i] = refs[lists[i]];
    counts[c] = (int2)(nr, nlc);
    if (ch.c1 < t.e) edges[c] = refs[ch.c1];
}

__kernel void top_save(__global const ref_t *refs, __global const uchar4 *kept,
                       __global ref_t *saved, __global int *lists,
                       __global const top_task_t *tasks, __global const top_chunk_t *chunks,
                       __global const split_t *splits, __global int2 *counts, __global ref_t *edges,
                       __global volatile int *next, int n_chunks)
{
    for (int c = atomic_inc(next); c < n_chunks; c = atomic_inc(next))
        top_save_chunk(c, refs, kept, saved, lists, tasks, chunks, splits, counts, edges);
}

// Each chunk writes its slots of the partitioned range in place (the closed
// form above; a slot is read only by its own chunk, before it is written, and
// what other chunks need was saved), and the bounds of each side of them.
inline void top_place_chunk(int c, __global ref_t *refs, __global const uchar4 *kept,
                            __global const ref_t *saved, __global const top_task_t *tasks,
                            __global const top_chunk_t *chunks,
                            __global const split_t *splits, __global const int2 *counts,
                            __global const ref_t *edges, __global part_t *parts_out, int limit)
{
    top_chunk_t ch = chunks[c];
    top_task_t t = tasks[ch.task];
    split_t sp = splits[ch.task];
    int m = t.s + sp.nl;
    // only a child split here again needs its bounds (the waves find their own)
    bool bounds0 = sp.nl >= limit, bounds1 = t.e - m >= limit;
    part_t part;
    part_empty(&part);
    if (sp.plane == 0) {
        for (int p = ch.c0; p < ch.c1; ++p)
            if (p < m ? bounds0 : bounds1) part_grow(&part, p >= m, refs[p]);
        parts_out[c] = part;
        return;
    }
    // Ranks: rb[i] = |R| in the range's chunks before chunk i, lb[i] = |L| in
    // the chunks after it; R's k-th entry is in the chunk whose [rb, rb + nr)
    // holds k, L's likewise.
    int nr[RF_TOP_CHUNKS], nlc[RF_TOP_CHUNKS], c0[RF_TOP_CHUNKS], c1[RF_TOP_CHUNKS];
    int rb[RF_TOP_CHUNKS], lb[RF_TOP_CHUNKS];
    int me = c - t.chunk_first, count = t.chunk_count;
    int total_r = 0, total_l = 0;
    for (int i = 0; i < count; ++i) {
        int2 k = counts[t.chunk_first + i];
        top_chunk_t o = chunks[t.chunk_first + i];
        nr[i] = k.x; nlc[i] = k.y; c0[i] = o.c0; c1[i] = o.c1;
        rb[i] = total_r;
        total_r += k.x;
    }
    for (int i = count - 1; i >= 0; --i) { lb[i] = total_l; total_l += nlc[i]; }
    // slots left of the split: the k-th right reference gives way to L[k]
    int k = rb[me], li = count - 1;
    int end = min(ch.c1, m);
    for (int p = ch.c0; p < end; ++p) {
        ref_t x = refs[p];
        if (!kept_left(kept, p, sp)) {
            while (k >= lb[li] + nlc[li]) --li;
            x = saved[c1[li] - nlc[li] + (k - lb[li])];  // chunk li's L, k - lb[li] from the top
            refs[p] = x;
            ++k;
        }
        if (bounds0) part_grow(&part, 0, x);
    }
    // slots right of it: p takes x[p + 1] when that is right; when x[p + 1] is
    // L[r], r = |L| in (p + 1, e), it takes R[r + 1]; slot e - 1 takes R[0]
    int start = max(ch.c0, m);
    if (start < ch.c1) {
        // |L| in [m, start + 1): the chunks before this one, and x[start] itself
        int seen = total_l - lb[me] - nlc[me] + (kept_left(kept, start, sp) ? 1 : 0);
        int ri = count - 1;
        for (int p = start; p < ch.c1; ++p) {
            int want = 0;  // an index into R, or -1 for x[p + 1] itself
            ref_t x;
            if (p < t.e - 1) {
                x = p + 1 < ch.c1 ? refs[p + 1] : edges[c];
                want = kept_left(kept, p + 1, sp) ? total_l - seen++ : -1;
            }
            if (want >= 0) {
                while (want < rb[ri]) --ri;  // want only decreases along the chunk
                x = saved[c0[ri] + (want - rb[ri])];
            }
            refs[p] = x;
            if (bounds1) part_grow(&part, 1, x);
        }
    }
    parts_out[c] = part;
}

__kernel void top_place(__global ref_t *refs, __global const uchar4 *kept, __global const ref_t *saved,
                        __global const top_task_t *tasks, __global const top_chunk_t *chunks,
                        __global const split_t *splits, __global const int2 *counts,
                        __global const ref_t *edges, __global part_t *parts_out, int limit,
                        __global volatile int *next, int n_chunks)
{
    for (int c = atomic_inc(next); c < n_chunks; c = atomic_inc(next))
        top_place_chunk(c, refs, kept, saved, tasks, chunks, splits, counts, edges, parts_out, limit);
}
