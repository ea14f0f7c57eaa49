/*
 * LDDMM on control points in double precision: the shooting of (q, p) and the vertices x
 * by the midpoint rule, and its exact reverse pass, as service/compute/lddmm.py writes them
 * in numpy (the reference the tests compare with). Build define: DIM (2 or 3).
 *
 * K(x, y) = exp(-c |x - y|^2 / 2), c = 1 / l_V^2.
 *   dq_i/dt = sum_j K_ij p_j
 *   dp_i/dt = c sum_j K_ij (p_i . p_j) (q_i - q_j)
 *   dx_m/dt = sum_j K(x_m, q_j) p_j
 *
 * The control points' path does not depend on the vertices, and each vertex moves (and its
 * cotangent moves back) on its own given that path, so the work is five launches:
 *   cp_forward     one work-group: (q, p) over every step, each state and midpoint kept
 *   x_forward      a work-item a vertex: its path through every step
 *   x_backward     a work-item a vertex: its cotangent back through every stage, the
 *                  weight e its velocity's VJP takes at each stage kept
 *   cp_vertices    a work-item a (stage, control point): what the vertices' VJPs give the
 *                  control point at that stage, sum_m over the vertices
 *   cp_backward    one work-group: the cotangents of (q, p) back through every stage
 * Arrays are row-major (count, DIM) doubles; a trajectory is (states, count, DIM), and the
 * stages are numbered 2k (at state k) and 2k + 1 (at midpoint k).
 */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

#ifndef DIM
#error "build with DIM (2 or 3)"
#endif
/* KEEP 1: K(x_m, q_j) of every stage kept (KX, (stages, m, n)) by x_forward for the reverse
   passes, which then read it instead of computing it again */
#ifndef KEEP
#define KEEP 0
#endif
/* KEEP_Q 1: K(q_i, q_j) of every stage kept (KQ, (stages, n, n)) by cp_forward for cp_backward */
#ifndef KEEP_Q
#define KEEP_Q 0
#endif

/* coordinate f of the four rows j .. j + 3 of a (count, DIM) array, in the lanes of one
   vector; HSUM adds a vector's lanes, in one fixed order */
#define LANES4(a, j, f) ((double4)((a)[(j) * DIM + (f)], (a)[((j) + 1) * DIM + (f)], (a)[((j) + 2) * DIM + (f)], \
                                    (a)[((j) + 3) * DIM + (f)]))

#define HSUM(v) (((v).s0 + (v).s1) + ((v).s2 + (v).s3))

inline double gauss(const __global double *a, const __global double *b, const double c)
{
    /* the squared distance summed coordinate by coordinate, as lddmm.gaussian */
    double r2 = (a[0] - b[0]) * (a[0] - b[0]);
    for (int f = 1; f < DIM; ++f)
        r2 += (a[f] - b[f]) * (a[f] - b[f]);
    return exp(-0.5 * c * r2);
}

inline double dot(const __global double *a, const __global double *b)
{
    double s = a[0] * b[0];
    for (int f = 1; f < DIM; ++f)
        s += a[f] * b[f];
    return s;
}

/* (dq_i, dp_i) at the state (q, p): written to dq, dp (DIM each); four control points j
   a vector, the rest one by one */
