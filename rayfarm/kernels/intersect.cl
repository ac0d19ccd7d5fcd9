/* intersect.cl: rays, the slab test, the watertight triangle test, and both
 * traversals of the seed's flat BVH (layout defines come from layout.py).
 *
 * Traversal A (the seed's): stackless, in array order; a box miss skips the
 * subtree by node_count and advances the leaf counter by (node_count + 1) / 2.
 * Traversal B (ordered): near child first by the split axis stored in `extra`,
 * with a small stack sized at build time to the tree's depth (RF_STACK_SIZE).
 *
 * A closest hit's key is max(triangle t, its leaf box's entry distance), ties going
 * to the smaller leaf index, so both traversals return the same (key, leaf) for every
 * ray, whatever order they visit leaves in (the derivation is at RF_CULL_SCALE).
 */

/* No contraction of a*b - c*d into fma: the watertight edge functions of two
 * triangles sharing an edge must be exact negatives of each other. */
#pragma OPENCL FP_CONTRACT OFF

/* Compile-time check that the struct mirrors NODE_DTYPE (negative array size
 * is a compile error). */
typedef char rf_check_node_bytes[(sizeof(rf_node) == RF_NODE_BYTES) ? 1 : -1];
typedef char rf_check_triangle_floats[(RF_TRIANGLE_FLOATS == 12) ? 1 : -1];
/* The traversals read node i as two float4s, (bmin, node_count) and (bmax, extra):
 * a reordered NODE_DTYPE must fail the build, not traverse garbage. */
typedef char rf_check_node_words_bmin[(RF_NODE_WORD_BMIN == 0) ? 1 : -1];
typedef char rf_check_node_words_count[(RF_NODE_WORD_COUNT == 3) ? 1 : -1];
typedef char rf_check_node_words_bmax[(RF_NODE_WORD_BMAX == 4) ? 1 : -1];
typedef char rf_check_node_words_extra[(RF_NODE_WORD_EXTRA == 7) ? 1 : -1];

/* 1 + 2*gamma(3) with gamma(n) = n*eps / (1 - n*eps), eps = 2^-24: the
 * factor that makes a float32 slab exit distance conservative (pbrt-v4). */
#define RF_SLAB_FAR_SCALE 1.0000003576278687f

/* Box culling compares a box's computed entry distance tn with the best key so far
 * (times this scale). Why A and B return the same closest hit within a mesh, with any
 * scale >= 1:
 * 1. A hit's key is max(t, tn of its leaf box) (rf_hit_key): both are functions of the
 *    ray and the leaf alone, so the minimal (key, leaf) over the leaves the walk can
 *    reach is one pair, whatever the order.
 * 2. Every node box holds its children's exactly (unions of float32 corners; check_bvh's
 *    "contain" rule refuses a tree where one does not), and tn only grows from a box to
 *    the boxes inside it: per axis fl(fl(near - o) * inv_d) is monotone in the near plane
 *    (IEEE rounding is monotone), a NaN axis (0 * inf) is dropped from the max, and the
 *    max of smaller terms is smaller. So every ancestor of the minimal leaf has
 *    tn <= its tn <= the minimal key <= the best key so far: never culled by tmax,
 *    in A's skip test, B's descent or B's pop. The other half of the slab test
 *    (tn <= tf * RF_SLAB_FAR_SCALE) does not depend on the walk: it decides which leaves
 *    can be reached at all, the same for both.
 * 3. So both walks reach the minimal leaf, take it, and keep it.
 * With the triangle's t as the key (before) no scale was enough: a computed t is off by
 * ~eps |v - o| / |d| on triangles much larger than t, not by a share of t. This scale
 * was fitted to 2 ulps seen on Conference; measured since (bench/extremes/degenerate.py,
 * coplanar overlapping squares 1e2 to 1e5 times the origin's distance): t as the key gave
 * A != B on 22 % of single-level rays at this scale (38 % at 1), 3.7 % of two-level
 * rays and 1.2 % of subpixels of an image; the key gives 0 at this scale and at 1.
 * What the scale still does: the top level (instances.cl) does not fold an instance
 * box's entry into the key, so across instances A = B rests on this margin and the
 * world boxes' 2^-20 padding (tlas.BOX_PAD): measured, not derived: 0 A != B on six
 * coplanar instances turned in a tilted plane, at this scale and at 1. Any-hit culling
 * uses it too (a box entered just past tmax is still tested); the triangle test itself
 * uses the exact tmax. */
