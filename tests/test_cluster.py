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


def test_an_atlas_on_the_cluster_is_the_in_process_one(cluster, tmp_path):
    """An atlas's subjects in two groups, one a worker: each subject's terms are the
    in-process batch's to the bit, the summed gradients to rounding; the job over HTTP with
    CURRENTS_DASK_SCHEDULER ends where the in-process job ends."""
    from service.compute.atlas import BatchSubjects
    from service.compute.device import default_device
    from service.domain.deformation import Deformation
    from service.domain.metrics import MetricSpec
    from service.domain.shapes import from_arrays
    from service.jobs.cluster import DaskSubjects, connect

    from factories import ellipse

    x, e = ellipse(30)
    template = [from_arrays(x, edges=e)]
    cohort = [[from_arrays(deform(x, 0.1, seed=s), edges=e)] for s in range(5)]
    specs = [MetricSpec.parse({"lengthscale": 0.3, "precision": "double"})]
    deformation = Deformation.parse({"lengthscale": 0.6, "time_points": 6})
    q = deformation.initial_points(x)
    rng = np.random.default_rng(0)
    p = 0.05 * rng.normal(size=(5, *q.shape))
    here = BatchSubjects(template, cohort, specs, [0.1], deformation, default_device())(p, x, q, True)
    with connect(cluster[0]) as client:
        there = DaskSubjects(client, template, cohort, specs, [0.1], deformation, groups=2)
        assert len(there.slices) == 2
        got = there(p, x, q, True)
    assert got.J == here.J and got.Ds == here.Ds and np.array_equal(got.gp, here.gp)
    assert all(np.array_equal(a, b) for a, b in zip(got.finals, here.finals))
    for a, b in ((got.gq, here.gq), (got.gx, here.gx)):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())

    def run(path, dask=None):
        with TestClient(create_app(Settings(data_dir=path, dask_scheduler=dask, allowed_hosts="testserver"))) as c:
            ids = [upload_arrays(c, s[0].vertices, e)["id"] for s in cohort]
            body = {"subjects": ids, "template": ids[0], "metric": {"lengthscale": 0.3, "precision": "double"}}
            body.update(deformation={"lengthscale": 0.6, "time_points": 6}, noise_std=0.1, max_iterations=8)
            job = c.post("/atlases", json=body).json()["job_id"]
            assert wait(c, job, timeout=180)["status"] == "succeeded"
            return c.get(f"/jobs/{job}/result").json()

    alone, spread = run(tmp_path / "a"), run(tmp_path / "b", cluster[0])
    assert spread["history"][0]["J"] == alone["history"][0]["J"]
    assert np.isclose(spread["J"], alone["J"], rtol=1e-6)
