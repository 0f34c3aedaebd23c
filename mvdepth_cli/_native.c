/* Fused CPU kernels for the classical path and the cost volume: a compiled extension, optional.
 *
 * Python falls back to its numpy / torch code where this module is missing (no compiler at
 * install time); both give the same numbers to float32 rounding (tests compare them).
 * Every function takes C-contiguous buffers (float32; homographies float64), checks their sizes,
 * and releases the GIL, so that Python threads can run several calls at once (the two SGM passes,
 * row blocks of the cost volume).
 *
 * Layouts: "pixel rows" (P, E): one row of D plane costs per pixel, row-major pixels, row stride
 * E >= D floats (an SGM total's spare columns are 0); "planes" (D, H, W).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
/* one build runs the AVX-512 / AVX2 code where the CPU has it (GCC function multi-versioning) */
#define HOT __attribute__((target_clones("arch=x86-64-v4", "avx2", "default")))
#else
#define HOT
#endif

static inline float min2(float a, float b) { return b < a ? b : a; }

/* ---------------------------------------------------------------- SGM ---------------------- */

/* One path step at one pixel: out[k] = c[k] + min(lp[k], lp[k-1] + p1, lp[k+1] + p1, m + p2) - m,
 * with lp[-1] = lp[D] = +inf; returns min_k out[k]. lp == NULL: the path enters here, out = c. */
static inline float sgm_step(const float *restrict c, const float *restrict lp, float m, float *restrict out,
                             int d, float p1, float p2) {
    float part[16];
    for (int j = 0; j < 16; j++) part[j] = INFINITY;
    if (lp == NULL) {
        for (int k = 0; k < d; k++) out[k] = c[k];
    } else {
        const float cap = m + p2;
        for (int k = 0; k < d; k++) {
            float v = min2(lp[k], min2(lp[k - 1] + p1, lp[k + 1] + p1));
            out[k] = c[k] + (min2(v, cap) - m);
        }
    }
    int k = 0;
    for (; k + 16 <= d; k += 16)
        for (int j = 0; j < 16; j++) part[j] = min2(part[j], out[k + j]);
    float best = INFINITY;
    for (; k < d; k++) best = min2(best, out[k]);
    for (int j = 0; j < 16; j++) best = min2(best, part[j]);
    return best;
}

/* The predecessor of pixel (x, y), the scan's i-th row and j-th pixel in it, on raster path `dir`
 * (the bits of `sgm_pass`) in scan order s: its column px, row py and state row (cur or prv);
 * returns 0 where the path enters the image here. */
static inline int predecessor(int dir, int i, int j, int x, int y, int s, int w, int cur, int prv, int *px, int *py,
                              int *row) {
    int has = i > 0;
    *px = x;
    *py = y - s;
    *row = prv;
    if (dir == 0) {
        *px = x - s;
        *py = y;
        *row = cur;
        has = j > 0;
    } else if (dir == 1) {
        *px = x - s;
    } else if (dir == 2) {
        *px = x + s;
    }
    return has && *px >= 0 && *px < w;
}

/* The 4 paths that a raster scan can run together, in scan order s = +1 (top-left to bottom-right)
 * or s = -1 (reverse): bit 0 takes over from (y, x - s), bit 1 from (y - s, x - s), bit 2 from
 * (y - s, x + s), bit 3 from (y - s, x). Their states for the previous and current image row are
 * kept (2 x 4 x W slots of D + 2 floats: +inf, D labels, +inf), so the volume is read once and
 * the total written once per pass. accumulate = 0: total = sum of the pass's paths; 1: total +=. */
HOT static int sgm_pass(const float *cost, float *total, int h, int w, int d, int e, float p1, float p2,
                        int backward, unsigned mask, int accumulate) {
    const int slot = d + 2;
    float *state = malloc(sizeof(float) * (size_t)2 * 4 * w * slot);
    float *mins = malloc(sizeof(float) * (size_t)2 * 4 * w);
    if (state == NULL || mins == NULL) {
        free(state);
        free(mins);
        return -1;
    }
    for (size_t i = 0; i < (size_t)2 * 4 * w; i++) {
        state[i * slot] = INFINITY;
        state[i * slot + slot - 1] = INFINITY;
    }
    const int s = backward ? -1 : 1;
#define SLOT(row, dir, x) (state + ((((size_t)(row) * 4 + (dir)) * w) + (x)) * slot + 1)
#define MIN(row, dir, x) (mins[(((size_t)(row) * 4 + (dir)) * w) + (x)])
    for (int i = 0; i < h; i++) {
        const int y = backward ? h - 1 - i : i;
        const int cur = i & 1, prv = cur ^ 1;
        for (int j = 0; j < w; j++) {
            const int x = backward ? w - 1 - j : j;
            const float *c = cost + ((size_t)y * w + x) * e;
            float *t = total + ((size_t)y * w + x) * e;
            int fresh = !accumulate;
            if (fresh)
                for (int k = d; k < e; k++) t[k] = 0.0f; /* the stride's spare columns */
            for (int dir = 0; dir < 4; dir++) {
                if (!(mask & (1u << dir))) continue;
                int px, py, row;
                const int has = predecessor(dir, i, j, x, y, s, w, cur, prv, &px, &py, &row);
                float *o = SLOT(cur, dir, x);
                MIN(cur, dir, x) = has ? sgm_step(c, SLOT(row, dir, px), MIN(row, dir, px), o, d, p1, p2)
                                       : sgm_step(c, NULL, 0.0f, o, d, p1, p2);
                if (fresh) {
                    for (int k = 0; k < d; k++) t[k] = o[k];
                    fresh = 0;
                } else {
                    for (int k = 0; k < d; k++) t[k] += o[k];
                }
            }
            if (fresh)
                for (int k = 0; k < d; k++) t[k] = 0.0f;
        }
    }
#undef SLOT
#undef MIN
    free(state);
    free(mins);
    return 0;
}

/* ---------------------------------------------------------------- windowed SGM ------------- */
/* SGM over per-pixel windows of k consecutive labels, pixel p's from lo[p] (`refine.py`). A state
 * slot holds the k labels padded to kp (a multiple of 8, so that the label loop is whole vectors)
 * with kp + 1 slots of +inf on either side, so that a predecessor whose window is shifted by up to
 * kp labels is read in place: plane lo[p] + j of the predecessor is slot[j + shift]. */

/* One step over kp labels: out[j] = c[j] + min(a[j], a[j-1] + p1, a[j+1] + p1, m + p2) - m with
 * a = lp + shift (+inf outside the predecessor's window), m = min lp; returns min_j out[j].
 * lp == NULL: the path enters here, out = c. c and out: kp labels (+inf past k). */
static inline float window_step(const float *restrict c, const float *restrict lp, int shift, float m,
                                float *restrict out, int kp, float p1, float p2) {
    float best[8] = {INFINITY, INFINITY, INFINITY, INFINITY, INFINITY, INFINITY, INFINITY, INFINITY};
    if (lp == NULL) {
        for (int j = 0; j < kp; j++) out[j] = c[j];
    } else if (shift > kp || shift < -kp) { /* no plane in common: only the P2 jump reaches p */
        const float jump = (m + p2) - m;
        for (int j = 0; j < kp; j++) out[j] = c[j] + jump;
    } else {
        const float *a = lp + shift;
        const float cap = m + p2;
        for (int j = 0; j < kp; j++) {
            const float v = min2(a[j], min2(a[j - 1] + p1, a[j + 1] + p1));
            out[j] = c[j] + (min2(v, cap) - m);
        }
    }
    for (int j = 0; j < kp; j += 8)
        for (int i = 0; i < 8; i++) best[i] = min2(best[i], out[j + i]);
    float b = best[0];
    for (int i = 1; i < 8; i++) b = min2(b, best[i]);
    return b;
}

/* `sgm_pass` over window costs (H*W, k) whose pixel p holds planes lo[p]..lo[p]+k-1; the same paths
 * (mask bits) and scan orders, total (H*W, k); labels padded to kp, k rounded up to a multiple of 8. */
HOT static int window_sgm_pass(const float *cost, const int *lo, float *total, int h, int w, int k, float p1,
                               float p2, int backward, unsigned mask, int accumulate) {
    const int kp = (k + 7) / 8 * 8, pad = kp + 1, slot = kp + 2 * pad;
    float *state = malloc(sizeof(float) * (size_t)2 * 4 * w * slot);
    float *mins = malloc(sizeof(float) * (size_t)2 * 4 * w);
    float *c = malloc(sizeof(float) * (size_t)2 * kp);
    if (state == NULL || mins == NULL || c == NULL) {
        free(state);
        free(mins);
        free(c);
        return -1;
    }
    float *sum = c + kp;
    for (size_t i = 0; i < (size_t)2 * 4 * w * slot; i++) state[i] = INFINITY;
    for (int j = k; j < kp; j++) c[j] = INFINITY;
    const int s = backward ? -1 : 1;
#define SLOT(row, dir, x) (state + ((((size_t)(row) * 4 + (dir)) * w) + (x)) * slot + pad)
#define MIN(row, dir, x) (mins[(((size_t)(row) * 4 + (dir)) * w) + (x)])
    for (int i = 0; i < h; i++) {
        const int y = backward ? h - 1 - i : i;
        const int cur = i & 1, prv = cur ^ 1;
        for (int jx = 0; jx < w; jx++) {
            const int x = backward ? w - 1 - jx : jx;
            const size_t p = (size_t)y * w + x;
            float *t = total + p * k;
            for (int j = 0; j < k; j++) c[j] = cost[p * k + j];
            for (int j = 0; j < kp; j++) sum[j] = 0.0f;
            for (int dir = 0; dir < 4; dir++) {
                if (!(mask & (1u << dir))) continue;
                int px, py, row;
                const int has = predecessor(dir, i, jx, x, y, s, w, cur, prv, &px, &py, &row);
                float *o = SLOT(cur, dir, x);
                MIN(cur, dir, x) = has ? window_step(c, SLOT(row, dir, px), lo[p] - lo[(size_t)py * w + px],
                                                     MIN(row, dir, px), o, kp, p1, p2)
                                       : window_step(c, NULL, 0, 0.0f, o, kp, p1, p2);
                for (int j = 0; j < kp; j++) sum[j] += o[j];
            }
            if (accumulate)
                for (int j = 0; j < k; j++) t[j] += sum[j];
            else
                for (int j = 0; j < k; j++) t[j] = sum[j];
        }
    }
#undef SLOT
#undef MIN
    free(state);
    free(mins);
    free(c);
    return 0;
}

/* Batcher's odd-even merge sort network for n (a power of 2) values: its compare-exchanges
 * (lo, hi) in order, written to pairs (NULL: only counted). n = 64: 543. */
static int batcher_pairs(int n, int *pairs) {
    int count = 0;
    for (int p = 1; p < n; p <<= 1)
        for (int k = p; k >= 1; k >>= 1)
            for (int j = k % p; j + k < n; j += 2 * k)
                for (int i = 0; i < k && i + j + k < n; i++)
                    if ((i + j) / (2 * p) == (i + j + k) / (2 * p)) {
                        if (pairs != NULL) {
                            pairs[2 * count] = i + j;
                            pairs[2 * count + 1] = i + j + k;
                        }
                        count++;
                    }
    return count;
}

/* Sort v[0..n-1][0..15] along the first index, for each of the 16 lanes (pixels) at once:
 * every compare-exchange is a min and a max over 16 lanes; branch-free. */
static inline void sort_lanes16(float (*v)[16], const int *pairs, int count) {
    for (int c = 0; c < count; c++) {
        float *lo = v[pairs[2 * c]], *hi = v[pairs[2 * c + 1]];
        float a[16], b[16];
        for (int lane = 0; lane < 16; lane++) {
            a[lane] = min2(lo[lane], hi[lane]);
            b[lane] = hi[lane] < lo[lane] ? lo[lane] : hi[lane];
        }
        memcpy(lo, a, sizeof a);
        memcpy(hi, b, sizeof b);
    }
}

