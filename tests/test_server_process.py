"""A real uvicorn process on a free loopback port: upload, distance, restart, same answer."""
import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
import trimesh

from factories import deform, icosphere, write_vtk


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, data_dir, port, **env):
        self.data_dir, self.port, self.env = data_dir, port, env
        self.url = f"http://127.0.0.1:{port}"

    def __enter__(self):
        env = dict(os.environ, CURRENTS_DATA_DIR=str(self.data_dir), **self.env)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port), "--log-level", "warning"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.proc.stdout.read().decode()}")
            try:
                if httpx.get(self.url + "/health", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.2)
        raise RuntimeError("server did not answer /health within 60 s")

    def __exit__(self, *exc):
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def real_files(tmp_path, shared):
    """Two real files: hippocampi from ../shared/data when present, else made here."""
    if shared is not None:
        files = sorted((shared / "hippocampi").glob("sub-*.vtk"))[:2]
        return files, {"metric": "varifold", "lengthscale": 5.0}
    x, f = icosphere(3)
    a = write_vtk(tmp_path / "a.vtk", x, f.tolist(), binary=True)
    b = tmp_path / "b.ply"
    b.write_bytes(trimesh.Trimesh(deform(x, 0.1, seed=1), f, process=False).export(file_type="ply"))
    return [a, b], {"lengthscale": 0.3}


def test_upload_distance_restart_same_answer(tmp_path):
    from conftest import SHARED_DATA

    files, metric = real_files(tmp_path, SHARED_DATA if SHARED_DATA.is_dir() else None)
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
    from service import jobs
    from service.readers import read_json

    x, f = icosphere(2)
    bodies = [{"vertices": deform(x, 0.2, seed=k).tolist(), "faces": f.tolist()} for k in range(30)]
    port = free_port()
    env = {"CURRENTS_TILE_EVALUATIONS": "1000"}  # one pair per tile
    server = Server(tmp_path / "store", port, **env).__enter__()
    try:
        ids = [httpx.post(server.url + "/shapes", json=b, timeout=30).json()["id"] for b in bodies]
        job_id = httpx.post(server.url + "/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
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
