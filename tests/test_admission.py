"""Bounded work: a distance over the cost limit is refused (413) or run as a job, the
device's queue is bounded (503 with Retry-After), a request whose client left is dropped,
and /health answers at once whatever the device is doing."""

import threading
import time

import httpx
import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from factories import deform, icosphere
from helpers import Server, assert_problem, free_port, upload_arrays, wait


def test_a_large_distance_is_413_and_runs_as_a_job(tmp_path):
    x, f = icosphere(3)  # 1,280 faces: 3 x (2 x 1280)^2 ~ 2e7 evaluations
    with TestClient(create_app(Settings(data_dir=tmp_path, max_pair_evaluations=1e6))) as c:
        a = upload_arrays(c, x, f)["id"]
        b = upload_arrays(c, deform(x, 0.2), f)["id"]
        body = {"source": a, "target": b, "metric": {"lengthscale": 0.3}}
        problem = assert_problem(c.post("/distances", json=body), 413)
        assert problem["detail"].startswith(
            "this distance needs about 6.55e+06 kernel evaluations, more than the limit"
        )
        assert "POST /distances?async=true" in problem["detail"]
        r = c.post("/distances", json=body, params={"async": "true"})
        assert r.status_code == 202 and r.headers["location"] == f"/jobs/{r.json()['job_id']}"
        job = wait(c, r.json()["job_id"])
        assert job["status"] == "succeeded" and job["progress"]["fraction"] == 1.0
        answer = c.get(f"/jobs/{job['job_id']}/result").json()
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:  # no limit to speak of
        direct = c.post("/distances", json=body).json()
    for key in ("squared_distance", "error_bound", "source_gradient", "precision_used"):
        assert answer[key] == direct[key]


def _big_pair(tmp_path):
    x, f = icosphere(5)  # 20,480 faces: seconds in double with gradients
    paths = []
    for k in range(2):
        p = tmp_path / f"big{k}.ply"
        p.write_bytes(trimesh.Trimesh(deform(x, 0.1, seed=k), f, process=False).export(file_type="ply"))
        paths.append(p)
    return paths


@pytest.mark.slow
@pytest.mark.parametrize("limit,sent", [(64, 50), (8, 20)], ids=["50-queued", "queue-full"])
def test_a_busy_device_keeps_health_answered_bounds_its_queue_and_drops_the_departed(tmp_path, limit, sent):
    with Server(tmp_path / "store", free_port(), CURRENTS_MAX_QUEUED=str(limit)) as server:

        def upload(**kw):
            return httpx.post(server.url + "/shapes", timeout=60, **kw).json()["id"]

        ids = [upload(files={"file": (p.name, p.read_bytes())}) for p in _big_pair(tmp_path)]
        x, f = icosphere(1)
        small = [upload(json={"vertices": deform(x, 0.1, seed=k).tolist(), "faces": f.tolist()}) for k in range(2)]
        big = {
            "source": ids[0],
            "target": ids[1],
            "gradient": "both",
            "metric": {"metric": "varifold", "lengthscale": [0.3, 0.1], "precision": "double"},
        }
        tiny = {"source": small[0], "target": small[1], "metric": {"lengthscale": 0.5}}
        statuses, lock = [], threading.Lock()
        # clients made before the clock starts, one pool for the posts and one for the looks at
        # /health: a client costs tens of ms of the GIL to make, and fifty made at once in this
        # process would be timed below as the server's slowness
        posts = httpx.Client(base_url=server.url, limits=httpx.Limits(max_connections=sent + 8))
        looks = httpx.Client(base_url=server.url, timeout=5)

        def post(body, timeout=120):
            try:
                r = posts.post("/distances", json=body, timeout=timeout)
                with lock:
                    statuses.append((r.status_code, r.headers.get("retry-after")))
            except httpx.TimeoutException:
                with lock:
                    statuses.append(("timeout", None))

        first = threading.Thread(target=post, args=(big,))
        first.start()
        time.sleep(0.5)  # the big pair holds the device
        waiting = [threading.Thread(target=post, args=(tiny,)) for _ in range(sent)]
        for t in waiting:
            t.start()
        deadline = time.monotonic() + 10
        while True:  # every look at /health is fast, while the queue fills behind the big pair
            t0 = time.monotonic()
            health = looks.get("/health")
            took = time.monotonic() - t0
            assert health.status_code == 200 and took < 1.0, took
            if health.json()["queue"]["waiting"] == min(limit, sent) or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert health.json()["queue"]["waiting"] == min(limit, sent)
        assert httpx.get(server.url + "/shapes", timeout=5).status_code == 200
        for t in [first, *waiting]:
            t.join(180)
        codes = [s for s, _ in statuses]
        assert codes.count(503) == max(0, sent - limit) and all(r == "2" for s, r in statuses if s == 503)
        assert codes.count(200) == 1 + min(limit, sent)
        # a client that gives up while waiting: its request leaves the queue, unanswered
        again = threading.Thread(target=post, args=(big,))
        again.start()
        time.sleep(0.5)
        post(tiny, timeout=0.3)
        again.join(180)
        assert statuses[-2:] == [("timeout", None), (200, None)] or ("timeout", None) in statuses[-2:]
        assert httpx.get(server.url + "/health").json()["queue"]["dropped"] >= 1
        assert np.isfinite(httpx.post(server.url + "/distances", json=tiny).json()["squared_distance"])
        posts.close()
        looks.close()
