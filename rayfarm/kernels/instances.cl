/* instances.cl: the two-level scene. A top-level BVH (TLAS) over instance boxes,
 * in the same flat layout as the bottom levels, whose leaves are instances; each
 * instance names one bottom-level BVH (a mesh in its own object space) and carries
 * its affine transforms (layout: INSTANCE_* in bvh_cache/layout.py).
 *
 * World space here is camera-relative: the host subtracts the camera position
 * in float64 before rounding the instance transforms to float32.
 *
 * Both traversals walk the top level the way they walk a bottom level (A: skip by
 * node_count in array order; B: near child first with a stack), transform the ray
 * into the instance's object space with its inverse affine (the direction is not
 * renormalised, so t is the same in both spaces), and walk the bottom level with
 * the single-level code of intersect.cl (or wide.cl) on offset pointers. Closest hits break
 * ties in t by (instance slot, leaf), so A and B return the same hit.
 *
 * The scene functions at the end (rf_scene_*) are what render.cl calls; with
 * RF_TWO_LEVEL 0 they are the single-level walks and the top-level arguments
 * are unused.
 */

typedef char rf_check_instance_float4s[(RF_INSTANCE_FLOAT4S == 7) ? 1 : -1];

#define RF_SCENE_PARAMS __global const float4* nodes, __global const float4* tris, uint n_nodes, \
                        __global const float4* tlas, __global const float4* inst, uint n_tlas
#define RF_SCENE_ARGS nodes, tris, n_nodes, tlas, inst, n_tlas

/* The bottom level an instance names: (node offset, node count, triangle offset), and
 * in w the instance's index in its frame (the `instance` pass). */
inline uint4 rf_instance_mesh(__global const float4* inst, uint j)
{
    return as_uint4(inst[RF_INSTANCE_FLOAT4S * j + RF_INSTANCE_ROW_MESH]);
}

/* The world (camera-relative) ray in instance j's object space. */
inline rf_ray rf_object_ray(__global const float4* inst, uint j, const rf_ray* w)
{
    __global const float4* m = inst + RF_INSTANCE_FLOAT4S * j + RF_INSTANCE_ROW_INVERSE;
    float4 r0 = m[0], r1 = m[1], r2 = m[2];
#if RF_AFFINE
    float3 o = (float3)(r0.x * w->o.x + r0.y * w->o.y + r0.z * w->o.z + r0.w,
                        r1.x * w->o.x + r1.y * w->o.y + r1.z * w->o.z + r1.w,
                        r2.x * w->o.x + r2.y * w->o.y + r2.z * w->o.z + r2.w);
    float3 d = (float3)(r0.x * w->d.x + r0.y * w->d.y + r0.z * w->d.z,
                        r1.x * w->d.x + r1.y * w->d.y + r1.z * w->d.z,
                        r2.x * w->d.x + r2.y * w->d.y + r2.z * w->d.z);
    return rf_make_ray(o, d);
#else
    /* translation only: the direction, and so all of its precomputation, stays */
    rf_ray r = *w;
    r.o = w->o + (float3)(r0.w, r1.w, r2.w);
    return r;
#endif
}

/* Keep (t, slot, leaf) if nearer, or equally near and lexicographically smaller. */
inline void rf_take_instance_hit(float t, uint slot, uint leaf, float* best_t, uint* best_slot, uint* best_leaf)
{
    if (t < *best_t || (t == *best_t && (slot < *best_slot || (slot == *best_slot && leaf < *best_leaf)))) {
        *best_t = t;
        *best_slot = slot;
        *best_leaf = leaf;
    }
}

/* Closest hit inside instance j: its bottom level walked with the world best t. */
inline void rf_closest_in_instance(RF_SCENE_PARAMS, uint j, const rf_ray* w, float* best_t, uint* best_slot,
                                   uint* best_leaf)
{
    uint4 mesh = rf_instance_mesh(inst, j);
    rf_ray r = rf_object_ray(inst, j, w);
    float t = *best_t;
#if RF_WIDE
    uint leaf = rf_closest_wide(nodes + 2u * mesh.x, mesh.y, &r, &t);
#else
    uint leaf = rf_closest(nodes + 2u * mesh.x, tris + 3u * mesh.z, mesh.y, &r, &t);
#endif
    if (leaf != RF_NO_HIT)
        rf_take_instance_hit(t, j, mesh.z + leaf, best_t, best_slot, best_leaf);
}

