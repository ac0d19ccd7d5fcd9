/* packets.cl: 16 rays at once on the wide layout (RF_PACKETS): closest hits of coherent
 * rays (rf_closest_packet) and any hits of AO rays (rf_any_packet, below).
 *
 * A packet is 16 rays, a 4 x 4 block of primary rays in practice, held as float16
 * lanes: one node visit tests a child box against all 16 rays in one float16 slab test,
 * and one leaf visit tests each triangle against all 16. The walk keeps a mask of the
 * rays that entered each pushed node, and a node with fewer than RF_PACKET_SINGLE_BELOW
 * rays left is finished ray by ray (rf_closest_wide_from). A packet whose rays do not
 * share their direction signs and watertight permutation is traced ray by ray from the
 * root: the packet test picks near planes and sheared axes once for all lanes.
 *
 * Exactness: each lane does the single-ray walk's arithmetic (rf_slab4's lane, rf_leaf4's
 * lane: rf_slab_t and rf_triangle in the same order), the hit key max(t, box entry) and
 * the tie rule (smaller leaf) do not depend on the walk, and a node is culled only when
 * every lane would cull it (its smallest entry past the largest lane's best key). So a
 * packet returns the single-ray walk's closest hit, bit for bit
 * (tests/kernels/test_packets.py).
 *
 * Measured (docs/BENCHMARKS.md, Wide BVH notes): 16 lanes over 8 (float8): Sibenik 11.0
 * vs 8.1 Mrays/s per CPU second; with leaves tested ray by ray (rf_leaf4 per lane) 8
 * lanes gained only 10-20 % over single rays. PoCL's pthread device crashed at its own
 * local size for this kernel (16 rays of private state per work-item): the host launches
 * it with RF_PACKET_LOCAL work-items per group.
 */

#if RF_PACKETS

/* Below this many rays a node's subtree is walked ray by ray: 2 measured as fast as 4
 * and 5 (Sibenik and Conference primary rays, within noise). */
#define RF_PACKET_SINGLE_BELOW 2

typedef char rf_check_packet[(RF_PACKET == 16) ? 1 : -1];

RF_DEFINE_LANE_MIN_MAX_NAN(float16, int16, rf_pmax_nan, rf_pmin_nan)

/* A lane mask (-1 / 0 per lane) as 16 bits, lane l in bit l. */
RF_INLINE uint rf_pbits(int16 m)
{
    int16 b = m & (int16)(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768);
    int8 s8 = b.lo | b.hi;
    int4 s4 = s8.lo | s8.hi;
    int2 s2 = s4.lo | s4.hi;
    return (uint)(s2.x | s2.y);
}

/* 16 bits as a lane mask. */
RF_INLINE int16 rf_planes(uint bits)
{
    return -(((int16)((int)bits) >> (int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)) & 1);
}

RF_INLINE float rf_phmin(float16 v)
{
    float8 a = v.lo < v.hi ? v.lo : v.hi;
    float4 b = a.lo < a.hi ? a.lo : a.hi;
    float2 c = b.lo < b.hi ? b.lo : b.hi;
    return c.x < c.y ? c.x : c.y;
}

RF_INLINE float rf_phmax(float16 v)
{
    float8 a = v.lo > v.hi ? v.lo : v.hi;
    float4 b = a.lo > a.hi ? a.lo : a.hi;
    float2 c = b.lo > b.hi ? b.lo : b.hi;
    return c.x > c.y ? c.x : c.y;
}

RF_INLINE float rf_smin(float a, float b) { return a < b ? a : b; }
RF_INLINE float rf_smax(float a, float b) { return a > b ? a : b; }

/* Rays as lanes, for both packet walks: rf_packet_lanes holds 16 rays' origins and
 * directions as the caller writes them, rf_any_packet_of does rf_make_ray's per-ray
 * precomputation for all 16 in float16 lanes. Built from 16 rf_ray structs instead
 * (scalar rf_make_ray per ray, then a gather), the setup was about half of the AO cost
 * of a k = 1 Sibenik frame; in lanes the frame took 7 % less CPU time at 1 and at 2
 * fibonacci samples (320x180, interleaved medians, 31.1 vs 33.5 ms and 43.4 vs 46.8 ms
 * on a loaded AMD Zen 4, PoCL 3.1), bit-identical. */