#define RF_CULL_SCALE 1.0000152587890625f

#define RF_NO_HIT 0xffffffffu

/* The traversal steps shared by every walk (rf_skip_step, rf_ordered_descend,
 * rf_ordered_pop) write through pointers to the walk's private stack and counters;
 * PoCL leaves them as calls unless forced, which kept the stack in memory and made
 * closest-hit traversal B 65 % slower (Sibenik primary rays, 12.9 ms vs 22 ms). */
#define RF_INLINE __attribute__((always_inline)) inline

typedef struct {
    float3 o;       /* origin */
    float3 d;       /* direction (need not be unit) */
    float3 inv_d;   /* 1 / d with IEEE 1/+-0 = +-inf */
    int3 neg;       /* -1 where d < 0 (sign bit set): near plane is bmax there */
    int kx, ky, kz; /* watertight test: kz = axis of largest |d| */
    int perm;       /* (kx, ky, kz) as one of six swizzles, see rf_permute */
    float sx, sy, sz;
} rf_ray;

/* Component k (0, 1, 2) of v without private-array indexing. */
inline float rf_pick(float3 v, int k)
{
    return k == 0 ? v.x : (k == 1 ? v.y : v.z);
}

/* Precompute everything per ray the two tests need (WBW 2013, section 3). */
inline rf_ray rf_make_ray(float3 o, float3 d)
{
    rf_ray r;
    r.o = o;
    r.d = d;
    r.inv_d = (float3)(1.0f) / d;
    r.neg = signbit(d);
    float3 ad = fabs(d);
    int kz = (ad.x >= ad.y) ? ((ad.x >= ad.z) ? 0 : 2) : ((ad.y >= ad.z) ? 1 : 2);
    int kx = (kz + 1) % 3;
    int ky = (kx + 1) % 3;
    if (rf_pick(d, kz) < 0.0f) { /* keep the winding of the sheared triangle */
        int tmp = kx; kx = ky; ky = tmp;
    }
    r.kx = kx; r.ky = ky; r.kz = kz;
    r.perm = kz * 2 + (kx == (kz + 1) % 3 ? 0 : 1);
    float dz = rf_pick(d, kz);
    r.sx = rf_pick(d, kx) / dz;
    r.sy = rf_pick(d, ky) / dz;
    r.sz = 1.0f / dz;
    return r;
}

/* Node i as two float4 loads: (bmin, node_count bits), (bmax, extra bits). */
inline void rf_load_node(__global const float4* nodes, uint i, float4* lo, float4* hi)
{
    *lo = nodes[2u * i];
    *hi = nodes[2u * i + 1u];
}

/* PoCL 6 does not inline the fmin/fmax/select/any builtins (each is a call in
 * the generated code), so the hot loops use plain comparisons, which compile
 * to inline compares and blends. rf_max_nan(a, b) keeps a when b is NaN (the
 * comparison is false), which is the fmax semantics the slab test relies on;
 * a is never NaN where it is used. */
inline float rf_max_nan(float a, float b) { return b > a ? b : a; }
inline float rf_min_nan(float a, float b) { return b < a ? b : a; }

/* Slab test against [0, tmax], returning the entry distance too. The near plane
 * per axis is chosen by the sign of d, so a ray lying in a face plane gives
 * (0 * inf) = NaN on that axis only, and the NaN-ignoring min/max drop that
 * axis: the ray counts as inside the slab, which is the conservative answer.
 * The exit distance is scaled by 1 + 2 gamma(3) so rounding never culls a box
 * the ray touches. */
