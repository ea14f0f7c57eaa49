/* The kernels' exp, evaluated on given arguments (tests/test_exp.py). */
#include "pairsum.h"

__kernel void kexp_values(__global const real_t *x, __global real_t *out, const int log2_domain)
{
    const int i = get_global_id(0);
    const realv v = VLOAD_AS(__global, real, i, x);
#if EXP_IMPL == 2
    VSTORE_AS(__global, real, log2_domain ? kexp2(v) : kexp(v), i, out);
#else
    VSTORE_AS(__global, real, kexp(v), i, out);
#endif
}
