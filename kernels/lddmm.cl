/*
 * LDDMM on control points in double precision: the shooting of (q, p) and the vertices x
 * by the midpoint rule, and its exact reverse pass, as service/compute/lddmm.py writes them
 * in numpy (the reference the tests compare with). Build defines: DIM (2 or 3), LW and XV
 * (below).
 *
 * K(x, y) = exp(-c |x - y|^2 / 2), c = 1 / l_V^2.
 *   dq_i/dt = sum_j K_ij p_j
 *   dp_i/dt = c sum_j K_ij (p_i . p_j) (q_i - q_j)
 *   dx_m/dt = sum_j K(x_m, q_j) p_j
 *
 * The control points' path does not depend on the vertices, and each vertex moves (and its
 * cotangent moves back) on its own given that path, so the work is four launches (each
 * over a batch of independent registrations, its second dimension):
 *   cp_forward     one work-group a registration: (q, p) over every step, each state and
 *                  midpoint kept
 *   x_forward      a work-item LW vertices (a lane each): their paths through every step
 *   x_backward     a work-item XV vectors of LW vertices: their cotangents back through
 *                  every stage, and at each stage what they give each control point,
 *                  summed over its vertices (each kernel value computed once for both);
 *                  its cotangent at t = 0 written over the one at t = 1 it read (GX)
 *   cp_backward    one work-group a registration: the cotangents of (q, p) back through
 *                  every stage, taking at each the vertices' share: x_backward's sums
 *                  added over its work-items
 *
 * Layout: an array of `count` rows is stored coordinate-major, (DIM, count) doubles, so
 * that LW consecutive rows' coordinate f are one vector load; a trajectory is (states,
 * DIM, count), and the stages are numbered 2k (at state k) and 2k + 1 (at midpoint k).
 * The host pads the control points (n) and the vertices (m) to multiples of LW: padded
 * control points carry zero momenta, and so move nothing and take no cotangent (every term
 * they enter is a product with their p or their cotangent, exactly zero), padded vertices a
 * zero gradient; every loop then runs over whole vectors.
 */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

#ifndef DIM
#error "build with DIM (2 or 3)"
#endif
/* LW: rows a vector (4, 8 or 16; the host pads every count to a multiple of it). K is
   computed again in the reverse pass rather than kept: with the polynomial exp that is
   faster than the memory traffic of keeping it (docs/performance.md) */
#ifndef LW
#define LW 16
#endif

/* exp(-c r2 / 2) by kexp2.h's polynomial, LW lanes at once (PoCL's builtin exp is an
   out-of-line call that sends every live vector through the stack) */
#define REAL_DOUBLE 1
#define VW LW
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
typedef double real_t;
typedef CAT(double, LW) realv;
typedef realv vec;
#include "kexp2.h"
#include "vectors.h"

inline vec gaussv(const double c, const vec r2)
{
    return kexp2((-0.5 * c * 1.4426950408889634) * r2);
}

/* coordinate f of row j of a (DIM, count) array, and of its rows j .. j + LW - 1 as one vector */
#define AT(a, count, j, f) ((a)[(f) * (count) + (j)])
#define LANES(a, count, j, f) VLOAD_AS(__global, double, 0, (a) + (f) * (count) + (j))

/* a vector's lanes added in one fixed order: its halves added, vector by vector, down to
   one lane (log2 LW vector additions instead of LW - 1 scalar ones of lanes taken apart) */
inline double hsum(const vec v)
{
#if LW == 16
    const double8 h8 = v.lo + v.hi;
    const double4 h4 = h8.lo + h8.hi;
#elif LW == 8
    const double4 h4 = v.lo + v.hi;
#else
    const double4 h4 = v;
#endif
    const double2 h2 = h4.lo + h4.hi;
    return h2.x + h2.y;
}

/* Batches: a launch's second dimension numbers the registrations it runs side by side, each
   with its own arrays, one after the other in every buffer; these move a kernel's
   pointers onto registration b's: a trajectory (steps + 1 states), the midpoints (steps),
   the stages (2 steps), or one array, each of `rows` numbers (n DIM or m DIM) */
#define STATES(a, rows) (a) += (size_t)b * (steps + 1) * (rows)
#define MIDS(a, rows) (a) += (size_t)b * steps * (rows)
#define STAGES(a, rows) (a) += (size_t)b * 2 * steps * (rows)
#define ONE(a, rows) (a) += (size_t)b * (rows)