inline int rf_slab_t(float4 lo, float4 hi, const rf_ray* r, float tmax, float* t_enter)
{
    float nx = r->neg.x ? hi.x : lo.x, fx = r->neg.x ? lo.x : hi.x;
    float ny = r->neg.y ? hi.y : lo.y, fy = r->neg.y ? lo.y : hi.y;
    float nz = r->neg.z ? hi.z : lo.z, fz = r->neg.z ? lo.z : hi.z;
    float tn = 0.0f;
    tn = rf_max_nan(tn, (nx - r->o.x) * r->inv_d.x);
    tn = rf_max_nan(tn, (ny - r->o.y) * r->inv_d.y);
    tn = rf_max_nan(tn, (nz - r->o.z) * r->inv_d.z);
    float tf = INFINITY;
    tf = rf_min_nan(tf, (fx - r->o.x) * r->inv_d.x);
    tf = rf_min_nan(tf, (fy - r->o.y) * r->inv_d.y);
    tf = rf_min_nan(tf, (fz - r->o.z) * r->inv_d.z);
    tf = rf_min_nan(tmax * RF_CULL_SCALE, tf * RF_SLAB_FAR_SCALE);
    *t_enter = tn;
    return tn <= tf;
}

/* The same test in float4 lanes, picking near/far planes with bit masks (no
 * select builtin): the identical arithmetic per axis, so the identical answer.
 * Traversal A uses this one: measured by process CPU time on the benchmark
 * rays, +17% for closest hit and +10% for AO; in traversal B the float4 form
 * was 33% slower, so B tests its two children with rf_slab2 below. */
RF_INLINE int rf_slab_enter(float4 lo, float4 hi, const rf_ray* r, float tmax, float* t_enter)
{
    int4 m = (int4)(r->neg, 0);
    float4 o4 = (float4)(r->o, 0.0f), inv4 = (float4)(r->inv_d, 0.0f);
    float4 tn4 = (as_float4((as_int4(lo) & ~m) | (as_int4(hi) & m)) - o4) * inv4;
    float4 tf4 = (as_float4((as_int4(hi) & ~m) | (as_int4(lo) & m)) - o4) * inv4;
    float tn = 0.0f;
    tn = rf_max_nan(tn, tn4.x);
    tn = rf_max_nan(tn, tn4.y);
    tn = rf_max_nan(tn, tn4.z);
    float tf = INFINITY;
    tf = rf_min_nan(tf, tf4.x);
    tf = rf_min_nan(tf, tf4.y);
    tf = rf_min_nan(tf, tf4.z);
    tf = rf_min_nan(tmax * RF_CULL_SCALE, tf * RF_SLAB_FAR_SCALE);
    *t_enter = tn;
    return tn <= tf;
}

/* rf_slab_enter without the entry distance (any hit, and the top level's walks). */
inline int rf_slab(float4 lo, float4 hi, const rf_ray* r, float tmax)
{
    float tn;
    return rf_slab_enter(lo, hi, r, tmax, &tn);
}

/* (v[kx], v[ky], v[kz]) by a branch on the ray's constant permutation id: one
 * constant swizzle instead of nine runtime component selects per vertex. */
inline float3 rf_permute(float3 v, int perm)
{
    switch (perm) {
    case 0: return v.yzx;  /* kz = 0, kx = 1, ky = 2 */
    case 1: return v.zyx;  /* kz = 0, kx = 2, ky = 1 */
    case 2: return v.zxy;  /* kz = 1, kx = 2, ky = 0 */
    case 3: return v.xzy;  /* kz = 1, kx = 0, ky = 2 */
    case 4: return v.xyz;  /* kz = 2, kx = 0, ky = 1 */
    default: return v.yxz; /* kz = 2, kx = 1, ky = 0 */
    }
}

