/* rayfarm's C library: the loader's per-triangle passes and a reader of plain OBJ files,
 * loaded by rayfarm/scene/native.py with ctypes, which says what each function is the fast
 * copy of. The passes compute the bits of their numpy references (mesh.py, ply.py); the
 * duplicate rounds keep every repeated hash, as mesh._thinned does, though not the same
 * subset of the others; the OBJ reader gives obj._read_reference's positions and corners
 * or nothing. The tests compare them. No function allocates or keeps a pointer past its
 * return.
 *
 * Built with -ffp-contract=off and without fast-math: the zero-area prefilter is a proof
 * about IEEE float32 roundings (rayfarm/scene/area_bound.py), which a fused multiply-add
 * or a reassociation would void. Corner indices are read with memcpy because a binary
 * PLY's are int32 13 bytes apart (unaligned). */

#include <math.h>
#include <stdint.h>
#include <string.h>

#define MIX_XY 0x9E3779B97F4A7C15ULL
#define MIX_Z 0xC2B2AE3D27D4EB4FULL
#define MIX_OUT 0x94D049BB133111EBULL

/* native.py's ABI_VERSION: raised with every change of a signature or of what a function
 * computes, so that a library left from an older build is not called. */
int rf_abi_version(void) { return 5; }

static const uint64_t ROUND_MIX[4] = {1ULL, 0x9E3779B97F4A7C15ULL, 0xC2B2AE3D27D4EB4FULL,
                                      0x165667B19E3779F9ULL};

/* One corner index: a signed integer of index_bytes (4 or 8) at p, host byte order. */
static inline int64_t read_index(const char *p, int index_bytes) {
    if (index_bytes == 4) {
        int32_t v;
        memcpy(&v, p, 4);
        return v;
    }
    int64_t v;
    memcpy(&v, p, 8);
    return v;
}

/* mesh._corner_hashes of one float32 corner (-0.0 hashed as 0.0). */
static inline uint64_t corner_hash(const float *xyz) {
    uint32_t bits[3];
    for (int k = 0; k < 3; k++) {
        float v = xyz[k] + 0.0f;  /* -0.0 + 0.0 is 0.0 */
        memcpy(&bits[k], &v, 4);
    }
    uint64_t h = ((uint64_t)bits[1] << 32) | bits[0];
    h *= MIX_XY;
    h ^= (uint64_t)bits[2] * MIX_Z;
    h ^= h >> 31;
    h *= MIX_OUT;
    h ^= h >> 29;
    return h;
}

/* The smallest and largest of the n x 3 corner indices at corners (row i, corner k at
 * corners + i * row_stride + k * col_stride); parts.index_rows' min and max (ply._index_range). */
void rf_index_range(const char *corners, int64_t n, int64_t row_stride, int64_t col_stride,
                    int index_bytes, int64_t *low, int64_t *high) {
    int64_t lo = INT64_MAX, hi = INT64_MIN;
    for (int64_t i = 0; i < n; i++) {
        const char *row = corners + i * row_stride;
        for (int k = 0; k < 3; k++) {
            int64_t v = read_index(row + k * col_stride, index_bytes);
            lo = v < lo ? v : lo;
            hi = v > hi ? v : hi;
        }
    }
    *low = lo;
    *high = hi;
}

/* mesh._position_hashes: corner_hash of each of the m float32 (m, 3) positions. */
void rf_position_hashes(const float *positions, int64_t m, uint64_t *out) {
    for (int64_t i = 0; i < m; i++)
        out[i] = corner_hash(positions + 3 * i);
}

/* The larger of a and b, as maxss computes it (b where either is NaN; none is here: the
 * corners are finite and bounded). */
static inline float larger(float a, float b) { return a > b ? a : b; }

/* area_bound.surely_kept of n triangles' float32 local corners f (n, 9), into maybe
 * (1: not proved kept), in its order of operations: each difference, product and sum
 * rounded to float32 once. Returns how many are maybe. Straight-line code over
 * contiguous corners, so that it runs apart from the gather's random reads. */
