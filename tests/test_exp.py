"""The single-precision kernels' exp (a polynomial, pairsum.h EXP_IMPL 2) against float64
over its whole input range, and the error the host's bound assumes for it."""

import dataclasses
from pathlib import Path

import numpy as np

from service.compute.opencl import EXP_ROUNDING, PairKernel

U = 2.0**-24  # float32 unit roundoff
DEFINES = {"REAL_DOUBLE": 0, "VW": 16, "EXP_IMPL": 2, "PDIM": 3, "ADIM": 3, "POINT_KERNEL": 1, "NSCALES": 1,
           "PAIRING": 1, "WITH_GRAD": 0}  # fmt: skip


def _run(device, values, log2_domain):
    import pyopencl as cl

    knl = device.build(Path(__file__).with_name("kexp.cl"), "kexp_values", DEFINES, denormals_to_zero=True)
    n = -(-len(values) // 16) * 16
    x = np.zeros(n, np.float32)
    x[: len(values)] = values
    mf = cl.mem_flags
    xb = cl.Buffer(device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    ob = cl.Buffer(device.context, mf.WRITE_ONLY, x.nbytes)
    with device.lock:
        knl(device.queue, (n // 16,), None, xb, ob, np.int32(log2_domain))
        out = np.empty_like(x)
        cl.enqueue_copy(device.queue, out, ob)
    return out[: len(values)].astype(np.float64)


def _every_binade(lo_exp, hi_exp, per_binade, seed=0):
    """Random float32 arguments in -[2^e, 2^(e+1)) for each e, both ends included."""
    rng = np.random.default_rng(seed)
    parts = [-rng.uniform(2.0**e, 2.0 ** (e + 1), per_binade) for e in range(lo_exp, hi_exp)]
    return np.concatenate(parts + [[0.0, -(2.0**lo_exp), -(2.0**hi_exp)]]).astype(np.float32)


def test_the_polynomial_is_what_single_precision_runs(device):
    from service.domain.metrics import KernelSpec

    spec = KernelSpec(pdim=3, adim=3, point_kernel="gaussian", pairing="dot", lengthscales=(1.0,), double=False)
    assert device.kernel(spec).exp_impl == 2
    assert device.kernel(dataclasses.replace(spec, double=True)).exp_impl == 0


def test_2_to_the_t_within_4_roundoffs_over_its_whole_range(device):
    # 2^t = 2^n p(t - n): every t in [-125, 0] reaches the polynomial at some f in [-1/2, 1/2];
    # all binades of t, and a dense sweep of f itself
    t = np.concatenate([_every_binade(-30, 7, 100_000), np.float32(np.linspace(-0.5, 0.5, 2_000_001))])
    t = t[t >= -125.0]
    got = _run(device, t, 1)
    exact = np.exp2(t.astype(np.float64))
    rel = np.abs(got - exact) / exact
    assert rel.max() <= 4 * U, (rel.max() / U, t[rel.argmax()])
    assert EXP_ROUNDING[2] >= 4  # what the bound assumes covers what is measured


def test_below_the_normal_range_it_stays_tiny_and_positive(device):
    t = np.float32(np.concatenate([np.linspace(-200.0, -125.0, 10_001), [-1e30, -3e38]]))
    got = _run(device, t, 1)
    assert np.all(got >= 0) and np.all(got <= 2.0**-124)


def test_exp_error_is_the_stated_exp_rounding_plus_its_argument_rounding(device):
    # exp(x) = 2^(x log2 e): the product rounds t relative to x (2 roundoffs: the constant and
    # the product), which moves the result by up to 2 |x| roundoffs: PairKernel.exp_argument
    x = np.concatenate([_every_binade(-30, 7, 100_000, seed=1), np.float32(np.linspace(-87.0, 0.0, 1_000_001))])
    x = x[x >= -86.0]
    got = _run(device, x, 0)
    exact = np.exp(x.astype(np.float64))
    rel = np.abs(got - exact) / exact
    kernel = PairKernel(spec=None, vw=16, exp_impl=2)
    allowed = (kernel.exp_rounding + kernel.exp_argument * np.abs(x.astype(np.float64))) * U
    assert np.all(rel <= allowed), float((rel / allowed).max())
