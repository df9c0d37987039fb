/* Fused CPU kernels of the policy's inference path (deepexplore.policy.native builds and loads them).
 *
 * Why C: one encoder layer's neighbour attention, done with torch's sparse kernels, is an SDDMM,
 * a row softmax and an SpMM, three passes with per-call and per-row costs that dominate the
 * forward pass of a 200-260-node graph (~0.45 ms a layer against ~0.14 ms here). Fused, each
 * node's K neighbour rows are read once while they are in cache. numba did not get there: its
 * 16-lane head reductions compiled to serial add chains and its exp to scalar calls.
 *
 * Portability: only GCC/Clang vector extensions (no intrinsics), so the same source builds for
 * whatever the compiler's -march=native finds (AVX-512, AVX2, NEON ...). The exp is a
 * branch-free polynomial instead of libm, and the reductions are explicit trees, so the file
 * needs no -ffast-math (which would also switch the whole process to flush-to-zero when the
 * library is loaded).
 *
 * Layout: row i of q, k, v and out is node i's d = heads * dh features, heads contiguous
 * (the (N, d) projections viewed per head); ld* are row strides in floats, so q, k and v may
 * be column blocks of one fused (N, 3d) projection.
 */
#include <stdint.h>
#include <string.h>

typedef float v16 __attribute__((vector_size(64), aligned(4)));
typedef int32_t i16v __attribute__((vector_size(64), aligned(4)));

#define KMAX 64    /* neighbour slots per node (the Python side checks) */
#define HMAX 16    /* heads */
#define WMAX 4     /* 16-float blocks per head: dh <= 64 */

#define SHUF(x, y, ...) __builtin_shuffle((x), (y), (i16v){__VA_ARGS__})
#define SPLAT(c) ((v16){c, c, c, c, c, c, c, c, c, c, c, c, c, c, c, c})

static inline v16 select16(i16v m, v16 a, v16 b) { return (v16)(((i16v)a & m) | ((i16v)b & ~m)); }
static inline v16 max16(v16 a, v16 b) { return select16(a > b, a, b); }

/* Sums of four vectors, in lanes 0, 4, 8 and 12: 8 shuffles for 4 dot products, where four
 * separate trees take 16 and a plain loop is a 16-add dependency chain. */