inline void cp_rates(const __global double *q, const __global double *p, const int n, const int i,
                     const double c, double *dq, double *dp, __global double *kept)
{
    const __global double *qi = q + i * DIM, *pi = p + i * DIM;
    double4 ws4 = (double4)(0.0), wq4[DIM], kp4[DIM];
    for (int f = 0; f < DIM; ++f)
        wq4[f] = kp4[f] = (double4)(0.0);
    int j = 0;
    for (; j + 4 <= n; j += 4) {
        double4 d = qi[0] - LANES4(q, j, 0), pp = pi[0] * LANES4(p, j, 0);
        double4 r2 = d * d;
        for (int f = 1; f < DIM; ++f) {
            d = qi[f] - LANES4(q, j, f);
            r2 += d * d;
            pp += pi[f] * LANES4(p, j, f);
        }
        const double4 k = exp(-0.5 * c * r2), w = k * pp;
#if KEEP_Q
        vstore4(k, 0, kept + j);
#endif
        ws4 += w;
        for (int f = 0; f < DIM; ++f) {
            kp4[f] += k * LANES4(p, j, f);
            wq4[f] += w * LANES4(q, j, f);
        }
    }
    double ws = HSUM(ws4), wq[DIM], kp[DIM];
    for (int f = 0; f < DIM; ++f) {
        wq[f] = HSUM(wq4[f]);
        kp[f] = HSUM(kp4[f]);
    }
    for (; j < n; ++j) {
        const double k = gauss(qi, q + j * DIM, c);
#if KEEP_Q
        kept[j] = k;
#endif
        const double w = k * dot(pi, p + j * DIM);
        ws += w;
        for (int f = 0; f < DIM; ++f) {
            kp[f] += k * p[j * DIM + f];
            wq[f] += w * q[j * DIM + f];
        }
    }
    for (int f = 0; f < DIM; ++f) {
        dq[f] = kp[f];
        dp[f] = c * (qi[f] * ws - wq[f]);
    }
}

