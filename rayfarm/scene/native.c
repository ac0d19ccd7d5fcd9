/* rayfarm's C library: the loader's per-triangle passes and a reader of OBJ files,
 * loaded by rayfarm/scene/native.py with ctypes, which says what each function is the fast
 * copy of. The passes compute the bits of their numpy references (mesh.py, ply.py); the
 * duplicate rounds keep every repeated hash, as mesh._thinned does, though not the same
 * subset of the others; the OBJ reader gives obj._read_reference's reading of a file in
 * the layouts that exporters write, or nothing. The tests compare them. No function
 * allocates or keeps a pointer past its return.
 *
 * Built with -ffp-contract=off and without fast-math: the zero-area prefilter is a proof
 * about IEEE float32 roundings (rayfarm/scene/area_bound.py), which a fused multiply-add
 * or a reassociation would void. Corner indices are read with memcpy because a binary
 * PLY's are int32 13 bytes apart (unaligned). */

#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MIX_XY 0x9E3779B97F4A7C15ULL
#define MIX_Z 0xC2B2AE3D27D4EB4FULL
#define MIX_OUT 0x94D049BB133111EBULL

/* native.py's ABI_VERSION: raised with every change of a signature or of what a function
 * computes, so that a library left from an older build is not called. */
int rf_abi_version(void) { return 10; }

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

/* ------------------------------------------------------------------ OBJ files */

/* 10^p, exact in double for p <= 22 (5^22 < 2^53). */
static const double POW10[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,
                                 1e8,  1e9,  1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
                                 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};
#define EXACT_MANTISSA (1ULL << 53)
#define MAX_DIGITS 18 /* below 10^18 an unsigned 64-bit sum cannot wrap */

/* The statements the reader knows, by a line's first word; also the slots of
 * rf_obj_count's counts (OBJ_CORNERS: the corners of every "f" line). KW_SKIPPED: those
 * of obj._IGNORED that exporters write (normals, groups, objects, smoothing, lines,
 * points), read past as the reference does. */
enum { KW_OTHER, KW_SKIPPED, KW_V, KW_VT, KW_F, KW_USEMTL, KW_MTLLIB, OBJ_CORNERS, OBJ_COUNTS };

/* rf_obj_read's state from one block of lines to the next: the lines, v, vt and f lines,
 * corners, usemtl and mtllib lines read so far, and the first corner of the first face
 * after a vt line (-1: none yet). */
enum { S_LINE, S_V, S_VT, S_F, S_CORNER, S_USEMTL, S_MTLLIB, S_FIRST_UV, OBJ_STATE };

static inline int is_blank(char c) { return c == ' ' || c == '\t'; }

/* is_blank without a branch, for loops the compiler vectorises. */
static inline int blank_bit(char c) { return (c == ' ') | (c == '\t'); }

/* The first byte from p on that is not a space or a tab (line_end at most). */
static inline const char *skip_blanks(const char *p, const char *line_end) {
    while (p < line_end && is_blank(*p))
        p++;
    return p;
}

/* The end of the word at p: its first space or tab, or line_end. */
static inline const char *word_end_of(const char *p, const char *line_end) {
    while (p < line_end && !is_blank(*p))
        p++;
    return p;
}

/* The KW_ of the word p .. word_end. */
static int keyword(const char *p, const char *word_end) {
    ptrdiff_t n = word_end - p;
    if (n == 1) {
        switch (*p) {
        case 'v':
            return KW_V;
        case 'f':
            return KW_F;
        case 'g': case 'o': case 's': case 'l': case 'p':
            return KW_SKIPPED;
        }
        return KW_OTHER;
    }
    if (n == 2 && p[0] == 'v')
        return p[1] == 't' ? KW_VT : (p[1] == 'n' || p[1] == 'p') ? KW_SKIPPED : KW_OTHER;
    if (n == 6 && memcmp(p, "usemtl", 6) == 0)
        return KW_USEMTL;
    if (n == 6 && memcmp(p, "mtllib", 6) == 0)
        return KW_MTLLIB;
    return KW_OTHER;
}