static int64_t not_proved_kept(const float *f, int64_t n, float alpha, float beta, float gamma,
                               uint8_t *maybe) {
    int64_t count = 0;
    for (int64_t i = 0; i < n; i++, f += 9) {
        float d0 = f[3] - f[0], d1 = f[4] - f[1], d2 = f[5] - f[2];  /* w1 - w0 */
        float e0 = f[6] - f[0], e1 = f[7] - f[1], e2 = f[8] - f[2];  /* w2 - w0 */
        float cx = fabsf(d1 * e2 - d2 * e1);  /* np.cross's components */
        float cy = fabsf(d2 * e0 - d0 * e2);
        float cz = fabsf(d0 * e1 - d1 * e0);
        float t = larger(larger(cx, cy), cz);
        float m = larger(larger(larger(fabsf(d0), fabsf(d1)), larger(fabsf(d2), fabsf(e0))),
                         larger(fabsf(e1), fabsf(e2)));
        float threshold = (m * alpha + beta) * m + gamma;  /* no contraction: -ffp-contract=off */
        uint8_t not_kept = !(t > threshold);
        maybe[i] = not_kept;
        count += not_kept;
    }
    return count;
}

/* Triangles a block of the pass gathers before it tests them: their corners (36 KB) are
 * still in the first-level cache when the bound reads them. */
#define PASS_BLOCK 1024

/* mesh._triangle_pass's gather, prefilter and hashes for n triangles: local_out (n, 9)
 * float32 = local_positions at each triangle's corners, hashes_out (n,) = the sum of its
 * corners' position_hashes, maybe_out (n,) = 1 where area_bound.surely_kept does not
 * prove the triangle kept (every triangle when use_bound is 0). Returns how many are
 * maybe, or -1 where a corner index is outside 0 .. n_positions - 1 (nothing is read
 * there; the reader has checked, so this is a guard, not a rule). */
int64_t rf_triangle_pass(const float *local_positions, int64_t n_positions,
                         const uint64_t *position_hashes, const char *corners, int64_t n,
                         int64_t row_stride, int64_t col_stride, int index_bytes, int use_bound,
                         float alpha, float beta, float gamma, float *local_out,
                         uint64_t *hashes_out, uint8_t *maybe_out) {
    int64_t maybe = 0;
    for (int64_t start = 0; start < n; start += PASS_BLOCK) {
        int64_t end = start + PASS_BLOCK < n ? start + PASS_BLOCK : n;
        for (int64_t i = start; i < end; i++) {
            const char *row = corners + i * row_stride;
            float *f = local_out + 9 * i;
            uint64_t h = 0;
            for (int k = 0; k < 3; k++) {
                int64_t v = read_index(row + k * col_stride, index_bytes);
                if (v < 0 || v >= n_positions)
                    return -1;
                memcpy(f + 3 * k, local_positions + 3 * v, 12);
                h += position_hashes[v];
            }
            hashes_out[i] = h;
        }
        if (use_bound) {
            maybe += not_proved_kept(local_out + 9 * start, end - start, alpha, beta, gamma,
                                     maybe_out + start);
        } else {
            memset(maybe_out + start, 1, (size_t)(end - start));
            maybe += end - start;
        }
    }
    return maybe;
}

static int bit_length(int64_t v) {
    int bits = 0;
    for (; v > 0; v >>= 1)
        bits++;
    return bits;
}

/* Rounds of mesh._crowded from round `round` on: the hashes of in (m) whose bucket holds
 * another of them, round after round, written to the front of out (out may be in, or
 * before it: each is written at or before where it was read). The bucket of h in round r
 * is the top `bits` of h * ROUND_MIX[r % 4], bits from how many are left plus
 * spare_bits (at most max_bits). A hash that repeats shares its bucket in every round, so
 * it is never dropped; the others thin out. table: 2 * 2^(max_bits - 6) words, the
 * "seen" and "seen twice" bitsets word by word (one cache line for both). Stops when at
 * most stop_below are left, or when a round keeps more than 7/8 (mostly repeated hashes:
 * a mesh stored twice). Returns how many are left, in their order. */