/* a or b per lane: b where m is set */
RF_INLINE float16 rf_pblend(float a, float b, int16 m)
{
    return as_float16((as_int16((float16)(a)) & ~m) | (as_int16((float16)(b)) & m));
}

/* x0 where k0, x1 where k1, else x2 (one of three per lane) */
RF_INLINE float16 rf_ppick(float16 x0, float16 x1, float16 x2, int16 k0, int16 k1)
{
    return as_float16((as_int16(x0) & k0) | (as_int16(x1) & k1) | (as_int16(x2) & ~(k0 | k1)));
}

typedef struct {
    float16 ox, oy, oz, ix, iy, iz; /* origin, 1 / d */
    float16 okx, oky, okz;          /* origin on each lane's sheared axes */
    float16 sx, sy, sz, tmax;
    int16 nx, ny, nz;               /* sign masks */
    int16 kx0, kx1, ky0, ky1, kz0, kz1; /* lane's kx == 0, kx == 1, ... */
} rf_any_packet_rays;

/* rf_make_ray for 16 rays at once, from their origins and directions as lanes: the same
 * operations lane by lane (1 / d, the sign masks, the largest axis kz, the swap of kx
 * and ky where d[kz] < 0, the shear), so every lane holds exactly the values rf_make_ray
 * gives that ray. Built in registers instead of gathered from 16 rf_ray structs: the
 * gather and the scalar divisions were half of an AO packet's setup. */
RF_INLINE rf_any_packet_rays rf_any_packet_of(float16 ox, float16 oy, float16 oz, float16 dx, float16 dy,
                                              float16 dz, float16 tmax)
{
    rf_any_packet_rays p;
    p.ox = ox; p.oy = oy; p.oz = oz;
    p.ix = (float16)(1.0f) / dx; p.iy = (float16)(1.0f) / dy; p.iz = (float16)(1.0f) / dz;
    p.nx = as_int16(dx) >> 31; p.ny = as_int16(dy) >> 31; p.nz = as_int16(dz) >> 31; /* signbit */
    float16 ax = as_float16(as_int16(dx) & 0x7fffffff), ay = as_float16(as_int16(dy) & 0x7fffffff),
            az = as_float16(as_int16(dz) & 0x7fffffff);
    int16 xy = ax >= ay, xz = ax >= az, yz = ay >= az;
    int16 z0 = xy & xz, z1 = ~xy & yz, z2 = ~(z0 | z1); /* kz, as rf_make_ray's ternaries */
    int16 flip = rf_ppick(dx, dy, dz, z0, z1) < 0.0f;   /* kx and ky swapped */
    /* unswapped (kx, ky) = (1, 2), (2, 0), (0, 1) for kz = 0, 1, 2 */
    p.kx0 = (z2 & ~flip) | (z1 & flip); p.kx1 = (z0 & ~flip) | (z2 & flip);
    p.ky0 = (z1 & ~flip) | (z2 & flip); p.ky1 = (z2 & ~flip) | (z0 & flip);
    p.kz0 = z0; p.kz1 = z1;
    float16 dkz = rf_ppick(dx, dy, dz, z0, z1);
    p.sx = rf_ppick(dx, dy, dz, p.kx0, p.kx1) / dkz;
    p.sy = rf_ppick(dx, dy, dz, p.ky0, p.ky1) / dkz;
    p.sz = (float16)(1.0f) / dkz;
    p.okx = rf_ppick(ox, oy, oz, p.kx0, p.kx1);
    p.oky = rf_ppick(ox, oy, oz, p.ky0, p.ky1);
    p.okz = rf_ppick(ox, oy, oz, z0, z1);
    p.tmax = tmax;
    return p;
}

/* 16 rays' origins and directions, lane by lane: x of every lane, then y, then z. The
 * packet walk builds a lane's rf_ray from it only where it finishes that ray alone. */
typedef struct {
    float o[3 * RF_PACKET];
    float d[3 * RF_PACKET];
    float tmax[RF_PACKET];
} rf_packet_lanes;

/* Lane l's origin and tmax, its direction to be stored by the caller. */
RF_INLINE void rf_lanes_set_origin(rf_packet_lanes* lanes, uint l, float3 o, float tmax)
{
    lanes->o[l] = o.x; lanes->o[RF_PACKET + l] = o.y; lanes->o[2 * RF_PACKET + l] = o.z;
    lanes->tmax[l] = tmax;
}

