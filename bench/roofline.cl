/*
 * The exp roofline: only exp and FMA, as many exps per element as the pair kernels need
 * per pair, in four independent VW-wide chains per work-item. bench/pair.py times it to
 * tell how close the pair kernels come to the device's exp throughput (it includes
 * kernels/pairsum.h for the same exp and types).
 * Build defines: REAL_DOUBLE, VW, EXP_IMPL (as for pairsum.cl).
 */
#define PDIM 1
#define ADIM 1
#define POINT_KERNEL KERNEL_GAUSSIAN
#define NSCALES 1
#define PAIRING PAIRING_DOT
#include "pairsum.h"

__kernel void exp_fma(const int iters, const real_t step, __global double *restrict out)
{
    const real_t g = (real_t)get_global_id(0) * (real_t)1e-4;
    realv x0 = (realv)(-g), x1 = (realv)(-g - (real_t)0.5), x2 = (realv)(-g - (real_t)1), x3 = (realv)(-g - (real_t)2);
    realv a0 = (realv)(0), a1 = (realv)(0), a2 = (realv)(0), a3 = (realv)(0);
    for (int i = 0; i < iters; ++i) {
        a0 += kexp(x0);
        a1 += kexp(x1);
        a2 += kexp(x2);
        a3 += kexp(x3);
        x0 = x0 * (real_t)1 - step;
        x1 = x1 * (real_t)1 - step;
        x2 = x2 * (real_t)1 - step;
        x3 = x3 * (real_t)1 - step;
    }
    out[get_global_id(0)] = lane_sum(TO_ACC((a0 + a1) + (a2 + a3)));
}
