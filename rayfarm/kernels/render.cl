/* render.cl: camera rays, robust AO ray origins, shading, and the kernels.
 *
 * Prepended by render.py: the layout defines (layout.py), the build switches of
 * one KernelFeatures value (features.py), intersect.cl, samplers.cl and
 * instances.cl. Every kernel takes the scene as RF_SCENE_PARAMS (instances.cl):
 * the bottom-level buffers, and the top level and instances when RF_TWO_LEVEL.
 *
 * Kernels:
 *   render_tile      one work-item per subpixel of a tile: the farm's path (beauty,
 *                    and the AOV passes of RF_AOV_* into `aov`).
 *   primary_pass,    the passes of an error-target render (adaptive.py).
 *   ao_pass
 *   closest_hit_rays ray queries for tests and benchmarks (same traversal code).
 *   any_hit_rays     any-hit queries (A; B with RF_ANY_ORDERED), origin.w = tmax.
 *   export_rays      the exact primary and AO rays render_tile traces.
 *   sample_dirs      sampler directions for given normals and pixel keys.
 */

/* Camera and frame geometry, passed as one struct-free set of float4s:
 * cam_o = position, cam_f = forward, cam_r = r * tan(fov/2) * W/H,
 * cam_u = u * tan(fov/2) (see rayfarm/scene/camera.py and docs/camera.md). */

/* Where inside its subpixel a primary ray passes, in [0, 1)^2: the centre, or with
 * RF_PIXEL_JITTER a uniform position drawn from the subpixel's key. The k x k
 * subpixels are the strata of the pixel, so jittered images converge to the
 * pixel-area average instead of aliasing at the subpixel centres. */
inline float2 rf_subpixel_offset(uint key)
{
#if RF_PIXEL_JITTER
    return (float2)(rf_uniform(key, RF_JITTER_SAMPLE, 0u), rf_uniform(key, RF_JITTER_SAMPLE, 1u));
#else
    return (float2)(0.5f, 0.5f);
#endif
}

/* Primary ray direction through point (ax, ay) of subpixel (X, Y) of a (WS x HS)
 * subpixel frame; over a lane type, as RF_DEFINE_SURFACE, so that the packet kernel's
 * rays in lanes are the single-ray kernel's (divided by the length, not normalize). */
#define RF_DEFINE_CAMERA_DIR(NAME, F, V, MAKE)                                                               \
    RF_INLINE V NAME(float4 cam_f, float4 cam_r, float4 cam_u, F X, F Y, uint WS, uint HS, F ax, F ay)       \
    {                                                                                                        \
        F s = (X + ax) / (float)WS;                                                                          \
        F t = (Y + ay) / (float)HS;                                                                          \
        F a = 2.0f * s - 1.0f, b = 1.0f - 2.0f * t;                                                          \
        F x = cam_f.x + a * cam_r.x + b * cam_u.x, y = cam_f.y + a * cam_r.y + b * cam_u.y,                  \
          z = cam_f.z + a * cam_r.z + b * cam_u.z;                                                           \
        F len = sqrt(x * x + y * y + z * z);                                                                 \
        return MAKE(x / len, y / len, z / len);                                                              \
    }
RF_DEFINE_CAMERA_DIR(rf_camera_dir_of, float, float3, RF_MAKE_FLOAT3)
#if RF_PACKETS
RF_DEFINE_CAMERA_DIR(rf_camera_dir16, float16, rf_vec16, RF_MAKE_VEC16)
#endif

inline float3 rf_camera_dir(float4 cam_f, float4 cam_r, float4 cam_u, uint X, uint Y, uint WS, uint HS,
                            float2 at)
{
    return rf_camera_dir_of(cam_f, cam_r, cam_u, (float)X, (float)Y, WS, HS, at.x, at.y);
}

/* The key of subpixel (X, Y) at supersampling k. */
inline uint rf_subpixel_key(uint seed, uint frame, uint X, uint Y, uint k)
{
    return rf_pixel_key(seed, frame, X / k, Y / k, (Y % k) * k + (X % k));
}

/* gamma(n) = n eps / (1 - n eps), eps = 2^-24: pbrt-v4's rounding-error factor. */
#define RF_GAMMA(n) (((float)(n) * 0x1.0p-24f) / (1.0f - (float)(n) * 0x1.0p-24f))

/* AO ray origin for hit point p = u v0 + v v1 + w v2 with unit normal n facing
 * the ray. Two steps, neither with a scene-dependent epsilon:
 * 1. push p along n past its rounding-error box, gamma(k) * (|u v0| + |v v1| +
 *    |w v2|) per axis (pbrt-v4, "Bounding intersection point error"). The bound
 *    scales with the vertices, so a huge triangle far from the hit point is
 *    covered. pbrt uses k = 7 and also rejects hits with t inside the t error
 *    bound; we skip that check in the AO loop (it costs every triangle test), so
 *    k must also cover the watertight test's own t rounding, ~ eps |v - o|:
 *    k = 16 still self-hits on a 2e6-wide plane, 32 and 64 never did in 3.7e7
 *    rays (tests/kernels/test_render.py); we take 64 (offset 3.8e-6 |v|);
 * 2. step a further 256*|n| ulps per coordinate away from the surface
 *    (Waechter & Binder, Ray Tracing Gems ch. 6). Where a coordinate is below
 *    2^-20 of the largest error magnitude its ulps are too small to count (zero,
 *    or denormal): there the step is 256 ulps of that threshold instead. W&B use a
 *    fixed 2^-16 below |p| = 1/32, which is scale-dependent: in a wedge 1e-2 across
 *    (its centred frame all below 1/32) it lifted the origin 1.5e-5, 15 times its
 *    distance from the crease, and light leaked into the 30, 5 and 1 degree creases
 *    (AO 0.93 for 0.067 at 30; bench/extremes/contact.py, "crease 30 deg at scale 1e-6").
 * Single-level p_abs also carries gamma(8) of the triangle's extent (RF_EXTENT_SHARE
 * in intersect.cl). The trade against leaking is measured in bench/extremes/contact.py
 * ("the offset x m"): self-hits on open planes appear at m = 1/4 (451 of 1.5e7 AO rays)
 * and none from m = 1/2; light leaks under a plate leaning at 5 degrees within a distance
 * of the contact that grows as m (3.2e-5 of a 2-long plate at m = 1).
 * 3. step back along the primary ray (unit d) by gamma(64) of p's largest coordinate.
 *    A hit exactly on a concave crease lies on both faces' planes; step 1 lifts it off
 *    its own face only, and along a 90-degree crease n is parallel to the other plane,
 *    so the origin stayed on it and AO rays towards that face left at t = 0 (a cube seen
 *    from inside leaked 3,364 of 9,216 AO rays from hits on its edges, 1,216 of 2,048 from
 *    its corners; bench/extremes/edges.py). The primary ray came from the viewer's side
 *    of every plane through p, through space it found empty, so stepping back along it
 *    moves the origin off both planes towards free space. The step scales with p itself,
 *    not with p_abs: p_abs carries gamma(8) of the triangle's extent, and on the analytic
 *    ceiling (a 2000-wide floor under a plane at h = R/2) that step biased AO by 0.0045
 *    (10 standard errors). */
