"""Normal cycles of triangle meshes (metrics.md, "Normal cycles of surfaces"): the closed form
against a float64 loop implementation, gradients against finite differences, properties."""

import numpy as np
import pytest

from service.compute import engine
from service.domain import geometry

import reference as ref
from factories import book, cylinder_piece, deform, icosphere, open_square, random_rotation, shape

MESHES = {
    "icosphere": (lambda: icosphere(1), 0.6),
    "cylinder": (lambda: cylinder_piece(), 0.6),
    "square": (lambda: open_square(4), 0.5),
    "book": (lambda: book(3), 0.8),
}
BOUND = {"single": 1e-5, "double": 1e-11}
# the finite differences' meshes: the closed one is the icosahedron, whose 12 vertices and 30
# sharp edges cost the python reference a fraction of the icosphere's 42 and 120
FD_MESHES = {"icosahedron": (lambda: icosphere(0), 0.6), **{k: v for k, v in MESHES.items() if k != "icosphere"}}


def spec(ls, quadrature, precision="double", kernel="gaussian"):
    return {
        "metric": "normal_cycles",
        "lengthscale": ls,
        "quadrature": quadrature,
        "precision": precision,
        "kernel": kernel,
    }


@pytest.mark.parametrize("precision", ["single", "double"])
@pytest.mark.parametrize("quadrature", ["midpoint", "gauss2"])
@pytest.mark.parametrize("kernel", ["gaussian", "cauchy"])
@pytest.mark.parametrize("mesh", list(MESHES))
def test_matches_the_closed_form(mesh, kernel, quadrature, precision, device):
    make, ls = MESHES[mesh]
    x, f = make()
    S, T = (x, f), (deform(x, 0.15, seed=3), f)
    m = spec(ls, quadrature, precision, kernel)
    want, scale = ref.squared_distance(m, S, T)
    got = engine.squared_distance(shape(*S), shape(*T), m, gradient="none", device=device)
    assert want > 1e-3 * scale
    assert abs(got.squared_distance - want) <= BOUND[precision] * scale


@pytest.mark.slow  # finite differences of a python reference: seconds each
@pytest.mark.parametrize("quadrature", ["midpoint", "gauss2"])
@pytest.mark.parametrize("mesh", list(FD_MESHES))
def test_gradients_match_finite_differences(mesh, quadrature, device):
    make, ls = FD_MESHES[mesh]
    x, f = make()
    S, T = (x, f), (deform(x, 0.15, seed=4), f)
    m = spec(ls, quadrature)
    fd_s = ref.fd_gradient(m, S, T, which="source")
    fd_t = ref.fd_gradient(m, S, T, which="target")
    for precision, tol in (("double", 1e-6), ("single", 1e-4)):
        r = engine.squared_distance(shape(*S), shape(*T), dict(m, precision=precision), gradient="both", device=device)
        for got, want in ((r.source_gradient, fd_s), (r.target_gradient, fd_t)):
            assert np.abs(got - want).max() <= tol * np.abs(want).max(), precision


@pytest.mark.parametrize("mesh", list(MESHES))
def test_invariant_under_rigid_motions(mesh, device):
    make, ls = MESHES[mesh]
    x, f = make()
    y = deform(x, 0.15, seed=5)
    R, t = random_rotation(3, seed=6), np.array([2.0, -1.0, 3.5])
    m = spec(ls, "gauss2")
    a = engine.squared_distance(shape(x, f), shape(y, f), m, device=device)
    b = engine.squared_distance(shape(x @ R.T + t, f), shape(y @ R.T + t, f), m, device=device)
    assert abs(a.squared_distance - b.squared_distance) <= 1e-11 * sum(a.self_energies)
    np.testing.assert_allclose(b.source_gradient, a.source_gradient @ R.T, atol=1e-9 * np.abs(a.source_gradient).max())


