/*
 * The pair-sum kernel: E(S, T) = sum_i sum_j k(p_i, q_j) pair(a_i, b_j) and, with
 * WITH_GRAD, dE/dp_i and dE/da_i for every source element (see pairsum.h).
 *
 * Layout: the element sets of a launch are packed side by side in one buffer of FIELDS
 * rows (PDIM point coordinates, then ADIM attribute numbers), each row `stride` long
 * (structure of arrays); every set starts at a multiple of VW and is padded with zero
 * attributes, so VW consecutive elements of a set, a block, load as one vector.
 *
 * Work list: work-item u takes units[u] = (source block, first range, end range, pair)
 * and sums the VW sources VW*block .. VW*block + VW-1 against the target columns of
 * ranges[first] .. ranges[end - 1] (each [begin, end) of whole target blocks). The host
 * lays out the units: one pair split over its source blocks and target ranges (one range
 * a unit), or the pairs of a whole distance-matrix tile in one launch (per metric term), or
 * a truncated pair's near target cells (a source block's ranges in one unit); it adds the
 * units' partial results in double. With WITH_GRAD, a unit whose pair is wanted without
 * its gradient holds ~pair (< 0): it sums the value only, with the same arithmetic as the
 * kernel without WITH_GRAD (the same bits), and writes no gradient.
 *
 * Frames: the host sorts each set's elements spatially, so that a block is a small cluster,
 * and stores its points relative to the block's centre (`blocks`: centres, radii, sums of
 * magnitudes, in float64). Per source block and target block the kernel computes in double
 * the shift from one centre to the other (plus shifts[pair], the source set's origin minus
 * the target's) and adds it to the source points: the float32 differences p - q then
 * round at the scale of the two blocks and their distance, never at that of the shapes or
 * of where they lie, and a pair's sums depend on the two sets only.
 *
 * Error bound: row FIELDS of the buffer holds each element's magnitude m (|a|, or what
 * bounds its pairing, see the host). Beside the sum, the kernel accumulates a bound B on
 * sum_ij m_i m_j r_ij k_ij, with r_ij the units of roundoff term ij can gather (see
 * block_weights); the host turns B into the bound on the rounding of the sum.
 */
#include "pairsum.h"

/* interleaved partial sums per target block (VW a multiple of 4; added pairwise) */
#define LANES_SUM 4

/* a block pair whose kernel values spread less than a factor e^SPREAD, or lie below
 * e^-FAR, is bounded as a whole from its least distance: no per-pair work */
#define SPREAD 1.0
#define FAR 4.0

typedef CAT(long, VW) longv;
#define AS_LONGV CAT(as_long, VW)
#define AS_ACCV CAT(as_double, VW)

/* 0, 1, .., VW - 1 */
#if VW == 16
#define LANE_INDEX ((accv)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#elif VW == 8
#define LANE_INDEX ((accv)(0, 1, 2, 3, 4, 5, 6, 7))
#else
#define LANE_INDEX ((accv)(0, 1, 2, 3))
#endif

/* lane-wise max, min and |x| as operators: PoCL's builtins are out-of-line calls */
inline accv vmax(const accv x, const accv y) { return x > y ? x : y; }
inline accv vmin(const accv x, const accv y) { return x < y ? x : y; }
inline accv vabs(const accv x) { return x < 0 ? -x : x; }

/* An upper bound of e^-y for y >= 0, lane by lane, within 6% of it: with t = y log2 e =
 * n + f (n = floor t, by truncation since t >= 0), 2^-f <= 1 - f/2 on [0, 1] (the chord of
 * a convex function); at least 2^-1000 */
inline accv exp_upper(const accv y)
{
    const accv t = vmin(y * 1.4426950408889634, (accv)(1000.0));
    const longv n = CONVERT(long, t);
    return AS_ACCV((1023 - n) << 52) * (1 - 0.5 * (t - CONVERT(double, n)));
}

/*
 * The rounding of one term, for one source block (base: its centre in the target set's
 * frame, radius rs) against VW consecutive target blocks (centres ct, radii rt, sums of
 * magnitudes mt), one per lane: VW at a time, since one at a time they would cost as
 * much as a block's pairs.
 *
 * Term ij gathers r_ij roundoffs relative to m_i m_j k_ij: c_rest on every term; for the
 * gaussian k = e^-x, which moves by k dx, the argument's rounding dx: c_arg x (relative:
 * the arithmetic, the points' rounding in proportion to their distance) plus
 * G sqrt(x) <= G (1 + x) / 2 from the rest of the coordinates' rounding, `far` roundoffs of
 * a coordinate of size 1 (the stored points and their move into the target's frame:
 * 2 rs + 2 rt; the pair's float64 steps), G = 2 sqrt(PDIM c) far; so
 * r <= a0 (1 + rho r2) (r2 = |p - q|^2 in the kernel's units, x <= c_max r2). The cauchy
 * kernel moves by at most k (c_arg + sqrt(PDIM c) far): rho = 0.
 *
 * Blocks at distances with x in [lo, hi]: where k spreads little (hi - lo <= SPREAD) or is
 * negligible (lo >= FAR), sum_ij m_i m_j r_ij k_ij <= e^-lo r(clamp(1, lo, hi)) m_i mt (since
 * e^-x r(x) decreases for x >= 1), added `once`
 * (whole = true); elsewhere the kernel sums m_j k_ij (1 + rho r2_ij) pair by pair, times a0.
 * bc = (c_rest, c_arg, sqrt(c_max), far of the pair's float64 steps).
 */
