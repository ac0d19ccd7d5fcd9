// BVH builders as compiled code: sweep SAH, binned SAH and object median.
//
// Every kernel here is a set of independent single-work-item tasks. A task is a
// range [s, e) of the triangle index arrays plus the node index `ni` of the
// subtree root. With one triangle per leaf a range of n triangles is a subtree of
// exactly 2n - 1 nodes, so the partition alone fixes where every child goes:
// left child at ni + 1, right child at ni + 1 + (2 * nl - 1). Disjoint ranges are
// therefore built by different work-items without any coordination, and the tree
// does not depend on which work-item ran first.
//
// A task builds its range with an explicit stack (OpenCL C has no recursion). It
// always continues with the smaller child and pushes the larger, so the stack
// never holds more than log2(n) + 1 entries. Children with at least `cutoff`
// triangles are not built here but emitted to `out_tasks`, so the host can run
// them as the next wave of parallel tasks (cutoff 0 builds everything).
//
// Split choice, identical in rayfarm/bvh_cache/reference.py (the float64 numpy
// reference): costs are computed in double from the float32 boxes with
// FP_CONTRACT off, and ties are broken by (cost, |2 nl - n|, axis, position), so
// the reference and these kernels build the very same tree.
//
// The layout defines (rf_node, RF_*) are prepended from layout.opencl_defines();
// RF_BINS and RF_STACK come from builders.py.

#pragma OPENCL FP_CONTRACT OFF
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

typedef struct { float3 lo; float3 hi; } box_t;

inline box_t box_empty(void)
{
    box_t b;
    b.lo = (float3)(INFINITY);
    b.hi = (float3)(-INFINITY);
    return b;
}

inline box_t tri_box(__global const float *tbox, int t)
{
    box_t b;
    b.lo = vload3(0, tbox + 6 * t);
    b.hi = vload3(0, tbox + 6 * t + 3);
    return b;
}

inline void box_grow(box_t *b, box_t o)
{
    b->lo = fmin(b->lo, o.lo);
    b->hi = fmax(b->hi, o.hi);
}

// Surface area in double, in exactly the operation order of sah.surface_area.
inline double box_area(box_t b)
{
    double dx = (double)b.hi.x - (double)b.lo.x;
    double dy = (double)b.hi.y - (double)b.lo.y;
    double dz = (double)b.hi.z - (double)b.lo.z;
    return 2.0 * (dx * dy + dy * dz + dz * dx);
}

inline double cent(__global const double *c, int t, int axis)
{
    return c[3 * t + axis];
}

// Is candidate (cost, dist, axis, pos) better than the best so far? Lexicographic.
inline bool better(double cost, int dist, int axis, int pos,
                   double bcost, int bdist, int baxis, int bpos)
{
    if (cost != bcost) return cost < bcost;
    if (dist != bdist) return dist < bdist;
    if (axis != baxis) return axis < baxis;
    return pos < bpos;
}

inline void write_leaf(__global rf_node *nodes, __global int *tri_order,
                       __global const float *tbox, int ni, int s, int t)
{
    box_t b = tri_box(tbox, t);
    __global rf_node *nd = nodes + ni;
    nd->bmin[0] = b.lo.x; nd->bmin[1] = b.lo.y; nd->bmin[2] = b.lo.z;
    nd->bmax[0] = b.hi.x; nd->bmax[1] = b.hi.y; nd->bmax[2] = b.hi.z;
    nd->node_count = 1u;
    nd->extra = (uint)s;  // leaf-order triangle index: ordered traversal needs no counting
    tri_order[s] = t;
}

inline void write_inner(__global rf_node *nodes, int ni, int n, box_t b, int axis)
{
    __global rf_node *nd = nodes + ni;
    nd->bmin[0] = b.lo.x; nd->bmin[1] = b.lo.y; nd->bmin[2] = b.lo.z;
    nd->bmax[0] = b.hi.x; nd->bmax[1] = b.hi.y; nd->bmax[2] = b.hi.z;
    nd->node_count = (uint)(2 * n - 1);
    nd->extra = (uint)axis;  // split axis, for near-child-first traversal
}

