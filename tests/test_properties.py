"""Properties every metric must have, whatever the discretisation."""

import numpy as np
import pytest

from service.compute import engine
from service.domain import geometry

from factories import deform, ellipse, helix, icosphere, random_rotation, shape

SPECS = [
    {"metric": "currents", "lengthscale": 0.4},
    {"metric": "varifold", "lengthscale": 0.4, "orientation": "oriented"},
    {"metric": "varifold", "lengthscale": 0.4, "orientation": "unoriented"},
    {"metric": "normal_cycles", "lengthscale": 0.4},
]
KINDS = {"curve2d": lambda: ellipse(50), "curve3d": lambda: helix(40), "surface": lambda: icosphere(2)}


def _cases():
    for spec in SPECS:
        for kind in KINDS:
            if spec["metric"] == "normal_cycles" and kind == "surface":
                continue
            yield pytest.param(spec, kind, id=f"{spec['metric']}-{spec.get('orientation', '')}-{kind}")


CASES = list(_cases())


@pytest.mark.parametrize("spec,kind", CASES)
@pytest.mark.parametrize("precision", ["single", "double"])
def test_zero_self_distance_and_symmetry(spec, kind, precision, device):
    x, el = KINDS[kind]()
    S, T = shape(x, el), shape(deform(x, 0.2, seed=3), el)
    spec = dict(spec, precision=precision)
    same = engine.squared_distance(S, S, spec, gradient="source", device=device)
    scale = 2 * same.self_energies[0]
    assert abs(same.squared_distance) <= 1e-12 * scale
    # the gradient of d^2 at its minimum vanishes
    assert np.abs(same.source_gradient).max() <= (1e-5 if precision == "single" else 1e-11) * scale
    st = engine.squared_distance(S, T, spec, gradient="none", device=device)
    ts = engine.squared_distance(T, S, spec, gradient="none", device=device)
    bound = (1e-5 if precision == "single" else 1e-11) * sum(st.self_energies)
    assert st.squared_distance > 100 * bound
    assert abs(st.squared_distance - ts.squared_distance) <= bound


@pytest.mark.parametrize("spec,kind", CASES)
def test_invariant_under_rigid_motions(spec, kind, device):
    x, el = KINDS[kind]()
    y = deform(x, 0.2, seed=4)
    d = x.shape[1]
    R, t = random_rotation(d, seed=5), np.arange(1, d + 1) * 3.7
    spec = dict(spec, precision="double")
    base = engine.squared_distance(shape(x, el), shape(y, el), spec, gradient="source", device=device)
    moved = engine.squared_distance(
        shape(x @ R.T + t, el), shape(y @ R.T + t, el), spec, gradient="source", device=device
    )
    assert abs(moved.squared_distance - base.squared_distance) <= 1e-11 * sum(base.self_energies)
    # gradients rotate with the shape
    np.testing.assert_allclose(
        moved.source_gradient, base.source_gradient @ R.T, atol=1e-9 * np.abs(base.source_gradient).max()
    )


def test_refining_a_sphere_changes_currents_self_energy_less_and_less(device):
    spec = {"metric": "currents", "lengthscale": 0.5, "precision": "double"}
    energies = [engine.self_energy(shape(*icosphere(k)), spec, device) for k in range(1, 6)]
    steps = np.abs(np.diff(energies)) / energies[-1]
    assert np.all(np.diff(steps) < 0), steps  # each refinement moves it less
    assert steps[-1] < 1e-3


def test_orientation_matters_for_currents_but_not_unoriented_varifolds(device):
    x, f = icosphere(2)
    y = deform(x, 0.1, seed=6)
    S, T, T_rev = shape(x, f), shape(y, f), shape(y, f[:, ::-1])
    for spec, changes in (
        ({"metric": "currents", "lengthscale": 0.4}, True),
        ({"metric": "varifold", "lengthscale": 0.4, "orientation": "oriented"}, True),
        ({"metric": "varifold", "lengthscale": 0.4, "orientation": "unoriented"}, False),
    ):
        spec["precision"] = "double"
        a = engine.squared_distance(S, T, spec, device=device)
        b = engine.squared_distance(S, T_rev, spec, device=device)
        if changes:
            assert b.squared_distance > 10 * a.squared_distance
        else:
            assert abs(b.squared_distance - a.squared_distance) <= 1e-11 * sum(a.self_energies)
            np.testing.assert_allclose(
                b.source_gradient, a.source_gradient, rtol=0, atol=1e-10 * np.abs(a.source_gradient).max()
            )