/* Any hit inside instance j, by the any-hit traversal. */
inline int rf_any_in_instance(RF_SCENE_PARAMS, uint j, const rf_ray* w, float tmax)
{
    uint4 mesh = rf_instance_mesh(inst, j);
    rf_ray r = rf_object_ray(inst, j, w);
#if RF_WIDE
    return rf_any_hit_wide(nodes + 2u * mesh.x, mesh.y, &r, tmax);
#else
    return rf_any_hit(nodes + 2u * mesh.x, tris + 3u * mesh.z, mesh.y, &r, tmax);
#endif
}

/* Traversal A over the top level, closest hit: the bottom-level walk's skip steps
 * (rf_skip_step), with an instance at each leaf. */
inline void rf_tlas_closest_skip(RF_SCENE_PARAMS, const rf_ray* w, float* best_t, uint* best_slot, uint* best_leaf)
{
    uint i = 0u, slot = 0u, hit_slot;
    while (i < n_tlas)
        if (rf_skip_step(tlas, w, *best_t, &i, &slot, &hit_slot))
            rf_closest_in_instance(RF_SCENE_ARGS, hit_slot, w, best_t, best_slot, best_leaf);
}

/* Traversal B over the top level, closest hit: near child first, far child pushed
 * with its entry distance (rf_ordered_descend, rf_ordered_pop). */
inline void rf_tlas_closest_ordered(RF_SCENE_PARAMS, const rf_ray* w, float* best_t, uint* best_slot,
                                    uint* best_leaf)
{
    uint stack[RF_TLAS_STACK_SIZE];
    float stack_t[RF_TLAS_STACK_SIZE];
    int sp = 0;
    uint i = 0u, neg_bits = rf_neg_bits(w);
    float t_enter;
    float4 lo, hi;
    if (n_tlas == 0u)
        return;
    rf_load_node(tlas, i, &lo, &hi);
    if (!rf_slab_t(lo, hi, w, *best_t, &t_enter))
        return;
    for (;;) {
        if (as_uint(lo.w) == 1u) {
            rf_closest_in_instance(RF_SCENE_ARGS, as_uint(hi.w), w, best_t, best_slot, best_leaf);
        } else if (rf_ordered_descend(tlas, w, *best_t, neg_bits, hi, &i, stack, stack_t, &sp)) {
            rf_load_node(tlas, i, &lo, &hi);
            continue;
        }
        if (!rf_ordered_pop(stack, stack_t, &sp, *best_t, &i))
            return;
        rf_load_node(tlas, i, &lo, &hi);
    }
}

/* Traversal A over the top level, any hit. */
inline int rf_tlas_any_skip(RF_SCENE_PARAMS, const rf_ray* w, float tmax)
{
    uint i = 0u, slot = 0u, hit_slot;
    while (i < n_tlas)
        if (rf_skip_step(tlas, w, tmax, &i, &slot, &hit_slot) && rf_any_in_instance(RF_SCENE_ARGS, hit_slot, w, tmax))
            return 1;
    return 0;
}

/* Traversal B over the top level, any hit (benchmarks: RF_ANY_ORDERED). */
inline int rf_tlas_any_ordered(RF_SCENE_PARAMS, const rf_ray* w, float tmax)
{
    uint stack[RF_TLAS_STACK_SIZE];
    float stack_t[RF_TLAS_STACK_SIZE];
    int sp = 0;
    uint i = 0u, neg_bits = rf_neg_bits(w);
    float t_enter;
    float4 lo, hi;
    if (n_tlas == 0u)
        return 0;
    rf_load_node(tlas, i, &lo, &hi);
    if (!rf_slab_t(lo, hi, w, tmax, &t_enter))
        return 0;
    for (;;) {
        if (as_uint(lo.w) == 1u) {
            if (rf_any_in_instance(RF_SCENE_ARGS, as_uint(hi.w), w, tmax))
                return 1;
        } else if (rf_ordered_descend(tlas, w, tmax, neg_bits, hi, &i, stack, stack_t, &sp)) {
            rf_load_node(tlas, i, &lo, &hi);
            continue;
        }
        if (!rf_ordered_pop(stack, stack_t, &sp, tmax, &i))
            return 0;
        rf_load_node(tlas, i, &lo, &hi);
    }
}

/* ---------------------------------------------------------------- the scene */

