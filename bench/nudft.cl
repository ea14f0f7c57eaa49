/*
 * The type-1 transform of a shape's elements by direct summation, one work-item a mode:
 * A_fk = sum_i s_fi exp(i k . x_i), x already in radians (2 pi / L times the points about
 * their centre), k the integer frequencies of the kept modes. bench/transforms.py times it
 * against finufft. sin and cos are this file's own (a quadrant and a polynomial on
 * [-pi/4, pi/4]), not the built-in library's vector functions (kernels/vectors.h says why).
 * Build defines: FEATURES (1 to 9), DIM (2 or 3).
 */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

static inline void sin_cos(double t, double *s, double *c)
{
    /* t = q pi/2 + r, |r| <= pi/4: Cody-Waite with two parts of pi/2 */
    const double q = rint(t * 0.63661977236758134308);
    double r = fma(-q, 1.57079632679489655800, t);
    r = fma(-q, 6.12323399573676603587e-17, r);
    const double r2 = r * r;
    double ps = -7.64716373181981647590e-13;  /* Taylor to r^17 and r^16 */
    ps = fma(ps, r2, 1.60590438368216145994e-10);
    ps = fma(ps, r2, -2.50521083854417187751e-08);
    ps = fma(ps, r2, 2.75573192239858906526e-06);
    ps = fma(ps, r2, -1.98412698412698412526e-04);
    ps = fma(ps, r2, 8.33333333333333321769e-03);
    ps = fma(ps, r2, -1.66666666666666657415e-01);
    const double sr = fma(ps * r2, r, r);
    double pc = 4.77947733238738529744e-14;
    pc = fma(pc, r2, -1.14707455977297247139e-11);
    pc = fma(pc, r2, 2.08767569878680989792e-09);
    pc = fma(pc, r2, -2.75573192239858906526e-07);
    pc = fma(pc, r2, 2.48015873015873015658e-05);
    pc = fma(pc, r2, -1.38888888888888894189e-03);
    pc = fma(pc, r2, 4.16666666666666643537e-02);
    pc = fma(pc, r2, -0.5);
    const double cr = fma(pc, r2, 1.0);
    const long quadrant = ((long)q) & 3;
    *s = quadrant == 0 ? sr : quadrant == 1 ? cr : quadrant == 2 ? -sr : -cr;
    *c = quadrant == 0 ? cr : quadrant == 1 ? -sr : quadrant == 2 ? -cr : sr;
}

__kernel void nudft(const int n, const int modes, __global const double *restrict points,
                    __global const double *restrict strengths, __global const double *restrict freq,
                    __global double *restrict out)
{
    /* points (DIM, n) coordinate-major, strengths (FEATURES, n), freq (DIM, modes),
       out (FEATURES, 2, modes) */
    const int k = get_global_id(0);
    if (k >= modes)
        return;
    const double k0 = freq[k], k1 = freq[modes + k];
#if DIM == 3
    const double k2 = freq[2 * modes + k];
#endif
    double re[FEATURES], im[FEATURES];
    for (int f = 0; f < FEATURES; ++f)
        re[f] = im[f] = 0.0;
    for (int i = 0; i < n; ++i) {
        double t = k0 * points[i] + k1 * points[n + i];
#if DIM == 3
        t = fma(k2, points[2 * n + i], t);
#endif
        double s, c;
        sin_cos(t, &s, &c);
        for (int f = 0; f < FEATURES; ++f) {
            const double a = strengths[f * n + i];
            re[f] = fma(a, c, re[f]);
            im[f] = fma(a, s, im[f]);
        }
    }
    for (int f = 0; f < FEATURES; ++f) {
        out[(2 * f) * modes + k] = re[f];
        out[(2 * f + 1) * modes + k] = im[f];
    }
}
