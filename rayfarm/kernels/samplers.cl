/* samplers.cl: the counter-based RNG, the tangent frame, and the AO samplers.
 *
 * The float64 numpy reference of every function here is rayfarm/kernels/samplers.py;
 * the sampler ids (RF_SAMPLER_*) are defined there and passed in as #defines.
 *
 * Each sampler returns a direction in the local frame (z = normal) and a weight.
 * Estimators (see samplers.py for why):
 *   ring, ring-jittered: AO = 1 - sum of the weights of occluded directions
 *                        (the weights are cells' cosine measures, summing to 1);
 *   cosine, fibonacci:   AO = unoccluded count / N;
 *   uniform:             AO = sum over unoccluded directions of 2 cos(theta) / N.
 */

#define RF_TWO_PI 6.283185307179586f
/* fractional part of the golden ratio, for the spherical-Fibonacci azimuths */
#define RF_GOLDEN_FRAC 0.6180339887498949f

/* The hash, the uniform variates, cos/sin and the cosine and fibonacci samplers are
 * written once, as macros over the lane type, and defined for one sample (float, uint)
 * and for 16 (float16, uint16): the AO packets (render.cl) draw 16 samples in lanes and
 * must get the very values one sample at a time gives, bit for bit. Every operation in
 * them is exact or correctly rounded IEEE (integer ops, conversions of values below
 * 2^24, + - * /, sqrt) and FP_CONTRACT is off, so both widths compute the same numbers;
 * a vendor's vector sin/cos need not match its scalar one, hence rf_cos_sin's own
 * polynomial. */

/* lowbias32 (C. Wellons): a full-avalanche 32-bit integer hash. */
#define RF_DEFINE_MIX(NAME, U)  \
    RF_INLINE U NAME(U x)       \
    {                           \
        x ^= x >> 16;           \
        x *= 0x7feb352du;       \
        x ^= x >> 15;           \
        x *= 0x846ca68bu;       \
        x ^= x >> 16;           \
        return x;               \
    }
RF_DEFINE_MIX(rf_mix, uint)
#if RF_PACKETS /* 16-lane code only in packet programs: see device.MIN_PACKET_POCL */
RF_DEFINE_MIX(rf_mix16, uint16)
#endif

/* The key of one subpixel: a hash of (seed, frame, pixel x, y, subpixel). No
 * state is carried between pixels, so a value never depends on its tile. */
inline uint rf_pixel_key(uint seed, uint frame, uint px, uint py, uint sub)
{
    uint h = rf_mix(seed ^ 0x9e3779b9u);
    h = rf_mix(h ^ frame);
    h = rf_mix(h ^ px);
    h = rf_mix(h ^ py);
    h = rf_mix(h ^ sub);
    return h;
}

/* Uniform float in [0, 1) for (key, sample, dimension): top 24 bits of a hash. */
#define RF_DEFINE_UNIFORM(NAME, MIX, F, U, TO_F)                               \
    RF_INLINE F NAME(U key, U sample, uint dim)                                 \
    {                                                                           \
        U h = MIX(key ^ MIX(sample * 4u + dim + 0x632be5abu));                  \
        return TO_F(h >> 8) * 0x1.0p-24f;                                       \
    }
RF_DEFINE_UNIFORM(rf_uniform, rf_mix, float, uint, (float))
#if RF_PACKETS /* 16-lane code only in packet programs: see device.MIN_PACKET_POCL */
RF_DEFINE_UNIFORM(rf_uniform16, rf_mix16, float16, uint16, convert_float16)
#endif

/* 32-bit reversal (OpenCL C has no builtin). */
inline uint rf_reverse_bits(uint x)
{
    x = ((x >> 1u) & 0x55555555u) | ((x & 0x55555555u) << 1u);
    x = ((x >> 2u) & 0x33333333u) | ((x & 0x33333333u) << 2u);
    x = ((x >> 4u) & 0x0f0f0f0fu) | ((x & 0x0f0f0f0fu) << 4u);
    x = ((x >> 8u) & 0x00ff00ffu) | ((x & 0x00ff00ffu) << 8u);
    return (x >> 16u) | (x << 16u);
}