/* Whether p .. end is printable ASCII and tabs only: no byte that str.splitlines breaks a
 * line at or str.split splits at (the reference's), and the same text in UTF-8 and Latin-1. */
static int printable(const char *p, const char *end) {
    for (; p < end; p++) {
        unsigned char c = (unsigned char)*p;
        if (c > 126 || (c < 32 && c != '\t'))
            return 0;
    }
    return 1;
}

/* The line from p (data .. end): its end without a "\r" before the "\n", and the next line's start. */
static inline const char *line_of(const char *p, const char *end, const char **next) {
    const char *nl = memchr(p, '\n', (size_t)(end - p));
    const char *line_end = nl ? nl : end;
    *next = nl ? nl + 1 : end;
    if (line_end > p && line_end[-1] == '\r')
        line_end--;
    return line_end;
}

/* Adds to counts[KW_...] the lines of OBJ data (a block of whole lines), by their first
 * word (one that starts the line: a line with blanks before its word is KW_OTHER, as
 * rf_obj_read takes it), and to counts[OBJ_CORNERS] the words after "f" on "f" lines:
 * what rf_obj_read fills. */
void rf_obj_count(const char *data, int64_t size, int64_t *counts) {
    int64_t c[OBJ_COUNTS] = {0};
    const char *p = data, *end = data + size, *next;
    for (; p < end; p = next) {
        const char *line_end = line_of(p, end, &next);
        const char *word_end = word_end_of(p, line_end);
        int kw = keyword(p, word_end);
        c[kw]++;
        if (kw == KW_F) {
            int64_t words = 0; /* words start where a blank is followed by a non-blank */
            for (const char *q = word_end; q + 1 < line_end; q++)
                words += blank_bit(q[0]) & (blank_bit(q[1]) ^ 1);
            c[OBJ_CORNERS] += words;
        }
    }
    for (int k = 0; k < OBJ_COUNTS; k++)
        counts[k] += c[k];
}

/* Longest decimal token handed to strtod (a copy, NUL-terminated: the file's bytes are not). */
#define MAX_TOKEN 64

/* One decimal [+-]digits[.digits][(e|E)[+-]digits] (a digit on at least one side of the
 * dot) from p, as the nearest double, which is what Python's float() of the token gives:
 * mantissa times or over 10^k where both are exact (k <= 22; one rounding: Clinger's fast
 * path), else, where `strtod_ok` (the C locale's "." is the decimal point), strtod's
 * correctly rounded value. Returns the byte after it, or NULL where the token is not of
 * that form, or its value is not finite (the numpy readers then say so). */
static const char *read_decimal(const char *p, const char *line_end, int strtod_ok, double *out) {
    const char *token = p;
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
                continue; /* leading zeros do not count (m is still 0); past 18, strtod's */
            m = m * 10 + (uint64_t)(c - '0');
            places += dot;
        } else if (c == '.' && !dot) {
            dot = 1;
        } else {
            break;
        }
    }
    if (digits == 0)
        return NULL;
    int scale = -places, exp_digits = 0; /* the value is m * 10^scale */
    if (p < line_end && (*p == 'e' || *p == 'E')) {
        p++;
        int exp_negative = p < line_end && *p == '-', exponent = 0;
        p += p < line_end && (*p == '-' || *p == '+');
        for (; p < line_end && *p >= '0' && *p <= '9'; p++)
            if (++exp_digits <= 4)
                exponent = exponent * 10 + (*p - '0');
        if (exp_digits == 0)
            return NULL;
        scale += exp_negative ? -exponent : exponent;
    }
    if (p < line_end && !is_blank(*p))
        return NULL; /* a letter, a second dot, a comment */
    if (significant <= MAX_DIGITS && m < EXACT_MANTISSA && exp_digits <= 4 && scale >= -22 && scale <= 22) {
        double magnitude = scale < 0 ? (double)m / POW10[-scale] : (double)m * POW10[scale];
        *out = negative ? -magnitude : magnitude; /* -0.0 stays */
        return p;
    }
    char copy[MAX_TOKEN + 1];
    if (!strtod_ok || p - token > MAX_TOKEN)
        return NULL;
    memcpy(copy, token, (size_t)(p - token));
    copy[p - token] = '\0';
    char *stop;
    double value = strtod(copy, &stop); /* the form is checked above: no hex, inf, nan or blanks */
    if (stop != copy + (p - token) || !isfinite(value))
        return NULL;
    *out = value;
    return p;
}