/* Planes (D, H, W) rows y0..y1-1 -> pixel rows (P, E) (columns D..E-1 set to +inf), and, where
 * spreads is not NULL, per pixel spread = median over planes - min over planes (the median of an
 * even count: the mean of the two middle values), as float32. v: scratch of n x 16 floats, n the
 * power of 2 >= D. */
HOT static void pixel_rows_spreads(const float *planes, float *rows, float *spreads, int d, int h, int w, int e,
                                   int y0, int y1, float (*v)[16], int n, const int *pairs,
                                   int count) {
    const size_t plane = (size_t)h * w;
    for (int y = y0; y < y1; y++) {
        for (int k = 0; k < d; k++) {
            const float *src = planes + k * plane + (size_t)y * w;
            for (int x = 0; x < w; x++) rows[((size_t)y * w + x) * e + k] = src[x];
        }
        for (int x = 0; x < w; x++)
            for (int k = d; k < e; k++) rows[((size_t)y * w + x) * e + k] = INFINITY;
        if (spreads == NULL) continue;
        for (int x0 = 0; x0 < w; x0 += 16) {
            const int lanes = w - x0 < 16 ? w - x0 : 16;
            for (int k = 0; k < n; k++)
                for (int lane = 0; lane < 16; lane++)
                    v[k][lane] = k < d && lane < lanes ? planes[k * plane + (size_t)y * w + x0 + lane] : INFINITY;
            sort_lanes16(v, pairs, count);
            for (int lane = 0; lane < lanes; lane++)
                spreads[(size_t)y * w + x0 + lane] = 0.5f * (v[(d - 1) / 2][lane] + v[d / 2][lane]) - v[0][lane];
        }
    }
}

/* The vertex of the parabola through costs r[best - 1], r[best], r[best + 1] of n, relative to
 * best and within +-0.5 (0 at the ends or where the three are not convex), as
 * `classical._refined_position`. */
static inline double parabola_offset(const float *r, int best, int n) {
    if (best <= 0 || best >= n - 1) return 0.0;
    const double lo = r[best - 1], mid = r[best], hi = r[best + 1];
    const double curvature = lo - 2.0 * mid + hi;
    if (!(curvature > 0)) return 0.0;
    const double offset = (lo - hi) / (2.0 * curvature);
    return offset < -0.5 ? -0.5 : (offset > 0.5 ? 0.5 : offset);
}

/* Per pixel p0..p1-1: cheapest label of a (+ b) and its parabola vertex, as in
 * classical._refine_minimum: the first minimum; the vertex offset (c_lo - c_hi) / (2 curvature) in
 * float64, clipped to +-0.5, only for inner labels with curvature > 0. pos[p] = label + offset. */
HOT static void select_minimum(const float *a, const float *b, double *pos, int d, int e, size_t p0, size_t p1) {
    float sum[1024];
    for (size_t p = p0; p < p1; p++) {
        const float *ra = a + p * e;
        const float *rb = b ? b + p * e : NULL;
        const float *r = ra;
        if (rb != NULL) {
            for (int k = 0; k < d; k++) sum[k] = ra[k] + rb[k];
            r = sum;
        }
        int best = 0;
        for (int k = 1; k < d; k++)
            if (r[k] < r[best]) best = k;
        pos[p] = best + parabola_offset(r, best, d);
    }
}

/* ---------------------------------------------------------------- cost volume -------------- */

/* |bilinear sample - ref| summed over the channels of 4-channel pixels (the 4th is 0 in both):
 * p, q: the top-left and bottom-left taps (the right taps follow them), r: the reference pixel. */
#if defined(__SSE2__)
#include <emmintrin.h>
static inline float sample_absdiff(const float *p, const float *q, const float *r, float fu, float fv) {
    const __m128 p0 = _mm_loadu_ps(p), p1 = _mm_loadu_ps(p + 4), q0 = _mm_loadu_ps(q), q1 = _mm_loadu_ps(q + 4);
    const __m128 vu = _mm_set1_ps(fu), vv = _mm_set1_ps(fv);
    const __m128 top = _mm_add_ps(p0, _mm_mul_ps(vu, _mm_sub_ps(p1, p0)));
    const __m128 bottom = _mm_add_ps(q0, _mm_mul_ps(vu, _mm_sub_ps(q1, q0)));
    const __m128 s = _mm_add_ps(top, _mm_mul_ps(vv, _mm_sub_ps(bottom, top)));
    __m128 d = _mm_andnot_ps(_mm_set1_ps(-0.0f), _mm_sub_ps(s, _mm_loadu_ps(r)));
    d = _mm_add_ps(d, _mm_movehl_ps(d, d));
    d = _mm_add_ss(d, _mm_shuffle_ps(d, d, 1));
    return _mm_cvtss_f32(d);
}
#else
static inline float sample_absdiff(const float *p, const float *q, const float *r, float fu, float fv) {
    float sum = 0.0f;
    for (int c = 0; c < 3; c++) {
        const float top = p[c] + fu * (p[c + 4] - p[c]);
        const float bottom = q[c] + fu * (q[c + 4] - q[c]);
        sum += fabsf(top + fv * (bottom - top) - r[c]);
    }
    return sum;
}
#endif

/* acc[x] += sample_absdiff(...) along a row of samples: taps at img + offset[x] (and a padded
 * image row below), fractions frac_u, frac_v, reference pixels rrow (4 floats each). */
static void sample_row(const float *img, const int *offset, const float *frac_u, const float *frac_v,
                       const float *rrow, float *acc, int w, int row_floats) {
    for (int x = 0; x < w; x++) {
        const float *p = img + offset[x];
        acc[x] += sample_absdiff(p, p + row_floats, rrow + 4 * x, frac_u[x], frac_v[x]);
    }
}

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#define HAVE_AVX2_PATH 1
#define AVX2 __attribute__((target("avx2,fma")))
/* |bilinear sample - ref| per channel with AVX2 + FMA: a pixel pair (left and right tap) is one
 * 256-bit load, so a sample is two loads, an 8-wide lerp between the rows, a 4-wide one between
 * the columns. */
AVX2 static inline __m128 absdiff_avx2(const float *p, int row_floats, const float *r, float fu, float fv) {
    const __m256 top = _mm256_loadu_ps(p), bottom = _mm256_loadu_ps(p + row_floats);
    const __m256 col = _mm256_fmadd_ps(_mm256_set1_ps(fv), _mm256_sub_ps(bottom, top), top);
    const __m128 left = _mm256_castps256_ps128(col), right = _mm256_extractf128_ps(col, 1);
    const __m128 s = _mm_fmadd_ps(_mm_set1_ps(fu), _mm_sub_ps(right, left), left);
    return _mm_andnot_ps(_mm_set1_ps(-0.0f), _mm_sub_ps(s, _mm_loadu_ps(r)));
}

/* `sample_row` by `absdiff_avx2`, the channel sums of 4 samples at once. */
AVX2 static void sample_row_avx2(const float *img, const int *offset, const float *frac_u, const float *frac_v,
                                 const float *rrow, float *acc, int w, int row_floats) {
    int x = 0;
    for (; x + 4 <= w; x += 4) {
        __m128 d[4];
        for (int j = 0; j < 4; j++)
            d[j] = absdiff_avx2(img + offset[x + j], row_floats, rrow + 4 * (x + j), frac_u[x + j], frac_v[x + j]);
        const __m128 sums = _mm_hadd_ps(_mm_hadd_ps(d[0], d[1]), _mm_hadd_ps(d[2], d[3]));
        _mm_storeu_ps(acc + x, _mm_add_ps(_mm_loadu_ps(acc + x), sums));
    }
    for (; x < w; x++) {
        __m128 d = absdiff_avx2(img + offset[x], row_floats, rrow + 4 * x, frac_u[x], frac_v[x]);
        d = _mm_add_ps(d, _mm_movehl_ps(d, d));
        d = _mm_add_ss(d, _mm_shuffle_ps(d, d, 1));
        acc[x] += _mm_cvtss_f32(d);
    }
}

/* Whether the cost volumes sample with AVX-512: where the CPU has it, unless MVDEPTH_NATIVE_AVX512=0
 * (the AVX2 path then, the same numbers: a switch for comparing them). */
static int avx512_sampling(void) {
    const char *env = getenv("MVDEPTH_NATIVE_AVX512");
    if (env != NULL && env[0] == '0') return 0;
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl");
}

/* `sample_row_avx2` with AVX-512, four samples at a time, the same arithmetic lane by lane (so the
 * same numbers): two samples' tap pairs share a 512-bit register for the lerp between the rows, the
 * four samples' left and right taps are gathered by two permutes for the lerp between the columns,
 * and each sample's channel sum is formed as _mm_hadd_ps forms it ((c0 + c1) + (c2 + c3)). */
