/* The fused GroupNorm kernels' bodies for one element type (ELEM, LD, ST, NAME: see instantiate.h);
 * norm_act.c compiles them once for bf16 and once for fp32. Arithmetic is fp32 either way; only loads
 * and stores differ. No include guard. */
/* Per-(image, group) mean and 1/sqrt(var + eps) of one image's [HW, C] map. Channel sums are taken
 * around the channel's first value (no cancellation when |mean| >> std), then merged per group with
 * the parallel-variance formula. */
INLINE void NAME(group_stats)(const ELEM *restrict x, int64_t hw, const int c, int g, float eps, float *mean,
                        float *rstd) {
    float k[MAXC], s1[MAXC], s2[MAXC];
    for (int j = 0; j < c; j++) { k[j] = LD(x[j]); s1[j] = 0.f; s2[j] = 0.f; }
    for (int64_t p = 0; p < hw; p++) {
        const ELEM *row = x + p * c;
        for (int j = 0; j < c; j++) {
            float d = LD(row[j]) - k[j];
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

INLINE void NAME(gn_act_fwd_image)(const ELEM *restrict x, const ELEM *restrict r, const float *restrict w,
                             const float *restrict b, const float *fs, const float *fb, ELEM *restrict y,
                             float *mean, float *rstd, int64_t hw, const int c, int g, float eps, const int has_r,
                             const int relu) {
    float sc[MAXC], sh[MAXC], fsc[MAXC], fbc[MAXC], ka[MAXC], kb[MAXC];
    NAME(group_stats)(x, hw, c, g, eps, mean, rstd);
    norm_coefs(mean, rstd, c, g, ka, kb);
    for (int j = 0; j < c; j++) {
        sc[j] = ka[j] * w[j];
        sh[j] = kb[j] * w[j] + b[j];
        fsc[j] = fs ? fs[j] : 1.f;
        fbc[j] = fb ? fb[j] : 0.f;
    }
    for (int64_t p = 0; p < hw; p++) {
        const ELEM *xr = x + p * c, *rr = has_r ? r + p * c : x;
        ELEM *yr = y + p * c;
        for (int j = 0; j < c; j++) {
            float z = LD(xr[j]) * sc[j] + sh[j];
            if (has_r) z += LD(rr[j]);
            if (relu) z = RELU(z);
            yr[j] = ST(z * fsc[j] + fbc[j]);
        }
    }
}

void NAME(baku_gn_act_fwd)(const ELEM *x, const ELEM *r, const float *w, const float *b, const float *fs,
                     const float *fb, ELEM *y, float *mean, float *rstd, int64_t n0, int64_t n1, int64_t hw,
                     int c, int g, float eps, int relu) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        int64_t off = n * hw * c;
        const ELEM *xn = x + off, *rn = r ? r + off : NULL;
        const float *fsn = fs ? fs + n * c : NULL, *fbn = fb ? fb + n * c : NULL;
        float *mn = mean + n * g, *rs = rstd + n * g;
#define FWD(HR, RL) NAME(gn_act_fwd_image)(xn, rn, w, b, fsn, fbn, y + off, mn, rs, hw, C, g, eps, HR, RL)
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
INLINE void NAME(gn_act_bwd_image)(const ELEM *restrict dy, const ELEM *restrict x, const ELEM *restrict r,
                             const float *restrict w, const float *restrict b, const float *restrict fsc,
                             const float *restrict ka, const float *restrict kb, ELEM *restrict dx,
                             ELEM *restrict dr, float *restrict dw_p, float *restrict db_p,
                             float *restrict dfs_p, float *restrict dfb_p, int64_t hw, const int c, int g,
                             const int has_r, const int has_fs, const int relu, const int write_dr) {
    float sg[MAXC], sgx[MAXC], sfs[MAXC], sfb[MAXC], ca[MAXC], cb[MAXC], cc[MAXC];
    for (int j = 0; j < c; j++) sg[j] = sgx[j] = sfs[j] = sfb[j] = 0.f;
    for (int64_t p = 0; p < hw; p++) {
        const ELEM *xr = x + p * c, *dyr = dy + p * c, *rr = has_r ? r + p * c : x;
        ELEM *drr = write_dr ? dr + p * c : dx;
        for (int j = 0; j < c; j++) {
            float h = LD(xr[j]) * ka[j] + kb[j];
            float z = h * w[j] + b[j];
            if (has_r) z += LD(rr[j]);
            float dv = LD(dyr[j]);
            if (has_fs) {
                sfs[j] += dv * (relu ? RELU(z) : z);
                sfb[j] += dv;
                dv *= fsc[j];
            }
            if (relu) dv = z > 0.f ? dv : 0.f;
            sg[j] += dv;
            sgx[j] += dv * h;
            if (write_dr) drr[j] = ST(dv);
        }
    }
    dx_coefs(w, sg, sgx, ka, kb, hw, c, g, ca, cb, cc);
    for (int64_t p = 0; p < hw; p++) {
        const ELEM *xr = x + p * c, *dyr = dy + p * c, *rr = has_r ? r + p * c : x;
        ELEM *dxr = dx + p * c;
        for (int j = 0; j < c; j++) {
            float xv = LD(xr[j]);
            float z = (xv * ka[j] + kb[j]) * w[j] + b[j];
            if (has_r) z += LD(rr[j]);
            float dv = LD(dyr[j]);
            if (has_fs) dv *= fsc[j];
            if (relu) dv = z > 0.f ? dv : 0.f;
            dxr[j] = ST(ca[j] * dv + cb[j] * xv + cc[j]);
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
void NAME(baku_gn_act_bwd)(const ELEM *dy, const ELEM *x, const ELEM *r, const float *w, const float *b,
                     const float *fs, const float *mean, const float *rstd, ELEM *dx, ELEM *dr,
                     float *dw_p, float *db_p, float *dfs_p, float *dfb_p, int64_t n0, int64_t n1, int64_t hw,
                     int c, int g, int relu) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        float ka[MAXC], kb[MAXC], fsc[MAXC];
        int64_t off = n * hw * c;
        norm_coefs(mean + n * g, rstd + n * g, c, g, ka, kb);
        for (int j = 0; j < c; j++) fsc[j] = fs ? fs[n * c + j] : 1.f;
        const ELEM *dyn = dy + off, *xn = x + off, *rn = r ? r + off : NULL;
        ELEM *dxn = dx + off, *drn = dr ? dr + off : NULL;
        float *dwn = dw_p + n * c, *dbn = db_p + n * c;
        float *dfsn = fs ? dfs_p + n * c : NULL, *dfbn = fs ? dfb_p + n * c : NULL;
#define BWD(HR, HF, RL) \
    NAME(gn_act_bwd_image)(dyn, xn, rn, w, b, fsc, ka, kb, dxn, drn, dwn, dbn, dfsn, dfbn, hw, C, g, HR, HF, RL, HR)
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

/* idx: uint8 [N, OH, OW, C], the window position 0..8 (row-major) of each maximum; first maximum wins,
 * scanning rows then columns, as torch's max_pool2d does. */
INLINE void NAME(pool_fwd_image)(const ELEM *restrict x, const float *restrict w, const float *restrict b,
                           ELEM *restrict y, uint8_t *restrict idx, float *mean, float *rstd, int64_t h,
                           int64_t wd, const int c, int g, float eps) {
    float sc[MAXC], sh[MAXC], ka[MAXC], kb[MAXC], best[MAXC];
    uint8_t bi[MAXC];
    int64_t oh = pool_out(h), ow = pool_out(wd);
    NAME(group_stats)(x, h * wd, c, g, eps, mean, rstd);
    norm_coefs(mean, rstd, c, g, ka, kb);
    for (int j = 0; j < c; j++) { sc[j] = ka[j] * w[j]; sh[j] = kb[j] * w[j] + b[j]; }
    for (int64_t i = 0; i < oh; i++) {
        for (int64_t jx = 0; jx < ow; jx++) {
            for (int j = 0; j < c; j++) { best[j] = -INFINITY; bi[j] = 0; }
            FOR_EACH_TAP(i, jx, h, wd, off, k, {
                const ELEM *row = x + off * c;
                for (int j = 0; j < c; j++) {
                    float v = LD(row[j]) * sc[j] + sh[j];
                    int take = v > best[j] || isnan(v);
                    best[j] = take ? v : best[j];
                    bi[j] = take ? k : bi[j];
                }
            })
            int64_t o = (i * ow + jx) * c;
            for (int j = 0; j < c; j++) { y[o + j] = ST(RELU(best[j])); idx[o + j] = bi[j]; }
        }
    }
}

void NAME(baku_gn_pool_relu_fwd)(const ELEM *x, const float *w, const float *b, ELEM *y, uint8_t *idx,
                           float *mean, float *rstd, int64_t n0, int64_t n1, int64_t h, int64_t wd, int c, int g,
                           float eps) {
    int64_t out = pool_out(h) * pool_out(wd) * c;
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++)
        WITH_CHANNELS(c, NAME(pool_fwd_image)(x + n * h * wd * c, w, b, y + n * out, idx + n * out, mean + n * g,
                                        rstd + n * g, h, wd, C, g, eps));
}

/* scratch: fp32 [H, W, C], the pooled gradient scattered back to full size. */
INLINE void NAME(pool_bwd_image)(const ELEM *restrict dy, const ELEM *restrict x, const uint8_t *restrict idx,
                           const float *restrict w, const float *restrict b, const float *mean, const float *rstd,
                           ELEM *restrict dx, float *dw_p, float *db_p, float *restrict scratch, int64_t h,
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
                const ELEM *row = x + off * c;
                for (int j = 0; j < c; j++) xa[j] = bi[j] == k ? LD(row[j]) : xa[j];
            })
            for (int j = 0; j < c; j++) {
                float hh = xa[j] * ka[j] + kb[j];
                float z = hh * w[j] + b[j];
                float dv = z > 0.f ? LD(dy[o + j]) : 0.f;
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
        const ELEM *xr = x + p * c;
        const float *sr = scratch + p * c;
        ELEM *dr = dx + p * c;
        for (int j = 0; j < c; j++) dr[j] = ST(ca[j] * sr[j] + cb[j] * LD(xr[j]) + cc[j]);
    }
    for (int j = 0; j < c; j++) { dw_p[j] = sgx[j]; db_p[j] = sg[j]; }
}

/* Returns 0, or 1 if a scratch image cannot be allocated. */
int NAME(baku_gn_pool_relu_bwd)(const ELEM *dy, const ELEM *x, const uint8_t *idx, const float *w,
                          const float *b, const float *mean, const float *rstd, ELEM *dx, float *dw_p,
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
                WITH_CHANNELS(c, NAME(pool_bwd_image)(dy + n * out, x + n * hw * c, idx + n * out, w, b, mean + n * g,
                                                rstd + n * g, dx + n * hw * c, dw_p + n * c, db_p + n * c, scratch,
                                                h, wd, C, g));
        free(scratch);
    }
    return failed;
}

