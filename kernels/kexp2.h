/*
 * 2^t for the kernels' exp (EXP_IMPL 2 of pairsum.h, and lddmm.cl): t = x log2 e rounded
 * to an integer n by adding and subtracting 1.5 2^23 (float) or 1.5 2^52 (double), f = t - n
 * in [-1/2, 1/2] exactly, 2^f a polynomial and 2^n put into the exponent bits (the error
 * analysis is in pairsum.h's note on exp, and tests/test_exp.py checks it).
 *
 * The includer defines REAL_DOUBLE (0 | 1), VW (the vector width), CAT, and the types
 * real_t and realv (real_t vectors of VW lanes).
 */
#ifndef KEXP2_H
#define KEXP2_H

/* the precision's pieces of 2^t: its integer type, the smallest normal exponent, the
 * rounding constant 1.5 2^(mantissa bits), its bits, and the polynomial of 2^f, constant
 * term first */
#if REAL_DOUBLE
typedef CAT(long, VW) intv;
#define AS_INTV CAT(as_long, VW)
#define AS_REALV CAT(as_double, VW)
#define EXP2_MIN -1022.0
#define EXP2_ROUND 0x1.8p52
#define EXP2_ROUND_BITS 0x4338000000000000L
#define EXP2_MANTISSA 52
#define EXP2_DEGREE 10
__constant double EXP2_POLY[EXP2_DEGREE + 1] = {
    1.0, 0.6931471805599492, 0.240226506959091, 0.05550410866448182, 0.009618129107983122,
    0.00133335582258001, 0.00015403529994265569, 1.5252659427746876e-05, 1.321565358451238e-06,
    1.0208322993234137e-07, 7.038181452451175e-09};
#else
typedef CAT(int, VW) intv;
#define AS_INTV CAT(as_int, VW)
#define AS_REALV CAT(as_float, VW)
#define EXP2_MIN -126.0f
#define EXP2_ROUND 0x1.8p23f
#define EXP2_ROUND_BITS 0x4B400000
#define EXP2_MANTISSA 23
#define EXP2_DEGREE 6
__constant float EXP2_POLY[EXP2_DEGREE + 1] = {
    1.0f, 6.9314718055994531e-1f, 2.4022650695910071e-1f, 5.5504108664821580e-2f,
    9.6181291076284772e-3f, 1.3333558146428443e-3f, 1.5403530393381609e-4f};
#endif

/* 2^t0 where t0 >= EXP2_MIN; below, in double, a meaningless number (kexp2 zeroes it) */
inline realv kexp2_unzeroed(const realv t0)
{
#if REAL_DOUBLE
    const realv t = t0;  /* no clamp: what lies below the normal range is left out, see kexp2 */
#else
    const realv t = t0 < EXP2_MIN ? (realv)(EXP2_MIN) : t0;
#endif
    const realv r = t + EXP2_ROUND;
    const realv f = t - (r - EXP2_ROUND);
    realv p = (realv)(EXP2_POLY[EXP2_DEGREE]);
    #pragma unroll
    for (int c = EXP2_DEGREE - 1; c >= 0; --c)
        p = p * f + EXP2_POLY[c];
    return AS_REALV(AS_INTV(p) + ((AS_INTV(r) - EXP2_ROUND_BITS) << EXP2_MANTISSA));
}

/* 2^t0 */
inline realv kexp2(const realv t0)
{
#if REAL_DOUBLE
    /* 0 below the normal range, not its smallest number: the products of far pairs' k
     * would be subnormal, which x86 computes about 6x slower (no flush-to-zero for double
     * in OpenCL); 2^t0 < 2^-1022 either way, as the host's bound allows per pair */
    return t0 < EXP2_MIN ? (realv)(0) : kexp2_unzeroed(t0);
#else
    return kexp2_unzeroed(t0);
#endif
}

#endif