#define AVX512 __attribute__((target("avx512f,avx512dq,avx512vl,avx2,fma")))
AVX512 static void sample_row_avx512(const float *img, const int *offset, const float *frac_u, const float *frac_v,
                                     const float *rrow, float *acc, int w, int row_floats) {
    const __m512i by_pair = _mm512_setr_epi32(0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1);
    const __m512i by_pair_hi = _mm512_setr_epi32(2, 2, 2, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3);
    const __m512i by_sample = _mm512_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
    const __m512i lefts = _mm512_setr_epi32(0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27);
    const __m512i rights = _mm512_setr_epi32(4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29, 30, 31);
    const __m512i swap1 = _mm512_setr_epi32(1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14);
    const __m512i swap2 = _mm512_setr_epi32(2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    const __m512i firsts = _mm512_setr_epi32(0, 4, 8, 12, 0, 4, 8, 12, 0, 4, 8, 12, 0, 4, 8, 12);
    const __m512 sign = _mm512_set1_ps(-0.0f);
    int x = 0;
    for (; x + 4 <= w; x += 4) {
        const float *p0 = img + offset[x], *p1 = img + offset[x + 1];
        const float *p2 = img + offset[x + 2], *p3 = img + offset[x + 3];
        const __m512 top01 = _mm512_insertf32x8(_mm512_castps256_ps512(_mm256_loadu_ps(p0)), _mm256_loadu_ps(p1), 1);
        const __m512 bot01 = _mm512_insertf32x8(_mm512_castps256_ps512(_mm256_loadu_ps(p0 + row_floats)),
                                                _mm256_loadu_ps(p1 + row_floats), 1);
        const __m512 top23 = _mm512_insertf32x8(_mm512_castps256_ps512(_mm256_loadu_ps(p2)), _mm256_loadu_ps(p3), 1);
        const __m512 bot23 = _mm512_insertf32x8(_mm512_castps256_ps512(_mm256_loadu_ps(p2 + row_floats)),
                                                _mm256_loadu_ps(p3 + row_floats), 1);
        const __m512 fv4 = _mm512_castps128_ps512(_mm_loadu_ps(frac_v + x));
        const __m512 col01 = _mm512_fmadd_ps(_mm512_permutexvar_ps(by_pair, fv4), _mm512_sub_ps(bot01, top01), top01);
        const __m512 col23 = _mm512_fmadd_ps(_mm512_permutexvar_ps(by_pair_hi, fv4), _mm512_sub_ps(bot23, top23), top23);
        const __m512 left = _mm512_permutex2var_ps(col01, lefts, col23);
        const __m512 right = _mm512_permutex2var_ps(col01, rights, col23);
        const __m512 fu = _mm512_permutexvar_ps(by_sample, _mm512_castps128_ps512(_mm_loadu_ps(frac_u + x)));
        const __m512 sample = _mm512_fmadd_ps(fu, _mm512_sub_ps(right, left), left);
        const __m512 d = _mm512_andnot_ps(sign, _mm512_sub_ps(sample, _mm512_loadu_ps(rrow + 4 * x)));
        const __m512 pairs = _mm512_add_ps(d, _mm512_permutexvar_ps(swap1, d));         /* c0 + c1, c2 + c3 */
        const __m512 sums = _mm512_add_ps(pairs, _mm512_permutexvar_ps(swap2, pairs)); /* (c0 + c1) + (c2 + c3) */
        const __m128 four = _mm512_castps512_ps128(_mm512_permutexvar_ps(firsts, sums));
        _mm_storeu_ps(acc + x, _mm_add_ps(_mm_loadu_ps(acc + x), four));
    }
    if (x < w) sample_row_avx2(img, offset + x, frac_u + x, frac_v + x, rrow + 4 * x, acc + x, w - x, row_floats);
}
#endif

/* Where the reference pixels (x, y), x < w, of a row fall in a measurement image (H: 3 x 3,
 * reference pixel -> measurement pixel): the offset of the top-left tap in the padded 4-channel
 * image (rows of row_floats) and the fractions towards the next column and row. float64 as in the
 * torch path (a float32 position is ~3e-5 pixel off at x = 300). */
HOT static void positions(const double *H, int y, int w, int h, int row_floats, int *restrict offset,
                          float *restrict frac_u, float *restrict frac_v) {
    const double h0 = H[0], h3 = H[3], h6 = H[6];
    const double bx = H[1] * y + H[2], by = H[4] * y + H[5], bz = H[7] * y + H[8]; /* affine along the row */
    const double u_max = w + 1.0, v_max = h + 1.0;
    for (int x = 0; x < w; x++) {
        const double iz = 1.0 / (h6 * x + bz);
        double u = (h0 * x + bx) * iz + 1.0, v = (h3 * x + by) * iz + 1.0;
        /* padded coordinates clamped to [0, W + 1] x [0, H + 1] (NaN, at the horizon: 0): beyond
         * that both taps along the axis read the zero border anyway */
        u = u > 0.0 ? u : 0.0;
        v = v > 0.0 ? v : 0.0;
        u = u < u_max ? u : u_max;
        v = v < v_max ? v : v_max;
        const int iu = (int)u, iv = (int)v; /* u, v >= 0: truncation is floor */
        offset[x] = iv * row_floats + iu * 4;
        frac_u[x] = (float)(u - iu);
        frac_v[x] = (float)(v - iv);
    }
}

/* The cost volume of reference rows y0..y1-1: for every frame m and plane d, sample the
 * measurement image at H_md (u, v, 1) bilinearly, |sample - ref| summed over the 3 channels,
 * frames averaged. ref: H x W x 4 float32 (channel 3 zero); meas[m]: (H + 3) x (W + 3) x 4 float32, the
 * image with channel 3 and a border of zeros, 1 pixel before and 2 after (so that taps outside it
 * read 0 without a branch); homs (M, D, 3, 3) float64
 * reference pixel -> measurement pixel. Output planes (D, H, W) or, planes_last, (H, W, D).
 * Scratch: acc_dw W floats (planes_last: D x W), offset, frac_u, frac_v W each. */
HOT static void cost_rows(const float *ref, const float *const *meas, const double *homs, int n_meas, int n_planes,
                          int h, int w, int y0, int y1, int planes_last, float *out, float *acc_dw, int *offset,
                          float *frac_u, float *frac_v) {
    const float scale = 1.0f / (float)n_meas;
    const int row_floats = (w + 3) * 4; /* a padded image row */
#ifdef HAVE_AVX2_PATH
    const int avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    const int avx512 = avx2 && avx512_sampling();
#endif
    for (int y = y0; y < y1; y++) {
        const float *rrow = ref + (size_t)y * w * 4;
        for (int dd = 0; dd < n_planes; dd++) {
            float *acc = planes_last ? acc_dw + (size_t)dd * w : acc_dw;
            for (int x = 0; x < w; x++) acc[x] = 0.0f;
            for (int m = 0; m < n_meas; m++) {
                positions(homs + ((size_t)m * n_planes + dd) * 9, y, w, h, row_floats, offset, frac_u, frac_v);
#ifdef HAVE_AVX2_PATH
                if (avx512)
                    sample_row_avx512(meas[m], offset, frac_u, frac_v, rrow, acc, w, row_floats);
                else if (avx2)
                    sample_row_avx2(meas[m], offset, frac_u, frac_v, rrow, acc, w, row_floats);
                else
#endif
                    sample_row(meas[m], offset, frac_u, frac_v, rrow, acc, w, row_floats);
            }
            if (!planes_last) {
                float *o = out + ((size_t)dd * h + y) * w;
                for (int x = 0; x < w; x++) o[x] = acc[x] * scale;
            }
        }
        if (planes_last) { /* the row's D x W costs, transposed 16 pixels at a time (stays in L1) */
            float *o = out + (size_t)y * w * n_planes;
            for (int x0 = 0; x0 < w; x0 += 16) {
                const int n = w - x0 < 16 ? w - x0 : 16;
                for (int dd = 0; dd < n_planes; dd++) {
                    const float *a = acc_dw + (size_t)dd * w + x0;
                    for (int j = 0; j < n; j++) o[(size_t)(x0 + j) * n_planes + dd] = a[j] * scale;
                }
            }
        }
    }
}

/* `cost_rows` restricted to per-pixel windows: pixel (x, y) of rows y0..y1-1 gets the costs of
 * planes lo[p]..lo[p]+k-1 (0 <= lo[p], lo[p] + k <= n_planes, checked by the caller) in out (H*W, k).
 * The planes' homographies are affine in one parameter, H_d = base_m + step[d] delta_m (fronto-parallel
 * planes: step = inverse depth), so that along a row the position of pixel x on plane d is
 * (b(x) + step[d] g(x)) / (b_z(x) + step[d] g_z(x)) with b, g affine in x. Window slot j of a row is
 * done for all its pixels at once (positions, then `sample_row`), as `cost_rows` does a plane.
 * base, delta: (M, 9) float64; clamps and taps as `positions`. Scratch: (k + 5) w floats. */
HOT static void window_positions(const double *B, const double *G, const double *restrict st_x, int y, int w, int h,
                                 int row_floats, int *restrict offset, float *restrict frac_u, float *restrict frac_v) {
    const double bx = B[1] * y + B[2], by = B[4] * y + B[5], bz = B[7] * y + B[8];
    const double gx = G[1] * y + G[2], gy = G[4] * y + G[5], gz = G[7] * y + G[8];
    const double u_max = w + 1.0, v_max = h + 1.0;
    for (int x = 0; x < w; x++) { /* contiguous steps: the loop is whole vectors */
        const double st = st_x[x];
        const double iz = 1.0 / ((B[6] * x + bz) + st * (G[6] * x + gz));
        double u = ((B[0] * x + bx) + st * (G[0] * x + gx)) * iz + 1.0;
        double v = ((B[3] * x + by) + st * (G[3] * x + gy)) * iz + 1.0;
        u = u > 0.0 ? u : 0.0;
        v = v > 0.0 ? v : 0.0;
        u = u < u_max ? u : u_max;
        v = v < v_max ? v : v_max;
        const int iu = (int)u, iv = (int)v;
        offset[x] = iv * row_floats + iu * 4;
        frac_u[x] = (float)(u - iu);
        frac_v[x] = (float)(v - iv);
    }
}

HOT static void window_cost_rows(const float *ref, const float *const *meas, const double *base,
                                 const double *delta, const double *step, const int *lo, int n_meas, int h, int w,
                                 int k, int y0, int y1, float *out, float *scratch) {
    const float scale = 1.0f / (float)n_meas;
    const int row_floats = (w + 3) * 4;
    float *acc_kw = scratch, *frac_u = scratch + (size_t)k * w, *frac_v = frac_u + w;
    int *offset = (int *)(frac_v + w);
    double *st_x = (double *)(((uintptr_t)(frac_v + 2 * w) + 7) & ~(uintptr_t)7); /* w doubles, aligned */
#ifdef HAVE_AVX2_PATH
    const int avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    const int avx512 = avx2 && avx512_sampling();
#endif
    for (int y = y0; y < y1; y++) {
        const float *rrow = ref + (size_t)y * w * 4;
        const int *lo_row = lo + (size_t)y * w;
        for (int j = 0; j < k; j++) {
            float *acc = acc_kw + (size_t)j * w;
            for (int x = 0; x < w; x++) acc[x] = 0.0f;
            for (int x = 0; x < w; x++) st_x[x] = step[lo_row[x] + j];
            for (int m = 0; m < n_meas; m++) {
                window_positions(base + (size_t)m * 9, delta + (size_t)m * 9, st_x, y, w, h, row_floats, offset,
                                 frac_u, frac_v);
#ifdef HAVE_AVX2_PATH
                if (avx512)
                    sample_row_avx512(meas[m], offset, frac_u, frac_v, rrow, acc, w, row_floats);
                else if (avx2)
                    sample_row_avx2(meas[m], offset, frac_u, frac_v, rrow, acc, w, row_floats);
                else
#endif
                    sample_row(meas[m], offset, frac_u, frac_v, rrow, acc, w, row_floats);
            }
        }
        float *o = out + (size_t)y * w * k;
        for (int x = 0; x < w; x++)
            for (int j = 0; j < k; j++) o[(size_t)x * k + j] = acc_kw[(size_t)j * w + x] * scale;
    }
}

/* The verdict on a window of totals t (k) from label l of d whose first minimum is t[best] = lowest
 * and maximum highest: -1 (keep the prior) where it is flat or the minimum is on the window's edge
 * (not the label range's), else the minimum's fractional label, parabola-refined. */
static inline double window_position(const float *t, int best, float lowest, float highest, int l, int k, int d) {
    if (highest == lowest || (best == 0 && l > 0) || (best == k - 1 && l + k - 1 < d - 1)) return -1.0;
    return l + best + parabola_offset(t, best, k);
}

/* One pixel's window of totals t (k) and own costs c (k) from label l of d: the fractional label of
 * its minimum (parabola-refined as `classical._refined_position`), or -1 where the prior is to be
 * kept (minimum on the window's edge, not the label range's, or a flat window of the total or of
 * the pixel's own costs). */
static inline double window_select_one(const float *t, const float *c, int l, int k, int d) {
    int informed = 0;
    for (int j = 1; j < k; j++) informed |= c[j] != c[0];
    if (!informed) return -1.0;
    int best = 0;
    float lowest = t[0], highest = t[0];
    for (int j = 1; j < k; j++) {
        if (t[j] < lowest) {
            lowest = t[j];
            best = j;
        }
        highest = t[j] > highest ? t[j] : highest;
    }
    return window_position(t, best, lowest, highest, l, k, d);
}

/* A refined label position (or -1: keep the prior) as inverse depth (1/m), linear between the
 * labels' inverse depths inv (d,) as `classical._label_to_inv_depth`. */
static inline float label_inv_depth(double position, const double *inv, int d, float prior) {
    if (position < 0) return prior;
    if (d == 1) return (float)inv[0];
    int lower = (int)position;
    lower = lower < d - 2 ? lower : d - 2;
    const double frac = position - lower;
    return (float)(inv[lower] * (1.0 - frac) + inv[lower + 1] * frac);
}

#ifdef HAVE_AVX2_PATH
AVX2 static inline float hmin8(__m256 v) {
    __m128 m = _mm_min_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    m = _mm_min_ps(m, _mm_movehl_ps(m, m));
    m = _mm_min_ss(m, _mm_shuffle_ps(m, m, 1));
    return _mm_cvtss_f32(m);
}

AVX2 static inline float hmax8(__m256 v) {
    __m128 m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    m = _mm_max_ss(m, _mm_shuffle_ps(m, m, 1));
    return _mm_cvtss_f32(m);
}

/* `window_select_one` for k <= 32 labels in nv = ceil(k / 8) AVX2 vectors (masked loads, so never
 * past the window): the same result for finite totals (the first minimum, the maximum, the same
 * tests). */
AVX2 __attribute__((always_inline)) static inline double window_select_one_avx2(const float *t, const float *c, int l,
                                                                              int k, int d, const __m256i *mask,
                                                                              int nv) {
    const __m256 c0 = _mm256_set1_ps(c[0]), inf = _mm256_set1_ps(INFINITY), ninf = _mm256_set1_ps(-INFINITY);
    __m256 lowest_v = inf, highest_v = ninf, tv[4];
    int informed = 0;
    for (int i = 0; i < nv; i++) {
        const __m256 m = _mm256_castsi256_ps(mask[i]);
        const __m256 cv = _mm256_maskload_ps(c + 8 * i, mask[i]), x = _mm256_maskload_ps(t + 8 * i, mask[i]);
        informed |= _mm256_movemask_ps(_mm256_and_ps(_mm256_cmp_ps(cv, c0, _CMP_NEQ_UQ), m)) & (i ? 0xff : 0xfe);
        tv[i] = _mm256_blendv_ps(inf, x, m);
        lowest_v = _mm256_min_ps(lowest_v, tv[i]);
        highest_v = _mm256_max_ps(highest_v, _mm256_blendv_ps(ninf, x, m));
    }
    if (!informed) return -1.0;
    const float lowest = hmin8(lowest_v), highest = hmax8(highest_v);
    const __m256 at_lowest = _mm256_set1_ps(lowest);
    int best = 0;
    for (int i = 0; i < nv; i++) {
        const int hit = _mm256_movemask_ps(_mm256_cmp_ps(tv[i], at_lowest, _CMP_EQ_OQ));
        if (hit) {
            best = 8 * i + __builtin_ctz((unsigned)hit);
            break;
        }
    }
    return window_position(t, best, lowest, highest, l, k, d);
}

AVX2 static void window_select_inv_avx2(const float *total, const float *cost, const int *lo, const double *inv,
                                        const float *prior, float *out, int k, int d, size_t p0, size_t p1) {
    __m256i mask[4];
    for (int i = 0; i < 4; i++) {
        int lanes[8];
        for (int j = 0; j < 8; j++) lanes[j] = 8 * i + j < k ? -1 : 0;
        mask[i] = _mm256_loadu_si256((const __m256i *)lanes);
    }
    const int nv = (k + 7) / 8;
    for (size_t p = p0; p < p1; p++)
        out[p] = label_inv_depth(window_select_one_avx2(total + p * k, cost + p * k, lo[p], k, d, mask, nv), inv, d,
                                 prior[p]);
}
#endif

/* `refine.select_in_window` on pixels p0..p1-1 of the windowed totals (P, k) and the pixels' own
 * costs (P, k): each window's refined minimum (`window_select_one`) as inverse depth (float32, 1/m,
 * `label_inv_depth`); the prior (P,) where the window says nothing. */
HOT static void window_select_inv(const float *total, const float *cost, const int *lo, const double *inv,
                                  const float *prior, float *out, int k, int d, size_t p0, size_t p1) {
#ifdef HAVE_AVX2_PATH
    if (k <= 32 && __builtin_cpu_supports("avx2")) {
        window_select_inv_avx2(total, cost, lo, inv, prior, out, k, d, p0, p1);
        return;
    }
#endif
    for (size_t p = p0; p < p1; p++)
        out[p] = label_inv_depth(window_select_one(total + p * k, cost + p * k, lo[p], k, d), inv, d, prior[p]);
}

/* `refine.window_planes` on pixels p0..p1-1: the first plane of each pixel's window of span + 1
 * planes around the plane nearest its prior (1/m; non-finite: the far plane's), found as np.interp
 * and np.rint find it over the ascending inverse depths xp (d,) whose plane numbers are order (d,). */
HOT static void window_planes_rows(const float *prior, const double *xp, const int *order, int d, int span,
                                   int *lo, size_t p0, size_t p1) {
    const int half = span / 2, top = d - 1 - span;
    /* the search starts where evenly spaced planes would put x (the sweep's are even in inverse
     * depth): a step or two instead of a binary search's unpredictable branches */
    const double scale = d > 1 ? (d - 1) / (xp[d - 1] - xp[0]) : 0.0;
    for (size_t p = p0; p < p1; p++) {
        double x = prior[p];
        if (!isfinite(x)) x = xp[0];
        double position;
        if (d == 1 || x <= xp[0]) {
            position = 0.0;
        } else if (x >= xp[d - 1]) {
            position = d - 1;
        } else {
            double guess = (x - xp[0]) * scale;  /* xp[a] <= x < xp[a + 1] after the steps */
            int a = guess < 0 ? 0 : (guess > d - 2 ? d - 2 : (int)guess);
            while (a > 0 && xp[a] > x) a--;
            while (a < d - 2 && xp[a + 1] <= x) a++;
            position = x == xp[a] ? (double)a : (1.0 / (xp[a + 1] - xp[a])) * (x - xp[a]) + a;
        }
        int nearest_i = (int)rint(position);
        nearest_i = nearest_i < 0 ? 0 : (nearest_i > d - 1 ? d - 1 : nearest_i);
        int first = order[nearest_i] - half;
        lo[p] = first < 0 ? 0 : (first > top ? top : first);
    }
}

#ifdef HAVE_AVX2_PATH
/* `window_sgm_pass` for kp = 8, 16, 24 or 32 labels (one to four AVX2 vectors), the same arithmetic in the
 * same order: a path step is six unaligned loads of the predecessor's slot (in place, shifted by
 * its window's offset), three minima and two adds per vector, and a horizontal minimum. The body is
 * compiled once per vector count (NV a constant: the vectors stay in registers), a pixel's costs
 * and totals are masked loads and stores (no call to memcpy), and the slots are whole 32-byte lines
 * (pads of kp + 8 labels: the stores are aligned). */
AVX2 __attribute__((always_inline)) static inline int window_sgm_body(const float *cost, const int *lo, float *total,
                                                                       int h, int w, int k, float p1, float p2,
                                                                       int backward, unsigned mask, int accumulate,
                                                                       const int NV) {
    const int kp = 8 * NV, pad = kp + 8, slot = kp + 2 * pad;
    const size_t n_state = (size_t)2 * 4 * w * slot;
    float *state = aligned_alloc(32, sizeof(float) * n_state);
    float *mins = malloc(sizeof(float) * (size_t)2 * 4 * w);
    if (state == NULL || mins == NULL) {
        free(state);
        free(mins);
        return -1;
    }
    for (size_t i = 0; i < n_state; i++) state[i] = INFINITY;
    /* lane j of vector v is label 8 v + j: loaded and stored where < k, +inf past it */
    __m256i live[4];
    for (int v = 0; v < NV; v++) {
        const __m256i lane = _mm256_add_epi32(_mm256_set1_epi32(8 * v), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        live[v] = _mm256_cmpgt_epi32(_mm256_set1_epi32(k), lane);
    }
    const __m256 inf = _mm256_set1_ps(INFINITY), vp1 = _mm256_set1_ps(p1);
    const int s = backward ? -1 : 1;
#define SLOT(row, dir, x) (state + ((((size_t)(row) * 4 + (dir)) * w) + (x)) * slot + pad)
#define MIN(row, dir, x) (mins[(((size_t)(row) * 4 + (dir)) * w) + (x)])
    /* lanes moved by one label: left = a[j - 1] takes lane 7 of the vector before, right = a[j + 1] lane 0 of the next */
    const __m256i up = _mm256_setr_epi32(7, 0, 1, 2, 3, 4, 5, 6), down = _mm256_setr_epi32(1, 2, 3, 4, 5, 6, 7, 0);
    const __m256i last = _mm256_set1_epi32(7);
    for (int i = 0; i < h; i++) {
        const int y = backward ? h - 1 - i : i;
        const int cur = i & 1, prv = cur ^ 1;
        __m256 along[4] = {inf, inf, inf, inf}; /* path 0's states at the pixel before (its predecessor) */
        for (int jx = 0; jx < w; jx++) {
            const int x = backward ? w - 1 - jx : jx;
            const size_t p = (size_t)y * w + x;
            const float *cp = cost + p * k;
            __m256 c[4], sum[4];
            for (int v = 0; v < NV; v++) {
                c[v] = _mm256_blendv_ps(inf, _mm256_maskload_ps(cp + 8 * v, live[v]), _mm256_castsi256_ps(live[v]));
                sum[v] = _mm256_setzero_ps();
            }
            for (int dir = 0; dir < 4; dir++) {
                if (!(mask & (1u << dir))) continue;
                int px, py, row;
                const int has = predecessor(dir, i, jx, x, y, s, w, cur, prv, &px, &py, &row);
                float *o = SLOT(cur, dir, x);
                __m256 out[4];
                if (!has) {
                    for (int v = 0; v < NV; v++) out[v] = c[v];
                } else {
                    const int shift = lo[p] - lo[(size_t)py * w + px];
                    const float m = MIN(row, dir, px);
                    const __m256 vm = _mm256_set1_ps(m);
                    if (shift > kp || shift < -kp) {
                        const __m256 jump = _mm256_set1_ps((m + p2) - m);
                        for (int v = 0; v < NV; v++) out[v] = _mm256_add_ps(c[v], jump);
                    } else if (dir == 0 && shift == 0) {
                        /* the same numbers as the loads below, from registers: a load of the slot
                         * just stored, shifted by a label, would wait for the store to retire */
                        const __m256 cap = _mm256_set1_ps(m + p2);
                        for (int v = 0; v < NV; v++) {
                            const __m256 mid = along[v];
                            const __m256 before = v > 0 ? _mm256_permutevar8x32_ps(along[v - 1], last) : inf;
                            const __m256 after = v + 1 < NV ? _mm256_broadcastss_ps(_mm256_castps256_ps128(along[v + 1])) : inf;
                            const __m256 a_lo = _mm256_blend_ps(_mm256_permutevar8x32_ps(mid, up), before, 0x01);
                            const __m256 a_hi = _mm256_blend_ps(_mm256_permutevar8x32_ps(mid, down), after, 0x80);
                            const __m256 left = _mm256_add_ps(a_lo, vp1);
                            const __m256 right = _mm256_add_ps(a_hi, vp1);
                            const __m256 best = _mm256_min_ps(_mm256_min_ps(left, right), mid);
                            out[v] = _mm256_add_ps(c[v], _mm256_sub_ps(_mm256_min_ps(best, cap), vm));
                        }
                    } else {
                        const float *a = SLOT(row, dir, px) + shift;
                        const __m256 cap = _mm256_set1_ps(m + p2);
                        for (int v = 0; v < NV; v++) {
                            const __m256 mid = _mm256_loadu_ps(a + 8 * v);
                            const __m256 left = _mm256_add_ps(_mm256_loadu_ps(a + 8 * v - 1), vp1);
                            const __m256 right = _mm256_add_ps(_mm256_loadu_ps(a + 8 * v + 1), vp1);
                            const __m256 best = _mm256_min_ps(_mm256_min_ps(left, right), mid);
                            out[v] = _mm256_add_ps(c[v], _mm256_sub_ps(_mm256_min_ps(best, cap), vm));
                        }
                    }
                }
                __m256 lowest = out[0];
                for (int v = 0; v < NV; v++) {
                    _mm256_store_ps(o + 8 * v, out[v]);
                    sum[v] = _mm256_add_ps(sum[v], out[v]);
                    lowest = _mm256_min_ps(lowest, out[v]);
                    if (dir == 0) along[v] = out[v];
                }
                MIN(cur, dir, x) = hmin8(lowest);
            }
            float *t = total + p * k;
            for (int v = 0; v < NV; v++) {
                const __m256 value = accumulate ? _mm256_add_ps(_mm256_maskload_ps(t + 8 * v, live[v]), sum[v]) : sum[v];
                _mm256_maskstore_ps(t + 8 * v, live[v], value);
            }
        }
    }
#undef SLOT
#undef MIN
    free(state);
    free(mins);
    return 0;
}

AVX2 static int window_sgm_pass_avx2(const float *cost, const int *lo, float *total, int h, int w, int k, int kp,
                                     float p1, float p2, int backward, unsigned mask, int accumulate) {
    switch (kp / 8) {
    case 1: return window_sgm_body(cost, lo, total, h, w, k, p1, p2, backward, mask, accumulate, 1);
    case 2: return window_sgm_body(cost, lo, total, h, w, k, p1, p2, backward, mask, accumulate, 2);
    case 3: return window_sgm_body(cost, lo, total, h, w, k, p1, p2, backward, mask, accumulate, 3);
    default: return window_sgm_body(cost, lo, total, h, w, k, p1, p2, backward, mask, accumulate, 4);
    }
}
#endif

/* The windowed SGM pass on the fastest path this CPU has. */
static int window_sgm_dispatch(const float *cost, const int *lo, float *total, int h, int w, int k, float p1,
                               float p2, int backward, unsigned mask, int accumulate) {
#ifdef HAVE_AVX2_PATH
    const int kp = (k + 7) / 8 * 8;
    if (kp <= 32 && __builtin_cpu_supports("avx2"))
        return window_sgm_pass_avx2(cost, lo, total, h, w, k, kp, p1, p2, backward, mask, accumulate);
#endif
    return window_sgm_pass(cost, lo, total, h, w, k, p1, p2, backward, mask, accumulate);
}

/* ---------------------------------------------------------------- depth maps -------------- */
/* One pass each for what numpy does in several (and with one GIL release instead of one per
 * operation, which matters while other threads run Python): `depth_io.inverse_to_depth`,
 * `depth_io.depth_to_uint16` and the sums of `metrics.depth_metrics` (each measured against its
 * numpy twin by `benchmarks/native_kernels.py`; the preview's levels and percentile range, which
 * measured 0.9-1.6x, are numpy's alone). */

/* depth = 1 / inv where inv is finite and > 0 and the quotient finite (float32), else 0. */
HOT static void inverse_to_depth(const float *restrict inv, float *restrict depth, size_t n) {
    for (size_t i = 0; i < n; i++) {
        const float v = inv[i];
        const float d = (isfinite(v) && v > 0.0f) ? 1.0f / v : 0.0f;
        depth[i] = (isfinite(d) && d > 0.0f) ? d : 0.0f;
    }
}

/* code = rint(depth * scale) (float64, ties to even) where depth is finite and > 0 and the code
 * is 1..65535, else 0; returns how many valid depths did not fit. */
HOT static size_t depth_codes(const float *restrict depth, double scale, unsigned short *restrict code, size_t n) {
    size_t unfit = 0;
    for (size_t i = 0; i < n; i++) {
        const float d = depth[i];
        unsigned short c = 0;
        if (isfinite(d) && d > 0.0f) {
            const double x = nearbyint((double)d * scale);
            if (x >= 1.0 && x <= 65535.0)
                c = (unsigned short)x;
            else
                unfit++;
        }
        code[i] = c;
    }
    return unfit;
}

/* Scratch memory kept per thread between calls (grown, never shrunk): a fresh block of megabytes
 * per call costs more in page faults (in a VM above all) than the work done in it. */
static _Thread_local void *scratch_block[2];
static _Thread_local size_t scratch_bytes[2];

static void *scratch(int slot, size_t bytes) {
    if (scratch_bytes[slot] < bytes) {
        free(scratch_block[slot]);
        scratch_block[slot] = malloc(bytes);
        scratch_bytes[slot] = scratch_block[slot] ? bytes : 0;
    }
    return scratch_block[slot];
}

/* `occlusion.unseen` for one measurement frame: where each reference pixel lands at its own
 * inverse depth (the homography affine in it: the first plane's, `first`, plus t (last - first),
 * t = (inv - r0) / (r1 - r0); row-major 3x3 float64 each), a z-buffer of the measurement image
 * (hm x wm, float64, each point splatted onto the 2 x 2 pixels around it), then seen[p] = 1 where
 * p lands inside, in front of the camera, and no more than tol x its depth behind the buffer at
 * its nearest pixel (seen is only ever set: frames accumulate). The same arithmetic, in the same
 * order, as the numpy code. */
HOT static int unseen_frame(const float *inv, const double *first, const double *last, double r0, double r1, int h,
                            int w, int hm, int wm, double tol, uint8_t *seen) {
    const size_t n = (size_t)h * w, cells = (size_t)hm * wm;
    double *z = scratch(0, (n + cells + 2 * (size_t)w) * sizeof(double));
    int32_t *nearest = scratch(1, n * sizeof(int32_t));
    if (!z || !nearest) return -1;
    double *zbuf = z + n, *u = zbuf + cells, *v = u + w, d[9];
    for (int k = 0; k < 9; k++) d[k] = last[k] - first[k];
    for (size_t k = 0; k < cells; k++) zbuf[k] = INFINITY;
    for (int y = 0; y < h; y++) {
        const float *inv_row = inv + (size_t)y * w;
        double *z_row = z + (size_t)y * w;
        for (int x = 0; x < w; x++) {  /* branch-free: vectorised */
            const double rho = inv_row[x], t = (rho - r0) / (r1 - r0), xs = x, ys = y;
            const double q0 = first[0] * xs + first[1] * ys + first[2] + t * (d[0] * xs + d[1] * ys + d[2]);
            const double q1 = first[3] * xs + first[4] * ys + first[5] + t * (d[3] * xs + d[4] * ys + d[5]);
            const double q2 = first[6] * xs + first[7] * ys + first[8] + t * (d[6] * xs + d[7] * ys + d[8]);
            u[x] = q0 / q2;
            v[x] = q1 / q2;
            z_row[x] = q2 / rho;
        }
        for (int x = 0; x < w; x++) {
            const size_t i = (size_t)y * w + x;
            nearest[i] = -1;
            if (!(inv_row[x] > 0 && z[i] > 0 && u[x] > -0.5 && u[x] < wm - 0.5 && v[x] > -0.5 && v[x] < hm - 0.5))
                continue;
            const int x0 = (int)floor(u[x]), y0 = (int)floor(v[x]);
            for (int dy = 0; dy < 2; dy++) {
                const int yy = y0 + dy < 0 ? 0 : (y0 + dy > hm - 1 ? hm - 1 : y0 + dy);
                for (int dx = 0; dx < 2; dx++) {
                    const int xx = x0 + dx < 0 ? 0 : (x0 + dx > wm - 1 ? wm - 1 : x0 + dx);
                    double *b = &zbuf[(size_t)yy * wm + xx];
                    if (z[i] < *b) *b = z[i];
                }
            }
            int xr = (int)rint(u[x]), yr = (int)rint(v[x]);  /* as numpy's rint: half to even */
            xr = xr < 0 ? 0 : (xr > wm - 1 ? wm - 1 : xr);
            yr = yr < 0 ? 0 : (yr > hm - 1 ? hm - 1 : yr);
            nearest[i] = yr * wm + xr;
        }
    }
    for (size_t i = 0; i < n; i++)
        if (nearest[i] >= 0 && z[i] <= zbuf[nearest[i]] * (1.0 + tol)) seen[i] = 1;
    return 0;
}

static inline void order2(float *a, float *b) {
    const float lo = *b < *a ? *b : *a, hi = *b < *a ? *a : *b;
    *a = lo;
    *b = hi;
}

/* `occlusion.fill_from_background`: along 8 paths (left, up, up-left, up-right in a forward raster
 * pass; right, down, down-right, down-left in a backward one) the inverse depth of the nearest
 * unmasked pixel (two rows of 4 paths' values per pass; the masked pixels' own 8 values kept in
 * raster order of the masked pixels), then each masked pixel takes the rank-th lowest of its finite
 * ones (the lowest where fewer; a sorting network), and stays where none. out holds inv on entry. */
HOT static int fill_background(const float *inv, const uint8_t *mask, float *out, int h, int w, int rank) {
    size_t holes = 0;
    for (size_t i = 0; i < (size_t)h * w; i++) holes += mask[i] != 0;
    float *found = scratch(0, (holes * 8 + 8 * (size_t)(w + 2)) * sizeof(float));
    if (!found) return -1;
    /* rows[r] (r = 0 previous, 1 current): w + 2 entries of 4 values, entry x + 1 for column x,
     * entries 0 and w + 1 outside the image (infinite) */
    float *rows[2] = {found + holes * 8, found + holes * 8 + 4 * (size_t)(w + 2)};
    static const int dx_fwd[4] = {-1, 0, -1, 1}, dy_fwd[4] = {0, -1, -1, -1};
    for (int pass = 0; pass < 2; pass++) {
        for (size_t k = 0; k < 8 * (size_t)(w + 2); k++) rows[0][k] = INFINITY;  /* both rows */
        size_t hole = pass ? holes : 0;
        for (int row = 0; row < h; row++) {
            const int y = pass ? h - 1 - row : row;
            float *cur = rows[1], *prev = rows[0];
            for (int col = 0; col < w; col++) {
                const int x = pass ? w - 1 - col : col;
                const size_t i = (size_t)y * w + x;
                float *c = cur + 4 * (size_t)(x + 1);
                if (!mask[i]) {
                    c[0] = c[1] = c[2] = c[3] = inv[i];
                    continue;
                }
                for (int k = 0; k < 4; k++) {  /* backward: every offset mirrored */
                    const int px = x + (pass ? -dx_fwd[k] : dx_fwd[k]);
                    c[k] = dy_fwd[k] == 0 ? cur[4 * (size_t)(px + 1) + k] : prev[4 * (size_t)(px + 1) + k];
                }
                const size_t at = pass ? --hole : hole++;
                memcpy(found + at * 8 + 4 * pass, c, 4 * sizeof(float));
            }
            rows[0] = cur;
            rows[1] = prev;
        }
    }
    size_t at = 0;
    for (size_t i = 0; i < (size_t)h * w; i++) {
        if (!mask[i]) continue;
        float *v = found + 8 * at++;
        int count = 0;
        for (int k = 0; k < 8; k++) count += isfinite(v[k]) != 0;
        /* Batcher's odd-even merge sort of 8 (19 comparators) */
        static const int net[19][2] = {{0, 1}, {2, 3}, {4, 5}, {6, 7}, {0, 2}, {1, 3}, {4, 6}, {5, 7}, {1, 2},
                                       {5, 6}, {0, 4}, {1, 5}, {2, 6}, {3, 7}, {2, 4}, {3, 5}, {1, 2}, {3, 4},
                                       {5, 6}};
        for (int k = 0; k < 19; k++) order2(&v[net[k][0]], &v[net[k][1]]);
        const float pick = count > rank ? v[rank] : v[0];
        if (isfinite(pick)) out[i] = pick;
    }
    return 0;
}

/* The sums `metrics.depth_metrics` needs, over pixels with min < g < max (finite) and finite
 * d > 0: out = n_gt, n, sum rel, sum rel / d, sum z, sum z^2, count rel < cp, sum rel |d - g|,
 * sum (d - g)^2, count max(d/g, g/d) < delta^k (k = 1, 2, 3); rel = |d - g| / g, z = log(d / g).
 * Sums per row, then over rows (float64). */
static void metric_sums(const double *pred, const double *gt, size_t h, size_t w, double min_depth, double max_depth,
                        double cp, double delta, double *out) {
    double total[12] = {0};
    for (size_t y = 0; y < h; y++) {
        double row[12] = {0};
        for (size_t x = 0; x < w; x++) {
            const double g = gt[y * w + x], d = pred[y * w + x];
            if (!(isfinite(g) && g > min_depth && g < max_depth)) continue;
            row[0] += 1.0;
            if (!(isfinite(d) && d > 0.0)) continue;
            const double abs_err = fabs(d - g), rel = abs_err / g, z = log(d / g);
            const double up = d / g, down = g / d, ratio = up > down ? up : down;
            row[1] += 1.0;
            row[2] += rel;
            row[3] += rel / d;
            row[4] += z;
            row[5] += z * z;
            row[6] += rel < cp;
            row[7] += rel * abs_err;
            row[8] += abs_err * abs_err;
            row[9] += ratio < delta;
            row[10] += ratio < delta * delta;
            row[11] += ratio < delta * delta * delta;
        }
        for (int k = 0; k < 12; k++) total[k] += row[k];
    }
    for (int k = 0; k < 12; k++) out[k] = total[k];
}

/* ---------------------------------------------------------------- Python glue -------------- */

static int check_len(const Py_buffer *buf, size_t floats, size_t item, const char *name) {
    if ((size_t)buf->len < floats * item) {
        PyErr_Format(PyExc_ValueError, "%s: buffer of %zd bytes, need %zu", name, buf->len, floats * item);
        return -1;
    }
    return 0;
}

/* 0 where every count is >= 0; else -1 with a ValueError naming the function. */
static int check_counts(const char *name, Py_ssize_t a, Py_ssize_t b) {
    if (a >= 0 && b >= 0) return 0;
    PyErr_Format(PyExc_ValueError, "%s: negative size", name);
    return -1;
}

/* A glue function's return: None (rc 0), MemoryError (rc -1), or the error already set (rc -2). */
static PyObject *result(int rc) {
    if (rc == -1) return PyErr_NoMemory();
    if (rc) return NULL;
    Py_RETURN_NONE;
}

/* The padded measurement images of a cost-volume call: a buffer each ((H + 3) x (W + 3) x 4 floats),
 * held in bufs (got of them, to release) with their data in ptrs; 0, or -2 with the error set. */
static int take_meas(PyObject *fast, Py_ssize_t n_meas, int h, int w, Py_buffer *bufs, const float **ptrs,
                     Py_ssize_t *got) {
    for (; *got < n_meas; (*got)++) {
        if (PyObject_GetBuffer(PySequence_Fast_GET_ITEM(fast, *got), &bufs[*got], PyBUF_C_CONTIGUOUS) < 0) return -2;
        if (check_len(&bufs[*got], (size_t)(h + 3) * (w + 3) * 4, 4, "meas")) {
            (*got)++;
            return -2;
        }
        ptrs[*got] = bufs[*got].buf;
    }
    return 0;
}

static PyObject *py_sgm_pass(PyObject *self, PyObject *args) {
    Py_buffer cost, total;
    int h, w, d, e, backward, accumulate;
    unsigned int mask;
    float p1, p2;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*iiiiffpIp", &cost, &total, &h, &w, &d, &e, &p1, &p2, &backward, &mask,
                          &accumulate))
        return NULL;
    int rc = 0;
    if (h < 1 || w < 1 || d < 1 || e < d) {
        PyErr_SetString(PyExc_ValueError, "sgm_pass: bad sizes");
        rc = -2;
    } else if (check_len(&cost, (size_t)h * w * e, 4, "cost") || check_len(&total, (size_t)h * w * e, 4, "total")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = sgm_pass(cost.buf, total.buf, h, w, d, e, p1, p2, backward, mask & 15u, accumulate);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&cost);
    PyBuffer_Release(&total);
    return result(rc);
}