RF_INLINE void rf_lanes_set(rf_packet_lanes* lanes, uint l, float3 o, float3 d, float tmax)
{
    rf_lanes_set_origin(lanes, l, o, tmax);
    lanes->d[l] = d.x; lanes->d[RF_PACKET + l] = d.y; lanes->d[2 * RF_PACKET + l] = d.z;
}

RF_INLINE rf_any_packet_rays rf_any_packet_of_lanes(const rf_packet_lanes* lanes)
{
    return rf_any_packet_of(vload16(0, lanes->o), vload16(1, lanes->o), vload16(2, lanes->o), vload16(0, lanes->d),
                            vload16(1, lanes->d), vload16(2, lanes->d), vload16(0, lanes->tmax));
}

RF_INLINE rf_ray rf_lane_ray(const rf_packet_lanes* lanes, uint l)
{
    return rf_make_ray((float3)(lanes->o[l], lanes->o[RF_PACKET + l], lanes->o[2 * RF_PACKET + l]),
                       (float3)(lanes->d[l], lanes->d[RF_PACKET + l], lanes->d[2 * RF_PACKET + l]));
}

/* A packet's rays as lanes; signs and permutation are shared by all lanes. */
typedef struct {
    float16 ox, oy, oz, ix, iy, iz; /* origin, 1 / d */
    float16 okx, oky, okz;          /* origin on the sheared axes kx, ky, kz */
    float16 sx, sy, sz;             /* the watertight shear */
    int nx, ny, nz, kx, ky, kz;
} rf_packet;

#define RF_PLANES(rays, f)                                                                                          \
    (float16)(rays[0].f, rays[1].f, rays[2].f, rays[3].f, rays[4].f, rays[5].f, rays[6].f, rays[7].f, rays[8].f,    \
              rays[9].f, rays[10].f, rays[11].f, rays[12].f, rays[13].f, rays[14].f, rays[15].f)

/* The lane of bit `first` of a lane mask, as 0 or 1. */
RF_INLINE int rf_mask_bit(int16 m, uint first)
{
    return (int)((rf_pbits(m) >> first) & 1u);
}

/* Whether the rays of `live` share direction signs and watertight permutation (the
 * packet test's need): each mask is set on all of them or on none. */
RF_INLINE int rf_packet_uniform(const rf_any_packet_rays* r, uint live)
{
    int16 masks[9] = {r->nx, r->ny, r->nz, r->kx0, r->kx1, r->ky0, r->ky1, r->kz0, r->kz1};
    int same = 1;
    for (uint i = 0u; i < 9u; ++i) {
        uint bits = rf_pbits(masks[i]) & live;
        same &= (bits == 0u) | (bits == live);
    }
    return same;
}

/* The packet of uniform rays r (rf_packet_uniform), signs and axes those of lane `first`. */
RF_INLINE rf_packet rf_make_packet(const rf_any_packet_rays* r, uint first)
{
    rf_packet p;
    p.ox = r->ox; p.oy = r->oy; p.oz = r->oz;
    p.ix = r->ix; p.iy = r->iy; p.iz = r->iz;
    p.sx = r->sx; p.sy = r->sy; p.sz = r->sz;
    p.okx = r->okx; p.oky = r->oky; p.okz = r->okz;
    p.nx = rf_mask_bit(r->nx, first); p.ny = rf_mask_bit(r->ny, first); p.nz = rf_mask_bit(r->nz, first);
    p.kx = rf_mask_bit(r->kx0, first) ? 0 : (rf_mask_bit(r->kx1, first) ? 1 : 2);
    p.ky = rf_mask_bit(r->ky0, first) ? 0 : (rf_mask_bit(r->ky1, first) ? 1 : 2);
    p.kz = rf_mask_bit(r->kz0, first) ? 0 : (rf_mask_bit(r->kz1, first) ? 1 : 2);
    return p;
}

/* One box (near and far planes per axis, by the packet's signs) against every lane:
 * rf_slab_t per lane, with each lane's own tmax. */