static int64_t thin(const uint64_t *in, uint64_t *out, int64_t m, int64_t stop_below, int round,
                    int spare_bits, int max_bits, uint64_t *table) {
    while (m > stop_below) {
        int bits = bit_length(m - 1) + spare_bits;
        bits = bits > max_bits ? max_bits : bits;
        bits = bits < 6 ? 6 : bits;
        memset(table, 0, ((size_t)1 << (bits - 6)) * 16);
        uint64_t mix = ROUND_MIX[round % 4];
        int shift = 64 - bits;
        for (int64_t i = 0; i < m; i++) {
            uint64_t b = (in[i] * mix) >> shift;
            uint64_t bit = 1ULL << (b & 63), w = 2 * (b >> 6);
            table[w + 1] |= table[w] & bit;
            table[w] |= bit;
        }
        int64_t kept = 0;
        for (int64_t i = 0; i < m; i++) {
            uint64_t h = in[i];
            uint64_t b = (h * mix) >> shift;
            out[kept] = h;
            kept += (int64_t)((table[2 * (b >> 6) + 1] >> (b & 63)) & 1);
        }
        in = out;
        round++;
        int64_t before = m;
        m = kept;
        if (m > before - before / 8)
            break;
    }
    if (in != out)
        memmove(out, in, (size_t)m * 8);
    return m;
}

/* mesh._shared_hashes' rounds (mesh._thinned): a subset of src (n, uint64) that holds
 * every value src has more than once, written to the front of dst (room for n). Where n
 * is large (native.py: PARTITION_HASHES, so that a partition's bitsets stay in the L2
 * cache) the hashes are first split by their top partition_bits (equal hashes share a
 * partition), and each partition is thinned apart (thin, from round 1, whose multiplier
 * mixes the bits the partition shares) to at most stop_below >> partition_bits.
 * counts: room for 2^partition_bits + 1; table: see thin, for max_bits. Returns how
 * many are left. */
int64_t rf_crowded_rounds(const uint64_t *src, uint64_t *dst, int64_t n, int64_t stop_below,
                          int spare_bits, int max_bits, uint64_t *table, int64_t *counts,
                          int partition_bits) {
    if (partition_bits == 0)
        return thin(src, dst, n, stop_below, 0, spare_bits, max_bits, table);
    int64_t parts = (int64_t)1 << partition_bits;
    int shift = 64 - partition_bits;
    memset(counts, 0, (size_t)(parts + 1) * 8);
    for (int64_t i = 0; i < n; i++)
        counts[(src[i] >> shift) + 1]++;
    for (int64_t p = 0; p < parts; p++)
        counts[p + 1] += counts[p];  /* counts[p]: where partition p starts */
    int64_t *next = counts;  /* advanced to each partition's end by the scatter */
    for (int64_t i = 0; i < n; i++)
        dst[next[src[i] >> shift]++] = src[i];
    int64_t kept = 0, start = 0, stop = stop_below >> partition_bits;
    for (int64_t p = 0; p < parts; p++) {
        int64_t end = next[p];  /* after the scatter: partition p's end, p + 1's start */
        kept += thin(dst + start, dst + kept, end - start, stop, 1, spare_bits, max_bits, table);
        start = end;
    }
    return kept;
}

/* ------------------------------------------------------------------ OBJ of two line kinds */

/* 10^p, exact in double for p <= 22 (5^22 < 2^53). */
static const double POW10[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,
                                 1e8,  1e9,  1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
                                 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};
#define EXACT_MANTISSA (1ULL << 53)
#define MAX_DIGITS 18 /* below 10^18 an unsigned 64-bit sum cannot wrap */