/* Watertight ray/triangle test (Woop, Benthin, Wald, JCGT 2013). Returns 1 and
 * t when the ray hits triangle `leaf` with 0 < t <= tmax. Edge functions that
 * are exactly 0 count as inside for both neighbours, so nothing slips through.
 * The interval (0, tmax] is closed at tmax on purpose: closest hit keeps a tie at
 * t == best_t for its leaf tie-break, and any hit (AO) counts a triangle exactly at
 * the radius as occluding, as the float64 reference (brute_any_hit) and Embree's
 * tfar do; t = 0 (a ray starting on the surface) is never a hit.
 * The three vertices are processed as lanes of float3s (X, Y, Z = sheared x, y,
 * z of A, B, C); each lane's rounding is the paper's scalar rounding. */
inline int rf_triangle(__global const float4* tris, uint leaf, const rf_ray* r, float tmax,
                       float* t_out, float3* uvw_out)
{
    float3 A = rf_permute(tris[3u * leaf].xyz - r->o, r->perm);
    float3 B = rf_permute(tris[3u * leaf + 1u].xyz - r->o, r->perm);
    float3 C = rf_permute(tris[3u * leaf + 2u].xyz - r->o, r->perm);
    float3 Zr = (float3)(A.z, B.z, C.z);
    float3 X = (float3)(A.x, B.x, C.x) - r->sx * Zr;
    float3 Y = (float3)(A.y, B.y, C.y) - r->sy * Zr;
    /* (U, V, W) = (Cx By - Cy Bx, Ax Cy - Ay Cx, Bx Ay - By Ax) */
    float3 uvw = X.zxy * Y.yzx - Y.zxy * X.yzx;
    if ((uvw.x < 0.0f || uvw.y < 0.0f || uvw.z < 0.0f) && (uvw.x > 0.0f || uvw.y > 0.0f || uvw.z > 0.0f))
        return 0;
    float det = uvw.x + uvw.y + uvw.z;
    if (det == 0.0f)
        return 0;
    float3 Z = r->sz * Zr;
    float T = uvw.x * Z.x + uvw.y * Z.y + uvw.z * Z.z;
    float t = T / det;
    if (!(t > 0.0f) || !(t <= tmax))
        return 0;
    *t_out = t;
    *uvw_out = uvw / det;
    return 1;
}

/* The closest-hit key of a triangle hit at computed t whose leaf box the ray enters
 * at computed t_leaf: the later of the two (see RF_CULL_SCALE). Both numbers depend
 * on the ray and the leaf only, never on the walk, so the key does not either. */
inline float rf_hit_key(float t, float t_leaf)
{
    return t_leaf > t ? t_leaf : t;
}

/* Keep (t, leaf) if it is nearer, or equally near with a smaller leaf index. */
inline void rf_take_if_nearer(float t, uint leaf, float* best_t, uint* best_leaf)
{
    if (t < *best_t || (t == *best_t && leaf < *best_leaf)) {
        *best_t = t;
        *best_leaf = leaf;
    }
}

/* One step of traversal A at node *i: a missed box skips its subtree (node_count
 * nodes, (node_count + 1) / 2 leaves), a hit one is entered. Returns 1 when node
 * *i was a leaf whose box the ray hits, with its leaf index in *hit_leaf and the
 * box's entry distance in *t_enter. */
RF_INLINE int rf_skip_step_enter(__global const float4* nodes, const rf_ray* r, float tmax, uint* i, uint* leaf,
                                 uint* hit_leaf, float* t_enter)
{
    float4 lo, hi;
    rf_load_node(nodes, *i, &lo, &hi);
    uint count = as_uint(lo.w);
    if (!rf_slab_enter(lo, hi, r, tmax, t_enter)) {
        *i += count;
        *leaf += (count + 1u) / 2u;
        return 0;
    }
    *i += 1u;
    if (count != 1u)
        return 0;
    *hit_leaf = *leaf;
    *leaf += 1u;
    return 1;
}

/* rf_skip_step_enter without the entry distance (any hit, the top level's walks). */
RF_INLINE int rf_skip_step(__global const float4* nodes, const rf_ray* r, float tmax, uint* i, uint* leaf,
                           uint* hit_leaf)
{
    float t_enter;
    return rf_skip_step_enter(nodes, r, tmax, i, leaf, hit_leaf, &t_enter);
}

