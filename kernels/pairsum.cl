/*
 * The pair-sum kernel: E(S, T) = sum_i sum_j k(p_i, q_j) pair(a_i, b_j) and, with
 * WITH_GRAD, dE/dp_i and dE/da_i for every source element (see pairsum.h).
 *
 * Layout: an element set is one array of FIELDS rows (PDIM point coordinates, then ADIM
 * attribute numbers), each row `stride` long (structure of arrays).  Sources are padded
 * to a multiple of VW with zero attributes.
 *
 * NDRange (n_blocks, n_splits): work-item (b, s) sums sources VW*b .. VW*b + VW-1 against
 * the targets s*chunk .. (s+1)*chunk - 1, so small shapes still give both cores work.
 * The host adds the partial results of the splits in double.
 */
#include "pairsum.h"

__kernel void pairsum(
    const int src_stride,
    __global const real_t *restrict src,    /* (FIELDS, src_stride) */
    const int tgt_stride,
    const int n_tgt,
    __global const real_t *restrict tgt,    /* (FIELDS, tgt_stride) */
    const int chunk,
    __constant const real_t *coef,          /* (NSCALES,) */
    const real_t param,
    __global double *restrict value         /* (n_splits, n_blocks) */
#if WITH_GRAD
    , __global double *restrict grad        /* (n_splits, FIELDS, src_stride) */
#endif
)
{
    const int blk = get_global_id(0);
    const int split = get_global_id(1);
    const int n_blocks = get_global_size(0);
    const int j_begin = split * chunk;
    const int j_end = min(j_begin + chunk, n_tgt);

    realv p[PDIM], a[ADIM];
    for (int f = 0; f < PDIM; ++f)
        p[f] = vload8(blk, src + f * src_stride);
    for (int c = 0; c < ADIM; ++c)
        a[c] = vload8(blk, src + (PDIM + c) * src_stride);

    accv acc = (accv)(0);
#if WITH_GRAD
    accv acc_gp[PDIM], acc_ga[ADIM];
    for (int f = 0; f < PDIM; ++f) acc_gp[f] = (accv)(0);
    for (int c = 0; c < ADIM; ++c) acc_ga[c] = (accv)(0);
#endif

    for (int js = j_begin; js < j_end; js += SUB) {
        const int je = min(js + SUB, j_end);
        /* partial sums in real_t over at most SUB targets, then flushed into double */
        realv part = (realv)(0);
#if WITH_GRAD
        realv gp[PDIM], ga[ADIM];
        for (int f = 0; f < PDIM; ++f) gp[f] = (realv)(0);
        for (int c = 0; c < ADIM; ++c) ga[c] = (realv)(0);
#endif
        for (int j = js; j < je; ++j) {
            real_t b[ADIM];
            realv diff[PDIM];
            realv r2 = (realv)(0);
            for (int f = 0; f < PDIM; ++f) {
                diff[f] = p[f] - tgt[f * tgt_stride + j];
                r2 += diff[f] * diff[f];
            }
            for (int c = 0; c < ADIM; ++c)
                b[c] = tgt[(PDIM + c) * tgt_stride + j];

            realv dk, da[ADIM];
            const realv k = point_kernel(r2, coef, &dk);
            const realv pr = pairing(a, b, da, param);
            part += k * pr;
#if WITH_GRAD
            const realv w = dk * pr;
            for (int f = 0; f < PDIM; ++f) gp[f] += w * diff[f];
            for (int c = 0; c < ADIM; ++c) ga[c] += k * da[c];
#endif
        }
        acc += TO_ACC(part);
#if WITH_GRAD
        for (int f = 0; f < PDIM; ++f) acc_gp[f] += TO_ACC(gp[f]);
        for (int c = 0; c < ADIM; ++c) acc_ga[c] += TO_ACC(ga[c]);
#endif
    }

    value[split * n_blocks + blk] =
        ((acc.s0 + acc.s1) + (acc.s2 + acc.s3)) + ((acc.s4 + acc.s5) + (acc.s6 + acc.s7));
#if WITH_GRAD
    __global double *g = grad + (size_t)split * FIELDS * src_stride;
    /* d r2 / d p_i = 2 (p_i - q_j) */
    for (int f = 0; f < PDIM; ++f)
        vstore8((double)2 * acc_gp[f], blk, g + f * src_stride);
    for (int c = 0; c < ADIM; ++c)
        vstore8(acc_ga[c], blk, g + (PDIM + c) * src_stride);
#endif
}