/* (dq_i, dp_i) at the state (q, p) of n rows: written to dq, dp (DIM each) */
inline void cp_rates(const __global double *q, const __global double *p, const int n, const int i,
                     const double c, double *dq, double *dp)
{
    double qi[DIM], pi[DIM];
    for (int f = 0; f < DIM; ++f) {
        qi[f] = AT(q, n, i, f);
        pi[f] = AT(p, n, i, f);
    }
    vec wsv = (vec)(0.0), wqv[DIM], kpv[DIM];
    for (int f = 0; f < DIM; ++f)
        wqv[f] = kpv[f] = (vec)(0.0);
    for (int j = 0; j < n; j += LW) {
        vec d = qi[0] - LANES(q, n, j, 0), pp = pi[0] * LANES(p, n, j, 0);
        vec r2 = d * d;
        for (int f = 1; f < DIM; ++f) {
            d = qi[f] - LANES(q, n, j, f);
            r2 += d * d;
            pp += pi[f] * LANES(p, n, j, f);
        }
        const vec k = gaussv(c, r2), w = k * pp;
        wsv += w;
        for (int f = 0; f < DIM; ++f) {
            kpv[f] += k * LANES(p, n, j, f);
            wqv[f] += w * LANES(q, n, j, f);
        }
    }
    const double ws = hsum(wsv);
    for (int f = 0; f < DIM; ++f) {
        dq[f] = hsum(kpv[f]);
        dp[f] = c * (qi[f] * ws - hsum(wqv[f]));
    }
}