/* Traversal A, any hit: stops at the first triangle hit with t <= tmax. */
inline int rf_any_hit_skip(__global const float4* nodes, __global const float4* tris, uint n_nodes,
                           const rf_ray* r, float tmax)
{
    uint i = 0u, leaf = 0u, hit_leaf;
    float t;
    float3 uvw;
    while (i < n_nodes)
        if (rf_skip_step(nodes, r, tmax, &i, &leaf, &hit_leaf) && rf_triangle(tris, hit_leaf, r, tmax, &t, &uvw))
            return 1;
    return 0;
}

/* Traversal A, closest hit: the same walk, shrinking tmax as hits are found; a
 * hit's t is its key (rf_hit_key). */
inline uint rf_closest_skip(__global const float4* nodes, __global const float4* tris, uint n_nodes,
                            const rf_ray* r, float* best_t)
{
    uint i = 0u, leaf = 0u, hit_leaf, best_leaf = RF_NO_HIT;
    float t, t_leaf;
    float3 uvw;
    while (i < n_nodes)
        if (rf_skip_step_enter(nodes, r, *best_t, &i, &leaf, &hit_leaf, &t_leaf) &&
            rf_triangle(tris, hit_leaf, r, *best_t, &t, &uvw))
            rf_take_if_nearer(rf_hit_key(t, t_leaf), hit_leaf, best_t, &best_leaf);
    return best_leaf;
}

/* Both children's slab tests at once in float8 lanes (left in s0-s3, right in
 * s4-s7), the same arithmetic as rf_slab_t per box: +8% for traversal B over
 * two scalar tests (process CPU time, benchmark rays). */
inline void rf_slab2(float4 llo, float4 lhi, float4 rlo, float4 rhi, const rf_ray* r, float tmax,
                     int* hit_l, int* hit_r, float* t_l, float* t_r)
{
    int4 m4 = (int4)(r->neg, 0);
    int8 m = (int8)(m4, m4);
    float4 o4 = (float4)(r->o, 0.0f), i4 = (float4)(r->inv_d, 0.0f);
    float8 o8 = (float8)(o4, o4), inv8 = (float8)(i4, i4);
    float8 lo8 = (float8)(llo, rlo), hi8 = (float8)(lhi, rhi);
    float8 tn8 = (as_float8((as_int8(lo8) & ~m) | (as_int8(hi8) & m)) - o8) * inv8;
    float8 tf8 = (as_float8((as_int8(hi8) & ~m) | (as_int8(lo8) & m)) - o8) * inv8;
    float nl = 0.0f, nr = 0.0f, fl = INFINITY, fr = INFINITY;
    nl = rf_max_nan(nl, tn8.s0); nl = rf_max_nan(nl, tn8.s1); nl = rf_max_nan(nl, tn8.s2);
    nr = rf_max_nan(nr, tn8.s4); nr = rf_max_nan(nr, tn8.s5); nr = rf_max_nan(nr, tn8.s6);
    fl = rf_min_nan(fl, tf8.s0); fl = rf_min_nan(fl, tf8.s1); fl = rf_min_nan(fl, tf8.s2);
    fr = rf_min_nan(fr, tf8.s4); fr = rf_min_nan(fr, tf8.s5); fr = rf_min_nan(fr, tf8.s6);
    fl = rf_min_nan(tmax * RF_CULL_SCALE, fl * RF_SLAB_FAR_SCALE);
    fr = rf_min_nan(tmax * RF_CULL_SCALE, fr * RF_SLAB_FAR_SCALE);
    *t_l = nl;
    *t_r = nr;
    *hit_l = nl <= fl;
    *hit_r = nr <= fr;
}

/* Bit a set where d goes down axis a: there the right child (the upper side of
 * the split) is the near one. */
