"""The spectral path in the service (metric ``method``): a matrix job with method spectral
answers with method "spectral", its error estimates beside its bounds, entries within
them of the exact job's; method exact gives the bits the metric without a method gives
(the exact sums); where the spectral form does not apply or its grid would not fit, 422
before anything runs; auto's cost model takes the spectral path for a large database and
the exact one for small shapes; the Python API follows the metric's method."""

import numpy as np
import pytest
import trimesh

from service.compute.matrix import choose_method, compute_matrix
from service.domain.metrics import bind_matrix
from service.domain.shapes import from_arrays

from factories import deform, ellipse, icosphere
from helpers import assert_problem, upload_arrays, wait


def _matrix(client, ids, metric):
    job = client.post("/matrices", json={"shapes": ids, "metric": metric})
    assert job.status_code == 202, job.text
    assert wait(client, job.json()["job_id"])["status"] == "succeeded"
    return client.get(f"/jobs/{job.json()['job_id']}/result").json()


@pytest.mark.parametrize(
    "metric",
    [
        {"metric": "currents", "lengthscale": 0.4},
        {"metric": "varifold", "orientation": "unoriented", "lengthscale": 0.4},
        {"metric": "normal_cycles", "lengthscale": 0.5},
    ],
    ids=["currents", "unoriented-varifold", "normal-cycles"],
)
def test_a_spectral_matrix_job_is_the_exact_one_within_its_bounds(client, metric):
    x, f = icosphere(1)
    ids = [upload_arrays(client, deform(x, 0.15, seed=s), f)["id"] for s in range(4)]
    ids.append(ids[0])  # one geometry twice: a zero entry, as exact gives
    spectral = _matrix(client, ids, {**metric, "method": "spectral"})
    exact = _matrix(client, ids, {**metric, "method": "exact", "precision": "double"})
    assert spectral["method"] == "spectral" and exact["method"] == "exact"
    assert spectral["metric"]["method"] == "spectral" and exact["error_estimates"] is None
    d2, b, e = (np.array(spectral[k], float) for k in ("squared_distances", "error_bounds", "error_estimates"))
    want, wb = np.array(exact["squared_distances"]), np.array(exact["error_bounds"])
    assert np.all(np.abs(d2 - want) <= b + e + wb)
    assert d2[0, 4] == 0.0 and np.all(np.isfinite(d2)) and np.all(e >= 0) and np.all(b >= 0)


def test_method_exact_gives_the_bits_of_the_exact_sums(client):
    x, e = ellipse(30)
    ids = [upload_arrays(client, deform(x, 0.2, seed=s), e)["id"] for s in range(3)]
    plain = _matrix(client, ids, {"lengthscale": 0.3})
    exact = _matrix(client, ids, {"lengthscale": 0.3, "method": "exact"})
    assert plain["method"] == "exact"  # auto: small curves are summed exactly
    assert plain["squared_distances"] == exact["squared_distances"]
    assert plain["error_bounds"] == exact["error_bounds"]


@pytest.mark.parametrize(
    "metric, detail",
    [
        ({"metric": "varifold", "lengthscale": 0.3, "method": "spectral"}, "not a finite sum of products"),
        ({"kernel": "cauchy", "lengthscale": 0.3, "method": "spectral"}, "Cauchy kernel"),
        ({"lengthscale": 0.3, "tolerance": 1e-6, "method": "spectral"}, "tolerance truncates exact sums"),
        ({"lengthscale": 0.3, "method": "fourier"}, "method must be one of auto, exact, spectral"),
        ({"lengthscale": 1e-5, "method": "spectral"}, "need a grid of"),
    ],
)
def test_a_spectral_matrix_that_cannot_be_is_refused_before_it_runs(client, metric, detail):
    x, e = ellipse(20)
    ids = [upload_arrays(client, deform(x, 0.2, seed=s), e)["id"] for s in range(2)]
    before = client.get("/jobs").json()
    problem = assert_problem(client.post("/matrices", json={"shapes": ids, "metric": metric}), 422)
    assert detail in problem["detail"]
    assert client.get("/jobs").json() == before