/* Lines of each of the two kinds rf_obj_plain reads: those starting "v" or "f" and a
 * space or tab (the parse decides whether they are in its layout). */
void rf_obj_count(const char *data, int64_t size, int64_t *n_v, int64_t *n_f) {
    int64_t v = 0, f = 0;
    const char *p = data, *end = data + size;
    while (p < end) {
        if (p + 1 < end && (p[1] == ' ' || p[1] == '\t')) {
            v += p[0] == 'v';
            f += p[0] == 'f';
        }
        const char *nl = memchr(p, '\n', (size_t)(end - p));
        p = nl ? nl + 1 : end;
    }
    *n_v = v;
    *n_f = f;
}

static inline int is_blank(char c) { return c == ' ' || c == '\t'; }

/* The first byte from p on that is not a space or a tab (line_end at most). */
static inline const char *skip_blanks(const char *p, const char *line_end) {
    while (p < line_end && is_blank(*p))
        p++;
    return p;
}

/* One decimal [+-]digits[.digits] (a digit on at least one side of the dot) from p, as
 * the nearest double: mantissa / 10^places, both exact, so one rounding, which is what
 * Python's float() of the token gives (correctly rounded, Clinger's fast path). Returns
 * the byte after it, or NULL where the token is not of that form or not exact so. */
static const char *read_decimal(const char *p, const char *line_end, double *out) {
    int negative = 0;
    if (p < line_end && (*p == '-' || *p == '+')) {
        negative = *p == '-';
        p++;
    }
    uint64_t m = 0;
    int digits = 0, significant = 0, places = 0, dot = 0;
    for (; p < line_end; p++) {
        char c = *p;
        if (c >= '0' && c <= '9') {
            digits++;
            if ((m != 0 || c != '0') && ++significant > MAX_DIGITS)
                return NULL; /* leading zeros do not count: m is still 0 */
            m = m * 10 + (uint64_t)(c - '0');
            places += dot;
        } else if (c == '.' && !dot) {
            dot = 1;
        } else {
            break;
        }
    }
    if (digits == 0 || m >= EXACT_MANTISSA || places > 22)
        return NULL;
    if (p < line_end && !is_blank(*p))
        return NULL; /* an exponent, a letter, a second dot, a comment */
    double value = (double)m / (negative ? -POW10[places] : POW10[places]); /* -0.0 stays */
    *out = value;
    return p;
}

/* One face index: digits (18 at most after leading zeros), at least 1. */
static const char *read_index_token(const char *p, const char *line_end, int64_t *out) {
    uint64_t v = 0;
    int digits = 0, significant = 0;
    for (; p < line_end && *p >= '0' && *p <= '9'; p++) {
        digits++;
        if ((v != 0 || *p != '0') && ++significant > MAX_DIGITS)
            return NULL;
        v = v * 10 + (uint64_t)(*p - '0');
    }
    if (digits == 0 || v == 0 || (p < line_end && !is_blank(*p)))
        return NULL;
    *out = (int64_t)v;
    return p;
}

/* The OBJ file data (size bytes) when it holds only lines "v x y z" (three decimals of
 * read_decimal's form), "f a b c" (three indices from 1 up to the number of "v" lines),
 * "#" comments and blank lines, every byte printable ASCII, a tab or a line end ("\r"
 * only before "\n"), and no whitespace before a keyword: positions (n_v, 3) and
 * zero-based int32 corners (n_f, 3), n_v and n_f from rf_obj_count. Returns 0, or the 1-based
 * number of the first line not in that layout (the numpy readers then read the file;
 * they decide what it means and word any error). */
