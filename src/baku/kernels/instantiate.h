/* Compiles the kernel bodies in the file named by BODY once per element type; the body sees
 *   ELEM     the stored type (uint16_t = bf16 bits, or float)
 *   LD, ST   its load (-> float) and store (float ->) conversions
 *   NAME(f)  f with the type's suffix (_bf16, _f32), for every function the body defines.
 * Usage: #define BODY "x_body.h" then #include "instantiate.h". No include guard: used once per body.
 * -DBAKU_ONLY_BF16 or -DBAKU_ONLY_F32 compiles one type only: the build runs one compiler per type
 * in parallel (norm_act.c alone took 18 s in one gcc on a 2-vCPU AMD EPYC). */
#ifndef BAKU_ONLY_F32
#define ELEM uint16_t
#define LD(v) bf2f(v)
#define ST(v) f2bf(v)
#define NAME(f) f##_bf16
#include BODY
#undef ELEM
#undef LD
#undef ST
#undef NAME
#endif

#ifndef BAKU_ONLY_BF16
#define ELEM float
#define LD(v) (v)
#define ST(v) (v)
#define NAME(f) f##_f32
#include BODY
#undef ELEM
#undef LD
#undef ST
#undef NAME
#endif
#undef BODY
