"""The quota counts everything the store keeps (matrix results too), owners delete ended jobs
and their results, and a full disk still lets deletes and distances run: a real server
on a tmpfs of its own (a mount namespace, as root)."""

import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from factories import deform, ellipse, icosphere
from helpers import assert_problem, endless_registration, free_port, upload_arrays, wait


def test_a_matrix_whose_result_would_pass_the_quota_is_refused(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_store_mb=2))) as c:
        x, e = ellipse(20)
        a, b = upload_arrays(c, x, e)["id"], upload_arrays(c, deform(x, 0.2), e)["id"]
        ids = [a, b] * 150  # 300 x 300: 2.7 MiB of distances and bounds, tiles as much
        problem = assert_problem(c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}), 507)
        assert "its quota is 2 MiB (CURRENTS_MAX_STORE_MB); this matrix would add about 2.7 MiB" in problem["detail"]
        assert c.get("/jobs").json()["jobs"] == []
        job = c.post("/matrices", json={"shapes": ids[:40], "metric": {"lengthscale": 0.3}}).json()["job_id"]
        assert wait(c, job)["status"] == "succeeded"


def test_an_ended_job_is_deleted_with_its_result_and_frees_the_quota(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_matrix_cells=10**6))) as c:
        x, e = ellipse(20)
        a, b = upload_arrays(c, x, e)["id"], upload_arrays(c, deform(x, 0.2), e)["id"]
        store = c.app.state.ctx.store
        before = store.size_mb()
        job = c.post("/matrices", json={"shapes": [a, b] * 300, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        assert wait(c, job)["status"] == "succeeded"
        full = store.size_mb()
        assert full > before + 5  # 600 x 600 x 2 float64
        assert c.delete(f"/jobs/{job}").status_code == 204
        assert_problem(c.get(f"/jobs/{job}"), 404)
        assert_problem(c.get(f"/jobs/{job}/result"), 404)
        assert store.size_mb() < before + 1  # freed pages are not counted: later writes reuse them
        long = endless_registration(a, b)
        running = c.post("/registrations", json=long).json()["job_id"]
        wait(c, running, statuses=("running",))
        assert c.delete(f"/jobs/{running}").json()["status"] == "cancelled"  # a running job is cancelled first
        wait(c, running, statuses=("cancelled",))
        assert c.delete(f"/jobs/{running}").status_code == 204


def _tmpfs_server(data_dir, port, size_mb):
    """``currents serve`` in a mount namespace of its own, its data directory a tmpfs of
    ``size_mb`` (root can mount one: the suite runs as root here and in CI)."""
    d = str(data_dir)
    serve = [
        sys.executable,
        "-m",
        "service",
        "serve",
        "--port",
        str(port),
        "--data-dir",
        d,
        "--log-level",
        "warning",
    ]
    cmd = ["unshare", "-m", "sh", "-c", f'mount -t tmpfs -o size={size_mb}m tmpfs "{d}" && exec "$@"', "sh", *serve]
    proc = subprocess.Popen(
        cmd, env={**os.environ, "CURRENTS_STORE_TIMEOUT": "2"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(proc.stdout.read().decode())
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("no server")


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root (the suite's machines run as root)")
def test_a_full_disk_still_deletes_and_computes(tmp_path):
    data = tmp_path / "store"
    data.mkdir()
    port = free_port()
    proc = _tmpfs_server(data, port, 40)
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=60) as c:
            x, f = icosphere(5)  # 20k faces: about 3 MiB stored
            ids, status = [], 201
            for k in range(40):
                r = c.post("/shapes", json={"vertices": deform(x, 0.1, seed=k).tolist(), "faces": f.tolist()})
                status = r.status_code
                if status != 201:
                    break
                ids.append(r.json()["id"])
            assert status == 507 and len(ids) >= 3, (status, r.text)
            assert r.json()["type"] == "/problems/store-full"
            # a distance: read-only, though caching its self-terms fails
            body = {"source": ids[0], "target": ids[1], "metric": {"lengthscale": 0.4}, "gradient": "none"}
            r = c.post("/distances", json=body)
            assert r.status_code == 200 and np.isfinite(r.json()["squared_distance"]), r.text
            again = c.post("/distances", json=body)
            assert again.json()["squared_distance"] == r.json()["squared_distance"]
            # deletes free room: the disk takes uploads again
            for sid in ids[2:]:
                assert c.delete(f"/shapes/{sid}").status_code == 204
            assert c.get(f"/shapes/{ids[2]}").status_code == 404
            r = c.post("/shapes", json={"vertices": deform(x, 0.1, seed=99).tolist(), "faces": f.tolist()})
            assert r.status_code == 201, r.text
            assert c.get("/health").json()["status"] == "ok"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