/* Written once over a lane type (rf_offset_ray, and rf_offset_ray16 for the packet
 * kernel's shading in lanes), component by component, as RF_DEFINE_SURFACE. */
#define RF_INT_SCALE 256.0f
#define RF_OFFSET_AXIS(F, AS_I, AS_F, TO_I, p, n, near)                                                      \
    (fabs(p) < (near) ? (p) + (RF_INT_SCALE * 0x1.0p-23f * (near)) * (n)                                     \
                      : AS_F(AS_I(p) + ((p) < 0.0f ? -TO_I(RF_INT_SCALE * (n)) : TO_I(RF_INT_SCALE * (n)))))
#define RF_DEFINE_OFFSET_RAY(NAME, F, V, MAKE, AS_I, AS_F, TO_I)                                             \
    RF_INLINE V NAME(V p, V p_abs, V n, V d)                                                                 \
    {                                                                                                        \
        F dist = fabs(n.x) * (RF_GAMMA(64) * p_abs.x) + fabs(n.y) * (RF_GAMMA(64) * p_abs.y) +               \
                 fabs(n.z) * (RF_GAMMA(64) * p_abs.z);                                                       \
        F back = RF_GAMMA(64) * fmax(fmax(fabs(p.x), fabs(p.y)), fabs(p.z));                                 \
        F x = p.x + dist * n.x - back * d.x, y = p.y + dist * n.y - back * d.y, z = p.z + dist * n.z - back * d.z; \
        F near = 0x1.0p-20f * fmax(fmax(p_abs.x, p_abs.y), p_abs.z);                                         \
        return MAKE(RF_OFFSET_AXIS(F, AS_I, AS_F, TO_I, x, n.x, near), RF_OFFSET_AXIS(F, AS_I, AS_F, TO_I, y, n.y, near), \
                    RF_OFFSET_AXIS(F, AS_I, AS_F, TO_I, z, n.z, near));                                      \
    }
RF_DEFINE_OFFSET_RAY(rf_offset_ray, float, float3, RF_MAKE_FLOAT3, as_int, as_float, convert_int)
#if RF_PACKETS
RF_DEFINE_OFFSET_RAY(rf_offset_ray16, float16, rf_vec16, RF_MAKE_VEC16, as_int16, as_float16, convert_int16)
#endif

inline float rf_ao_tmax(float radius)
{
#if RF_RADIUS_FINITE
    return radius;
#else
    return INFINITY;
#endif
}

/* World direction of local sample (x, y, z) in the frame (b1, b2, n). */
inline float3 rf_to_world(float4 s, float3 b1, float3 b2, float3 n)
{
    return s.x * b1 + s.y * b2 + s.z * n;
}

/* Compensated (Kahan) summation: *sum + *comp holds the float32 running sum together
 * with the low-order bits each addition dropped (comp is their negative), so a sum of
 * n positive terms is off by about 2 ulps instead of growing like sqrt(n) ulps. Plain
 * float32 `acc +=` over 4096 ring or uniform weights drifted by 5e-6 from the float64
 * sum (bench/extremes/accumulation.py). Needs IEEE evaluation (no fast-math reassociation):
 * the programs are built with -cl-std=CL1.2 only. */
inline void rf_kahan_add(float* sum, float* comp, float x)
{
    float y = x - *comp;
    float t = *sum + y;
    *comp = (t - *sum) - y;
    *sum = t;
}

/* The AO estimator's running sums: Kahan-compensated weights, counts in an integer
 * (exact), so the estimate is within a few float32 roundings of its float64 value at
 * any sample count. */
typedef struct {
    float acc, comp;
    uint unoccluded;
} rf_ao_sum;

RF_INLINE void rf_ao_add(rf_ao_sum* a, float weight, int occluded)
{
#if RF_SAMPLER == RF_SAMPLER_RING || RF_SAMPLER == RF_SAMPLER_RING_JITTERED
    if (occluded)
        rf_kahan_add(&a->acc, &a->comp, weight);
#elif RF_SAMPLER == RF_SAMPLER_UNIFORM
    if (!occluded)
        rf_kahan_add(&a->acc, &a->comp, weight);
#else
    a->unoccluded += occluded ? 0u : 1u;
#endif
}

RF_INLINE float rf_ao_value(const rf_ao_sum* a, uint n_samples)
{
#if RF_SAMPLER == RF_SAMPLER_RING || RF_SAMPLER == RF_SAMPLER_RING_JITTERED
    return fmax(0.0f, (1.0f - a->acc) + a->comp);  /* 1 - (acc - comp) */
#elif RF_SAMPLER == RF_SAMPLER_UNIFORM
    return a->acc - a->comp;
#else
    return (float)a->unoccluded / (float)n_samples;
#endif
}

/* Ambient occlusion at p (offset origin o) with normal n: the sampler's estimator over
 * samples first .. first + n_samples (first > 0 only for extensible samplers). */
