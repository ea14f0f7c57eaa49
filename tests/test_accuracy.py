"""The kernels against the float64 numpy reference, for every metric x kernel x precision x
kind of shape, within the bounds of metrics.md."""

import numpy as np
import pytest

from service.compute import engine

import reference as ref
from factories import deform, disk2d, ellipse, helix, icosphere, open_square, shape

BOUND = {"single": 1e-5, "double": 1e-11}

SHAPES = {
    "curve2d": (lambda: ellipse(60), 0.4),
    "curve3d": (lambda: helix(50), 0.5),
    "surface": (lambda: icosphere(2), 0.4),
    "surface2d": (lambda: disk2d(24), 0.5),
}

METRICS = [
    {"metric": "currents", "kernel": "gaussian"},
    {"metric": "currents", "kernel": "cauchy"},
    {"metric": "currents", "kernel": "gaussian", "multiscale": True},
    {"metric": "currents", "kernel": "cauchy", "multiscale": True},
    {"metric": "varifold", "orientation": "oriented", "kernel": "gaussian"},
    {"metric": "varifold", "orientation": "oriented", "kernel": "cauchy", "normal_lengthscale": 0.8},
    {"metric": "varifold", "orientation": "unoriented", "kernel": "gaussian"},
    {"metric": "varifold", "orientation": "unoriented", "kernel": "cauchy"},
    {"metric": "normal_cycles", "kernel": "gaussian", "normalization": "seed"},
    {"metric": "normal_cycles", "kernel": "cauchy", "normalization": "exact"},
]


def spec_for(m, lengthscale, precision):
    spec = {k: v for k, v in m.items() if k != "multiscale"}
    spec["lengthscale"] = [2 * lengthscale, lengthscale, lengthscale / 2] if m.get("multiscale") else lengthscale
    spec["precision"] = precision
    return spec


def pair(kind):
    make, ls = SHAPES[kind]
    x, el = make()
    y = deform(x, 0.15, seed=1)
    return (x, el), (y, el), ls


def mid(m):
    return "-".join(str(v) for k, v in m.items() if k not in ("normal_lengthscale",))


def combos(shapes):
    """metric x kind of shape (normal cycles of surfaces: test_normal_cycles_surfaces.py)."""
    return [
        pytest.param(m, kind, id=f"{mid(m)}-{kind}")
        for m in METRICS
        for kind in shapes
        if not (m["metric"] == "normal_cycles" and kind.startswith("surface"))
    ]


@pytest.mark.parametrize("precision", ["single", "double"])
@pytest.mark.parametrize("m,kind", combos(SHAPES))
def test_squared_distance_matches_reference(m, kind, precision, device):
    S, T, ls = pair(kind)
    spec = spec_for(m, ls, precision)
    want, scale = ref.squared_distance(spec, S, T)
    got = engine.squared_distance(shape(*S), shape(*T), spec, gradient="none", device=device)
    assert want > 1e-3 * scale  # the pair is not trivially close
    assert abs(got.squared_distance - want) <= BOUND[precision] * scale


SMALL = {
    "curve2d": (lambda: ellipse(24), 0.4),
    "curve3d": (lambda: helix(20), 0.5),
    "surface": (lambda: icosphere(1), 0.5),
    "surface2d": (lambda: disk2d(10), 0.5),
}


@pytest.mark.parametrize("m,kind", combos(SMALL))
def test_gradients_match_finite_differences(m, kind, device):
    """Exact gradients of d^2 (double and single) against central differences of the
    float64 reference, for the source and the target."""
    make, ls = SMALL[kind]
    x, el = make()
    S, T = (x, el), (deform(x, 0.15, seed=2), el)
    spec = spec_for(m, ls, "double")
    fd_s = ref.fd_gradient(spec, S, T, which="source")
    fd_t = ref.fd_gradient(spec, S, T, which="target")
    for precision, tol in (("double", 1e-6), ("single", 1e-4)):
        spec["precision"] = precision
        r = engine.squared_distance(shape(*S), shape(*T), spec, gradient="both", device=device)
        for got, want in ((r.source_gradient, fd_s), (r.target_gradient, fd_t)):
            assert got.shape == want.shape
            assert np.abs(got - want).max() <= tol * np.abs(want).max(), precision


LARGE = {  # sets of at least HALF_MIN_BLOCKS blocks: a self-term sums half its block pairs
    "surface": (lambda: icosphere(4), 0.3),
    "curve2d": (lambda: ellipse(4200), 0.2),
}


@pytest.mark.parametrize("precision", ["single", "double"])
@pytest.mark.parametrize(
    "m,kind",
    [(METRICS[i], k) for i in (0, 1, 2, 4, 6) for k in LARGE]
    + [({"metric": "normal_cycles", "kernel": "cauchy"}, "surface"), (METRICS[8], "curve2d")],
)
def test_self_terms_of_large_sets_match_reference(m, kind, precision, device):
    make, ls = LARGE[kind]
    x, el = make()
    spec = spec_for(m, ls, precision)
    # the float64 reference, the same for both precisions
    want = ref.once(("large self-term", repr(sorted(m.items())), kind), lambda: ref.inner(spec, (x, el), (x, el)))
    got = engine.self_term(shape(x, el), spec, device)
    assert abs(got.energy - want) <= BOUND[precision] * abs(want)
    assert abs(got.energy - want) <= got.bound  # the stated bound holds for the half too


@pytest.mark.parametrize("m", [{}, {"metric": "normal_cycles"}, {"metric": "varifold"}])
def test_a_self_terms_vertex_gradient_matches_finite_differences(m, device):
    # engine.self_term takes the gradient it keeps on each term's elements (the edge and
    # boundary terms of an open surface's normal cycles) to the vertices
    x, f = open_square(5, bump=lambda X, Y: 0.3 * np.sin(2 * X) * Y)
    spec = dict(m, lengthscale=0.6, precision="double")
    h = 1e-5
    want = np.zeros_like(x)
    for i in range(len(x)):
        for c in range(3):
            up, down = x.copy(), x.copy()
            up[i, c] += h
            down[i, c] -= h
            want[i, c] = (ref.inner(spec, (up, f), (up, f)) - ref.inner(spec, (down, f), (down, f))) / (2 * h)
    got = engine.self_term(shape(x, f), spec, device, gradient=True)
    assert len(got.element_gradients) == (2 if m.get("metric") == "normal_cycles" else 1)
    assert np.abs(got.gradient - want).max() <= 1e-6 * np.abs(want).max()