def test_auto_takes_the_spectral_path_for_a_large_database_and_not_for_small_shapes():
    s = trimesh.creation.icosphere(subdivisions=4)
    x, f = np.asarray(s.vertices), np.asarray(s.faces)
    big = [from_arrays(x * (1 + 0.001 * k), faces=f) for k in range(200)]  # a box of diagonal 4.1
    bound = bind_matrix({"lengthscale": 0.2}, [(b.kind, b.dim) for b in big])
    assert choose_method(big, None, bound) == "spectral"
    y, e = ellipse(40)
    small = [from_arrays(y * (1 + 0.01 * k), edges=e) for k in range(20)]
    assert choose_method(small, None, bind_matrix({"lengthscale": 0.1}, [("curve", 2)] * 20)) == "exact"
    # a narrow kernel over a wide box: the grid would not fit, auto sums exactly
    assert choose_method(big[:2], None, bind_matrix({"lengthscale": 1e-4}, [("surface", 3)] * 2)) == "exact"


def test_the_python_api_follows_the_metrics_method(device):
    x, e = ellipse(40)
    shapes = [from_arrays(deform(x, 0.2, seed=s), edges=e) for s in range(3)]
    spectral, sb = compute_matrix(shapes, None, {"lengthscale": 0.3, "method": "spectral"}, device, with_bounds=True)
    exact, eb = compute_matrix(shapes, None, {"lengthscale": 0.3, "precision": "double"}, device, with_bounds=True)
    assert np.all(np.abs(spectral - exact) <= sb + eb + 1e-9 * np.abs(exact).max())
    assert not np.array_equal(spectral, exact)  # another computation


def test_a_distance_with_method_spectral_through_http(client):
    x, e = ellipse(40)
    a, b = (upload_arrays(client, deform(x, 0.2, seed=s), e)["id"] for s in range(2))
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.3, "method": "spectral"}, "gradient": "both"}
    spectral = client.post("/distances", json=body).json()
    exact = client.post("/distances", json={**body, "metric": {"lengthscale": 0.3, "precision": "double"}}).json()
    assert (spectral["method"], exact["method"]) == ("spectral", "exact") and exact["error_estimate"] is None
    slack = spectral["error_bound"] + spectral["error_estimate"] + exact["error_bound"]
    assert abs(spectral["squared_distance"] - exact["squared_distance"]) <= slack
    for side in ("source_gradient", "target_gradient"):
        got, want = np.asarray(spectral[side]), np.asarray(exact[side])
        assert np.abs(got - want).max() <= 1e-8 * np.abs(want).max()


def test_a_registration_with_method_spectral_is_refused_before_it_runs(client):
    x, e = ellipse(20)
    a, b = (upload_arrays(client, deform(x, 0.2, seed=s), e)["id"] for s in range(2))
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.3, "method": "spectral"}}
    problem = assert_problem(client.post("/registrations", json={**body, "deformation": {"lengthscale": 0.5}}), 422)
    assert "method spectral applies to matrices, distances and queries" in problem["detail"]


def test_the_cli_writes_which_method_computed_its_matrix(tmp_path):
    import json
    import subprocess
    import sys

    from factories import write_vtk

    x, e = ellipse(30)
    files = []
    for s in range(3):
        path = tmp_path / f"s{s}.vtk"
        write_vtk(path, deform(x, 0.2, seed=s), e)
        files.append(str(path))
    out = tmp_path / "m.json"
    cmd = [sys.executable, "-m", "service", "matrix", *files, "--lengthscale", "0.3", "--method", "spectral"]
    subprocess.run([*cmd, "-o", str(out)], check=True, capture_output=True)
    body = json.loads(out.read_text())
    assert body["method"] == "spectral" and body["metric"]["method"] == "spectral"
    assert len(body["error_estimates"]) == 3


def test_a_spectral_matrix_job_reports_its_progress_as_it_transforms(client):
    import time

    x, f = icosphere(3)
    ids = [upload_arrays(client, deform(x, 0.1, seed=s), f)["id"] for s in range(16)]
    body = {"shapes": ids, "metric": {"lengthscale": 0.1, "method": "spectral"}}
    job = client.post("/matrices", json=body).json()["job_id"]
    seen = set()
    while (status := client.get(f"/jobs/{job}").json())["status"] in ("queued", "running"):
        seen.add(status["progress"]["done_pairs"])
        time.sleep(0.01)
    assert status["status"] == "succeeded" and status["progress"]["done_pairs"] == 16 * 15 // 2
    assert any(0 < done < 120 for done in seen), sorted(seen)  # partway, before the product