RF_INLINE int16 rf_packet_slab(float nx, float fx, float ny, float fy, float nz, float fz, const rf_packet* p,
                               float16 tmax, float16* t_enter)
{
    float16 tn = (float16)(0.0f);
    tn = rf_pmax_nan(tn, ((float16)(nx) - p->ox) * p->ix);
    tn = rf_pmax_nan(tn, ((float16)(ny) - p->oy) * p->iy);
    tn = rf_pmax_nan(tn, ((float16)(nz) - p->oz) * p->iz);
    float16 tf = (float16)(INFINITY);
    tf = rf_pmin_nan(tf, ((float16)(fx) - p->ox) * p->ix);
    tf = rf_pmin_nan(tf, ((float16)(fy) - p->oy) * p->iy);
    tf = rf_pmin_nan(tf, ((float16)(fz) - p->oz) * p->iz);
    tf = rf_pmin_nan(tmax * RF_CULL_SCALE, tf * RF_SLAB_FAR_SCALE);
    *t_enter = tn;
    return tn <= tf;
}

/* Lane `lane` of a float4 row, lane a loop variable. */
RF_INLINE float rf_row_lane(float4 row, int lane)
{
    return lane == 0 ? row.s0 : (lane == 1 ? row.s1 : (lane == 2 ? row.s2 : row.s3));
}

/* The watertight test's second half on sheared coordinates, per lane (rf_triangle's
 * arithmetic): the lanes hit at 0 < t <= tmax, with t. */
RF_INLINE int16 rf_packet_sheared(float16 Az, float16 Bz, float16 Cz, float16 Xa, float16 Ya, float16 Xb,
                                  float16 Yb, float16 Xc, float16 Yc, float16 sz, float16 tmax, float16* t_out)
{
    float16 U = Xc * Yb - Yc * Xb;
    float16 V = Xa * Yc - Ya * Xc;
    float16 W = Xb * Ya - Yb * Xa;
    int16 outside = ((U < 0.0f) | (V < 0.0f) | (W < 0.0f)) & ((U > 0.0f) | (V > 0.0f) | (W > 0.0f));
    float16 det = U + V + W;
    float16 T = U * (sz * Az) + V * (sz * Bz) + W * (sz * Cz);
    float16 t = T / det;
    *t_out = t;
    return ~outside & (det != 0.0f) & (t > 0.0f) & (t <= tmax);
}

/* Triangle `lane` of a leaf block (global leaf index `leaf`) against the active lanes:
 * rf_leaf4's arithmetic for that triangle per ray, then rf_take_if_nearer per lane. */
RF_INLINE void rf_packet_triangle(__global const float4* blk, int lane, uint leaf, const rf_packet* p, int16 active,
                                  float16* best_t, uint16* best_leaf)
{
    float a[3] = {rf_row_lane(blk[1], lane), rf_row_lane(blk[2], lane), rf_row_lane(blk[3], lane)};
    float b[3] = {rf_row_lane(blk[4], lane), rf_row_lane(blk[5], lane), rf_row_lane(blk[6], lane)};
    float c[3] = {rf_row_lane(blk[7], lane), rf_row_lane(blk[8], lane), rf_row_lane(blk[9], lane)};
    /* the triangle's own box, as rf_leaf_boxes (sah.triangle_boxes) */
    float lx = rf_smin(rf_smin(a[0], b[0]), c[0]), hx = rf_smax(rf_smax(a[0], b[0]), c[0]);
    float ly = rf_smin(rf_smin(a[1], b[1]), c[1]), hy = rf_smax(rf_smax(a[1], b[1]), c[1]);
    float lz = rf_smin(rf_smin(a[2], b[2]), c[2]), hz = rf_smax(rf_smax(a[2], b[2]), c[2]);
    float16 t_box;
    int16 box = active & rf_packet_slab(p->nx ? hx : lx, p->nx ? lx : hx, p->ny ? hy : ly, p->ny ? ly : hy,
                                        p->nz ? hz : lz, p->nz ? lz : hz, p, *best_t, &t_box);
    if (rf_pbits(box) == 0u)
        return;
    float16 Az = (float16)(a[p->kz]) - p->okz, Bz = (float16)(b[p->kz]) - p->okz, Cz = (float16)(c[p->kz]) - p->okz;
    float16 Xa = ((float16)(a[p->kx]) - p->okx) - p->sx * Az, Ya = ((float16)(a[p->ky]) - p->oky) - p->sy * Az;
    float16 Xb = ((float16)(b[p->kx]) - p->okx) - p->sx * Bz, Yb = ((float16)(b[p->ky]) - p->oky) - p->sy * Bz;
    float16 Xc = ((float16)(c[p->kx]) - p->okx) - p->sx * Cz, Yc = ((float16)(c[p->ky]) - p->oky) - p->sy * Cz;
    float16 t;
    int16 ok = box & rf_packet_sheared(Az, Bz, Cz, Xa, Ya, Xb, Yb, Xc, Yc, p->sz, *best_t, &t);
    int16 later = t_box > t; /* rf_hit_key */
    float16 key = as_float16((as_int16(t) & ~later) | (as_int16(t_box) & later));
    uint16 id = (uint16)(leaf);
    int16 take = ok & ((key < *best_t) | ((key == *best_t) & as_int16(id < *best_leaf)));
    *best_t = as_float16((as_int16(*best_t) & ~take) | (as_int16(key) & take));
    *best_leaf = as_uint16((as_int16(*best_leaf) & ~take) | (as_int16(id) & take));
}

