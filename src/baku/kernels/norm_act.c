/* Fused GroupNorm kernels for bf16 channels-last activations on CPU (see baku/kernels/__init__.py).
 *
 * Tensors are channels-last: image n, pixel p, channel c is element (n * HW + p) * C + c. bf16 is
 * stored as uint16. All arithmetic is fp32; only loads and stores are bf16 (round to nearest even).
 * Each call handles images [n0, n1), one image per OpenMP iteration (see PARALLEL_FOR in common.h).
 * Everything for one image is done before the next, which keeps an image's maps (128-512 KiB) in L2
 * between the passes over them.
 *
 *   gn_act:        y = fs * act(GN(x) + r) + fb    act = ReLU or identity; r, fs, fb optional
 *   gn_pool_relu:  y = ReLU(MaxPool3x3/2, pad 1 (GN(x)))   the ResNet stem after its convolution
 *
 * Backward passes recompute the forward's intermediates from x instead of saving them.
 */
#include "common.h"

/* 1 if built with OpenMP (the kernels then split images across threads themselves). */
int baku_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

/* Per-(image, group) mean and 1/sqrt(var + eps) of one image's [HW, C] map. Channel sums are taken
 * around the channel's first value (no cancellation when |mean| >> std), then merged per group with
 * the parallel-variance formula. */
INLINE void group_stats(const uint16_t *restrict x, int64_t hw, const int c, int g, float eps, float *mean,
                        float *rstd) {
    float k[MAXC], s1[MAXC], s2[MAXC];
    for (int j = 0; j < c; j++) { k[j] = bf2f(x[j]); s1[j] = 0.f; s2[j] = 0.f; }
    for (int64_t p = 0; p < hw; p++) {
        const uint16_t *row = x + p * c;
        for (int j = 0; j < c; j++) {
            float d = bf2f(row[j]) - k[j];
            s1[j] += d;
            s2[j] += d * d;
        }
    }
    int cg = c / g;
    for (int gi = 0; gi < g; gi++) {
        double m = 0.0, m2 = 0.0;
        for (int j = gi * cg; j < (gi + 1) * cg; j++) m += k[j] + (double)s1[j] / hw;
        m /= cg;
        for (int j = gi * cg; j < (gi + 1) * cg; j++) {
            double mc = k[j] + (double)s1[j] / hw;
            m2 += (double)s2[j] - (double)s1[j] * s1[j] / hw + hw * (mc - m) * (mc - m);
        }
        double var = m2 / ((double)hw * cg);
        if (var < 0) var = 0;
        mean[gi] = (float)m;
        rstd[gi] = (float)(1.0 / sqrt(var + eps));
    }
}

/* x_hat = x * ka + kb per channel. */
INLINE void norm_coefs(const float *mean, const float *rstd, const int c, int g, float *ka, float *kb) {
    int cg = c / g;
    for (int j = 0; j < c; j++) { ka[j] = rstd[j / cg]; kb[j] = -mean[j / cg] * rstd[j / cg]; }
}

/* GroupNorm's input gradient from the per-channel sums sg = sum d, sgx = sum d * x_hat of the gradient
 * d reaching its output: dx = rstd * (w * d - mean_g(w * d) - x_hat * mean_g(w * d * x_hat)), written
 * as dx = ca * d + cb * x + cc per channel. */
INLINE void dx_coefs(const float *w, const float *sg, const float *sgx, const float *ka, const float *kb, int64_t hw,
                     const int c, int g, float *ca, float *cb, float *cc) {
    int cg = c / g;
    for (int gi = 0; gi < g; gi++) {
        double sa = 0.0, sb = 0.0;
        for (int j = gi * cg; j < (gi + 1) * cg; j++) { sa += (double)w[j] * sg[j]; sb += (double)w[j] * sgx[j]; }
        float am = (float)(sa / ((double)hw * cg)), bm = (float)(sb / ((double)hw * cg));
        for (int j = gi * cg; j < (gi + 1) * cg; j++) {
            float rs = ka[j];
            ca[j] = rs * w[j];
            cb[j] = -rs * bm * ka[j];
            cc[j] = -rs * am - rs * bm * kb[j];
        }
    }
}

