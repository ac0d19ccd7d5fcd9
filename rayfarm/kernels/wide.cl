/* wide.cl: traversal of the wide BVH layout (bvh_cache/wide.py): 4 child boxes per
 * node tested in one float4 slab test, leaves of up to 4 triangles tested in one
 * float4 watertight test.
 *
 * Every lane does the seed's scalar arithmetic (rf_slab_t, rf_triangle) in the same
 * order, and each triangle is also tested against its own box (computed from its
 * vertices, as the builders' leaf boxes are), so a hit's key max(t, box entry) and the
 * tie rule (smaller leaf index) are the seed layout's: the wide walk returns the seed's
 * closest hit and any-hit answer for every ray. Children are visited nearest entry
 * first; the key makes the answer independent of that order (RF_CULL_SCALE).
 */

/* Whether any lane of a mask is set (PoCL makes the any() builtin a call). */
#define RF_ANY4(m) (((m).s0 | (m).s1 | (m).s2 | (m).s3) != 0)

typedef char rf_check_wide_node[(RF_WIDE_WIDTH == 4 && RF_WIDE_NODE_FLOAT4S == 8u) ? 1 : -1];
typedef char rf_check_wide_child_row[(RF_WIDE_ROW_CHILD == 6u) ? 1 : -1];
typedef char rf_check_wide_block[(RF_WIDE_BLOCK_FLOAT4S == 10u) ? 1 : -1];

/* Lane-wise rf_max_nan / rf_min_nan (keep a where b is NaN), with bit blends, for one
 * vector width (float4 here, float16 in packets.cl). */
#define RF_DEFINE_LANE_MIN_MAX_NAN(F, I, MAX_NAME, MIN_NAME)        \
    RF_INLINE F MAX_NAME(F a, F b)                                  \
    {                                                               \
        I m = b > a;                                                \
        return as_##F((as_##I(a) & ~m) | (as_##I(b) & m));          \
    }                                                               \
    RF_INLINE F MIN_NAME(F a, F b)                                  \
    {                                                               \
        I m = b < a;                                                \
        return as_##F((as_##I(a) & ~m) | (as_##I(b) & m));          \
    }

RF_DEFINE_LANE_MIN_MAX_NAN(float4, int4, rf_vmax_nan, rf_vmin_nan)

/* The slab test of four boxes given as plane rows (lo x, hi x, lo y, hi y, lo z, hi z)
 * against [0, tmax]: rf_slab_t per lane. The ray's sign picks the near row per axis. */
RF_INLINE int4 rf_slab4(float4 lox, float4 hix, float4 loy, float4 hiy, float4 loz, float4 hiz, const rf_ray* r,
                        float tmax, float4* t_enter)
{
    float4 nx = r->neg.x ? hix : lox, fx = r->neg.x ? lox : hix;
    float4 ny = r->neg.y ? hiy : loy, fy = r->neg.y ? loy : hiy;
    float4 nz = r->neg.z ? hiz : loz, fz = r->neg.z ? loz : hiz;
    float4 tn = (float4)(0.0f);
    tn = rf_vmax_nan(tn, (nx - r->o.x) * r->inv_d.x);
    tn = rf_vmax_nan(tn, (ny - r->o.y) * r->inv_d.y);
    tn = rf_vmax_nan(tn, (nz - r->o.z) * r->inv_d.z);
    float4 tf = (float4)(INFINITY);
    tf = rf_vmin_nan(tf, (fx - r->o.x) * r->inv_d.x);
    tf = rf_vmin_nan(tf, (fy - r->o.y) * r->inv_d.y);
    tf = rf_vmin_nan(tf, (fz - r->o.z) * r->inv_d.z);
    tf = rf_vmin_nan((float4)(tmax * RF_CULL_SCALE), tf * RF_SLAB_FAR_SCALE);
    *t_enter = tn;
    return tn <= tf;
}

RF_INLINE float4 rf_vmin(float4 a, float4 b) { return as_float4((as_int4(a) & (a < b)) | (as_int4(b) & ~(a < b))); }
RF_INLINE float4 rf_vmax(float4 a, float4 b) { return as_float4((as_int4(a) & (a > b)) | (as_int4(b) & ~(a > b))); }

/* The slab test of the leaf's triangles' own boxes, from their vertices as
 * sah.triangle_boxes computes the builders' leaf boxes (min and max of the three). */
