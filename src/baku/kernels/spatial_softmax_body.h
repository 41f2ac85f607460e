/* The spatial softmax kernels' bodies for one element type (ELEM, LD, ST, NAME: see instantiate.h);
 * spatial_softmax.c includes this once per type. No include guard: included twice. */

void NAME(baku_spatial_softmax_fwd)(const ELEM *x, const float *gx, const float *gy, float *out, float *mx,
                              float *inv, int64_t n0, int64_t n1, int64_t hw, int k) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        float m[MAXC], s[MAXC], sx[MAXC], sy[MAXC];
        const ELEM *xn = x + n * hw * k;
        for (int j = 0; j < k; j++) { m[j] = -INFINITY; s[j] = sx[j] = sy[j] = 0.f; }
        for (int64_t p = 0; p < hw; p++) {
            const ELEM *row = xn + p * k;
            for (int j = 0; j < k; j++) { float v = LD(row[j]); m[j] = v > m[j] ? v : m[j]; }
        }
        for (int64_t p = 0; p < hw; p++) {
            const ELEM *row = xn + p * k;
            float px = gx[p], py = gy[p];
            for (int j = 0; j < k; j++) {
                float e = exp_nonpos(LD(row[j]) - m[j]);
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

void NAME(baku_spatial_softmax_bwd)(const float *dout, const ELEM *x, const float *gx, const float *gy,
                              const float *out, const float *mx, const float *inv, ELEM *dx, int64_t n0,
                              int64_t n1, int64_t hw, int k) {
    PARALLEL_FOR
    for (int64_t n = n0; n < n1; n++) {
        float ex[MAXC], ey[MAXC], dex[MAXC], dey[MAXC];
        const ELEM *xn = x + n * hw * k;
        ELEM *dn = dx + n * hw * k;
        const float *m = mx + n * k, *is = inv + n * k;
        for (int j = 0; j < k; j++) {
            ex[j] = out[(n * k + j) * 2];
            ey[j] = out[(n * k + j) * 2 + 1];
            dex[j] = dout[(n * k + j) * 2];
            dey[j] = dout[(n * k + j) * 2 + 1];
        }
        for (int64_t p = 0; p < hw; p++) {
            const ELEM *row = xn + p * k;
            ELEM *drow = dn + p * k;
            float px = gx[p], py = gy[p];
            for (int j = 0; j < k; j++) {
                float a = exp_nonpos(LD(row[j]) - m[j]) * is[j];
                drow[j] = ST(a * ((px - ex[j]) * dex[j] + (py - ey[j]) * dey[j]));
            }
        }
    }
}
