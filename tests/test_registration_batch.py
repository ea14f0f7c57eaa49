"""A batch of registrations evaluated together (registration.BatchObjective: the shootings
in one launch a pass, the data terms in one launch a term a metric): each registration's J,
data term, regularity and gradients are those of its own Objective, for curves and
surfaces of different sizes, several objects, different metrics and noise, and momenta
that flow out of float64 (J = +inf for that registration only)."""

import math

import numpy as np
import pytest

from service.compute.registration import BatchObjective, Objective
from service.domain.deformation import Deformation
from service.domain.errors import InvalidRequest
from service.domain.shapes import from_arrays

from factories import deform, ellipse, icosphere


def _curves():
    out = []
    for b, n in enumerate((40, 25, 60)):
        x, e = ellipse(n)
        out.append((from_arrays(x, edges=e), from_arrays(deform(x, 0.2, seed=b), edges=e)))
    return out


def _agree(batch, alone):
    J, D, R, gq, gp, x = batch
    J1, D1, R1, gq1, gp1, x1 = alone
    assert J == J1 and D == D1 and R == R1
    assert np.array_equal(x, x1) and np.array_equal(gq, gq1) and np.array_equal(gp, gp1)


def test_a_batch_of_curve_registrations_is_each_registration_alone(device):
    deformation = Deformation.parse({"lengthscale": 0.4, "time_points": 8})
    pairs = _curves()
    regs = [(s, t, {"lengthscale": 0.3}, sigma) for (s, t), sigma in zip(pairs, (0.1, 0.2, 0.05))]
    batch = BatchObjective(regs, deformation, device)
    rng = np.random.default_rng(0)
    alone = [Objective(s, t, m, deformation, sigma, device) for s, t, m, sigma in regs]
    q0 = [o.q0 + 0.01 * rng.normal(size=o.q0.shape) for o in alone]
    p0 = [0.05 * rng.normal(size=o.q0.shape) for o in alone]
    for got, o, q, p in zip(batch.value_and_grad(q0, p0), alone, q0, p0):
        _agree(got, o.value_and_grad(q, p))
    # the second evaluation reuses the targets' self-terms, as Objective does
    again = batch.value_and_grad(q0, p0)
    for got, o, q, p in zip(again, alone, q0, p0):
        _agree(got, o.value_and_grad(q, p))


def test_a_batch_mixes_metrics_objects_and_a_registration_off_the_map(device):
    deformation = Deformation.parse({"lengthscale": 0.6, "time_points": 6})
    x, f = icosphere(1)
    y, g = icosphere(2)
    a = (from_arrays(x, faces=f), from_arrays(deform(x, 0.1, seed=1), faces=f))
    b = (from_arrays(0.5 * y, faces=g), from_arrays(0.5 * deform(y, 0.1, seed=2), faces=g))
    currents, varifold = {"lengthscale": 0.5}, {"metric": "varifold", "lengthscale": 0.5}
    regs = [
        (a[0], a[1], currents, 0.1),
        ([a[0], b[0]], [a[1], b[1]], [currents, varifold], [0.1, 0.3]),  # two objects, one deformation
        (b[0], b[1], varifold, 0.2),
    ]
    batch = BatchObjective(regs, deformation, device)
    alone = [Objective(s, t, m, deformation, sigma, device) for s, t, m, sigma in regs]
    rng = np.random.default_rng(1)
    p0 = [0.05 * rng.normal(size=o.q0.shape) for o in alone]
    p0[2] = np.full_like(p0[2], 1e8)  # flows out of float64
    q0 = [o.q0 for o in alone]
    got = batch.value_and_grad(q0, p0)
    for k in (0, 1):
        _agree(got[k], alone[k].value_and_grad(q0[k], p0[k]))
    assert got[2][0] == math.inf and got[2][3] is None and got[2][4] is None
    assert batch.objectives[1].last_data_terms == alone[1].last_data_terms


def test_a_batch_moves_shapes_in_one_dimension(device):
    x, e = ellipse(20)
    y, f = icosphere(1)
    flat, solid = (from_arrays(x, edges=e),) * 2, (from_arrays(y, faces=f),) * 2
    with pytest.raises(InvalidRequest, match="one dimension"):
        BatchObjective(
            [(*flat, {"lengthscale": 0.3}, 0.1), (*solid, {"lengthscale": 0.3}, 0.1)],
            Deformation.parse({"lengthscale": 0.5}),
            device,
        )


def test_under_precision_auto_a_term_that_needed_double_begins_there_next_time(device):
    """A unit sphere under a kernel of width 2 needs double (single's bound is too loose):
    after one evaluation its data term is summed in double alone, one launch instead of a
    single-precision try and then double, with the bits a fresh evaluation ends in."""
    v, f = icosphere(2)
    S, T = from_arrays(v, faces=f), from_arrays(deform(v, 0.05, seed=1), faces=f)
    d = Deformation.parse({"lengthscale": 1.0, "time_points": 5})
    rng = np.random.default_rng(2)

    def objective():
        return Objective(S, T, {"lengthscale": 2.0}, d, 0.1, device)

    obj = objective()
    p0 = 0.05 * rng.normal(size=obj.q0.shape)
    obj.value_and_grad(obj.q0, p0)
    assert obj.terms[0].precision == "double"
    p1 = p0 + 0.05 * rng.normal(size=p0.shape)
    final = obj.shooting.shoot(obj.q0, p1, obj.vertices)
    fresh = objective()
    fresh.data(final, gradient=False)  # its target's self-terms, as obj's first evaluation summed them
    fresh.terms[0].precision = None
    counts = []
    answers = []
    for o in (obj, fresh):
        before = device.launches
        answers.append(o.data(final))
        counts.append(device.launches - before)
    assert counts == [1, 2]  # double alone; single, then double
    assert answers[0][0] == answers[1][0] and np.array_equal(answers[0][1], answers[1][1])
    # and in a batch, the same
    batch = BatchObjective([(S, T, {"lengthscale": 2.0}, 0.1)] * 2, d, device)
    batch.value_and_grad([obj.q0] * 2, [p0, p0])
    assert [o.terms[0].precision for o in batch.objectives] == ["double", "double"]
    (J0, *_), (J1, *_) = batch.value_and_grad([obj.q0] * 2, [p1, p1])
    J, *_ = obj.value_and_grad(obj.q0, p1)
    assert J0 == J1 == J
