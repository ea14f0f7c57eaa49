"""A service that holds: hostile and unlucky input answered with a 4xx problem that names
it, store faults with 503 / 507, a job runner that does not die, one server per data
directory, and a catch-all 500 that says which request failed."""

import io
import json
import logging
import sqlite3
import subprocess
import time

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from service.app import create_app
from service.domain.errors import CurrentsError
from service.settings import Settings

from factories import deform, ellipse, icosphere
from helpers import PROBLEM, Server, assert_problem, free_port, serve_and_exit, submit_matrix, upload_arrays, wait

TRI = {"vertices": [[0, 0, 1], [1, 0, 1], [0, 1, 1]], "faces": [[0, 1, 2]]}


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_elements=50_000)), raise_server_exceptions=False) as c:
        yield c


def _count(client):
    return len(client.get("/shapes", params={"limit": 1000}).json()["shapes"])


NOT_A_SHAPE = (
    'JSON shapes are objects with "vertices" and "faces" or "edges", or point sets with "points" (and "weights")'
)


@pytest.mark.parametrize(
    "kwargs,status,detail",
    [
        (dict(json=[]), 422, NOT_A_SHAPE),
        (
            dict(content=b"null", headers={"content-type": "application/json"}),
            422,
            NOT_A_SHAPE,
        ),
        (dict(json=3.0), 422, NOT_A_SHAPE),
        (
            dict(json={"vertices": [[0, 0, 1], [1, 0, 1], [0, 1, 1]], "faces": [[0, 1, 2], [0, 1]]}),
            422,
            "faces must be a rectangular array: its rows differ in length",
        ),
        (dict(json={**TRI, "name": {}}), 422, "name must be a string; got dict"),
        (dict(json={**TRI, "name": "x" * 300}), 422, "name is 300 characters long, more than the limit of 256"),
        (dict(json={**TRI, "name": "a\nb"}), 422, "name holds control characters (a name is one printable line)"),
        (
            dict(json={"vertices": [["0", "0", "1"], ["1", "0", "1"], ["0", "1", "1"]], "faces": [[0, 1, 2]]}),
            422,
            "vertices must hold numbers, not strings",
        ),
        (
            dict(json={"vertices": TRI["vertices"], "faces": [[True, False, True]]}),
            422,
            "faces must hold integer vertex indices, not booleans",
        ),
        (
            dict(content=b"[" * 100_000 + b"]" * 100_000, headers={"content-type": "application/json"}),
            400,
            "the body is not valid JSON: nested too deeply",
        ),
        (
            dict(files={"file": ("a.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"), "format": ("f", b"off")}),
            422,
            "the 'format' field is text, not a file",
        ),
        (
            dict(files={"file": ("a.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"), "name": ("n", b"x")}),
            422,
            "the 'name' field is text, not a file",
        ),
        (
            dict(
                files=[
                    ("file", ("a.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")),
                    ("file", ("b.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 1\n3 0 1 2\n")),
                ]
            ),
            422,
            "multipart uploads need exactly one 'file' field holding the shape file; got 2",
        ),
        (
            dict(
                files={
                    "file": (
                        "t.vtk",
                        b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS "
                        b"99999999999999999999999 float\n0 0 0\n",
                    )
                }
            ),
            422,
            None,
        ),
        (
            dict(
                files={
                    "file": (
                        "t.vtk",
                        b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 int\n"
                        b"0 0 0 1 0 0 0 99999999999999999999999 0\n",
                    )
                }
            ),
            422,
            None,
        ),
        # point sets that lie: coordinates and weights that are no numbers, too many rows,
        # a header that promises columns the rows do not hold, weights of the wrong count
        (dict(files={"file": ("p.csv", b"x,y,z\n0,0,nan\n1,1,1\n")}), 422, None),
        (dict(files={"file": ("p.csv", b"x,y,w\n0,0,1e400\n")}), 422, None),
        (
            dict(files={"file": ("p.csv", b"0,0\n" * 50_001)}),
            413,
            "the CSV data has 50001 rows, more than the limit of 50000 (CURRENTS_MAX_ELEMENTS)",
        ),
        (dict(files={"file": ("p.csv", b"x,y,z\n0,0\n")}), 422, None),
        (dict(json={"points": [[0, 0]] * 3, "weights": [1, 2]}), 422, None),
        (
            dict(json={"points": [[0, 0]] * 50_001}),
            413,
            "the point set has 50001 points, more than the limit of 50000 (CURRENTS_MAX_ELEMENTS)",
        ),
        (dict(files={"file": ("p.csv", b"\xff\xfe\x00garbage")}), 422, None),
    ],
)
def test_hostile_uploads_are_4xx_problems_and_store_nothing(client, kwargs, status, detail):
    before = _count(client)
    r = client.post("/shapes", **kwargs)
    body = assert_problem(r, status, detail)
    assert "Traceback" not in body["detail"] and len(body["detail"]) < 400
    assert _count(client) == before


