"""The spectral path's coefficients as a cache of each shape: a shape's spectrum depends only
on itself, the metric's terms and the grid's key (not on the other shapes of a set), so it
is transformed once and read back (from memory, or from the store after a restart) with
the same bits; a set that outgrows the grid's period gets a new grid and new coefficients,
the old ones dropped; re-centring is a phase factor."""

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute import spectral
from service.compute.matrix import solve_matrix
from service.domain.metrics import bind, bind_matrix
from service.jobs.spectra import StoredSpectra
from service.settings import Settings
from service.store.database import Store

from factories import deform, icosphere, shape
from helpers import upload_arrays, wait

METRIC = {"lengthscale": 0.4, "precision": "double", "method": "spectral"}


def _spheres(count, offset=0.0, seed=0):
    x, f = icosphere(1)
    return [shape(deform(x, 0.1 * (k + 1), seed=seed + k) + offset, f) for k in range(count)]


def _put(store, s):
    return store.add_shape(s, {})[0]["id"]


def _spectrum(s, grid, bound):
    return spectral.spectrum(bound.with_precision("double").plan(s), grid)


def test_a_shapes_coefficients_do_not_depend_on_the_set():
    """Two sets of the same period's step (one moved within the step's slack): the shape
    both hold gets the same bits in each."""
    a, b = _spheres(2)
    c = shape(b.vertices + np.array([0.05, -0.03, 0.02]), b.elements)
    bound = bind(METRIC, a, b)
    g1, g2 = spectral.grid_for([a, b], bound), spectral.grid_for([a, c], bound)
    assert g1.key == g2.key and g1.extent != g2.extent
    assert np.array_equal(_spectrum(a, g1, bound).vector, _spectrum(a, g2, bound).vector)


def test_the_period_is_the_ladders_next_step_and_covers_the_set():
    for extent in (1e-3, 0.7, 1.0, 3.3, 250.0):
        step, period = spectral.period_step(extent, [0.1], 1e-10)
        needed = extent + math.sqrt(2 * math.log(1e10)) * 0.1
        assert needed < period <= needed * 2 ** (1 / spectral.LADDER) * (1 + 1e-8)
        assert period == 2.0 ** (step / spectral.LADDER)


def test_re_centring_is_a_phase_factor():
    """A translated shape's coefficients are the original's times exp(i k . t 2 pi / L),
    computed about the coordinates' origin without losing digits to a large offset; and its
    distances are the original's."""
    (a,) = _spheres(1)
    t = np.array([1234.5, -987.25, 3.0])
    moved = shape(a.vertices + t, a.elements)
    bound = bind(METRIC, a, a)
    grid = spectral.grid_for([a], bound)
    va, vm = _spectrum(a, grid, bound).vector, _spectrum(moved, grid, bound).vector
    K = len(grid.kept)
    za = (va.reshape(3, 2, K)[:, 0] + 1j * va.reshape(3, 2, K)[:, 1]).astype(complex)
    zm = (vm.reshape(3, 2, K)[:, 0] + 1j * vm.reshape(3, 2, K)[:, 1]).astype(complex)
    k = spectral.frequencies(grid)
    phase = np.exp(1j * (2 * math.pi / grid.period) * (k @ np.fmod(t, grid.period)))
    assert np.abs(zm - za * phase).max() <= 1e-11 * np.abs(za).max()
    b, c = _spheres(2, seed=5)
    d = [
        solve_matrix([p], [q], {**METRIC}, None).squared_distances[0, 0]
        for p, q in ((b, c), (shape(b.vertices + t, b.elements), shape(c.vertices + t, c.elements)))
    ]
    assert abs(d[0] - d[1]) <= 1e-10 * d[0]


def test_the_store_keeps_one_grid_a_metric_and_drops_with_the_shape(tmp_path):
    store = Store(tmp_path)
    s = _spheres(1)[0]
    sid = _put(store, s)
    v = spectral.Spectrum(np.arange(6.0), 1.0, 2.0, 3.0, 55.0)
    store.put_spectrum(sid, "m", "g1", 3, v)
    got = store.get_spectra([sid, "0" * 32], "m", "g1")
    assert list(got) == [sid] and np.array_equal(got[sid].vector, v.vector) and got[sid].energy == 55.0
    assert store.spectra_kept([sid], "m", "g1") == {sid} and store.get_spectra([sid], "m", "g2") == {}
    assert store.spectrum_steps([sid, "0" * 32], "m") == {sid: 3}
    store.put_spectrum(sid, "m", "g2", 4, v)  # another grid: the first is dropped
    assert store.get_spectra([sid], "m", "g1") == {} and store.count_spectra(sid) == 1
    assert store.spectrum_steps([sid], "m") == {sid: 4}
    store.put_spectrum(sid, "other", "g2", 4, v)
    assert store.count_spectra(sid) == 2
    store.put_spectrum("f" * 32, "m", "g1", 3, v)  # no such shape: nothing kept
    assert store.count_spectra() == 2
    store.delete_shape(sid, "")
    assert store.count_spectra() == 0
    store.close()


