"""POST /queries: the k stored shapes nearest to one, ascending, the shape itself left out,
with the distances a matrix job gives for the same pairs (exact), or the spectral path's
within its bounds; refusals for unknown ids, nothing to compare with, and work over the
limit; and two tenants: a caller's "all" is its own shapes, its names, nothing of the
other's."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from factories import deform, ellipse, icosphere
from helpers import assert_problem, upload_arrays, wait

METRIC = {"lengthscale": 0.3}


def _curves(client, count=6):
    x, e = ellipse(30)
    return [upload_arrays(client, deform(x, 0.05 * (k + 1), seed=k), e, f"c{k}")["id"] for k in range(count)]


def test_the_nearest_are_a_matrix_rows_sorted(client):
    ids = _curves(client)
    r = client.post("/queries", json={"shape": ids[0], "among": "all", "metric": METRIC, "k": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["shape"] == ids[0] and body["method"] == "exact" and len(body["results"]) == 3
    job = client.post("/matrices", json={"shapes": [ids[0]], "columns": ids[1:], "metric": METRIC}).json()["job_id"]
    wait(client, job)
    row = dict(zip(ids[1:], client.get(f"/jobs/{job}/result").json()["squared_distances"][0]))
    want = sorted(ids[1:], key=lambda s: row[s])[:3]
    assert [n["id"] for n in body["results"]] == want
    assert [n["squared_distance"] for n in body["results"]] == [row[s] for s in want]
    assert all(n["name"].startswith("c") and n["error_estimate"] is None for n in body["results"])
    # among a list (the shape itself in it is left out), k beyond it: all of them
    r = client.post("/queries", json={"shape": ids[0], "among": ids[:3], "metric": METRIC, "k": 50}).json()
    assert sorted(n["id"] for n in r["results"]) == sorted(ids[1:3])
    d2 = [n["squared_distance"] for n in r["results"]]
    assert d2 == sorted(d2)


def test_a_spectral_query_is_the_exact_one_within_its_bounds(client):
    x, f = icosphere(1)
    ids = [upload_arrays(client, deform(x, 0.1 * (k + 1), seed=k), f)["id"] for k in range(4)]
    metric = {"lengthscale": 0.4, "precision": "double"}
    exact = client.post("/queries", json={"shape": ids[0], "metric": {**metric, "method": "exact"}}).json()
    spectral = client.post("/queries", json={"shape": ids[0], "metric": {**metric, "method": "spectral"}}).json()
    assert spectral["method"] == "spectral" and spectral["metric"]["method"] == "spectral"
    assert [n["id"] for n in spectral["results"]] == [n["id"] for n in exact["results"]]
    for s, e in zip(spectral["results"], exact["results"]):
        slack = s["error_bound"] + s["error_estimate"] + e["error_bound"]
        assert abs(s["squared_distance"] - e["squared_distance"]) <= slack


@pytest.mark.parametrize(
    "change, status, detail",
    [
        ({"among": ["0" * 32]}, 404, None),
        ({"shape": "0" * 32}, 404, None),
        ({"k": 0}, 422, None),
        ({"metric": {"lengthscale": -1}}, 422, "lengthscale"),
    ],
)
def test_a_bad_query_is_refused(client, change, status, detail):
    ids = _curves(client, 2)
    problem = assert_problem(client.post("/queries", json={"shape": ids[0], "metric": METRIC, **change}), status)
    assert detail is None or detail in problem["detail"]


def test_a_query_with_nothing_to_compare_with_or_too_much_work_is_refused(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_pair_evaluations=100))) as c:
        ids = _curves(c, 2)
        problem = assert_problem(c.post("/queries", json={"shape": ids[0], "among": [ids[0]], "metric": METRIC}), 422)
        assert "no other shape" in problem["detail"]
        body = {"shape": ids[0], "metric": {**METRIC, "method": "exact"}}
        problem = assert_problem(c.post("/queries", json=body), 413)
        assert "(CURRENTS_MAX_PAIR_EVALUATIONS)" in problem["detail"] and "POST /matrices" in problem["detail"]


def test_a_callers_query_sees_only_its_shapes_and_names(tmp_path):
    a, b = "key-of-alice", "key-of-bob"
    settings = Settings(data_dir=tmp_path, api_keys=f"{a},{b}")

    def auth(key):
        return {"Authorization": f"Bearer {key}"}

    x, e = ellipse(24)

    def curve(seed, name):
        return {"vertices": deform(x, 0.2, seed=seed).tolist(), "edges": e.tolist(), "name": name}

    with TestClient(create_app(settings)) as c:
        shared = c.post("/shapes", json=curve(1, "B-secret"), headers=auth(b)).json()["id"]
        own_b = c.post("/shapes", json=curve(2, "B-only"), headers=auth(b)).json()["id"]
        time.sleep(0.01)
        mine = c.post("/shapes", json=curve(3, "A-query"), headers=auth(a)).json()["id"]
        same = c.post("/shapes", json=curve(1, "A-name"), headers=auth(a)).json()["id"]
        assert same == shared
        r = c.post("/queries", json={"shape": mine, "metric": METRIC}, headers=auth(a))
        assert r.status_code == 200, r.text
        results = r.json()["results"]
        assert [n["id"] for n in results] == [shared] and results[0]["name"] == "A-name"
        assert "B-" not in r.text
        assert_problem(
            c.post("/queries", json={"shape": mine, "among": [own_b], "metric": METRIC}, headers=auth(a)), 404
        )
        assert_problem(c.post("/queries", json={"shape": own_b, "metric": METRIC}, headers=auth(a)), 404)
        assert np.isfinite(results[0]["squared_distance"])


def test_all_means_the_shapes_of_the_querys_kind(client):
    ids = _curves(client, 3)
    x, f = icosphere(1)
    ball = upload_arrays(client, x, f, "ball")["id"]
    body = client.post("/queries", json={"shape": ids[0], "metric": METRIC}).json()
    assert sorted(n["id"] for n in body["results"]) == sorted(ids[1:])
    alone = assert_problem(client.post("/queries", json={"shape": ball, "metric": METRIC}), 422)
    assert "no other surface" in alone["detail"]
    mixed = assert_problem(client.post("/queries", json={"shape": ids[0], "among": [ball], "metric": METRIC}), 422)
    assert "surface" in mixed["detail"] and "curve" in mixed["detail"]


def test_the_nearest_command_lists_the_nearest_files(tmp_path):
    import json
    import subprocess
    import sys

    from factories import write_vtk

    x, e = ellipse(30)
    files = []
    for s in range(4):
        path = tmp_path / f"s{s}.vtk"
        write_vtk(path, deform(x, 0.05 * (s + 1), seed=s), e)
        files.append(str(path))
    cmd = [sys.executable, "-m", "service", "nearest", files[0], *files, "--lengthscale", "0.3", "-k", "2"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()
    rows = [json.loads(line) for line in out]
    assert len(rows) == 2 and files[0] not in [r["file"] for r in rows]
    assert rows[0]["squared_distance"] <= rows[1]["squared_distance"] and rows[0]["error_estimate"] is None
    target = tmp_path / "near.json"
    subprocess.run([*cmd, "--method", "spectral", "-o", str(target)], check=True, capture_output=True)
    body = json.loads(target.read_text())
    assert body["method"] == "spectral" and [r["file"] for r in body["results"]] == [r["file"] for r in rows]