/* Push (child, lanes, smallest entry), keeping this node's pushes sorted with the nearest on top. */
RF_INLINE void rf_packet_push(uint* stack, uint* stack_lanes, float* stack_t, uint* sp, uint base, uint child,
                              uint lanes, float t)
{
    uint j = *sp;
    while (j > base && stack_t[j - 1u] < t) {
        stack[j] = stack[j - 1u];
        stack_lanes[j] = stack_lanes[j - 1u];
        stack_t[j] = stack_t[j - 1u];
        --j;
    }
    stack[j] = child;
    stack_lanes[j] = lanes;
    stack_t[j] = t;
    *sp += 1u;
}

/* Closest hits of the rays of `live` (bit l: lane l of `rays` is a ray; their tmax is
 * not read): best_t[l] (keys, INFINITY on a miss) and best_leaf[l] (RF_NO_HIT), as
 * rf_closest_wide gives them. */
inline void rf_closest_packet(__global const float4* nodes, uint n_nodes, const rf_packet_lanes* rays, uint live,
                              float* best_t, uint* best_leaf)
{
    for (uint l = 0u; l < RF_PACKET; ++l) {
        best_t[l] = INFINITY;
        best_leaf[l] = RF_NO_HIT;
    }
    if (live == 0u)
        return;
    uint first = 31u - clz(live & (0u - live)); /* the lowest live lane */
    rf_any_packet_rays r = rf_any_packet_of_lanes(rays);
    if (!rf_packet_uniform(&r, live)) {
        for (uint l = 0u; l < RF_PACKET; ++l)
            if (live & (1u << l)) {
                rf_ray ray = rf_lane_ray(rays, l);
                rf_closest_wide_from(nodes, n_nodes, &ray, 0u, &best_t[l], &best_leaf[l]);
            }
        return;
    }
    rf_packet p = rf_make_packet(&r, first);
    __global const float4* blocks = nodes + n_nodes * RF_WIDE_NODE_FLOAT4S;
    uint stack[RF_STACK_SIZE];
    uint stack_lanes[RF_STACK_SIZE];
    float stack_t[RF_STACK_SIZE];
    uint sp = 0u, cur = 0u, lanes = live;
    float16 bt = (float16)(INFINITY);
    uint16 bl = (uint16)(RF_NO_HIT);
    float worst = INFINITY; /* the largest lane's best key: an entry past it is culled for all */
    for (;;) {
        if (popcount(lanes) < RF_PACKET_SINGLE_BELOW) {
            vstore16(bt, 0, best_t);
            vstore16(bl, 0, best_leaf);
            for (uint l = 0u; l < RF_PACKET; ++l)
                if (lanes & (1u << l)) {
                    rf_ray ray = rf_lane_ray(rays, l);
                    rf_closest_wide_from(nodes, n_nodes, &ray, cur, &best_t[l], &best_leaf[l]);
                }
            bt = vload16(0, best_t);
            bl = vload16(0, best_leaf);
            worst = rf_phmax(bt);
        } else if (cur & RF_WIDE_LEAF_BIT) {
            __global const float4* blk = blocks + (cur & ~RF_WIDE_LEAF_BIT) * RF_WIDE_BLOCK_FLOAT4S;
            uint4 head = as_uint4(blk[0]);
            int16 active = rf_planes(lanes);
            for (int j = 0; j < (int)head.y; ++j)
                rf_packet_triangle(blk, j, head.x + (uint)j, &p, active, &bt, &bl);
            worst = rf_phmax(bt);
        } else {
            __global const float4* nd = nodes + cur * RF_WIDE_NODE_FLOAT4S;
            float4 nx = p.nx ? nd[1] : nd[0], fx = p.nx ? nd[0] : nd[1];
            float4 ny = p.ny ? nd[3] : nd[2], fy = p.ny ? nd[2] : nd[3];
            float4 nz = p.nz ? nd[5] : nd[4], fz = p.nz ? nd[4] : nd[5];
            uint4 child = as_uint4(nd[RF_WIDE_ROW_CHILD]);
            uint base = sp, m;
            float16 tn;
            m = rf_pbits(rf_packet_slab(nx.s0, fx.s0, ny.s0, fy.s0, nz.s0, fz.s0, &p, bt, &tn)) & lanes;
            if (m) rf_packet_push(stack, stack_lanes, stack_t, &sp, base, child.s0, m, rf_phmin(tn));
            m = rf_pbits(rf_packet_slab(nx.s1, fx.s1, ny.s1, fy.s1, nz.s1, fz.s1, &p, bt, &tn)) & lanes;
            if (m) rf_packet_push(stack, stack_lanes, stack_t, &sp, base, child.s1, m, rf_phmin(tn));
            m = rf_pbits(rf_packet_slab(nx.s2, fx.s2, ny.s2, fy.s2, nz.s2, fz.s2, &p, bt, &tn)) & lanes;
            if (m) rf_packet_push(stack, stack_lanes, stack_t, &sp, base, child.s2, m, rf_phmin(tn));
            m = rf_pbits(rf_packet_slab(nx.s3, fx.s3, ny.s3, fy.s3, nz.s3, fz.s3, &p, bt, &tn)) & lanes;
            if (m) rf_packet_push(stack, stack_lanes, stack_t, &sp, base, child.s3, m, rf_phmin(tn));
        }
        for (;;) {
            if (sp == 0u) {
                vstore16(bt, 0, best_t);
                vstore16(bl, 0, best_leaf);
                return;
            }
            --sp;
            if (stack_t[sp] <= worst * RF_CULL_SCALE)
                break;
        }
        cur = stack[sp];
        lanes = stack_lanes[sp];
    }
}