inline uint rf_neg_bits(const rf_ray* r)
{
    return (r->neg.x ? 1u : 0u) | (r->neg.y ? 2u : 0u) | (r->neg.z ? 4u : 0u);
}

/* One descent of traversal B at inner node *i (`hi` is its second word, whose
 * `extra` is the split axis): both children's boxes are tested; the near one (by
 * the split axis and the sign of d along it) is visited first and, when both are
 * hit, the far one is pushed with its entry distance, so it is skipped on pop once
 * a nearer hit is known. Returns 1 with *i the next node and *t_i its entry
 * distance, 0 when neither is hit. The stack holds at most one entry per tree level. */
RF_INLINE int rf_ordered_descend_enter(__global const float4* nodes, const rf_ray* r, float tmax, uint neg_bits,
                                       float4 hi, uint* i, float* t_i, uint* stack, float* stack_t, int* sp)
{
    uint left = *i + 1u;
    float4 llo, lhi, rlo, rhi;
    rf_load_node(nodes, left, &llo, &lhi);
    uint right = left + as_uint(llo.w);
    rf_load_node(nodes, right, &rlo, &rhi);
    float tl, tr;
    int hit_l, hit_r;
    rf_slab2(llo, lhi, rlo, rhi, r, tmax, &hit_l, &hit_r, &tl, &tr);
    if (!(hit_l | hit_r))
        return 0;
    int right_first = (neg_bits >> as_uint(hi.w)) & 1u;
    if (hit_l & hit_r) {
        stack[*sp] = right_first ? left : right;
        stack_t[*sp] = right_first ? tl : tr;
        *sp += 1;
        *i = right_first ? right : left;
        *t_i = right_first ? tr : tl;
    } else {
        *i = hit_l ? left : right;
        *t_i = hit_l ? tl : tr;
    }
    return 1;
}

/* rf_ordered_descend_enter without the entry distance (any hit, the top level's walks). */
RF_INLINE int rf_ordered_descend(__global const float4* nodes, const rf_ray* r, float tmax, uint neg_bits, float4 hi,
                                 uint* i, uint* stack, float* stack_t, int* sp)
{
    float t_i;
    return rf_ordered_descend_enter(nodes, r, tmax, neg_bits, hi, i, &t_i, stack, stack_t, sp);
}

/* The next pushed subtree whose entry distance may still beat tmax, into *i;
 * 0 when none is left. */
RF_INLINE int rf_ordered_pop(const uint* stack, const float* stack_t, int* sp, float tmax, uint* i)
{
    while (*sp > 0) {
        *sp -= 1;
        if (stack_t[*sp] <= tmax * RF_CULL_SCALE) {
            *i = stack[*sp];
            return 1;
        }
    }
    return 0;
}

/* Traversal B, closest hit: near child first (rf_ordered_descend_enter); a leaf's
 * triangle index is its `extra` word, and t_node, the entry distance of node i,
 * gives the hit's key (rf_hit_key) at a leaf. The node is reloaded after each step
 * rather than carried: an L1 hit, and fewer conditional moves (+3-5 % by CPU time). */
inline uint rf_closest_ordered(__global const float4* nodes, __global const float4* tris, uint n_nodes,
                               const rf_ray* r, float* best_t)
{
    uint stack[RF_STACK_SIZE];
    float stack_t[RF_STACK_SIZE];
    int sp = 0;
    uint i = 0u, best_leaf = RF_NO_HIT, neg_bits = rf_neg_bits(r);
    float t, t_node;
    float3 uvw;
    float4 lo, hi;
    if (n_nodes == 0u)
        return best_leaf;
    rf_load_node(nodes, i, &lo, &hi);
    if (!rf_slab_t(lo, hi, r, *best_t, &t_node))
        return best_leaf;
    for (;;) {
        if (as_uint(lo.w) == 1u) {
            if (rf_triangle(tris, as_uint(hi.w), r, *best_t, &t, &uvw))
                rf_take_if_nearer(rf_hit_key(t, t_node), as_uint(hi.w), best_t, &best_leaf);
        } else if (rf_ordered_descend_enter(nodes, r, *best_t, neg_bits, hi, &i, &t_node, stack, stack_t, &sp)) {
            rf_load_node(nodes, i, &lo, &hi);
            continue;
        }
        if (!rf_ordered_pop(stack, stack_t, &sp, *best_t, &i))
            return best_leaf;
        t_node = stack_t[sp];
        rf_load_node(nodes, i, &lo, &hi);
    }
}

