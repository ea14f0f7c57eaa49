"""Registration: the LDDMM model against independent references, the exact gradient of J
against finite differences, and the job through the real app and the CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from service.compute import engine, lddmm
from service.compute.registration import Deformation, Objective, register
from service.domain.deformation import regular_grid
from service.domain.metrics import MetricSpec
from service.formats.readers import read_shape

from factories import deform, ellipse, icosphere, shape
from helpers import assert_problem, endless_registration, upload_arrays, wait


def _hamiltonian(q, p, lv):
    """1/2 sum_ij exp(-|q_i - q_j|^2 / (2 lv^2)) p_i . p_j, pair by pair."""
    total = 0.0
    for i in range(len(q)):
        for j in range(len(q)):
            total += math.exp(-float(np.sum((q[i] - q[j]) ** 2)) / (2 * lv * lv)) * float(p[i] @ p[j])
    return 0.5 * total


def _reference_shoot(q, p, x, lv, time_points):
    """The midpoint rule written out point by point, the rates from Hamilton's equations."""
    c = 1.0 / lv**2

    def rates(q, p, x):
        dq, dp, dx = np.zeros_like(q), np.zeros_like(p), np.zeros_like(x)
        for i in range(len(q)):
            for j in range(len(q)):
                k = math.exp(-0.5 * c * float(np.sum((q[i] - q[j]) ** 2)))
                dq[i] += k * p[j]
                dp[i] += c * k * float(p[i] @ p[j]) * (q[i] - q[j])
        for m in range(len(x)):
            for j in range(len(q)):
                dx[m] += math.exp(-0.5 * c * float(np.sum((x[m] - q[j]) ** 2))) * p[j]
        return dq, dp, dx

    h = 1.0 / (time_points - 1)
    for _ in range(time_points - 1):
        a = rates(q, p, x)
        mid = [s + 0.5 * h * r for s, r in zip((q, p, x), a)]
        b = rates(*mid)
        q, p, x = (s + h * r for s, r in zip((q, p, x), b))
    return q, p, x


def _state(n=5, d=2, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), 0.5 * rng.normal(size=(n, d))


def test_the_rates_are_hamiltons_equations():
    q, p = _state(6, 3)
    lv, eps = 0.8, 1e-6
    dq, dp = lddmm.hamiltonian_rates(q, p, 1 / lv**2)
    for i in np.ndindex(q.shape):
        e = np.zeros_like(q)
        e[i] = eps
        dH_dp = (_hamiltonian(q, p + e, lv) - _hamiltonian(q, p - e, lv)) / (2 * eps)
        dH_dq = (_hamiltonian(q + e, p, lv) - _hamiltonian(q - e, p, lv)) / (2 * eps)
        assert dq[i] == pytest.approx(dH_dp, abs=1e-7)
        assert dp[i] == pytest.approx(-dH_dq, abs=1e-7)
    assert lddmm.regularity(q, p, 1 / lv**2) == pytest.approx(2 * _hamiltonian(q, p, lv), rel=1e-13)


def test_shooting_is_the_midpoint_rule_written_out():
    q, p = _state(5, 2, seed=1)
    x = np.random.default_rng(2).normal(size=(7, 2))
    traj = lddmm.shoot(q, p, x, 0.9, 6)
    rq, rp, rx = _reference_shoot(q, p, x, 0.9, 6)
    np.testing.assert_allclose(traj.q[-1], rq, atol=1e-12)
    np.testing.assert_allclose(traj.p[-1], rp, atol=1e-12)
    np.testing.assert_allclose(traj.final, rx, atol=1e-12)