// Queue both children of [s, e) split at s + nl: leaves are written at once, big
// ranges are emitted for the next wave, the rest go on the stack, smaller on top.
inline void push_children(int4 *stack, int *sp, int s, int e, int nl, int ni, int depth,
                          int cutoff, __global int4 *out_tasks, __global volatile int *out_count,
                          __global rf_node *nodes, __global int *tri_order,
                          __global const float *tbox, __global const int *leaf_idx)
{
    int4 kids[2];
    kids[0] = (int4)(s, s + nl, ni + 1, depth + 1);
    kids[1] = (int4)(s + nl, e, ni + 2 * nl, depth + 1);
    int big = (e - s - nl) >= nl ? 1 : 0;  // push the larger first so the smaller pops first
    int order[2] = {big, 1 - big};
    for (int q = 0; q < 2; ++q) {
        int4 k = kids[order[q]];
        int n = k.y - k.x;
        if (n == 1) {
            write_leaf(nodes, tri_order, tbox, k.z, k.x, leaf_idx[k.x]);
        } else if (cutoff > 0 && n >= cutoff) {
            int slot = atomic_inc(out_count);
            out_tasks[slot] = k;
        } else {
            stack[(*sp)++] = k;
        }
    }
}

// ---------------------------------------------------------------------------
// sweep (mode 0) and median (mode 1) over three centroid-sorted index arrays.
// idx holds 3 * n_tris ints: axis a's order at idx + a * n_tris.
// ---------------------------------------------------------------------------

// Stable partition of axis b's range by the left/right flag: O(n), keeps the order.
inline void stable_partition(__global int *ib, __global int *tmp, __global const uchar *flag,
                             int s, int e, int nl)
{
    int l = s, r = s + nl;
    for (int j = s; j < e; ++j) {
        int t = ib[j];
        if (flag[t]) tmp[l++] = t; else tmp[r++] = t;
    }
    for (int j = s; j < e; ++j) ib[j] = tmp[j];
}

// Choose the split of [s, e): returns nl, sets *axis and *node_box.
inline int choose_sorted_split(int mode, int s, int e, int n_tris,
                               __global const float *tbox, __global const double *cents,
                               __global const int *idx, __global double *scratch,
                               int *axis, box_t *node_box)
{
    int n = e - s;
    double ext[3];
    for (int a = 0; a < 3; ++a) {
        __global const int *ia = idx + a * n_tris;
        ext[a] = cent(cents, ia[e - 1], a) - cent(cents, ia[s], a);
    }
    if (mode == 1 || (ext[0] == 0.0 && ext[1] == 0.0 && ext[2] == 0.0)) {
        // Object median on the longest centroid axis; identical centroids (all
        // extents 0) land here too and are split in the middle by index.
        box_t b = box_empty();
        for (int j = s; j < e; ++j) box_grow(&b, tri_box(tbox, idx[j]));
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
        __global const int *ia = idx + a * n_tris;
        // forward: scratch[s + k - 1] = area of the first k boxes
        box_t l = box_empty();
        for (int j = s; j < e - 1; ++j) {
            box_grow(&l, tri_box(tbox, ia[j]));
            scratch[j] = box_area(l);
        }
        if (a == 0) {
            box_grow(&l, tri_box(tbox, ia[e - 1]));
            *node_box = l;
        }
        // backward: right box of the last n - k, cost for every k
        box_t r = box_empty();
        for (int j = e - 1; j > s; --j) {
            box_grow(&r, tri_box(tbox, ia[j]));
            int k = j - s;
            double cost = scratch[j - 1] * (double)k + box_area(r) * (double)(n - k);
            int dist = abs(2 * k - n);
            if (better(cost, dist, a, k, bcost, bdist, baxis, bk)) {
                bcost = cost; bdist = dist; baxis = a; bk = k;
            }
        }
    }
    *axis = baxis;
    return bk;
}