inline float rf_ambient_occlusion(RF_SCENE_PARAMS, float3 o, float3 n, uint key, uint first, uint n_samples,
                                  __global const float* cells, float radius)
{
    float3 b1, b2;
    rf_tangent_frame(n, &b1, &b2);
    float tmax = rf_ao_tmax(radius);
    rf_ao_sum sum = {0.0f, 0.0f, 0u};
    for (uint i = 0u; i < n_samples; ++i) {
        float4 s = rf_sample(first + i, n_samples, key, cells);
        rf_ray ray = rf_make_ray(o, rf_to_world(s, b1, b2, n));
        rf_ao_add(&sum, s.w, rf_scene_any(RF_SCENE_ARGS, &ray, tmax));
    }
    return rf_ao_value(&sum, n_samples);
}

/* AOV passes (rayfarm/passes.py, defines from features.py): with RF_AOV_FLOATS > 0 the
 * render kernels take `aov`, RF_AOV_FLOATS floats per subpixel (index j * ws + i), and
 * `aov_origin`, the world position of the kernel frame's origin (float64 on the host,
 * rounded once), which turns kernel-frame hit points into world positions. Each pass
 * sits at its RF_AOV_<NAME> offset; a pass at -1 was not requested and has no code. */
#if RF_AOV_FLOATS > 0
#define RF_AOV_KERNEL_PARAMS , __global float* aov, const float4 aov_origin
#define RF_AOV_PARAMS , __global float* aov, float4 aov_origin, uint aov_idx, int aov_write
#define RF_AOV_TO(idx, write) , aov, aov_origin, (idx), (write)
#define RF_AOV_FORWARD , aov, aov_origin /* a kernel's AOV arguments, passed on */
#else
#define RF_AOV_KERNEL_PARAMS
#define RF_AOV_PARAMS
#define RF_AOV_TO(idx, write)
#define RF_AOV_FORWARD
#endif

/* Every requested pass's value for a subpixel whose primary ray missed. */
inline void rf_store_miss_aovs(__global float* o)
{
#if RF_AOV_AO >= 0
    o[RF_AOV_AO] = RF_AOV_AO_MISS;
#endif
#if RF_AOV_ALBEDO >= 0
    vstore3((float3)(RF_AOV_ALBEDO_MISS), 0, o + RF_AOV_ALBEDO);
#endif
#if RF_AOV_DEPTH >= 0
    o[RF_AOV_DEPTH] = RF_AOV_DEPTH_MISS;
#endif
#if RF_AOV_NORMAL >= 0
    vstore3((float3)(RF_AOV_NORMAL_MISS), 0, o + RF_AOV_NORMAL);
#endif
#if RF_AOV_POSITION >= 0
    vstore3((float3)(RF_AOV_POSITION_MISS), 0, o + RF_AOV_POSITION);
#endif
#if RF_AOV_INSTANCE >= 0
    o[RF_AOV_INSTANCE] = RF_AOV_INSTANCE_MISS;
#endif
}

/* The requested surface passes of a primary hit at kernel-frame point p (from the
 * barycentrics, not o + t d: the traversal's t is a culling key, docs/camera.md) with
 * unit normal n facing the camera. Depth is camera-space z, the distance along the
 * forward axis f. AO is stored by the caller once it is known. */
inline void rf_store_hit_aovs(RF_SCENE_PARAMS, __global float* o, float4 cam_o, float4 cam_f, float4 aov_origin,
                              float3 p, float3 n, float3 albedo, uint slot)
{
#if RF_AOV_ALBEDO >= 0
    vstore3(albedo, 0, o + RF_AOV_ALBEDO);
#endif
#if RF_AOV_DEPTH >= 0
    o[RF_AOV_DEPTH] = dot(p - cam_o.xyz, cam_f.xyz);
#endif
#if RF_AOV_NORMAL >= 0
    vstore3(n, 0, o + RF_AOV_NORMAL);
#endif
#if RF_AOV_POSITION >= 0
    vstore3(p + aov_origin.xyz, 0, o + RF_AOV_POSITION);
#endif
#if RF_AOV_INSTANCE >= 0
#if RF_TWO_LEVEL
    o[RF_AOV_INSTANCE] = (float)rf_instance_mesh(inst, slot).w;
#else
    o[RF_AOV_INSTANCE] = 0.0f;  /* the one mesh */
#endif
#endif
}

/* The primary ray of subpixel (X, Y) through the point `point_key` picks in it. */
inline rf_ray rf_primary_ray(float4 cam_o, float4 cam_f, float4 cam_r, float4 cam_u, uint X, uint Y, uint WS,
                             uint HS, uint point_key)
{
    return rf_make_ray(cam_o.xyz, rf_camera_dir(cam_f, cam_r, cam_u, X, Y, WS, HS, rf_subpixel_offset(point_key)));
}

/* What a primary ray's closest hit (leaf, slot; leaf RF_NO_HIT on a miss) gives: the
 * AO ray origin (w = 1) and the unit normal facing the ray, and the albedo; on a miss
 * origin.w = 0 and the colour is the background. Returns whether it hit. With AOV
 * passes and aov_write, the subpixel's surface passes go to aov[aov_idx]. */
inline int rf_primary_shade(RF_SCENE_PARAMS, RF_SURFACE_PARAMS, float4 cam_o, float4 cam_f, const rf_ray* ray,
                            uint leaf, uint slot, float grey, float4 background, float4* origin, float4* normal,
                            float4* colour RF_AOV_PARAMS)
{
    if (leaf == RF_NO_HIT) {
        *origin = (float4)(0.0f);
        *normal = (float4)(0.0f, 0.0f, 1.0f, 0.0f);
        *colour = (float4)(background.xyz, 0.0f);
#if RF_AOV_FLOATS > 0
        if (aov_write)
            rf_store_miss_aovs(aov + aov_idx * RF_AOV_FLOATS);
#endif
        return 0;
    }
    float3 p, p_abs, n;
    rf_scene_surface(RF_SCENE_ARGS, slot, leaf, ray, &p, &p_abs, &n);
    *origin = (float4)(rf_offset_ray(p, p_abs, n, ray->d), 1.0f);
    *normal = (float4)(n, 0.0f);
    *colour = (float4)(rf_surface_albedo(RF_SCENE_ARGS, RF_SURFACE_ARGS, slot, leaf, ray, grey), 1.0f);
#if RF_AOV_FLOATS > 0
    if (aov_write)
        rf_store_hit_aovs(RF_SCENE_ARGS, aov + aov_idx * RF_AOV_FLOATS, cam_o, cam_f, aov_origin, p, n, colour->xyz,
                          slot);
#endif
    return 1;
}