/* One index field of a face corner from p: [-]digits (18 at most, leading zeros counted:
 * the reference's int() refuses over 4300 digits, zeros too), or nothing where `empty_ok`
 * (the field is then 0). Returns the byte after it, or NULL where it is not of that form
 * or is not followed by a "/", a blank or the line's end. */
static const char *read_index_field(const char *p, const char *line_end, int empty_ok, int64_t *out) {
    int negative = p < line_end && *p == '-';
    p += negative;
    uint64_t v = 0;
    int digits = 0;
    for (; p < line_end && *p >= '0' && *p <= '9'; p++) {
        if (++digits > MAX_DIGITS)
            return NULL;
        v = v * 10 + (uint64_t)(*p - '0');
    }
    if ((digits == 0 && (negative || !empty_ok)) || (p < line_end && *p != '/' && !is_blank(*p)))
        return NULL;
    *out = negative ? -(int64_t)v : (int64_t)v;
    return p;
}

/* A face's index (1-based, or negative: back from the `before` defined so far) of one of
 * `total` rows, zero-based; -1 where it names none of them (0 among them). */
static inline int64_t resolved(int64_t raw, int64_t before, int64_t total) {
    int64_t index = raw > 0 ? raw - 1 : before + raw;
    return raw != 0 && index >= 0 && index < total ? index : -1;
}

/* obj._read_reference's reading of OBJ data, a block of whole lines (size bytes) at a
 * time, when every line is one of: "v"
 * with three decimals of read_decimal's form first (whatever follows them is ignored, as
 * the reference ignores w and colours), "vt" with one or two such decimals first (v is 0
 * where it is missing), "f" with three or more corners "p", "p/t", "p/t/n" or "p//n" of
 * [-]digits (every p inside the positions; every t inside the vt lines where a vt line
 * comes before the face), "usemtl" and "mtllib" (their text is left to native.py), the
 * statements of KW_SKIPPED, "#" comments and blank lines; every byte printable ASCII, a
 * tab or a line end ("\r" only before "\n"), and no blank before a line's first word.
 *
 * counts: rf_obj_count's of the whole file; state (OBJ_STATE, all 0 but S_FIRST_UV -1
 * before the first block) is carried from block to block; strtod_ok: the C locale's
 * decimal point is "." (native.py asks, under the GIL: localeconv is not thread-safe), so
 * strtod reads decimals as float() does. Fills positions (n_v, 3);
 * uv_table (n_vt, 2); corners (n_corners,), zero-based, negative indices resolved;
 * uv_corners (n_corners,), each corner's zero-based vt row or -1 (none, or a face before
 * the first vt line), where not NULL; sizes (n_f,) corners a face, where not NULL; usemtl
 * (n_usemtl, 3): the faces before each usemtl line and the bounds of its text after the
 * keyword, in this block's data; mtllib (n_mtllib, 2): the same bounds. Returns 0, or the
 * 1-based number of the first line not in that layout, or past the counts (the numpy
 * readers then read the file; they decide what it means and word any error). Whether
 * the whole file was read is the caller's check: the state's against the counts. */
