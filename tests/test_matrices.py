"""Distance-matrix jobs: results, progress, cancel, restart-resume, bad requests."""

import io
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute import engine
from service.compute import matrix as jobs
from service.settings import Settings

import reference as ref
from factories import deform, disk2d, ellipse, helix, icosphere, shape
from helpers import assert_problem, assert_progress_then_cancel, submit_matrix, upload_arrays, wait


def make_client(path, **settings):
    return TestClient(create_app(Settings(data_dir=path, **settings)))


def curves(n=8, points=40):
    x, e = ellipse(points)
    return [(deform(x, 0.25, seed=40 + k), e) for k in range(n)]


def test_matrix_equals_pairwise_distances_and_the_reference(tmp_path):
    spec = {"lengthscale": 0.3, "metric": "varifold"}
    with make_client(tmp_path) as c:
        ids = [upload_arrays(c, x, e)["id"] for x, e in curves(6)]
        r = c.post("/matrices", json={"shapes": ids, "metric": spec})
        assert r.status_code == 202
        body = r.json()
        assert body["status"] == "queued" and r.headers["location"] == f"/jobs/{body['job_id']}"
        assert body["links"] == {"self": f"/jobs/{body['job_id']}", "result": f"/jobs/{body['job_id']}/result"}
        job = wait(c, body["job_id"])
        assert job["status"] == "succeeded" and job["progress"] == {
            "done_pairs": 15,
            "total_pairs": 15,
            "fraction": 1.0,
        }
        res = c.get(f"/jobs/{body['job_id']}/result").json()
        assert res["rows"] == ids and res["columns"] == ids and res["metric"]["metric"] == "varifold"
        d2 = np.array(res["squared_distances"])
        assert np.array_equal(d2, d2.T) and np.all(np.diag(d2) == 0)
        np.testing.assert_allclose(np.array(res["distances"]), np.sqrt(np.maximum(d2, 0)))
        raw = c.get(f"/jobs/{body['job_id']}/result", params={"format": "npy"})
        assert raw.headers["content-type"] == "application/octet-stream"
        assert np.array_equal(np.load(io.BytesIO(raw.content)), d2)
        shapes_ = curves(6)
        for i in range(6):
            for j in range(6):
                if i == j:
                    continue
                pair = c.post(
                    "/distances", json={"source": ids[i], "target": ids[j], "metric": spec, "gradient": "none"}
                ).json()
                want, scale = ref.squared_distance(dict(spec, precision="double"), shapes_[i], shapes_[j])
                assert abs(d2[i, j] - want) <= 1e-5 * scale
                assert abs(d2[i, j] - pair["squared_distance"]) <= 1e-5 * scale


def test_rectangular_matrix(tmp_path, device):
    cs = curves(5)
    with make_client(tmp_path) as c:
        ids = [upload_arrays(c, x, e)["id"] for x, e in cs]
        rows, cols = ids[:2], ids[1:]
        job = c.post("/matrices", json={"shapes": rows, "columns": cols, "metric": {"lengthscale": 0.3}}).json()
        # 2 x 4 entries, one of them a shape with itself: 7 distinct pairs to compute
        assert wait(c, job["job_id"])["progress"]["total_pairs"] == 7
        res = c.get(f"/jobs/{job['job_id']}/result").json()
    d2 = np.array(res["squared_distances"])
    assert d2.shape == (2, 4) and res["columns"] == cols
    assert d2[1, 0] == 0  # the same shape on both sides
    for i in range(2):
        for j in range(4):
            want = engine.squared_distance(
                shape(*cs[i]), shape(*cs[j + 1]), {"lengthscale": 0.3}, gradient="none", device=device
            )
            assert abs(d2[i, j] - want.squared_distance) <= 1e-5 * sum(want.self_energies)


def test_default_is_every_stored_shape_of_the_one_kind(tmp_path):
    with make_client(tmp_path) as c:
        ids = [upload_arrays(c, x, e)["id"] for x, e in curves(3)]
        job = c.post("/matrices", json={"metric": {"lengthscale": 0.3}}).json()
        wait(c, job["job_id"])
        assert c.get(f"/jobs/{job['job_id']}/result").json()["rows"] == ids
        upload_arrays(c, *icosphere(1))
        assert_problem(
            c.post("/matrices", json={"metric": {"lengthscale": 0.3}}),
            422,
            "the store holds both surfaces and curves: list the shapes of the matrix",
        )


def many_surfaces(c, n):
    x, f = icosphere(2)
    return [upload_arrays(c, deform(x, 0.2, seed=60 + k), f)["id"] for k in range(n)]


@pytest.mark.slow  # polls a running job for seconds
def test_progress_moves_and_cancel_stops_the_job(tmp_path):
    with make_client(tmp_path, tile_evaluations=1000) as c:  # one pair per tile
        ids = many_surfaces(c, 40)
        job_id = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        assert assert_progress_then_cancel(c, job_id, 780) < 3
        assert_problem(
            c.get(f"/jobs/{job_id}/result"),
            409,
            f"job {job_id} is cancelled: the result exists once it has succeeded (or ask for what it finished "
            "with partial=true)",
        )
        # an ended job is deleted by a second DELETE (once a 409: its result could not be removed)
        assert c.delete(f"/jobs/{job_id}").status_code == 204
        assert_problem(c.get(f"/jobs/{job_id}"), 404)


