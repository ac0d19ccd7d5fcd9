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

/* lowbias32 (C. Wellons): a full-avalanche 32-bit integer hash. */
inline uint rf_mix(uint x)
{
    x ^= x >> 16;
    x *= 0x7feb352du;
    x ^= x >> 15;
    x *= 0x846ca68bu;
    x ^= x >> 16;
    return x;
}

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
inline float rf_uniform(uint key, uint sample, uint dim)
{
    uint h = rf_mix(key ^ rf_mix(sample * 4u + dim + 0x632be5abu));
    return (float)(h >> 8) * 0x1.0p-24f;
}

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

/* Orthonormal basis around unit n, robust for every n (Duff et al., JCGT 2017). */
inline void rf_tangent_frame(float3 n, float3* b1, float3* b2)
{
    /* n.z + 0 turns -0 into +0: the frame depends on the normal's value, not on
     * the sign of a zero from the cross product */
    float sign = copysign(1.0f, n.z + 0.0f);
    float a = -1.0f / (sign + n.z);
    float b = n.x * n.y * a;
    *b1 = (float3)(1.0f + sign * n.x * n.x * a, sign * b, -sign * n.x);
    *b2 = (float3)(b, sign + n.y * n.y * a, -n.y);
}

/* (cos phi, sin phi) by one sincos: PoCL makes sin and cos two out-of-line calls, and
 * sincos one, with the same values (bit for bit on the renders here). With the floor-free
 * wrap in the fibonacci sampler, a 320x240 Cornell frame at k = 1 took 5.3 ms instead of
 * 6.5 at 1 fibonacci sample, 12.1 instead of 16.8 at 4, and 13.8 instead of 15.2 at 4
 * cosine samples (interleaved, median of 13, two runs). */
inline float2 rf_cos_sin(float phi)
{
    float c, s = sincos(phi, &c);
    return (float2)(c, s);
}

/* Local direction from the unit square by the cosine-weighted disk map. */
inline float3 rf_cosine_map(float u1, float u2)
{
    float r = sqrt(u1);
    float2 cs = rf_cos_sin(RF_TWO_PI * u2);
    return (float3)(r * cs.x, r * cs.y, sqrt(fmax(0.0f, 1.0f - u1)));
}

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
    /* a rank-1 (Fibonacci) lattice on the square, randomly shifted per pixel
     * (Cranley-Patterson), mapped to the cosine hemisphere */
    float shift1 = rf_uniform(key, 0xffffffffu, 0u);
    float shift2 = rf_uniform(key, 0xffffffffu, 1u);
    float u1 = ((float)i + 0.5f) / (float)n + shift1;
    float u2 = (float)i * RF_GOLDEN_FRAC + shift2;
    /* u - floor(u) without the floor builtin (an out-of-line call in PoCL; see
     * rf_cos_sin): u1 and u2 are >= 0 and below 2^24 (i < n <= MAX_SAMPLES), where
     * truncation toward zero is floor, exactly */
    u1 -= (float)(uint)u1;
    u2 -= (float)(uint)u2;
    return (float4)(rf_cosine_map(u1, u2), 1.0f / (float)n);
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