/* Closest hit in the scene: the global leaf (or RF_NO_HIT) and its instance slot. */
inline uint rf_scene_closest(RF_SCENE_PARAMS, const rf_ray* r, float* best_t, uint* slot)
{
#if RF_TWO_LEVEL
    uint best_leaf = RF_NO_HIT;
    *slot = RF_NO_HIT;
#if RF_CLOSEST_ORDERED
    rf_tlas_closest_ordered(RF_SCENE_ARGS, r, best_t, slot, &best_leaf);
#else
    rf_tlas_closest_skip(RF_SCENE_ARGS, r, best_t, slot, &best_leaf);
#endif
    return best_leaf;
#else
    *slot = 0u;
#if RF_WIDE
    return rf_closest_wide(nodes, n_nodes, r, best_t);
#else
    return rf_closest(nodes, tris, n_nodes, r, best_t);
#endif
#endif
}

/* Any hit in (0, tmax]. The renderer's AO uses traversal A on both levels. */
inline int rf_scene_any(RF_SCENE_PARAMS, const rf_ray* r, float tmax)
{
#if RF_TWO_LEVEL
#if RF_ANY_ORDERED
    return rf_tlas_any_ordered(RF_SCENE_ARGS, r, tmax);
#else
    return rf_tlas_any_skip(RF_SCENE_ARGS, r, tmax);
#endif
#elif RF_WIDE
    return rf_any_hit_wide(nodes, n_nodes, r, tmax);
#else
    return rf_any_hit(nodes, tris, n_nodes, r, tmax);
#endif
}

/* Hit point, the magnitudes that bound its rounding error, and the unit normal
 * facing the ray, all in world (camera-relative) space. Two-level: barycentrics
 * and the geometric normal come from the object-space triangle; the point goes
 * through the forward affine and the normal through the inverse transpose, so a
 * mirroring instance still gets a normal facing the ray. The error magnitudes
 * add the transform's own terms, |A| p_abs + |b|. */
inline void rf_scene_surface(RF_SCENE_PARAMS, uint slot, uint leaf, const rf_ray* w, float3* p, float3* p_abs,
                             float3* n)
{
#if RF_TWO_LEVEL
    rf_ray r = rf_object_ray(inst, slot, w);
    float3 uvw = rf_hit_uvw(tris, leaf, &r);
    float3 v0 = tris[3u * leaf].xyz, v1 = tris[3u * leaf + 1u].xyz, v2 = tris[3u * leaf + 2u].xyz;
    float3 po = uvw.x * v0 + uvw.y * v1 + uvw.z * v2;
    /* plus RF_EXTENT_SHARE of the triangle's extent, as the single level's rf_surface:
     * a plane tilted slightly off a coordinate plane otherwise self-hits (1.25 % of AO
     * rays at a 1e-3 tilt, bench/extremes/contact.py) */
    float3 ext = fmax(fmax(fabs(v0 - po), fabs(v1 - po)), fabs(v2 - po));
    float3 ao = fabs(uvw.x * v0) + fabs(uvw.y * v1) + fabs(uvw.z * v2) +
                (float3)(RF_EXTENT_SHARE * fmax(fmax(ext.x, ext.y), ext.z));
    float3 no = cross(v1 - v0, v2 - v0);
    __global const float4* m = inst + RF_INSTANCE_FLOAT4S * slot;
    float4 f0 = m[RF_INSTANCE_ROW_FORWARD], f1 = m[RF_INSTANCE_ROW_FORWARD + 1u], f2 = m[RF_INSTANCE_ROW_FORWARD + 2u];
    float4 i0 = m[RF_INSTANCE_ROW_INVERSE], i1 = m[RF_INSTANCE_ROW_INVERSE + 1u], i2 = m[RF_INSTANCE_ROW_INVERSE + 2u];
    *p = (float3)(dot(f0.xyz, po) + f0.w, dot(f1.xyz, po) + f1.w, dot(f2.xyz, po) + f2.w);
    *p_abs = (float3)(dot(fabs(f0.xyz), ao) + fabs(f0.w), dot(fabs(f1.xyz), ao) + fabs(f1.w),
                      dot(fabs(f2.xyz), ao) + fabs(f2.w));
    float3 ng = normalize(no.x * i0.xyz + no.y * i1.xyz + no.z * i2.xyz);
    *n = dot(ng, w->d) > 0.0f ? -ng : ng;
#else
    rf_surface(tris, leaf, rf_hit_uvw(tris, leaf, w), w->d, p, p_abs, n);
#endif
}