def test_a_flat_square_carries_only_its_boundary(device):
    x, f = open_square(5)
    S = shape(x, f)
    edges, side_edge, _ = geometry._surface_edges(S)
    interior = np.bincount(side_edge) == 2
    N = geometry.representation(S, "nc_edges").attrs[:, 3:]
    assert interior.sum() > 0 and np.abs(N[interior]).max() < 1e-15  # flat edges: no normal jump
    r = engine.squared_distance(S, S, spec(0.5, "midpoint"), gradient="source", device=device)
    assert r.squared_distance == 0 and np.abs(r.source_gradient).max() <= 1e-12 * r.self_energies[0]
    # the boundary vertices of the square: A_v is half the sum of the unit boundary vectors
    B = geometry.representation(S, "nc_boundary")
    assert len(B.points) == 16  # the 4 x 4 boundary ring of a 5 x 5 grid
    corner = np.flatnonzero(np.all(B.points == [0.0, 0.0, 1.0], axis=1))[0]
    np.testing.assert_allclose(np.abs(B.attrs[corner]), [0.5, 0.5, 0.0])


def test_closed_and_non_manifold_meshes():
    closed = shape(*icosphere(1))
    assert len(geometry.representation(closed, "nc_boundary").points) == 0  # no boundary term
    b = shape(*book(3))
    edges, side_edge, _ = geometry._surface_edges(b)
    spine = np.flatnonzero(np.all(edges == [0, 1], axis=1))[0]
    assert np.bincount(side_edge)[spine] == 3
    A = geometry.representation(b, "nc_boundary")
    # the spine (3 faces) has weight 1 - 3/2 = -1/2: vertices 0 and 1 carry it
    assert {0, 1} <= {int(i) for i in np.flatnonzero(np.isin(b.vertices, A.points).all(axis=1))}


def test_separates_meshes_that_currents_cannot(device):
    """A flat square and a finely corrugated one: at a lengthscale much larger than the
    corrugation their currents nearly agree (same projected area and boundary), their
    normal cycles do not (every fold is a dihedral edge)."""
    flat = shape(*open_square(17))
    ridges = shape(*open_square(17, bump=lambda X, Y: 0.03 * np.where(np.round(X * 16) % 2 == 0, 0.0, 1.0)))
    l = 0.5
    cur = engine.squared_distance(
        flat, ridges, {"metric": "currents", "lengthscale": l, "precision": "double"}, device=device
    )
    nc = engine.squared_distance(flat, ridges, spec(l, "midpoint"), device=device)
    rel = lambda r: r.squared_distance / sum(r.self_energies)  # noqa: E731
    assert rel(cur) < 1e-3 and rel(nc) > 20 * rel(cur), (rel(cur), rel(nc))


def test_gauss2_is_closer_than_midpoint_to_the_exact_edge_integrals(device):
    """On a coarse mesh the midpoint rule errs by about (h/l)^2, the 2 x 2 Gauss rule by
    about (h/l)^4: against the edge integrals computed with many nodes."""
    x, f = cylinder_piece(5, 3)
    S, T = (x, f), (deform(x, 0.1, seed=7), f)
    for ls in (0.8, 1.6):
        m = spec(ls, "midpoint")
        exact = _fine_edge_quadrature(m, S, T)
        mid = ref.surface_normal_cycle_inner(m, S, T)
        g2 = ref.surface_normal_cycle_inner(dict(m, quadrature="gauss2"), S, T)
        assert abs(g2 - exact) < 0.2 * abs(mid - exact)
        engine_g2 = engine.inner_product(shape(*S), shape(*T), dict(m, quadrature="gauss2"), device)[0]
        assert abs(engine_g2 - g2) <= 1e-11 * abs(g2)