/* Traversal B for any hit (benchmarks only: the renderer's AO uses A): the
 * same near-first walk, stopping at the first triangle hit with t <= tmax. */
inline int rf_any_hit_ordered(__global const float4* nodes, __global const float4* tris, uint n_nodes,
                              const rf_ray* r, float tmax)
{
    uint stack[RF_STACK_SIZE];
    float stack_t[RF_STACK_SIZE];
    int sp = 0;
    uint i = 0u, neg_bits = rf_neg_bits(r);
    float t;
    float3 uvw;
    float4 lo, hi;
    if (n_nodes == 0u)
        return 0;
    rf_load_node(nodes, i, &lo, &hi);
    if (!rf_slab_t(lo, hi, r, tmax, &t))
        return 0;
    for (;;) {
        if (as_uint(lo.w) == 1u) {
            if (rf_triangle(tris, as_uint(hi.w), r, tmax, &t, &uvw))
                return 1;
        } else if (rf_ordered_descend(nodes, r, tmax, neg_bits, hi, &i, stack, stack_t, &sp)) {
            rf_load_node(nodes, i, &lo, &hi);
            continue;
        }
        if (!rf_ordered_pop(stack, stack_t, &sp, tmax, &i))
            return 0;
        rf_load_node(nodes, i, &lo, &hi);
    }
}

/* The any-hit traversal of any_hit_rays: A (the seed's skip) unless a benchmark
 * builds with RF_ANY_ORDERED. */
inline int rf_any_hit(__global const float4* nodes, __global const float4* tris, uint n_nodes,
                      const rf_ray* r, float tmax)
{
#if RF_ANY_ORDERED
    return rf_any_hit_ordered(nodes, tris, n_nodes, r, tmax);
#else
    return rf_any_hit_skip(nodes, tris, n_nodes, r, tmax);
#endif
}

/* The closest-hit traversal picked at build time (settings.traversal). */
inline uint rf_closest(__global const float4* nodes, __global const float4* tris, uint n_nodes,
                       const rf_ray* r, float* best_t)
{
#if RF_CLOSEST_ORDERED
    return rf_closest_ordered(nodes, tris, n_nodes, r, best_t);
#else
    return rf_closest_skip(nodes, tris, n_nodes, r, best_t);
#endif
}

/* RF_EXTENT_SHARE of the triangle's extent from p joins p's error magnitudes, so
 * rf_offset_ray's gamma(64) lifts the AO origin by gamma(8) of it too: the watertight
 * test's t for a ray leaving p is off by a few eps times |v - p|, whatever the frame.
 * Without it a plane tilted 1e-3 from a coordinate plane through the frame's centre
 * (there |u v0| + |v v1| + |w v2| along n is 1e-3 of its size) self-hit on 12 % of its
 * AO rays; gamma(1), gamma(2), gamma(4) of the extent left 0.2 %, 3e-5 and 0 of 1.2e7
 * (bench/extremes/contact.py, "plane 1e-3 from a coordinate plane"). The cost is on
 * the leaking side: up to gamma(8) of a triangle's size more lift, which matters only
 * for triangles much larger than their distance to a contact (contact.py, "smallest
 * correct crease"). */
#define RF_EXTENT_SHARE 0.125f

/* A point or vector of 16 lanes, x of every lane in one float16 (packet shading). */
#if RF_PACKETS
typedef struct {
    float16 x, y, z;
} rf_vec16;
#endif

