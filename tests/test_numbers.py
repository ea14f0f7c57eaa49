"""Numbers you can trust: every answer carries an error bound that contains its error, auto
precision redoes in double what single cannot bound, nothing non-finite leaves the service,
and scales far from 1 get a finite answer or a 422 that names the field."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.compute import engine
from service.domain.errors import OutOfRange
from service.formats.readers import read_shape

import reference as ref
from factories import deform, ellipse, helix, icosphere, shape
from helpers import METRIC_FAMILIES, PROBLEM, upload_arrays, wait

METRICS = METRIC_FAMILIES


def _reference(spec, S, T):
    return ref.squared_distance(dict(spec, precision="double"), S, T)


# ------------------------------------------------------------------ frames per pair


@pytest.mark.parametrize("offset", [1e4, 1e5, 1e6, 1e7])
@pytest.mark.parametrize("precision", ["single", "auto"])
def test_a_far_shape_in_a_matrix_does_not_spoil_the_near_ones(client, offset, precision):
    x, f = icosphere(2)
    A, B = (x, f), (deform(x, 0.3, seed=5), f)
    far = (x + offset, f)
    spec = {"lengthscale": 0.5, "precision": precision}
    ids = [upload_arrays(client, *s)["id"] for s in (A, B, far)]
    want, scale = _reference(spec, A, B)
    before = client.post("/distances", json={"source": ids[0], "target": ids[1], "metric": spec}).json()
    job = client.post("/matrices", json={"shapes": ids, "metric": spec}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    res = client.get(f"/jobs/{job}/result").json()
    d2, bounds = np.array(res["squared_distances"]), np.array(res["error_bounds"])
    assert abs(d2[0, 1] - want) <= bounds[0, 1] and bounds[0, 1] <= 1e-5 * scale
    after = client.post("/distances", json={"source": ids[0], "target": ids[1], "metric": spec}).json()
    assert after["squared_distance"] == before["squared_distance"] == d2[0, 1]
    assert after["error_bound"] == before["error_bound"] == bounds[0, 1]


# ------------------------------------------------------------------ cancellation


@pytest.mark.parametrize("lengthscale", [100.0, 1e4])
def test_unit_spheres_at_a_huge_lengthscale(lengthscale, device):
    x, f = icosphere(2)
    S, T = (x, f), (deform(x, 0.1, seed=2), f)
    want, scale = _reference({"lengthscale": lengthscale}, S, T)
    auto = engine.squared_distance(shape(*S), shape(*T), {"lengthscale": lengthscale}, gradient="none", device=device)
    assert auto.precision_used == "double"  # single could not bound the cancellation
    assert abs(auto.squared_distance - want) <= auto.error_bound <= 1e-5 * scale
    single = engine.squared_distance(
        shape(*S), shape(*T), {"lengthscale": lengthscale, "precision": "single"}, gradient="none", device=device
    )
    assert abs(single.squared_distance - want) <= single.error_bound  # it says how wrong it may be
    assert single.error_bound > 1e-5 * scale


def test_auto_stays_single_where_single_is_good_enough(device):
    x, f = icosphere(3)
    r = engine.squared_distance(shape(x, f), shape(deform(x, 0.2, seed=3), f), {"lengthscale": 0.3}, device=device)
    assert r.precision_used == "single"
    want, scale = _reference({"lengthscale": 0.3}, (x, f), (deform(x, 0.2, seed=3), f))
    assert abs(r.squared_distance - want) <= r.error_bound <= 1e-5 * scale


# ------------------------------------------------------------------ bounds on collections


@pytest.mark.parametrize("metric", METRICS, ids=lambda m: "-".join(m.values()))
@pytest.mark.parametrize("precision", ["single", "double", "auto"])
def test_the_bound_contains_the_error_on_a_collection(collection, metric, precision, device):
    pairs = [(collection.skulls[0], collection.skulls[1]), (collection.hippocampi[0], collection.hippocampi[1])]
    for a, b in pairs:
        S, T = read_shape(a), read_shape(b)
        if metric["metric"] == "normal_cycles" and S.kind == "surface" and S.dim == 2:
            continue
        ls = 20.0 if S.kind == "curve" else 5.0
        spec = dict(metric, lengthscale=ls, precision=precision)
        r = engine.squared_distance(S, T, spec, gradient="none", device=device)
        want, scale = _reference(spec, (S.vertices, S.elements), (T.vertices, T.elements))
        assert abs(r.squared_distance - want) <= r.error_bound, (a.name, b.name)
        if precision != "single":
            assert r.error_bound <= 1e-5 * scale


# ------------------------------------------------------------------ scales


@pytest.mark.parametrize("scale", [1e-200, 1e-80, 1e-30, 1e-9, 1.0, 1e16, 1e40, 1e74, 1e76, 1e150])
def test_coordinates_at_any_scale_answer_a_number_or_a_422(client, scale):
    x, e = ellipse(24)
    body = {"vertices": (scale * x).tolist(), "edges": e.tolist()}
    r = client.post("/shapes", json=body)
    if r.status_code == 422:
        assert r.headers["content-type"] == PROBLEM and r.json()["type"] == "/problems/out-of-range"
        assert scale < 1e-75 or scale > 1e75
        return
    assert r.status_code in (200, 201), r.text
    other = upload_arrays(client, scale * deform(x, 0.2), e)["id"]
    for precision in ("auto", "single", "double"):
        spec = {"lengthscale": 0.4 * scale, "precision": precision}
        d = client.post("/distances", json={"source": r.json()["id"], "target": other, "metric": spec})
        if d.status_code == 422:
            assert d.json()["type"] in ("/problems/out-of-range", "/problems/invalid-metric"), d.text
            continue
        assert d.status_code == 200, d.text
        body = d.json()
        assert math.isfinite(body["squared_distance"]) and math.isfinite(body["error_bound"])
        assert all(math.isfinite(v) for row in body["source_gradient"] for v in row)
        want, total = _reference({"lengthscale": 0.4}, (x, e), (deform(x, 0.2), e))
        # the same shapes at scale 1, times scale^2 (curves: two edge vectors)
        if math.isfinite(want * scale**2) and want * scale**2 > 1e-290:
            assert abs(body["squared_distance"] - want * scale**2) <= body["error_bound"] + 1e-12 * total * scale**2


@pytest.mark.parametrize("ls", [1e-300, 1e-160, 1e-20, 1e-9, 1e9, 1e20, 1e160, 1e300, 10**400, "1e5", True])
def test_lengthscales_at_any_scale_answer_a_number_or_a_422(client, ls):
    a = upload_arrays(client, *ellipse(20))["id"]
    b = upload_arrays(client, deform(ellipse(20)[0], 0.2), ellipse(20)[1])["id"]
    for field in ("lengthscale", "normal_lengthscale"):
        metric = {"lengthscale": 1.0, "metric": "varifold"} if field == "normal_lengthscale" else {}
        metric[field] = ls
        r = client.post("/distances", json={"source": a, "target": b, "metric": metric})
        assert r.status_code in (200, 422), r.text
        if r.status_code == 422:
            problem = r.json()
            assert problem["type"] in ("/problems/invalid-metric", "/problems/out-of-range")
            assert field in problem["detail"] or problem.get("field") == field
            assert len(problem["detail"]) < 300  # a 400-digit number is not echoed whole
        else:
            body = r.json()
            assert math.isfinite(body["squared_distance"]) and math.isfinite(body["error_bound"])
            assert all(math.isfinite(v) for row in body["source_gradient"] for v in row)


def test_a_lengthscale_far_below_the_shape_is_refused_in_single_and_computed_in_auto(device):
    S, T = shape(*ellipse(30)), shape(deform(ellipse(30)[0], 0.2), ellipse(30)[1])
    with pytest.raises(OutOfRange, match="lengthscales across"):
        engine.squared_distance(S, T, {"lengthscale": 1e-18, "precision": "single"}, device=device)
    r = engine.squared_distance(S, T, {"lengthscale": 1e-18}, device=device)
    assert r.precision_used == "double" and math.isfinite(r.squared_distance)
    want, scale = _reference({"lengthscale": 1e-18}, (S.vertices, S.elements), (T.vertices, T.elements))
    assert abs(r.squared_distance - want) <= r.error_bound


def test_matrices_and_npy_hold_no_nan_where_a_pair_cannot_be_computed(client):
    ids = [upload_arrays(client, deform(ellipse(20)[0], 0.2, seed=k), ellipse(20)[1])["id"] for k in range(3)]
    job = client.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 1e-300}})
    assert job.status_code == 422 and job.json()["field"] == "lengthscale"


# ------------------------------------------------------------------ property


SHAPES = {
    "sphere": lambda: icosphere(1),
    "helix": lambda: helix(20),
    "ellipse": lambda: ellipse(20),
}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    kind=st.sampled_from(sorted(SHAPES)),
    log_scale=st.floats(-12, 12),
    offset=st.floats(-1e6, 1e6),
    rel_ls=st.floats(0.05, 50.0),
    metric=st.sampled_from(METRICS[:3] + [{"metric": "normal_cycles", "normalization": "exact"}]),
    precision=st.sampled_from(["auto", "single", "double"]),
    seed=st.integers(0, 100),
)
def test_property_the_answer_is_finite_and_within_its_bound(
    kind, log_scale, offset, rel_ls, metric, precision, seed, device
):
    x, el = SHAPES[kind]()
    if metric["metric"] == "normal_cycles" and el.shape[1] == 3:
        metric = {"metric": "currents"}
    scale = 10.0**log_scale
    X = scale * x + offset * scale
    Y = scale * deform(x, 0.25, seed=seed) + offset * scale
    spec = dict(metric, lengthscale=rel_ls * scale, precision=precision)
    try:
        r = engine.squared_distance(shape(X, el), shape(Y, el), spec, gradient="source", device=device)
    except OutOfRange:
        assert precision == "single"  # only single may lack the range; auto falls back
        return
    want, total = _reference(spec, (X, el), (Y, el))
    assert math.isfinite(r.squared_distance) and math.isfinite(r.error_bound)
    assert np.all(np.isfinite(r.source_gradient))
    assert abs(r.squared_distance - want) <= r.error_bound + 1e-9 * total  # the reference rounds too
    assert r.squared_distance >= -r.error_bound