static PyObject *py_pixel_rows(PyObject *self, PyObject *args) {
    Py_buffer planes, rows, spreads;
    int d, h, w, e, y0, y1, with_spreads;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*w*iiiiiip", &planes, &rows, &spreads, &d, &h, &w, &e, &y0, &y1, &with_spreads))
        return NULL;
    int rc = 0, n = 1;
    float(*v)[16] = NULL;
    int *pairs = NULL;
    while (n < d) n <<= 1;
    if (d < 1 || h < 1 || w < 1 || e < d || y0 < 0 || y1 > h || y0 > y1) {
        PyErr_SetString(PyExc_ValueError, "pixel_rows: bad sizes");
        rc = -2;
    } else if (check_len(&planes, (size_t)d * h * w, 4, "planes") || check_len(&rows, (size_t)h * w * e, 4, "rows") ||
               (with_spreads && check_len(&spreads, (size_t)h * w, 4, "spreads"))) {
        rc = -2;
    } else if ((v = malloc(sizeof(float) * 16 * n)) == NULL ||
               (pairs = malloc(sizeof(int) * 2 * (size_t)batcher_pairs(n, NULL))) == NULL) {
        rc = -1;
    } else {
        const int count = batcher_pairs(n, pairs);
        Py_BEGIN_ALLOW_THREADS
        pixel_rows_spreads(planes.buf, rows.buf, with_spreads ? spreads.buf : NULL, d, h, w, e, y0, y1, v, n, pairs,
                           count);
        Py_END_ALLOW_THREADS
    }
    free(v);
    free(pairs);
    PyBuffer_Release(&planes);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&spreads);
    return result(rc);
}