/* Calls BODY with C a compile-time constant for the channel counts the encoder has (64, 128), so that
 * the channel loops unroll and per-channel accumulators stay in registers; any other C still works. */
#define WITH_CHANNELS(c, ...)                           \
    do {                                                \
        if ((c) == 64) {                                \
            enum { C = 64 };                            \
            __VA_ARGS__;                                \
        } else if ((c) == 128) {                        \
            enum { C = 128 };                           \
            __VA_ARGS__;                                \
        } else {                                        \
            const int C = (c);                          \
            __VA_ARGS__;                                \
        }                                               \
    } while (0)

INLINE void gn_act_fwd_image(const uint16_t *restrict x, const uint16_t *restrict r, const float *restrict w,
                             const float *restrict b, const float *fs, const float *fb, uint16_t *restrict y,
                             float *mean, float *rstd, int64_t hw, const int c, int g, float eps, const int has_r,
                             const int relu) {
    float sc[MAXC], sh[MAXC], fsc[MAXC], fbc[MAXC], ka[MAXC], kb[MAXC];
    group_stats(x, hw, c, g, eps, mean, rstd);
    norm_coefs(mean, rstd, c, g, ka, kb);
    for (int j = 0; j < c; j++) {
        sc[j] = ka[j] * w[j];
        sh[j] = kb[j] * w[j] + b[j];
        fsc[j] = fs ? fs[j] : 1.f;
        fbc[j] = fb ? fb[j] : 0.f;
    }
    for (int64_t p = 0; p < hw; p++) {
        const uint16_t *xr = x + p * c, *rr = has_r ? r + p * c : x;
        uint16_t *yr = y + p * c;
        for (int j = 0; j < c; j++) {
            float z = bf2f(xr[j]) * sc[j] + sh[j];
            if (has_r) z += bf2f(rr[j]);
            if (relu) z = RELU(z);
            yr[j] = f2bf(z * fsc[j] + fbc[j]);
        }
    }
}

void baku_gn_act_fwd(const uint16_t *x, const uint16_t *r, const float *w, const float *b, const float *fs,
                     const float *fb, uint16_t *y, float *mean, float *rstd, int64_t n0, int64_t n1, int64_t hw,
                     int c, int g, float eps, int relu) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        int64_t off = n * hw * c;
        const uint16_t *xn = x + off, *rn = r ? r + off : NULL;
        const float *fsn = fs ? fs + n * c : NULL, *fbn = fb ? fb + n * c : NULL;
        float *mn = mean + n * g, *rs = rstd + n * g;
#define FWD(HR, RL) gn_act_fwd_image(xn, rn, w, b, fsn, fbn, y + off, mn, rs, hw, C, g, eps, HR, RL)
        WITH_CHANNELS(c, switch ((r != NULL) * 2 + (relu != 0)) {
            case 0: FWD(0, 0); break;
            case 1: FWD(0, 1); break;
            case 2: FWD(1, 0); break;
            default: FWD(1, 1); break;
        });
#undef FWD
    }
}

/* One image of the backward. Called with constant flags so that each combination compiles to its own
 * branch-free, vectorized loops. */