/* The primary hit of subpixel (X, Y) through the point `point_key` picks in it
 * (rf_primary_ray, its closest hit, rf_primary_shade). */
inline int rf_primary_hit(RF_SCENE_PARAMS, RF_SURFACE_PARAMS, float4 cam_o, float4 cam_f, float4 cam_r,
                          float4 cam_u, uint X, uint Y, uint WS, uint HS, uint point_key, float grey,
                          float4 background, float4* origin, float4* normal, float4* colour RF_AOV_PARAMS)
{
    rf_ray ray = rf_primary_ray(cam_o, cam_f, cam_r, cam_u, X, Y, WS, HS, point_key);
    float best_t = INFINITY;
    uint slot;
    uint leaf = rf_scene_closest(RF_SCENE_ARGS, &ray, &best_t, &slot);
    return rf_primary_shade(RF_SCENE_ARGS, RF_SURFACE_ARGS, cam_o, cam_f, &ray, leaf, slot, grey, background, origin,
                            normal, colour RF_AOV_TO(aov_idx, aov_write));
}

/* The point key of pass `first` (its first AO sample): pass 0 uses the subpixel's key,
 * so a fixed-count render and an error target's first pass see the same point; a later
 * pass jitters anew (with RF_PIXEL_JITTER), so the estimate converges to the pixel-area
 * average. */
inline uint rf_point_key(uint key, uint first)
{
    return first == 0u ? key : rf_mix(key ^ first);
}

/* Subpixel idx's beauty and hit flag (and its ao pass): colour x AO with alpha 1 on a
 * hit, the background colour with background.w on a miss. */
RF_INLINE void rf_store_subpixel(uint idx, int hit_ok, float4 colour, float ao, float4 background,
                                 __global float4* out, __global uchar* hit RF_AOV_KERNEL_PARAMS)
{
    if (!hit_ok) {
        out[idx] = (float4)(colour.xyz, background.w);
        hit[idx] = 0;
        return;
    }
    out[idx] = (float4)(colour.xyz * ao, 1.0f);
    hit[idx] = 1;
#if RF_AOV_AO >= 0
    aov[idx * RF_AOV_FLOATS + RF_AOV_AO] = ao;
#endif
}

/* The AO and the writes of subpixel idx once its primary hit is shaded (`hit_ok`). */
RF_INLINE void rf_finish_subpixel(RF_SCENE_PARAMS, __global const float* cells, uint n_samples, float radius,
                                  uint key, uint idx, int hit_ok, float4 origin, float4 normal, float4 colour,
                                  float4 background, __global float4* out, __global uchar* hit RF_AOV_KERNEL_PARAMS)
{
    float ao = hit_ok ? rf_ambient_occlusion(RF_SCENE_ARGS, origin.xyz, normal.xyz, key, 0u, n_samples, cells, radius)
                      : 0.0f;
    rf_store_subpixel(idx, hit_ok, colour, ao, background, out, hit RF_AOV_FORWARD);
}

/* render_tile's parameters, one list for its two forms (packets or not). */
#define RF_RENDER_TILE_PARAMS                                                                                       \
    RF_SCENE_PARAMS, RF_SURFACE_PARAMS, __global const float *cells, const uint n_samples, const float4 cam_o,     \
        const float4 cam_f, const float4 cam_r, const float4 cam_u, const uint x0s, const uint y0s, const uint ws, \
        const uint hs, const uint WS, const uint HS, const uint k, const uint seed, const uint frame,              \
        const float radius, const float grey, const float4 background, __global float4 *out,                      \
        __global uchar *hit RF_AOV_KERNEL_PARAMS

#if RF_PACKETS
/* The tile index (j * ws + i) of lane l of the 4 x 4 block at (i0, j0). */
RF_INLINE uint rf_block_subpixel(uint i0, uint j0, uint ws, uint l)
{
    return (j0 + (l >> 2u)) * ws + i0 + (l & 3u);
}

/* A packet's primary hits shaded in lanes, x of every lane first: the hit point p, the AO
 * origin, the unit normal facing the ray and its tangent frame (b1, b2). */
typedef struct {
    float p[3 * RF_PACKET], origin[3 * RF_PACKET], n[3 * RF_PACKET], b1[3 * RF_PACKET], b2[3 * RF_PACKET];
} rf_hit_lanes;

RF_INLINE rf_vec16 rf_vec16_load(const float* x) { return (rf_vec16){vload16(0, x), vload16(1, x), vload16(2, x)}; }

RF_INLINE void rf_vec16_store(rf_vec16 v, float* x)
{
    vstore16(v.x, 0, x);
    vstore16(v.y, 1, x);
    vstore16(v.z, 2, x);
}

/* rf_primary_shade's geometry for the hit lanes `hits` of a packet (leaf[l] the closest
 * hit of rays[l]) at once: rf_hit_uvw's barycentrics (rf_triangle's arithmetic on each
 * lane's own triangle and watertight permutation), then rf_surface_point,
 * rf_facing_normal, rf_offset_ray and rf_tangent_frame in their 16-lane forms. Lanes
 * outside `hits` compute a hit lane's values and are not read. Scalar, this was a
 * quarter of a one-sample Cornell box frame. */
