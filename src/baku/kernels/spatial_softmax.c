/* Spatial softmax of bf16 channels-last keypoint maps (see baku/models/resnet_film.py, SpatialSoftmax).
 *
 * x: [N, HW, K] (channels-last [N, K, H, W]); gx, gy: [HW] pixel coordinates in [-1, 1].
 * Forward: out[n, k] = (sum_p a_p gx_p, sum_p a_p gy_p), a = softmax over p of x[n, :, k], fp32.
 * Saves the per-(n, k) max and 1/sum so the backward recomputes a_p in one pass:
 *   dL/dx_p = a_p ((gx_p - Ex) dEx + (gy_p - Ey) dEy).
 * Images [n0, n1) per call, one per OpenMP iteration, as in norm_act.c. */
#include "common.h"

void baku_spatial_softmax_fwd(const uint16_t *x, const float *gx, const float *gy, float *out, float *mx,
                              float *inv, int64_t n0, int64_t n1, int64_t hw, int k) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        float m[MAXC], s[MAXC], sx[MAXC], sy[MAXC];
        const uint16_t *xn = x + n * hw * k;
        for (int j = 0; j < k; j++) { m[j] = -INFINITY; s[j] = sx[j] = sy[j] = 0.f; }
        for (int64_t p = 0; p < hw; p++) {
            const uint16_t *row = xn + p * k;
            for (int j = 0; j < k; j++) { float v = bf2f(row[j]); m[j] = v > m[j] ? v : m[j]; }
        }
        for (int64_t p = 0; p < hw; p++) {
            const uint16_t *row = xn + p * k;
            float px = gx[p], py = gy[p];
            for (int j = 0; j < k; j++) {
                float e = exp_nonpos(bf2f(row[j]) - m[j]);
                s[j] += e;
                sx[j] += e * px;
                sy[j] += e * py;
            }
        }
        for (int j = 0; j < k; j++) {
            float is = 1.f / s[j];
            out[(n * k + j) * 2] = sx[j] * is;
            out[(n * k + j) * 2 + 1] = sy[j] * is;
            mx[n * k + j] = m[j];
            inv[n * k + j] = is;
        }
    }
}

void baku_spatial_softmax_bwd(const float *dout, const uint16_t *x, const float *gx, const float *gy,
                              const float *out, const float *mx, const float *inv, uint16_t *dx, int64_t n0,
                              int64_t n1, int64_t hw, int k) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        float ex[MAXC], ey[MAXC], dex[MAXC], dey[MAXC];
        const uint16_t *xn = x + n * hw * k;
        uint16_t *dn = dx + n * hw * k;
        const float *m = mx + n * k, *is = inv + n * k;
        for (int j = 0; j < k; j++) {
            ex[j] = out[(n * k + j) * 2];
            ey[j] = out[(n * k + j) * 2 + 1];
            dex[j] = dout[(n * k + j) * 2];
            dey[j] = dout[(n * k + j) * 2 + 1];
        }
        for (int64_t p = 0; p < hw; p++) {
            const uint16_t *row = xn + p * k;
            uint16_t *drow = dn + p * k;
            float px = gx[p], py = gy[p];
            for (int j = 0; j < k; j++) {
                float a = exp_nonpos(bf2f(row[j]) - m[j]) * is[j];
                drow[j] = f2bf(a * ((px - ex[j]) * dex[j] + (py - ey[j]) * dey[j]));
            }
        }
    }
}