/* Hit point from barycentrics (more exact than o + t d) and the magnitudes that bound
 * its rounding error and the watertight t of rays leaving it (above); the unit
 * geometric normal facing a ray of direction d. Written once, component by component,
 * over a lane type F and its vector V (float3, or rf_vec16 for 16 hits at once), so
 * that the packet kernel's shading in lanes equals the single-ray kernel's bit for bit.
 * The normal is divided by its length rather than left to the builtin normalize,
 * whose float3 and float16 forms need not round alike. */
#define RF_DEFINE_SURFACE(POINT, NORMAL, F, V, MAKE)                                                          \
    RF_INLINE V POINT(F u, F v, F w, V a, V b, V c, V* p_abs)                                                 \
    {                                                                                                         \
        V p = MAKE(u * a.x + v * b.x + w * c.x, u * a.y + v * b.y + w * c.y, u * a.z + v * b.z + w * c.z);    \
        F ex = fmax(fmax(fabs(a.x - p.x), fabs(b.x - p.x)), fabs(c.x - p.x));                                 \
        F ey = fmax(fmax(fabs(a.y - p.y), fabs(b.y - p.y)), fabs(c.y - p.y));                                 \
        F ez = fmax(fmax(fabs(a.z - p.z), fabs(b.z - p.z)), fabs(c.z - p.z));                                 \
        F share = RF_EXTENT_SHARE * fmax(fmax(ex, ey), ez);                                                   \
        *p_abs = MAKE(fabs(u * a.x) + fabs(v * b.x) + fabs(w * c.x) + share,                                  \
                      fabs(u * a.y) + fabs(v * b.y) + fabs(w * c.y) + share,                                  \
                      fabs(u * a.z) + fabs(v * b.z) + fabs(w * c.z) + share);                                 \
        return p;                                                                                             \
    }                                                                                                         \
    RF_INLINE V NORMAL(V a, V b, V c, V d)                                                                    \
    {                                                                                                         \
        F e1x = b.x - a.x, e1y = b.y - a.y, e1z = b.z - a.z;                                                  \
        F e2x = c.x - a.x, e2y = c.y - a.y, e2z = c.z - a.z;                                                  \
        F nx = e1y * e2z - e1z * e2y, ny = e1z * e2x - e1x * e2z, nz = e1x * e2y - e1y * e2x;                 \
        F len = sqrt(nx * nx + ny * ny + nz * nz);                                                            \
        F facing = (nx * d.x + ny * d.y + nz * d.z > 0.0f) ? -len : len; /* the sign that faces the ray */    \
        return MAKE(nx / facing, ny / facing, nz / facing);                                                   \
    }
#define RF_MAKE_FLOAT3(x, y, z) ((float3)((x), (y), (z)))
RF_DEFINE_SURFACE(rf_surface_point, rf_facing_normal, float, float3, RF_MAKE_FLOAT3)
#if RF_PACKETS
#define RF_MAKE_VEC16(x, y, z) ((rf_vec16){(x), (y), (z)})
RF_DEFINE_SURFACE(rf_surface_point16, rf_facing_normal16, float16, rf_vec16, RF_MAKE_VEC16)
#endif

/* rf_surface_point and rf_facing_normal of triangle `leaf` at barycentrics uvw. */
inline void rf_surface(__global const float4* tris, uint leaf, float3 uvw, float3 d,
                       float3* p, float3* p_abs, float3* n)
{
    float3 v0 = tris[3u * leaf].xyz, v1 = tris[3u * leaf + 1u].xyz, v2 = tris[3u * leaf + 2u].xyz;
    *p = rf_surface_point(uvw.x, uvw.y, uvw.z, v0, v1, v2, p_abs);
    *n = rf_facing_normal(v0, v1, v2, d);
}

/* Barycentrics of the closest hit, recomputed once after traversal. */
inline float3 rf_hit_uvw(__global const float4* tris, uint leaf, const rf_ray* r)
{
    float t;
    float3 uvw = (float3)(1.0f / 3.0f);
    rf_triangle(tris, leaf, r, INFINITY, &t, &uvw);
    return uvw;
}