RF_INLINE void rf_shade_lanes(__global const float4* tris, const rf_packet_lanes* rays, const uint* leaf, uint hits,
                              rf_hit_lanes* out)
{
    uint any = 31u - clz(hits & (0u - hits));
    float v[9 * RF_PACKET];
    for (uint l = 0u; l < RF_PACKET; ++l) {
        __global const float4* t = tris + 3u * leaf[(hits & (1u << l)) ? l : any];
        for (uint c = 0u; c < 3u; ++c) {
            float4 corner = t[c];
            v[(3u * c) * RF_PACKET + l] = corner.x;
            v[(3u * c + 1u) * RF_PACKET + l] = corner.y;
            v[(3u * c + 2u) * RF_PACKET + l] = corner.z;
        }
    }
    rf_vec16 a = rf_vec16_load(v), b = rf_vec16_load(v + 3 * RF_PACKET), c = rf_vec16_load(v + 6 * RF_PACKET);
    rf_vec16 d = rf_vec16_load(rays->d);
    rf_any_packet_rays r = rf_any_packet_of(vload16(0, rays->o), vload16(1, rays->o), vload16(2, rays->o), d.x, d.y,
                                            d.z, (float16)(INFINITY));
    /* rf_triangle: sheared corners relative to the origin, edge functions, t */
    float16 Az = rf_ppick(a.x, a.y, a.z, r.kz0, r.kz1) - r.okz;
    float16 Bz = rf_ppick(b.x, b.y, b.z, r.kz0, r.kz1) - r.okz;
    float16 Cz = rf_ppick(c.x, c.y, c.z, r.kz0, r.kz1) - r.okz;
    float16 Xa = (rf_ppick(a.x, a.y, a.z, r.kx0, r.kx1) - r.okx) - r.sx * Az;
    float16 Ya = (rf_ppick(a.x, a.y, a.z, r.ky0, r.ky1) - r.oky) - r.sy * Az;
    float16 Xb = (rf_ppick(b.x, b.y, b.z, r.kx0, r.kx1) - r.okx) - r.sx * Bz;
    float16 Yb = (rf_ppick(b.x, b.y, b.z, r.ky0, r.ky1) - r.oky) - r.sy * Bz;
    float16 Xc = (rf_ppick(c.x, c.y, c.z, r.kx0, r.kx1) - r.okx) - r.sx * Cz;
    float16 Yc = (rf_ppick(c.x, c.y, c.z, r.ky0, r.ky1) - r.oky) - r.sy * Cz;
    float16 t;
    int16 ok = rf_packet_sheared(Az, Bz, Cz, Xa, Ya, Xb, Yb, Xc, Yc, r.sz, r.tmax, &t);
    float16 U = Xc * Yb - Yc * Xb, V = Xa * Yc - Ya * Xc, W = Xb * Ya - Yb * Xa;
    float16 det = U + V + W;
    float16 third = (float16)(1.0f / 3.0f); /* rf_hit_uvw's value where rf_triangle misses */
    float16 u = ok ? U / det : third, vv = ok ? V / det : third, w = ok ? W / det : third;
    rf_vec16 p_abs;
    rf_vec16 p = rf_surface_point16(u, vv, w, a, b, c, &p_abs);
    rf_vec16 n = rf_facing_normal16(a, b, c, d);
    rf_vec16 b1, b2;
    rf_tangent_frame16(n, &b1, &b2);
    rf_vec16_store(p, out->p);
    rf_vec16_store(rf_offset_ray16(p, p_abs, n, d), out->origin);
    rf_vec16_store(n, out->n);
    rf_vec16_store(b1, out->b1);
    rf_vec16_store(b2, out->b2);
}

RF_INLINE float3 rf_lane3(const float* x, uint l) { return (float3)(x[l], x[RF_PACKET + l], x[2 * RF_PACKET + l]); }

/* rf_to_world in lanes: the samples (sx, sy, sz) in each lane's frame (b1, b2, n), each
 * axis stored as its x, y and z lanes in turn; the directions go to d the same way. */
RF_INLINE void rf_to_world_lanes(float16 sx, float16 sy, float16 sz, const float* b1, const float* b2, const float* n,
                                 float* d)
{
    for (uint a = 0u; a < 3u; ++a)
        vstore16(sx * vload16(a, b1) + sy * vload16(a, b2) + sz * vload16(a, n), a, d);
}

/* One 4 x 4 block of subpixels per work-item (global size ceil(ws / 4), ceil(hs / 4)):
 * the 16 primary rays as one packet (packets.cl), their shading, then the AO rays of the
 * block's hits 16 at a time. The same values as one subpixel per work-item, bit for
 * bit: every ray is the one rf_ambient_occlusion traces, its answer is exact, and each
 * sum adds its samples in the same order. The primary rays and the shading are made in
 * float16 lanes from the single-ray kernel's own macros (rf_camera_dir16,
 * rf_shade_lanes): made per subpixel, they were a third of a one-sample Cornell box
 * frame's CPU time and a fifth of Sibenik's (in lanes: -32 % and -18 %, 320x240 and
 * 320x180, k = 1, interleaved medians on a loaded AMD Zen 4, PoCL 3.1). */
