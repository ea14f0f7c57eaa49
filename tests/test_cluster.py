"""Matrix jobs on a real Dask cluster: a `dask scheduler` and two `currents worker`
processes on 127.0.0.1 (not a mock, not an in-process LocalCluster)."""

import os
import signal
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

pytest.importorskip("distributed", reason="the 'cluster' extra (dask distributed) is not installed")

from service.app import create_app  # noqa: E402
from service.compute import engine  # noqa: E402
from service.settings import Settings  # noqa: E402

from factories import deform, icosphere, shape  # noqa: E402
from helpers import assert_progress_then_cancel, upload_arrays, wait  # noqa: E402

pytestmark = pytest.mark.slow  # starts processes


@pytest.fixture(scope="module")
def cluster():
    from service.jobs.cluster import LocalProcesses

    with LocalProcesses(workers=2, threads=1) as c:  # two single-core worker processes
        yield c.address, c.workers


def surfaces(n, seed=70):
    x, f = icosphere(2)
    return [(deform(x, 0.2, seed=seed + k), f) for k in range(n)]


def matrix(tmp_path, shapes, dask=None, tile_evaluations=1000, metric=None):
    with TestClient(
        create_app(Settings(data_dir=tmp_path, dask_scheduler=dask, tile_evaluations=tile_evaluations))
    ) as c:
        ids = [upload_arrays(c, x, f)["id"] for x, f in shapes]
        job = c.post("/matrices", json={"shapes": ids, "metric": metric or {"lengthscale": 0.3}}).json()
        done = wait(c, job["job_id"], timeout=180)
        assert done["status"] == "succeeded", done
        return np.array(c.get(f"/jobs/{job['job_id']}/result").json()["squared_distances"])


def test_cluster_matrix_equals_in_process_bit_for_bit(cluster, tmp_path):
    shapes = surfaces(12)
    on_cluster = matrix(tmp_path / "a", shapes, dask=cluster[0], tile_evaluations=2_000_000)
    in_process = matrix(tmp_path / "b", shapes)
    assert np.array_equal(on_cluster, in_process)
    # and a worker's tiles are the single distances' bits (tests/test_one_path.py)
    (x, f), (y, g) = shapes[3], shapes[7]
    one = engine.squared_distance(shape(x, f), shape(y, g), {"lengthscale": 0.3}, gradient="none")
    assert on_cluster[3, 7] == on_cluster[7, 3] == one.squared_distance


def test_a_tolerance_truncates_the_workers_tiles_as_in_process(cluster, tmp_path):
    shapes = surfaces(6)
    metric = {"lengthscale": 0.1, "tolerance": 1e-6}
    on_cluster = matrix(tmp_path / "a", shapes, dask=cluster[0], tile_evaluations=200_000, metric=metric)
    in_process = matrix(tmp_path / "b", shapes, metric=metric)
    assert np.array_equal(on_cluster, in_process)
    (x, f), (y, g) = shapes[1], shapes[4]
    one = engine.squared_distance(shape(x, f), shape(y, g), metric, gradient="none")
    assert on_cluster[1, 4] == one.squared_distance


def test_progress_and_cancel_on_the_cluster(cluster, tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, dask_scheduler=cluster[0], tile_evaluations=1000))) as c:
        ids = [upload_arrays(c, x, f)["id"] for x, f in surfaces(40, seed=90)]
        job_id = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        assert_progress_then_cancel(c, job_id, 780)


def test_a_worker_killed_mid_job_loses_only_its_tiles(cluster, tmp_path):
    address, workers = cluster
    shapes = surfaces(30, seed=120)
    with TestClient(create_app(Settings(data_dir=tmp_path / "a", dask_scheduler=address, tile_evaluations=1000))) as c:
        ids = [upload_arrays(c, x, f)["id"] for x, f in shapes]
        job_id = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        deadline = time.monotonic() + 120
        while c.get(f"/jobs/{job_id}").json()["progress"]["done_pairs"] < 40:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        os.killpg(workers[1].pid, signal.SIGKILL)  # the worker and its nanny, mid-job
        job = wait(c, job_id, timeout=180)
        assert job["status"] == "succeeded" and job["progress"]["done_pairs"] == 435
        d2 = np.array(c.get(f"/jobs/{job_id}/result").json()["squared_distances"])
    assert np.array_equal(d2, matrix(tmp_path / "b", shapes))


def test_auto_precision_falls_back_per_pair_on_the_cluster_too(cluster, tmp_path):
    """A lengthscale far above the shapes: single cannot bound their cancellation, so every
    pair is computed again in double, on the workers as in-process, to the bit."""
    shapes = surfaces(5, seed=200)

    def run(path, dask):
        settings = Settings(data_dir=path, dask_scheduler=dask, tile_evaluations=1000)
        with TestClient(create_app(settings)) as c:
            ids = [upload_arrays(c, x, f)["id"] for x, f in shapes]
            job = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 50.0}}).json()
            assert wait(c, job["job_id"], timeout=180)["status"] == "succeeded"
            res = c.get(f"/jobs/{job['job_id']}/result").json()
            d = c.post("/distances", json={"source": ids[0], "target": ids[1], "metric": {"lengthscale": 50.0}})
            return np.array(res["squared_distances"]), np.array(res["error_bounds"]), d.json()

    on_cluster, b1, one = run(tmp_path / "a", cluster[0])
    in_process, b2, _ = run(tmp_path / "b", None)
    assert np.array_equal(on_cluster, in_process) and np.array_equal(b1, b2)
    assert one["precision_used"] == "double" and one["squared_distance"] == on_cluster[0, 1]
    assert one["error_bound"] == b1[0, 1]
