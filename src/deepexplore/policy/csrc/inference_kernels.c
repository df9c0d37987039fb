/* Fused CPU kernels of the policy's inference path (deepexplore.policy.native builds and loads them).
 *
 * Why C: one encoder layer's neighbour attention, done with torch's sparse kernels, is an SDDMM,
 * a row softmax and an SpMM, three passes with per-call and per-row costs that dominate the
 * forward pass of a 200-260-node graph (~0.45 ms a layer against ~0.14 ms here). Fused, each
 * node's K neighbour rows are read once while they are in cache. A fused numba kernel was no
 * faster than torch's; here the head reductions are explicit shuffle trees (a plain loop is a
 * 16-add dependency chain) and the exp a polynomial (libm's is a scalar call), which numba
 * cannot express.
 *
 * Portability: only GCC/Clang vector extensions (no intrinsics), so the same source builds for
 * whatever the compiler's -march=native finds. Vectors are VW floats: 16 where the target has
 * AVX-512, else 8 (one AVX2 register; 16-float vectors there split into register pairs whose
 * cross-half shuffles made the kernel slower than torch's). The exp is a branch-free
 * polynomial instead of libm, and the reductions are explicit trees, so the file needs no
 * -ffast-math (which would also switch the whole process to flush-to-zero when the library
 * is loaded).
 *
 * Layout: row i of q, k, v and out is node i's d = heads * dh features, heads contiguous
 * (the (N, d) projections viewed per head); ld* are row strides in floats, so q, k and v may
 * be column blocks of one fused (N, 3d) projection. The Python side passes dh and d that are
 * multiples of 16, so of VW.
 */
#include <stdint.h>
#include <string.h>

#if defined(__AVX512F__)
#define VW 16
#else
#define VW 8
#endif

typedef float vf __attribute__((vector_size(VW * 4), aligned(4)));
typedef int32_t vi __attribute__((vector_size(VW * 4), aligned(4)));

#define KMAX 64          /* neighbour slots per node (the Python side checks) */
#define HMAX 16          /* heads */
#define WMAX (64 / VW)   /* vectors per head: dh <= 64 */

#define SHUF(x, y, ...) __builtin_shuffle((x), (y), (vi){__VA_ARGS__})
#define SHUF1(x, ...) __builtin_shuffle((x), (vi){__VA_ARGS__})
#define SPLAT(c) ((vf){0} + (float)(c))

/* Every lane = *p, one load-broadcast instruction (SPLAT's "0 + x" adds an instruction, as
 * without -ffast-math 0 + x is not x for x = -0). */
static inline vf broadcast(const float *p)
{
    const float x = *p;
#if defined(__AVX512F__)
    return (vf){x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x};
#else
    return (vf){x, x, x, x, x, x, x, x};
#endif
}

static inline vf select_v(vi m, vf a, vf b) { return (vf)(((vi)a & m) | ((vi)b & ~m)); }
static inline vf max_v(vf a, vf b) { return select_v(a > b, a, b); }

#if VW == 16
static const vi LANES = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};
#define SUM4_LANES 4     /* sum4's results sit in lanes 0, 4, 8, 12 */

/* Sums of four vectors, in lanes 0, 4, 8 and 12: 8 shuffles for 4 dot products, where four
 * separate trees take 16 and a plain loop is a 16-add dependency chain. */