__kernel void render_tile(RF_RENDER_TILE_PARAMS)
{
    uint i0 = get_global_id(0) * 4u, j0 = get_global_id(1) * 4u;
    if (i0 >= ws || j0 >= hs)
        return;
    /* the 16 primary rays in lanes (rf_primary_ray's arithmetic) */
    uint keys[RF_PACKET], xs[RF_PACKET], ys[RF_PACKET];
    uint live = 0u;
    for (uint l = 0u; l < RF_PACKET; ++l) {
        uint i = min(i0 + (l & 3u), ws - 1u), j = min(j0 + (l >> 2u), hs - 1u);
        if (i0 + (l & 3u) < ws && j0 + (l >> 2u) < hs)
            live |= 1u << l;
        xs[l] = x0s + i;
        ys[l] = y0s + j;
        keys[l] = rf_subpixel_key(seed, frame, xs[l], ys[l], k);
    }
#if RF_PIXEL_JITTER
    uint16 key16 = vload16(0, keys);
    float16 ax = rf_uniform16(key16, (uint16)(RF_JITTER_SAMPLE), 0u), ay = rf_uniform16(key16, (uint16)(RF_JITTER_SAMPLE), 1u);
#else
    float16 ax = (float16)(0.5f), ay = (float16)(0.5f);
#endif
    rf_packet_lanes rays;
    rf_vec16_store(rf_camera_dir16(cam_f, cam_r, cam_u, convert_float16(vload16(0, xs)), convert_float16(vload16(0, ys)),
                                   WS, HS, ax, ay), rays.d);
    rf_vec16_store((rf_vec16){(float16)(cam_o.x), (float16)(cam_o.y), (float16)(cam_o.z)}, rays.o);
    float best_t[RF_PACKET];
    uint best_leaf[RF_PACKET];
    rf_closest_packet(nodes, n_nodes, &rays, live, best_t, best_leaf);
    /* shade, the hits in lanes; the subpixels that hit are listed for their AO */
    uint hits = 0u;
    for (uint l = 0u; l < RF_PACKET; ++l)
        if ((live & (1u << l)) && best_leaf[l] != RF_NO_HIT)
            hits |= 1u << l;
    rf_hit_lanes shaded;
    if (hits)
        rf_shade_lanes(tris, &rays, best_leaf, hits, &shaded);
    uint hit_lane[RF_PACKET];
    float4 hit_colour[RF_PACKET];
    uint n_hit = 0u;
    for (uint l = 0u; l < RF_PACKET; ++l) {
        if (!(live & (1u << l)))
            continue;
        uint idx = rf_block_subpixel(i0, j0, ws, l);
        rf_ray ray = rf_lane_ray(&rays, l); /* read by textures only: dropped by the compiler elsewhere */
        if (!(hits & (1u << l))) {
            float4 origin, normal, colour;
            rf_primary_shade(RF_SCENE_ARGS, RF_SURFACE_ARGS, cam_o, cam_f, &ray, RF_NO_HIT, 0u, grey, background,
                             &origin, &normal, &colour RF_AOV_TO(idx, 1));
            rf_store_subpixel(idx, 0, colour, 0.0f, background, out, hit RF_AOV_FORWARD);
            continue;
        }
        float4 colour = (float4)(rf_surface_albedo(RF_SCENE_ARGS, RF_SURFACE_ARGS, 0u, best_leaf[l], &ray, grey), 1.0f);
#if RF_AOV_FLOATS > 0
        rf_store_hit_aovs(RF_SCENE_ARGS, aov + idx * RF_AOV_FLOATS, cam_o, cam_f, aov_origin, rf_lane3(shaded.p, l),
                          rf_lane3(shaded.n, l), colour.xyz, 0u);
#endif
        hit_lane[n_hit] = l;
        hit_colour[n_hit] = colour;
        ++n_hit;
    }
    if (n_samples == 1u && hits) {
        /* one AO ray per hit subpixel: lane l is subpixel l's ray, so its origin, frame
         * and key are the shading's lanes as they stand (the same rays as the pairs below,
         * without gathering them: -7 to -9 % CPU on a one-sample Cornell box frame) */
        rf_packet_lanes ao;
        for (uint a = 0u; a < 3u; ++a)
            vstore16(vload16(a, shaded.origin), a, ao.o);
        vstore16((float16)(rf_ao_tmax(radius)), 0, ao.tmax);
        float16 sx, sy, sz, sw;
        rf_sample16((uint16)(0u), 1u, vload16(0, keys), cells, &sx, &sy, &sz, &sw);
        rf_to_world_lanes(sx, sy, sz, shaded.b1, shaded.b2, shaded.n, ao.d);
        float weight[RF_PACKET];
        vstore16(sw, 0, weight);
        uint occluded = rf_any_packet(nodes, n_nodes, &ao, hits);
        for (uint h = 0u; h < n_hit; ++h) {
            uint l = hit_lane[h];
            rf_ao_sum sum = {0.0f, 0.0f, 0u};
            rf_ao_add(&sum, weight[l], (int)((occluded >> l) & 1u));
            rf_store_subpixel(rf_block_subpixel(i0, j0, ws, l), 1, hit_colour[h], rf_ao_value(&sum, 1u), background,
                              out, hit RF_AOV_FORWARD);
        }
        return;
    }
    /* AO: the (subpixel, sample) pairs in that order, 16 rays per packet; each subpixel's
     * sum sees its samples in order, as rf_ambient_occlusion adds them */
    float tmax = rf_ao_tmax(radius);
    rf_ao_sum sums[RF_PACKET];
    for (uint h = 0u; h < n_hit; ++h)
        sums[h] = (rf_ao_sum){0.0f, 0.0f, 0u};
    uint total = n_hit * n_samples;
    uint h = 0u, i = 0u; /* the pair of the next lane */
    for (uint c = 0u; c < total; c += RF_PACKET) {
        rf_packet_lanes lanes;
        uint sample[RF_PACKET], key[RF_PACKET], owner[RF_PACKET];
        float frame[9 * RF_PACKET]; /* each lane's b1, b2 and n, x of every lane first */
        uint in_packet = 0u;
        for (uint l = 0u; l < RF_PACKET; ++l) {
            /* lanes past the last pair repeat it, outside in_packet */
            sample[l] = i;
            uint lane = hit_lane[h];
            key[l] = keys[lane];
            owner[l] = h;
            const float* axes[3] = {shaded.b1, shaded.b2, shaded.n};
            for (uint a = 0u; a < 3u; ++a) {
                frame[(3u * a) * RF_PACKET + l] = axes[a][lane];
                frame[(3u * a + 1u) * RF_PACKET + l] = axes[a][RF_PACKET + lane];
                frame[(3u * a + 2u) * RF_PACKET + l] = axes[a][2 * RF_PACKET + lane];
            }
            rf_lanes_set_origin(&lanes, l, rf_lane3(shaded.origin, lane), tmax);
            if (c + l < total) {
                in_packet |= 1u << l;
                if (c + l + 1u < total && ++i == n_samples) {
                    i = 0u;
                    ++h;
                }
            }
        }
        float16 sx, sy, sz, sw;
        rf_sample16(vload16(0, sample), n_samples, vload16(0, key), cells, &sx, &sy, &sz, &sw);
        rf_to_world_lanes(sx, sy, sz, frame, frame + 3 * RF_PACKET, frame + 6 * RF_PACKET, lanes.d);
        float weight[RF_PACKET];
        vstore16(sw, 0, weight);
        uint occluded = rf_any_packet(nodes, n_nodes, &lanes, in_packet);
        for (uint l = 0u; l < RF_PACKET && c + l < total; ++l)
            rf_ao_add(&sums[owner[l]], weight[l], (int)((occluded >> l) & 1u));
    }
    for (uint h = 0u; h < n_hit; ++h) {
        rf_store_subpixel(rf_block_subpixel(i0, j0, ws, hit_lane[h]), 1, hit_colour[h], rf_ao_value(&sums[h], n_samples),
                          background, out, hit RF_AOV_FORWARD);
    }
}
#else
/* One subpixel per work-item. (x0s, y0s) is the tile origin and (ws, hs) its
 * size, both in subpixels; (WS, HS) is the whole frame in subpixels; k is the
 * supersampling factor. out is (hs, ws) float4: alpha 1 on a hit, background.w (the
 * background alpha) on a miss; hit is (hs, ws) bytes. */