def test_curve_orientation_is_ignored_by_normal_cycles(device):
    x, e = ellipse(40)
    y = deform(x, 0.1, seed=7)
    spec = {"metric": "normal_cycles", "lengthscale": 0.3, "precision": "double"}
    a = engine.squared_distance(shape(x, e), shape(y, e), spec, device=device)
    b = engine.squared_distance(shape(x, e), shape(y, e[:, ::-1]), spec, device=device)
    assert abs(a.squared_distance - b.squared_distance) <= 1e-11 * sum(a.self_energies)


def test_straight_interior_vertices_carry_no_normal_cycle():
    x = np.stack([np.linspace(0, 1, 6), np.zeros(6)], 1)
    e = np.stack([np.arange(5), np.arange(1, 6)], 1)
    U = geometry.normal_cycle(shape(x, e)).attrs
    np.testing.assert_allclose(U[1:-1], 0, atol=1e-15)
    np.testing.assert_allclose(U[0], [1, 0])
    np.testing.assert_allclose(U[-1], [-1, 0])


def test_unreferenced_vertices_get_zero_gradient_and_rows_follow_input(device):
    x, f = icosphere(1)
    extra = np.array([[5.0, 5.0, 5.0]])
    xs = np.concatenate([extra, x])  # the unused vertex comes first
    S = shape(xs, f + 1)
    T = shape(deform(x, 0.1, seed=8), f)
    r = engine.squared_distance(S, T, {"lengthscale": 0.5, "precision": "double"}, gradient="both", device=device)
    assert r.source_gradient.shape == (len(xs), 3) and r.target_gradient.shape == (len(x), 3)
    assert np.all(r.source_gradient[0] == 0)
    plain = engine.squared_distance(shape(x, f), T, {"lengthscale": 0.5, "precision": "double"}, device=device)
    np.testing.assert_allclose(r.source_gradient[1:], plain.source_gradient, rtol=1e-12, atol=1e-15)


def test_planar_input_with_z_column_gets_a_zero_z_gradient(device):
    x, e = ellipse(30)
    x3 = np.concatenate([x, np.zeros((len(x), 1))], 1)
    y3 = np.concatenate([deform(x, 0.1, seed=9), np.zeros((len(x), 1))], 1)
    S, T = shape(x3, e), shape(y3, e)
    assert S.dim == 2 and S.input_dim == 3
    r = engine.squared_distance(S, T, {"lengthscale": 0.3, "precision": "double"}, device=device)
    assert r.source_gradient.shape == (30, 3) and np.all(r.source_gradient[:, 2] == 0)
    # the 3D computation of the same curves agrees: z is not special
    lifted = engine.squared_distance(
        shape(x3 + [0, 0, 1e-30], e),
        shape(y3 + [0, 0, 1e-30], e),
        {"lengthscale": 0.3, "precision": "double"},
        device=device,
    )
    assert abs(lifted.squared_distance - r.squared_distance) <= 1e-11 * sum(r.self_energies)


def test_value_does_not_depend_on_the_gradient_request(device):
    x, f = icosphere(2)
    S, T = shape(x, f), shape(deform(x, 0.2, seed=10), f)
    spec = {"lengthscale": 0.3}
    vals = [engine.squared_distance(S, T, spec, gradient=g, device=device) for g in ("none", "source", "both")]
    bound = 1e-5 * sum(vals[0].self_energies)
    assert max(v.squared_distance for v in vals) - min(v.squared_distance for v in vals) <= bound
    assert vals[0].source_gradient is None and vals[1].target_gradient is None