__kernel void cp_forward(__global double *Q, __global double *P, __global double *QM, __global double *PM,
                         __global double *KQ, const int n, const int steps, const double c, const double h)
{
    const int lid = get_local_id(0), L = get_local_size(0);
    for (int k = 0; k < steps; ++k) {
        const __global double *q = Q + k * n * DIM, *p = P + k * n * DIM;
        for (int i = lid; i < n; i += L) {
            double dq[DIM], dp[DIM];
            cp_rates(q, p, n, i, c, dq, dp, KQ + ((size_t)(2 * k) * n + i) * n);
            for (int f = 0; f < DIM; ++f) {
                QM[(k * n + i) * DIM + f] = q[i * DIM + f] + 0.5 * h * dq[f];
                PM[(k * n + i) * DIM + f] = p[i * DIM + f] + 0.5 * h * dp[f];
            }
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
        for (int i = lid; i < n; i += L) {
            double dq[DIM], dp[DIM];
            cp_rates(QM + k * n * DIM, PM + k * n * DIM, n, i, c, dq, dp, KQ + ((size_t)(2 * k + 1) * n + i) * n);
            for (int f = 0; f < DIM; ++f) {
                Q[((k + 1) * n + i) * DIM + f] = q[i * DIM + f] + h * dq[f];
                P[((k + 1) * n + i) * DIM + f] = p[i * DIM + f] + h * dp[f];
            }
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
    }
}

/* v(x) = sum_j K(x, q_j) p_j at one point, four control points a vector */
inline void velocity(const double *x, const __global double *q, const __global double *p, const int n,
                     const double c, double *v, __global double *kept)
{
    double4 acc[DIM];
    for (int f = 0; f < DIM; ++f)
        acc[f] = (double4)(0.0);
    int j = 0;
    for (; j + 4 <= n; j += 4) {
        double4 d = x[0] - LANES4(q, j, 0);
        double4 r2 = d * d;
        for (int f = 1; f < DIM; ++f) {
            d = x[f] - LANES4(q, j, f);
            r2 += d * d;
        }
        const double4 k = exp(-0.5 * c * r2);
#if KEEP
        vstore4(k, 0, kept + j);
#endif
        for (int f = 0; f < DIM; ++f)
            acc[f] += k * LANES4(p, j, f);
    }
    for (int f = 0; f < DIM; ++f)
        v[f] = HSUM(acc[f]);
    for (; j < n; ++j) {
        double r2 = (x[0] - q[j * DIM]) * (x[0] - q[j * DIM]);
        for (int f = 1; f < DIM; ++f)
            r2 += (x[f] - q[j * DIM + f]) * (x[f] - q[j * DIM + f]);
        const double k = exp(-0.5 * c * r2);
#if KEEP
        kept[j] = k;
#endif
        for (int f = 0; f < DIM; ++f)
            v[f] += k * p[j * DIM + f];
    }
}

__kernel void x_forward(const __global double *Q, const __global double *P, const __global double *QM,
                        const __global double *PM, __global double *X, __global double *XM, __global double *KX,
                        const int n, const int m, const int steps, const double c, const double h)
{
    const int v = get_global_id(0);
    if (v >= m)
        return;
    double x[DIM], xm[DIM], vel[DIM];
    for (int f = 0; f < DIM; ++f)
        x[f] = X[v * DIM + f];
    for (int k = 0; k < steps; ++k) {
        velocity(x, Q + k * n * DIM, P + k * n * DIM, n, c, vel, KX + ((size_t)(2 * k) * m + v) * n);
        for (int f = 0; f < DIM; ++f)
            XM[(k * m + v) * DIM + f] = xm[f] = x[f] + 0.5 * h * vel[f];
        velocity(xm, QM + k * n * DIM, PM + k * n * DIM, n, c, vel, KX + ((size_t)(2 * k + 1) * m + v) * n);
        for (int f = 0; f < DIM; ++f)
            X[((k + 1) * m + v) * DIM + f] = x[f] = x[f] + h * vel[f];
    }
}

/* the vertex part of the velocity's VJP: -c (x sum_j w_j - sum_j w_j q_j),
   w_j = K(x, q_j) (e . p_j), four control points a vector */
inline void x_vjp(const double *x, const double *e, const __global double *q, const __global double *p,
                  const int n, const double c, double *out, const __global double *kept)
{
    double4 ws4 = (double4)(0.0), wq4[DIM];
    for (int f = 0; f < DIM; ++f)
        wq4[f] = (double4)(0.0);
    int j = 0;
    for (; j + 4 <= n; j += 4) {
        double4 d = x[0] - LANES4(q, j, 0), ep = e[0] * LANES4(p, j, 0);
        double4 r2 = d * d;
        for (int f = 1; f < DIM; ++f) {
            d = x[f] - LANES4(q, j, f);
            r2 += d * d;
            ep += e[f] * LANES4(p, j, f);
        }
#if KEEP
        const double4 w = vload4(0, kept + j) * ep;
#else
        const double4 w = exp(-0.5 * c * r2) * ep;
#endif
        ws4 += w;
        for (int f = 0; f < DIM; ++f)
            wq4[f] += w * LANES4(q, j, f);
    }
    double ws = HSUM(ws4), wq[DIM];
    for (int f = 0; f < DIM; ++f)
        wq[f] = HSUM(wq4[f]);
    for (; j < n; ++j) {
        double r2 = (x[0] - q[j * DIM]) * (x[0] - q[j * DIM]);
        double ep = e[0] * p[j * DIM];
        for (int f = 1; f < DIM; ++f) {
            r2 += (x[f] - q[j * DIM + f]) * (x[f] - q[j * DIM + f]);
            ep += e[f] * p[j * DIM + f];
        }
#if KEEP
        const double w = kept[j] * ep;
#else
        const double w = exp(-0.5 * c * r2) * ep;
#endif
        ws += w;
        for (int f = 0; f < DIM; ++f)
            wq[f] += w * q[j * DIM + f];
    }
    for (int f = 0; f < DIM; ++f)
        out[f] = -c * (x[f] * ws - wq[f]);
}

__kernel void x_backward(const __global double *Q, const __global double *P, const __global double *QM,
                         const __global double *PM, const __global double *X, const __global double *XM,
                         const __global double *GX, __global double *E, const __global double *KX, const int n,
                         const int m, const int steps, const double c, const double h)
{
    const int v = get_global_id(0);
    if (v >= m)
        return;
    double g[DIM], e[DIM], x[DIM], mx[DIM], sx[DIM];
    for (int f = 0; f < DIM; ++f)
        g[f] = GX[v * DIM + f];
    for (int k = steps - 1; k >= 0; --k) {
        /* second stage, at midpoint k, weighted h g */
        for (int f = 0; f < DIM; ++f) {
            e[f] = h * g[f];
            E[((2 * k + 1) * m + v) * DIM + f] = e[f];
            x[f] = XM[(k * m + v) * DIM + f];
        }
        x_vjp(x, e, QM + k * n * DIM, PM + k * n * DIM, n, c, mx, KX + ((size_t)(2 * k + 1) * m + v) * n);
        /* first stage, at state k, weighted h/2 of the midpoint's cotangent */
        for (int f = 0; f < DIM; ++f) {
            e[f] = 0.5 * h * mx[f];
            E[(2 * k * m + v) * DIM + f] = e[f];
            x[f] = X[(k * m + v) * DIM + f];
        }
        x_vjp(x, e, Q + k * n * DIM, P + k * n * DIM, n, c, sx, KX + ((size_t)(2 * k) * m + v) * n);
        for (int f = 0; f < DIM; ++f)
            g[f] = g[f] + mx[f] + sx[f];
    }
}

/* per (stage s, control point j): the vertices' share of the cotangents of q_j and p_j,
   -c (q_j sum_m w_mj - sum_m w_mj x_m) and sum_m K_mj e_m, w_mj = K_mj (e_m . p_j) */
__kernel void cp_vertices(const __global double *Q, const __global double *P, const __global double *QM,
                          const __global double *PM, const __global double *X, const __global double *XM,
                          const __global double *E, const __global double *KX, __global double *CQ,
                          __global double *CP, const int n, const int m, const int steps, const double c)
{
    const int id = get_global_id(0);
    if (id >= 2 * steps * n)
        return;
    const int s = id / n, j = id % n, k = s / 2;
    const __global double *q = (s % 2 ? QM : Q) + k * n * DIM, *p = (s % 2 ? PM : P) + k * n * DIM;
    const __global double *x = (s % 2 ? XM : X) + k * m * DIM, *e = E + s * m * DIM;
    const __global double *qj = q + j * DIM, *pj = p + j * DIM;
    double4 ws4 = (double4)(0.0), wx4[DIM], ke4[DIM];
    for (int f = 0; f < DIM; ++f)
        wx4[f] = ke4[f] = (double4)(0.0);
    int v = 0;
    for (; v + 4 <= m; v += 4) {  /* four vertices a vector */
        double4 d = LANES4(x, v, 0) - qj[0], ep = LANES4(e, v, 0) * pj[0];
        double4 r2 = d * d;
        for (int f = 1; f < DIM; ++f) {
            d = LANES4(x, v, f) - qj[f];
            r2 += d * d;
            ep += LANES4(e, v, f) * pj[f];
        }
#if KEEP
        const __global double *kept = KX + ((size_t)s * m + v) * n + j;
        const double4 kv = (double4)(kept[0], kept[n], kept[2 * n], kept[3 * n]), w = kv * ep;
#else
        const double4 kv = exp(-0.5 * c * r2), w = kv * ep;
#endif
        ws4 += w;
        for (int f = 0; f < DIM; ++f) {
            wx4[f] += w * LANES4(x, v, f);
            ke4[f] += kv * LANES4(e, v, f);
        }
    }
    double ws = HSUM(ws4), wx[DIM], ke[DIM];
    for (int f = 0; f < DIM; ++f) {
        wx[f] = HSUM(wx4[f]);
        ke[f] = HSUM(ke4[f]);
    }
    for (; v < m; ++v) {
#if KEEP
        const double kv = KX[((size_t)s * m + v) * n + j];
#else
        const double kv = gauss(x + v * DIM, qj, c);
#endif
        const double w = kv * dot(e + v * DIM, pj);
        ws += w;
        for (int f = 0; f < DIM; ++f) {
            wx[f] += w * x[v * DIM + f];
            ke[f] += kv * e[v * DIM + f];
        }
    }
    for (int f = 0; f < DIM; ++f) {
        CQ[(s * n + j) * DIM + f] = -c * (q[j * DIM + f] * ws - wx[f]);
        CP[(s * n + j) * DIM + f] = ke[f];
    }
}

/* the VJP of the rates (dq/dt, dp/dt) at (q, p) weighted (a, b), row i, as lddmm._rates_vjp;
   four control points j a vector, the rest one by one */
inline void cp_vjp(const __global double *q, const __global double *p, const __global double *a,
                   const __global double *b, const int n, const int i, const double c, double *gq, double *gp,
                   const __global double *kept)
{
    const __global double *qi = q + i * DIM, *pi = p + i * DIM, *ai = a + i * DIM, *bi = b + i * DIM;
    const double bq_i = dot(bi, qi);
    double4 w1s4 = (double4)(0.0), w2s4 = (double4)(0.0), kps4 = (double4)(0.0);
    double4 w1q4[DIM], w2q4[DIM], kpb4[DIM], ka4[DIM], kbp4[DIM];
    for (int f = 0; f < DIM; ++f)
        w1q4[f] = w2q4[f] = kpb4[f] = ka4[f] = kbp4[f] = (double4)(0.0);
    int j = 0;
    for (; j + 4 <= n; j += 4) {
        double4 d = qi[0] - LANES4(q, j, 0);
        double4 r2 = d * d;
        double4 ap = ai[0] * LANES4(p, j, 0) + LANES4(a, j, 0) * pi[0];
        double4 bqj = bi[0] * LANES4(q, j, 0), bjqj = LANES4(b, j, 0) * LANES4(q, j, 0);
        double4 bjqi = LANES4(b, j, 0) * qi[0], pp = pi[0] * LANES4(p, j, 0);
        for (int f = 1; f < DIM; ++f) {
            d = qi[f] - LANES4(q, j, f);
            r2 += d * d;
            ap += ai[f] * LANES4(p, j, f) + LANES4(a, j, f) * pi[f];
            bqj += bi[f] * LANES4(q, j, f);
            bjqj += LANES4(b, j, f) * LANES4(q, j, f);
            bjqi += LANES4(b, j, f) * qi[f];
            pp += pi[f] * LANES4(p, j, f);
        }
#if KEEP_Q
        const double4 k = vload4(0, kept + j);
#else
        const double4 k = exp(-0.5 * c * r2);
#endif
        const double4 w1 = k * ap;
        const double4 bd_ij = bq_i - bqj, bd_ji = bjqj - bjqi;
        const double4 kpp = k * pp;
        const double4 w2 = kpp * bd_ij + kpp * bd_ji;
        const double4 kb = k * (bd_ij + bd_ji);
        w1s4 += w1;
        w2s4 += w2;
        kps4 += kpp;
        for (int f = 0; f < DIM; ++f) {
            w1q4[f] += w1 * LANES4(q, j, f);
            w2q4[f] += w2 * LANES4(q, j, f);
            kpb4[f] += kpp * LANES4(b, j, f);
            ka4[f] += k * LANES4(a, j, f);
            kbp4[f] += kb * LANES4(p, j, f);
        }
    }
    double w1s = HSUM(w1s4), w2s = HSUM(w2s4), kps = HSUM(kps4);
    double w1q[DIM], w2q[DIM], kpb[DIM], ka[DIM], kbp[DIM];
    for (int f = 0; f < DIM; ++f) {
        w1q[f] = HSUM(w1q4[f]);
        w2q[f] = HSUM(w2q4[f]);
        kpb[f] = HSUM(kpb4[f]);
        ka[f] = HSUM(ka4[f]);
        kbp[f] = HSUM(kbp4[f]);
    }
    for (; j < n; ++j) {
        const __global double *qj = q + j * DIM, *pj = p + j * DIM, *aj = a + j * DIM, *bj = b + j * DIM;
#if KEEP_Q
        const double k = kept[j];
#else
        const double k = gauss(qi, qj, c);
#endif
        const double w1 = k * (dot(ai, pj) + dot(aj, pi));
        const double bd_ij = bq_i - dot(bi, qj), bd_ji = dot(bj, qj) - dot(bj, qi);
        const double kpp = k * dot(pi, pj);
        const double w2 = kpp * bd_ij + kpp * bd_ji;
        const double kb = k * (bd_ij + bd_ji);
        w1s += w1;
        w2s += w2;
        kps += kpp;
        for (int f = 0; f < DIM; ++f) {
            w1q[f] += w1 * qj[f];
            w2q[f] += w2 * qj[f];
            kpb[f] += kpp * bj[f];
            ka[f] += k * aj[f];
            kbp[f] += kb * pj[f];
        }
    }
    for (int f = 0; f < DIM; ++f) {
        gq[f] = -c * (qi[f] * w1s - w1q[f]) + c * (bi[f] * kps - kpb[f]) - c * c * (qi[f] * w2s - w2q[f]);
        gp[f] = ka[f] + c * kbp[f];
    }
}

__kernel void cp_backward(const __global double *Q, const __global double *P, const __global double *QM,
                          const __global double *PM, const __global double *KQ, const __global double *CQ,
                          const __global double *CP, __global double *GQ, __global double *GP, __global double *WA, __global double *WB,
                          __global double *MQ, __global double *MP, const int n, const int steps, const double c,
                          const double h)
{
    const int lid = get_local_id(0), L = get_local_size(0);
    for (int i = lid; i < n; i += L)
        for (int f = 0; f < DIM; ++f)
            GQ[i * DIM + f] = GP[i * DIM + f] = 0.0;
    barrier(CLK_GLOBAL_MEM_FENCE);
    for (int k = steps - 1; k >= 0; --k) {
        for (int i = lid; i < n; i += L)
            for (int f = 0; f < DIM; ++f) {
                WA[i * DIM + f] = h * GQ[i * DIM + f];
                WB[i * DIM + f] = h * GP[i * DIM + f];
            }
        barrier(CLK_GLOBAL_MEM_FENCE);
        const int s2 = 2 * k + 1;
        for (int i = lid; i < n; i += L) {
            double gq[DIM], gp[DIM];
            cp_vjp(QM + k * n * DIM, PM + k * n * DIM, WA, WB, n, i, c, gq, gp, KQ + ((size_t)s2 * n + i) * n);
            for (int f = 0; f < DIM; ++f) {
                MQ[i * DIM + f] = gq[f] + CQ[(s2 * n + i) * DIM + f];
                MP[i * DIM + f] = gp[f] + CP[(s2 * n + i) * DIM + f];
            }
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
        for (int i = lid; i < n; i += L)
            for (int f = 0; f < DIM; ++f) {
                WA[i * DIM + f] = 0.5 * h * MQ[i * DIM + f];
                WB[i * DIM + f] = 0.5 * h * MP[i * DIM + f];
            }
        barrier(CLK_GLOBAL_MEM_FENCE);
        const int s1 = 2 * k;
        for (int i = lid; i < n; i += L) {
            double gq[DIM], gp[DIM];
            cp_vjp(Q + k * n * DIM, P + k * n * DIM, WA, WB, n, i, c, gq, gp, KQ + ((size_t)s1 * n + i) * n);
            for (int f = 0; f < DIM; ++f) {
                GQ[i * DIM + f] = GQ[i * DIM + f] + MQ[i * DIM + f] + (gq[f] + CQ[(s1 * n + i) * DIM + f]);
                GP[i * DIM + f] = GP[i * DIM + f] + MP[i * DIM + f] + (gp[f] + CP[(s1 * n + i) * DIM + f]);
            }
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
    }
}