def test_shooting_conserves_the_hamiltonian_to_second_order():
    q, p = _state(8, 3, seed=3)
    lv = 0.7
    h0 = _hamiltonian(q, p, lv)
    drift = []
    for t in (21, 41, 81, 161):
        traj = lddmm.shoot(q, p, q[:1], lv, t)
        drift.append(abs(_hamiltonian(traj.q[-1], traj.p[-1], lv) - h0) / h0)
    ratios = [a / b for a, b in zip(drift, drift[1:])]
    assert drift[-1] < 1e-4
    for r in ratios:  # halving the step divides the drift by about 2^2
        assert 3.2 < r < 4.5, (drift, ratios)
    assert 3.7 < ratios[-1] < 4.3


def test_the_reverse_pass_is_the_derivative_of_the_shooting():
    q, p = _state(6, 3, seed=4)
    x = np.random.default_rng(5).normal(size=(9, 3))
    w = np.random.default_rng(6).normal(size=(9, 3))
    lv, eps = 0.9, 1e-6
    gq, gp = lddmm.pullback(lddmm.shoot(q, p, x, lv, 7), w, lv)
    f = lambda q, p: float(np.sum(lddmm.shoot(q, p, x, lv, 7).final * w))  # noqa: E731
    for i in np.ndindex(q.shape):
        e = np.zeros_like(q)
        e[i] = eps
        assert gq[i] == pytest.approx((f(q + e, p) - f(q - e, p)) / (2 * eps), abs=1e-7)
        assert gp[i] == pytest.approx((f(q, p + e) - f(q, p - e)) / (2 * eps), abs=1e-7)


def _curves():
    x, e = ellipse(24)
    return shape(x, e), shape(deform(x, 0.15, seed=1) + [0.1, 0.05], e)


def _surfaces():
    x, f = icosphere(1)
    return shape(x, f), shape(deform(x, 0.15, seed=2), f)


@pytest.mark.parametrize("shapes", [_curves, _surfaces], ids=["curves", "surfaces"])
@pytest.mark.parametrize(
    "metric",
    [
        {"metric": "currents"},
        {"metric": "varifold", "orientation": "unoriented"},
        {"metric": "varifold", "orientation": "oriented"},
        {"metric": "normal_cycles"},
    ],
    ids=["currents", "varifold", "oriented-varifold", "normal-cycles"],
)
def test_the_gradient_of_J_matches_finite_differences(shapes, metric, device):
    S, T = shapes()
    spec = MetricSpec.parse({**metric, "lengthscale": 0.5, "precision": "double"})
    obj = Objective(S, T, spec, Deformation.parse({"lengthscale": 0.6, "spacing": 0.7}), 0.1, device)
    q0 = obj.q0 + 0.05 * np.random.default_rng(0).normal(size=obj.q0.shape)
    p0 = 0.3 * np.random.default_rng(1).normal(size=q0.shape)
    J, D, R, gq, gp, _ = obj.value_and_grad(q0, p0)
    assert J == pytest.approx(D / 0.01 + R, rel=1e-14)
    rng = np.random.default_rng(2)
    eps = 1e-5
    for grad, which in ((gp, "p"), (gq, "q")):  # directional derivatives along random directions
        for _ in range(3):
            v = rng.normal(size=q0.shape)
            up = (
                obj.value_and_grad(q0 + eps * v, p0, False)
                if which == "q"
                else obj.value_and_grad(q0, p0 + eps * v, False)
            )
            dn = (
                obj.value_and_grad(q0 - eps * v, p0, False)
                if which == "q"
                else obj.value_and_grad(q0, p0 - eps * v, False)
            )
            fd = (up[0] - dn[0]) / (2 * eps)
            assert float(np.sum(grad * v)) == pytest.approx(fd, rel=2e-6, abs=1e-6 * np.abs(grad).sum()), which


def test_a_shape_registered_onto_itself_stays_put(device):
    S, _ = _surfaces()
    r = register(
        S,
        S,
        {"lengthscale": 0.5, "precision": "double"},
        {"lengthscale": 0.6},
        noise_std=0.1,
        max_iterations=20,
        device=device,
    )
    assert r.data_term == pytest.approx(0.0, abs=1e-12)
    assert np.abs(r.momenta).max() < 1e-6
    np.testing.assert_allclose(r.deformed_vertices, S.vertices, atol=1e-6)


