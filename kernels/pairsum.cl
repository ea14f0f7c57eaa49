/*
 * The pair-sum kernel: E(S, T) = sum_i sum_j k(p_i, q_j) pair(a_i, b_j) and, with
 * WITH_GRAD, dE/dp_i and dE/da_i for every source element (see pairsum.h).
 *
 * Layout: the element sets of a launch are packed side by side in one buffer of FIELDS
 * rows (PDIM point coordinates, then ADIM attribute numbers), each row `stride` long
 * (structure of arrays); every set starts at a multiple of VW and is padded with zero
 * attributes, so VW consecutive elements of a set load as one vector.
 *
 * Work list: work-item u takes units[u] = (source block, target begin, target end, pair)
 * and sums the VW sources VW*block .. VW*block + VW-1 against the targets begin .. end-1.
 * The host lays out the units: one pair split over its source blocks and target ranges, or
 * the pairs of a whole distance-matrix tile in one launch (per metric term); it adds the units' partial
 * results in double.
 *
 * Frames: each set is stored relative to its own centre; shifts[pair] (PDIM of 4 numbers,
 * the fourth is the pair's weight w of the error bound) is the source's centre minus the
 * target's, added to the source points once per
 * work-item, so that a pair's sums never depend on the other sets of the launch.
 *
 * Error bound: row FIELDS of the buffer holds each element's magnitude m (|a|, or what
 * bounds its pairing, see the host). Beside the sum, the kernel accumulates
 * B = sum_ij m_i m_j kb(r2_ij), with kb >= k bounding the kernel's sensitivity to rounding
 * (pairsum.h); the host turns B into a bound on the rounding of the sum.
 */
#include "pairsum.h"

__kernel void pairsum(
    const int stride,
    __global const real_t *restrict elems,  /* (FIELDS + 1, stride): points, attributes, magnitude */
    __global const int4 *restrict units,    /* (n_units,) */
    __global const real_t *restrict shifts, /* (n_pairs, 4) */
    __constant const real_t *coef,          /* (NSCALES,) */
    const real_t param,
    __global double *restrict value,        /* (n_units,) */
    __global double *restrict bound         /* (n_units,) */
#if WITH_GRAD
    , __global double *restrict grad        /* (n_units, FIELDS, VW) */
#endif
)
{
    const int u = get_global_id(0);
    const int4 unit = units[u];
    const int blk = unit.x;
    const int j_end = unit.z;

    realv p[PDIM], a[ADIM];
    for (int f = 0; f < PDIM; ++f)
        p[f] = VLOAD(blk, elems + f * stride) + shifts[4 * unit.w + f];
    const real_t w = shifts[4 * unit.w + 3];  /* the pair's weight of x in the bound */
    for (int c = 0; c < ADIM; ++c)
        a[c] = VLOAD(blk, elems + (PDIM + c) * stride);
    const realv mag = VLOAD(blk, elems + FIELDS * stride);

    accv acc = (accv)(0), acc_b = (accv)(0);
#if WITH_GRAD
    accv acc_gp[PDIM], acc_ga[ADIM];
    for (int f = 0; f < PDIM; ++f) acc_gp[f] = (accv)(0);
    for (int c = 0; c < ADIM; ++c) acc_ga[c] = (accv)(0);
#endif

    for (int js = unit.y; js < j_end; js += SUB) {
        const int je = min(js + SUB, j_end);
        /* partial sums in real_t over at most SUB targets, then flushed into double */
        realv part = (realv)(0), part_b = (realv)(0);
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
                diff[f] = p[f] - elems[f * stride + j];
                r2 += diff[f] * diff[f];
            }
            for (int c = 0; c < ADIM; ++c)
                b[c] = elems[(PDIM + c) * stride + j];

            realv dk, da[ADIM];
            const real_t m = elems[FIELDS * stride + j];
            const realv k = point_kernel(r2, coef, &dk, &part_b, m, w * m);
            const realv pr = pairing(a, b, da, param);
            part += k * pr;
#if WITH_GRAD
            const realv w = dk * pr;
            for (int f = 0; f < PDIM; ++f) gp[f] += w * diff[f];
            for (int c = 0; c < ADIM; ++c) ga[c] += k * da[c];
#endif
        }
        acc += TO_ACC(part);
        acc_b += TO_ACC(part_b);
#if WITH_GRAD
        for (int f = 0; f < PDIM; ++f) acc_gp[f] += TO_ACC(gp[f]);
        for (int c = 0; c < ADIM; ++c) acc_ga[c] += TO_ACC(ga[c]);
#endif
    }

    value[u] = lane_sum(acc);
    bound[u] = lane_sum(acc_b * TO_ACC(mag));
#if WITH_GRAD
    __global double *g = grad + (size_t)u * FIELDS * VW;
    /* d r2 / d p_i = 2 (p_i - q_j) */
    for (int f = 0; f < PDIM; ++f)
        VSTORE((double)2 * acc_gp[f], f, g);
    for (int c = 0; c < ADIM; ++c)
        VSTORE(acc_ga[c], PDIM + c, g);
#endif
}