__kernel void build_sorted(__global const float *tbox,     // n_tris * 6: lo xyz, hi xyz
                           __global const double *cents,   // n_tris * 3
                           __global int *idx,              // 3 * n_tris, presorted per axis
                           __global int *tmp,              // n_tris
                           __global uchar *flag,           // n_tris
                           __global double *scratch,       // n_tris
                           __global rf_node *nodes,        // 2 n_tris - 1
                           __global int *tri_order,        // n_tris
                           __global const int4 *tasks,
                           __global int4 *out_tasks,
                           __global volatile int *out_count,
                           int n_tris, int cutoff, int mode)
{
    int4 stack[RF_STACK];
    int sp = 0;
    int4 first = tasks[get_global_id(0)];
    if (first.y - first.x == 1) {
        write_leaf(nodes, tri_order, tbox, first.z, first.x, idx[first.x]);
        return;
    }
    stack[sp++] = first;
    while (sp > 0) {
        int4 task = stack[--sp];
        int s = task.x, e = task.y, ni = task.z;
        int axis;
        box_t b;
        int nl = choose_sorted_split(mode, s, e, n_tris, tbox, cents, idx, scratch, &axis, &b);
        write_inner(nodes, ni, e - s, b, axis);
        __global int *ia = idx + axis * n_tris;
        for (int j = s; j < e; ++j) flag[ia[j]] = (uchar)(j < s + nl);
        for (int a = 0; a < 3; ++a)
            if (a != axis) stable_partition(idx + a * n_tris, tmp, flag, s, e, nl);
        // all three orders now hold the same sets; leaves read axis 0's
        push_children(stack, &sp, s, e, nl, ni, task.w, cutoff, out_tasks, out_count,
                      nodes, tri_order, tbox, idx);
    }
}

// ---------------------------------------------------------------------------
// binned SAH (Wald 2007) over one index array, partitioned in place.
// ---------------------------------------------------------------------------

typedef struct {
    box_t box[3][RF_BINS];
    int count[3][RF_BINS];
} bins_t;

inline int bin_of(double c, double cmin, double scale)
{
    int b = (int)((c - cmin) * scale);
    return b < RF_BINS - 1 ? b : RF_BINS - 1;
}

// Pass 1: the node box and, per axis, the centroid minimum and the bin scale
// (0 where all centroids share one coordinate: that axis cannot be split).
inline box_t binned_bounds(__global const float *tbox, __global const double *cents,
                           __global const int *idx, int s, int e,
                           double *cmin, double *scale)
{
    box_t b = box_empty();
    double cmax[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int a = 0; a < 3; ++a) cmin[a] = INFINITY;
    for (int j = s; j < e; ++j) {
        int t = idx[j];
        box_grow(&b, tri_box(tbox, t));
        for (int a = 0; a < 3; ++a) {
            double c = cent(cents, t, a);
            cmin[a] = fmin(cmin[a], c);
            cmax[a] = fmax(cmax[a], c);
        }
    }
    for (int a = 0; a < 3; ++a) {
        double ext = cmax[a] - cmin[a];
        scale[a] = ext > 0.0 ? (double)RF_BINS / ext : 0.0;
    }
    return b;
}

// Pass 2: bin every triangle's box on every splittable axis.
inline void binned_fill(bins_t *bins, __global const float *tbox, __global const double *cents,
                        __global const int *idx, int s, int e,
                        const double *cmin, const double *scale)
{
    for (int a = 0; a < 3; ++a)
        for (int k = 0; k < RF_BINS; ++k) { bins->box[a][k] = box_empty(); bins->count[a][k] = 0; }
    for (int j = s; j < e; ++j) {
        int t = idx[j];
        box_t tb = tri_box(tbox, t);
        for (int a = 0; a < 3; ++a) {
            if (scale[a] == 0.0) continue;
            int k = bin_of(cent(cents, t, a), cmin[a], scale[a]);
            box_grow(&bins->box[a][k], tb);
            bins->count[a][k] += 1;
        }
    }
}