/* Any-hit packets: 16 rays of any directions (an AO ray set: consecutive samples of a
 * subpixel, then the next subpixel's), so signs and permutations are per lane, picked
 * with bit blends instead of once per packet. A ray leaves the packet once occluded;
 * a node left with fewer than RF_PACKET_SINGLE_BELOW rays is finished ray by ray
 * (rf_any_hit_wide_from). Children in lane order, as the single-ray any hit.
 * The caller hands the rays over as lanes (rf_packet_lanes: origins, directions, tmax). */

/* One box (lo, hi per axis) against every lane within its tmax: rf_slab_t per lane. */
RF_INLINE int16 rf_any_packet_slab(float lx, float hx, float ly, float hy, float lz, float hz,
                                   const rf_any_packet_rays* p, float16* t_enter)
{
    float16 tn = (float16)(0.0f);
    tn = rf_pmax_nan(tn, (rf_pblend(lx, hx, p->nx) - p->ox) * p->ix);
    tn = rf_pmax_nan(tn, (rf_pblend(ly, hy, p->ny) - p->oy) * p->iy);
    tn = rf_pmax_nan(tn, (rf_pblend(lz, hz, p->nz) - p->oz) * p->iz);
    float16 tf = (float16)(INFINITY);
    tf = rf_pmin_nan(tf, (rf_pblend(hx, lx, p->nx) - p->ox) * p->ix);
    tf = rf_pmin_nan(tf, (rf_pblend(hy, ly, p->ny) - p->oy) * p->iy);
    tf = rf_pmin_nan(tf, (rf_pblend(hz, lz, p->nz) - p->oz) * p->iz);
    tf = rf_pmin_nan(p->tmax * RF_CULL_SCALE, tf * RF_SLAB_FAR_SCALE);
    *t_enter = tn;
    return tn <= tf;
}