def test_cached_self_terms_are_used(device):
    x, f = icosphere(2)
    S, T = shape(x, f), shape(deform(x, 0.2, seed=11), f)
    # the cross term is summed with the shape of the smaller id as the source (as in
    # matrices); a source gradient for the other one sums it once more, value-only, in the
    # same launch
    for gradient, launches in (("none", 1), ("source", 1), ("both", 1)):
        spec = {"lengthscale": 0.3, "precision": "double"}
        full = engine.squared_distance(S, T, spec, gradient=gradient, device=device)
        assert full.computed_self_terms == 2
        before = device.launches
        again = engine.squared_distance(S, T, spec, gradient=gradient, device=device, self_terms=full.self_terms)
        assert device.launches - before == launches and again.computed_self_terms == 0
        assert again.squared_distance == full.squared_distance
        for a, b in ((again.source_gradient, full.source_gradient), (again.target_gradient, full.target_gradient)):
            assert (a is None and b is None) or np.array_equal(a, b)


def test_a_cached_energy_without_gradient_is_completed(device):
    x, f = icosphere(1)
    S, T = shape(x, f), shape(deform(x, 0.2, seed=12), f)
    spec = {"lengthscale": 0.3}
    plain = engine.squared_distance(S, T, spec, gradient="none", device=device)
    r = engine.squared_distance(S, T, spec, gradient="source", device=device, self_terms=plain.self_terms)
    assert r.computed_self_terms == 1 and r.self_terms[0].element_gradients is not None


def test_value_and_gradient_kernels_give_the_same_bits(device):
    """The value comes out of the gradient kernel unchanged, so cached energies do not
    depend on which request computed them."""
    for spec in (
        {"lengthscale": 0.3},
        {"lengthscale": [0.5, 0.2], "kernel": "cauchy", "precision": "double"},
        {"lengthscale": 0.3, "metric": "varifold"},
    ):
        x, f = icosphere(3)
        S = shape(x, f)
        assert engine.self_term(S, spec, device).energy == engine.self_term(S, spec, device, gradient=True).energy


def test_threads_sharing_one_device_get_the_same_answers(device):
    from concurrent.futures import ThreadPoolExecutor

    x, f = icosphere(2)
    shapes = [shape(deform(x, 0.1, seed=30 + k), f) for k in range(4)]
    specs = [{"lengthscale": 0.3}, {"metric": "varifold", "lengthscale": 0.5}]
    jobs = [(i, j, s) for i in range(4) for j in range(4) for s in range(2)]

    def run(job):
        i, j, s = job
        r = engine.squared_distance(shapes[i], shapes[j], specs[s], gradient="source", device=device)
        return r.squared_distance, r.source_gradient

    serial = [run(j) for j in jobs]
    with ThreadPoolExecutor(6) as pool:
        parallel = list(pool.map(run, jobs * 2))
    for (d0, g0), (d1, g1) in zip(serial * 2, parallel):
        assert d0 == d1 and np.array_equal(g0, g1)


@pytest.mark.parametrize("kind", ["surface", "planar", "curve"])
def test_the_kept_chain_rule_gives_the_bits_of_the_one_computed_each_time(kind, monkeypatch):
    # a small shape keeps its corner incidence and halved sides (geometry._corner_sums,
    # _halved_sides); a large one computes them each call: the same vertex gradients to the bit
    x, el = ellipse(200) if kind == "curve" else icosphere(2)
    if kind == "planar":
        x = x[:, :2] * [1.0, 0.5]
    m = len(geometry.currents(shape(x, el)).points)
    rng = np.random.default_rng(7)
    g = rng.standard_normal((m, {"surface": 6, "planar": 3, "curve": 4}[kind])) * 10.0 ** rng.integers(-30, 30, (m, 1))
    grads = []
    for kept_max in (1 << 18, 0):
        monkeypatch.setattr(geometry, "CHAIN_KEPT_MAX", kept_max)
        grads.append(geometry.currents(shape(x, el)).vertex_gradient(g))
    assert np.array_equal(grads[0], grads[1]) and np.all(np.isfinite(grads[0]))
