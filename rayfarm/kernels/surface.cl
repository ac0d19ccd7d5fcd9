/* surface.cl: the albedo of a primary hit, Kd x texture x vertex colour, from the
 * per-leaf surface buffers of rayfarm/kernels/surface.py (which also holds the float64
 * reference, reference_albedo, that tests compare this with).
 *
 * Buffers (only those the scene needs are compiled in and passed, features.py):
 *   albedo      float4 per global leaf: Kd (w unused);
 *   leaf_uv     RF_LEAF_UV_FLOAT4S float4 per leaf: (u0, v0, u1, v1), (u2, v2, texture, 0)
 *               with the texture index as the bits of an int (-1: untextured);
 *   texels      every texture's linear RGBA texels, row 0 at the image's top;
 *   tex_info    uint4 per texture: (first texel, width, height, 0);
 *   leaf_colour RF_LEAF_COLOUR_FLOAT4S float4 per leaf: each corner's linear colour.
 * UVs follow OBJ: v = 0 is the bottom of the image; texel (i, j) (row j from the top)
 * has its centre at ((i + 0.5) / w, 1 - (j + 0.5) / h); lookups are bilinear between
 * the four nearest centres with repeat wrap (docs/camera.md, "Texture coordinates").
 */

typedef char rf_check_leaf_uv[(RF_LEAF_UV_FLOAT4S == 2u) ? 1 : -1];
typedef char rf_check_leaf_colour[(RF_LEAF_COLOUR_FLOAT4S == 3u) ? 1 : -1];

#if RF_TEXTURES
#define RF_TEX_PARAMS , __global const float4* leaf_uv, __global const float4* texels, __global const uint4* tex_info
#define RF_TEX_ARGS , leaf_uv, texels, tex_info
#else
#define RF_TEX_PARAMS
#define RF_TEX_ARGS
#endif
#if RF_VERTEX_COLOURS
#define RF_VCOL_PARAMS , __global const float4* leaf_colour
#define RF_VCOL_ARGS , leaf_colour
#else
#define RF_VCOL_PARAMS
#define RF_VCOL_ARGS
#endif
/* What the render kernels take for surface colour, after RF_SCENE_PARAMS. */
/* albedo_step: 1 for a row per leaf, 0 for one row every leaf has (a one-material scene:
 * a kernel argument, not a define, so that both kinds of scene share one program) */
#define RF_SURFACE_PARAMS __global const float4* albedo, const uint albedo_step RF_TEX_PARAMS RF_VCOL_PARAMS
#define RF_SURFACE_ARGS albedo, albedo_step RF_TEX_ARGS RF_VCOL_ARGS

/* Barycentric weights of v0, v1, v2 at the ray's hit on `leaf` (object space for
 * instances: weights do not change under an affine map). */
inline float3 rf_scene_uvw(RF_SCENE_PARAMS, uint slot, uint leaf, const rf_ray* w)
{
#if RF_TWO_LEVEL
    rf_ray r = rf_object_ray(inst, slot, w);
    return rf_hit_uvw(tris, leaf, &r);
#else
    return rf_hit_uvw(tris, leaf, w);
#endif
}

#if RF_TEXTURES
/* Texel (x, y) of a texture, both wrapped into range (repeat). */
inline float3 rf_texel(__global const float4* texels, uint4 info, int x, int y)
{
    int w = (int)info.y, h = (int)info.z;
    x %= w;
    y %= h;
    x += x < 0 ? w : 0;
    y += y < 0 ? h : 0;
    return texels[info.x + (uint)y * info.y + (uint)x].xyz;
}

/* Bilinear, repeat-wrapped lookup of texture `info` at (u, v), v up. */
inline float3 rf_sample_texture(__global const float4* texels, uint4 info, float2 uv)
{
    float fx = uv.x * (float)info.y - 0.5f;
    float fy = (1.0f - uv.y) * (float)info.z - 0.5f;
    float x0 = floor(fx), y0 = floor(fy);
    float ax = fx - x0, ay = fy - y0;
    /* floor of a huge coordinate is past int's range: wrap in float first */
    x0 = x0 - (float)info.y * floor(x0 / (float)info.y);
    y0 = y0 - (float)info.z * floor(y0 / (float)info.z);
    int ix = (int)x0, iy = (int)y0;
    float3 top = mix(rf_texel(texels, info, ix, iy), rf_texel(texels, info, ix + 1, iy), ax);
    float3 bottom = mix(rf_texel(texels, info, ix, iy + 1), rf_texel(texels, info, ix + 1, iy + 1), ax);
    return mix(top, bottom, ay);
}
#endif

/* The albedo of a primary hit on `leaf`: one grey, or Kd times (where the scene has
 * them) the texture at the hit's UV and the interpolated vertex colour. */
inline float3 rf_surface_albedo(RF_SCENE_PARAMS, RF_SURFACE_PARAMS, uint slot, uint leaf, const rf_ray* ray,
                                float grey)
{
#if RF_GREY_ALBEDO
    return (float3)(grey);
#else
    float3 kd = albedo[leaf * albedo_step].xyz;
#if RF_TEXTURES || RF_VERTEX_COLOURS
    float3 b = rf_scene_uvw(RF_SCENE_ARGS, slot, leaf, ray);
#endif
#if RF_TEXTURES
    float4 uv01 = leaf_uv[RF_LEAF_UV_FLOAT4S * leaf], uv2t = leaf_uv[RF_LEAF_UV_FLOAT4S * leaf + 1u];
    int tex = as_int(uv2t.z);
    if (tex >= 0) {
        float2 uv = b.x * uv01.xy + b.y * uv01.zw + b.z * uv2t.xy;
        kd *= rf_sample_texture(texels, tex_info[tex], uv);
    }
#endif
#if RF_VERTEX_COLOURS
    __global const float4* c = leaf_colour + RF_LEAF_COLOUR_FLOAT4S * leaf;
    kd *= b.x * c[0].xyz + b.y * c[1].xyz + b.z * c[2].xyz;
#endif
    return kd;
#endif
}