/* The active lanes that triangle `lane` of a leaf block occludes (rf_leaf4's lane). */
RF_INLINE int16 rf_any_packet_triangle(__global const float4* blk, int lane, const rf_any_packet_rays* p,
                                       int16 active)
{
    float a0 = rf_row_lane(blk[1], lane), a1 = rf_row_lane(blk[2], lane), a2 = rf_row_lane(blk[3], lane);
    float b0 = rf_row_lane(blk[4], lane), b1 = rf_row_lane(blk[5], lane), b2 = rf_row_lane(blk[6], lane);
    float c0 = rf_row_lane(blk[7], lane), c1 = rf_row_lane(blk[8], lane), c2 = rf_row_lane(blk[9], lane);
    float16 t_box;
    int16 box = active & rf_any_packet_slab(rf_smin(rf_smin(a0, b0), c0), rf_smax(rf_smax(a0, b0), c0),
                                            rf_smin(rf_smin(a1, b1), c1), rf_smax(rf_smax(a1, b1), c1),
                                            rf_smin(rf_smin(a2, b2), c2), rf_smax(rf_smax(a2, b2), c2), p, &t_box);
    if (rf_pbits(box) == 0u)
        return box;
    float16 A0 = (float16)(a0), A1 = (float16)(a1), A2 = (float16)(a2);
    float16 B0 = (float16)(b0), B1 = (float16)(b1), B2 = (float16)(b2);
    float16 C0 = (float16)(c0), C1 = (float16)(c1), C2 = (float16)(c2);
    float16 Az = rf_ppick(A0, A1, A2, p->kz0, p->kz1) - p->okz;
    float16 Bz = rf_ppick(B0, B1, B2, p->kz0, p->kz1) - p->okz;
    float16 Cz = rf_ppick(C0, C1, C2, p->kz0, p->kz1) - p->okz;
    float16 Xa = (rf_ppick(A0, A1, A2, p->kx0, p->kx1) - p->okx) - p->sx * Az;
    float16 Ya = (rf_ppick(A0, A1, A2, p->ky0, p->ky1) - p->oky) - p->sy * Az;
    float16 Xb = (rf_ppick(B0, B1, B2, p->kx0, p->kx1) - p->okx) - p->sx * Bz;
    float16 Yb = (rf_ppick(B0, B1, B2, p->ky0, p->ky1) - p->oky) - p->sy * Bz;
    float16 Xc = (rf_ppick(C0, C1, C2, p->kx0, p->kx1) - p->okx) - p->sx * Cz;
    float16 Yc = (rf_ppick(C0, C1, C2, p->ky0, p->ky1) - p->oky) - p->sy * Cz;
    float16 t;
    return box & rf_packet_sheared(Az, Bz, Cz, Xa, Ya, Xb, Yb, Xc, Yc, p->sz, p->tmax, &t);
}

/* A box holding every lane's segment o + t d, 0 <= t <= tmax (x, y, z in lo/hi), grown by
 * a margin, or the whole space where a tmax is infinite. A child box that does not
 * meet it cannot hold a hit of any lane, so the walk skips it without the 16-lane slab
 * test (testing the leaf triangles' own boxes against it too gained nothing). The margin keeps the skip exact: a triangle is hit at a computed
 * t <= tmax (the slab tests let in boxes entered up to RF_CULL_SCALE past it), so the
 * segments run to 1.0001 tmax and the box grows by 1e-4 of its coordinates' size, far
 * more than the roundings of o + t d. */
RF_INLINE void rf_segment_bounds(const rf_packet_lanes* lanes, float4* lo, float4* hi)
{
    float16 t = vload16(0, lanes->tmax);
    if (!(rf_phmax(t) < INFINITY)) {
        *lo = (float4)(-INFINITY);
        *hi = (float4)(INFINITY);
        return;
    }
    t *= 1.0001f;
    float l[3], h[3];
    for (int a = 0; a < 3; ++a) {
        float16 o = vload16(a, lanes->o), e = o + vload16(a, lanes->d) * t;
        l[a] = rf_smin(rf_phmin(o), rf_phmin(e));
        h[a] = rf_smax(rf_phmax(o), rf_phmax(e));
        float margin = 1e-4f * (fabs(l[a]) + fabs(h[a])) + 1e-30f;
        l[a] -= margin;
        h[a] += margin;
    }
    *lo = (float4)(l[0], l[1], l[2], 0.0f);
    *hi = (float4)(h[0], h[1], h[2], 0.0f);
}