int64_t rf_obj_read(const char *data, int64_t size, const int64_t *counts, int64_t *state,
                    int strtod_ok, double *positions, double *uv_table, int32_t *corners,
                    int32_t *uv_corners, int32_t *sizes, int64_t *usemtl, int64_t *mtllib) {
    const int64_t n_v = counts[KW_V], n_vt = counts[KW_VT], n_f = counts[KW_F];
    const int64_t n_corners = counts[OBJ_CORNERS], n_usemtl = counts[KW_USEMTL], n_mtllib = counts[KW_MTLLIB];
    if (n_v > INT32_MAX || n_vt > INT32_MAX)
        return 1; /* int32 corners (12 bytes a triangle less than int64); past any file limit */
    const char *p = data, *end = data + size, *next;
    int64_t line = state[S_LINE], v = state[S_V], vt = state[S_VT], f = state[S_F], c = state[S_CORNER];
    int64_t u = state[S_USEMTL], m = state[S_MTLLIB], first_uv = state[S_FIRST_UV];
    for (; p < end; p = next) {
        line++;
        const char *line_end = line_of(p, end, &next);
        const char *q = skip_blanks(p, line_end);
        if (q == line_end)
            continue; /* blank */
        if (*p == '#') {
            if (!printable(p, line_end))
                return line;
            continue;
        }
        if (q != p)
            return line; /* a blank before the first word */
        q = word_end_of(p, line_end);
        switch (keyword(p, q)) {
        case KW_V:
            if (v == n_v)
                return line;
            for (int k = 0; k < 3; k++)
                if ((q = read_decimal(skip_blanks(q, line_end), line_end, strtod_ok, positions + 3 * v + k)) == NULL)
                    return line;
            v++;
            break;
        case KW_VT:
            if (vt == n_vt || (q = read_decimal(skip_blanks(q, line_end), line_end, strtod_ok, uv_table + 2 * vt)) == NULL)
                return line;
            uv_table[2 * vt + 1] = 0.0; /* "vt u": the reference's "0" */
            q = skip_blanks(q, line_end);
            if (q < line_end && (q = read_decimal(q, line_end, strtod_ok, uv_table + 2 * vt + 1)) == NULL)
                return line;
            vt++;
            break;
        case KW_F: {
            if (f == n_f)
                return line;
            int64_t first = c;
            if (vt > 0 && first_uv < 0)
                first_uv = first;
            for (q = skip_blanks(q, line_end); q < line_end; q = skip_blanks(q, line_end)) {
                int64_t raw, raw_t = 0, raw_n;
                if (c == n_corners || (q = read_index_field(q, line_end, 0, &raw)) == NULL)
                    return line;
                int64_t index = resolved(raw, v, n_v);
                if (index < 0)
                    return line; /* 0, past the positions, or back past the first: the reference names it */
                if (q < line_end && *q == '/') {
                    if ((q = read_index_field(q + 1, line_end, 1, &raw_t)) == NULL)
                        return line;
                    if (q < line_end && *q == '/' && (q = read_index_field(q + 1, line_end, 1, &raw_n)) == NULL)
                        return line;
                    if (q < line_end && !is_blank(*q))
                        return line; /* a third slash */
                }
                int64_t t = -1;
                if (vt > 0 && raw_t != 0 && (t = resolved(raw_t, vt, n_vt)) < 0)
                    return line;
                corners[c] = (int32_t)index;
                if (uv_corners)
                    uv_corners[c] = (int32_t)t;
                c++;
            }
            if (c - first < 3)
                return line;
            if (sizes)
                sizes[f] = (int32_t)(c - first);
            f++;
            break;
        }
        case KW_USEMTL:
            if (u == n_usemtl || !printable(q, line_end))
                return line;
            usemtl[3 * u] = f;
            usemtl[3 * u + 1] = q - data;
            usemtl[3 * u + 2] = line_end - data;
            u++;
            continue;
        case KW_MTLLIB:
            if (m == n_mtllib || !printable(q, line_end))
                return line;
            mtllib[2 * m] = q - data;
            mtllib[2 * m + 1] = line_end - data;
            m++;
            continue;
        case KW_SKIPPED:
            if (!printable(q, line_end))
                return line;
            continue;
        default:
            return line;
        }
        if (!printable(q, line_end))
            return line; /* what follows v's and vt's numbers is ignored, and must be text */
    }
    state[S_LINE] = line, state[S_V] = v, state[S_VT] = vt, state[S_F] = f, state[S_CORNER] = c;
    state[S_USEMTL] = u, state[S_MTLLIB] = m, state[S_FIRST_UV] = first_uv;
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