inline longv block_weights(const double *base, const double rs, const accv *ct, const accv rt,
                           const accv mt, const double4 bc, accv *a0, accv *rho, accv *once)
{
    /* the distance s between the centres, bounded with no square root: max |d_f| <= s <= sum |d_f| */
    accv s_up = (accv)(0), s_low = (accv)(0);
    #pragma unroll
    for (int f = 0; f < PDIM; ++f) {
        const accv d = vabs(base[f] - ct[f]);
        s_up += d;
        s_low = vmax(s_low, d);
    }
#if REAL_DOUBLE
    const accv far = 2 * rs + 2 * rt + bc.w;  /* the shift is one exact double */
#else
    const accv far = 2 * rs + 2 * rt + bc.w + 0x1p-23 * s_up;  /* its low part's rounding */
#endif
#if POINT_KERNEL == KERNEL_GAUSSIAN
    const accv gc = 2 * sqrt((double)PDIM) * bc.z * far;
    *a0 = bc.x + gc / 2;
    *rho = (bc.y + gc / 2) * (bc.z * bc.z) / *a0;
#if NSCALES == 1
    const accv r_hi = bc.z * (s_up + rs + rt), r_lo = bc.z * vmax(s_low - rs - rt, (accv)(0));
    const accv lo = r_lo * r_lo, hi = r_hi * r_hi;
    const longv whole = (hi - lo <= SPREAD) | (lo >= FAR);
    /* e^-x r(x) decreases for x >= 1: its largest value over [lo, hi] is at most
     * e^-lo r(clamp(1, lo, hi)) (sqrt(x) clamped as r_lo, r_hi already are square roots) */
    const accv rm = vmin(vmax((accv)(1), r_lo), r_hi);
    *once = whole ? (bc.x + bc.y * rm * rm + gc * rm) * exp_upper(lo) * mt : (accv)(0);
    return whole;
#else
    *once = (accv)(0);
    return (longv)(0);
#endif
#else
    *a0 = bc.x + bc.y + sqrt((double)PDIM) * bc.z * far;
    *rho = (accv)(0);
    *once = (accv)(0);
    return (longv)(0);
#endif
}

/*
 * One target block (VW targets from js) against the work-item's VW sources p, a: the
 * float32 partial sums into sum (LANES_SUM interleaved sums, target j in
 * sum[j % LANES_SUM]: each gathers VW / LANES_SUM roundings instead of VW, and their chains
 * overlap), with pairwise_bound sum_j m_j k_ij (1 + rho r2_ij) into *sum_b, and with grad
 * the gradient's partial sums into gp, ga. Called with constant pairwise_bound and grad:
 * each call site is its own loop, and the sum's arithmetic is the same in all of them.
 */
__attribute__((always_inline)) inline void target_block(
    const realv *p, const realv *a, __global const real_t *restrict elems, const int stride, const int js,
    __constant const real_t *coef, const real_t param, const int pairwise_bound, const real_t rho,
    realv *sum, realv *sum_b, const int grad, realv *gp, realv *ga)
{
    for (int t = 0; t < VW; t += LANES_SUM)
    #pragma unroll
    for (int q = 0; q < LANES_SUM; ++q) {
        const int j = js + t + q;
        real_t b[ADIM];
        realv diff[PDIM];
        realv r2 = (realv)(0);
        #pragma unroll
        for (int f = 0; f < PDIM; ++f) {
            diff[f] = p[f] - elems[f * stride + j];
            r2 += diff[f] * diff[f];
        }
        #pragma unroll
        for (int c = 0; c < ADIM; ++c)
            b[c] = elems[(PDIM + c) * stride + j];

        realv dk, da[ADIM];
        maskv keep;  /* all lanes but those LEAVE_OUT_FAR leaves out (pairsum.h) */
        const realv k = point_kernel(r2, coef, &dk, &keep);
        const realv pr = pairing(a, b, da, param);
        sum[q] = keep ? sum[q] + k * pr : sum[q];
        if (pairwise_bound) {
            const real_t m = elems[FIELDS * stride + j];
#if POINT_KERNEL == KERNEL_GAUSSIAN
            *sum_b = keep ? *sum_b + k * ((rho * m) * r2 + m) : *sum_b;
#else
            *sum_b += k * m;
#endif
        }
        if (grad) {
            const realv w = dk * pr;
            #pragma unroll
            for (int f = 0; f < PDIM; ++f) gp[f] = keep ? gp[f] + w * diff[f] : gp[f];
            #pragma unroll
            for (int c = 0; c < ADIM; ++c) ga[c] = keep ? ga[c] + k * da[c] : ga[c];
        }
    }
}