INLINE void gn_act_bwd_image(const uint16_t *restrict dy, const uint16_t *restrict x, const uint16_t *restrict r,
                             const float *restrict w, const float *restrict b, const float *restrict fsc,
                             const float *restrict ka, const float *restrict kb, uint16_t *restrict dx,
                             uint16_t *restrict dr, float *restrict dw_p, float *restrict db_p,
                             float *restrict dfs_p, float *restrict dfb_p, int64_t hw, const int c, int g,
                             const int has_r, const int has_fs, const int relu, const int write_dr) {
    float sg[MAXC], sgx[MAXC], sfs[MAXC], sfb[MAXC], ca[MAXC], cb[MAXC], cc[MAXC];
    for (int j = 0; j < c; j++) sg[j] = sgx[j] = sfs[j] = sfb[j] = 0.f;
    for (int64_t p = 0; p < hw; p++) {
        const uint16_t *xr = x + p * c, *dyr = dy + p * c, *rr = has_r ? r + p * c : x;
        uint16_t *drr = write_dr ? dr + p * c : dx;
        for (int j = 0; j < c; j++) {
            float h = bf2f(xr[j]) * ka[j] + kb[j];
            float z = h * w[j] + b[j];
            if (has_r) z += bf2f(rr[j]);
            float dv = bf2f(dyr[j]);
            if (has_fs) {
                sfs[j] += dv * (relu ? RELU(z) : z);
                sfb[j] += dv;
                dv *= fsc[j];
            }
            if (relu) dv = z > 0.f ? dv : 0.f;
            sg[j] += dv;
            sgx[j] += dv * h;
            if (write_dr) drr[j] = f2bf(dv);
        }
    }
    dx_coefs(w, sg, sgx, ka, kb, hw, c, g, ca, cb, cc);
    for (int64_t p = 0; p < hw; p++) {
        const uint16_t *xr = x + p * c, *dyr = dy + p * c, *rr = has_r ? r + p * c : x;
        uint16_t *dxr = dx + p * c;
        for (int j = 0; j < c; j++) {
            float xv = bf2f(xr[j]);
            float z = (xv * ka[j] + kb[j]) * w[j] + b[j];
            if (has_r) z += bf2f(rr[j]);
            float dv = bf2f(dyr[j]);
            if (has_fs) dv *= fsc[j];
            if (relu) dv = z > 0.f ? dv : 0.f;
            dxr[j] = f2bf(ca[j] * dv + cb[j] * xv + cc[j]);
        }
    }
    for (int j = 0; j < c; j++) {
        dw_p[j] = sgx[j];
        db_p[j] = sg[j];
        if (has_fs) { dfs_p[j] = sfs[j]; dfb_p[j] = sfb[j]; }
    }
}

/* Outputs: dx, dr (= gradient reaching r, if r), and per-image sums [N, C]: dw_p = sum d * x_hat,
 * db_p = sum d, dfs_p = sum dy * act, dfb_p = sum dy (the last two if fs). */
void baku_gn_act_bwd(const uint16_t *dy, const uint16_t *x, const uint16_t *r, const float *w, const float *b,
                     const float *fs, const float *mean, const float *rstd, uint16_t *dx, uint16_t *dr,
                     float *dw_p, float *db_p, float *dfs_p, float *dfb_p, int64_t n0, int64_t n1, int64_t hw,
                     int c, int g, int relu) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        float ka[MAXC], kb[MAXC], fsc[MAXC];
        int64_t off = n * hw * c;
        norm_coefs(mean + n * g, rstd + n * g, c, g, ka, kb);
        for (int j = 0; j < c; j++) fsc[j] = fs ? fs[n * c + j] : 1.f;
        const uint16_t *dyn = dy + off, *xn = x + off, *rn = r ? r + off : NULL;
        uint16_t *dxn = dx + off, *drn = dr ? dr + off : NULL;
        float *dwn = dw_p + n * c, *dbn = db_p + n * c;
        float *dfsn = fs ? dfs_p + n * c : NULL, *dfbn = fs ? dfb_p + n * c : NULL;