/* Owen scrambling by hashing (Burley, "Practical Hash-based Owen Scrambling",
 * JCGT 2020): a Laine-Karras permutation of the reversed bits. */
inline uint rf_owen_scramble(uint x, uint seed)
{
    x = rf_reverse_bits(x);
    x += seed;
    x ^= x * 0x6c50b47cu;
    x ^= x * 0xb82f1e52u;
    x ^= x * 0xc7afe638u;
    x ^= x * 0x8d22f6e6u;
    return rf_reverse_bits(x);
}

/* Sobol's second dimension (the Pascal matrix): direction v_{j+1} = v_j ^ (v_j >> 1). */
inline uint rf_sobol1(uint i)
{
    uint v = 0x80000000u, x = 0u;
    for (; i != 0u; i >>= 1u, v ^= v >> 1u)
        if (i & 1u)
            x ^= v;
    return x;
}

/* Orthonormal basis around unit n, robust for every n (Duff et al., JCGT 2017); over a
 * lane type, as RF_DEFINE_SURFACE, for the packet kernel's frames in lanes. */
#define RF_DEFINE_TANGENT_FRAME(NAME, F, V, MAKE)                                             \
    RF_INLINE void NAME(V n, V* b1, V* b2)                                                    \
    {                                                                                         \
        /* n.z + 0 turns -0 into +0: the frame depends on the normal's value, not on        \
         * the sign of a zero from the cross product */                                     \
        F sign = copysign((F)(1.0f), n.z + 0.0f);                                             \
        F a = -1.0f / (sign + n.z);                                                           \
        F b = n.x * n.y * a;                                                                  \
        *b1 = MAKE(1.0f + sign * n.x * n.x * a, sign * b, -sign * n.x);                       \
        *b2 = MAKE(b, sign + n.y * n.y * a, -n.y);                                            \
    }
RF_DEFINE_TANGENT_FRAME(rf_tangent_frame, float, float3, RF_MAKE_FLOAT3)
#if RF_PACKETS
RF_DEFINE_TANGENT_FRAME(rf_tangent_frame16, float16, rf_vec16, RF_MAKE_VEC16)
#endif

/* (cos phi, sin phi) for 0 <= phi < 2^12, the samplers' azimuths: Cody-Waite reduction
 * by pi/2 in three parts, then Cephes' minimax polynomials on [-pi/4, pi/4] (about 1e-7
 * relative, as PoCL's sincos). Own arithmetic rather than the sincos builtin so that the
 * 16-lane form is bit-identical to the scalar one (see above), and inline rather than
 * PoCL's out-of-line call. */
#define RF_DEFINE_COS_SIN(NAME, F, I, TO_F, TO_I)                                                        \
    RF_INLINE void NAME(F phi, F* c, F* s)                                                              \
    {                                                                                                   \
        I q = TO_I(phi * 0.636619772367581343f + 0.5f);                                                 \
        F n = TO_F(q);                                                                                  \
        F r = ((phi - n * 1.5703125f) - n * 4.837512969970703125e-4f) - n * 7.54978995489188216e-8f;    \
        F z = r * r;                                                                                    \
        F ps = ((-1.9515295891e-4f * z + 8.3321608736e-3f) * z - 1.6666654611e-1f) * z * r + r;         \
        F pc = ((2.443315711809948e-5f * z - 1.388731625493765e-3f) * z + 4.166664568298827e-2f) * z * z \
               - 0.5f * z + 1.0f;                                                                       \
        /* quadrant q: (sin, cos) = (S, C), (C, -S), (-S, -C), (-C, S) */                               \
        F sv = ((q & 1) != 0) ? pc : ps, cv = ((q & 1) != 0) ? ps : pc;                                 \
        *s = ((q & 2) != 0) ? -sv : sv;                                                                 \
        *c = (((q + 1) & 2) != 0) ? -cv : cv;                                                           \
    }