/*
 * One target block's sums (target_block) with the bound's pairwise accumulation where the
 * block pair needs it (whole: bounded as a whole), a0 its weight; grad constant as there.
 */
__attribute__((always_inline)) inline void block_sums(
    const realv *p, const realv *a, __global const real_t *restrict elems, const int stride, const int js,
    __constant const real_t *coef, const real_t param, const long whole, const double a0, const real_t rho,
    realv *sum, accv *acc_b, const int grad, realv *gp, realv *ga)
{
    realv part_b = (realv)(0);
#if WITH_BOUND
    if (!whole) {
        target_block(p, a, elems, stride, js, coef, param, 1, rho, sum, &part_b, grad, gp, ga);
        *acc_b += a0 * TO_ACC(part_b);
        return;
    }
#endif
    target_block(p, a, elems, stride, js, coef, param, 0, 0, sum, &part_b, grad, gp, ga);
}

__kernel void pairsum(
    const int stride,
    __global const real_t *restrict elems,  /* (FIELDS + 1, stride): points, attributes, magnitude */
    __global const double *restrict blocks, /* (5, stride / VW + VW): centre (3), radius, sum of m */
    __global const int4 *restrict work,     /* (n_units,) units, (n_units,) int rows, then
                                               (n_ranges,) int2 ranges */
    __global const double4 *restrict shifts, /* (n_pairs,): set shift (PDIM), far of the pair */
    __constant const real_t *coef,          /* (NSCALES,) */
    const real_t param,
    const double4 bc,                       /* the bound's constants, see block_weights */
    __global double *restrict out           /* (n_units, 2): value, bound; with WITH_GRAD then
                                               (graded rows, FIELDS, VW) gradients: the graded
                                               units' rows come first (Launch.perm) */
)
{
    /* one buffer in and one out: each buffer and read is a command PoCL schedules, each with its own cost */
    const int u = get_global_id(0);
    const int n_units = get_global_size(0);
    const int4 unit = work[u];
    /* the units run in an order of their own (lightest first), and each writes its results
     * to its own row: they arrive in the units' order, with nothing to reorder. A row held
     * as ~row (< 0): a unit whose value the host weighs 0 (it sums a gradient only), which
     * skips the bound's pairwise terms */
    __global const int *restrict rows = (__global const int *)(work + n_units);
    const int row = rows[u] >= 0 ? rows[u] : ~rows[u];
    __global const int2 *restrict ranges = (__global const int2 *)(rows + n_units);
    const int blk = unit.x;
#if WITH_GRAD
    /* a unit of a pair summed without its gradient holds ~pair: one launch serves both */
    const int graded = unit.w >= 0;
    const int pair = graded ? unit.w : ~unit.w;
    const int value_wanted = rows[u] >= 0;
#else
    const int pair = unit.w;
#endif

    const int nb = stride / VW + VW;  /* a row of `blocks`, padded for vector loads */
    const double4 sh = shifts[pair];
    const double base[3] = {blocks[blk] + sh.x, blocks[nb + blk] + sh.y, blocks[2 * nb + blk] + sh.z};
    const double rs = blocks[3 * nb + blk];
    const double4 bcp = (double4)(bc.x, bc.y, bc.z, bc.w + sh.w);

    realv p0[PDIM], a[ADIM];
    #pragma unroll
    for (int f = 0; f < PDIM; ++f)
        p0[f] = VLOAD_AS(__global, real, blk, elems + f * stride);
    #pragma unroll
    for (int c = 0; c < ADIM; ++c)
        a[c] = VLOAD_AS(__global, real, blk, elems + (PDIM + c) * stride);
    const realv mag = VLOAD_AS(__global, real, blk, elems + FIELDS * stride);

    accv acc = (accv)(0), acc_b = (accv)(0);
    double once_all = 0;  /* the bound's block-pair terms, the same for every source lane */
#if WITH_GRAD
    accv acc_gp[PDIM], acc_ga[ADIM];
    #pragma unroll
    for (int f = 0; f < PDIM; ++f) acc_gp[f] = (accv)(0);
    #pragma unroll
    for (int c = 0; c < ADIM; ++c) acc_ga[c] = (accv)(0);
#endif

    for (int r = unit.y; r < unit.z; ++r) {
    const int j_begin = ranges[r].x, j_end = ranges[r].y;
    for (int jg = j_begin; jg < j_end; jg += VW * VW) {
        /* VW target blocks at a time: their bound constants, one per lane */
        const int b0 = jg / VW;
        const int jg_end = jg + VW * VW < j_end ? jg + VW * VW : j_end;
        accv ct[PDIM];
        #pragma unroll
        for (int f = 0; f < PDIM; ++f) ct[f] = VLOAD_AS(__global, double, 0, blocks + f * nb + b0);
        /* the shift from the source block to each target block, as two real_t numbers
         * (in double one), VW blocks at a time: the small one is added first, so that the
         * sources land in a target block's frame rounded at their size there, not the shift's */
        real_t hi_of[PDIM][VW];
#if !REAL_DOUBLE
        real_t lo_of[PDIM][VW];
#endif
        #pragma unroll
        for (int f = 0; f < PDIM; ++f) {
            const accv d = base[f] - ct[f];
#if REAL_DOUBLE
            VSTORE_AS(__private, real, d, 0, hi_of[f]);
#else
            const realv hi = CONVERT(float, d);
            VSTORE_AS(__private, real, hi, 0, hi_of[f]);
            VSTORE_AS(__private, real, CONVERT(float, d - TO_ACC(hi)), 0, lo_of[f]);
#endif
        }
#if WITH_BOUND
        accv a0, rho, once;
        const longv whole = block_weights(base, rs, ct, VLOAD_AS(__global, double, 0, blocks + 3 * nb + b0),
                                          VLOAD_AS(__global, double, 0, blocks + 4 * nb + b0), bcp, &a0, &rho, &once);
        once_all += lane_sum(LANE_INDEX < (jg_end - jg) / VW ? once : (accv)(0));
        double a0_of[VW], rho_of[VW];
        long whole_of[VW];
        VSTORE_AS(__private, double, a0, 0, a0_of);
        VSTORE_AS(__private, double, rho, 0, rho_of);
        VSTORE_AS(__private, long, whole, 0, whole_of);
#endif
        for (int js = jg; js < jg_end; js += VW) {
            /* one target block: the sources moved into its frame, partial sums in real_t
             * over its VW targets, then flushed into double */
            const int tb = js / VW;
            realv p[PDIM];
            #pragma unroll
            for (int f = 0; f < PDIM; ++f)
#if REAL_DOUBLE
                p[f] = p0[f] + hi_of[f][tb - b0];
#else
                p[f] = (p0[f] + lo_of[f][tb - b0]) + hi_of[f][tb - b0];
#endif
            realv part[LANES_SUM];
            #pragma unroll
            for (int q = 0; q < LANES_SUM; ++q) part[q] = (realv)(0);
#if WITH_BOUND
            const long whole = whole_of[tb - b0];
            const double a0 = a0_of[tb - b0];
            const real_t rho = (real_t)rho_of[tb - b0];
#else
            const long whole = 1;
            const double a0 = 0;
            const real_t rho = 0;
#endif
            realv gp[PDIM], ga[ADIM];
#if WITH_GRAD
            if (graded) {
                #pragma unroll
                for (int f = 0; f < PDIM; ++f) gp[f] = (realv)(0);
                #pragma unroll
                for (int c = 0; c < ADIM; ++c) ga[c] = (realv)(0);
                block_sums(p, a, elems, stride, js, coef, param, whole | !value_wanted, a0, rho, part, &acc_b, 1,
                           gp, ga);
                #pragma unroll
                for (int f = 0; f < PDIM; ++f) acc_gp[f] += TO_ACC(gp[f]);
                #pragma unroll
                for (int c = 0; c < ADIM; ++c) acc_ga[c] += TO_ACC(ga[c]);
            } else
#endif
                block_sums(p, a, elems, stride, js, coef, param, whole, a0, rho, part, &acc_b, 0, gp, ga);
            acc += TO_ACC((part[0] + part[1]) + (part[2] + part[3]));
        }
    }
    }

    out[2 * row] = lane_sum(acc);
    out[2 * row + 1] = lane_sum((acc_b + once_all) * TO_ACC(mag));
#if WITH_GRAD
    if (!graded)
        return;
    __global double *g = out + 2 * (size_t)n_units + (size_t)row * FIELDS * VW;
    /* d r2 / d p_i = 2 (p_i - q_j) */
    #pragma unroll
    for (int f = 0; f < PDIM; ++f)
        VSTORE_AS(__global, double, (double)2 * acc_gp[f], f, g);
    #pragma unroll
    for (int c = 0; c < ADIM; ++c)
        VSTORE_AS(__global, double, acc_ga[c], PDIM + c, g);
#endif
}
