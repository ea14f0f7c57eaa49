"""GET /jobs/{id}?wait=S: the status as soon as the job ends (or as it stands after S
seconds), another caller's job unseen, bad waits refused, and many waiters holding no
thread: the server answers others while they wait."""

import signal
import threading
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from factories import deform, ellipse
from helpers import Server, assert_problem, endless_registration, free_port, upload_arrays

ALICE, BOB = {"Authorization": "Bearer alice"}, {"Authorization": "Bearer bob"}


def _pair(c, headers=None):
    x, e = ellipse(30)
    ids = []
    for k in range(2):
        body = {"vertices": deform(x, 0.05 * k, k).tolist(), "edges": e.tolist()}
        ids.append(c.post("/shapes", json=body, headers=headers).json()["id"])
    return ids


def _endless_job(url):
    """An endless registration of two curves on the server at ``url``: its job id."""
    x, e = ellipse(30)
    ids = []
    for k in range(2):
        body = {"vertices": deform(x, 0.05 * k, k).tolist(), "edges": e.tolist()}
        ids.append(httpx.post(url + "/shapes", json=body, timeout=60).json()["id"])
    return httpx.post(url + "/registrations", json=endless_registration(*ids), timeout=60).json()["job_id"]


def test_a_wait_answers_when_the_job_ends_and_a_short_one_with_it_running(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "store", allowed_hosts="testserver"))) as c:
        a, b = _pair(c)
        body = {"source": a, "target": b, "metric": {"lengthscale": 0.3}, "deformation": {"lengthscale": 0.5}}
        job = c.post("/registrations", json={**body, "max_iterations": 5}).json()["job_id"]
        status = c.get(f"/jobs/{job}", params={"wait": 60}).json()
        assert status["status"] == "succeeded"  # one request: it waited for the end
        assert c.get(f"/jobs/{job}/result").status_code == 200
        assert c.get(f"/jobs/{job}", params={"wait": 60}).json()["status"] == "succeeded"  # ended: at once

        endless = c.post("/registrations", json=endless_registration(a, b)).json()["job_id"]
        t = time.monotonic()
        status = c.get(f"/jobs/{endless}", params={"wait": 0.4}).json()
        assert status["status"] in ("queued", "running") and time.monotonic() - t >= 0.4
        done: dict = {}

        def waiting():
            done["status"] = c.get(f"/jobs/{endless}", params={"wait": 60}).json()["status"]

        waiter = threading.Thread(target=waiting)
        waiter.start()
        time.sleep(0.3)
        assert "status" not in done
        assert c.delete(f"/jobs/{endless}", params={"cancel_only": True}).status_code == 200
        waiter.join(30)
        assert done["status"] == "cancelled"


def test_a_waiter_not_woken_sees_the_end_at_its_next_look(tmp_path):
    """The runner's wake-up lost (an end written by another process, say): the waiter reads
    the store again every RECHECK_S and answers with the end."""
    with TestClient(create_app(Settings(data_dir=tmp_path / "store", allowed_hosts="testserver"))) as c:
        c.app.state.ctx.jobs.endings.ended = lambda: None
        a, b = _pair(c)
        job = c.post("/registrations", json=endless_registration(a, b)).json()["job_id"]
        seen: dict = {}

        def waiting():
            seen["status"] = c.get(f"/jobs/{job}", params={"wait": 30}).json()["status"]
            seen["at"] = time.monotonic()

        waiter = threading.Thread(target=waiting)
        waiter.start()
        time.sleep(0.5)
        assert "status" not in seen
        c.app.state.ctx.store.cancel_job(job)  # behind the runner's back: no wake-up
        ended = time.monotonic()
        waiter.join(30)
        assert seen["status"] == "cancelled"
        assert seen["at"] - ended < 10  # a look or two, not the whole wait
        c.app.state.ctx.jobs.cancel(job)  # the runner stops it too