static PyObject *py_select_minimum(PyObject *self, PyObject *args) {
    Py_buffer a, b, pos;
    Py_ssize_t p0, p1;
    int d, e, with_b;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*w*iinnp", &a, &b, &pos, &d, &e, &p0, &p1, &with_b)) return NULL;
    int rc = 0;
    if (d < 1 || d > 1024 || e < d || p0 < 0 || p1 < p0) {
        PyErr_SetString(PyExc_ValueError, "select_minimum: bad sizes (at most 1024 labels)");
        rc = -2;
    } else if (check_len(&a, (size_t)p1 * e, 4, "a") || (with_b && check_len(&b, (size_t)p1 * e, 4, "b")) ||
               check_len(&pos, (size_t)p1, 8, "pos")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        select_minimum(a.buf, with_b ? b.buf : NULL, pos.buf, d, e, (size_t)p0, (size_t)p1);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&a);
    PyBuffer_Release(&b);
    PyBuffer_Release(&pos);
    return result(rc);
}

static PyObject *py_cost_rows(PyObject *self, PyObject *args) {
    Py_buffer ref, homs, out;
    PyObject *meas_seq;
    int n_planes, h, w, y0, y1, planes_last;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*Oy*w*iiiiip", &ref, &meas_seq, &homs, &out, &n_planes, &h, &w, &y0, &y1,
                          &planes_last))
        return NULL;
    int rc = 0;
    Py_ssize_t n_meas = 0;
    Py_buffer *bufs = NULL;
    const float **ptrs = NULL;
    float *acc = NULL;
    Py_ssize_t got = 0;
    PyObject *fast = PySequence_Fast(meas_seq, "meas must be a sequence of buffers");
    if (fast == NULL) {
        rc = -2;
        goto done;
    }
    n_meas = PySequence_Fast_GET_SIZE(fast);
    if (n_meas < 1 || n_planes < 1 || h < 1 || w < 1 || y0 < 0 || y1 > h || y0 > y1) {
        PyErr_SetString(PyExc_ValueError, "cost_rows: bad sizes");
        rc = -2;
        goto done;
    }
    if (check_len(&ref, (size_t)h * w * 4, 4, "ref") || check_len(&homs, (size_t)n_meas * n_planes * 9, 8, "homs") ||
        check_len(&out, (size_t)n_planes * h * w, 4, "out")) {
        rc = -2;
        goto done;
    }
    bufs = calloc((size_t)n_meas, sizeof(Py_buffer));
    ptrs = calloc((size_t)n_meas, sizeof(float *));
    const size_t acc_floats = (size_t)w * (planes_last ? n_planes : 1);
    acc = malloc(sizeof(float) * (acc_floats + 3 * (size_t)w));
    if (bufs == NULL || ptrs == NULL || acc == NULL) {
        rc = -1;
        goto done;
    }
    if ((rc = take_meas(fast, n_meas, h, w, bufs, ptrs, &got)) != 0) goto done;
    Py_BEGIN_ALLOW_THREADS
    cost_rows(ref.buf, ptrs, homs.buf, (int)n_meas, n_planes, h, w, y0, y1, planes_last, out.buf, acc,
              (int *)(acc + acc_floats), acc + acc_floats + w, acc + acc_floats + 2 * w);
    Py_END_ALLOW_THREADS