// Cost the planes between bins; plane p puts bins [0, p) left. Returns the best
// plane and sets *axis, or returns 0 when no plane has triangles on both sides.
// Only planes right after a non-empty bin are costed: the planes across a run of
// empty bins all have the same boxes and counts, so the same cost, and the
// tie-break (smallest p) picks the first of them anyway.
inline int binned_choose(const bins_t *bins, const double *scale, int n, int *axis)
{
    double left_area[RF_BINS];
    int left_count[RF_BINS];
    double bcost = INFINITY;
    int bdist = INT_MAX, baxis = 3, bp = INT_MAX;
    for (int a = 0; a < 3; ++a) {
        if (scale[a] == 0.0) continue;
        box_t l = box_empty();
        int nl = 0;
        for (int p = 1; p < RF_BINS; ++p) {
            if (bins->count[a][p - 1] == 0) continue;
            box_grow(&l, bins->box[a][p - 1]);
            nl += bins->count[a][p - 1];
            left_area[p] = box_area(l);
            left_count[p] = nl;
        }
        box_t r = box_empty();
        for (int p = RF_BINS - 1; p >= 1; --p) {
            if (bins->count[a][p] > 0) box_grow(&r, bins->box[a][p]);
            if (bins->count[a][p - 1] == 0) continue;
            int nlp = left_count[p];
            if (nlp == n) continue;
            double cost = left_area[p] * (double)nlp + box_area(r) * (double)(n - nlp);
            int dist = abs(2 * nlp - n);
            if (better(cost, dist, a, p, bcost, bdist, baxis, bp)) {
                bcost = cost; bdist = dist; baxis = a; bp = p;
            }
        }
    }
    *axis = baxis;
    return baxis == 3 ? 0 : bp;
}

// Pass 3: in-place partition, left = centroids in bins below the plane. Returns nl.
inline int binned_partition(__global const double *cents, __global int *idx, int s, int e,
                            int axis, int plane, double cmin, double scale)
{
    int i = s, j = e - 1;
    while (i <= j) {
        int t = idx[i];
        if (bin_of(cent(cents, t, axis), cmin, scale) < plane) {
            ++i;
        } else {
            idx[i] = idx[j];
            idx[j] = t;
            --j;
        }
    }
    return i - s;
}

__kernel void build_binned(__global const float *tbox,     // n_tris * 6: lo xyz, hi xyz
                           __global const double *cents,   // n_tris * 3
                           __global int *idx,              // n_tris
                           __global rf_node *nodes,        // 2 n_tris - 1
                           __global int *tri_order,        // n_tris
                           __global const int4 *tasks,
                           __global int4 *out_tasks,
                           __global volatile int *out_count,
                           int n_tris, int cutoff)
{
    int4 stack[RF_STACK];
    int sp = 0;
    int4 first = tasks[get_global_id(0)];
    if (first.y - first.x == 1) {
        write_leaf(nodes, tri_order, tbox, first.z, first.x, idx[first.x]);
        return;
    }
    stack[sp++] = first;
    bins_t bins;
    while (sp > 0) {
        int4 task = stack[--sp];
        int s = task.x, e = task.y, ni = task.z, n = e - s;
        double cmin[3], scale[3];
        box_t b = binned_bounds(tbox, cents, idx, s, e, cmin, scale);
        binned_fill(&bins, tbox, cents, idx, s, e, cmin, scale);
        int axis;
        int plane = binned_choose(&bins, scale, n, &axis);
        int nl;
        if (plane == 0) {
            // identical centroids (no plane separates them): split in the middle
            axis = 0;
            nl = n / 2;
        } else {
            nl = binned_partition(cents, idx, s, e, axis, plane, cmin[axis], scale[axis]);
        }
        write_inner(nodes, ni, n, b, axis);
        push_children(stack, &sp, s, e, nl, ni, task.w, cutoff, out_tasks, out_count,
                      nodes, tri_order, tbox, idx);
    }
}