def test_a_translated_copy_is_recovered(device):
    x, e = ellipse(40)
    S, T = shape(x, e), shape(x + [0.25, -0.15], e)
    r = register(
        S,
        T,
        {"lengthscale": 0.3, "precision": "double"},
        {"lengthscale": 3.0},
        noise_std=0.001,
        max_iterations=300,
        device=device,
    )
    assert r.data_term < 1e-3 * r.history[0]["data_term"]
    # the vertices land where their translated copies are (the kernels never saw which is which)
    assert np.abs(r.deformed_vertices - T.vertices).max() < 0.01  # of a translation by 0.29


def test_the_reported_numbers_are_what_the_returned_geometry_gives(device):
    S, T = _curves()
    metric = {"lengthscale": 0.4, "precision": "double"}
    r = register(S, T, metric, {"lengthscale": 0.6, "time_points": 6}, noise_std=0.05, max_iterations=15, device=device)
    assert r.iterations == len(r.history) - 1 and r.J < r.history[0]["J"]
    _, _, x = _reference_shoot(r.control_points, r.momenta, S.vertices, 0.6, 6)
    np.testing.assert_allclose(r.deformed_vertices, x, atol=1e-10)
    D = engine.squared_distance(shape(r.deformed_vertices, S.elements), T, metric, gradient="none").squared_distance
    assert r.data_term == pytest.approx(D, rel=1e-10)
    R = 2 * _hamiltonian(r.control_points, r.momenta, 0.6)
    assert r.regularity == pytest.approx(R, rel=1e-10)
    assert r.J == pytest.approx(D / 0.05**2 + R, rel=1e-10)
    last = r.history[-1]
    assert (last["J"], last["data_term"], last["regularity"]) == (r.J, r.data_term, r.regularity)


@pytest.mark.parametrize("variables", ["whitened", "smoothed"])
def test_the_optimiser_in_other_variables_reports_what_its_momenta_give(device, variables):
    """deformation.momenta_variables changes what L-BFGS-B steps in (p0 = K^a z), not what
    it answers: the returned momenta and control points give the reported J, and J falls;
    the first evaluation is the same as on the momenta (p0 = 0 in every variable)."""
    S, T = _curves()
    metric = {"lengthscale": 0.4, "precision": "double"}
    deformation = {"lengthscale": 0.6, "time_points": 6, "momenta_variables": variables}
    r = register(S, T, metric, deformation, noise_std=0.05, max_iterations=15, device=device)
    plain = register(S, T, metric, {"lengthscale": 0.6, "time_points": 6}, 0.05, 15, device=device)
    assert r.history[0] == {**plain.history[0], "elapsed_s": r.history[0]["elapsed_s"]}
    assert r.J < 0.5 * r.history[0]["J"] and r.history[1]["J"] != plain.history[1]["J"]
    obj = Objective(S, T, metric, Deformation.parse(deformation), 0.05, device)
    J, D, R, *_ = obj.value_and_grad(r.control_points, r.momenta)
    assert (J, D, R) == (r.J, r.data_term, r.regularity)


def test_frozen_control_points_stay_where_they_were_given(device):
    S, T = _curves()
    given = [[-1.0, 0.0], [0.0, 0.5], [1.0, 0.0], [0.0, -0.5]]
    deformation = {"lengthscale": 0.6, "control_points": given, "freeze_control_points": True}
    r = register(S, T, {"lengthscale": 0.4}, deformation, max_iterations=5, device=device)
    assert r.control_points.tolist() == given and r.momenta.shape == (4, 2)


DEFORMATION_40 = {"lengthscale": 0.3, "time_points": 40}


