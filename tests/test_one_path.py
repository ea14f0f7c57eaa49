"""One path per computation: a pair's d^2 and gradient are the same bits from /distances
(before and after a matrix job over it, in either direction), a matrix, the Python API and
the CLI (a Dask worker's tiles: tests/test_cluster.py)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute import engine, plans
from service.compute.matrix import compute_matrix
from service.settings import Settings

from factories import deform, ellipse, icosphere, shape, write_vtk
from helpers import upload_arrays, wait

ROOT = Path(__file__).resolve().parents[1]
SPECS = [
    {"lengthscale": 0.4},
    {"lengthscale": 0.4, "precision": "double"},
    {"lengthscale": [0.6, 0.2], "metric": "varifold"},
    {"lengthscale": 0.5, "metric": "normal_cycles"},
]


def surfaces():
    x, f = icosphere(2)
    return [(deform(x, 0.15, seed=k), f) for k in range(3)]


def distance(c, a, b, spec, gradient="source"):
    r = c.post("/distances", json={"source": a, "target": b, "metric": spec, "gradient": gradient})
    assert r.status_code == 200, r.text
    return r.json()


def matrix(c, ids, spec):
    job = c.post("/matrices", json={"shapes": ids, "metric": spec}).json()["job_id"]
    assert wait(c, job)["status"] == "succeeded"
    return np.array(c.get(f"/jobs/{job}/result").json()["squared_distances"])


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: "-".join(map(str, s.values())))
def test_distances_matrices_and_the_python_api_agree_to_the_bit(tmp_path, spec, device):
    shapes = surfaces()
    # a store where the distance comes first, and one where the matrix does
    with (
        TestClient(create_app(Settings(data_dir=tmp_path / "a"))) as c1,
        TestClient(create_app(Settings(data_dir=tmp_path / "b"))) as c2,
    ):
        ids = [upload_arrays(c1, x, f)["id"] for x, f in shapes]
        assert [upload_arrays(c2, x, f)["id"] for x, f in shapes] == ids
        first = distance(c1, ids[0], ids[1], spec)
        m1 = matrix(c1, ids, spec)
        after = distance(c1, ids[0], ids[1], spec)
        m2 = matrix(c2, ids, spec)
        later = distance(c2, ids[0], ids[1], spec)
        back = distance(c2, ids[1], ids[0], spec, gradient="both")
    assert first == dict(after, elapsed_ms=first["elapsed_ms"]) == dict(later, elapsed_ms=first["elapsed_ms"])
    d2 = first["squared_distance"]
    assert m1[0, 1] == m1[1, 0] == m2[0, 1] == d2 == back["squared_distance"]
    assert np.array_equal(m1, m2)
    assert back["target_gradient"] == first["source_gradient"]
    S, T = (shape(x, f) for x, f in shapes[:2])
    api = engine.squared_distance(S, T, spec, gradient="source", device=device)
    assert api.squared_distance == d2 and np.array_equal(api.source_gradient, np.array(first["source_gradient"]))
    assert np.array_equal(compute_matrix([shape(x, f) for x, f in shapes], None, spec, device), m1)


@pytest.mark.slow
def test_the_cli_gives_the_same_bits(tmp_path, device):
    x, e = ellipse(40)
    a = write_vtk(tmp_path / "a.vtk", x, e.tolist())
    b = write_vtk(tmp_path / "b.vtk", deform(x, 0.2, seed=2), e.tolist())
    out = subprocess.run(
        [sys.executable, "-m", "service", "distance", a, b, "--lengthscale", "0.3"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    cli = json.loads(out.stdout)
    from service.formats.readers import read_shape

    api = engine.squared_distance(read_shape(a), read_shape(b), {"lengthscale": 0.3}, device=device)
    assert cli["squared_distance"] == api.squared_distance
    assert np.array_equal(np.array(cli["source_gradient"]), api.source_gradient)


def test_a_self_term_is_cached_once_and_never_rewritten(tmp_path):
    shapes = surfaces()
    spec = {"lengthscale": 0.4}
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        ids = [upload_arrays(c, x, f)["id"] for x, f in shapes]
        matrix(c, ids, spec)
        store = c.app.state.ctx.store
        key = '{"kernel":"gaussian","lengthscale":0.4,"metric":"currents","precision":"single"}'
        before = store.get_self_term(ids[0], key)
        assert before is not None and before.element_gradients is None
        distance(c, ids[0], ids[1], spec)  # adds the gradient, keeps the value
        after = store.get_self_term(ids[0], key)
        assert after.energy == before.energy and after.element_gradients is not None


def test_sums_cached_by_a_version_with_other_bits_are_dropped_on_opening(tmp_path):
    # a store whose self-terms and tiles another layout of the sums computed: summed again,
    # so that a cached self-term is still the bits a fresh one has
    import sqlite3

    from service.compute.device import SUMS_VERSION
    from service.store.database import Store

    shapes = surfaces()
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        ids = [upload_arrays(c, x, f)["id"] for x, f in shapes]
        matrix(c, ids, {"lengthscale": 0.4})
        assert c.app.state.ctx.store.count_self_terms() == len(ids)
    Store(tmp_path).close()  # the same version: kept
    assert Store(tmp_path).count_self_terms() == len(ids)
    conn = sqlite3.connect(tmp_path / "currents.sqlite3")
    with conn:
        assert conn.execute("SELECT value FROM meta WHERE key = 'sums'").fetchone() == (SUMS_VERSION,)
        conn.execute("UPDATE meta SET value = 'an earlier one' WHERE key = 'sums'")
        conn.execute("INSERT INTO tiles (job_id, tile, cross_terms) SELECT id, 7, x'00' FROM jobs LIMIT 1")
    conn.close()
    store = Store(tmp_path)
    assert store.count_self_terms() == 0
    assert store._conn().execute("SELECT COUNT(*) FROM tiles").fetchone()[0] == 0
    assert len(store.shape_ids()) == len(ids)  # the shapes themselves stay
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        fresh = distance(c, ids[0], ids[1], {"lengthscale": 0.4})
        assert np.isfinite(fresh["squared_distance"])
        assert c.app.state.ctx.store.count_self_terms() == 2


def test_a_distance_without_gradients_computes_none(device):
    S, T = (shape(x, f) for x, f in surfaces()[:2])
    r = engine.squared_distance(S, T, {"lengthscale": 0.4}, gradient="none", device=device)
    assert all(t.gradient is None for t in r.self_terms)


MIXED = [
    ({"lengthscale": 0.4}, "surface"),
    ({"lengthscale": [0.8, 0.3], "kernel": "cauchy"}, "surface"),
    ({"lengthscale": 0.5, "metric": "varifold"}, "surface"),
    ({"lengthscale": 0.5, "metric": "varifold", "orientation": "unoriented"}, "surface"),
    ({"lengthscale": 0.5, "metric": "normal_cycles"}, "surface"),
    ({"lengthscale": 0.5, "metric": "normal_cycles"}, "curve"),
]


@pytest.mark.parametrize("precision", ["single", "double"])
@pytest.mark.parametrize(
    "spec,kind,budget",
    [(s, k, b) for s, k in MIXED for b in (0.0, 1e-3) if not b or s.get("kernel", "gaussian") == "gaussian"],
    ids=lambda v: "-".join(map(str, v.values())) if isinstance(v, dict) else str(v),
)
def test_one_launch_with_and_without_gradients_gives_the_bits_of_two(device, spec, kind, precision, budget):
    # the pairs summed without their gradients in a launch with gradients (pairsum.cl: ~pair
    # units) are the bits of a launch without any, and the others those of one with all
    from service.domain.metrics import MetricSpec, plan

    if budget:  # five copies in a row: far block pairs to skip
        x, f = icosphere(2) if kind == "surface" else ellipse(150)
        step = np.eye(x.shape[1])[0] * 4.0
        row = lambda v: np.concatenate([v + k * step for k in range(5)])  # noqa: E731
        cells = np.concatenate([np.asarray(f) + k * len(x) for k in range(5)])
        S, T = shape(row(x), cells), shape(row(deform(x, 0.15, seed=1)), cells)
        spec = dict(spec, lengthscale=0.3 if kind == "surface" else 0.2)
    elif kind == "surface":
        (x, f), (y, _) = surfaces()[:2]
        S, T = shape(x, f), shape(y, f)
    else:
        x, e = ellipse(40)
        S, T = shape(x, e), shape(deform(x, 0.2, seed=2), e)
    concrete = MetricSpec.parse({**spec, "precision": precision}).for_kind(S.kind)
    plans = [plan(concrete, S), plan(concrete, T)]
    pairs = np.array([(0, 0), (0, 1), (1, 0), (1, 1)])
    graded = np.array([True, False, True, False])
    moved = skipped = False
    for k, term in enumerate(plans[0].terms):
        kernel = device.kernel(term.kernel)
        packed = device.pack([p.terms[k].elements.fields for p in plans], kernel)
        cut = None
        if budget:
            cut = budget * np.abs(device.pair_sums(kernel, packed, pairs).values)
        launches = device.launches
        mixed = device.pair_sums(kernel, packed, pairs, graded, budgets=cut)
        assert device.launches - launches <= 1  # none for an empty term (a closed surface's boundary)
        skipped |= bool(mixed.skipped.any())
        plain = device.pair_sums(kernel, packed, pairs[~graded], budgets=None if cut is None else cut[~graded])
        with_grads = device.pair_sums(kernel, packed, pairs[graded], True, budgets=None if cut is None else cut[graded])
        for part, mask in ((plain, ~graded), (with_grads, graded)):
            assert np.array_equal(mixed.values[mask], part.values)
            assert np.array_equal(mixed.bounds[mask], part.bounds)
        assert [g is None for g in mixed.grads] == list(~graded)
        for n, g in zip(np.flatnonzero(graded), with_grads.grads):
            assert np.array_equal(mixed.grads[n], g)
            moved |= bool(np.any(g != 0))
        for n, b in zip(np.flatnonzero(graded), with_grads.grad_bounds):
            assert np.array_equal(mixed.grad_bounds[n], b)
    assert moved and skipped == bool(budget)


def test_far_pairs_in_double_are_left_out_as_their_zeros_with_or_without_gradients(device):
    # five copies 4 apart under l = 0.15: most pairs lie below double's normal range (x > 708),
    # which the kernel without gradients leaves out of its sums (pairsum.h: LEAVE_OUT_FAR) and
    # the one with them zeroes: the same bits, and the float64 reference within the bound
    from service.domain.metrics import MetricSpec, plan

    import reference

    x, f = icosphere(2)
    step = np.array([4.0, 0.0, 0.0])
    row = lambda v: np.concatenate([v + k * step for k in range(5)])  # noqa: E731
    cells = np.concatenate([np.asarray(f) + k * len(x) for k in range(5)])
    arrays = [(row(x), cells), (row(deform(x, 0.15, seed=1)), cells)]
    S, T = (shape(*a) for a in arrays)
    spec = MetricSpec.parse({"lengthscale": 0.15, "precision": "double"})
    c = 1 / (2 * 0.15**2)
    centres = [plan(spec, s).terms[0].elements.points for s in (S, T)]
    d2 = ((centres[0][:, None, :] - centres[1][None, :, :]) ** 2).sum(-1)
    assert (c * d2 > 708).mean() > 0.4  # about half the pairs: every copy against those 8 or more away
    plans = [plan(spec, S), plan(spec, T)]
    kernel = device.kernel(plans[0].terms[0].kernel)
    packed = device.pack([p.terms[0].elements.fields for p in plans], kernel)
    pairs, graded = np.array([(0, 0), (0, 1), (1, 0), (1, 1)]), np.array([True, False, True, False])
    mixed = device.pair_sums(kernel, packed, pairs, graded)
    plain = device.pair_sums(kernel, packed, pairs)
    assert np.array_equal(mixed.values, plain.values) and np.array_equal(mixed.bounds, plain.bounds)
    for (a, b), value, bound in zip(pairs, plain.values, plain.bounds):
        exact = reference.inner({"lengthscale": 0.15}, arrays[a], arrays[b])
        assert abs(value - exact) <= bound, (a, b, value, exact, bound)


@pytest.mark.parametrize("precision", ["single", "double"])
def test_a_self_term_sums_half_its_block_pairs_and_is_the_same_bits_with_a_gradient(device, precision):
    # a set of at least HALF_MIN_BLOCKS blocks against itself: each block pair once (twice
    # weighted), with a gradient too (beside the gradient's own sum, in the same launch)
    from service.compute import device as device_module
    from service.domain.metrics import MetricSpec, plan

    x, f = icosphere(4)
    S, T = shape(x, f), shape(deform(x, 0.15, seed=5), f)
    spec = MetricSpec.parse({"lengthscale": 0.3, "precision": precision})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kernel = device.kernel(a.kernel)
    packed = device.pack([a.elements.fields, b.elements.fields], kernel)
    pairs = np.array([(0, 0), (0, 1), (1, 1)])
    assert list(device_module.halves(packed, pairs)) == [True, False, True]
    units, weights = device_module.exact_units(packed, pairs, device_module.halves(packed, pairs), 128)
    nb = packed.blocks_of(0)
    work = np.bincount(units[:, 3], weights=(units[:, 2] - units[:, 1]) * weights) / packed.vw
    assert np.array_equal(work, [nb * nb, nb * nb, nb * nb])  # every block pair, once or mirrored
    assert (units[units[:, 3] == 0, 2] - units[units[:, 3] == 0, 1]).sum() < 0.51 * nb * nb * packed.vw
    plain = device.pair_sums(kernel, packed, pairs)
    mixed = device.pair_sums(kernel, packed, pairs, np.array([True, True, False]))
    alone = device.pair_sums(kernel, packed, pairs[:1], True)
    assert np.array_equal(plain.values, mixed.values) and np.array_equal(plain.bounds, mixed.bounds)
    assert alone.values[0] == plain.values[0] and np.array_equal(alone.grads[0], mixed.grads[0])
    # the half against every block pair summed: the same set packed twice, a cross pair
    twin = device.pack([a.elements.fields, a.elements.fields], kernel)
    whole = device.pair_sums(kernel, twin, np.array([(0, 1)]))
    assert abs(whole.values[0] - plain.values[0]) <= whole.bounds[0] + plain.bounds[0]
    # the engine: a shape against an equal one is 0 to the bit, with its gradient
    r = engine.squared_distance(
        S, shape(x.copy(), f), {"lengthscale": 0.3, "precision": precision}, gradient="source", device=device
    )
    assert r.squared_distance == 0.0 and not np.any(r.source_gradient)


@pytest.mark.parametrize("subdivisions", [2, 3, 5])
def test_a_graded_self_term_adds_the_blocks_before_each_block_to_its_half(device, subdivisions):
    # its units: the half's (the value's), then each block against those before it (weight
    # 0, for the gradient) and empty ranges, as many units a block; every block pair once
    from service.domain.metrics import MetricSpec, plan

    x, f = icosphere(subdivisions)
    S = shape(x, f)
    spec = MetricSpec.parse({"lengthscale": 0.3, "precision": "single"})
    a = plan(spec, S).terms[0]
    kernel = device.kernel(a.kernel)
    packed = device.pack([a.elements.fields], kernel)
    nb, vw = packed.blocks_of(0), packed.vw
    assert nb >= plans.HALF_MIN_BLOCKS
    half, hw = plans.half_units(packed, 0, device.units_wanted)
    whole, ww = plans.half_units(packed, 0, device.units_wanted, whole=True)
    assert np.array_equal(whole[ww != 0], half) and np.array_equal(ww[ww != 0], hw)
    per_block = np.bincount(whole[:, 0], minlength=nb)
    assert (per_block == per_block[0]).all() and np.all(np.diff(whole[:, 0]) >= 0)
    cover = np.zeros((nb, nb * vw), int)  # how often each block meets each target column
    for blk, begin, end, _ in whole:
        cover[blk, begin:end] += 1
    assert (cover == 1).all()
    graded = device.pair_sums(kernel, packed, np.array([(0, 0)]), True)
    plain = device.pair_sums(kernel, packed, np.array([(0, 0)]))
    assert graded.values[0] == plain.values[0] and graded.bounds[0] == plain.bounds[0]
    # the gradient of every pair: as the same set against a copy of itself, a cross pair
    twin = device.pack([a.elements.fields, a.elements.fields], kernel)
    cross = device.pair_sums(kernel, twin, np.array([(0, 1)]), True)
    g, want = graded.grads[0], cross.grads[0]
    assert np.abs(g - want).max() <= 1e-5 * np.abs(want).max()


def test_a_distance_from_cached_self_terms_is_the_bits_of_a_fresh_one(tmp_path, device):
    # a self-term's gradient is kept on its elements, one array per term (an open surface's
    # normal cycles: the edge and the boundary term), through the store's bytes and back
    from service.domain.metrics import MetricSpec, self_term_key

    from factories import open_square

    x, f = open_square(6, bump=lambda X, Y: 0.2 * np.cos(3 * X) * Y)
    y = deform(x, 0.1, seed=3)
    spec = {"lengthscale": 0.5, "metric": "normal_cycles", "precision": "single"}
    want = engine.squared_distance(shape(x, f), shape(y, f), spec, gradient="both", device=device)
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        a, b = upload_arrays(c, x, f)["id"], upload_arrays(c, y, f)["id"]
        counters = c.app.state.ctx.counters
        first = distance(c, a, b, spec, gradient="both")
        computed = counters["self_terms_computed"]
        again = distance(c, a, b, spec, gradient="both")
        back = distance(c, b, a, spec, gradient="both")
        assert computed == 2 and counters["self_terms_computed"] == computed  # the second and third from the store
        concrete = MetricSpec.parse(spec).for_kind("surface").with_precision(first["precision_used"])
        key = self_term_key(concrete, 3, 3)
        kept = c.app.state.ctx.store.get_self_terms([a, b], [key, key])
        plain = c.app.state.ctx.store.get_self_terms([a, b], [key, key], [False, False])  # the gradients not read
    assert all(t is not None and len(t.element_gradients) == 2 for t in kept)
    assert [t.energy for t in plain] == [t.energy for t in kept] and all(t.element_gradients is None for t in plain)
    for got in (first, again):
        assert got["squared_distance"] == want.squared_distance
        assert np.array_equal(got["source_gradient"], want.source_gradient)
        assert np.array_equal(got["target_gradient"], want.target_gradient)
    assert back["squared_distance"] == want.squared_distance
    assert np.array_equal(back["source_gradient"], want.target_gradient)
    assert np.array_equal(back["target_gradient"], want.source_gradient)


def test_the_order_a_launch_runs_its_units_in_changes_no_bits(device, monkeypatch):
    # a half sum's units run lightest first (plans.launch_order); in any other order each
    # writes the same row and every sum is the same bits
    from service.compute import plans as plans_module
    from service.domain.metrics import MetricSpec, plan

    x, f = icosphere(4)
    spec = MetricSpec.parse({"lengthscale": 0.3, "precision": "single"})
    a, b = plan(spec, shape(x, f)).terms[0], plan(spec, shape(deform(x, 0.15, seed=5), f)).terms[0]
    kernel = device.kernel(a.kernel)
    pairs, graded = np.array([(0, 1), (0, 0), (1, 1)]), np.array([True, True, False])
    packed = device.pack([a.elements.fields, b.elements.fields], kernel)
    lightest = device.pair_sums(kernel, packed, pairs, graded)
    (launch,) = packed.launches.values()
    cum = np.concatenate([[0], np.cumsum(launch.ranges[:, 1] - launch.ranges[:, 0])])
    cost = (cum[launch.units[:, 2]] - cum[launch.units[:, 1]]) * np.where(launch.units[:, 3] >= 0, 1.6, 1.0)
    assert launch.order is not None and np.all(np.diff(cost[launch.order]) >= 0)
    # the order is made with the work list, kept by the sets' counts (plans.ExactPlans): a
    # cache of its own, for the list to be laid out again in the order patched in
    monkeypatch.setattr(
        plans_module, "launch_order", lambda units, ranges, with_grad: np.arange(len(units))[::-1].copy()
    )
    monkeypatch.setattr(device, "exact_plans", plans_module.ExactPlans())
    again = device.pack([a.elements.fields, b.elements.fields], kernel)
    reversed_ = device.pair_sums(kernel, again, pairs, graded)
    (other,) = again.launches.values()
    assert np.array_equal(other.order, np.arange(len(other.units))[::-1])
    assert np.array_equal(lightest.values, reversed_.values) and np.array_equal(lightest.bounds, reversed_.bounds)
    assert all(np.array_equal(g, h) for g, h in zip(lightest.grads[:2], reversed_.grads[:2]))
