"""A registration checkpoints where it stands (with its progress, at most every
PROGRESS_INTERVAL) and a service killed with SIGKILL resumes it from there when it starts
again: the iterations before the kill are the uninterrupted run's to the bit, the rest
follow from the checkpoint (L-BFGS restarts with an empty curvature memory, so they are
not the uninterrupted run's: their J is comparable, and the restarted L-BFGS may stop
before the last iteration when its line search or its relative reduction says so)."""

import signal
import time

import httpx
import numpy as np
import pytest

from service.compute.device import default_device
from service.compute.registration import register
from service.domain.shapes import from_arrays

from factories import deform, ellipse
from helpers import Server, free_port

METRIC, DEFORMATION, NOISE, ITERATIONS = {"lengthscale": 0.2}, {"lengthscale": 0.3, "time_points": 40}, 0.02, 150


def _shapes():
    x, e = ellipse(300)
    return (x, e), (deform(x, 0.3, seed=3), e)


def _upload(url, x, e):
    r = httpx.post(url + "/shapes", json={"vertices": np.asarray(x).tolist(), "edges": np.asarray(e).tolist()})
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def _until_iteration(url, job, k, timeout=120):
    """The job's status once its progress reached iteration k (or the timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = httpx.get(f"{url}/jobs/{job}").json()
        if (status["progress"]["iteration"] or 0) >= k:
            break
        time.sleep(0.05)
    return status


def _until_ended(url, job, timeout):
    """The job's status once it is no longer queued or running (or the timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = httpx.get(f"{url}/jobs/{job}").json()
        if status["status"] not in ("queued", "running"):
            break
        time.sleep(0.1)
    return status


@pytest.mark.slow
def test_a_registration_killed_mid_run_resumes_from_its_checkpoint(tmp_path):
    (xs, es), (xt, et) = _shapes()
    body = {
        "metric": METRIC,
        "deformation": DEFORMATION,
        "noise_std": NOISE,
        "max_iterations": ITERATIONS,
        "tolerance": 0,
    }
    port = free_port()
    with Server(tmp_path, port) as server:
        body.update(source=_upload(server.url, xs, es), target=_upload(server.url, xt, et))
        job = httpx.post(server.url + "/registrations", json=body).json()["job_id"]
        status = _until_iteration(server.url, job, 20)
        before = status["progress"]["iteration"]
        assert status["status"] == "running" and 20 <= before < ITERATIONS
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(10)
    with Server(tmp_path, port) as server:
        status = _until_ended(server.url, job, 120)
        assert status["status"] == "succeeded", status
        resumed = httpx.get(f"{server.url}/jobs/{job}/result").json()
        done = resumed["iterations"]
        assert status["progress"] == {"iteration": done, "max_iterations": ITERATIONS, "fraction": 1.0}

    S, T = from_arrays(xs, edges=es), from_arrays(xt, edges=et)
    whole = register(S, T, METRIC, DEFORMATION, NOISE, ITERATIONS, 0.0, default_device())
    assert len(resumed["history"]) == done + 1 and before < done <= ITERATIONS
    if done < ITERATIONS:  # the restarted L-BFGS stopped itself, and says why
        assert resumed["message"] and "ITERATIONS REACHED LIMIT" not in resumed["message"]
    same = [a["J"] == b["J"] for a, b in zip(resumed["history"], whole.history)]
    kept = same.index(False)  # the first iterate after the checkpoint the restart went on from
    assert before <= kept <= done  # the checkpoint was at least as far as the progress seen
    assert all(same[:kept]) and not all(same[kept:])  # resumed, not started again from the identity
    assert resumed["evaluations"] < ITERATIONS  # only the restarted part's evaluations
    # the same run as one stopped at the checkpoint's iteration and resumed, to the bit
    checkpoints = []
    register(S, T, METRIC, DEFORMATION, NOISE, kept - 1, 0.0, default_device(), checkpoint=checkpoints.append)
    again = register(S, T, METRIC, DEFORMATION, NOISE, ITERATIONS, 0.0, default_device(), resume=checkpoints[-1])
    assert [h["J"] for h in again.history] == [h["J"] for h in resumed["history"]]
    assert again.J == resumed["J"] and np.array_equal(again.momenta, resumed["momenta"])
    # the restart effect: L-BFGS's lost memory costs some of J at this iteration count (up to
    # 12% when checkpoints from 20 to 125 iterations are each resumed; most within 6%)
    assert resumed["J"] < resumed["history"][kept - 1]["J"]
    assert abs(resumed["J"] - whole.J) <= 0.2 * whole.J