@pytest.mark.parametrize("wait", ["-1", "61", "nan", "inf", "soon", "1e400"])
def test_a_bad_wait_is_422_and_names_it(client, wait):
    a, b = _pair(client)
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.3}, "deformation": {"lengthscale": 0.5}}
    job = client.post("/registrations", json={**body, "max_iterations": 1}).json()["job_id"]
    problem = assert_problem(client.get(f"/jobs/{job}", params={"wait": wait}), 422)
    assert "wait" in problem["detail"]


def test_another_callers_job_is_404_with_or_without_a_wait(tmp_path):
    settings = Settings(data_dir=tmp_path / "store", api_keys="alice,bob", allowed_hosts="testserver")
    with TestClient(create_app(settings)) as c:
        a, b = _pair(c, ALICE)
        job = c.post("/registrations", json=endless_registration(a, b), headers=ALICE).json()["job_id"]
        t = time.monotonic()
        for wait in (0, 5):
            r = c.get(f"/jobs/{job}", params={"wait": wait}, headers=BOB)
            assert_problem(r, 404)
            assert job in r.json()["detail"]
        assert time.monotonic() - t < 5  # refused at once, not after the wait
        assert c.delete(f"/jobs/{job}", params={"cancel_only": True}, headers=ALICE).status_code == 200
        assert c.get(f"/jobs/{job}", params={"wait": 30}, headers=ALICE).json()["status"] == "cancelled"


@pytest.mark.slow
def test_sixty_waiters_hold_no_thread_the_server_answers_beside_them(tmp_path):
    """More waiters than the server's thread pool (40): a look at /health, an upload and a
    job's status still answer while they wait, and all of them learn of the cancel."""
    with Server(tmp_path / "store", free_port()) as server:
        job = _endless_job(server.url)
        pool = httpx.Client(base_url=server.url, timeout=120, limits=httpx.Limits(max_connections=80))
        seen: list[str] = []

        def waiting():
            seen.append(pool.get(f"/jobs/{job}", params={"wait": 60}).json()["status"])

        waiters = [threading.Thread(target=waiting) for _ in range(60)]
        for w in waiters:
            w.start()
        time.sleep(1.0)
        assert seen == []  # all still waiting
        look = httpx.Client(base_url=server.url, timeout=30)
        x, e = ellipse(12)
        t = time.monotonic()
        assert look.get("/health").status_code == 200
        assert look.get(f"/jobs/{job}").json()["status"] == "running"
        assert upload_arrays(look, x, e)["id"]
        assert time.monotonic() - t < 5, "the server stalled behind its waiters"
        assert look.delete(f"/jobs/{job}", params={"cancel_only": True}).status_code == 200
        for w in waiters:
            w.join(60)
        assert seen == ["cancelled"] * 60
        look.close()
        pool.close()


@pytest.mark.slow
def test_a_server_stopping_answers_its_waiters_at_once_and_exits(tmp_path):
    """Graceful shutdown waits for open requests: a waiter told of it answers with the job
    as it stands (running: it resumes with the next server), and the server exits without
    sitting out the wait."""
    server = Server(tmp_path / "store", free_port())
    server.__enter__()
    try:
        job = _endless_job(server.url)
        seen: dict = {}
        # running before the waiter comes (a loaded machine may take more than a second to start it)
        deadline = time.monotonic() + 60
        while httpx.get(server.url + f"/jobs/{job}").json()["status"] != "running" and time.monotonic() < deadline:
            time.sleep(0.05)

        def waiting():
            seen["status"] = httpx.get(server.url + f"/jobs/{job}", params={"wait": 60}, timeout=120).json()["status"]

        waiter = threading.Thread(target=waiting)
        waiter.start()
        time.sleep(1.0)
        t = time.monotonic()
        server.proc.send_signal(signal.SIGINT)
        server.proc.wait(30)
        waiter.join(30)
        assert time.monotonic() - t < 15, "the shutdown sat out the wait"
        assert seen["status"] == "running"
    finally:
        if server.proc.poll() is None:
            server.proc.kill()
            server.proc.wait()