done:
    for (Py_ssize_t i = 0; i < got; i++) PyBuffer_Release(&bufs[i]);
    free(bufs);
    free(ptrs);
    free(acc);
    Py_XDECREF(fast);
    PyBuffer_Release(&ref);
    PyBuffer_Release(&homs);
    PyBuffer_Release(&out);
    return result(rc);
}

/* 0 where every lo[p] is in 0..n_planes - k; else -2 with a ValueError. */
static int check_windows(const int *lo, size_t n, int k, int n_planes) {
    for (size_t i = 0; i < n; i++)
        if (lo[i] < 0 || lo[i] > n_planes - k) {
            PyErr_Format(PyExc_ValueError, "window of %d planes from plane %d outside 0..%d", k, lo[i], n_planes - 1);
            return -2;
        }
    return 0;
}

static PyObject *py_window_sgm_pass(PyObject *self, PyObject *args) {
    Py_buffer cost, lo, total;
    int h, w, k, backward, accumulate;
    unsigned int mask;
    float p1, p2;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*w*iiiffpIp", &cost, &lo, &total, &h, &w, &k, &p1, &p2, &backward, &mask,
                          &accumulate))
        return NULL;
    int rc = 0;
    if (h < 1 || w < 1 || k < 1) {
        PyErr_SetString(PyExc_ValueError, "window_sgm_pass: bad sizes");
        rc = -2;
    } else if (check_len(&cost, (size_t)h * w * k, 4, "cost") || check_len(&lo, (size_t)h * w, 4, "lo") ||
               check_len(&total, (size_t)h * w * k, 4, "total")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = window_sgm_dispatch(cost.buf, lo.buf, total.buf, h, w, k, p1, p2, backward, mask & 15u, accumulate);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&cost);
    PyBuffer_Release(&lo);
    PyBuffer_Release(&total);
    return result(rc);
}

static PyObject *py_window_cost_rows(PyObject *self, PyObject *args) {
    Py_buffer ref, base, delta, step, lo, out;
    PyObject *meas_seq;
    int n_planes, h, w, k, y0, y1;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*Oy*y*y*y*w*iiiiii", &ref, &meas_seq, &base, &delta, &step, &lo, &out, &n_planes,
                          &h, &w, &k, &y0, &y1))
        return NULL;
    int rc = 0;
    Py_ssize_t n_meas = 0, got = 0;
    Py_buffer *bufs = NULL;
    const float **ptrs = NULL;
    float *scratch = NULL;
    PyObject *fast = PySequence_Fast(meas_seq, "meas must be a sequence of buffers");
    if (fast == NULL) {
        rc = -2;
        goto done;
    }
    n_meas = PySequence_Fast_GET_SIZE(fast);
    if (n_meas < 1 || n_planes < 1 || h < 1 || w < 1 || k < 1 || k > n_planes || y0 < 0 || y1 > h || y0 > y1) {
        PyErr_SetString(PyExc_ValueError, "window_cost_rows: bad sizes");
        rc = -2;
        goto done;
    }
    if (check_len(&ref, (size_t)h * w * 4, 4, "ref") || check_len(&base, (size_t)n_meas * 9, 8, "base") ||
        check_len(&delta, (size_t)n_meas * 9, 8, "delta") || check_len(&step, (size_t)n_planes, 8, "step") ||
        check_len(&lo, (size_t)h * w, 4, "lo") || check_len(&out, (size_t)h * w * k, 4, "out") ||
        check_windows(lo.buf, (size_t)h * w, k, n_planes)) {
        rc = -2;
        goto done;
    }
    bufs = calloc((size_t)n_meas, sizeof(Py_buffer));
    ptrs = calloc((size_t)n_meas, sizeof(float *));
    scratch = malloc(sizeof(float) * ((size_t)k + 5) * w + 8);
    if (bufs == NULL || ptrs == NULL || scratch == NULL) {
        rc = -1;
        goto done;
    }
    if ((rc = take_meas(fast, n_meas, h, w, bufs, ptrs, &got)) != 0) goto done;
    Py_BEGIN_ALLOW_THREADS
    window_cost_rows(ref.buf, ptrs, base.buf, delta.buf, step.buf, lo.buf, (int)n_meas, h, w, k, y0, y1, out.buf,
                     scratch);
    Py_END_ALLOW_THREADS
