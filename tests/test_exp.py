"""The kernels' exp (polynomials, pairsum.h EXP_IMPL 2) against a more precise reference
over their whole input range, in single and double precision, and the error the host's
bound assumes for them."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from service.compute.formulas import PAIRINGS, POINT_KERNELS
from service.compute.pair_kernel import EXP_ROUNDING, PairKernel

U = {False: 2.0**-24, True: 2.0**-53}  # unit roundoff of float32, float64
VW = {False: 16, True: 8}
LOWEST = {False: -125.0, True: -1021.0}  # 2^t normal above it


def _defines(double):
    return {
        "REAL_DOUBLE": int(double),
        "VW": VW[double],
        "EXP_IMPL": 2,
        "PDIM": 3,
        "ADIM": 3,
        "POINT_KERNEL": POINT_KERNELS["gaussian"].code,
        "NSCALES": 1,
        "PAIRING": PAIRINGS["dot"].code,
        "WITH_GRAD": 0,
    }


def _run(device, values, log2_domain, double=False):
    import pyopencl as cl

    knl = device.build(
        Path(__file__).with_name("kexp.cl"), "kexp_values", _defines(double), denormals_to_zero=not double
    )
    vw = VW[double]
    n = -(-len(values) // vw) * vw
    x = np.zeros(n, np.float64 if double else np.float32)
    x[: len(values)] = values
    mf = cl.mem_flags
    xb = cl.Buffer(device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    ob = cl.Buffer(device.context, mf.WRITE_ONLY, x.nbytes)
    with device.lock:
        knl(device.queue, (n // vw,), None, xb, ob, np.int32(log2_domain))
        out = np.empty_like(x)
        cl.enqueue_copy(device.queue, out, ob)
    return out[: len(values)].astype(np.float64)


def _every_binade(lo_exp, hi_exp, per_binade, seed=0, double=False):
    """Random arguments in -[2^e, 2^(e+1)) for each e, both ends included."""
    rng = np.random.default_rng(seed)
    parts = [-rng.uniform(2.0**e, 2.0 ** (e + 1), per_binade) for e in range(lo_exp, hi_exp)]
    return np.concatenate(parts + [[0.0, -(2.0**lo_exp), -(2.0**hi_exp)]]).astype(np.float64 if double else np.float32)


def _exact(fn, x):
    """fn in extended precision (x86's 64-bit mantissa), for references of float64 results."""
    return fn(np.asarray(x, np.longdouble))


def test_the_polynomials_are_what_the_kernels_run(device):
    from service.domain.metrics import KernelSpec

    spec = KernelSpec(pdim=3, adim=3, point_kernel="gaussian", pairing="dot", lengthscales=(1.0,), double=False)
    assert device.kernel(spec).exp_impl == 2
    assert device.kernel(dataclasses.replace(spec, double=True)).exp_impl == 2


@pytest.mark.parametrize("double", [False, True], ids=["single", "double"])
def test_2_to_the_t_within_4_roundoffs_over_its_whole_range(device, double):
    # 2^t = 2^n p(t - n): every t down to the normal range reaches the polynomial at some
    # f in [-1/2, 1/2]; all binades of t, and a dense sweep of f itself
    dtype = np.float64 if double else np.float32
    t = np.concatenate(
        [
            _every_binade(-30, 10 if double else 7, 50_000, double=double),
            np.linspace(-0.5, 0.5, 1_000_001).astype(dtype),
        ]
    )
    t = t[t >= LOWEST[double]]
    got = _run(device, t, 1, double)
    exact = _exact(np.exp2, t)
    rel = np.abs(got - exact) / exact
    assert float(rel.max()) <= 4 * U[double], (float(rel.max()) / U[double], t[rel.argmax()])
    assert EXP_ROUNDING[2] >= 4  # what the bound assumes covers what is measured


@pytest.mark.parametrize("double", [False, True], ids=["single", "double"])
def test_below_the_normal_range_it_stays_tiny_and_non_negative(device, double):
    t = np.concatenate([np.linspace(-2000.0 if double else -200.0, LOWEST[double], 10_001), [-1e30, -3e38]])
    got = _run(device, t, 1, double)
    assert np.all(got >= 0) and np.all(got <= 2.0 ** (LOWEST[double] + 1))
    if double:  # exactly 0 below the normal range: far pairs' products are never subnormal
        assert np.all(got[t < -1022.0] == 0)


@pytest.mark.parametrize("double", [False, True], ids=["single", "double"])
def test_exp_error_is_the_stated_exp_rounding_plus_its_argument_rounding(device, double):
    # exp(x) = 2^(x log2 e): the product rounds t relative to x (2 roundoffs: the constant and
    # the product), which moves the result by up to 2 |x| roundoffs: PairKernel.exp_argument
    dtype = np.float64 if double else np.float32
    top = 700.0 if double else 86.0
    x = np.concatenate(
        [
            _every_binade(-30, 9 if double else 6, 50_000, seed=1, double=double),
            np.linspace(-top, 0.0, 500_001).astype(dtype),
        ]
    )
    x = x[x >= -top]
    got = _run(device, x, 0, double)
    exact = _exact(np.exp, x)
    rel = np.abs(got - exact) / exact
    kernel = PairKernel(spec=None, vw=VW[double], exp_impl=2)
    allowed = (kernel.exp_rounding + kernel.exp_argument * np.abs(x.astype(np.float64))) * U[double]
    assert np.all(rel <= allowed), float((rel / allowed).max())
