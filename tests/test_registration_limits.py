"""Registrations within bounds: their memory estimated from their sizes before they are
accepted (413 over the limit, the estimate an upper bound of what they hold), grids counted
before they are built, numbers that cannot be computed with refused (422), a cancel that
bites within an iteration, and a registration that never holds the matrices behind it."""

import math
import time
import tracemalloc

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute.lddmm import footprint
from service.compute.registration import Cancelled, Objective, register
from service.domain.deformation import Deformation, grid_count
from service.domain.errors import InvalidRequest
from service.domain.metrics import MetricSpec
from service.domain.shapes import from_arrays
from service.settings import Settings

from factories import deform, ellipse, icosphere
from helpers import assert_problem, endless_registration, upload_arrays, wait


@pytest.mark.parametrize("n, level, time_points", [(300, 2, 20), (1200, 2, 20), (400, 4, 8), (900, 1, 4)])
def test_the_footprint_bounds_what_an_evaluation_holds(device, n, level, time_points):
    x, f = icosphere(level)
    source, target = from_arrays(x, faces=f), from_arrays(deform(x, 0.1), faces=f)
    q = np.random.default_rng(0).normal(size=(n, 3))
    d = Deformation.parse({"lengthscale": 0.5, "control_points": q.tolist(), "time_points": time_points})
    obj = Objective(source, target, MetricSpec.parse({"lengthscale": 0.5}), d, 1.0, device)
    p = 0.01 * np.random.default_rng(1).normal(size=q.shape)
    obj.value_and_grad(obj.q0, p)  # the target's self-term and the kernels' programs: once
    tracemalloc.start()
    try:
        obj.value_and_grad(obj.q0, p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    held = peak + sum(b.size for b in obj.shooting.buffers.values())  # the host's and the device's
    est = footprint(n, source.n_vertices, 3, time_points, 1).bytes
    assert held <= est <= 4 * held, (peak, held, est)


def test_a_grid_is_counted_before_it_is_built():
    box = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert grid_count(box, 0.25) == 125
    assert grid_count(box, 5e-324) == float("inf")
    tracemalloc.start()
    try:
        for spacing in (1e-3, 1e-5):
            with pytest.raises(Exception, match="control points: at most 20000"):
                Deformation.parse({"lengthscale": 1.0, "spacing": spacing}).initial_points(box)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20  # nothing of the 10^9 or 10^15 points was made


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        yield c


def pair(client, n=30):
    x, e = ellipse(n)
    return upload_arrays(client, x, e)["id"], upload_arrays(client, deform(x, 0.2), e)["id"]


@pytest.mark.parametrize(
    "change, detail",
    [
        ({"deformation": {"lengthscale": 1e-300}}, "deformation.lengthscale 1e-300 is outside"),
        ({"deformation": {"lengthscale": 5e-324}}, "deformation.lengthscale 4.94066e-324 is outside"),
        ({"deformation": {"lengthscale": 1e-7}}, "is under 1e-06 of the source's size"),
        ({"deformation": {"lengthscale": 1.0, "spacing": 1e-300}}, "deformation.spacing 1e-300 is outside"),
        ({"deformation": {"lengthscale": 1.0, "spacing": 5e-324}}, "deformation.spacing 4.94066e-324 is outside"),
        ({"deformation": {"lengthscale": 1.0, "spacing": 1e-5}}, "control points: at most 20000"),
        ({"deformation": {"lengthscale": 1e-5}}, "control points: at most 20000"),
        ({"noise_std": 1e-160}, "noise_std 1e-160 is outside"),
        ({"noise_std": 1e-200}, "noise_std 1e-200 is outside"),
    ],
)
def test_numbers_a_registration_cannot_compute_with_are_refused(client, change, detail):
    a, b = pair(client)
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.3}, "deformation": {"lengthscale": 1.0}, **change}
    problem = assert_problem(client.post("/registrations", json=body), 422)
    assert detail in problem["detail"], problem["detail"]
    assert client.get("/jobs").json()["jobs"] == []


def test_a_registration_over_the_memory_limit_is_refused_with_its_estimate(client):
    a, b = pair(client)
    points = np.random.default_rng(0).uniform(-1, 1, size=(6000, 2)).tolist()
    body = {
        "source": a,
        "target": b,
        "metric": {"lengthscale": 0.3},
        "deformation": {"lengthscale": 0.5, "control_points": points},
    }
    tracemalloc.start()
    try:
        r = client.post("/registrations", json=body)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    problem = assert_problem(r, 413)
    # (the data term's evaluations do not count in bytes)
    want = footprint(6000, 30, 2, 20, 100).bytes / 2**20
    assert want > 1024
    assert (
        f"needs about {want:,.0f} MiB, more than the limit of 1024 MiB (CURRENTS_MAX_REGISTRATION_MB)"
        in problem["detail"]
    ), problem["detail"]
    assert problem["estimate_mb"] == pytest.approx(want, abs=0.1)
    assert peak < 64 * 2**20 and client.get("/jobs").json()["jobs"] == []
    body["deformation"]["control_points"] = points[:1000]  # about 40 MiB: accepted
    assert client.post("/registrations", json=body).status_code == 202