/* Which rays of `live` are occluded within their tmax (bit l for lane l of `packet`). */
inline uint rf_any_packet(__global const float4* nodes, uint n_nodes, const rf_packet_lanes* packet, uint live)
{
    if (live == 0u)
        return 0u;
    rf_any_packet_rays p = rf_any_packet_of_lanes(packet);
    float4 seg_lo, seg_hi;
    rf_segment_bounds(packet, &seg_lo, &seg_hi);
    __global const float4* blocks = nodes + n_nodes * RF_WIDE_NODE_FLOAT4S;
    uint stack[RF_STACK_SIZE];
    uint stack_lanes[RF_STACK_SIZE];
    uint sp = 0u, cur = 0u, lanes = live, hit = 0u;
    for (;;) {
        lanes &= ~hit;
        if (lanes == 0u) {
            /* every ray that entered this node is occluded already */
        } else if (popcount(lanes) < RF_PACKET_SINGLE_BELOW) {
            for (uint l = 0u; l < RF_PACKET; ++l) {
                if (!(lanes & (1u << l)))
                    continue;
                rf_ray ray = rf_lane_ray(packet, l);
                if (rf_any_hit_wide_from(nodes, n_nodes, &ray, packet->tmax[l], cur))
                    hit |= 1u << l;
            }
        } else if (cur & RF_WIDE_LEAF_BIT) {
            __global const float4* blk = blocks + (cur & ~RF_WIDE_LEAF_BIT) * RF_WIDE_BLOCK_FLOAT4S;
            int16 active = rf_planes(lanes);
            int count = (int)as_uint4(blk[0]).y;
            for (int j = 0; j < count; ++j) {
                int16 occluded = rf_any_packet_triangle(blk, j, &p, active);
                active &= ~occluded;
                hit |= rf_pbits(occluded);
            }
        } else {
            __global const float4* nd = nodes + cur * RF_WIDE_NODE_FLOAT4S;
            float4 lx = nd[0], hx = nd[1], ly = nd[2], hy = nd[3], lz = nd[4], hz = nd[5];
            uint4 child = as_uint4(nd[RF_WIDE_ROW_CHILD]);
            /* the children that meet the segments' box (rf_segment_bounds) */
            int4 meet = (lx <= seg_hi.x) & (hx >= seg_lo.x) & (ly <= seg_hi.y) & (hy >= seg_lo.y) &
                        (lz <= seg_hi.z) & (hz >= seg_lo.z);
            float16 tn;
            uint m;
            if (meet.s0) {
                m = rf_pbits(rf_any_packet_slab(lx.s0, hx.s0, ly.s0, hy.s0, lz.s0, hz.s0, &p, &tn)) & lanes;
                if (m) { stack[sp] = child.s0; stack_lanes[sp++] = m; }
            }
            if (meet.s1) {
                m = rf_pbits(rf_any_packet_slab(lx.s1, hx.s1, ly.s1, hy.s1, lz.s1, hz.s1, &p, &tn)) & lanes;
                if (m) { stack[sp] = child.s1; stack_lanes[sp++] = m; }
            }
            if (meet.s2) {
                m = rf_pbits(rf_any_packet_slab(lx.s2, hx.s2, ly.s2, hy.s2, lz.s2, hz.s2, &p, &tn)) & lanes;
                if (m) { stack[sp] = child.s2; stack_lanes[sp++] = m; }
            }
            if (meet.s3) {
                m = rf_pbits(rf_any_packet_slab(lx.s3, hx.s3, ly.s3, hy.s3, lz.s3, hz.s3, &p, &tn)) & lanes;
                if (m) { stack[sp] = child.s3; stack_lanes[sp++] = m; }
            }
        }
        if (sp == 0u || (hit & live) == live)
            return hit & live;
        --sp;
        cur = stack[sp];
        lanes = stack_lanes[sp];
    }
}

#endif /* RF_PACKETS */
