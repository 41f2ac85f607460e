/* Spatial softmax of bf16 or fp32 channels-last keypoint maps (see baku/models/resnet_film.py, SpatialSoftmax).
 *
 * x: [N, HW, K] (channels-last [N, K, H, W]); gx, gy: [HW] pixel coordinates in [-1, 1].
 * Forward: out[n, k] = (sum_p a_p gx_p, sum_p a_p gy_p), a = softmax over p of x[n, :, k], fp32.
 * Saves the per-(n, k) max and 1/sum so the backward recomputes a_p in one pass:
 *   dL/dx_p = a_p ((gx_p - Ex) dEx + (gy_p - Ey) dEy).
 * Images [n0, n1) per call, one per OpenMP iteration, as in norm_act.c. */
#include "common.h"

/* Once per element type (see instantiate.h). */
#define BODY "spatial_softmax_body.h"
#include "instantiate.h"
