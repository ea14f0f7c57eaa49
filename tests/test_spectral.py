"""Spectral inner products (compute/spectral.py) against the independent float64 reference
(tests/reference.py): currents, the unoriented varifold and normal cycles of planar and
space curves and of surfaces, multiscale kernels; the measured deviation below the stated
bound plus the NUFFT's estimate; a matrix's entries; shapes far apart (the grid's period
grows with them); what has no spectral form says why."""

import numpy as np
import pytest

from service.compute import spectral
from service.domain.metrics import bind

import reference as ref
from factories import deform, ellipse, helix, icosphere, open_square, shape

METRICS = [
    {"metric": "currents", "lengthscale": 0.3},
    {"metric": "varifold", "orientation": "unoriented", "lengthscale": 0.3},
    {"metric": "normal_cycles", "lengthscale": 0.4},
    {"metric": "currents", "lengthscale": [0.2, 0.5]},
    {"metric": "varifold", "orientation": "unoriented", "lengthscale": [0.15, 0.6]},
]


def _pairs():
    x, f = icosphere(2)
    e, ed = ellipse(60)
    h, hd = helix(60)
    s, sf = open_square(4)
    return {
        "surface": ((x, f), (deform(x, 0.15, seed=1) + 0.2, f)),
        "open-surface": ((s, sf), (deform(s, 0.1, seed=5), sf)),
        "planar-curve": ((e, ed), (deform(e, 0.2, seed=2), ed)),
        "space-curve": ((h, hd), (deform(h, 0.1, seed=3), hd)),
    }


def _spectral(metric, S, T):
    a, b = shape(*S), shape(*T)
    bound = bind({**metric, "precision": "double"}, a, b)
    shapes = [a.embedded(bound.dim), b.embedded(bound.dim)]
    grid = spectral.grid_for(shapes, bound)
    spectra = [spectral.spectrum(bound.plan(s), grid) for s in shapes]
    return grid, spectra, spectral.squared_distances(spectra, grid)


@pytest.mark.parametrize("metric", METRICS, ids=lambda m: f"{m['metric']}-{m['lengthscale']}")
@pytest.mark.parametrize("case", list(_pairs()))
def test_spectral_distances_are_the_reference_within_their_bound(metric, case):
    S, T = _pairs()[case]
    grid, spectra, (d2, bound, estimate) = _spectral(metric, S, T)
    want, scale = ref.squared_distance(metric, S, T)
    assert abs(d2[0, 1] - want) <= bound[0, 1] + estimate[0, 1]
    assert bound[0, 1] <= 1e-6 * scale  # the bound itself is useful at the default tolerance
    assert d2[0, 0] == d2[1, 1] == 0.0 and d2[0, 1] == d2[1, 0]
    # an inner product alone, with its own bound and estimate
    st = float(spectra[0].vector @ spectra[1].vector)
    b, e = spectral.pair_error(grid, spectra[0], spectra[1])
    assert abs(st - ref.inner(metric, S, T)) <= b + e


def test_a_matrix_of_several_shapes_is_the_reference_entry_by_entry():
    x, f = icosphere(1)
    shapes = [(deform(x, 0.2, seed=s) * (1 + 0.1 * s), f) for s in range(5)]
    metric = {"metric": "currents", "lengthscale": 0.4}
    objs = [shape(*s) for s in shapes]
    bound = bind({**metric, "precision": "double"}, objs[0], objs[1])
    grid = spectral.grid_for(objs, bound)
    d2, b, e = spectral.squared_distances([spectral.spectrum(bound.plan(s), grid) for s in objs], grid, block=2)
    for i in range(5):
        for j in range(5):
            want = 0.0 if i == j else ref.squared_distance(metric, shapes[i], shapes[j])[0]
            assert abs(d2[i, j] - want) <= b[i, j] + e[i, j]