def test_a_cancelled_registration_resumed_goes_on_from_its_checkpoint(client):
    from helpers import upload_arrays, wait

    (xs, es), (xt, et) = _shapes()
    a, b = upload_arrays(client, xs, es)["id"], upload_arrays(client, xt, et)["id"]
    body = {"source": a, "target": b, "metric": METRIC, "deformation": DEFORMATION, "noise_std": NOISE}
    # enough iterations that the job cannot end between the progress seen and the cancel
    # (progress is throttled); the resumed part may stop early, as L-BFGS restarted may
    total = 400
    job = client.post("/registrations", json={**body, "max_iterations": total, "tolerance": 0}).json()["job_id"]
    deadline = time.monotonic() + 60
    while (client.get(f"/jobs/{job}").json()["progress"]["iteration"] or 0) < 150 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert client.delete(f"/jobs/{job}").json()["status"] == "cancelled"
    stopped = wait(client, job)["progress"]["iteration"]
    assert 150 <= stopped < total
    assert client.post(f"/jobs/{job}/resume").status_code == 200
    # watched as it runs again: its progress never goes back below the checkpoint (a run
    # from the start would count 1, 2, ... again; the first progress it writes is at once)
    seen, deadline = [], time.monotonic() + 120
    while time.monotonic() < deadline:
        status = client.get(f"/jobs/{job}").json()
        seen.append(status["progress"]["iteration"])
        if status["status"] not in ("queued", "running"):
            break
        time.sleep(0.01)
    done = wait(client, job, timeout=120)
    result = client.get(f"/jobs/{job}/result").json()
    assert min(seen) >= stopped, seen[:20]
    n = result["iterations"]
    # the checkpoint is at least the progress seen (one UPDATE writes both), so the history
    # keeps at least 150 iterations; the restarted L-BFGS may end before the total, saying why
    assert done["status"] == "succeeded" and 150 <= n <= total and len(result["history"]) == n + 1
    assert n == total or "ITERATIONS REACHED LIMIT" not in result["message"]
    assert [h["iteration"] for h in result["history"]] == list(range(n + 1))


@pytest.mark.slow
def test_an_atlas_killed_mid_run_resumes_from_its_checkpoint(tmp_path):
    """The same for an atlas of three subjects: its iterations before the kill are the
    uninterrupted atlas's to the bit, and it ends no higher than a few percent above it."""
    from service.compute.atlas import build_atlas

    x, e = ellipse(120)
    subjects = [deform(x, 0.2, seed=s) for s in (1, 2, 3)]
    deformation = {"lengthscale": 0.3, "time_points": 20, "freeze_control_points": True}
    body = {"metric": METRIC, "deformation": deformation, "noise_std": NOISE, "max_iterations": 120, "tolerance": 0}
    port = free_port()
    with Server(tmp_path, port) as server:
        body.update(template=_upload(server.url, x, e), subjects=[_upload(server.url, s, e) for s in subjects])
        job = httpx.post(server.url + "/atlases", json=body).json()["job_id"]
        status = _until_iteration(server.url, job, 10)
        before = status["progress"]["iteration"]
        assert status["status"] == "running" and 10 <= before < 120
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(10)
    with Server(tmp_path, port) as server:
        status = _until_ended(server.url, job, 180)
        assert status["status"] == "succeeded", status
        resumed = httpx.get(f"{server.url}/jobs/{job}/result").json()
    whole = build_atlas(
        from_arrays(x, edges=e),
        [from_arrays(s, edges=e) for s in subjects],
        METRIC,
        deformation,
        NOISE,
        default_device(),
        120,
        0.0,
    )
    same = [a["J"] == b["J"] for a, b in zip(resumed["history"], whole.history)]
    kept = same.index(False) if False in same else len(same)
    assert before <= kept  # the iterations up to the checkpoint were not run again
    assert all(same[:kept])
    assert resumed["J"] <= 1.05 * whole.J