RF_DEFINE_COS_SIN(rf_cos_sin_of, float, int, (float), (int))
#if RF_PACKETS /* 16-lane code only in packet programs: see device.MIN_PACKET_POCL */
RF_DEFINE_COS_SIN(rf_cos_sin16, float16, int16, convert_float16, convert_int16)
#endif

inline float2 rf_cos_sin(float phi)
{
    float c, s;
    rf_cos_sin_of(phi, &c, &s);
    return (float2)(c, s);
}

/* Local direction from the unit square by the cosine-weighted disk map. */
#define RF_DEFINE_COSINE_MAP(NAME, COS_SIN, F)                         \
    RF_INLINE void NAME(F u1, F u2, F* x, F* y, F* z)                  \
    {                                                                  \
        F r = sqrt(u1), c, s;                                          \
        COS_SIN(RF_TWO_PI * u2, &c, &s);                               \
        *x = r * c;                                                    \
        *y = r * s;                                                    \
        *z = sqrt(fmax((F)(0.0f), 1.0f - u1));                         \
    }
RF_DEFINE_COSINE_MAP(rf_cosine_map_of, rf_cos_sin_of, float)
#if RF_PACKETS /* 16-lane code only in packet programs: see device.MIN_PACKET_POCL */
RF_DEFINE_COSINE_MAP(rf_cosine_map16, rf_cos_sin16, float16)
#endif

inline float3 rf_cosine_map(float u1, float u2)
{
    float x, y, z;
    rf_cosine_map_of(u1, u2, &x, &y, &z);
    return (float3)(x, y, z);
}

/* The fibonacci sampler's point i of n for a key: a rank-1 (Fibonacci) lattice on the
 * square, randomly shifted per pixel (Cranley-Patterson), mapped to the cosine
 * hemisphere. u - floor(u) without the floor builtin (an out-of-line call in PoCL):
 * u1 and u2 are >= 0 and below 2^24 (i < n <= MAX_SAMPLES), where truncation toward
 * zero is floor, exactly. */
#define RF_DEFINE_FIBONACCI(NAME, UNIFORM, MAP, F, U, TO_F, TO_U)      \
    RF_INLINE void NAME(U i, uint n, U key, F* x, F* y, F* z)           \
    {                                                                   \
        F shift1 = UNIFORM(key, (U)(0xffffffffu), 0u);                  \
        F shift2 = UNIFORM(key, (U)(0xffffffffu), 1u);                  \
        F u1 = (TO_F(i) + 0.5f) / (float)n + shift1;                    \
        F u2 = TO_F(i) * RF_GOLDEN_FRAC + shift2;                       \
        u1 -= TO_F(TO_U(u1));                                           \
        u2 -= TO_F(TO_U(u2));                                           \
        MAP(u1, u2, x, y, z);                                           \
    }
RF_DEFINE_FIBONACCI(rf_fibonacci_of, rf_uniform, rf_cosine_map_of, float, uint, (float), (uint))
#if RF_PACKETS /* 16-lane code only in packet programs: see device.MIN_PACKET_POCL */
RF_DEFINE_FIBONACCI(rf_fibonacci16, rf_uniform16, rf_cosine_map16, float16, uint16, convert_float16, convert_uint16)
#endif

/* Sample i of n for the sampler picked at build time (RF_SAMPLER). `cells` holds
 * the ring layout, 8 floats per cell: z_lo, z_hi, phi_lo, dphi, weight, dir.xyz. */