def test_under_auto_a_data_term_is_single_only_within_1e_5_of_itself(device, monkeypatch):
    """Precision auto on a registration's data term: single precision only while its bound is
    within 1e-5 of d^2 itself (metrics.needs_double), as the shapes come to match and d^2
    shrinks far below <S,S> + <T,T>; held to the self-terms alone, this registration's line
    searches stalled on the rounding after 84 iterations, at J 0.71."""
    from service.domain.metrics import AUTO_TOLERANCE

    seen = []
    real = engine.source_distances

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        seen.extend((r.precision_used, r.error_bound, r.squared_distance) for r in out)
        return out

    monkeypatch.setattr(engine, "source_distances", spy)
    x, e = ellipse(300)
    S, T = shape(x, e), shape(deform(x, 0.3, seed=3), e)
    res = register(S, T, {"lengthscale": 0.2}, DEFORMATION_40, 0.02, 150, 0.0, device)
    assert res.iterations == 150 and len(seen) == res.evaluations - 1  # the first J: no gradient
    assert all(bound <= AUTO_TOLERANCE * d2 for p, bound, d2 in seen if p == "single")
    assert "double" in {p for p, _, _ in seen}
    double = register(S, T, {"lengthscale": 0.2, "precision": "double"}, DEFORMATION_40, 0.02, 150, 0.0, device)
    assert res.J <= 1.01 * double.J


def test_an_optimisers_rule_for_double_precision():
    """metrics.needs_double: /distances' rule is the bound against 1e-5 (<S,S> + <T,T>) (plus
    a tolerance's share); an optimiser's data term (d2 given) is also held to 1e-5 of d^2
    for its rounding, a tolerance's skipped part still counted against the self-terms."""
    from service.domain.metrics import needs_double

    ss, tt = 3.0, 1.0  # <S,S> + <T,T> = 4
    assert not needs_double(ss, tt, 3.9e-5) and needs_double(ss, tt, 4.1e-5)
    assert not needs_double(ss, tt, 3.9e-5, d2=10.0)  # d^2 above the self-terms: theirs rules
    assert needs_double(ss, tt, 2e-6, d2=0.1) and not needs_double(ss, tt, 0.9e-6, d2=0.1)
    assert needs_double(ss, tt, 1e-9, d2=0.0)  # shapes that match: double
    # a tolerance of 1e-3: 4e-3 may be skipped, and the rounding 1e-5 d^2 beside it
    assert not needs_double(ss, tt, 4.0e-3, 1e-3)
    assert not needs_double(ss, tt, 4.0e-3 + 0.9e-6, 1e-3, d2=0.1)
    assert needs_double(ss, tt, 4.0e-3 + 1.1e-6, 1e-3, d2=0.1)


def test_the_grid_is_centred_in_the_bounding_box():
    q = regular_grid(np.array([[0.0, 0.0], [10.0, 3.0]]), 4.0)
    assert sorted(set(q[:, 0].tolist())) == [1.0, 5.0, 9.0] and sorted(set(q[:, 1].tolist())) == [1.5]


# ------------------------------------------------------------------ the job, over HTTP


def _skull_ids(client, collection):
    a, b = collection.skulls[0], collection.skulls[1]
    ids = []
    for f in (a, b):
        r = client.post("/shapes", files={"file": (f.name, f.read_bytes())})
        assert r.status_code in (200, 201), r.text
        ids.append(r.json()["id"])
    return ids, read_shape(a)