def test_latin1_bytes_in_text_formats_are_read(client):
    off = "OFF\n# créé à Montréal\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".encode("latin-1")
    stl = (
        "solid façade\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\n"
        "endfacet\nendsolid façade\n"
    ).encode("latin-1")
    obj = "# créé\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".encode("latin-1")
    for name, data in (("a.off", off), ("a.stl", stl), ("a.obj", obj)):
        r = client.post("/shapes", files={"file": (name, data)})
        assert r.status_code in (200, 201), (name, r.text)
        assert r.json()["n_elements"] == 1


def test_a_glb_that_instances_one_mesh_many_times_is_refused_before_it_is_built(client):
    x, f = icosphere(4)  # 5,120 faces
    mesh = trimesh.Trimesh(x, f, process=False)
    scene = trimesh.Scene()
    for k in range(100):  # 512,000 faces once placed, from a file of one mesh
        scene.add_geometry(
            mesh,
            geom_name="ball",
            node_name=f"n{k}",
            transform=trimesh.transformations.translation_matrix([3.0 * k, 0, 0]),
        )
    data = scene.export(file_type="glb")
    assert len(data) < 300_000

    def peak_mb():
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
        return 0.0

    before = peak_mb()
    r = client.post("/shapes", files={"file": ("many.glb", data)})
    body = assert_problem(r, 413)
    assert body["detail"] == (
        "the GLB scene places 100 meshes with 512000 faces in all, more than the limit of 50000 (CURRENTS_MAX_ELEMENTS)"
    )
    assert peak_mb() - before < 200  # nothing was built


def test_a_large_mesh_is_refused_with_413(client):
    x, f = icosphere(6)  # 81,920 faces > 50,000
    r = client.post("/shapes", json={"vertices": x.tolist(), "faces": f.tolist()})
    assert_problem(
        r, 413, "the shape has 40962 vertices and 81920 elements, more than the limit of 50000 (CURRENTS_MAX_ELEMENTS)"
    )


@pytest.mark.parametrize("cursor", ["99999999999999999999", "-1", "x"])
def test_bad_cursors_are_422(client, cursor):
    for path in ("/shapes", "/jobs"):
        assert_problem(client.get(path, params={"cursor": cursor}), 422)


def test_405_says_what_is_allowed(client):
    r = client.put("/shapes")
    assert r.status_code == 405 and r.headers["content-type"] == PROBLEM
    assert set(r.headers["allow"].replace(" ", "").split(",")) == {"GET", "POST"}


def test_an_oversize_chunked_body_is_413_on_every_endpoint(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_upload_mb=0.01))) as c:

        def chunks():
            for _ in range(20):
                yield b" " * 1024

        for path in ("/shapes", "/distances", "/matrices"):
            r = c.post(path, content=chunks(), headers={"content-type": "application/json"})
            assert_problem(r, 413, startswith="the request body is larger than the limit of 0.01 MiB")


# ------------------------------------------------------------------ faults


def test_an_unexpected_error_is_a_500_problem_with_a_request_id_in_the_log(client, monkeypatch, caplog):
    def broken(*a, **k):
        raise RuntimeError("something nobody foresaw")

    monkeypatch.setattr(client.app.state.ctx.store, "list_records", broken)
    with caplog.at_level(logging.ERROR, logger="service.api"):
        r = client.get("/shapes")
    body = assert_problem(r, 500)
    assert body["request_id"] and body["request_id"] in body["detail"]
    assert any(body["request_id"] in rec.getMessage() for rec in caplog.records)
    assert "something nobody foresaw" not in body["detail"]


