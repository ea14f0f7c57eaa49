"""J and its gradient with the shooting on the device (kernels/lddmm.cl) against the same
objective with numpy's shooting (compute/lddmm.py, the reference): J to 1e-12 relative and
the gradients to 1e-10 of their largest row, for planar and space curves and surfaces, the
grid's control points and given ones, every metric family as the data term."""

import numpy as np
import pytest

from service.compute.registration import Deformation, Objective

from factories import deform, ellipse, helix, icosphere, shape

METRICS = [
    {"metric": "currents"},
    {"metric": "varifold", "orientation": "unoriented"},
    {"metric": "varifold", "orientation": "oriented"},
    {"metric": "normal_cycles"},
]


def _planar():
    x, e = ellipse(30)
    return shape(x, e), shape(deform(x, 0.15, seed=1), e)


def _space_curve():
    x, e = helix(40)
    return shape(x, e), shape(deform(x, 0.1, seed=2), e)


def _surface():
    x, f = icosphere(1)
    return shape(x, f), shape(deform(x, 0.15, seed=3), f)


@pytest.mark.parametrize("shapes", [_planar, _space_curve, _surface], ids=["2d-curve", "3d-curve", "surface"])
@pytest.mark.parametrize("metric", METRICS, ids=lambda m: "-".join(m.values()))
@pytest.mark.parametrize("given", [False, True], ids=["grid", "given-points"])
def test_the_device_objective_is_the_numpy_one(device, shapes, metric, given):
    S, T = shapes()
    deformation = {"lengthscale": 0.7, "time_points": 7}
    if given:
        deformation["control_points"] = (0.8 * S.vertices[::5]).tolist()
    spec = {**metric, "lengthscale": 0.5, "precision": "double"}
    on_device = Objective(S, T, spec, Deformation.parse(deformation), 0.1, device)
    reference = Objective(S, T, spec, Deformation.parse(deformation), 0.1, device)
    reference.shooting = None  # numpy's shooting and reverse pass, the same data term
    rng = np.random.default_rng(4)
    q0 = on_device.q0 + 0.05 * rng.normal(size=on_device.q0.shape)
    p0 = 0.3 * rng.normal(size=q0.shape)
    J, D, R, gq, gp, x = on_device.value_and_grad(q0, p0)
    J1, D1, R1, gq1, gp1, x1 = reference.value_and_grad(q0, p0)
    assert J == pytest.approx(J1, rel=1e-12) and D == pytest.approx(D1, rel=1e-12) and R == R1
    for got, want in ((gq, gq1), (gp, gp1), (x, x1)):
        assert np.abs(got - want).max() <= 1e-10 * np.sqrt((want**2).sum(axis=1)).max()
