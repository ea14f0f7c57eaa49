/*
 * Shared pieces of the pair-sum kernels: scalar and vector types, point kernels, pairings.
 *
 * Every metric of the service is one sum over two element sets,
 *
 *     E(S, T) = sum_i sum_j  k(p_i, q_j) * pair(a_i, b_j),
 *
 * with a point p (PDIM coordinates) and an attribute a (ADIM numbers) per element.
 * The host chooses the point kernel, the pairing and the sizes with build defines:
 *
 *   REAL_DOUBLE    0: float pair terms (accumulated in double), 1: double throughout
 *   PDIM, ADIM     point and attribute sizes (1..3, 1..6: DOTDOT pairs two 3-vectors)
 *   POINT_KERNEL   KERNEL_GAUSSIAN | KERNEL_CAUCHY
 *   NSCALES        number of lengthscales summed (multiscale kernels), >= 1
 *   PAIRING        PAIRING_DOT | PAIRING_VARIFOLD_UNORIENTED | PAIRING_VARIFOLD_ORIENTED |
 *                  PAIRING_DOTDOT
 *   WITH_GRAD      0 | 1: also accumulate d/dp_i and d/da_i
 *   VW             sources per work-item (vector width, 4, 8 or 16), and targets summed in
 *                  `real_t` before each flush into the double accumulator (a target block)
 *   EXP_IMPL       which exp (see kexp)
 *   WITH_BOUND     1 (default) | 0: accumulate sum m_i m_j k for the error bound (0 only
 *                  to price it in bench/pair.py)
 *
 * A work-item owns VW source elements held in the lanes of one vector (`realv`): the inner
 * loop over targets is then explicitly vectorised, whatever the compiler does with
 * work-items, and reads each target once for VW sources.
 */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

/* KERNEL_GAUSSIAN, ..., PAIRING_DOT, ...: the codes of POINT_KERNEL and PAIRING, defined by
 * the host from the tables of service/compute/formulas.py (a pairing is added there, with its
 * branch of pairing() below) */
#ifndef PAIRING_DOT
#error "build with the codes of service/compute/formulas.py (formulas.codes())"
#endif

/* VW: sources per work-item, the lanes of one vector (4, 8 or 16; 16 fills an AVX-512
 * register, or gives two independent 8-wide chains on AVX2, which hides exp's latency) */
#ifndef VW
#define VW 8
#endif
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#if REAL_DOUBLE
typedef double real_t;
typedef CAT(double, VW) realv;
#define TO_ACC(x) (x)
#else
typedef float real_t;
typedef CAT(float, VW) realv;
#define TO_ACC(x) CONVERT(double, x)
#endif
typedef CAT(double, VW) accv;
#include "vectors.h"

/* sum of the lanes, in a fixed order */
inline double lane_sum(const accv x)
{
#if VW == 16
    const double8 h = x.lo + x.hi;
    const double4 q = h.lo + h.hi;
#elif VW == 8
    const double4 q = x.lo + x.hi;
#elif VW == 4
    const double4 q = x;
#else
#error "VW must be 4, 8 or 16"
#endif
    return (q.s0 + q.s1) + (q.s2 + q.s3);
}

#define FIELDS (PDIM + ADIM)

#ifndef WITH_BOUND
#define WITH_BOUND 1
#endif

/*
 * exp for the kernels. EXP_IMPL 0: the builtin exp; 1: native_exp; 2 (the default): 2^n 2^f
 * with t = x log2 e, n = t rounded to an integer by adding and subtracting 1.5 2^23 (float)
 * or 1.5 2^52 (double) (no rint, no conversion), f = t - n in [-1/2, 1/2] (exact), 2^f a
 * polynomial (float: degree 6; double: degree 10, a near-minimax fit of the relative error,
 * Lawson's iteration on Chebyshev nodes: one FMA fewer than degree 11 for 3.0 roundoffs
 * instead of 1.25) and 2^n put into the exponent bits. Its error besides the rounding of t
 * (which the host counts with the argument's) is below 4 roundoffs; tests/test_exp.py
 * checks it over the whole range. In single, t is clamped at the smallest normal exponent
 * so that far pairs give a tiny normal number instead of a slow or denormal path; in
 * double the result is 0 there (see kexp2). The builtins are out-of-line calls in PoCL's
 * kernels (every live vector then goes through the stack), hence operators instead of
 * fmax or rint.
 */
#ifndef EXP_IMPL
#define EXP_IMPL 0
#endif

#if EXP_IMPL == 2
#include "kexp2.h"
#endif

/* lane masks of realv comparisons */
#if REAL_DOUBLE
typedef CAT(long, VW) maskv;
#else
typedef CAT(int, VW) maskv;
#endif

/* LEAVE_OUT_FAR 1: the point kernel's k below the normal range is not zeroed but left out of
 * every sum it enters (target_block), through the `keep` mask point_kernel returns: the same
 * bits as adding its zero (a sum of terms never becomes -0), the comparison kept and the
 * zeroing move gone (x86: masked FMAs), one operation a pair less. In double with one
 * gaussian scale, without gradients only: single clamps instead, a multiscale k adds its
 * scales first, and with the gradient's six more masked sums PoCL spilled more than the
 * move saved (measured slower, docs/performance.md). */