done:
    for (Py_ssize_t i = 0; i < got; i++) PyBuffer_Release(&bufs[i]);
    free(bufs);
    free(ptrs);
    free(scratch);
    Py_XDECREF(fast);
    PyBuffer_Release(&ref);
    PyBuffer_Release(&base);
    PyBuffer_Release(&delta);
    PyBuffer_Release(&step);
    PyBuffer_Release(&lo);
    PyBuffer_Release(&out);
    return result(rc);
}

static PyObject *py_window_select_inv(PyObject *self, PyObject *args) {
    Py_buffer total, cost, lo, inv, prior, out;
    Py_ssize_t p0, p1;
    int k, d;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*w*iinn", &total, &cost, &lo, &inv, &prior, &out, &k, &d, &p0, &p1))
        return NULL;
    int rc = 0;
    if (k < 1 || d < k || p0 < 0 || p1 < p0) {
        PyErr_SetString(PyExc_ValueError, "window_select_inv: bad sizes");
        rc = -2;
    } else if (check_len(&total, (size_t)p1 * k, 4, "total") || check_len(&cost, (size_t)p1 * k, 4, "cost") ||
               check_len(&lo, (size_t)p1, 4, "lo") || check_len(&inv, (size_t)d, 8, "inv") ||
               check_len(&prior, (size_t)p1, 4, "prior") || check_len(&out, (size_t)p1, 4, "out")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        window_select_inv(total.buf, cost.buf, lo.buf, inv.buf, prior.buf, out.buf, k, d, (size_t)p0, (size_t)p1);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&total);
    PyBuffer_Release(&cost);
    PyBuffer_Release(&lo);
    PyBuffer_Release(&inv);
    PyBuffer_Release(&prior);
    PyBuffer_Release(&out);
    return result(rc);
}

static PyObject *py_window_planes(PyObject *self, PyObject *args) {
    Py_buffer prior, xp, order, lo;
    Py_ssize_t p0, p1;
    int d, span;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*w*iinn", &prior, &xp, &order, &lo, &d, &span, &p0, &p1)) return NULL;
    int rc = 0;
    if (d < 1 || span < 0 || span > d - 1 || p0 < 0 || p1 < p0) {
        PyErr_SetString(PyExc_ValueError, "window_planes: bad sizes");
        rc = -2;
    } else if (check_len(&prior, (size_t)p1, 4, "prior") || check_len(&xp, (size_t)d, 8, "xp") ||
               check_len(&order, (size_t)d, 4, "order") || check_len(&lo, (size_t)p1, 4, "lo")) {
        rc = -2;
    } else {
        const int *o = order.buf;
        for (int i = 0; i < d && rc == 0; i++)
            if (o[i] < 0 || o[i] >= d) {
                PyErr_SetString(PyExc_ValueError, "window_planes: order out of range");
                rc = -2;
            }
        if (rc == 0) {
            Py_BEGIN_ALLOW_THREADS
            window_planes_rows(prior.buf, xp.buf, o, d, span, lo.buf, (size_t)p0, (size_t)p1);
            Py_END_ALLOW_THREADS
        }
    }
    PyBuffer_Release(&prior);
    PyBuffer_Release(&xp);
    PyBuffer_Release(&order);
    PyBuffer_Release(&lo);
    return result(rc);
}

static PyObject *py_inverse_to_depth(PyObject *self, PyObject *args) {
    Py_buffer inv, depth;
    Py_ssize_t n;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*n", &inv, &depth, &n)) return NULL;
    int rc = 0;
    if (check_counts("inverse_to_depth", n, 0) || check_len(&inv, (size_t)n, 4, "inv") ||
        check_len(&depth, (size_t)n, 4, "depth")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        inverse_to_depth(inv.buf, depth.buf, (size_t)n);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&inv);
    PyBuffer_Release(&depth);
    return result(rc);
}

static PyObject *py_depth_codes(PyObject *self, PyObject *args) {
    Py_buffer depth, code;
    Py_ssize_t n;
    double scale;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*nd", &depth, &code, &n, &scale)) return NULL;
    size_t unfit = 0;
    int rc = 0;
    if (check_counts("depth_codes", n, 0) || check_len(&depth, (size_t)n, 4, "depth") ||
        check_len(&code, (size_t)n, 2, "code")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        unfit = depth_codes(depth.buf, scale, code.buf, (size_t)n);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&depth);
    PyBuffer_Release(&code);
    return rc ? NULL : PyLong_FromSize_t(unfit);
}

static PyObject *py_metric_sums(PyObject *self, PyObject *args) {
    Py_buffer pred, gt;
    Py_ssize_t h, w;
    double min_depth, max_depth, cp, delta, out[12];
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*nndddd", &pred, &gt, &h, &w, &min_depth, &max_depth, &cp, &delta)) return NULL;
    int rc = 0;
    if (check_counts("metric_sums", h, w) || check_len(&pred, (size_t)h * w, 8, "pred") ||
        check_len(&gt, (size_t)h * w, 8, "gt")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        metric_sums(pred.buf, gt.buf, (size_t)h, (size_t)w, min_depth, max_depth, cp, delta, out);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&pred);
    PyBuffer_Release(&gt);
    if (rc) return NULL;
    return Py_BuildValue("(dddddddddddd)", out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7], out[8],
                         out[9], out[10], out[11]);
}

static PyObject *py_unseen_frame(PyObject *self, PyObject *args) {
    Py_buffer inv, first, last, seen;
    double r0, r1, tol;
    int h, w, hm, wm;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*ddiiiidw*", &inv, &first, &last, &r0, &r1, &h, &w, &hm, &wm, &tol, &seen))
        return NULL;
    int rc = 0;
    if (h < 1 || w < 1 || hm < 1 || wm < 1 || r1 == r0) {
        PyErr_SetString(PyExc_ValueError, "unseen_frame: bad sizes or planes");
        rc = -2;
    } else if (check_len(&inv, (size_t)h * w, 4, "inv") || check_len(&first, 9, 8, "first") ||
               check_len(&last, 9, 8, "last") || check_len(&seen, (size_t)h * w, 1, "seen")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = unseen_frame(inv.buf, first.buf, last.buf, r0, r1, h, w, hm, wm, tol, seen.buf);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&inv);
    PyBuffer_Release(&first);
    PyBuffer_Release(&last);
    PyBuffer_Release(&seen);
    return result(rc);
}

static PyObject *py_fill_background(PyObject *self, PyObject *args) {
    Py_buffer inv, mask, out;
    int h, w, rank;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*w*iii", &inv, &mask, &out, &h, &w, &rank)) return NULL;
    int rc = 0;
    if (h < 1 || w < 1 || rank < 0 || rank > 7) {
        PyErr_SetString(PyExc_ValueError, "fill_background: bad sizes or rank");
        rc = -2;
    } else if (check_len(&inv, (size_t)h * w, 4, "inv") || check_len(&mask, (size_t)h * w, 1, "mask") ||
               check_len(&out, (size_t)h * w, 4, "out")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = fill_background(inv.buf, mask.buf, out.buf, h, w, rank);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&inv);
    PyBuffer_Release(&mask);
    PyBuffer_Release(&out);
    return result(rc);
}

/* ---------------------------------------------------------------- padded images ----------- */
/* `cost_volume.padded_images`: an H x W x 3 float32 image into H + before + after rows of
 * W + before + after 4-float pixels (channel 3 and the border 0), as numpy's strided copy does it. */
HOT static void pad_rgb4(const float *restrict src, float *restrict dst, int h, int w, int before, int after) {
    const int wp = w + before + after;
    for (int y = 0; y < h + before + after; y++) {
        float *row = dst + (size_t)y * wp * 4;
        if (y < before || y >= h + before) {
            memset(row, 0, sizeof(float) * (size_t)wp * 4);
            continue;
        }
        memset(row, 0, sizeof(float) * (size_t)before * 4);
        const float *in = src + (size_t)(y - before) * w * 3;
        float *out = row + (size_t)before * 4;
        for (int x = 0; x < w; x++) {
            out[4 * x] = in[3 * x];
            out[4 * x + 1] = in[3 * x + 1];
            out[4 * x + 2] = in[3 * x + 2];
            out[4 * x + 3] = 0.0f;
        }
        memset(row + (size_t)(before + w) * 4, 0, sizeof(float) * (size_t)after * 4);
    }
}

static PyObject *py_pad_rgb4(PyObject *self, PyObject *args) {
    Py_buffer src, dst;
    int h, w, before, after;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*iiii", &src, &dst, &h, &w, &before, &after)) return NULL;
    int rc = 0;
    if (h < 1 || w < 1 || before < 0 || after < 0) {
        PyErr_SetString(PyExc_ValueError, "pad_rgb4: bad sizes");
        rc = -2;
    } else if (check_len(&src, (size_t)h * w * 3, 4, "src") ||
               check_len(&dst, (size_t)(h + before + after) * (w + before + after) * 4, 4, "dst")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        pad_rgb4(src.buf, dst.buf, h, w, before, after);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&src);
    PyBuffer_Release(&dst);
    return result(rc);
}

/* ---------------------------------------------------------------- local contrast ---------- */
/* `contrast.local_contrast` of an image of H rows of W pixels of C interleaved float32 channels:
 * (I - G*I) / (sqrt(G*(I - G*I)^2) + floor), G the separable symmetric kernel g of 2 r + 1 taps
 * (the Gaussian OpenCV's GaussianBlur uses), borders mirrored without the edge pixel (OpenCV's
 * BORDER_REFLECT_101), a row pass then a column pass, float32 sums: OpenCV's numbers to float32
 * rounding (its sums run in another order). Scratch: thread-local (the row pass's output, the
 * squares). */
static int reflect101(int p, int n) {
    if (n == 1) return 0;
    while (p < 0 || p >= n) p = p < 0 ? -p : 2 * (n - 1) - p;
    return p;
}

/* out[i] = sum_t g[t] in[t][i] for i < n: the taps' rows in[t] (an image row shifted by t pixels, or
 * the image rows around an output row), with GCC's vectors of L floats, 4 L outputs at a time in four
 * sums held in registers (four, so that the adds' latency overlaps), then L, then one. One variant per
 * register width, each compiled for its instructions: a vector wider than the target's registers is
 * kept on the stack (the AVX2 clone of a 512-bit body ran 8x slower than OpenCV on a Zen 3 EPYC).
 * Every lane does the same multiplies and adds in the same order (no contraction: -std=c11), so all
 * variants give the same numbers. */