def test_an_interrupted_job_resumes_from_its_tiles_after_a_restart(tmp_path, device):
    with make_client(tmp_path, tile_evaluations=1000) as c:
        ids = many_surfaces(c, 30)
        job_id = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        while c.get(f"/jobs/{job_id}").json()["progress"]["done_pairs"] < 20:
            time.sleep(0.01)
    # the server stopped mid-job: the job stays resumable, its finished tiles kept
    with make_client(tmp_path, tile_evaluations=1000) as c:
        first = c.get(f"/jobs/{job_id}").json()["progress"]["done_pairs"]
        assert 20 <= first < 435
        job = wait(c, job_id)
        assert job["status"] == "succeeded" and job["progress"]["done_pairs"] == 435
        d2 = np.array(c.get(f"/jobs/{job_id}/result").json()["squared_distances"])
        store = c.app.state.ctx.store
        loaded = [store.load_shape(s) for s in ids]
    want = jobs.compute_matrix(loaded, None, {"lengthscale": 0.3}, device)
    scale = np.abs(want).max()
    assert np.abs(d2 - want).max() <= 1e-6 * scale
    # a finished job's result survives another restart
    with make_client(tmp_path) as c:
        again = np.array(c.get(f"/jobs/{job_id}/result").json()["squared_distances"])
        assert np.array_equal(again, d2)


def test_bad_matrix_requests(tmp_path):
    with make_client(tmp_path) as c:
        cid = upload_arrays(c, *ellipse(10))["id"]
        hid = upload_arrays(c, *helix(10))["id"]
        sid = upload_arrays(c, *icosphere(1))["id"]
        m = {"lengthscale": 1}
        assert_problem(
            c.post("/matrices", json={"shapes": [], "metric": m}),
            422,
            "shapes is empty: a matrix needs at least one shape",
        )
        assert_problem(c.post("/matrices", json={"shapes": [cid, "nope"], "metric": m}), 404, "no shape with id 'nope'")
        assert_problem(
            c.post(
                "/matrices",
                json={"shapes": [cid, hid], "metric": dict(m, metric="normal_cycles", normalization="exact")},
            ),
            422,
            "this matrix mixes planar and 3D curves, and the exact normalisation of normal cycles is 4 in 2D and "
            "pi^2 in 3D: a pair of planar shapes would not be compared as in /distances; compute the planar shapes "
            "in a matrix of their own",
        )
        assert_problem(
            c.post("/matrices", json={"shapes": [cid], "columns": [sid], "metric": m}),
            422,
            "cannot compare a curve with a surface: a matrix compares shapes of one kind",
        )
        assert_problem(
            c.post("/matrices", json={"shapes": [cid], "metric": {"lengthscale": -1}}),
            422,
            "lengthscale must be a positive number; got -1",
        )
        pid = upload_arrays(c, *disk2d(8))["id"]
        assert_problem(
            c.post("/matrices", json={"shapes": [pid], "metric": {"lengthscale": 1, "metric": "normal_cycles"}}),
            422,
            "normal cycles of planar (2D) surfaces are not defined: use their boundary curve, or currents/varifold",
        )
        assert_problem(c.post("/matrices", json={"shapes": [cid]}), 422)
        assert_problem(c.get("/jobs/nope"), 404, "no job with id 'nope'")
        assert_problem(c.delete("/jobs/nope"), 404)
        assert_problem(c.get("/jobs/nope/result"), 404)
        job = c.post("/matrices", json={"shapes": [cid], "metric": m}).json()
        done = wait(c, job["job_id"])
        assert done["status"] == "succeeded" and done["progress"]["total_pairs"] == 0
        assert c.get(f"/jobs/{job['job_id']}/result").json()["squared_distances"] == [[0.0]]
        assert_problem(c.get(f"/jobs/{job['job_id']}/result", params={"format": "xlsx"}), 422)
        kept = c.delete(f"/jobs/{job['job_id']}", params={"cancel_only": "true"})
        assert kept.status_code == 200 and kept.json()["status"] == "succeeded"  # a cancel leaves an ended job
        assert c.get(f"/jobs/{job['job_id']}/result").status_code == 200
        assert c.delete(f"/jobs/{job['job_id']}").status_code == 204  # an ended job is deleted (once a 409)


def test_plan_tiles_is_deterministic_and_covers_every_pair():
    layout = jobs.MatrixLayout.build([str(k) for k in range(30)], None)
    sizes = np.random.default_rng(0).integers(10, 2000, 30)
    a = jobs.plan_tiles(layout.pairs(), sizes, 5_000_000)
    b = jobs.plan_tiles(layout.pairs(), sizes, 5_000_000)
    assert len(a) > 1 and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert np.array_equal(np.concatenate(a), layout.pairs()) and len(layout.pairs()) == 435


def test_a_job_whose_shape_disappeared_fails_with_a_reason(tmp_path):
    with make_client(tmp_path) as c:
        ids = [upload_arrays(c, x, e)["id"] for x, e in curves(3)]
        runner = c.app.state.ctx.jobs
        job_id = submit_matrix(runner, ids + ["0" * 32], {"lengthscale": 0.3})
        job = wait(c, job_id)
        assert job["status"] == "failed"
        assert job["error"] == f"shape {'0' * 32} is no longer stored (deleted after the job was submitted)"
