"""Distances between real shapes (../shared/data) against the float64 reference."""
import numpy as np
import pytest

import reference as ref
from service import engine
from service.readers import read_shape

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
def test_skull_curves(spec, shared_data, device):
    d = shared_data / "deformetrica"
    sapiens = read_shape(d / "Registration1__skull_sapiens.vtk")
    for other in ("australopithecus", "neandertalis"):
        _check(sapiens, read_shape(d / f"Registration1__skull_{other}.vtk"), spec, device)
    for k in (1, 4):
        _check(read_shape(d / f"Registration2__skull_sapiens_curve_{k}.vtk"),
               read_shape(d / f"Registration2__skull_neandertalis_curve_{k}.vtk"), spec, device)


@pytest.mark.parametrize("spec", SURFACE_SPECS, ids=lambda s: f"{s['metric']}-{s.get('kernel', '')}")
def test_hippocampus_surfaces(spec, shared_data, device):
    h = sorted((shared_data / "hippocampi").glob("sub-*.vtk"))
    pairs = [(h[0], h[1]), (h[0], h[-1])]
    for a, b in pairs:
        _check(read_shape(a), read_shape(b), spec, device, grad_check=(a, b) == pairs[0])


def test_starmen(shared_data, device):
    s = sorted((shared_data / "starmen").glob("*.vtk"))
    _check(read_shape(s[0]), read_shape(s[1]), {"metric": "normal_cycles", "lengthscale": 0.3}, device)
