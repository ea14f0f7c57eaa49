"""Distances between the shapes of a collection (shipped, and real ones when
CURRENTS_TEST_DATA is set) against the float64 reference."""

import numpy as np
import pytest

from service.compute import engine
from service.formats.readers import read_shape

import reference as ref

CURVE_SPECS = [
    {"metric": "currents", "lengthscale": 15.0},
    {"metric": "currents", "kernel": "cauchy", "lengthscale": [40.0, 10.0]},
    {"metric": "varifold", "lengthscale": 15.0},
    {"metric": "varifold", "orientation": "unoriented", "lengthscale": 15.0},
    {"metric": "normal_cycles", "lengthscale": 15.0},
]
SURFACE_SPECS = [
    {"metric": "currents", "lengthscale": 5.0},
    {"metric": "currents", "kernel": "cauchy", "lengthscale": 3.0},
    {"metric": "varifold", "lengthscale": 5.0},
    {"metric": "varifold", "orientation": "unoriented", "lengthscale": [10.0, 2.5]},
]


def _check(a, b, spec, device, grad_check=True):
    want, scale = ref.squared_distance(spec, (a.vertices, a.elements), (b.vertices, b.elements))
    r = engine.squared_distance(a, b, dict(spec, precision="single"), gradient="source", device=device)
    assert abs(r.squared_distance - want) <= 1e-5 * scale
    if grad_check:
        d = engine.squared_distance(a, b, dict(spec, precision="double"), gradient="source", device=device)
        assert abs(d.squared_distance - want) <= 1e-11 * scale
        g = d.source_gradient
        assert np.abs(r.source_gradient - g).max() <= 1e-4 * np.abs(g).max()


@pytest.mark.parametrize("spec", CURVE_SPECS, ids=lambda s: f"{s['metric']}-{s.get('orientation', '')}")
def test_skull_curves(spec, collection, device):
    first = read_shape(collection.skulls[0])
    for other in collection.skulls[1:]:
        _check(first, read_shape(other), spec, device)
    for a, b in collection.skull_pieces:
        _check(read_shape(a), read_shape(b), spec, device)


@pytest.mark.parametrize("spec", SURFACE_SPECS, ids=lambda s: f"{s['metric']}-{s.get('kernel', '')}")
def test_hippocampus_surfaces(spec, collection, device):
    h = collection.hippocampi
    pairs = [(h[0], h[1]), (h[0], h[-1])]
    for a, b in pairs:
        _check(read_shape(a), read_shape(b), spec, device, grad_check=(a, b) == pairs[0])


def test_starmen(collection, device):
    s = collection.starmen
    _check(read_shape(s[0]), read_shape(s[1]), {"metric": "normal_cycles", "lengthscale": 0.3}, device)


@pytest.mark.parametrize(
    "spec", [{"metric": "measure", "lengthscale": 5.0}, {"metric": "measure", "lengthscale": [8.0, 2.0]}]
)
def test_hippocampus_vertices_as_measures(spec, collection, device):
    """A surface's vertices as a point set (each of weight 1, or its share of the area)."""
    from service.domain.shapes import from_points

    a, b = read_shape(collection.hippocampi[0]), read_shape(collection.hippocampi[1])
    for weights in (lambda s: None, lambda s: _vertex_areas(s)):
        pa, pb = from_points(a.vertices, weights(a)), from_points(b.vertices, weights(b))
        want, scale = ref.squared_distance(spec, (pa.vertices, pa.weights), (pb.vertices, pb.weights))
        r = engine.squared_distance(pa, pb, dict(spec, precision="double"), gradient="source", device=device)
        assert abs(r.squared_distance - want) <= r.error_bound <= 1e-11 * scale


def _vertex_areas(s):
    """A third of each face's area at each of its corners: (n,)."""
    x, f = s.vertices, s.elements
    area = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    out = np.zeros(len(x))
    np.add.at(out, f.ravel(), np.repeat(area / 3, 3))
    return out


SPECTRAL_SPECS = [
    ("skulls", {"metric": "currents", "lengthscale": 15.0}),
    ("skulls", {"metric": "varifold", "orientation": "unoriented", "lengthscale": 15.0}),
    ("skulls", {"metric": "normal_cycles", "lengthscale": 15.0}),
    ("hippocampi", {"metric": "currents", "lengthscale": 5.0}),
    ("hippocampi", {"metric": "varifold", "orientation": "unoriented", "lengthscale": [10.0, 2.5]}),
    ("hippocampi", {"metric": "normal_cycles", "lengthscale": 5.0}),
]


@pytest.mark.parametrize("which, spec", SPECTRAL_SPECS, ids=lambda v: v if isinstance(v, str) else v["metric"])
def test_a_collections_spectral_matrix_against_the_reference(which, spec, collection):
    """The spectral matrix of a few shapes of a collection (its real ones when
    CURRENTS_TEST_DATA is set): every entry within its stated bound plus estimate of the
    float64 reference."""
    from service.compute.matrix import spectral_matrix
    from service.domain.metrics import bind_matrix

    shapes = [read_shape(p) for p in getattr(collection, which)[:4]]
    bound = bind_matrix({**spec, "precision": "double", "method": "spectral"}, [(s.kind, s.dim) for s in shapes])
    m = spectral_matrix(shapes, None, bound)
    for i in range(len(shapes)):
        for j in range(i + 1, len(shapes)):
            a, b = shapes[i], shapes[j]
            want, scale = ref.squared_distance(spec, (a.vertices, a.elements), (b.vertices, b.elements))
            slack = m.error_bounds[i, j] + m.error_estimates[i, j] + 1e-12 * scale
            assert abs(m.squared_distances[i, j] - want) <= slack
            assert m.error_bounds[i, j] <= 1e-6 * scale