__kernel void cp_forward(const __global double *Q0, const __global double *P0, __global double *Q, __global double *P,
                         __global double *QM, __global double *PM, const int n, const int steps, const double c,
                         const double h)
{
    const int lid = get_local_id(0), L = get_local_size(0), nd = n * DIM, b = get_global_id(1);
    ONE(Q0, nd);
    ONE(P0, nd);
    STATES(Q, nd);
    STATES(P, nd);
    MIDS(QM, nd);
    MIDS(PM, nd);
    for (int r = lid; r < nd; r += L) {
        Q[r] = Q0[r];
        P[r] = P0[r];
    }
    barrier(CLK_GLOBAL_MEM_FENCE);
    for (int k = 0; k < steps; ++k) {
        const __global double *q = Q + k * nd, *p = P + k * nd;
        for (int i = lid; i < n; i += L) {
            double dq[DIM], dp[DIM];
            cp_rates(q, p, n, i, c, dq, dp);
            for (int f = 0; f < DIM; ++f) {
                AT(QM + k * nd, n, i, f) = AT(q, n, i, f) + 0.5 * h * dq[f];
                AT(PM + k * nd, n, i, f) = AT(p, n, i, f) + 0.5 * h * dp[f];
            }
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
        for (int i = lid; i < n; i += L) {
            double dq[DIM], dp[DIM];
            cp_rates(QM + k * nd, PM + k * nd, n, i, c, dq, dp);
            for (int f = 0; f < DIM; ++f) {
                AT(Q + (k + 1) * nd, n, i, f) = AT(q, n, i, f) + h * dq[f];
                AT(P + (k + 1) * nd, n, i, f) = AT(p, n, i, f) + h * dp[f];
            }
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
    }
}

/* The vertex passes: LW vertices a work-item, one a lane, the control points a loop (each
   control point's numbers read once for LW vertices, and no lanes added together). */
#define STORE_LANES(a, count, j, f, v) VSTORE_AS(__global, double, (v), 0, (a) + (f) * (count) + (j))

/* v(x) = sum_j K(x, q_j) p_j at LW points x (DIM vectors) */
inline void velocity(const vec *x, const __global double *q, const __global double *p, const int n,
                     const double c, vec *v)
{
    for (int f = 0; f < DIM; ++f)
        v[f] = (vec)(0.0);
    for (int j = 0; j < n; ++j) {
        vec d = x[0] - AT(q, n, j, 0);
        vec r2 = d * d;
        for (int f = 1; f < DIM; ++f) {
            d = x[f] - AT(q, n, j, f);
            r2 += d * d;
        }
        const vec k = gaussv(c, r2);
        for (int f = 0; f < DIM; ++f)
            v[f] += k * AT(p, n, j, f);
    }
}

__kernel void x_forward(const __global double *Q, const __global double *P, const __global double *QM,
                        const __global double *PM, const __global double *X0, __global double *X,
                        __global double *XM, __global double *XF, const int n, const int m, const int steps,
                        const double c, const double h)
{
    const int v = LW * get_global_id(0), nd = n * DIM, md = m * DIM, b = get_global_id(1);
    if (v >= m)
        return;
    STATES(Q, nd);
    STATES(P, nd);
    MIDS(QM, nd);
    MIDS(PM, nd);
    ONE(X0, md);
    STATES(X, md);
    MIDS(XM, md);
    ONE(XF, md);
    vec x[DIM], xm[DIM], vel[DIM];
    for (int f = 0; f < DIM; ++f) {
        x[f] = LANES(X0, m, v, f);
        STORE_LANES(X, m, v, f, x[f]);
    }
    for (int k = 0; k < steps; ++k) {
        velocity(x, Q + k * nd, P + k * nd, n, c, vel);
        for (int f = 0; f < DIM; ++f) {
            xm[f] = x[f] + 0.5 * h * vel[f];
            STORE_LANES(XM + k * md, m, v, f, xm[f]);
        }
        velocity(xm, QM + k * nd, PM + k * nd, n, c, vel);
        for (int f = 0; f < DIM; ++f) {
            x[f] = x[f] + h * vel[f];
            STORE_LANES(X + (k + 1) * md, m, v, f, x[f]);
        }
    }
    for (int f = 0; f < DIM; ++f)
        STORE_LANES(XF, m, v, f, x[f]);
}

/* The reverse pass over the vertices: a work-item XV vectors of LW vertices (the last one the
   rest), their cotangents back through every stage. At stage s the velocity's VJP at a vertex
   x_m with weight e_m = (h or h/2) times its cotangent sums over the control points
     w_mj = K(x_m, q_j) (e_m . p_j):  the vertex's part  -c (x_m sum_j w_mj - sum_j w_mj q_j),
   and gives control point j  -c (q_j sum_m w_mj - sum_m w_mj x_m)  (to q) and
   sum_m K_mj e_m  (to p). Each K_mj is computed once for both: the control points' sums
   (sum_m w_mj, sum_m w_mj x_m, sum_m K_mj e_m: SUMS numbers) are added over the work-item's
   vertices, its XV vectors lane by lane and their lanes once, and written for the control
   points' reverse pass to add over the work-items (vertex_share; a work-item's own rows: no
   two write the same number). A registration's vectors a work-item and work-items are its
   own (VX: two ints a registration, the host's lddmm.reverse_items), at most XV and `items`:
   a batch's registration sums as it would alone (vectors past its own are zero padding, whose
   terms are exact zeros). */
#define SUMS (1 + 2 * DIM)
#ifndef XV
#define XV 16
#endif

__kernel void x_backward(const __global double *Q, const __global double *P, const __global double *QM,
                         const __global double *PM, const __global double *X, const __global double *XM,
                         __global double *GX, __global double *PART, const __global int *VX, const int n,
                         const int m, const int steps, const double c, const double h, const int items)
{
    const int it = get_global_id(0), nd = n * DIM, md = m * DIM, b = get_global_id(1);
    const int xv = VX[2 * b];
    if (it >= VX[2 * b + 1])
        return;
    const int v0 = xv * LW * it, nu = min(xv, (m - v0) / LW);
    STATES(Q, nd);
    STATES(P, nd);
    MIDS(QM, nd);
    MIDS(PM, nd);
    STATES(X, md);
    MIDS(XM, md);
    ONE(GX, md);
    PART += (size_t)b * 2 * steps * items * n * SUMS;
    vec g[XV][DIM], e[XV][DIM], x[XV][DIM], mx[XV][DIM], ws[XV], wq[XV][DIM];
    for (int u = 0; u < nu; ++u)
        for (int f = 0; f < DIM; ++f)
            g[u][f] = LANES(GX, m, v0 + u * LW, f);
    /* stage 2k + 1 (midpoint k) weighted h g, then stage 2k (state k) weighted h/2 of the
       midpoint's cotangent mx; after both g = g + mx + sx */
    for (int s = 2 * steps - 1; s >= 0; --s) {
        const int k = s / 2, mid = s % 2;
        const __global double *q = (mid ? QM : Q) + k * nd, *p = (mid ? PM : P) + k * nd;
        const __global double *xs = (mid ? XM : X) + k * md;
        for (int u = 0; u < nu; ++u) {
            ws[u] = (vec)(0.0);
            for (int f = 0; f < DIM; ++f) {
                e[u][f] = mid ? h * g[u][f] : 0.5 * h * mx[u][f];
                x[u][f] = LANES(xs, m, v0 + u * LW, f);
                wq[u][f] = (vec)(0.0);
            }
        }
        __global double *part = PART + ((size_t)s * items + it) * n * SUMS;
        for (int j = 0; j < n; ++j) {
            double qj[DIM], pj[DIM];
            for (int f = 0; f < DIM; ++f) {
                qj[f] = AT(q, n, j, f);
                pj[f] = AT(p, n, j, f);
            }
            vec sw = (vec)(0.0), swx[DIM], ske[DIM];
            for (int f = 0; f < DIM; ++f)
                swx[f] = ske[f] = (vec)(0.0);
            for (int u = 0; u < nu; ++u) {
                vec d = x[u][0] - qj[0], ep = e[u][0] * pj[0];
                vec r2 = d * d;
                for (int f = 1; f < DIM; ++f) {
                    d = x[u][f] - qj[f];
                    r2 += d * d;
                    ep += e[u][f] * pj[f];
                }
                const vec kv = gaussv(c, r2), w = kv * ep;
                ws[u] += w;
                sw += w;
                for (int f = 0; f < DIM; ++f) {
                    wq[u][f] += w * qj[f];
                    swx[f] += w * x[u][f];
                    ske[f] += kv * e[u][f];
                }
            }
            __global double *r = part + (size_t)j * SUMS;
            r[0] = hsum(sw);
            for (int f = 0; f < DIM; ++f) {
                r[1 + f] = hsum(swx[f]);
                r[1 + DIM + f] = hsum(ske[f]);
            }
        }
        for (int u = 0; u < nu; ++u)
            for (int f = 0; f < DIM; ++f) {
                const vec o = -c * (x[u][f] * ws[u] - wq[u][f]);
                if (mid)
                    mx[u][f] = o;
                else
                    g[u][f] = g[u][f] + mx[u][f] + o;
            }
    }
    /* the cotangent of the vertex at t = 0, in place of the one at t = 1 (an atlas's
       template moves: its gradient) */
    for (int u = 0; u < nu; ++u)
        for (int f = 0; f < DIM; ++f)
            STORE_LANES(GX, m, v0 + u * LW, f, g[u][f]);
}

/* the VJP of the rates (dq/dt, dp/dt) at (q, p) weighted (s a, s b), row i, as lddmm._rates_vjp
   (the weights scaled as they are read: the bits of scaling them first) */
inline void cp_vjp(const __global double *q, const __global double *p, const __global double *a,
                   const __global double *b, const double s, const int n, const int i, const double c, double *gq,
                   double *gp)
{
    double qi[DIM], pi[DIM], ai[DIM], bi[DIM];
    for (int f = 0; f < DIM; ++f) {
        qi[f] = AT(q, n, i, f);
        pi[f] = AT(p, n, i, f);
        ai[f] = s * AT(a, n, i, f);
        bi[f] = s * AT(b, n, i, f);
    }
    double bq_i = bi[0] * qi[0];
    for (int f = 1; f < DIM; ++f)
        bq_i += bi[f] * qi[f];
    vec w1sv = (vec)(0.0), w2sv = (vec)(0.0), kpsv = (vec)(0.0);
    vec w1qv[DIM], w2qv[DIM], kpbv[DIM], kav[DIM], kbpv[DIM];
    for (int f = 0; f < DIM; ++f)
        w1qv[f] = w2qv[f] = kpbv[f] = kav[f] = kbpv[f] = (vec)(0.0);
    for (int j = 0; j < n; j += LW) {
        vec d = qi[0] - LANES(q, n, j, 0);
        vec r2 = d * d;
        vec ap = ai[0] * LANES(p, n, j, 0) + s * LANES(a, n, j, 0) * pi[0];
        vec bqj = bi[0] * LANES(q, n, j, 0), bjqj = s * LANES(b, n, j, 0) * LANES(q, n, j, 0);
        vec bjqi = s * LANES(b, n, j, 0) * qi[0], pp = pi[0] * LANES(p, n, j, 0);
        for (int f = 1; f < DIM; ++f) {
            d = qi[f] - LANES(q, n, j, f);
            r2 += d * d;
            ap += ai[f] * LANES(p, n, j, f) + s * LANES(a, n, j, f) * pi[f];
            bqj += bi[f] * LANES(q, n, j, f);
            bjqj += s * LANES(b, n, j, f) * LANES(q, n, j, f);
            bjqi += s * LANES(b, n, j, f) * qi[f];
            pp += pi[f] * LANES(p, n, j, f);
        }
        const vec k = gaussv(c, r2);
        const vec w1 = k * ap;
        const vec bd_ij = bq_i - bqj, bd_ji = bjqj - bjqi;
        const vec kpp = k * pp;
        const vec w2 = kpp * bd_ij + kpp * bd_ji;
        const vec kb = k * (bd_ij + bd_ji);
        w1sv += w1;
        w2sv += w2;
        kpsv += kpp;
        for (int f = 0; f < DIM; ++f) {
            w1qv[f] += w1 * LANES(q, n, j, f);
            w2qv[f] += w2 * LANES(q, n, j, f);
            kpbv[f] += kpp * s * LANES(b, n, j, f);
            kav[f] += k * s * LANES(a, n, j, f);
            kbpv[f] += kb * LANES(p, n, j, f);
        }
    }
    const double w1s = hsum(w1sv), w2s = hsum(w2sv), kps = hsum(kpsv);
    for (int f = 0; f < DIM; ++f) {
        gq[f] = -c * (qi[f] * w1s - hsum(w1qv[f])) + c * (bi[f] * kps - hsum(kpbv[f]))
                - c * c * (qi[f] * w2s - hsum(w2qv[f]));
        gp[f] = hsum(kav[f]) + c * hsum(kbpv[f]);
    }
}

/* control point i's share of the vertices' VJPs at a stage, from x_backward's sums there
   ((items, n, SUMS) doubles, the first `own` the registration's), added over its work-items
   in their order: to q
   -c (q_i sum_m w_mi - sum_m w_mi x_m), to p sum_m K_mi e_m */
inline void vertex_share(const __global double *sums, const int own, const __global double *q, const int n,
                         const int i, const double c, double *vq, double *vp)
{
    double a[SUMS];
    for (int t = 0; t < SUMS; ++t)
        a[t] = 0.0;
    for (int it = 0; it < own; ++it)
        for (int t = 0; t < SUMS; ++t)
            a[t] += sums[((size_t)it * n + i) * SUMS + t];
    for (int f = 0; f < DIM; ++f) {
        vq[f] = -c * (AT(q, n, i, f) * a[0] - a[1 + f]);
        vp[f] = a[1 + DIM + f];
    }
}

/* row i of stage s back through the rates at (q, p): out = VJP(q, p; scale w) + V, V the
   vertices' share (vertex_share of the stage's sums), and with `add` also plus the out and
   w rows it had (the state's cotangent taking the midpoint's):
     midpoint k: M = VJP(mid k; h G) + V[2k + 1]
     state k:    G = G + M + VJP(state k; h/2 M) + V[2k]
   a work-item writes only its own row of out, which no other reads in the same stage */
inline void cp_back_row(const __global double *q, const __global double *p, const __global double *wq,
                        const __global double *wp, const double scale, const __global double *sums,
                        const int own, __global double *oq, __global double *op, const int add, const int n,
                        const int i, const double c)
{
    double gq[DIM], gp[DIM], vq[DIM], vp[DIM];
    cp_vjp(q, p, wq, wp, scale, n, i, c, gq, gp);
    vertex_share(sums, own, q, n, i, c, vq, vp);
    for (int f = 0; f < DIM; ++f) {
        if (add) {
            AT(oq, n, i, f) = AT(oq, n, i, f) + AT(wq, n, i, f) + (gq[f] + vq[f]);
            AT(op, n, i, f) = AT(op, n, i, f) + AT(wp, n, i, f) + (gp[f] + vp[f]);
        } else {
            AT(oq, n, i, f) = gq[f] + vq[f];
            AT(op, n, i, f) = gp[f] + vp[f];
        }
    }
}

__kernel void cp_backward(const __global double *Q, const __global double *P, const __global double *QM,
                          const __global double *PM, const __global double *S, __global double *GQ,
                          __global double *GP, __global double *MQ, __global double *MP,
                          const __global int *VX, const int n, const int steps, const double c, const double h,
                          const int items)
{
    const int lid = get_local_id(0), L = get_local_size(0), nd = n * DIM, b = get_global_id(1);
    const int own = VX[2 * b + 1];
    const size_t stage = (size_t)items * n * SUMS; /* x_backward's sums a stage */
    STATES(Q, nd);
    STATES(P, nd);
    MIDS(QM, nd);
    MIDS(PM, nd);
    S += (size_t)b * 2 * steps * stage;
    ONE(GQ, nd);
    ONE(GP, nd);
    ONE(MQ, nd);
    ONE(MP, nd);
    for (int r = lid; r < nd; r += L)
        GQ[r] = GP[r] = 0.0;
    barrier(CLK_GLOBAL_MEM_FENCE);
    for (int k = steps - 1; k >= 0; --k) {
        for (int i = lid; i < n; i += L)
            cp_back_row(QM + k * nd, PM + k * nd, GQ, GP, h, S + (2 * k + 1) * stage, own, MQ, MP, 0, n, i, c);
        barrier(CLK_GLOBAL_MEM_FENCE);
        for (int i = lid; i < n; i += L)
            cp_back_row(Q + k * nd, P + k * nd, MQ, MP, 0.5 * h, S + 2 * k * stage, own, GQ, GP, 1, n, i, c);
        barrier(CLK_GLOBAL_MEM_FENCE);
    }
}

/*
 * The wide path, for many control points: each stage of the control points' path a launch,
 * a work-item a control point (over every core), instead of cp_forward's and cp_backward's
 * one work-group. The same rows with the same arithmetic: the same bits. An array argument
 * comes with its offset in a registration's block and the block's length (doubles).
 */

/* (Q, P) at state 0 of every registration of the batch, from Q0, P0 */
__kernel void cp_start(const __global double *Q0, const __global double *P0, __global double *Q, __global double *P,
                       const int n, const int steps)
{
    const int r = get_global_id(0), nd = n * DIM, b = get_global_id(1);
    if (r >= nd)
        return;
    ONE(Q0, nd);
    ONE(P0, nd);
    STATES(Q, nd);
    STATES(P, nd);
    Q[r] = Q0[r];
    P[r] = P0[r];
}

/* out = base + scale * rates(at), rows of n control points */
__kernel void cp_stage(const __global double *QA, const __global double *PA, const long a_off, const long a_len,
                       const __global double *QB, const __global double *PB, const long b_off, const long b_len,
                       __global double *QO, __global double *PO, const long o_off, const long o_len, const int n,
                       const double c, const double scale)
{
    const int i = get_global_id(0), b = get_global_id(1);
    if (i >= n)
        return;
    QA += b * a_len + a_off;
    PA += b * a_len + a_off;
    QB += b * b_len + b_off;
    PB += b * b_len + b_off;
    QO += b * o_len + o_off;
    PO += b * o_len + o_off;
    double dq[DIM], dp[DIM];
    cp_rates(QA, PA, n, i, c, dq, dp);
    for (int f = 0; f < DIM; ++f) {
        AT(QO, n, i, f) = AT(QB, n, i, f) + scale * dq[f];
        AT(PO, n, i, f) = AT(PB, n, i, f) + scale * dp[f];
    }
}

/* one stage back: cp_back_row for every control point, a work-item each */
__kernel void cp_back_stage(const __global double *Q, const __global double *P, const long q_off, const long q_len,
                            const __global double *WQ, const __global double *WP, const double scale,
                            const __global double *S, const long s_off, const long s_len, const __global int *VX,
                            __global double *OQ, __global double *OP, const int add, const int n, const double c)
{
    const int i = get_global_id(0), b = get_global_id(1), nd = n * DIM;
    if (i >= n)
        return;
    cp_back_row(Q + b * q_len + q_off, P + b * q_len + q_off, WQ + b * nd, WP + b * nd, scale, S + b * s_len + s_off,
                VX[2 * b + 1], OQ + b * nd, OP + b * nd, add, n, i, c);
}

