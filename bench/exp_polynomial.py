"""The polynomials of the kernels' exp (kernels/pairsum.h, EXP_IMPL 2): 2^f on [-1/2, 1/2]
with p(0) = 1, fitted to a near-minimax relative error by Lawson's iteration (weighted least
squares on Chebyshev nodes, x86 extended precision), and their error once evaluated by
Horner's rule with one rounding per FMA in the target precision.

    python bench/exp_polynomial.py --degree 10            # double precision's
    python bench/exp_polynomial.py --degree 6 --single    # for comparison with float's
"""

from __future__ import annotations

import argparse

import numpy as np

L = np.longdouble


def fit(degree: int, nodes: int = 3000, iterations: int = 200) -> np.ndarray:
    """Coefficients c_0 = 1, c_1 .. c_degree (float64) of p(f) ~ 2^f, relative error."""
    k = np.arange(nodes)
    f = np.asarray(0.5 * np.cos(np.pi * (k + 0.5) / nodes), L)
    y = np.exp2(f)
    A = (np.vander(f, degree, increasing=True) * f[:, None]) / y[:, None]  # p = 1 + f q(f)
    b = (y - 1) / y
    w = np.ones(nodes, L)
    for _ in range(iterations):
        sw = np.sqrt(w)
        Aw, bw = (A * sw[:, None]).astype(np.float64), (b * sw).astype(np.float64)
        c = np.linalg.lstsq(Aw, bw, rcond=None)[0].astype(L)
        for _ in range(4):  # refined in extended precision
            c = c + np.linalg.lstsq(Aw, ((b - A @ c) * sw).astype(np.float64), rcond=None)[0].astype(L)
        e = np.abs(b - A @ c)
        w = w * e / (w * e).sum()
    return np.concatenate([[1.0], c.astype(np.float64)])


def horner_error(c: np.ndarray, dtype) -> float:
    """Largest relative error of Horner's rule with FMAs in ``dtype``, in its unit roundoffs."""
    f = np.linspace(-0.5, 0.5, 2_000_001).astype(dtype)
    p = np.full(f.shape, c[-1], dtype)
    for co in c[-2::-1]:
        p = (p.astype(L) * f.astype(L) + L(dtype(co))).astype(dtype)  # one rounding: an FMA
    exact = np.exp2(f.astype(L))
    u = 2.0 ** -(np.finfo(dtype).nmant + 1)
    return float((np.abs(p.astype(L) - exact) / exact).max()) / u


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--degree", type=int, default=10)
    ap.add_argument("--single", action="store_true", help="evaluate in float32")
    args = ap.parse_args(argv)
    c = fit(args.degree)
    dtype = np.float32 if args.single else np.float64
    print("coefficients, constant term first:")
    print(", ".join(repr(float(x)) for x in c))
    print(f"Horner with FMAs in {np.dtype(dtype).name}: at most {horner_error(c, dtype):.2f} roundoffs")


if __name__ == "__main__":
    main()