RF_INLINE int4 rf_leaf_boxes(__global const float4* blk, const rf_ray* r, float tmax, float4* t_box)
{
    float4 v0x = blk[1], v0y = blk[2], v0z = blk[3];
    float4 v1x = blk[4], v1y = blk[5], v1z = blk[6];
    float4 v2x = blk[7], v2y = blk[8], v2z = blk[9];
    return rf_slab4(rf_vmin(rf_vmin(v0x, v1x), v2x), rf_vmax(rf_vmax(v0x, v1x), v2x),
                    rf_vmin(rf_vmin(v0y, v1y), v2y), rf_vmax(rf_vmax(v0y, v1y), v2y),
                    rf_vmin(rf_vmin(v0z, v1z), v2z), rf_vmax(rf_vmax(v0z, v1z), v2z), r, tmax, t_box);
}

/* The triangles of the leaf block at `blk` against the ray: a lane mask of those hit at
 * 0 < t <= tmax whose own box the ray enters within tmax, with t and the box entry. */
RF_INLINE int4 rf_leaf4(__global const float4* blk, const rf_ray* r, float tmax, float4* t_out, float4* t_box)
{
    /* boxes first: measured against triangles first (boxes only for lanes that hit), the
     * same within noise (Sibenik primary 8.5 vs 8.0 Mrays/s, AO 11.3 vs 11.7) */
    int4 box = ((int4)(0, 1, 2, 3) < (int4)((int)as_uint4(blk[0]).y)) & rf_leaf_boxes(blk, r, tmax, t_box);
    if (!RF_ANY4(box))
        return box;
    /* rf_triangle per lane: A = v0 - o permuted to (kx, ky, kz), sheared */
    float okx = rf_pick(r->o, r->kx), oky = rf_pick(r->o, r->ky), okz = rf_pick(r->o, r->kz);
    uint kx = (uint)r->kx, ky = (uint)r->ky, kz = (uint)r->kz;
    float4 Az = blk[1u + kz] - okz, Bz = blk[4u + kz] - okz, Cz = blk[7u + kz] - okz;
    float4 Xa = (blk[1u + kx] - okx) - r->sx * Az, Ya = (blk[1u + ky] - oky) - r->sy * Az;
    float4 Xb = (blk[4u + kx] - okx) - r->sx * Bz, Yb = (blk[4u + ky] - oky) - r->sy * Bz;
    float4 Xc = (blk[7u + kx] - okx) - r->sx * Cz, Yc = (blk[7u + ky] - oky) - r->sy * Cz;
    float4 U = Xc * Yb - Yc * Xb;
    float4 V = Xa * Yc - Ya * Xc;
    float4 W = Xb * Ya - Yb * Xa;
    int4 outside = ((U < 0.0f) | (V < 0.0f) | (W < 0.0f)) & ((U > 0.0f) | (V > 0.0f) | (W > 0.0f));
    float4 det = U + V + W;
    float4 T = U * (r->sz * Az) + V * (r->sz * Bz) + W * (r->sz * Cz);
    float4 t = T / det;
    *t_out = t;
    return box & ~outside & (det != 0.0f) & (t > 0.0f) & (t <= tmax);
}

/* Push (child, t) keeping this node's pushes sorted with the nearest on top. */
RF_INLINE void rf_wide_push(uint* stack, float* stack_t, uint* sp, uint base, uint child, float t)
{
    uint j = *sp;
    while (j > base && stack_t[j - 1u] < t) {
        stack[j] = stack[j - 1u];
        stack_t[j] = stack_t[j - 1u];
        --j;
    }
    stack[j] = child;
    stack_t[j] = t;
    *sp += 1u;
}

/* Push a node's hit children (lane order, sorted by entry so the nearest pops first). */
RF_INLINE void rf_wide_push_hits(int4 hit, float4 tn, uint4 child, uint* stack, float* stack_t, uint* sp)
{
    uint base = *sp;
    if (hit.s0) rf_wide_push(stack, stack_t, sp, base, child.s0, tn.s0);
    if (hit.s1) rf_wide_push(stack, stack_t, sp, base, child.s1, tn.s1);
    if (hit.s2) rf_wide_push(stack, stack_t, sp, base, child.s2, tn.s2);
    if (hit.s3) rf_wide_push(stack, stack_t, sp, base, child.s3, tn.s3);
}