#define BWD(HR, HF, RL) \
    gn_act_bwd_image(dyn, xn, rn, w, b, fsc, ka, kb, dxn, drn, dwn, dbn, dfsn, dfbn, hw, C, g, HR, HF, RL, HR)
        /* The encoder's combinations get constant flags; any other runs the generic loop (same result,
         * slower), which keeps the compile at a few seconds. */
        int has_r = r != NULL, has_fs = fs != NULL, rl = relu != 0;
        WITH_CHANNELS(c, switch (has_r * 4 + has_fs * 2 + rl) {
            case 0: BWD(0, 0, 0); break; /* downsample GroupNorm */
            case 1: BWD(0, 0, 1); break; /* GN -> ReLU */
            case 5: BWD(1, 0, 1); break; /* GN -> + residual -> ReLU (FiLM off) */
            case 7: BWD(1, 1, 1); break; /* GN -> + residual -> ReLU -> FiLM */
            default: BWD(has_r, has_fs, rl); break;
        });
#undef BWD
    }
}

static inline int64_t pool_out(int64_t size) { return (size + 2 - 3) / 2 + 1; }

/* Runs the body (the variadic argument) for each in-bounds tap of output pixel (i, jx)'s 3x3 window,
 * in torch's scan order, with OFF = the tap's pixel offset and K = its window position 0..8. A macro,
 * not a function filling an array of taps: with two fixed 3-trip loops gcc keeps K a constant and
 * vectorizes the body's channel loop; the array version measured 10x slower. */
#define FOR_EACH_TAP(i, jx, h, wd, OFF, K, ...)                        \
    for (int kh_ = 0; kh_ < 3; kh_++) {                                 \
        int64_t ih_ = 2 * (i) - 1 + kh_;                                \
        if (ih_ < 0 || ih_ >= (h)) continue;                            \
        for (int kw_ = 0; kw_ < 3; kw_++) {                             \
            int64_t iw_ = 2 * (jx) - 1 + kw_;                           \
            if (iw_ < 0 || iw_ >= (wd)) continue;                       \
            const int64_t OFF = ih_ * (wd) + iw_;                       \
            const uint8_t K = (uint8_t)(kh_ * 3 + kw_);                 \
            __VA_ARGS__                                                 \
        }                                                               \
    }

/* idx: uint8 [N, OH, OW, C], the window position 0..8 (row-major) of each maximum; first maximum wins,
 * scanning rows then columns, as torch's max_pool2d does. */
INLINE void pool_fwd_image(const uint16_t *restrict x, const float *restrict w, const float *restrict b,
                           uint16_t *restrict y, uint8_t *restrict idx, float *mean, float *rstd, int64_t h,
                           int64_t wd, const int c, int g, float eps) {
    float sc[MAXC], sh[MAXC], ka[MAXC], kb[MAXC], best[MAXC];
    uint8_t bi[MAXC];
    int64_t oh = pool_out(h), ow = pool_out(wd);
    group_stats(x, h * wd, c, g, eps, mean, rstd);
    norm_coefs(mean, rstd, c, g, ka, kb);
    for (int j = 0; j < c; j++) { sc[j] = ka[j] * w[j]; sh[j] = kb[j] * w[j] + b[j]; }
    for (int64_t i = 0; i < oh; i++) {
        for (int64_t jx = 0; jx < ow; jx++) {
            for (int j = 0; j < c; j++) { best[j] = -INFINITY; bi[j] = 0; }
            FOR_EACH_TAP(i, jx, h, wd, off, k, {
                const uint16_t *row = x + off * c;
                for (int j = 0; j < c; j++) {
                    float v = bf2f(row[j]) * sc[j] + sh[j];
                    int take = v > best[j] || isnan(v);
                    best[j] = take ? v : best[j];
                    bi[j] = take ? k : bi[j];
                }
            })
            int64_t o = (i * ow + jx) * c;
            for (int j = 0; j < c; j++) { y[o + j] = f2bf(RELU(best[j])); idx[o + j] = bi[j]; }
        }
    }
}

void baku_gn_pool_relu_fwd(const uint16_t *x, const float *w, const float *b, uint16_t *y, uint8_t *idx,
                           float *mean, float *rstd, int64_t n0, int64_t n1, int64_t h, int64_t wd, int c, int g,
                           float eps) {
    int64_t out = pool_out(h) * pool_out(wd) * c;
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++)
        WITH_CHANNELS(c, pool_fwd_image(x + n * h * wd * c, w, b, y + n * out, idx + n * out, mean + n * g,
                                        rstd + n * g, h, wd, C, g, eps));
}