#if defined(__GNUC__)
/* only ever inlined or called within one target, so no vector crosses an ABI (GCC warns at the end) */
#pragma GCC diagnostic ignored "-Wpsabi"
typedef float f16v __attribute__((vector_size(64)));
typedef float f8v __attribute__((vector_size(32)));
typedef float f4v __attribute__((vector_size(16)));
#define TAPS_SUM(NAME, ATTR, VT, L)                                                                     \
    ATTR static void NAME(const float *const *in, const float *g, int taps, float *restrict out, int n) { \
        int i = 0;                                                                                      \
        for (; i + 4 * (L) <= n; i += 4 * (L)) {                                                        \
            VT a0, a1, a2, a3, v;                                                                       \
            memcpy(&v, in[0] + i, sizeof v), a0 = g[0] * v;                                             \
            memcpy(&v, in[0] + i + (L), sizeof v), a1 = g[0] * v;                                       \
            memcpy(&v, in[0] + i + 2 * (L), sizeof v), a2 = g[0] * v;                                   \
            memcpy(&v, in[0] + i + 3 * (L), sizeof v), a3 = g[0] * v;                                   \
            for (int t = 1; t < taps; t++) {                                                            \
                const float *row = in[t] + i;                                                           \
                memcpy(&v, row, sizeof v), a0 += g[t] * v;                                              \
                memcpy(&v, row + (L), sizeof v), a1 += g[t] * v;                                        \
                memcpy(&v, row + 2 * (L), sizeof v), a2 += g[t] * v;                                    \
                memcpy(&v, row + 3 * (L), sizeof v), a3 += g[t] * v;                                    \
            }                                                                                           \
            memcpy(out + i, &a0, sizeof a0);                                                            \
            memcpy(out + i + (L), &a1, sizeof a1);                                                      \
            memcpy(out + i + 2 * (L), &a2, sizeof a2);                                                  \
            memcpy(out + i + 3 * (L), &a3, sizeof a3);                                                  \
        }                                                                                               \
        for (; i + (L) <= n; i += (L)) {                                                                \
            VT acc, v;                                                                                  \
            memcpy(&v, in[0] + i, sizeof v), acc = g[0] * v;                                            \
            for (int t = 1; t < taps; t++) memcpy(&v, in[t] + i, sizeof v), acc += g[t] * v;            \
            memcpy(out + i, &acc, sizeof acc);                                                          \
        }                                                                                               \
        for (; i < n; i++) {                                                                            \
            float acc = g[0] * in[0][i];                                                                \
            for (int t = 1; t < taps; t++) acc += g[t] * in[t][i];                                      \
            out[i] = acc;                                                                               \
        }                                                                                               \
    }
TAPS_SUM(taps_sum_128, , f4v, 4)
#if defined(HAVE_AVX2_PATH)
TAPS_SUM(taps_sum_256, AVX2, f8v, 8)
TAPS_SUM(taps_sum_512, AVX512, f16v, 16)
#endif
#else
static void taps_sum_128(const float *const *in, const float *g, int taps, float *restrict out, int n) {
    for (int i = 0; i < n; i++) {
        float acc = g[0] * in[0][i];
        for (int t = 1; t < taps; t++) acc += g[t] * in[t][i];
        out[i] = acc;
    }
}
#endif

typedef void (*taps_sum_fn)(const float *const *, const float *, int, float *restrict, int);

/* The widest `taps_sum` this CPU runs (AVX-512 unless MVDEPTH_NATIVE_AVX512=0, as the cost volumes). */
static taps_sum_fn taps_sum_for_cpu(void) {
#if defined(HAVE_AVX2_PATH)
    if (avx512_sampling()) return taps_sum_512;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return taps_sum_256;
#endif
    return taps_sum_128;
}

/* Rows a0..a1-1 of src filtered along the rows into dst (row a0 first); pad: (w + 2 r) c floats,
 * rows: 2 r + 1 pointers. */
static void blur_rows(const float *src, float *dst, int a0, int a1, int w, int c, const float *g, int r, float *pad,
                      const float **rows, taps_sum_fn taps_sum) {
    const int n = w * c, taps = 2 * r + 1;
    for (int t = 0; t < taps; t++) rows[t] = pad + (size_t)t * c;
    for (int y = a0; y < a1; y++) {
        const float *row = src + (size_t)y * n;
        memcpy(pad + (size_t)r * c, row, sizeof(float) * (size_t)n);
        for (int x = -r; x < w + r; x += x == -1 ? w + 1 : 1) { /* the mirrored borders */
            const float *from = row + (size_t)reflect101(x, w) * c;
            for (int ch = 0; ch < c; ch++) pad[(x + r) * c + ch] = from[ch];
        }
        taps_sum(rows, g, taps, dst + (size_t)(y - a0) * n, n);
    }
}

/* Rows o0..o1-1 of an image of h rows filtered along the columns into dst (row o0 first), from src
 * holding its rows s0.. (every row the taps reach, mirrored); rows: 2 r + 1 pointers. */
static void blur_cols(const float *src, int s0, float *dst, int o0, int o1, int h, int w, int c, const float *g,
                      int r, const float **rows, taps_sum_fn taps_sum) {
    const int n = w * c, taps = 2 * r + 1;
    for (int y = o0; y < o1; y++) {
        for (int t = 0; t < taps; t++) rows[t] = src + (size_t)(reflect101(y - r + t, h) - s0) * n;
        taps_sum(rows, g, taps, dst + (size_t)(y - o0) * n, n);
    }
}

/* Output rows y0..y1-1 of `contrast.local_contrast` (whole image: 0..h): the local means of the
 * rows within r of them (the rows their second blur reaches), from the row pass of the rows within
 * 2 r; any split into row bands gives the same numbers. */
HOT static int local_contrast(const float *img, float *out, int h, int w, int c, const float *g, int r, float floor_,
                              int y0, int y1) {
    const size_t n = (size_t)w * c;
    const int e0 = y0 - r > 0 ? y0 - r : 0, e1 = y1 + r < h ? y1 + r : h; /* rows whose centred values are needed */
    const int a0 = e0 - r > 0 ? e0 - r : 0, a1 = e1 + r < h ? e1 + r : h; /* rows their means reach */
    const size_t na = (size_t)(a1 - a0) * n, ne = (size_t)(e1 - e0) * n;
    /* rows_blurred: the row pass of the image's rows a0.., then of the squares' rows e0..; centred:
     * rows e0..; squares: rows e0.., then the local variance of rows y0.. */
    float *rows_blurred = scratch(0, (na + (size_t)(w + 2 * r) * c) * sizeof(float));
    float *centred = scratch(1, 2 * ne * sizeof(float));
    const float **taps = malloc(sizeof(float *) * (size_t)(2 * r + 1));
    if (!rows_blurred || !centred || !taps) {
        free(taps);
        return -1;
    }
    float *pad = rows_blurred + na, *squares = centred + ne;
    const taps_sum_fn taps_sum = taps_sum_for_cpu();
    blur_rows(img, rows_blurred, a0, a1, w, c, g, r, pad, taps, taps_sum);
    blur_cols(rows_blurred, a0, centred, e0, e1, h, w, c, g, r, taps, taps_sum); /* the local means */
    const float *img_e = img + (size_t)e0 * n;
    for (size_t i = 0; i < ne; i++) {
        const float d = img_e[i] - centred[i];
        centred[i] = d;
        squares[i] = d * d;
    }
    blur_rows(squares, rows_blurred, 0, e1 - e0, w, c, g, r, pad, taps, taps_sum);
    blur_cols(rows_blurred, e0, squares, y0, y1, h, w, c, g, r, taps, taps_sum); /* the local variance */
    free(taps);
    const size_t no = (size_t)(y1 - y0) * n;
    const float *cen_o = centred + (size_t)(y0 - e0) * n;
    float *out_o = out + (size_t)y0 * n;
    for (size_t i = 0; i < no; i++) {
        const float v = squares[i] > 0.0f ? squares[i] : 0.0f;
        out_o[i] = cen_o[i] / (sqrtf(v) + floor_);
    }
    return 0;
}

static PyObject *py_local_contrast(PyObject *self, PyObject *args) {
    Py_buffer img, out, g;
    int h, w, c, r;
    float floor_;
    (void)self;
    int y0, y1;
    if (!PyArg_ParseTuple(args, "y*w*y*iiiifii", &img, &out, &g, &h, &w, &c, &r, &floor_, &y0, &y1)) return NULL;
    int rc = 0;
    if (h < 1 || w < 1 || c < 1 || r < 0 || y0 < 0 || y1 > h || y0 >= y1) {
        PyErr_SetString(PyExc_ValueError, "local_contrast: bad sizes");
        rc = -2;
    } else if (check_len(&img, (size_t)h * w * c, 4, "img") || check_len(&out, (size_t)h * w * c, 4, "out") ||
               check_len(&g, (size_t)2 * r + 1, 4, "g")) {
        rc = -2;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = local_contrast(img.buf, out.buf, h, w, c, g.buf, r, floor_, y0, y1);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&img);
    PyBuffer_Release(&out);
    PyBuffer_Release(&g);
    return result(rc);
}

static PyMethodDef methods[] = {
    {"sgm_pass", py_sgm_pass, METH_VARARGS,
     "sgm_pass(cost, total, h, w, d, e, p1, p2, backward, mask, accumulate): one raster pass of up to 4 SGM paths"},
    {"pixel_rows", py_pixel_rows, METH_VARARGS,
     "pixel_rows(planes, rows, spreads, d, h, w, e, y0, y1, with_spreads): (D,H,W) -> (P,E) rows, + spreads"},
    {"select_minimum", py_select_minimum, METH_VARARGS,
     "select_minimum(a, b, pos, d, e, p0, p1, with_b): argmin of a (+ b) per row with parabola offset"},
    {"cost_rows", py_cost_rows, METH_VARARGS,
     "cost_rows(ref, padded_meas, homs, out, d, h, w, y0, y1, planes_last): plane-sweep cost of rows y0..y1-1"},
    {"window_sgm_pass", py_window_sgm_pass, METH_VARARGS,
     "window_sgm_pass(cost, lo, total, h, w, k, p1, p2, backward, mask, accumulate): sgm_pass over per-pixel windows"},
    {"window_cost_rows", py_window_cost_rows, METH_VARARGS,
     "window_cost_rows(ref, padded_meas, base, delta, step, lo, out, d, h, w, k, y0, y1): costs of per-pixel plane windows"},
    {"window_select_inv", py_window_select_inv, METH_VARARGS,
     "window_select_inv(total, cost, lo, inv, prior, out, k, d, p0, p1): each window's refined minimum as inverse depth, "
     "or the prior"},
    {"window_planes", py_window_planes, METH_VARARGS,
     "window_planes(prior, xp, order, lo, d, span, p0, p1): first plane of each pixel's window"},
    {"inverse_to_depth", py_inverse_to_depth, METH_VARARGS, "inverse_to_depth(inv, depth, n): float32 1/inv, 0 invalid"},
    {"depth_codes", py_depth_codes, METH_VARARGS, "depth_codes(depth, code, n, scale) -> unfit: uint16 depth codes"},
    {"metric_sums", py_metric_sums, METH_VARARGS,
     "metric_sums(pred, gt, h, w, min, max, cp, delta) -> 12 sums of depth_metrics"},
    {"unseen_frame", py_unseen_frame, METH_VARARGS,
     "unseen_frame(inv, first, last, r0, r1, h, w, hm, wm, tol, seen): z-buffer visibility in one frame"},
    {"fill_background", py_fill_background, METH_VARARGS,
     "fill_background(inv, mask, out, h, w, rank): masked pixels from the rank-th lowest of 8 paths"},
    {"pad_rgb4", py_pad_rgb4, METH_VARARGS,
     "pad_rgb4(src, dst, h, w, before, after): H x W x 3 -> zero-bordered 4-channel pixels"},
    {"local_contrast", py_local_contrast, METH_VARARGS,
     "local_contrast(img, out, g, h, w, c, r, floor, y0, y1): rows y0..y1-1 of (I - G*I) / (sqrt(G*(I - G*I)^2) + floor)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_native", "mvdepth's fused CPU kernels", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__native(void) { return PyModule_Create(&module); }