def test_a_registration_job_reports_its_iterations_and_stores_the_result(client, collection):
    (src, tgt), source = _skull_ids(client, collection)
    size = float(np.ptp(source.vertices, axis=0).max())
    body = {
        "source": src,
        "target": tgt,
        "metric": {"lengthscale": 0.2 * size, "precision": "double"},
        "deformation": {"lengthscale": 0.3 * size},
        "noise_std": 0.05 * size,
        "max_iterations": 25,
        "store_result": True,
    }
    r = client.post("/registrations", json=body)
    assert r.status_code == 202 and r.headers["location"] == f"/jobs/{r.json()['job_id']}"
    job = wait(client, r.json()["job_id"])
    assert job["status"] == "succeeded" and job["kind"] == "registration", job
    res = client.get(f"/jobs/{job['job_id']}/result").json()
    progress = job["progress"]
    assert progress == {"iteration": res["iterations"], "max_iterations": 25, "fraction": 1.0}
    assert job["registration"]["iteration"] == res["iterations"]
    assert res["J"] == job["registration"]["J"] and len(res["history"]) == res["iterations"] + 1
    assert res["J"] < res["history"][0]["J"] and res["data_term"] < res["history"][0]["data_term"]
    assert res["deformation"]["spacing"] == pytest.approx(math.sqrt(2) * 0.3 * size)
    assert np.shape(res["deformed_vertices"]) == (source.n_vertices, source.input_dim)
    geo = client.get(f"/shapes/{res['shape_id']}/geometry").json()
    np.testing.assert_allclose(geo["vertices"], res["deformed_vertices"], rtol=1e-12)
    assert client.get(f"/shapes/{res['shape_id']}").json()["name"] == f"{collection.skulls[0].stem}-registered"
    assert client.get(f"/shapes/{res['shape_id']}/geometry", params={"format": "vtk"}).status_code == 200
    # its overlay picture: the deformed source (blue) drawn, nearer the target than the source
    png = client.get(f"/jobs/{job['job_id']}/overlay.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert _blue_share(png.content) > 0.001
    # the answer is the one the Python API gives for the same request
    again = register(
        source, read_shape(collection.skulls[1]), body["metric"], body["deformation"], body["noise_std"], 25
    )
    assert again.J == pytest.approx(res["J"], rel=1e-9)


def _blue_share(png: bytes) -> float:
    """The share of a picture's pixels in matplotlib's tab:blue (the deformed source)."""
    import io

    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return float((np.abs(rgb - [31, 119, 180]).sum(axis=2) < 60).mean())


def test_an_overlay_is_of_succeeded_registrations(client):
    x, e = ellipse(30)
    a = upload_arrays(client, x, e)["id"]
    job = client.post("/matrices", json={"shapes": [a, a], "metric": {"lengthscale": 0.5}}).json()
    wait(client, job["job_id"])
    r = client.get(f"/jobs/{job['job_id']}/overlay.png")
    assert r.status_code == 409 and "succeeded registration" in r.json()["detail"]


def test_a_registration_can_be_cancelled(client):
    x, e = ellipse(200)
    a = upload_arrays(client, x, e)["id"]
    b = upload_arrays(client, deform(x, 0.2, seed=3), e)["id"]
    body = endless_registration(a, b)
    job = client.post("/registrations", json=body).json()["job_id"]
    wait(client, job, statuses=("running",))
    while (client.get(f"/jobs/{job}").json()["registration"] or {}).get("iteration", 0) < 2:
        pass
    assert client.delete(f"/jobs/{job}").json()["status"] == "cancelled"
    done = wait(client, job, statuses=("cancelled",))
    seen = done["registration"]["iteration"]
    import time

    time.sleep(0.5)
    assert client.get(f"/jobs/{job}").json()["registration"]["iteration"] <= seen + 1
    assert_problem(client.get(f"/jobs/{job}/result"), 409)


@pytest.mark.parametrize(
    "change,status,detail",
    [
        ({"source": "0" * 32}, 404, None),
        ({"deformation": {"lengthscale": 0}}, 422, None),
        ({"deformation": {"lengthscale": 1.0, "spacing": 1e-4}}, 422, "control points: at most"),
        ({"deformation": {"lengthscale": 1.0, "control_points": [[0, 0, 0, 0]]}}, 422, "deformation.control_points"),
        ({"deformation": {"lengthscale": 1.0, "unknown": 1}}, 422, None),
        ({"deformation": {"lengthscale": 1.0, "momenta_variables": "velocities"}}, 422, "momenta_variables"),
        ({"noise_std": -1}, 422, None),
        ({"metric": {"lengthscale": 0.3, "kernel": "cauchy", "tolerance": 1e-6}}, 422, None),
    ],
)
def test_a_bad_registration_request_is_refused_and_nothing_runs(client, change, status, detail):
    x, e = ellipse(30)
    a = upload_arrays(client, x, e)["id"]
    b = upload_arrays(client, deform(x, 0.2), e)["id"]
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.3}, "deformation": {"lengthscale": 1.0}, **change}
    r = client.post("/registrations", json=body)
    problem = assert_problem(r, status)
    if detail:
        assert detail in problem["detail"], problem["detail"]
    assert client.get("/jobs").json()["jobs"] == []


