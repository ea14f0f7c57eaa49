"""A metric's tolerance: truncated sums whose stated bound holds, everywhere a metric goes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from service.compute import engine

import reference as ref
from factories import deform, ellipse, helix, icosphere, shape
from helpers import METRIC_FAMILIES, assert_problem, upload_arrays, wait

METRICS = METRIC_FAMILIES


def _spheres(sub=3):
    x, f = icosphere(sub)
    return (x, f), (deform(x, 0.1, seed=8), f)


@pytest.mark.parametrize("metric", METRICS, ids=lambda m: "-".join(m.values()))
@pytest.mark.parametrize("precision", ["single", "double"])
def test_the_stated_bound_holds_and_the_truncation_stays_within_the_tolerance(metric, precision):
    S, T = _spheres()
    for tolerance in (1e-6, 1e-3, 0.1):
        spec = {**metric, "lengthscale": 0.08, "precision": precision, "tolerance": tolerance}
        want, scale = ref.squared_distance(dict(spec, precision="double", tolerance=0), S, T)
        exact = engine.squared_distance(shape(*S), shape(*T), {**spec, "tolerance": 0}, gradient="none")
        cut = engine.squared_distance(shape(*S), shape(*T), spec, gradient="none")
        assert np.isfinite(cut.squared_distance)
        assert abs(cut.squared_distance - want) <= cut.error_bound
        assert cut.error_bound <= exact.error_bound * 1.001 + tolerance * scale  # rounding + what was skipped


def test_curves_too():
    x, e = helix(300, turns=3)
    y = deform(x, 0.05, seed=2)
    for metric in ({"metric": "currents"}, {"metric": "normal_cycles"}):
        spec = {**metric, "lengthscale": 0.05, "precision": "double", "tolerance": 1e-6}
        want, scale = ref.squared_distance(dict(spec, tolerance=0), (x, e), (y, e))
        cut = engine.squared_distance(shape(x, e), shape(y, e), spec, gradient="none")
        assert abs(cut.squared_distance - want) <= cut.error_bound <= 1e-6 * scale + 1e-9 * scale


def test_gradients_are_truncated_with_the_sums():
    S, T = _spheres(4)
    spec = {"lengthscale": 0.05, "precision": "double"}
    exact = engine.squared_distance(shape(*S), shape(*T), spec, gradient="both")
    cut = engine.squared_distance(shape(*S), shape(*T), {**spec, "tolerance": 1e-6}, gradient="both")
    for g, e in ((cut.source_gradient, exact.source_gradient), (cut.target_gradient, exact.target_gradient)):
        assert np.abs(g - e).max() <= 1e-4 * np.abs(e).max()


def test_tolerance_zero_is_todays_answer_bit_for_bit(client):
    S, T = _spheres()
    a, b = upload_arrays(client, *S)["id"], upload_arrays(client, *T)["id"]
    body = {"source": a, "target": b, "gradient": "source"}
    plain = client.post("/distances", json={**body, "metric": {"lengthscale": 0.2}}).json()
    zero = client.post("/distances", json={**body, "metric": {"lengthscale": 0.2, "tolerance": 0}}).json()
    assert zero["squared_distance"] == plain["squared_distance"] and zero["error_bound"] == plain["error_bound"]
    assert zero["source_gradient"] == plain["source_gradient"]
    assert "tolerance" not in zero["metric"]  # the normalised metric (and every cache key) is unchanged


def test_distances_and_matrices_agree_under_a_tolerance(client):
    shapes = [_spheres()[0], _spheres()[1], (deform(icosphere(3)[0], 0.2, seed=3), icosphere(3)[1])]
    ids = [upload_arrays(client, *s)["id"] for s in shapes]
    metric = {"lengthscale": 0.1, "tolerance": 1e-5}
    job = client.post("/matrices", json={"shapes": ids, "metric": metric}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    res = client.get(f"/jobs/{job}/result").json()
    d2, bounds = np.array(res["squared_distances"]), np.array(res["error_bounds"])
    one = client.post("/distances", json={"source": ids[0], "target": ids[2], "metric": metric}).json()
    # not the same bits: the matrix sums a self-term without its gradient over half its block
    # pairs (it is symmetric), /distances with it over all of them; both within their bounds
    assert abs(one["squared_distance"] - d2[0, 2]) <= one["error_bound"] + bounds[0, 2]
    plain = client.post(
        "/distances", json={"source": ids[1], "target": ids[2], "metric": metric, "gradient": "none"}
    ).json()
    assert plain["squared_distance"] == d2[1, 2] and plain["error_bound"] == bounds[1, 2]
    assert one["metric"]["tolerance"] == 1e-5
    want, _ = ref.squared_distance({"lengthscale": 0.1, "precision": "double"}, shapes[0], shapes[2])
    assert abs(d2[0, 2] - want) <= bounds[0, 2]


@pytest.mark.parametrize(
    "metric,detail",
    [
        (
            {"lengthscale": 0.2, "kernel": "cauchy", "tolerance": 1e-6},
            "a tolerance needs the gaussian kernel: the cauchy kernel's tails fall as 1 / r^2, so no pair is "
            "negligible with a bound",
        ),
        ({"lengthscale": 0.2, "tolerance": -1e-6}, "tolerance must be a number from 0 to 0.1; got -1e-06"),
        ({"lengthscale": 0.2, "tolerance": 0.5}, "tolerance must be a number from 0 to 0.1; got 0.5"),
        ({"lengthscale": 0.2, "tolerance": "1e-6"}, "tolerance must be a number from 0 to 0.1; got '1e-6'"),
    ],
)
def test_bad_tolerances_are_refused(client, metric, detail):
    S, T = _spheres(2)
    a, b = upload_arrays(client, *S)["id"], upload_arrays(client, *T)["id"]
    r = client.post("/distances", json={"source": a, "target": b, "metric": metric})
    assert assert_problem(r, 422)["detail"] == detail


def test_the_cli_takes_a_tolerance(tmp_path):
    S, T = _spheres()
    paths = []
    for k, (x, f) in enumerate((S, T)):
        p = tmp_path / f"s{k}.json"
        p.write_text(json.dumps({"vertices": x.tolist(), "faces": f.tolist()}))
        paths.append(str(p))
    command = [
        sys.executable,
        "-m",
        "service",
        "distance",
        *paths,
        "--lengthscale",
        "0.08",
        "--tolerance",
        "1e-6",
        "--gradient",
        "none",
    ]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    got = json.loads(out.stdout)
    assert got["metric"]["tolerance"] == 1e-6
    want, _ = ref.squared_distance({"lengthscale": 0.08, "precision": "double"}, S, T)
    assert abs(got["squared_distance"] - want) <= got["error_bound"]


def _rows(g):
    return np.sqrt((np.asarray(g) ** 2).sum(axis=1))


def _helices():
    x, e = helix(4000, turns=4, pitch=1.0)
    return (x, e), (deform(x, 0.05, seed=2), e)


SHAPES = {
    "sphere": lambda: _spheres(4),
    "helix": lambda: _helices(),
    "ellipse": lambda: (ellipse(2000, 2.0, 1.0), ellipse(2000, 1.8, 1.1)),
}


@pytest.mark.parametrize("metric", METRICS, ids=lambda m: "-".join(m.values()))
@pytest.mark.parametrize("precision", ["single", "double"])
@pytest.mark.parametrize("which", list(SHAPES))
def test_gradient_bounds_hold_and_stay_within_the_tolerance(metric, precision, which):
    """Every row of a truncated gradient is within its stated bound of the exact one (float
    rounding apart: single precision's own, measured on the exact sum), and the bound within
    tolerance x the largest row."""
    S, T = SHAPES[which]()
    spec = {**metric, "lengthscale": 0.05, "precision": precision}
    exact = engine.squared_distance(shape(*S), shape(*T), dict(spec, precision="double"), gradient="both")
    rounding = [0.0, 0.0]
    if precision == "single":
        plain = engine.squared_distance(shape(*S), shape(*T), spec, gradient="both")
        rounding = [
            _rows(plain.source_gradient - exact.source_gradient).max(),
            _rows(plain.target_gradient - exact.target_gradient).max(),
        ]
    skipped_something = False
    for tolerance in (1e-6, 1e-3, 0.1):
        cut = engine.squared_distance(shape(*S), shape(*T), {**spec, "tolerance": tolerance}, gradient="both")
        for side, (g, e) in enumerate(
            ((cut.source_gradient, exact.source_gradient), (cut.target_gradient, exact.target_gradient))
        ):
            bound = cut.gradient_error_bounds[side]
            assert np.isfinite(bound) and 0 <= bound <= tolerance * _rows(g).max()
            assert _rows(g - e).max() <= bound + 4 * rounding[side] + 1e-12 * _rows(e).max()
            skipped_something |= bound > 0
    assert skipped_something


def test_a_gradient_whose_bound_misses_the_tolerance_is_summed_again_tighter():
    """A target much like the source: d^2's gradient is small against each sum's, so the
    first budgets' gradient bound is over tolerance x its largest row; the answer still
    keeps its promise."""
    (x, f), _ = _spheres(4)
    y = deform(x, 0.002, seed=3)
    spec = {"lengthscale": 0.1, "precision": "double"}
    exact = engine.squared_distance(shape(x, f), shape(y, f), spec, gradient="source")
    cut = engine.squared_distance(shape(x, f), shape(y, f), {**spec, "tolerance": 1e-3}, gradient="source")
    bound = cut.gradient_error_bounds[0]
    assert bound <= 1e-3 * _rows(cut.source_gradient).max()
    error = _rows(cut.source_gradient - exact.source_gradient).max()
    assert error <= bound + 1e-12 * _rows(exact.source_gradient).max()


def test_the_answer_states_the_gradient_bounds(client):
    S, T = _spheres(4)
    a, b = upload_arrays(client, *S)["id"], upload_arrays(client, *T)["id"]
    metric = {"lengthscale": 0.05, "precision": "double"}
    body = {"source": a, "target": b, "gradient": "both"}
    for tolerance in (0, 0.1):
        first = client.post("/distances", json={**body, "metric": {**metric, "tolerance": tolerance}}).json()
        again = client.post("/distances", json={**body, "metric": {**metric, "tolerance": tolerance}}).json()
        for side in ("source", "target"):
            bound = first[f"{side}_gradient_error_bound"]
            assert bound == again[f"{side}_gradient_error_bound"]  # the cached self-term keeps its bound
            assert (bound == 0) if tolerance == 0 else (0 < bound <= tolerance * _rows(first[f"{side}_gradient"]).max())
    none = client.post("/distances", json={**body, "gradient": "none", "metric": {**metric, "tolerance": 0.1}}).json()
    assert none["source_gradient_error_bound"] is None and none["target_gradient_error_bound"] is None


def test_self_terms_cached_before_gradient_bounds_are_dropped_on_opening(tmp_path):
    """A store written before self-terms carried their gradient's bound: its cached
    gradients (possibly truncated, bound unknown) must not come back with a bound of 0."""
    import sqlite3

    from service.domain.metrics import SelfTerm
    from service.store.database import Store

    Store(tmp_path)._conn().close()
    conn = sqlite3.connect(tmp_path / "currents.sqlite3")
    conn.executescript(
        "DROP TABLE self_terms;"
        "CREATE TABLE self_terms (shape_id TEXT NOT NULL, metric TEXT NOT NULL, energy REAL NOT NULL,"
        " bound REAL NOT NULL, gradient BLOB, PRIMARY KEY (shape_id, metric));"
        "INSERT INTO self_terms VALUES ('s', 'k', 1.0, 0.0, NULL);"
        "PRAGMA user_version = 0;"  # as every store written before versions were kept
    )
    conn.commit()
    conn.close()
    store = Store(tmp_path)
    assert store.count_self_terms() == 0
    assert "gradient_bound" in {r[1] for r in store._conn().execute("PRAGMA table_info(self_terms)")}
    store.put_self_term("s", "k", SelfTerm(1.0, None, 0.0))  # not a stored shape: nothing kept, no error
    assert store.count_self_terms() == 0


def _refined(path, times=2):
    """A real surface with each triangle split in four ``times`` times (the same geometry,
    16x the faces: enough for far cells at a lengthscale of a few faces)."""
    import trimesh

    from service.formats.readers import read_shape

    s = read_shape(path)
    x, f = s.vertices, s.elements
    for _ in range(times):
        x, f = trimesh.remesh.subdivide(x, f)
    return shape(x, f)


@pytest.mark.parametrize("metric", METRICS, ids=lambda m: "-".join(m.values()))
def test_hippocampi_under_a_tolerance(collection, metric):
    """Two real hippocampi (refined): values and gradient rows within their stated bounds of
    the exact ones, the bounds within the tolerance, in both precisions."""
    a, b = (_refined(p) for p in collection.hippocampi[:2])
    spec = {**metric, "lengthscale": 0.5}
    exact = engine.squared_distance(a, b, dict(spec, precision="double"), gradient="both")
    scale = sum(exact.self_energies)
    skipped = 0.0
    for precision in ("single", "double"):
        plain = engine.squared_distance(a, b, dict(spec, precision=precision), gradient="both")
        rounding = [
            _rows(plain.source_gradient - exact.source_gradient).max(),
            _rows(plain.target_gradient - exact.target_gradient).max(),
        ]
        for tolerance in (1e-6, 1e-3):
            cut = engine.squared_distance(
                a, b, {**spec, "precision": precision, "tolerance": tolerance}, gradient="both"
            )
            assert abs(cut.squared_distance - exact.squared_distance) <= cut.error_bound + exact.error_bound
            assert cut.error_bound <= plain.error_bound * 1.001 + tolerance * scale
            for side, (g, e) in enumerate(
                ((cut.source_gradient, exact.source_gradient), (cut.target_gradient, exact.target_gradient))
            ):
                bound = cut.gradient_error_bounds[side]
                assert 0 <= bound <= tolerance * _rows(g).max()
                assert _rows(g - e).max() <= bound + 4 * rounding[side] + 1e-12 * _rows(e).max()
                skipped += bound
    assert skipped > 0


def _clusters(n, spacing, radius, seed):
    """n small spheres (80 faces each) of ``radius`` on a line ``spacing`` apart, jittered:
    one shape whose elements lie in clusters far from each other."""
    x, f = icosphere(1)
    rng = np.random.default_rng(seed)
    xs, fs = [], []
    for k in range(n):
        xs.append(radius * deform(x, 0.05, seed=seed + k) + [spacing * k, 0.0, 0.0] + 0.1 * radius * rng.normal(size=3))
        fs.append(f + k * len(x))
    return np.concatenate(xs), np.concatenate(fs)


@pytest.mark.parametrize("precision", ["single", "double"])
def test_every_cell_far_from_the_others_and_all_in_one_cell(precision):
    """Clusters of elements far apart (each of a cell's size: everything but a block's own
    cluster is skipped), and two one-cell shapes far apart (their cross term skipped whole):
    values and gradients within their bounds, bounds within the tolerance."""
    # gaps of ~8 lengthscales: far enough to skip, near enough to leave a bound to state
    far = (_clusters(16, 0.06, 0.01, seed=1), _clusters(16, 0.06, 0.01, seed=40))
    x, f = icosphere(1)
    lone = ((0.01 * x, f), (0.01 * deform(x, 0.1, seed=2) + [0.06, 0, 0], f))  # 80 faces each: one cell
    for S, T in (far, lone):
        spec = {"lengthscale": 0.005, "precision": precision}
        exact = engine.squared_distance(shape(*S), shape(*T), dict(spec, precision="double"), gradient="both")
        plain = engine.squared_distance(shape(*S), shape(*T), spec, gradient="both")
        cut = engine.squared_distance(shape(*S), shape(*T), {**spec, "tolerance": 1e-3}, gradient="both")
        assert abs(cut.squared_distance - exact.squared_distance) <= cut.error_bound + exact.error_bound
        assert cut.error_bound <= plain.error_bound * 1.001 + 1e-3 * sum(exact.self_energies)
        sides = (
            (cut.source_gradient, exact.source_gradient, plain.source_gradient),
            (cut.target_gradient, exact.target_gradient, plain.target_gradient),
        )
        for side, (g, e, p) in enumerate(sides):
            bound = cut.gradient_error_bounds[side]
            assert 0 < bound <= 1e-3 * _rows(g).max()  # something was skipped, and bounded
            assert _rows(g - e).max() <= bound + 4 * _rows(p - e).max() + 1e-12 * _rows(e).max()