def _fine_edge_quadrature(spec_, S, T, nodes=24):
    """The closed form with int_e int_e' k by a 24-point Gauss rule per edge."""
    s, w = np.polynomial.legendre.leggauss(nodes)
    s, w = 0.5 * (s + 1), 0.5 * w
    (P, t, N, _), (BP, BA) = ref.surface_normal_cycle_elements(*S, "midpoint")
    (Q, t2, N2, _), (BQ, BB) = ref.surface_normal_cycle_elements(*T, "midpoint")
    pa = (P - 0.5 * t)[:, None, :] + s[None, :, None] * t[:, None, :]
    qa = (Q - 0.5 * t2)[:, None, :] + s[None, :, None] * t2[:, None, :]
    K = ref.point_kernel(spec_, pa.reshape(-1, 3), qa.reshape(-1, 3)).reshape(len(P), nodes, len(Q), nodes)
    kint = np.einsum("injm,n,m->ij", K, w, w)
    edge = (kint * (t @ t2.T) * (N @ N2.T)).sum()
    vertex = (ref.point_kernel(spec_, BP, BQ) * (BA @ BB.T)).sum()
    return 4.0 * edge + np.pi**2 * vertex


def test_quadrature_errors_shrink_at_the_stated_rates():
    """metrics.md: midpoint error ~ C (h/l)^2, gauss2 ~ (h/l)^4. Doubling l must divide them
    by about 4 and 16 (observed orders between 1.7-2.3 and 3.4-4.6), against edge integrals
    by a 24-point Gauss rule."""
    x, f = cylinder_piece(5, 3)
    S, T = (x, f), (deform(x, 0.1, seed=8), f)
    errors = {"midpoint": [], "gauss2": []}
    for ls in (1.0, 2.0, 4.0):
        m = spec(ls, "midpoint")
        exact = _fine_edge_quadrature(m, S, T)
        for q in errors:
            errors[q].append(abs(ref.surface_normal_cycle_inner(dict(m, quadrature=q), S, T) - exact) / abs(exact))
    for q, (lo, hi) in (("midpoint", (1.7, 2.3)), ("gauss2", (3.4, 4.6))):
        orders = np.log2(np.array(errors[q][:-1]) / np.array(errors[q][1:]))
        assert np.all((orders > lo) & (orders < hi)), (q, orders, errors[q])


def tetrahedron():
    x = np.array([[0.0, 0.0, 0.2], [1.0, 0.1, 0.0], [0.2, 1.0, 0.1], [0.3, 0.3, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    return x, f


TINY = {"tetrahedron": tetrahedron, "square": lambda: open_square(3), "cylinder": lambda: cylinder_piece(4, 3)}


@pytest.mark.slow  # a brute-force quadrature in python
@pytest.mark.parametrize("mesh", list(TINY))
def test_closed_form_equals_a_brute_force_quadrature_of_the_normal_bundle(mesh):
    """With exact edge integrals, the closed form (edge + boundary terms) is the whole normal
    bundle's pairing: sheets, edge circles, vertex regions, inclusion-exclusion."""
    import normal_bundle

    x, f = TINY[mesh]()
    S, T = (x, f), (deform(x, 0.1, seed=9), f)
    for ls in (0.5, 2.0):
        m = spec(ls, "midpoint")
        for a, b in ((S, S), (S, T), (T, T)):
            brute = normal_bundle.inner(m, a, b)
            closed = _fine_edge_quadrature(m, a, b)
            assert abs(brute - closed) <= 1e-11 * abs(closed), (mesh, ls, brute, closed)


@pytest.mark.slow  # a brute-force quadrature in python
@pytest.mark.parametrize("mesh", list(TINY))
def test_gauss2_converges_to_the_brute_force_at_fourth_order(mesh, device):
    """metrics.md: the 2 x 2 Gauss rule errs by O((h/l)^4): doubling the lengthscale divides
    the engine's error against the brute-force normal bundle by about 16."""
    import normal_bundle

    x, f = TINY[mesh]()
    S, T = (x, f), (deform(x, 0.1, seed=10), f)
    errors = []
    for ls in (1.0, 2.0, 4.0):
        brute = normal_bundle.inner(spec(ls, "midpoint"), S, T)
        got = engine.inner_product(shape(*S), shape(*T), spec(ls, "gauss2"), device)[0]
        errors.append(abs(got - brute) / abs(brute))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.4) & (orders < 4.6)), (mesh, orders, errors)
