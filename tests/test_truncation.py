"""Truncated pair sums (Device.pair_sums with budgets): far block pairs skipped, with what
they could hold in the bound. The primitive the tolerance of metrics is to be built on."""

import numpy as np
import pytest

from service.domain.metrics import MetricSpec, plan
from service.domain.shapes import from_arrays

from factories import deform, ellipse, icosphere
from reference import once, point_kernel

PAIRS = np.array([[0, 0], [0, 1], [1, 1]])


def _packed(device, S, T, spec):
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kernel = device.kernel(a.kernel)
    return kernel, device.pack([a.elements.fields, b.elements.fields], kernel), a, b


def pair_sum(spec, a, b):
    """float64 sum_ij k(p_i, q_j) <a_i, b_j> of two currents terms, by rows."""
    d = {"lengthscale": list(spec.lengthscale)}
    pa, na, pb, nb = a.elements.points, a.elements.attrs, b.elements.points, b.elements.attrs
    return sum((point_kernel(d, pa[i : i + 500], pb) * (na[i : i + 500] @ nb.T)).sum() for i in range(0, len(pa), 500))


def _surfaces(sub=3, seed=1):
    x, f = icosphere(sub)
    return from_arrays(x, faces=f), from_arrays(deform(x, 0.1, seed=seed), faces=f)


@pytest.mark.parametrize("precision", ["single", "double"])
@pytest.mark.parametrize("lengthscale", [0.05, [0.1, 0.03]], ids=["one scale", "two scales"])
def test_truncated_sums_are_within_their_bound_of_the_exact_ones(device, precision, lengthscale):
    S, T = _surfaces(sub=4)
    spec = MetricSpec.parse({"lengthscale": lengthscale, "precision": precision})
    kernel, packed, a, b = _packed(device, S, T, spec)
    # the float64 reference, the same for both precisions
    exact = once(
        ("truncated sums", str(lengthscale)),
        lambda: np.array([pair_sum(spec, e, f) for e, f in ((a, a), (a, b), (b, b))]),
    )
    full, _, _, _, _ = device.pair_sums(kernel, packed, PAIRS)
    for tolerance in (1e-6, 1e-3):
        budgets = tolerance * (full[0] + full[2]) * np.array([0.5, 0.25, 0.5])
        values, bounds, _, _, _ = device.pair_sums(kernel, packed, PAIRS, budgets=budgets)
        assert np.all(np.abs(values - exact) <= bounds), (values - exact, bounds)
        _, rounding, _, _, _ = device.pair_sums(kernel, packed, PAIRS)
        assert np.all(bounds - rounding <= budgets * 1.000001)  # the skipped part stays within budget


def test_far_pairs_are_skipped(device):
    S, T = _surfaces(sub=5)
    spec = MetricSpec.parse({"lengthscale": 0.02, "precision": "single"})
    kernel, packed, _, _ = _packed(device, S, T, spec)
    full, _, _, _, _ = device.pair_sums(kernel, packed, PAIRS)
    _, _, ranges, _, _ = device._truncated_plan(
        kernel, packed, PAIRS, np.zeros((3, 4)), 1e-6 * (full[0] + full[2]) / 4 * np.ones(3), True
    )
    kept = ((ranges[:, 1] - ranges[:, 0]).astype(np.int64) * packed.vw).sum() / (3 * packed.counts[0] ** 2)
    assert kept < 0.3  # at l = 2% of the diameter most block pairs hold nothing of the sum
    # without a gradient a self-term sums about half its block pairs (its sum is symmetric)
    cut = 1e-6 * (full[0] + full[2]) / 4 * np.ones(3)
    units, weights, ranges_half, _, _ = device._truncated_plan(kernel, packed, PAIRS, np.zeros((3, 4)), cut, False)
    whole, _, _, _, _ = device._truncated_plan(kernel, packed, PAIRS, np.zeros((3, 4)), cut, True)

    def work(r, u, k):  # target columns of pair k's units
        return sum(int((r[a:b, 1] - r[a:b, 0]).sum()) for a, b in u[u[:, 3] == k, 1:3])

    for k in (0, 2):
        assert work(ranges_half, units, k) < 0.6 * work(ranges, whole, k)
    assert set(np.unique(weights)) == {1.0, 2.0}