def test_shapes_far_apart_get_a_longer_period_and_stay_within_bounds():
    """Two shapes 40 lengthscales apart: the period covers both plus the kernel's reach, so
    no image of one lands near the other (their d^2 is <S,S> + <T,T>)."""
    x, e = ellipse(40)
    S, T = (x, e), (deform(x, 0.1, seed=4) + [12.0, 0.0], e)
    metric = {"metric": "currents", "lengthscale": 0.3}
    grid, _, (d2, bound, estimate) = _spectral(metric, S, T)
    assert grid.period > 12.0 + 2.0
    want, _ = ref.squared_distance(metric, S, T)
    assert abs(d2[0, 1] - want) <= bound[0, 1] + estimate[0, 1]


def test_the_grids_errors_fall_with_the_tolerance():
    lo, hi = np.zeros(3), np.ones(3)
    loose, tight = spectral.make_grid(lo, hi, [0.1], 1e-6), spectral.make_grid(lo, hi, [0.1], 1e-12)
    assert tight.modes > loose.modes and tight.period > loose.period
    assert tight.truncation < loose.truncation and tight.periodisation < loose.periodisation
    assert tight.truncation < 1e-10 and tight.periodisation < 1e-10


@pytest.mark.parametrize(
    "metric, why",
    [
        ({"metric": "varifold", "orientation": "oriented", "lengthscale": 0.3}, "not a finite sum of products"),
        ({"metric": "currents", "kernel": "cauchy", "lengthscale": 0.3}, "Cauchy kernel"),
    ],
)
def test_what_has_no_spectral_form_says_why(metric, why):
    x, e = ellipse(20)
    assert why in spectral.why_not(bind(metric, shape(x, e), shape(x, e)))
    assert spectral.why_not(bind({"lengthscale": 0.3}, shape(x, e), shape(x, e))) is None


def test_a_spectral_matrix_too_large_to_hold_says_which_limit():
    """The grid's cube and the shapes' coefficients are counted from the shapes' boxes,
    before anything is built."""
    x, f = icosphere(1)
    one = shape(x, f)
    bound = bind({"lengthscale": 0.033}, one, one)  # 157 modes an axis: the cube fits
    assert spectral.fits([one] * 10, bound, features=3) is None
    assert "GiB of coefficients, more than 2 GiB" in spectral.fits([one] * 50, bound, features=3)
    assert "modes, more than" in spectral.fits([one], bind({"lengthscale": 0.01}, one, one))


@pytest.mark.parametrize("metric", METRICS, ids=lambda m: f"{m['metric']}-{m['lengthscale']}")
@pytest.mark.parametrize("case", ["surface", "open-surface", "planar-curve", "space-curve"])
def test_a_spectral_distance_and_its_gradients_against_the_reference(metric, case, device):
    """squared_distance with method spectral: d^2 within its bound plus estimate of the
    float64 reference; both gradients against the exact double-precision ones (which
    tests/test_accuracy.py holds to central differences)."""
    from service.compute import engine

    S, T = _pairs()[case]
    a, b = shape(*S), shape(*T)
    r = engine.squared_distance(a, b, {**metric, "method": "spectral"}, gradient="both", device=device)
    want, _ = ref.squared_distance(metric, S, T)
    assert r.method == "spectral" and r.precision_used == "double"
    assert abs(r.squared_distance - want) <= r.error_bound + r.error_estimate
    exact = engine.squared_distance(a, b, {**metric, "precision": "double"}, gradient="both", device=device)
    for got, expected in ((r.source_gradient, exact.source_gradient), (r.target_gradient, exact.target_gradient)):
        assert np.abs(got - expected).max() <= 1e-7 * np.abs(expected).max()
    assert r.to_dict()["method"] == "spectral" and r.to_dict()["error_estimate"] == r.error_estimate


def test_a_spectral_distance_too_large_for_a_grid_says_so():
    from service.compute import engine
    from service.domain.errors import MetricError

    x, e = ellipse(20)
    far = x + 1e6  # the grid would need the extent over the lengthscale in modes an axis
    with pytest.raises(MetricError, match="method spectral does not fit this pair"):
        engine.squared_distance(shape(x, e), shape(far, e), {"lengthscale": 0.01, "method": "spectral"})