def test_a_surface_is_not_registered_onto_a_curve(client):
    x, f = icosphere(1)
    y, e = ellipse(20)
    a, b = upload_arrays(client, x, f)["id"], upload_arrays(client, y, e)["id"]
    r = client.post(
        "/registrations",
        json={"source": a, "target": b, "metric": {"lengthscale": 0.3}, "deformation": {"lengthscale": 1.0}},
    )
    assert_problem(r, 422)


# ------------------------------------------------------------------ the command


@pytest.mark.slow
def test_the_register_command_writes_the_deformed_shape(tmp_path, collection):
    a, b = collection.skulls[0], collection.skulls[1]
    size = float(np.ptp(read_shape(a).vertices, axis=0).max())
    out, full = tmp_path / "deformed.vtk", tmp_path / "result.json"
    args = [
        "register",
        a,
        b,
        "--lengthscale",
        0.2 * size,
        "--deformation-lengthscale",
        0.3 * size,
        "--noise-std",
        0.05 * size,
        "--max-iterations",
        10,
        "--stop-tolerance",
        0,
        "-o",
        out,
        "--json",
        full,
        "--plot",
        tmp_path / "overlay.png",
    ]
    run = subprocess.run([sys.executable, "-m", "service", *map(str, args)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["iterations"] == 10 and summary["output"] == str(out)
    assert _blue_share((tmp_path / "overlay.png").read_bytes()) > 0.001
    assert "iteration" in run.stderr  # the progress bar
    deformed = read_shape(out)
    result = json.loads(full.read_text())
    np.testing.assert_allclose(
        deformed.vertices, np.asarray(result["deformed_vertices"])[:, : deformed.dim], atol=1e-5 * size
    )
    assert result["J"] == summary["J"]


@pytest.mark.real_data
@pytest.mark.parametrize(
    "metric,start,J100",
    [({"metric": "currents"}, 41_860, 1.014e6), ({"metric": "varifold", "orientation": "unoriented"}, 45_840, 3.84e6)],
    ids=["currents", "varifold"],
)
def test_deformetricas_skull_tutorial_gives_its_numbers(real_dir, metric, start, J100, device):
    """Deformetrica 4.3 on Registration1 (kernel widths 40 and 30, noise 0.01, 20 time
    points, control points every 40): its D at the start, and its J after 100 iterations
    (ours lower or equal)."""
    f = real_dir / "deformetrica"
    S = read_shape(f / "Registration1__skull_australopithecus.vtk")
    T = read_shape(f / "Registration1__skull_sapiens.vtk")
    r = register(
        S,
        T,
        {**metric, "lengthscale": 30 / math.sqrt(2), "precision": "double"},
        {"lengthscale": 40 / math.sqrt(2)},
        noise_std=0.01,
        max_iterations=100,
        tolerance=0.0,
        device=device,
    )
    assert r.history[0]["data_term"] == pytest.approx(start, abs=5)
    assert r.J <= J100
