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
 *   SUB            targets summed in `real_t` before each flush into the double accumulator
 *   VW             sources per work-item (vector width, 8 or 16)
 *   EXP_IMPL       which exp (see kexp)
 *
 * A work-item owns VW source elements held in the lanes of one vector (`realv`): the inner
 * loop over targets is then explicitly vectorised, whatever the compiler does with
 * work-items, and reads each target once for VW sources.
 */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

#define KERNEL_GAUSSIAN 1
#define KERNEL_CAUCHY 2

#define PAIRING_DOT 1
#define PAIRING_VARIFOLD_UNORIENTED 2
#define PAIRING_VARIFOLD_ORIENTED 3
#define PAIRING_DOTDOT 4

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
#define TO_ACC(x) CAT(convert_double, VW)(x)
#endif
typedef CAT(double, VW) accv;
#define VLOAD CAT(vload, VW)
#define VSTORE CAT(vstore, VW)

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

/*
 * exp for the kernels. EXP_IMPL 0: the builtin exp; 1: native_exp; 2 (float only): 2^n 2^f
 * with n = rint(x log2 e) and 2^f a degree-6 polynomial on [-1/2, 1/2] (relative error
 * below 2e-7, i.e. float rounding), the argument clamped at 2^-126 so that far pairs give
 * a tiny normal number instead of a slow or denormal path.
 */
#ifndef EXP_IMPL
#define EXP_IMPL 0
#endif
typedef CAT(int, VW) intv;
#define AS_INTV CAT(as_int, VW)
#define AS_REALV CAT(as_float, VW)
#define CONVERT_INTV CAT(convert_int, VW)

inline realv kexp(const realv x)
{
#if EXP_IMPL == 2 && !REAL_DOUBLE
    const realv t = fmax(x * 1.442695041f, -126.0f);
    const realv n = rint(t);
    const realv f = t - n;
    realv p = 1.5403530393381609e-4f;
    p = p * f + 1.3333558146428443e-3f;
    p = p * f + 9.6181291076284772e-3f;
    p = p * f + 5.5504108664821580e-2f;
    p = p * f + 2.4022650695910071e-1f;
    p = p * f + 6.9314718055994531e-1f;
    p = p * f + 1.0f;
    return AS_REALV(AS_INTV(p) + (CONVERT_INTV(n) << 23));
#elif EXP_IMPL == 1
    return native_exp(x);
#else
    return exp(x);
#endif
}

/*
 * Point kernel k(r2) for r2 = |p - q|^2, summed over the NSCALES coefficients, its
 * derivative dk/dr2 (dead code, hence free, when WITH_GRAD is 0), and, added to *bnd,
 * m kb with kb >= k what the rounding error of k is proportional to (m the target's
 * magnitude, wm = w m): a relative error d in x = coef r2 moves the gaussian by e x d, so
 * kb = e (1 + w x) with w the host's ratio of the argument's rounding to the rest; the
 * cauchy kernel by at most e d, so kb = e.
 *   gaussian: coef = 1 / (2 l^2),  k = exp(-coef r2)
 *   cauchy:   coef = 1 / l^2,      k = 1 / (1 + coef r2)
 * (coef and r2 in the units the host normalised the points to.)
 */
inline realv point_kernel(const realv r2, __constant const real_t *coef, realv *dk_dr2, realv *bnd,
                          const real_t m, const real_t wm)
{
    realv k = (realv)(0);
    realv dk = (realv)(0);
    for (int s = 0; s < NSCALES; ++s) {
        const real_t c = coef[s];
        const realv x = c * r2;
#if POINT_KERNEL == KERNEL_GAUSSIAN
        const realv e = kexp(-x);
        dk -= c * e;
        /* bnd += m e (1 + w x), in two fused operations */
        *bnd = e * (wm * x + m) + *bnd;
#elif POINT_KERNEL == KERNEL_CAUCHY
        const realv e = (real_t)1 / ((real_t)1 + x);
        dk -= c * e * e;
        *bnd = e * m + *bnd;
#else
#error "unknown POINT_KERNEL"
#endif
        k += e;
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
    for (int c = 1; c < ADIM; ++c) {
        s += a[c] * b[c];
        da[c] = (realv)(b[c]);
    }
    return s;
#elif PAIRING == PAIRING_DOTDOT
#define H (ADIM / 2)
    realv s1 = a[0] * b[0];
    realv s2 = a[H] * b[H];
    for (int c = 1; c < H; ++c) {
        s1 += a[c] * b[c];
        s2 += a[H + c] * b[H + c];
    }
    for (int c = 0; c < H; ++c) {
        da[c] = s2 * b[c];
        da[H + c] = s1 * b[H + c];
    }
    return s1 * s2;
#undef H
#elif PAIRING == PAIRING_VARIFOLD_UNORIENTED || PAIRING == PAIRING_VARIFOLD_ORIENTED
#define W (ADIM - 1)
    realv s = a[0] * b[0];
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
    for (int c = 0; c < W; ++c)
        da[c] = ww * dg * b[c];
    da[W] = b[W] * g;
    return ww * g;
#undef W
#else
#error "unknown PAIRING"
#endif
}