static inline vf sum4(vf a, vf b, vf c, vf d)
{
    vf ab = SHUF(a, b, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23)
          + SHUF(a, b, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
    vf cd = SHUF(c, d, 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23)
          + SHUF(c, d, 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
    vf r = SHUF(ab, cd, 0, 1, 2, 3, 8, 9, 10, 11, 16, 17, 18, 19, 24, 25, 26, 27)
         + SHUF(ab, cd, 4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23, 28, 29, 30, 31);
    r += SHUF1(r, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    r += SHUF1(r, 1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14);
    return r;
}

static inline vf halve_sum(vf x) { return x + SHUF1(x, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7); }
static inline vf halve_max(vf x) { return max_v(x, SHUF1(x, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7)); }
#define Q4(x) SHUF1(x, 4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11)
#define Q2(x) SHUF1(x, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13)
#define Q1(x) SHUF1(x, 1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14)
#else
static const vi LANES = {0, 1, 2, 3, 4, 5, 6, 7};
#define SUM4_LANES 2     /* sum4's results sit in lanes 0, 2, 4, 6 */

/* Sums of four vectors, in lanes 0, 2, 4 and 6 (7 shuffles for 4 dot products). */
static inline vf sum4(vf a, vf b, vf c, vf d)
{
    vf ab = SHUF(a, b, 0, 1, 2, 3, 8, 9, 10, 11) + SHUF(a, b, 4, 5, 6, 7, 12, 13, 14, 15);
    vf cd = SHUF(c, d, 0, 1, 2, 3, 8, 9, 10, 11) + SHUF(c, d, 4, 5, 6, 7, 12, 13, 14, 15);
    vf r = SHUF(ab, cd, 0, 1, 4, 5, 8, 9, 12, 13) + SHUF(ab, cd, 2, 3, 6, 7, 10, 11, 14, 15);
    r += SHUF1(r, 1, 0, 3, 2, 5, 4, 7, 6);
    return r;
}

static inline vf halve_sum(vf x) { return x; }
static inline vf halve_max(vf x) { return x; }
#define Q4(x) SHUF1(x, 4, 5, 6, 7, 0, 1, 2, 3)
#define Q2(x) SHUF1(x, 2, 3, 0, 1, 6, 7, 4, 5)
#define Q1(x) SHUF1(x, 1, 0, 3, 2, 5, 4, 7, 6)
#endif

static inline float sum1(vf x)
{
    x = halve_sum(x);
    x += Q4(x);
    x += Q2(x);
    x += Q1(x);
    return x[0];
}

static inline float max1(vf x)
{
    x = halve_max(x);
    x = max_v(x, Q4(x));
    x = max_v(x, Q2(x));
    x = max_v(x, Q1(x));
    return x[0];
}

/* exp(x) for x <= 0, relative error < 3e-7 (Cephes expf): n = round(x / ln 2), a degree-5
 * polynomial on the remainder, 2^n from the exponent bits. Below -87 it returns exp(-87). */
static inline vf exp_nonpositive(vf x)
{
    x = max_v(x, SPLAT(-87.f));
    /* float -> int conversion truncates towards zero, which for y - 0.5 <= -0.5 is round(y) */
    vi n = __builtin_convertvector(x * SPLAT(1.44269504088896341f) - SPLAT(0.5f), vi);
    vf fn = __builtin_convertvector(n, vf);
    vf r = x - fn * SPLAT(0.693359375f) - fn * SPLAT(-2.12194440e-4f);
    vf p = SPLAT(1.9875691500e-4f);
    p = p * r + SPLAT(1.3981999507e-3f);
    p = p * r + SPLAT(8.3334519073e-3f);
    p = p * r + SPLAT(4.1665795894e-2f);
    p = p * r + SPLAT(1.6666665459e-1f);
    p = p * r + SPLAT(5.0000001201e-1f);
    p = p * r * r + r + SPLAT(1.f);
    return p * (vf)((n + 127) << 23);
}

/* One node: softmax over its real neighbours of q_i . k_j * scale, per head, times v_j.
 * W: vectors per head (dh = VW W); always inlined so that each caller's constant
 * heads and W unroll the loops. Rows are read through the (4-byte aligned) vector type. */
static inline __attribute__((always_inline)) void
attend_node(int64_t i, const float *q, int64_t ldq, const float *k, int64_t ldk, const float *v, int64_t ldv,
            const int32_t *nbr, const uint8_t *mask, int64_t kk, const int64_t heads, const int64_t W,
            float scale, float *out, int64_t ldo)
{
    float s[HMAX][KMAX] __attribute__((aligned(64)));
    int32_t idx[KMAX];
    const vi lane = LANES;
    int64_t m = 0;
    for (int64_t j = 0; j < kk; j++) {  /* the real neighbours, in slot order */
        idx[m] = nbr[i * kk + j];
        m += mask[i * kk + j] != 0;
    }
    float *oi = out + i * ldo;
    if (m == 0) {  /* no real neighbour (a padded node): it attends to itself */
        memcpy(oi, v + i * ldv, (size_t)(heads * W * VW) * sizeof(float));
        return;
    }
    const vf *qv = (const vf *)(q + i * ldq);
    for (int64_t j = 0; j < m; j++) {
        const vf *kv = (const vf *)(k + (int64_t)idx[j] * ldk);
        int64_t h = 0;
        for (; h + 4 <= heads; h += 4) {
            vf p0 = qv[h * W] * kv[h * W], p1 = qv[(h + 1) * W] * kv[(h + 1) * W];
            vf p2 = qv[(h + 2) * W] * kv[(h + 2) * W], p3 = qv[(h + 3) * W] * kv[(h + 3) * W];
            for (int64_t w = 1; w < W; w++) {
                p0 += qv[h * W + w] * kv[h * W + w];
                p1 += qv[(h + 1) * W + w] * kv[(h + 1) * W + w];
                p2 += qv[(h + 2) * W + w] * kv[(h + 2) * W + w];
                p3 += qv[(h + 3) * W + w] * kv[(h + 3) * W + w];
            }
            vf r = sum4(p0, p1, p2, p3);
            s[h][j] = r[0];
            s[h + 1][j] = r[SUM4_LANES];
            s[h + 2][j] = r[2 * SUM4_LANES];
            s[h + 3][j] = r[3 * SUM4_LANES];
        }
        for (; h < heads; h++) {
            vf p = qv[h * W] * kv[h * W];
            for (int64_t w = 1; w < W; w++) p += qv[h * W + w] * kv[h * W + w];
            s[h][j] = sum1(p);
        }
    }
    const int64_t chunks = (m + VW - 1) / VW;
    vf acc[HMAX * WMAX];
    for (int64_t h = 0; h < heads; h++) {
        vf *sh = (vf *)s[h];
        vf top = SPLAT(-3.0e38f);
        for (int64_t c = 0; c < chunks; c++) {
            vi live = (lane + (int32_t)(VW * c)) < (int32_t)m;
            sh[c] = select_v(live, sh[c] * scale, SPLAT(-3.0e38f));
            top = max_v(top, sh[c]);
        }
        const float mx = max1(top);
        vf total = SPLAT(0.f);
        for (int64_t c = 0; c < chunks; c++) {
            vi live = (lane + (int32_t)(VW * c)) < (int32_t)m;
            sh[c] = select_v(live, exp_nonpositive(sh[c] - mx), SPLAT(0.f));
            total += sh[c];
        }
        const float inv = 1.f / sum1(total);
        for (int64_t c = 0; c < chunks; c++) sh[c] *= inv;
        for (int64_t w = 0; w < W; w++) acc[h * W + w] = SPLAT(0.f);
    }
    for (int64_t j = 0; j < m; j++) {
        const vf *vv = (const vf *)(v + (int64_t)idx[j] * ldv);
        for (int64_t h = 0; h < heads; h++)
            for (int64_t w = 0; w < W; w++) acc[h * W + w] += s[h][j] * vv[h * W + w];
    }
    vf *ov = (vf *)oi;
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
    if (dh % 16 != 0 || dh > 64 || dh <= 0 || heads > HMAX || heads <= 0 || kk > KMAX || kk < 0) return -1;
    const int64_t W = dh / VW;
    if (dh == 16 && heads == 4) {
        for (int64_t i = 0; i < n; i++)
            attend_node(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, 4, 16 / VW, scale, out, ldo);
    } else if (dh == 16 && heads == 8) {
        for (int64_t i = 0; i < n; i++)
            attend_node(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, 8, 16 / VW, scale, out, ldo);
    } else {
        for (int64_t i = 0; i < n; i++) attend_node(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, heads, W, scale, out, ldo);
    }
    return 0;
}

/* One row's mean and 1/std (two-pass variance, like torch). */
static inline __attribute__((always_inline)) void
row_moments(const vf *xv, int64_t W, float inv_d, float eps, float *mean, float *rstd)
{
    vf acc = xv[0];
    for (int64_t w = 1; w < W; w++) acc += xv[w];
    const float mu = sum1(acc) * inv_d;
    vf c = xv[0] - mu;
    vf sq = c * c;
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
    const int64_t W = d / VW;
    const float inv_d = 1.f / (float)d;
    const vf *g = (const vf *)weight, *b = (const vf *)bias;
    int64_t i = 0;
    for (; i + 4 <= n; i += 4) {
        float mean[4], rstd[4];
        for (int64_t r = 0; r < 4; r++) row_moments((const vf *)(x + (i + r) * ldx), W, inv_d, eps, &mean[r], &rstd[r]);
        for (int64_t r = 0; r < 4; r++) {
            const vf *xv = (const vf *)(x + (i + r) * ldx);
            vf *ov = (vf *)(out + (i + r) * ldo);
            for (int64_t w = 0; w < W; w++) ov[w] = (xv[w] - mean[r]) * rstd[r] * g[w] + b[w];
        }
    }
    for (; i < n; i++) {
        float mean, rstd;
        const vf *xv = (const vf *)(x + i * ldx);
        vf *ov = (vf *)(out + i * ldo);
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
    const int64_t W = d / VW;
    for (int64_t bi = 0; bi < batch; bi++) {
        const float *mb = mem + bi * n * d;
        const vf *qv = (const vf *)(qk + bi * heads * d);
        const uint8_t *mk = mask + bi * n;
        float top[HMAX], total[HMAX];
        for (int64_t h = 0; h < heads; h++) top[h] = -3.0e38f;
        int64_t live = 0;
        for (int64_t j = 0; j < n; j++) {
            if (!mk[j]) continue;
            live++;
            const vf *mv = (const vf *)(mb + j * d);
            for (int64_t h = 0; h < heads; h++) {
                vf p = mv[0] * qv[h * W];
                for (int64_t w = 1; w < W; w++) p += mv[w] * qv[h * W + w];
                const float sc = sum1(p) * scale;
                scores[j * heads + h] = sc;
                top[h] = sc > top[h] ? sc : top[h];
            }
        }
        vf *ov = (vf *)(out + bi * heads * d);
        for (int64_t t = 0; t < heads * W; t++) ov[t] = SPLAT(0.f);
        if (live == 0) continue;
        for (int64_t h = 0; h < heads; h++) total[h] = 0.f;
        for (int64_t j = 0; j < n; j++) {
            if (!mk[j]) continue;
            const vf *mv = (const vf *)(mb + j * d);
            for (int64_t h = 0; h < heads; h++) {
                vf e = exp_nonpositive(SPLAT(scores[j * heads + h] - top[h]));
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

/* ---------------------------------------------------------------------------------------------
 * Matrix products and the fused encoder.
 *
 * Why not MKL: at these sizes (a few hundred rows times 64-512) MKL runs at 65-80 GFLOP/s on
 * one core, and this register-blocked product is about as fast; what a whole encoder layer in
 * one call saves is the ~10 torch calls and Python steps around each layer's four products.
 *
 * Weights are packed once (deepexplore.policy.native.pack_panels) as panels of NR = 2 VW
 * columns: panel p holds columns [p NR, (p + 1) NR) of the (k, m) right operand, row after row,
 * so the micro-kernel reads NR contiguous floats per step of k. It keeps an MR x NR block of
 * the output in registers (AVX2: 12 accumulators, two weight vectors and a broadcast of the
 * 16 registers), and the products' epilogues add the bias, the ReLU or the residual in place.
 */
#define NR (2 * VW)
#define MR 6

/* rows (<= MR) x NR block of c (+)= a (rows, k) . panel (k, NR) [+ bias], then [ReLU]. */
static inline __attribute__((always_inline)) void
micro_kernel(const float *a, int64_t lda, const float *panel, int64_t k, const int rows, const float *bias,
             int relu, int accumulate, float *c, int64_t ldc)
{
    vf acc0[MR], acc1[MR];
    for (int r = 0; r < rows; r++) {
        acc0[r] = SPLAT(0.f);
        acc1[r] = SPLAT(0.f);
    }
    const vf *b = (const vf *)panel;
    for (int64_t p = 0; p < k; p++) {
        const vf b0 = b[2 * p], b1 = b[2 * p + 1];
        for (int r = 0; r < rows; r++) {
            const vf ar = broadcast(a + r * lda + p);
            acc0[r] += ar * b0;
            acc1[r] += ar * b1;
        }
    }
    for (int r = 0; r < rows; r++) {
        vf *cv = (vf *)(c + r * ldc);
        vf v0 = acc0[r], v1 = acc1[r];
        if (bias) {
            v0 += ((const vf *)bias)[0];
            v1 += ((const vf *)bias)[1];
        }
        if (accumulate) {
            v0 += cv[0];
            v1 += cv[1];
        }
        if (relu) {
            v0 = max_v(v0, SPLAT(0.f));
            v1 = max_v(v1, SPLAT(0.f));
        }
        cv[0] = v0;
        cv[1] = v1;
    }
}

/* c (n, m) = a (n, k) . B [+ bias (m)] [ReLU], or c += ... with accumulate; B packed as panels
 * (pack_panels), m a multiple of NR. */
static void gemm_panels(const float *a, int64_t lda, int64_t n, int64_t k, const float *packed, int64_t m,
                        const float *bias, int relu, int accumulate, float *c, int64_t ldc)
{
    for (int64_t j = 0; j < m; j += NR) {
        const float *panel = packed + j * k;
        const float *bj = bias ? bias + j : 0;
        int64_t i = 0;
        for (; i + MR <= n; i += MR)
            micro_kernel(a + i * lda, lda, panel, k, MR, bj, relu, accumulate, c + i * ldc + j, ldc);
        const float *ai = a + i * lda;
        float *ci = c + i * ldc + j;
        switch (n - i) {  /* constant row counts, so each tail keeps its accumulators in registers */
        case 5: micro_kernel(ai, lda, panel, k, 5, bj, relu, accumulate, ci, ldc); break;
        case 4: micro_kernel(ai, lda, panel, k, 4, bj, relu, accumulate, ci, ldc); break;
        case 3: micro_kernel(ai, lda, panel, k, 3, bj, relu, accumulate, ci, ldc); break;
        case 2: micro_kernel(ai, lda, panel, k, 2, bj, relu, accumulate, ci, ldc); break;
        case 1: micro_kernel(ai, lda, panel, k, 1, bj, relu, accumulate, ci, ldc); break;
        default: break;
        }
    }
}

/* The panel width the packed weights must have (NR floats). */
int panel_width(void) { return NR; }

/* gemm_panels for the Python side (tests, and products outside the encoder); returns -1 when m is
 * not a multiple of NR. */
int gemm_packed(const float *a, int64_t lda, int64_t n, int64_t k, const float *packed, int64_t m,
                const float *bias, int relu, int accumulate, float *c, int64_t ldc)
{
    if (m % NR != 0 || m <= 0 || k <= 0 || n < 0) return -1;
    gemm_panels(a, lda, n, k, packed, m, bias, relu, accumulate, c, ldc);
    return 0;
}

/* Pre-LayerNorm encoder layers on the residual stream x (n, d), in place:
 *   x += attention(LN1(x) Wqkv) Wout;  x += ReLU(LN2(x) W1 + b1) W2 + b2
 * weights: 10 pointers per layer (ln1 weight, ln1 bias, Wqkv packed (d, 3d), Wout packed
 * (d, d), ln2 weight, ln2 bias, W1 packed (d, ff), b1, W2 packed (ff, d), b2), eps: 2 per layer.
 * scratch: n (5 d + ff) floats. nbr/mask as neighbour_attention's. Requires d and ff multiples of
 * NR and neighbour_attention's limits; returns -1 (x untouched) otherwise. */
int encode_layers(float *x, int64_t n, int64_t d, int64_t ff, int64_t n_layers, const float *const *weights,
                  const float *eps, const int32_t *nbr, const uint8_t *mask, int64_t kk, int64_t heads, float scale,
                  float *scratch)
{
    const int64_t dh = heads > 0 ? d / heads : 0;
    if (d % NR != 0 || ff % NR != 0 || d > 1024 || heads <= 0 || heads > HMAX || dh * heads != d || dh % 16 != 0
        || dh > 64 || kk > KMAX || kk < 0 || n_layers < 0)
        return -1;
    float *h = scratch, *qkv = h + n * d, *o = qkv + n * 3 * d, *f = o + n * d;
    for (int64_t l = 0; l < n_layers; l++) {
        const float *const *w = weights + 10 * l;
        layer_norm(x, d, w[0], w[1], n, d, eps[2 * l], h, d);
        gemm_panels(h, d, n, d, w[2], 3 * d, 0, 0, 0, qkv, 3 * d);
        neighbour_attention(qkv, 3 * d, qkv + d, 3 * d, qkv + 2 * d, 3 * d, nbr, mask, n, kk, heads, dh, scale, o, d);
        gemm_panels(o, d, n, d, w[3], d, 0, 0, 1, x, d);
        layer_norm(x, d, w[4], w[5], n, d, eps[2 * l + 1], h, d);
        gemm_panels(h, d, n, d, w[6], ff, w[7], 1, 0, f, ff);
        gemm_panels(f, ff, n, ff, w[8], d, w[9], 0, 1, x, d);
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * The neighbour attention's backward pass, for training on the CPU.
 *
 * torch's version is two SpMMs with the transposed pattern, an SDDMM and a row softmax's
 * backward, each a pass over the whole pattern with its own index arithmetic; here each node's
 * K neighbour rows are read once for all of it. The softmax weights are recomputed from q and k
 * (one more pass of dot products, cheaper than storing and re-reading them). Single-threaded,
 * so the scatters into gk and gv need no atomics.
 */

/* s[h][j] = a_h . rows[idx[j]]_h for the m rows idx, heads of W vectors each. */
static inline __attribute__((always_inline)) void
head_dots(const vf *a, const float *rows, int64_t ld, const int32_t *idx, int64_t m, const int64_t heads,
          const int64_t W, float s[HMAX][KMAX])
{
    for (int64_t j = 0; j < m; j++) {
        const vf *r = (const vf *)(rows + (int64_t)idx[j] * ld);
        for (int64_t h = 0; h < heads; h++) {
            vf p = a[h * W] * r[h * W];
            for (int64_t w = 1; w < W; w++) p += a[h * W + w] * r[h * W + w];
            s[h][j] = sum1(p);
        }
    }
}

static inline __attribute__((always_inline)) void
attend_node_backward(int64_t i, const float *q, int64_t ldq, const float *k, int64_t ldk, const float *v,
                     int64_t ldv, const int32_t *nbr, const uint8_t *mask, int64_t kk, const int64_t heads,
                     const int64_t W, float scale, const float *g, int64_t ldg, float *gq, int64_t ldgq,
                     float *gk, int64_t ldgk, float *gv, int64_t ldgv)
{
    float w[HMAX][KMAX], gw[HMAX][KMAX];
    int32_t idx[KMAX];
    int64_t m = 0;
    for (int64_t j = 0; j < kk; j++) {
        idx[m] = nbr[i * kk + j];
        m += mask[i * kk + j] != 0;
    }
    const int64_t d = heads * W;
    const vf *gi = (const vf *)(g + i * ldg);
    vf *gqi = (vf *)(gq + i * ldgq);
    if (m == 0) {  /* the node attended to itself: out_i = v_i */
        vf *gvi = (vf *)(gv + i * ldgv);
        for (int64_t t = 0; t < d; t++) {
            gvi[t] += gi[t];
            gqi[t] = SPLAT(0.f);
        }
        return;
    }
    const vf *qi = (const vf *)(q + i * ldq);
    head_dots(qi, k, ldk, idx, m, heads, W, w);
    head_dots(gi, v, ldv, idx, m, heads, W, gw);
    for (int64_t h = 0; h < heads; h++) {
        float top = -3.0e38f;
        for (int64_t j = 0; j < m; j++) {
            w[h][j] *= scale;
            top = w[h][j] > top ? w[h][j] : top;
        }
        float total = 0.f;
        for (int64_t j = 0; j < m; j++) {
            w[h][j] = exp_nonpositive(SPLAT(w[h][j] - top))[0];
            total += w[h][j];
        }
        const float inv = 1.f / total;
        float dot = 0.f;  /* sum_j w_j gw_j */
        for (int64_t j = 0; j < m; j++) {
            w[h][j] *= inv;
            dot += w[h][j] * gw[h][j];
        }
        for (int64_t j = 0; j < m; j++) gw[h][j] = w[h][j] * (gw[h][j] - dot) * scale;  /* d score */
    }
    vf acc[HMAX * WMAX];
    for (int64_t t = 0; t < d; t++) acc[t] = SPLAT(0.f);
    for (int64_t j = 0; j < m; j++) {
        const vf *kj = (const vf *)(k + (int64_t)idx[j] * ldk);
        vf *gkj = (vf *)(gk + (int64_t)idx[j] * ldgk);
        vf *gvj = (vf *)(gv + (int64_t)idx[j] * ldgv);
        for (int64_t h = 0; h < heads; h++) {
            const float ds = gw[h][j], wj = w[h][j];
            for (int64_t t = h * W; t < (h + 1) * W; t++) {
                acc[t] += ds * kj[t];
                gkj[t] += ds * qi[t];
                gvj[t] += wj * gi[t];
            }
        }
    }
    for (int64_t t = 0; t < d; t++) gqi[t] = acc[t];
}

/* Gradients of neighbour_attention's output: gq (written), gk and gv (added to: the caller
 * zeroes them), for the output's gradient g (n, heads*dh). Arguments and limits as
 * neighbour_attention's; returns -1 (nothing written) when a size is out of range. */
int neighbour_attention_backward(const float *q, int64_t ldq, const float *k, int64_t ldk, const float *v,
                                 int64_t ldv, const int32_t *nbr, const uint8_t *mask, int64_t n, int64_t kk,
                                 int64_t heads, int64_t dh, float scale, const float *g, int64_t ldg, float *gq,
                                 int64_t ldgq, float *gk, int64_t ldgk, float *gv, int64_t ldgv)
{
    if (dh % 16 != 0 || dh > 64 || dh <= 0 || heads > HMAX || heads <= 0 || kk > KMAX || kk < 0) return -1;
    const int64_t W = dh / VW;
    if (dh == 16 && heads == 4) {
        for (int64_t i = 0; i < n; i++)
            attend_node_backward(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, 4, 16 / VW, scale, g, ldg, gq, ldgq, gk,
                                 ldgk, gv, ldgv);
    } else if (dh == 16 && heads == 8) {
        for (int64_t i = 0; i < n; i++)
            attend_node_backward(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, 8, 16 / VW, scale, g, ldg, gq, ldgq, gk,
                                 ldgk, gv, ldgv);
    } else {
        for (int64_t i = 0; i < n; i++)
            attend_node_backward(i, q, ldq, k, ldk, v, ldv, nbr, mask, kk, heads, W, scale, g, ldg, gq, ldgq, gk,
                                 ldgk, gv, ldgv);
    }
    return 0;
}