def test_the_memory_budget_is_kept(tmp_path):
    store = Store(tmp_path)
    shapes = _spheres(3)
    sids = [_put(store, s) for s in shapes]
    cache = StoredSpectra(store, memory_bytes=2 * 8 * 100)
    grid = spectral.grid_for(shapes, bind(METRIC, shapes[0], shapes[1]))
    for sid in sids:
        cache.keep(sid, "m", grid, spectral.Spectrum(np.ones(100), 1.0, 1.0, 1.0, 100.0))
    assert cache.transformed == 3 and cache._bytes <= cache.memory_bytes and len(cache._items) == 2
    assert set(cache.get(sids, "m", grid.key)) == set(sids)  # the one memory dropped, from the store
    assert cache.which(sids + ["0" * 32], "m", grid.key) == set(sids) and cache.get(sids, "m", "other") == {}
    assert cache.steps(sids, "m") == {grid.step: 3}
    store.close()


def _matrix(client, ids, metric=METRIC):
    job = client.post("/matrices", json={"shapes": ids, "metric": metric}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    return client.get(f"/jobs/{job}/result").json()


def test_a_shape_is_transformed_once_whatever_asks(tmp_path):
    """A matrix transforms each shape; a second matrix of some of them, a query and a
    distance transform only shapes never seen; after a restart the store's coefficients
    give the same answers without a transform."""
    x, f = icosphere(1)
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        ids = [upload_arrays(c, deform(x, 0.1 * (k + 1), seed=k), f)["id"] for k in range(5)]
        counter = c.app.state.ctx.spectra
        first = _matrix(c, ids)
        assert first["method"] == "spectral" and counter.transformed == 5
        again = _matrix(c, ids[::-1][:4])
        assert counter.transformed == 5
        assert again["squared_distances"][0][1] == first["squared_distances"][4][3]
        new = upload_arrays(c, deform(x, 0.33, seed=99), f)["id"]
        query = c.post("/queries", json={"shape": new, "among": ids, "metric": METRIC, "k": 5}).json()
        assert query["method"] == "spectral" and counter.transformed == 6
        d = c.post("/distances", json={"source": ids[0], "target": new, "metric": METRIC}).json()
        assert counter.transformed == 6
        near = {n["id"]: n["squared_distance"] for n in query["results"]}
        assert d["squared_distance"] == pytest.approx(near[ids[0]], rel=1e-12)
        assert c.app.state.ctx.store.count_spectra() == 6
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        again = c.post("/queries", json={"shape": new, "among": ids, "metric": METRIC, "k": 5}).json()
        assert again == query and c.app.state.ctx.spectra.transformed == 0


def test_a_database_that_outgrows_the_grid_gets_new_coefficients(tmp_path):
    """A shape far from the others: the set's period moves up the ladder, every shape is
    transformed on the new grid, the old grid's coefficients are gone from the store, and
    the answers are the exact ones within their bounds."""
    x, f = icosphere(1)
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        ctx = c.app.state.ctx
        ids = [upload_arrays(c, deform(x, 0.1 * (k + 1), seed=k), f)["id"] for k in range(3)]
        _matrix(c, ids)
        far = upload_arrays(c, deform(x, 0.2, seed=7) + np.array([6.0, 0.0, 0.0]), f)["id"]
        grown = _matrix(c, ids + [far])
        assert ctx.spectra.transformed == 3 + 4 and ctx.store.count_spectra() == 4
        grids = {r["grid"] for r in ctx.store._conn().execute("SELECT grid FROM spectra")}
        assert len(grids) == 1
        exact = _matrix(c, ids + [far], {**METRIC, "method": "exact"})
        d, e = np.array(grown["squared_distances"]), np.array(exact["squared_distances"])
        slack = np.array(grown["error_bounds"]) + np.array(grown["error_estimates"]) + np.array(exact["error_bounds"])
        assert np.all(np.abs(d - e) <= slack)


def test_cached_answers_are_the_fresh_ones_to_the_bit(tmp_path):
    """solve_matrix with the service's cache (empty, then full) and without one: the same
    bits; a metric of other terms (another lengthscale) is another key."""
    store = Store(tmp_path)
    shapes = _spheres(4)
    for s in shapes:
        _put(store, s)
    cache = StoredSpectra(store, 2**30)
    bound = bind_matrix(METRIC, [(s.kind, s.dim) for s in shapes])
    fresh = solve_matrix(shapes, None, bound, None)
    filled = solve_matrix(shapes, None, bound, None, cache=cache)
    read = solve_matrix(shapes, None, bound, None, cache=StoredSpectra(store, 2**30))
    for m in (filled, read):
        assert np.array_equal(m.squared_distances, fresh.squared_distances)
        assert np.array_equal(m.error_bounds, fresh.error_bounds)
    other = bind_matrix({**METRIC, "lengthscale": 0.5}, [(s.kind, s.dim) for s in shapes])
    solve_matrix(shapes, None, other, None, cache=cache)
    assert cache.transformed == 8 and store.count_spectra() == 8
    store.close()


def test_a_distance_under_auto_takes_the_spectral_path_once_it_pays(tmp_path):
    """/distances with method auto: exact sums while nothing is kept (the cost model finds
    transforming both shapes dearer), the spectral path once both shapes' coefficients and
    self-terms are kept (the product alone is far cheaper than the cross sums), within the
    stated errors of the exact answer; method exact still gives the exact bits. A gradient
    (a type-2 transform a feature and coordinate) and small shapes stay exact even then."""
    x, f = icosphere(4)
    metric = {"lengthscale": 0.3}
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        a, b = (upload_arrays(c, deform(x, 0.1 * (k + 1), seed=k), f)["id"] for k in range(2))
        body = {"source": a, "target": b, "metric": metric, "gradient": "none"}
        exact = c.post("/distances", json=body).json()
        assert exact["method"] == "exact"
        _matrix(c, [a, b], {**metric, "method": "spectral"})
        transformed = c.app.state.ctx.spectra.transformed
        auto = c.post("/distances", json=body).json()
        assert auto["method"] == "spectral" and "method" not in auto["metric"]  # auto, as asked
        assert c.app.state.ctx.spectra.transformed == transformed
        slack = auto["error_bound"] + auto["error_estimate"] + exact["error_bound"]
        assert abs(auto["squared_distance"] - exact["squared_distance"]) <= slack
        assert c.post("/distances", json={**body, "gradient": "source"}).json()["method"] == "exact"
        again = c.post("/distances", json={**body, "metric": {**metric, "method": "exact"}}).json()
        assert again["squared_distance"] == exact["squared_distance"] and again["method"] == "exact"
        y, g = icosphere(1)
        p, q = (upload_arrays(c, deform(y, 0.1 * (k + 1), seed=k), g)["id"] for k in range(2))
        _matrix(c, [p, q], {**metric, "method": "spectral"})
        c.post("/distances", json={"source": p, "target": q, "metric": metric})
        small = c.post("/distances", json={"source": p, "target": q, "metric": metric}).json()
        assert small["method"] == "exact"


def test_transforming_opens_no_store_connection_per_job(tmp_path):
    """Shapes are read for their transforms in the caller's thread (a store connection is
    its thread's for good, and the transforms' threads are made per call)."""
    from service.compute.matrix import spectral_matrix

    store = Store(tmp_path)
    cache = StoredSpectra(store, 2**30)
    for round_ in range(3):
        sids = [_put(store, s) for s in _spheres(3, seed=10 * round_)]
        outlines = store.outlines(sids, store.load_shape)
        bound = bind_matrix(METRIC, [(o.kind, o.dim) for o in outlines.values()])
        spectral_matrix([outlines[sid] for sid in sids], None, bound, cache=cache)
        assert len(store._all) == 1
    assert cache.transformed == 9
    store.close()


@pytest.mark.parametrize(
    "error, raised",
    [("database or disk is full", False), ("disk I/O error", False), ("no such table: spectra", True)],
)
def test_a_cache_write_on_a_full_disk_is_a_warning_not_an_error(tmp_path, caplog, error, raised):
    """What was computed is answered all the same: a self-term's or a spectrum's row that the
    disk cannot take is logged and dropped; any other failure is raised."""
    import sqlite3

    from service.store.codecs import _keep_cached

    class Failing:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def execute(self, *args):
            raise sqlite3.OperationalError(error)

    if raised:
        with pytest.raises(sqlite3.OperationalError):
            _keep_cached(Failing(), "INSERT", (), "a shape's spectrum")
    else:
        _keep_cached(Failing(), "INSERT", (), "a shape's spectrum")
        assert "a shape's spectrum was computed but not cached" in caplog.text