int64_t rf_obj_plain(const char *data, int64_t size, double *positions, int64_t n_v,
                     int32_t *corners, int64_t n_f) {
    const char *p = data, *end = data + size;
    if (n_v > INT32_MAX)
        return 1; /* int32 corners (12 bytes a triangle less than int64); past any file limit */
    int64_t line = 0, v = 0, f = 0;
    while (p < end) {
        line++;
        const char *nl = memchr(p, '\n', (size_t)(end - p));
        const char *line_end = nl ? nl : end;
        const char *next = nl ? nl + 1 : end;
        if (line_end > p && line_end[-1] == '\r')
            line_end--;
        const char *q = skip_blanks(p, line_end);
        if (q == line_end) {
            p = next; /* blank */
            continue;
        }
        if (*p == '#') { /* a comment: any printable ASCII (v and f lines: the parse checks every byte) */
            for (q = p; q < line_end; q++)
                if ((unsigned char)*q > 126 || ((unsigned char)*q < 32 && *q != '\t'))
                    return line;
            p = next;
            continue;
        }
        if (q != p || line_end - p < 2 || !is_blank(p[1]))
            return line;
        q = p + 1; /* past the keyword */
        if (*p == 'v') {
            if (v == n_v)
                return line;
            for (int k = 0; k < 3; k++) {
                q = skip_blanks(q, line_end);
                q = read_decimal(q, line_end, positions + 3 * v + k);
                if (q == NULL)
                    return line;
            }
            v++;
        } else if (*p == 'f') {
            if (f == n_f)
                return line;
            for (int k = 0; k < 3; k++) {
                int64_t index;
                q = skip_blanks(q, line_end);
                q = read_index_token(q, line_end, &index);
                if (q == NULL)
                    return line;
                if (index > n_v)
                    return line; /* past every "v" line: the reference names the face */
                corners[3 * f + k] = (int32_t)(index - 1);
            }
            f++;
        } else {
            return line;
        }
        if (skip_blanks(q, line_end) != line_end)
            return line; /* a fourth number, a comment after the numbers */
        p = next;
    }
    if (v != n_v || f != n_f || f == 0)
        return line + 1;
    return 0;
}

/* ------------------------------------------------------------------ positions */

/* One coordinate, float32 or float64 at p (any alignment), as a double (exact). */
static inline double read_coordinate(const char *p, int is_double) {
    if (is_double) {
        double v;
        memcpy(&v, p, 8);
        return v;
    }
    float v;
    memcpy(&v, p, 4);
    return v;
}

/* np.argmin and np.argmax of each of the three columns of m >= 1 positions (row i,
 * column k at base + i * row_stride + k * col_stride): the first row holding the
 * column's least (greatest) value, or its first NaN where it has one, as numpy gives. */
void rf_column_extremes(const char *base, int64_t m, int64_t row_stride, int64_t col_stride,
                        int is_double, int64_t *low_at, int64_t *high_at) {
    double low[3], high[3];
    int nan[3];
    for (int k = 0; k < 3; k++) {
        low[k] = high[k] = read_coordinate(base + k * col_stride, is_double);
        low_at[k] = high_at[k] = 0;
        nan[k] = low[k] != low[k];
    }
    for (int64_t i = 1; i < m; i++) {
        const char *row = base + i * row_stride;
        for (int k = 0; k < 3; k++) {
            if (nan[k])
                continue;
            double v = read_coordinate(row + k * col_stride, is_double);
            if (v != v) {
                low_at[k] = high_at[k] = i;
                nan[k] = 1;
            } else if (v < low[k]) {
                low[k] = v;
                low_at[k] = i;
            } else if (v > high[k]) {
                high[k] = v;
                high_at[k] = i;
            }
        }
    }
}

/* mesh._local_positions: float32(float64(v) - centre) of each coordinate of m positions
 * (laid out as in rf_column_extremes), into out (m, 3): the float64 difference rounded to
 * float32 once. */
void rf_local_positions(const char *base, int64_t m, int64_t row_stride, int64_t col_stride,
                        int is_double, const double *centre, float *out) {
    for (int64_t i = 0; i < m; i++) {
        const char *row = base + i * row_stride;
        for (int k = 0; k < 3; k++)
            out[3 * i + k] = (float)(read_coordinate(row + k * col_stride, is_double) - centre[k]);
    }
}