static inline v16 sum4(v16 a, v16 b, v16 c, v16 d)
{
    v16 ab = SHUF(a, b, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23)
           + SHUF(a, b, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
    v16 cd = SHUF(c, d, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23)
           + SHUF(c, d, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
    v16 r = SHUF(ab, cd, 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27)
          + SHUF(ab, cd, 4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29, 30, 31);
    r += SHUF(r, r, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    r += SHUF(r, r, 1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14);
    return r;
}

static inline float sum1(v16 x)
{
    x += SHUF(x, x, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7);
    x += SHUF(x, x, 4, 5, 6, 7, 0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3);
    x += SHUF(x, x, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1);
    x += SHUF(x, x, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0);
    return x[0];
}

static inline float max1(v16 x)
{
    x = max16(x, SHUF(x, x, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7));
    x = max16(x, SHUF(x, x, 4, 5, 6, 7, 0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3));
    x = max16(x, SHUF(x, x, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1));
    x = max16(x, SHUF(x, x, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0));
    return x[0];
}

/* exp(x) for x <= 0, relative error < 3e-7 (Cephes expf): n = round(x / ln 2), a degree-5
 * polynomial on the remainder, 2^n from the exponent bits. Below -87 it returns exp(-87). */
static inline v16 exp_nonpositive(v16 x)
{
    x = max16(x, SPLAT(-87.f));
    /* float -> int conversion truncates towards zero, which for y - 0.5 <= -0.5 is round(y) */
    i16v n = __builtin_convertvector(x * SPLAT(1.44269504088896341f) - SPLAT(0.5f), i16v);
    v16 fn = __builtin_convertvector(n, v16);
    v16 r = x - fn * SPLAT(0.693359375f) - fn * SPLAT(-2.12194440e-4f);
    v16 p = SPLAT(1.9875691500e-4f);
    p = p * r + SPLAT(1.3981999507e-3f);
    p = p * r + SPLAT(8.3334519073e-3f);
    p = p * r + SPLAT(4.1665795894e-2f);
    p = p * r + SPLAT(1.6666665459e-1f);
    p = p * r + SPLAT(5.0000001201e-1f);
    p = p * r * r + r + SPLAT(1.f);
    return p * (v16)((n + 127) << 23);
}

/* One node: softmax over its real neighbours of q_i . k_j * scale, per head, times v_j.
 * W: 16-float blocks per head (dh = 16 W); always inlined so that each caller's constant
 * heads and W unroll the loops. Rows are read through the (4-byte aligned) vector type. */
static inline __attribute__((always_inline)) void
attend_node(int64_t i, const float *q, int64_t ldq, const float *k, int64_t ldk, const float *v, int64_t ldv,
            const int32_t *nbr, const uint8_t *mask, int64_t kk, const int64_t heads, const int64_t W,
            float scale, float *out, int64_t ldo)
{
    float s[HMAX][KMAX] __attribute__((aligned(64)));
    int32_t idx[KMAX];
    const i16v lane = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};
    int64_t m = 0;
    for (int64_t j = 0; j < kk; j++) {  /* the real neighbours, in slot order */
        idx[m] = nbr[i * kk + j];
        m += mask[i * kk + j] != 0;
    }
    float *oi = out + i * ldo;
    if (m == 0) {  /* no real neighbour (a padded node): it attends to itself */
        memcpy(oi, v + i * ldv, (size_t)(heads * W * 16) * sizeof(float));
        return;
    }
    const v16 *qv = (const v16 *)(q + i * ldq);
    for (int64_t j = 0; j < m; j++) {
        const v16 *kv = (const v16 *)(k + (int64_t)idx[j] * ldk);
        int64_t h = 0;
        for (; h + 4 <= heads; h += 4) {
            v16 p0 = qv[h * W] * kv[h * W], p1 = qv[(h + 1) * W] * kv[(h + 1) * W];
            v16 p2 = qv[(h + 2) * W] * kv[(h + 2) * W], p3 = qv[(h + 3) * W] * kv[(h + 3) * W];
            for (int64_t w = 1; w < W; w++) {
                p0 += qv[h * W + w] * kv[h * W + w];
                p1 += qv[(h + 1) * W + w] * kv[(h + 1) * W + w];
                p2 += qv[(h + 2) * W + w] * kv[(h + 2) * W + w];
                p3 += qv[(h + 3) * W + w] * kv[(h + 3) * W + w];
            }
            v16 r = sum4(p0, p1, p2, p3);
            s[h][j] = r[0];
            s[h + 1][j] = r[4];
            s[h + 2][j] = r[8];
            s[h + 3][j] = r[12];
        }
        for (; h < heads; h++) {
            v16 p = qv[h * W] * kv[h * W];
            for (int64_t w = 1; w < W; w++) p += qv[h * W + w] * kv[h * W + w];
            s[h][j] = sum1(p);
        }
    }
    const int64_t chunks = (m + 15) / 16;
    v16 acc[HMAX * WMAX];
    for (int64_t h = 0; h < heads; h++) {
        v16 *sh = (v16 *)s[h];
        v16 top = SPLAT(-3.0e38f);
        for (int64_t c = 0; c < chunks; c++) {
            i16v live = (lane + (int32_t)(16 * c)) < (int32_t)m;
            sh[c] = select16(live, sh[c] * scale, SPLAT(-3.0e38f));
            top = max16(top, sh[c]);
        }
        const float mx = max1(top);
        v16 total = SPLAT(0.f);
        for (int64_t c = 0; c < chunks; c++) {
            i16v live = (lane + (int32_t)(16 * c)) < (int32_t)m;
            sh[c] = select16(live, exp_nonpositive(sh[c] - mx), SPLAT(0.f));
            total += sh[c];
        }
        const float inv = 1.f / sum1(total);
        for (int64_t c = 0; c < chunks; c++) sh[c] *= inv;
        for (int64_t w = 0; w < W; w++) acc[h * W + w] = SPLAT(0.f);
    }
    for (int64_t j = 0; j < m; j++) {
        const v16 *vv = (const v16 *)(v + (int64_t)idx[j] * ldv);
        for (int64_t h = 0; h < heads; h++)
            for (int64_t w = 0; w < W; w++) acc[h * W + w] += s[h][j] * vv[h * W + w];
    }
    v16 *ov = (v16 *)oi;
    for (int64_t t = 0; t < heads * W; t++) ov[t] = acc[t];
}

/* out (n, heads*dh) = neighbour attention of n nodes. nbr/mask (n, kk): row i's neighbour
 * node indices (into the same n rows) and whether each slot is real. Requires dh % 16 == 0,
 * dh <= 64, heads <= 16, kk <= 64; returns 0, or -1 (nothing written) when a size is out of
 * range. The common shapes get their own instantiation (constant trip counts unroll). */
int neighbour_attention(const float *q, int64_t ldq, const float *k, int64_t ldk, const float *v, int64_t ldv,
                        const int32_t *nbr, const uint8_t *mask, int64_t n, int64_t kk, int64_t heads,
                        int64_t dh, float scale, float *out, int64_t ldo)
{
    if (dh % 16 != 0 || dh > 16 * WMAX || dh <= 0 || heads > HMAX || heads <= 0 || kk > KMAX || kk < 0) return -1;
    const int64_t W = dh / 16;
    if (W == 1 && heads == 4) {
        for (int64_t i = 0; i < n; i++) attend_node(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, 4, 1, scale, out, ldo);
    } else if (W == 1 && heads == 8) {
        for (int64_t i = 0; i < n; i++) attend_node(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, 8, 1, scale, out, ldo);
    } else {
        for (int64_t i = 0; i < n; i++) attend_node(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, heads, W, scale, out, ldo);
    }
    return 0;
}

/* One row's mean and 1/std (two-pass variance, like torch). */
static inline __attribute__((always_inline)) void
row_moments(const v16 *xv, int64_t W, float inv_d, float eps, float *mean, float *rstd)
{
    v16 acc = xv[0];
    for (int64_t w = 1; w < W; w++) acc += xv[w];
    const float mu = sum1(acc) * inv_d;
    v16 c = xv[0] - mu;
    v16 sq = c * c;
    for (int64_t w = 1; w < W; w++) {
        c = xv[w] - mu;
        sq += c * c;
    }
    *mean = mu;
    *rstd = 1.f / __builtin_sqrtf(sum1(sq) * inv_d + eps);
}

/* out = LayerNorm(x) * weight + bias over rows of d floats. Rows go four at a time: one row's
 * moments are a ~150-cycle chain of reductions, a divide and a square root, which four
 * independent rows overlap. Requires d % 16 == 0 and d <= 1024; returns -1 otherwise. */
int layer_norm(const float *x, int64_t ldx, const float *weight, const float *bias, int64_t n, int64_t d,
               float eps, float *out, int64_t ldo)
{
    if (d % 16 != 0 || d <= 0 || d > 1024) return -1;
    const int64_t W = d / 16;
    const float inv_d = 1.f / (float)d;
    const v16 *g = (const v16 *)weight, *b = (const v16 *)bias;
    int64_t i = 0;
    for (; i + 4 <= n; i += 4) {
        float mean[4], rstd[4];
        for (int64_t r = 0; r < 4; r++) row_moments((const v16 *)(x + (i + r) * ldx), W, inv_d, eps, &mean[r], &rstd[r]);
        for (int64_t r = 0; r < 4; r++) {
            const v16 *xv = (const v16 *)(x + (i + r) * ldx);
            v16 *ov = (v16 *)(out + (i + r) * ldo);
            for (int64_t w = 0; w < W; w++) ov[w] = (xv[w] - mean[r]) * rstd[r] * g[w] + b[w];
        }
    }
    for (; i < n; i++) {
        float mean, rstd;
        const v16 *xv = (const v16 *)(x + i * ldx);
        v16 *ov = (v16 *)(out + i * ldo);
        row_moments(xv, W, inv_d, eps, &mean, &rstd);
        for (int64_t w = 0; w < W; w++) ov[w] = (xv[w] - mean) * rstd * g[w] + b[w];
    }
    return 0;
}

/* The decoder's pooling: for each graph b and head h, softmax over the real nodes n of
 * mem[b, n] . qk[b, h] * scale, and out[b, h] = sum_n w[b, n, h] mem[b, n]. mem (B*N, d) rows,
 * qk (B, H, d), mask (B, N) bool, out (B, H, d), scores a (N, H) scratch. Heads see all of d
 * (the key projection is folded into qk). A graph without a real node gets zeros. Requires
 * d % 16 == 0, d <= 1024 and heads <= 16; returns -1 otherwise. */
int pool_attention(const float *mem, const float *qk, const uint8_t *mask, int64_t batch, int64_t n, int64_t d,
                   int64_t heads, float scale, float *scores, float *out)
{
    if (d % 16 != 0 || d <= 0 || d > 1024 || heads <= 0 || heads > HMAX) return -1;
    const int64_t W = d / 16;
    for (int64_t bi = 0; bi < batch; bi++) {
        const float *mb = mem + bi * n * d;
        const v16 *qv = (const v16 *)(qk + bi * heads * d);
        const uint8_t *mk = mask + bi * n;
        float top[HMAX], total[HMAX];
        for (int64_t h = 0; h < heads; h++) top[h] = -3.0e38f;
        int64_t live = 0;
        for (int64_t j = 0; j < n; j++) {
            if (!mk[j]) continue;
            live++;
            const v16 *mv = (const v16 *)(mb + j * d);
            for (int64_t h = 0; h < heads; h++) {
                v16 p = mv[0] * qv[h * W];
                for (int64_t w = 1; w < W; w++) p += mv[w] * qv[h * W + w];
                const float sc = sum1(p) * scale;
                scores[j * heads + h] = sc;
                top[h] = sc > top[h] ? sc : top[h];
            }
        }
        v16 *ov = (v16 *)(out + bi * heads * d);
        for (int64_t t = 0; t < heads * W; t++) ov[t] = SPLAT(0.f);
        if (live == 0) continue;
        for (int64_t h = 0; h < heads; h++) total[h] = 0.f;
        for (int64_t j = 0; j < n; j++) {
            if (!mk[j]) continue;
            const v16 *mv = (const v16 *)(mb + j * d);
            for (int64_t h = 0; h < heads; h++) {
                v16 e = exp_nonpositive(SPLAT(scores[j * heads + h] - top[h]));
                total[h] += e[0];
                for (int64_t w = 0; w < W; w++) ov[h * W + w] += e[0] * mv[w];
            }
        }
        for (int64_t h = 0; h < heads; h++) {
            const float inv = 1.f / total[h];
            for (int64_t w = 0; w < W; w++) ov[h * W + w] *= inv;
        }
    }
    return 0;
}
