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
 *   PDIM, ADIM     point and attribute sizes (1..3, 1..4)
 *   POINT_KERNEL   KERNEL_GAUSSIAN | KERNEL_CAUCHY
 *   NSCALES        number of lengthscales summed (multiscale kernels), >= 1
 *   PAIRING        PAIRING_DOT | PAIRING_VARIFOLD_UNORIENTED | PAIRING_VARIFOLD_ORIENTED
 *   WITH_GRAD      0 | 1: also accumulate d/dp_i and d/da_i
 *   SUB            targets summed in `real_t` before each flush into the double accumulator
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

#define VW 8

#if REAL_DOUBLE
typedef double real_t;
typedef double8 realv;
#define TO_ACC(x) (x)
#else
typedef float real_t;
typedef float8 realv;
#define TO_ACC(x) convert_double8(x)
#endif
typedef double8 accv;

#define FIELDS (PDIM + ADIM)

/*
 * Point kernel k(r2) for r2 = |p - q|^2, summed over the NSCALES coefficients, and its
 * derivative dk/dr2 (dead code, hence free, when WITH_GRAD is 0).
 *   gaussian: coef = 1 / (2 l^2),  k = exp(-coef r2)
 *   cauchy:   coef = 1 / l^2,      k = 1 / (1 + coef r2)
 */
inline realv point_kernel(const realv r2, __constant const real_t *coef, realv *dk_dr2)
{
    realv k = (realv)(0);
    realv dk = (realv)(0);
    for (int s = 0; s < NSCALES; ++s) {
        const real_t c = coef[s];
#if POINT_KERNEL == KERNEL_GAUSSIAN
        const realv e = exp(-c * r2);
        dk -= c * e;
#elif POINT_KERNEL == KERNEL_CAUCHY
        const realv e = (real_t)1 / ((real_t)1 + c * r2);
        dk -= c * e * e;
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
#elif PAIRING == PAIRING_VARIFOLD_UNORIENTED || PAIRING == PAIRING_VARIFOLD_ORIENTED
#define W (ADIM - 1)
    realv s = a[0] * b[0];
    for (int c = 1; c < W; ++c)
        s += a[c] * b[c];
#if PAIRING == PAIRING_VARIFOLD_UNORIENTED
    const realv g = s * s;
    const realv dg = (real_t)2 * s;
#else
    const realv g = exp(param * (s - (real_t)1));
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
