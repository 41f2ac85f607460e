/* Fused GroupNorm kernels for bf16 and fp32 channels-last activations on CPU (see baku/kernels/__init__.py).
 *
 * Tensors are channels-last: image n, pixel p, channel c is element (n * HW + p) * C + c. bf16 is
 * stored as uint16. All arithmetic is fp32; in the bf16 kernels only loads and stores are bf16 (round
 * to nearest even, in plain integer code: no avx512_bf16 instruction is needed).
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

#ifndef BAKU_ONLY_F32 /* once in a library built from one unit per type */
/* 1 if built with OpenMP (the kernels then split images across threads themselves). */
int baku_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}
#endif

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

/* The kernels themselves, once per element type (see instantiate.h): *_bf16 for bf16 autocast
 * training, *_f32 for fp32 training. */
#define BODY "norm_act_body.h"
#include "instantiate.h"