__kernel void render_tile(RF_RENDER_TILE_PARAMS)
{
    uint i = get_global_id(0), j = get_global_id(1);
    if (i >= ws || j >= hs)
        return;
    uint X = x0s + i, Y = y0s + j;
    uint idx = j * ws + i;
    uint key = rf_subpixel_key(seed, frame, X, Y, k);
    float4 origin, normal, colour;
    int ok = rf_primary_hit(RF_SCENE_ARGS, RF_SURFACE_ARGS, cam_o, cam_f, cam_r, cam_u, X, Y, WS, HS, key, grey,
                            background, &origin, &normal, &colour RF_AOV_TO(idx, 1));
    rf_finish_subpixel(RF_SCENE_ARGS, cells, n_samples, radius, key, idx, ok, origin, normal, colour, background, out,
                       hit RF_AOV_FORWARD);
}
#endif

/* Error-target passes (rayfarm/kernels/adaptive.py), one work-item per entry of
 * `items`: the subpixels (j * ws + i in the tile) of the output pixels still active,
 * so a pass costs what its active pixels cost. primary_pass stores each listed
 * subpixel's primary hit (rf_primary_hit) in origins / normals / colours (indexed by
 * subpixel): once per tile, or every pass with RF_PIXEL_JITTER. ao_pass adds AO
 * samples first .. first + n_samples of each listed subpixel's sequence:
 * out[g] = (colour x AO, AO), or (background, 0) on a miss. With AOV passes,
 * primary_pass stores the surface passes of pass 0's primary hit (the point a
 * fixed-count render sees); the host adds the ao pass from the passes' AO. */
__kernel void primary_pass(RF_SCENE_PARAMS, RF_SURFACE_PARAMS,
                           const float4 cam_o, const float4 cam_f, const float4 cam_r, const float4 cam_u,
                           const uint x0s, const uint y0s, const uint ws,
                           const uint WS, const uint HS, const uint k, const uint seed, const uint frame,
                           const float grey, const float4 background, const uint first,
                           __global const uint* items, const uint n_items,
                           __global float4* origins, __global float4* normals,
                           __global float4* colours RF_AOV_KERNEL_PARAMS)
{
    uint g = get_global_id(0);
    if (g >= n_items)
        return;
    uint idx = items[g];
    uint X = x0s + idx % ws, Y = y0s + idx / ws;
    float4 origin, normal, colour;
    uint key = rf_subpixel_key(seed, frame, X, Y, k);
    rf_primary_hit(RF_SCENE_ARGS, RF_SURFACE_ARGS, cam_o, cam_f, cam_r, cam_u, X, Y, WS, HS, rf_point_key(key, first), grey,
                   background, &origin, &normal, &colour RF_AOV_TO(idx, first == 0u));
    origins[idx] = origin;
    normals[idx] = normal;
    colours[idx] = colour;
}

__kernel void ao_pass(RF_SCENE_PARAMS, __global const float* cells, const uint n_samples,
                      const uint x0s, const uint y0s, const uint ws, const uint k,
                      const uint seed, const uint frame, const float radius, const uint first,
                      const uint n_passes, __global const uint* items, const uint n_items,
                      __global const float4* origins, __global const float4* normals,
                      __global const float4* colours, __global float4* out)
{
    /* n_passes consecutive passes in one launch (a round: the active set only changes
     * between rounds, so this traces nothing a pass-by-pass loop would not);
     * out[g * n_passes + p] is pass p's value */
    uint g = get_global_id(0);
    if (g >= n_items)
        return;
    uint idx = items[g];
    float4 origin = origins[idx], colour = colours[idx];
    uint key = rf_subpixel_key(seed, frame, x0s + idx % ws, y0s + idx / ws, k);
    for (uint p = 0u; p < n_passes; ++p) {
        if (origin.w == 0.0f) {
            out[g * n_passes + p] = (float4)(colour.xyz, 0.0f);
            continue;
        }
        float ao = rf_ambient_occlusion(RF_SCENE_ARGS, origin.xyz, normals[idx].xyz, key, first + p * n_samples,
                                        n_samples, cells, radius);
        out[g * n_passes + p] = (float4)(colour.xyz * ao, ao);
    }
}

/* Closest hit of arbitrary rays: t (INFINITY on a miss), global leaf (RF_NO_HIT)
 * and instance slot (0 for a single-level scene). */
__kernel void closest_hit_rays(RF_SCENE_PARAMS, __global const float4* origins, __global const float4* dirs,
                               const uint n_rays, __global float* t_out, __global uint* leaf_out,
                               __global uint* slot_out)
{
    uint g = get_global_id(0);
    if (g >= n_rays)
        return;
    rf_ray ray = rf_make_ray(origins[g].xyz, dirs[g].xyz);
    float best_t = INFINITY;
    uint slot;
    leaf_out[g] = rf_scene_closest(RF_SCENE_ARGS, &ray, &best_t, &slot);
    slot_out[g] = slot;
    t_out[g] = best_t;
}

#if RF_PACKETS
/* closest_hit_rays by packets: rays 16 g .. 16 g + 15 as one packet per work-item
 * (the caller orders coherent rays together: a 4 x 4 pixel block, say). */