def test_a_registration_over_the_work_limit_is_refused(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_registration_evaluations=1e7))) as c:
        a, b = pair(c)
        body = {
            "source": a,
            "target": b,
            "metric": {"lengthscale": 0.3},
            "deformation": {"lengthscale": 0.3},
            "max_iterations": 1000,
        }
        problem = assert_problem(c.post("/registrations", json=body), 413)
        assert "(CURRENTS_MAX_REGISTRATION_EVALUATIONS)" in problem["detail"] and problem["estimate_evaluations"] > 1e7
        body["max_iterations"] = 5
        assert c.post("/registrations", json=body).status_code == 202


def test_a_cancel_bites_within_an_iteration(device):
    """``stop`` is asked before every launch of the shooting and of its reverse pass: the
    registration ends at the next launch after it says so, long before its first iteration
    would."""
    x, e = ellipse(40)
    source, target = from_arrays(x, edges=e), from_arrays(deform(x, 0.2), edges=e)
    asked = []

    def stop():
        asked.append(time.monotonic())
        return len(asked) > 2

    with pytest.raises(Cancelled):
        register(
            source,
            target,
            {"lengthscale": 0.3},
            {"lengthscale": 0.5, "time_points": 50},
            0.1,
            10,
            device=device,
            stop=stop,
        )
    assert len(asked) == 3  # the second evaluation's shooting: the first iteration is not over


def test_momenta_whose_flow_overflows_give_an_infinite_J_not_an_error(device):
    """A line search's trial step can carry momenta so large that the flowed vertices leave
    float64: J is +inf there (the line search steps back), and the data term is not asked to
    measure non-finite vertices. Starting from such momenta is refused by name."""
    x, e = ellipse(60)
    source, target = from_arrays(x, edges=e), from_arrays(deform(x, 0.2), edges=e)
    deformation = Deformation.parse({"lengthscale": 0.3, "time_points": 20})
    obj = Objective(source, target, MetricSpec.parse({"lengthscale": 0.2}), deformation, 0.02, device, lambda: None)
    before = obj.evaluations
    for scale in (1e8, 1e200):
        J, D, R, gq, gp, final = obj.value_and_grad(obj.q0, np.full_like(obj.q0, scale))
        assert J == math.inf and D == math.inf and gq is None and gp is None
        assert not np.all(np.isfinite(final))
    assert obj.evaluations == before
    with pytest.raises(InvalidRequest, match="initial momenta flow the source beyond float64"):
        register(
            source, target, {"lengthscale": 0.2}, deformation, 0.02, 5, device=device, momenta=np.full_like(obj.q0, 1e8)
        )
    # with one noise_std an object, the message that names them formats the list
    big, moved = from_arrays(1e6 * x, edges=e), from_arrays(1e6 * deform(x, 0.2), edges=e)
    wide = {"lengthscale": 3e5, "time_points": 20}
    with pytest.raises(InvalidRequest, match=r"noise_std = 1e-150, 1e-150\): raise noise_std"):
        register([big, big], [moved, moved], {"lengthscale": 2e5}, wide, [1e-150, 1e-150], 5, device=device)


def test_a_running_registration_holds_no_matrix(client):
    a, b = pair(client, 200)
    body = endless_registration(a, b)
    reg = client.post("/registrations", json=body).json()["job_id"]
    wait(client, reg, statuses=("running",))
    m = client.post("/matrices", json={"shapes": [a, b], "metric": {"lengthscale": 0.3}}).json()["job_id"]
    assert wait(client, m, timeout=30)["status"] == "succeeded"
    assert client.get(f"/jobs/{reg}").json()["status"] == "running"
    t0 = time.monotonic()
    assert client.delete(f"/jobs/{reg}").json()["status"] == "cancelled"
    again = client.post("/registrations", json={**body, "max_iterations": 3}).json()["job_id"]
    assert wait(client, again, timeout=30)["status"] == "succeeded"
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_registrations_run_side_by_side_and_one_worker_is_kept_for_the_short_jobs(tmp_path, workers):
    """CURRENTS_JOB_WORKERS jobs at once: registrations on all but one worker (with one
    worker, one at a time), matrices on any free worker and never behind a registration."""
    with TestClient(create_app(Settings(data_dir=tmp_path, job_workers=workers))) as client:
        a, b = pair(client, 60)
        regs = [client.post("/registrations", json=endless_registration(a, b)).json()["job_id"] for _ in range(3)]
        side_by_side = max(1, workers - 1)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            statuses = [client.get(f"/jobs/{r}").json()["status"] for r in regs]
            if statuses.count("running") >= side_by_side:
                break
            time.sleep(0.05)
        time.sleep(0.3)  # no further one starts
        statuses = [client.get(f"/jobs/{r}").json()["status"] for r in regs]
        assert statuses.count("running") == side_by_side and statuses.count("queued") == 3 - side_by_side
        if workers > 1:
            m = client.post("/matrices", json={"shapes": [a, b], "metric": {"lengthscale": 0.3}}).json()["job_id"]
            assert wait(client, m, timeout=30)["status"] == "succeeded"
        for r in regs:
            assert client.delete(f"/jobs/{r}").json()["status"] == "cancelled"
        for r in regs:
            assert wait(client, r, timeout=30)["status"] == "cancelled"