inline float4 rf_sample(uint i, uint n, uint key, __global const float* cells)
{
#if RF_SAMPLER == RF_SAMPLER_RING
    __global const float* c = cells + 8u * i;
    return (float4)(c[5], c[6], c[7], c[4]);
#elif RF_SAMPLER == RF_SAMPLER_RING_JITTERED
    __global const float* c = cells + 8u * i;
    /* cosine-distributed within the cell: z^2 uniform on [z_lo^2, z_hi^2] */
    float z2lo = c[0] * c[0], z2hi = c[1] * c[1];
    float z = sqrt(z2lo + rf_uniform(key, i, 0u) * (z2hi - z2lo));
    float rotation = rf_uniform(key, 0xffffffffu, 0u);  /* one per pixel */
    float phi = c[2] + rf_uniform(key, i, 1u) * c[3] + RF_TWO_PI * rotation;
    float s = sqrt(fmax(0.0f, 1.0f - z * z));
    float2 cs = rf_cos_sin(phi);
    return (float4)(s * cs.x, s * cs.y, z, c[4]);
#elif RF_SAMPLER == RF_SAMPLER_COSINE
    return (float4)(rf_cosine_map(rf_uniform(key, i, 0u), rf_uniform(key, i, 1u)), 1.0f / (float)n);
#elif RF_SAMPLER == RF_SAMPLER_UNIFORM
    float z = 1.0f - rf_uniform(key, i, 0u);
    float s = sqrt(fmax(0.0f, 1.0f - z * z));
    float2 cs = rf_cos_sin(RF_TWO_PI * rf_uniform(key, i, 1u));
    return (float4)(s * cs.x, s * cs.y, z, 2.0f * z / (float)n);
#elif RF_SAMPLER == RF_SAMPLER_FIBONACCI
    float x, y, z;
    rf_fibonacci_of(i, n, key, &x, &y, &z);
    return (float4)(x, y, z, 1.0f / (float)n);
#elif RF_SAMPLER == RF_SAMPLER_SOBOL
    /* point i of a 2-D Sobol sequence, Owen-scrambled per key: any prefix is well
     * stratified, so a render to an error target can continue it pass by pass */
    uint a = rf_owen_scramble(rf_reverse_bits(i), rf_mix(key ^ RF_SOBOL_SALT0));
    uint b = rf_owen_scramble(rf_sobol1(i), rf_mix(key ^ RF_SOBOL_SALT1));
    return (float4)(rf_cosine_map((float)(a >> 8) * 0x1.0p-24f, (float)(b >> 8) * 0x1.0p-24f), 1.0f / (float)n);
#else
#error "unknown RF_SAMPLER"
#endif
}

#if RF_PACKETS
/* rf_sample for 16 (sample, key) lanes, n samples each: (x, y, z, weight) lanes, each lane
 * bit-identical to rf_sample. The cosine and fibonacci samplers run in lanes; the others
 * sample lane by lane. */
RF_INLINE void rf_sample16(uint16 i, uint n, uint16 key, __global const float* cells, float16* x, float16* y,
                           float16* z, float16* w)
{
#if RF_SAMPLER == RF_SAMPLER_COSINE
    rf_cosine_map16(rf_uniform16(key, i, 0u), rf_uniform16(key, i, 1u), x, y, z);
    *w = (float16)(1.0f / (float)n);
#elif RF_SAMPLER == RF_SAMPLER_FIBONACCI
    rf_fibonacci16(i, n, key, x, y, z);
    *w = (float16)(1.0f / (float)n);
#else
    float is[16], ks[16], xs[16], ys[16], zs[16], ws[16];
    vstore16(as_float16(i), 0, is);
    vstore16(as_float16(key), 0, ks);
    for (uint l = 0u; l < 16u; ++l) {
        float4 s = rf_sample(as_uint(is[l]), n, as_uint(ks[l]), cells);
        xs[l] = s.x; ys[l] = s.y; zs[l] = s.z; ws[l] = s.w;
    }
    *x = vload16(0, xs); *y = vload16(0, ys); *z = vload16(0, zs); *w = vload16(0, ws);
#endif
}
#endif /* RF_PACKETS */