__kernel void closest_hit_packets(RF_SCENE_PARAMS, __global const float4* origins, __global const float4* dirs,
                                  const uint n_rays, __global float* t_out, __global uint* leaf_out,
                                  __global uint* slot_out)
{
    uint base = get_global_id(0) * RF_PACKET;
    if (base >= n_rays)
        return;
    rf_packet_lanes rays;
    uint live = 0u;
    for (uint l = 0u; l < RF_PACKET; ++l) {
        uint g = min(base + l, n_rays - 1u);
        rf_lanes_set(&rays, l, origins[g].xyz, dirs[g].xyz, INFINITY);
        if (base + l < n_rays)
            live |= 1u << l;
    }
    float best_t[RF_PACKET];
    uint best_leaf[RF_PACKET];
    rf_closest_packet(nodes, n_nodes, &rays, live, best_t, best_leaf);
    for (uint l = 0u; l < RF_PACKET; ++l) {
        if (live & (1u << l)) {
            t_out[base + l] = best_t[l];
            leaf_out[base + l] = best_leaf[l];
            slot_out[base + l] = 0u;
        }
    }
}
#endif

/* Any hit in (0, origins.w] by traversal A: 1 if occluded. */
__kernel void any_hit_rays(RF_SCENE_PARAMS, __global const float4* origins, __global const float4* dirs, const uint n_rays,
                           __global uchar* hit_out)
{
    uint g = get_global_id(0);
    if (g >= n_rays)
        return;
    rf_ray ray = rf_make_ray(origins[g].xyz, dirs[g].xyz);
    hit_out[g] = (uchar)rf_scene_any(RF_SCENE_ARGS, &ray, origins[g].w);
}

#if RF_PACKETS
/* any_hit_rays by packets: rays 16 g .. 16 g + 15 as one packet per work-item. */
__kernel void any_hit_packets(RF_SCENE_PARAMS, __global const float4* origins, __global const float4* dirs,
                              const uint n_rays, __global uchar* hit_out)
{
    uint base = get_global_id(0) * RF_PACKET;
    if (base >= n_rays)
        return;
    rf_packet_lanes lanes;
    uint live = 0u;
    for (uint l = 0u; l < RF_PACKET; ++l) {
        uint g = min(base + l, n_rays - 1u);
        rf_lanes_set(&lanes, l, origins[g].xyz, dirs[g].xyz, origins[g].w);
        if (base + l < n_rays)
            live |= 1u << l;
    }
    uint occluded = rf_any_packet(nodes, n_nodes, &lanes, live);
    for (uint l = 0u; l < RF_PACKET; ++l)
        if (live & (1u << l))
            hit_out[base + l] = (uchar)((occluded >> l) & 1u);
}
#endif

/* The rays render_tile traces for one tile: primary (origin, dir) per subpixel
 * and, for subpixels that hit, n_samples AO rays (origin with w = tmax, dir);
 * AO slots of missing subpixels get w = -1. */
__kernel void export_rays(RF_SCENE_PARAMS, __global const float* cells, const uint n_samples,
                          const float4 cam_o, const float4 cam_f, const float4 cam_r, const float4 cam_u,
                          const uint x0s, const uint y0s, const uint ws, const uint hs,
                          const uint WS, const uint HS, const uint k,
                          const uint seed, const uint frame, const float radius,
                          __global float4* prim_dir, __global float4* ao_orig, __global float4* ao_dir)
{
    uint i = get_global_id(0), j = get_global_id(1);
    if (i >= ws || j >= hs)
        return;
    uint X = x0s + i, Y = y0s + j;
    uint idx = j * ws + i;
    uint key = rf_subpixel_key(seed, frame, X, Y, k);
    rf_ray ray = rf_make_ray(cam_o.xyz, rf_camera_dir(cam_f, cam_r, cam_u, X, Y, WS, HS, rf_subpixel_offset(key)));
    prim_dir[idx] = (float4)(ray.d, 0.0f);
    float best_t = INFINITY;
    uint slot;
    uint leaf = rf_scene_closest(RF_SCENE_ARGS, &ray, &best_t, &slot);
    if (leaf == RF_NO_HIT) {
        for (uint s = 0u; s < n_samples; ++s) {
            ao_orig[idx * n_samples + s] = (float4)(0.0f, 0.0f, 0.0f, -1.0f);
            ao_dir[idx * n_samples + s] = (float4)(0.0f, 0.0f, 1.0f, 0.0f);
        }
        return;
    }
    float3 p, p_abs, n, b1, b2;
    rf_scene_surface(RF_SCENE_ARGS, slot, leaf, &ray, &p, &p_abs, &n);
    float3 o = rf_offset_ray(p, p_abs, n, ray.d);
    rf_tangent_frame(n, &b1, &b2);
    for (uint s = 0u; s < n_samples; ++s) {
        float4 smp = rf_sample(s, n_samples, key, cells);
        ao_orig[idx * n_samples + s] = (float4)(o, rf_ao_tmax(radius));
        ao_dir[idx * n_samples + s] = (float4)(rf_to_world(smp, b1, b2, n), 0.0f);
    }
}

/* Sampler output for normals[g] and pixel keys keys[g]: n_samples (dir, weight). */
__kernel void sample_dirs(__global const float4* normals, __global const uint* keys, const uint n_items,
                          __global const float* cells, const uint n_samples, __global float4* out)
{
    uint g = get_global_id(0);
    if (g >= n_items)
        return;
    float3 n = normals[g].xyz, b1, b2;
    rf_tangent_frame(n, &b1, &b2);
    for (uint s = 0u; s < n_samples; ++s) {
        float4 smp = rf_sample(s, n_samples, keys[g], cells);
        out[g * n_samples + s] = (float4)(rf_to_world(smp, b1, b2, n), smp.w);
    }
}

/* Pixel keys for (seed, frame, px, py, sub) rows: lets tests check the hash. */
__kernel void pixel_keys(__global const uint* rows, const uint n_rows, __global uint* out)
{
    uint g = get_global_id(0);
    if (g >= n_rows)
        return;
    __global const uint* r = rows + 5u * g;
    out[g] = rf_pixel_key(r[0], r[1], r[2], r[3], r[4]);
}