@pytest.mark.parametrize("message,status", [("database is locked", 503), ("database or disk is full", 507)])
def test_store_faults_answer_503_and_507(client, monkeypatch, message, status):
    def failing(*a, **k):
        raise sqlite3.OperationalError(message)

    monkeypatch.setattr(client.app.state.ctx.store, "add_shape", failing)
    r = client.post("/shapes", json=TRI)
    assert_problem(r, status)
    if status == 503:
        assert r.headers["retry-after"] == "5"


def test_a_full_disk_for_real(tmp_path):
    """A 2 MiB tmpfs as the data directory, when this process may mount one."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (not root, or no mount namespace)")
    try:
        with TestClient(create_app(Settings(data_dir=mnt))) as c:
            statuses = set()
            for k in range(200):
                x, f = icosphere(3)
                r = c.post("/shapes", json={"vertices": deform(x, 0.1, seed=k).tolist(), "faces": f.tolist()})
                statuses.add(r.status_code)
                if r.status_code == 507:
                    assert r.headers["content-type"] == PROBLEM
                    break
            assert 507 in statuses and statuses <= {201, 507}
            n = len(c.get("/shapes", params={"limit": 1000}).json()["shapes"])
            assert n > 0  # what was stored before the disk filled is whole
            assert c.get("/health").status_code == 200
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_the_runner_survives_a_store_that_fails_in_its_error_path(client, monkeypatch):
    ctx = client.app.state.ctx
    ids = [upload_arrays(client, deform(ellipse(20)[0], 0.2, seed=k), ellipse(20)[1])["id"] for k in range(3)]
    real = ctx.store.finish_job
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] <= 2:
            raise sqlite3.OperationalError("database is locked")
        return real(*a, **k)

    monkeypatch.setattr(ctx.store, "finish_job", flaky)
    bad = submit_matrix(ctx.jobs, ids + ["0" * 32], {"lengthscale": 0.3})
    job = wait(client, bad, timeout=30)
    assert job["status"] == "failed" and "no longer stored" in job["error"] and calls["n"] == 3
    good = client.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
    assert wait(client, good)["status"] == "succeeded"
    assert client.get("/health").json()["jobs"] == {"runner": "running", "queued": 0}


def test_a_dead_runner_is_restarted_and_a_failed_job_resumed(client):
    import threading

    ctx = client.app.state.ctx
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()
    ctx.jobs._threads["0"] = dead  # as if it had died
    assert client.get("/health").status_code == 200  # seen, restarted
    assert ctx.jobs._threads["0"].is_alive()
    x, e = ellipse(20)
    a = upload_arrays(client, x, e)["id"]
    b_shape = (deform(x, 0.2), e)
    b = upload_arrays(client, *b_shape)["id"]
    client.delete(f"/shapes/{b}")
    job = client.post("/matrices", json={"shapes": [a], "columns": [a], "metric": {"lengthscale": 0.3}}).json()
    assert wait(client, job["job_id"])["status"] == "succeeded"
    failed = submit_matrix(ctx.jobs, [a, b], {"lengthscale": 0.3})
    assert wait(client, failed)["status"] == "failed"
    assert_problem(client.post(f"/jobs/{job['job_id']}/resume"), 409)
    assert upload_arrays(client, *b_shape)["id"] == b  # the shape is back
    r = client.post(f"/jobs/{failed}/resume")
    assert r.status_code == 200 and r.json()["status"] in ("queued", "running", "succeeded")
    assert wait(client, failed)["status"] == "succeeded"
    assert np.shape(client.get(f"/jobs/{failed}/result").json()["squared_distances"]) == (2, 2)


# ------------------------------------------------------------------ one server per directory


def test_a_second_app_on_a_directory_in_use_is_refused(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))):
        with pytest.raises(CurrentsError, match=f"the data directory {tmp_path} is in use by another currents server"):
            with TestClient(create_app(Settings(data_dir=tmp_path))):
                pass
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:  # released at shutdown
        assert c.get("/health").status_code == 200


@pytest.mark.slow
def test_a_second_server_process_exits_at_once_naming_the_first(tmp_path):
    with Server(tmp_path, free_port()) as first:
        t0 = time.monotonic()
        out = serve_and_exit({}, tmp_path)
        assert out.returncode == 2 and time.monotonic() - t0 < 20
        assert (
            f"the data directory {tmp_path} is in use by another currents server (pid {first.proc.pid})" in out.stderr
        )
        assert "Traceback" not in out.stderr


def test_json_problem_bodies_are_json(client):
    r = client.post("/distances", content=b"{", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.headers["content-type"] == PROBLEM
    json.loads(r.text)
    assert isinstance(io.BytesIO(r.content).read(), bytes)


# ------------------------------------------------------------------ slow clients


@pytest.mark.slow
def test_slow_clients_are_closed_while_a_normal_one_is_served(tmp_path):
    import socket

    import httpx

    port = free_port()
    with Server(
        tmp_path, port, CURRENTS_HEADER_TIMEOUT="1", CURRENTS_BODY_TIMEOUT="1", CURRENTS_MAX_CONNECTIONS_PER_CLIENT="64"
    ) as server:  # all from 127.0.0.1
        stalled = []
        for _ in range(50):  # mid-header
            s = socket.create_connection(("127.0.0.1", port))
            s.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            stalled.append(s)
        body = socket.create_connection(("127.0.0.1", port))  # mid-body
        body.sendall(
            b"POST /shapes HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b'Content-Length: 1000\r\n\r\n{"vertices": '
        )
        t0 = time.monotonic()
        assert httpx.get(server.url + "/health", timeout=5).status_code == 200  # served meanwhile
        assert time.monotonic() - t0 < 1.0
        time.sleep(2.5)
        for s in stalled:
            s.settimeout(2)
            assert s.recv(100) == b""  # closed by the server
            s.close()
        body.settimeout(3)
        answer = body.recv(1000)
        assert answer.startswith(b"HTTP/1.1 408") and b"/problems/body-timeout" in answer
        body.close()
        assert httpx.get(server.url + "/shapes", timeout=5).status_code == 200


def test_a_store_quota_answers_507(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_store_mb=0.3))) as c:
        statuses = []
        for k in range(40):
            x, f = icosphere(3)
            statuses.append(
                c.post("/shapes", json={"vertices": deform(x, 0.1, seed=k).tolist(), "faces": f.tolist()}).status_code
            )
            if statuses[-1] == 507:
                break
        assert statuses[0] == 201 and statuses[-1] == 507
        assert_problem(c.post("/shapes", json=TRI), 507, startswith="the store holds")
        assert c.get("/shapes").status_code == 200


def test_the_runner_outlasts_a_store_locked_longer_than_its_timeout(tmp_path, caplog):
    """Another process's write lock held for 3 s while a job writes its tiles, the store's
    timeout 0.2 s: the job goes on once the lock goes, from its stored tiles, and ends with
    the same matrix as without the lock; the runner and /health stay up meanwhile."""
    x, f = icosphere(2)
    shapes = [(deform(x, 0.2, seed=k), f) for k in range(12)]
    results = []
    caplog.set_level(logging.WARNING, logger="service.jobs.runner")
    for locked in (True, False):
        path = tmp_path / str(locked)
        with TestClient(create_app(Settings(data_dir=path, store_timeout=0.2, tile_evaluations=1000))) as c:
            ids = [upload_arrays(c, *s)["id"] for s in shapes]
            blocker = sqlite3.connect(path / "currents.sqlite3", isolation_level=None)
            job_id = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
            if locked:
                blocker.execute("BEGIN EXCLUSIVE")
                time.sleep(3.0)
                assert c.app.state.ctx.jobs.alive()
                blocker.execute("COMMIT")
            blocker.close()
            assert wait(c, job_id, timeout=120)["status"] == "succeeded"
            results.append(c.get(f"/jobs/{job_id}/result").json()["squared_distances"])
            assert c.get("/health").json()["status"] == "ok"
    assert results[0] == results[1]
    assert any("the store is locked, trying again" in r.getMessage() for r in caplog.records)
