"""A real uvicorn process on a free loopback port: upload, distance, restart, same answer."""

import time

import httpx
import numpy as np
import pytest

from factories import deform, icosphere
from helpers import Server, free_port

pytestmark = pytest.mark.slow  # starts processes


def test_upload_distance_restart_same_answer(tmp_path, collection):
    files, metric = collection.hippocampi[:2], {"metric": "varifold", "lengthscale": 5.0}
    port = free_port()
    with Server(tmp_path / "store", port) as server:
        ids = []
        for path in files:
            r = httpx.post(server.url + "/shapes", files={"file": (path.name, path.read_bytes())}, timeout=60)
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        body = {"source": ids[0], "target": ids[1], "metric": metric, "gradient": "both"}
        first = httpx.post(server.url + "/distances", json=body, timeout=120).json()
        assert first["squared_distance"] > 0
        assert np.shape(first["source_gradient"])[0] == httpx.get(f"{server.url}/shapes/{ids[0]}").json()["n_vertices"]
    with Server(tmp_path / "store", port) as server:
        listed = [s["id"] for s in httpx.get(server.url + "/shapes").json()["shapes"]]
        assert listed == ids  # nothing re-uploaded
        again = httpx.post(server.url + "/distances", json=body, timeout=120).json()
    first.pop("elapsed_ms"), again.pop("elapsed_ms")
    assert again == first


def test_a_killed_server_resumes_its_matrix_job(tmp_path, device):
    """SIGKILL mid-job (no shutdown at all): the restarted server finishes the job from its
    stored tiles, and the matrix is the in-process one."""
    from service.compute import matrix as jobs
    from service.formats.json_arrays import read_json

    x, f = icosphere(2)
    bodies = [{"vertices": deform(x, 0.2, seed=k).tolist(), "faces": f.tolist()} for k in range(30)]
    port = free_port()
    env = {"CURRENTS_TILE_EVALUATIONS": "1000"}  # one pair per tile
    server = Server(tmp_path / "store", port, **env).__enter__()
    try:
        ids = [httpx.post(server.url + "/shapes", json=b, timeout=30).json()["id"] for b in bodies]
        job_id = httpx.post(server.url + "/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()[
            "job_id"
        ]
        deadline = time.monotonic() + 60
        while httpx.get(f"{server.url}/jobs/{job_id}").json()["progress"]["done_pairs"] < 30:
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        server.proc.kill()
        server.proc.wait()
    with Server(tmp_path / "store", port, **env) as server:
        deadline = time.monotonic() + 120
        while (job := httpx.get(f"{server.url}/jobs/{job_id}").json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert job["status"] == "succeeded", job
        d2 = np.array(httpx.get(f"{server.url}/jobs/{job_id}/result").json()["squared_distances"])
    want = jobs.compute_matrix([read_json(b) for b in bodies], None, {"lengthscale": 0.3}, device)
    assert np.abs(d2 - want).max() <= 1e-6 * np.abs(want).max()


def test_a_distance_whose_client_leaves_while_it_waits_is_dropped(tmp_path):
    # one distance holds the device; a second waits in the queue and its client hangs up:
    # the server drops it without computing it (/health counts it) and answers the first
    import json
    import socket
    from concurrent.futures import ThreadPoolExecutor

    x, f = icosphere(5)  # 20k faces, double precision, both gradients: about a second here
    bodies = [{"vertices": deform(x, 0.1, seed=k).tolist(), "faces": f.tolist()} for k in range(2)]
    with Server(tmp_path / "store", free_port()) as server:
        ids = [httpx.post(server.url + "/shapes", json=b, timeout=60).json()["id"] for b in bodies]
        slow = {
            "source": ids[0],
            "target": ids[1],
            "gradient": "both",
            "metric": {"lengthscale": 0.2, "precision": "double"},
        }
        body = json.dumps(dict(slow, gradient="none")).encode()
        with ThreadPoolExecutor(1) as pool:
            first = pool.submit(httpx.post, server.url + "/distances", json=slow, timeout=120)
            time.sleep(0.3)  # the first on the device
            gone = socket.create_connection(("127.0.0.1", int(server.url.rsplit(":", 1)[1])))
            gone.sendall(
                b"POST /distances HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: %d\r\n\r\n%s" % (len(body), body)
            )
            deadline = time.monotonic() + 30
            while httpx.get(server.url + "/health").json()["queue"]["waiting"] != 1:
                assert time.monotonic() < deadline and not first.done(), "the second never waited"
                time.sleep(0.01)
            gone.close()
            assert first.result().status_code == 200
        deadline = time.monotonic() + 30
        while (queue := httpx.get(server.url + "/health").json()["queue"])["dropped"] != 1:
            assert time.monotonic() < deadline, queue
            time.sleep(0.05)
        assert queue["waiting"] == 0
        again = httpx.post(server.url + "/distances", json=dict(slow, gradient="none"), timeout=120)
        assert (
            again.status_code == 200 and again.json()["squared_distance"] == first.result().json()["squared_distance"]
        )