/* Keep the nearer of the leaf's hit lanes (rf_take_if_nearer on each, in lane order). */
RF_INLINE void rf_wide_take(int4 ok, float4 t, float4 t_box, uint first, float* best_t, uint* best_leaf)
{
    if (ok.s0) rf_take_if_nearer(rf_hit_key(t.s0, t_box.s0), first, best_t, best_leaf);
    if (ok.s1) rf_take_if_nearer(rf_hit_key(t.s1, t_box.s1), first + 1u, best_t, best_leaf);
    if (ok.s2) rf_take_if_nearer(rf_hit_key(t.s2, t_box.s2), first + 2u, best_t, best_leaf);
    if (ok.s3) rf_take_if_nearer(rf_hit_key(t.s3, t_box.s3), first + 3u, best_t, best_leaf);
}

/* Closest hit within the subtree at `start` (a node word: node index, or LEAF_BIT |
 * block), keeping a nearer hit than *best_t / *best_leaf: the packet walk
 * (packets.cl) finishes single rays from a node with it. */
inline void rf_closest_wide_from(__global const float4* nodes, uint n_nodes, const rf_ray* r, uint start,
                                 float* best_t, uint* best_leaf)
{
    __global const float4* blocks = nodes + n_nodes * RF_WIDE_NODE_FLOAT4S;
    uint stack[RF_STACK_SIZE];
    float stack_t[RF_STACK_SIZE];
    uint sp = 0u, cur = start;
    for (;;) {
        if (cur & RF_WIDE_LEAF_BIT) {
            __global const float4* blk = blocks + (cur & ~RF_WIDE_LEAF_BIT) * RF_WIDE_BLOCK_FLOAT4S;
            float4 t, t_box;
            int4 ok = rf_leaf4(blk, r, *best_t, &t, &t_box);
            if (RF_ANY4(ok))
                rf_wide_take(ok, t, t_box, as_uint4(blk[0]).x, best_t, best_leaf);
        } else {
            __global const float4* nd = nodes + cur * RF_WIDE_NODE_FLOAT4S;
            float4 tn;
            int4 hit = rf_slab4(nd[0], nd[1], nd[2], nd[3], nd[4], nd[5], r, *best_t, &tn);
            rf_wide_push_hits(hit, tn, as_uint4(nd[RF_WIDE_ROW_CHILD]), stack, stack_t, &sp);
        }
        for (;;) {
            if (sp == 0u)
                return;
            --sp;
            if (stack_t[sp] <= *best_t * RF_CULL_SCALE)
                break;
        }
        cur = stack[sp];
    }
}

/* Closest hit: the leaf index (or RF_NO_HIT), its key in *best_t. */
inline uint rf_closest_wide(__global const float4* nodes, uint n_nodes, const rf_ray* r, float* best_t)
{
    uint best_leaf = RF_NO_HIT;
    rf_closest_wide_from(nodes, n_nodes, r, 0u, best_t, &best_leaf);
    return best_leaf;
}

/* Any hit in (0, tmax] within the subtree at `start` (the packet walk finishes single
 * rays from a node with it). Children in lane order: nearest first was 6-7 % slower on AO
 * rays (Sibenik 9.4 vs 10.2 Mrays/s, Conference 14.9 vs 15.8), the sort costing more
 * than the earlier exits save. */
inline int rf_any_hit_wide_from(__global const float4* nodes, uint n_nodes, const rf_ray* r, float tmax, uint start)
{
    __global const float4* blocks = nodes + n_nodes * RF_WIDE_NODE_FLOAT4S;
    uint stack[RF_STACK_SIZE];
    uint sp = 0u, cur = start;
    for (;;) {
        if (cur & RF_WIDE_LEAF_BIT) {
            float4 t, t_box;
            if (RF_ANY4(rf_leaf4(blocks + (cur & ~RF_WIDE_LEAF_BIT) * RF_WIDE_BLOCK_FLOAT4S, r, tmax, &t, &t_box)))
                return 1;
        } else {
            __global const float4* nd = nodes + cur * RF_WIDE_NODE_FLOAT4S;
            float4 tn;
            int4 hit = rf_slab4(nd[0], nd[1], nd[2], nd[3], nd[4], nd[5], r, tmax, &tn);
            uint4 child = as_uint4(nd[RF_WIDE_ROW_CHILD]);
            if (hit.s0) stack[sp++] = child.s0;
            if (hit.s1) stack[sp++] = child.s1;
            if (hit.s2) stack[sp++] = child.s2;
            if (hit.s3) stack[sp++] = child.s3;
        }
        if (sp == 0u)
            return 0;
        cur = stack[--sp];
    }
}

/* Any hit in (0, tmax]. */
inline int rf_any_hit_wide(__global const float4* nodes, uint n_nodes, const rf_ray* r, float tmax)
{
    return rf_any_hit_wide_from(nodes, n_nodes, r, tmax, 0u);
}