def test_a_budget_larger_than_the_sum_skips_everything_and_bounds_it(device):
    S, T = _surfaces(sub=2)
    spec = MetricSpec.parse({"lengthscale": 0.3, "precision": "double"})
    kernel, packed, a, b = _packed(device, S, T, spec)
    full, _, _, _, _ = device.pair_sums(kernel, packed, PAIRS)
    everything = np.full(3, 1e6 * np.abs(full).max())
    values, bounds, grads, _, _ = device.pair_sums(kernel, packed, PAIRS, with_grad=True, budgets=everything)
    assert np.all(values == 0) and np.all(bounds >= np.abs(full))
    assert all(np.all(g == 0) for g in grads)


def test_truncated_gradients_match_the_exact_ones(device):
    S, T = _surfaces(sub=4, seed=3)
    spec = MetricSpec.parse({"lengthscale": 0.05, "precision": "double"})
    kernel, packed, _, _ = _packed(device, S, T, spec)
    full, _, exact, _, _ = device.pair_sums(kernel, packed, PAIRS, with_grad=True)
    budgets = 1e-9 * (full[0] + full[2]) * np.ones(3)
    _, _, grads, _, _ = device.pair_sums(kernel, packed, PAIRS, with_grad=True, budgets=budgets)
    for g, e in zip(grads, exact):
        assert np.abs(g - e).max() <= 1e-6 * np.abs(e).max()


def test_curves_and_planar_sets(device):
    (x, e), (y, _) = ellipse(400, 2.0, 1.0), ellipse(400, 1.8, 1.1)
    S, T = from_arrays(x, edges=e), from_arrays(y, edges=e)
    spec = MetricSpec.parse({"lengthscale": 0.05, "precision": "double"})
    kernel, packed, a, b = _packed(device, S, T, spec)
    exact = np.array([pair_sum(spec, e, f) for e, f in ((a, a), (a, b), (b, b))])
    budgets = 1e-6 * (exact[0] + exact[2]) * np.ones(3)
    values, bounds, _, _, _ = device.pair_sums(kernel, packed, PAIRS, budgets=budgets)
    assert np.all(np.abs(values - exact) <= bounds)


def test_the_cauchy_kernel_is_not_truncated(device):
    S, T = _surfaces(sub=2)
    spec = MetricSpec.parse({"lengthscale": 0.3, "kernel": "cauchy"})
    kernel, packed, _, _ = _packed(device, S, T, spec.with_precision("single"))
    with pytest.raises(ValueError, match="only gaussian kernels"):
        device.pair_sums(kernel, packed, PAIRS, budgets=np.ones(3))


REPRESENTATION_CASES = {
    "currents": ("sphere", {"metric": "currents"}),
    "varifold": ("sphere", {"metric": "varifold"}),
    "varifold-unoriented": ("sphere", {"metric": "varifold", "orientation": "unoriented"}),
    "nc-edges-and-boundary": ("open", {"metric": "normal_cycles"}),
    "nc-gauss2": ("open", {"metric": "normal_cycles", "quadrature": "gauss2"}),
    "curve-currents": ("curve", {"metric": "currents"}),
    "curve-normal-cycle": ("curve", {"metric": "normal_cycles"}),
    "curve-varifold": ("curve", {"metric": "varifold"}),
    "planar-currents": ("planar", {"metric": "currents"}),
}


def _case_shapes(kind):
    if kind == "curve":
        (x, e), (y, _) = ellipse(80, 2.0, 1.0), ellipse(80, 1.8, 1.1)
        return from_arrays(x, edges=e), from_arrays(y, edges=e)
    x, f = icosphere(2)
    if kind == "open":  # a boundary, so that the boundary term is not empty
        f = f[x[f].mean(axis=1)[:, 2] < 0.5]
    if kind == "planar":
        x = x[:, :2]
        e1, e2 = x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]
        f = f[e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 1e-3]  # the upper half's faces, seen from above
    return from_arrays(x, faces=f), from_arrays(deform(x, 0.1, seed=4), faces=f)