#if REAL_DOUBLE && EXP_IMPL == 2 && POINT_KERNEL == KERNEL_GAUSSIAN && NSCALES == 1 && !WITH_GRAD
#define LEAVE_OUT_FAR 1
#else
#define LEAVE_OUT_FAR 0
#endif

inline realv kexp(const realv x)
{
#if EXP_IMPL == 2
    return kexp2(x * (real_t)1.4426950408889634);
#elif EXP_IMPL == 1
    return native_exp(x);
#else
    return exp(x);
#endif
}

/* exp(a y), with a uniform: a log2 e folded into one number for EXP_IMPL 2 */
inline realv kexp_scaled(const real_t a, const realv y)
{
#if EXP_IMPL == 2
    return kexp2((a * (real_t)1.4426950408889634) * y);
#else
    return kexp(a * y);
#endif
}

/*
 * Point kernel k(r2) for r2 = |p - q|^2, summed over the NSCALES coefficients, its
 * derivative dk/dr2 (dead code, hence free, when WITH_GRAD is 0), and, with WITH_BOUND,
 * m k added to *bnd (m the target's magnitude): one fused operation per pair, from which
 * the host bounds the rounding of the sum (the gaussian's sensitivity to its argument, k x,
 * is bounded there from the same sum, see compute/pair_kernel.py).
 *   gaussian: coef = 1 / (2 l^2),  k = exp(-coef r2)
 *   cauchy:   coef = 1 / l^2,      k = 1 / (1 + coef r2)
 * (coef and r2 in the units the host normalised the points to.)
 */
inline realv point_kernel(const realv r2, __constant const real_t *coef, realv *dk_dr2, maskv *keep)
{
    realv k, dk;  /* set by the first scale (0 + e would cost an addition: -0 + 0 is not -0) */
    *keep = (maskv)(-1);
    #pragma unroll
    for (int s = 0; s < NSCALES; ++s) {
        const real_t c = coef[s];
#if LEAVE_OUT_FAR
        /* kexp_scaled's arithmetic, its zeroing left to the sums (LEAVE_OUT_FAR) */
        const realv t = (-c * (real_t)1.4426950408889634) * r2;
        const realv e = kexp2_unzeroed(t);
        *keep = !(t < EXP2_MIN);
        const realv de = -c * e;
#elif POINT_KERNEL == KERNEL_GAUSSIAN
        const realv e = kexp_scaled(-c, r2);
        const realv de = -c * e;
#elif POINT_KERNEL == KERNEL_CAUCHY
        const realv e = (real_t)1 / ((real_t)1 + c * r2);
        const realv de = -c * e * e;
#else
#error "unknown POINT_KERNEL"
#endif
        k = s == 0 ? e : k + e;
        dk = s == 0 ? de : dk + de;
    }
    *dk_dr2 = dk;
    return k;
}

/*
 * pair(a, b) for VW source attributes `a` against one target attribute `b`, and
 * d pair / d a in `da`.
 *   DOT:       <a, b>                                   (currents, normal cycles)
 *   DOTDOT:    a = (a1, a2) two halves: <a1, b1> <a2, b2>   (normal cycles of surfaces:
 *              edge vectors and normal jumps)
 *   VARIFOLD:  a = (u, w), w the last field:  w w' g(<u, u'>)
 *              unoriented g(s) = s^2, oriented g(s) = exp(param (s - 1)), param = 2 / s_n^2
 */
inline realv pairing(const realv *a, const real_t *b, realv *da, const real_t param)
{
#if PAIRING == PAIRING_DOT
    realv s = a[0] * b[0];
    da[0] = (realv)(b[0]);
    #pragma unroll
    for (int c = 1; c < ADIM; ++c) {
        s += a[c] * b[c];
        da[c] = (realv)(b[c]);
    }
    return s;
#elif PAIRING == PAIRING_DOTDOT
#define H (ADIM / 2)
    realv s1 = a[0] * b[0];
    realv s2 = a[H] * b[H];
    #pragma unroll
    for (int c = 1; c < H; ++c) {
        s1 += a[c] * b[c];
        s2 += a[H + c] * b[H + c];
    }
    #pragma unroll
    for (int c = 0; c < H; ++c) {
        da[c] = s2 * b[c];
        da[H + c] = s1 * b[H + c];
    }
    return s1 * s2;
#undef H
#elif PAIRING == PAIRING_VARIFOLD_UNORIENTED || PAIRING == PAIRING_VARIFOLD_ORIENTED
#define W (ADIM - 1)
    realv s = a[0] * b[0];
    #pragma unroll
    for (int c = 1; c < W; ++c)
        s += a[c] * b[c];
#if PAIRING == PAIRING_VARIFOLD_UNORIENTED
    const realv g = s * s;
    const realv dg = (real_t)2 * s;
#else
    const realv g = kexp(param * (s - (real_t)1));
    const realv dg = param * g;
#endif
    const realv ww = a[W] * b[W];
    #pragma unroll
    for (int c = 0; c < W; ++c)
        da[c] = ww * dg * b[c];
    da[W] = b[W] * g;
    return ww * g;
#undef W
#else
#error "unknown PAIRING"
#endif
}
