/* Shared by the fused encoder kernels: bf16 <-> fp32, a vectorizable ReLU and exp. */
#ifndef BAKU_KERNELS_COMMON_H
#define BAKU_KERNELS_COMMON_H

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MAXC 1024

/* Images are independent: one per iteration of the OpenMP loop. Built with -fopenmp the library links
 * libgomp.so.1, which the dynamic loader resolves to the copy torch already loaded, so these loops run
 * on torch's own intra-op threads (torch.set_num_threads applies; no second pool competes for the
 * cores). Without OpenMP, the Python side splits the images across threads instead. */
#ifdef _OPENMP
#define PARALLEL_FOR _Pragma("omp parallel for schedule(static)")
#else
#define PARALLEL_FOR
#endif
#define INLINE static inline __attribute__((always_inline))
/* not fmaxf: its NaN rules keep gcc from vectorizing it */
#define RELU(z) ((z) > 0.f ? (z) : 0.f)

INLINE float bf2f(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

INLINE uint16_t f2bf(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    if ((u & 0x7fffffffu) > 0x7f800000u) return 0x7fc0; /* NaN stays NaN */
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

/* exp(x) for x <= 0 (softmax after subtracting the max), relative error < 3e-7: x = (n + f) ln 2 with
 * |f| <= 1/2, 2^f by its Taylor series to degree 7, 2^n from the exponent bits. libm's expf does
 * not vectorize without -ffast-math; this does. Below -87 the result is flushed to 0. */
INLINE float exp_nonpos(float x) {
    float t = x * 1.44269504088896341f;
    t = t < -126.f ? -126.f : t;
    float n = (t + 12582912.f) - 12582912.f; /* round to nearest via 1.5 * 2^23 (floorf does not vectorize) */
    float f = (t - n) * 0.69314718055994531f;
    float p = 1.f / 720 + f * (1.f / 5040);
    p = 1.f / 24 + f * (1.f / 120 + f * p);
    p = 1.f + f * (1.f + f * (0.5f + f * (1.f / 6 + f * p)));
    uint32_t bits = (uint32_t)((int32_t)n + 127) << 23;
    float scale;
    memcpy(&scale, &bits, 4);
    return x < -87.f ? 0.f : p * scale;
}

#endif