/* scratch: fp32 [H, W, C], the pooled gradient scattered back to full size. */
INLINE void pool_bwd_image(const uint16_t *restrict dy, const uint16_t *restrict x, const uint8_t *restrict idx,
                           const float *restrict w, const float *restrict b, const float *mean, const float *rstd,
                           uint16_t *restrict dx, float *dw_p, float *db_p, float *restrict scratch, int64_t h,
                           int64_t wd, const int c, int g) {
    float ka[MAXC], kb[MAXC], sg[MAXC], sgx[MAXC], xa[MAXC], d[MAXC], ca[MAXC], cb[MAXC], cc[MAXC];
    int64_t oh = pool_out(h), ow = pool_out(wd), hw = h * wd;
    norm_coefs(mean, rstd, c, g, ka, kb);
    memset(scratch, 0, sizeof(float) * hw * c);
    for (int j = 0; j < c; j++) sg[j] = sgx[j] = xa[j] = 0.f;
    for (int64_t i = 0; i < oh; i++) {
        for (int64_t jx = 0; jx < ow; jx++) {
            int64_t o = (i * ow + jx) * c;
            const uint8_t *bi = idx + o;
            FOR_EACH_TAP(i, jx, h, wd, off, k, {
                const uint16_t *row = x + off * c;
                for (int j = 0; j < c; j++) xa[j] = bi[j] == k ? bf2f(row[j]) : xa[j];
            })
            for (int j = 0; j < c; j++) {
                float hh = xa[j] * ka[j] + kb[j];
                float z = hh * w[j] + b[j];
                float dv = z > 0.f ? bf2f(dy[o + j]) : 0.f;
                d[j] = dv;
                sg[j] += dv;
                sgx[j] += dv * hh;
            }
            FOR_EACH_TAP(i, jx, h, wd, off, k, {
                float *srow = scratch + off * c;
                for (int j = 0; j < c; j++) srow[j] += bi[j] == k ? d[j] : 0.f;
            })
        }
    }
    dx_coefs(w, sg, sgx, ka, kb, hw, c, g, ca, cb, cc);
    for (int64_t p = 0; p < hw; p++) {
        const uint16_t *xr = x + p * c;
        const float *sr = scratch + p * c;
        uint16_t *dr = dx + p * c;
        for (int j = 0; j < c; j++) dr[j] = f2bf(ca[j] * sr[j] + cb[j] * bf2f(xr[j]) + cc[j]);
    }
    for (int j = 0; j < c; j++) { dw_p[j] = sgx[j]; db_p[j] = sg[j]; }
}

/* Returns 0, or 1 if a scratch image cannot be allocated. */
int baku_gn_pool_relu_bwd(const uint16_t *dy, const uint16_t *x, const uint8_t *idx, const float *w,
                          const float *b, const float *mean, const float *rstd, uint16_t *dx, float *dw_p,
                          float *db_p, int64_t n0, int64_t n1, int64_t h, int64_t wd, int c, int g) {
    int64_t hw = h * wd, out = pool_out(h) * pool_out(wd) * c;
    int failed = 0;
#ifdef _OPENMP
#pragma omp parallel reduction(| : failed)
#endif
    {
        float *scratch = malloc(sizeof(float) * hw * c); /* one per thread */
        failed = scratch == NULL;
#ifdef _OPENMP
#pragma omp for schedule(static)
#endif
        for (int64_t n = n0; n < n1; n++)
            if (scratch)
                WITH_CHANNELS(c, pool_bwd_image(dy + n * out, x + n * hw * c, idx + n * out, w, b, mean + n * g,
                                                rstd + n * g, dx + n * hw * c, dw_p + n * c, db_p + n * c, scratch,
                                                h, wd, C, g));
        free(scratch);
    }
    return failed;
}