@pytest.mark.parametrize("case", list(REPRESENTATION_CASES))
def test_when_everything_is_skipped_the_gradient_bounds_cover_the_whole_gradient(device, case):
    """The skipped part is then the whole gradient: the bounds per element part and, through
    each representation's chain rule, per vertex row must cover it."""
    kind, metric = REPRESENTATION_CASES[case]
    S, T = _case_shapes(kind)
    spec = MetricSpec.parse({**metric, "lengthscale": 0.3, "precision": "double"})
    for a, b in zip(plan(spec, S).terms, plan(spec, T).terms):
        kernel = device.kernel(a.kernel)
        packed = device.pack([a.elements.fields, b.elements.fields], kernel)
        full, _, exact, _, _ = device.pair_sums(kernel, packed, PAIRS, with_grad=True)
        everything = np.full(3, 1e6 * np.abs(full).max() + 1.0)
        _, _, grads, grad_bounds, _ = device.pair_sums(kernel, packed, PAIRS, with_grad=True, budgets=everything)
        for (sa, _), g, e, bound in zip(PAIRS, grads, exact, grad_bounds):
            elements = (a, b)[sa].elements
            assert np.all(g == 0)
            pdim = kernel.spec.pdim
            assert np.all(np.linalg.norm(e[:, :pdim], axis=1) <= bound[:, 0] * (1 + 1e-9))
            for p, (part, _) in enumerate(kernel.parts):
                assert np.all(
                    np.linalg.norm(e[:, pdim + part.start : pdim + part.stop], axis=1)
                    <= bound[:, 1 + p] * (1 + 1e-9) + 1e-300
                )
            rows = np.linalg.norm(elements.vertex_gradient(e), axis=1)
            assert np.all(rows <= elements.vertex_gradient_bound(bound) * (1 + 1e-9))


@pytest.mark.parametrize("with_grad", [False, True])
def test_what_a_smaller_budget_adds_is_summed_alone(device, with_grad):
    """kept_budgets: an earlier call's block pairs left out, so that its sums plus these are
    the sums under the smaller budget: the same as a fresh call with it, to rounding."""
    S, T = _surfaces(sub=4)
    spec = MetricSpec.parse({"lengthscale": 0.05, "precision": "double"})
    kernel, packed, a, b = _packed(device, S, T, spec)
    pairs = np.array([[0, 1], [1, 0]]) if not with_grad else PAIRS  # a self-term with a gradient: not symmetric
    full = device.pair_sums(kernel, packed, pairs, with_grad)
    loose = 1e-3 * np.abs(full.values).max() * np.ones(len(pairs))
    tight = 1e-3 * loose
    first = device.pair_sums(kernel, packed, pairs, with_grad, budgets=loose)
    fresh = device.pair_sums(kernel, packed, pairs, with_grad, budgets=tight)
    more = device.pair_sums(kernel, packed, pairs, with_grad, budgets=tight, kept_budgets=loose)
    assert np.all(first.skipped > 0) and np.all(more.skipped < first.skipped)
    np.testing.assert_allclose(first.values + more.values, fresh.values, rtol=1e-12)
    np.testing.assert_array_equal(more.skipped, fresh.skipped)  # the same pairs left out in the end
    assert np.all(np.abs(first.values + more.values - full.values) <= first.bounds - first.skipped + more.bounds)
    if with_grad:
        for g1, g2, g, gb, gf in zip(first.grads, more.grads, fresh.grads, more.grad_bounds, fresh.grad_bounds):
            np.testing.assert_allclose(g1 + g2, g, rtol=1e-9, atol=1e-12 * np.abs(g).max())
            np.testing.assert_array_equal(gb, gf)
