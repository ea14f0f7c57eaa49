"""Input that once gave a 500: lying PLY corner counts, the embedding of a 1 x 1 matrix; and
an unexpected error that is answered on a connection that stays open."""

import http.client
import json
import struct
import threading
import time

import pytest
import uvicorn
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from factories import ellipse
from helpers import assert_problem, free_port, upload_arrays, wait

PLY_HEAD = (
    "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n"
)


def binary_ply(counts, count_type="char", fmt="b"):
    head = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(counts)}\nproperty list {count_type} int vertex_indices\nend_header\n"
    ).encode()
    body = struct.pack("<12f", 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1)
    for c in counts:
        body += struct.pack("<" + fmt, c) + struct.pack("<3i", 0, 1, 3)
    return head + body


@pytest.mark.parametrize("count", ["-1", "-3", "2147483647", "1000000000", "nan", "4000000000", "3.7", "1e30", "2"])
def test_an_ascii_ply_face_with_a_lying_corner_count_is_refused(client, count):
    r = client.post("/shapes", files={"file": ("lie.ply", (PLY_HEAD + f"{count} 0 1 3\n").encode())})
    detail = assert_problem(r, 422)["detail"]
    assert "face 1 has a corner count of" in detail and "a face has from 3 to 65536 corners" in detail, detail
    assert client.get("/shapes").json()["shapes"] == []


@pytest.mark.parametrize("index", ["0.5", "1.5", "nan"])
def test_an_ascii_ply_face_index_that_is_no_integer_is_refused(client, index):
    r = client.post("/shapes", files={"file": ("lie.ply", (PLY_HEAD + f"3 0 {index} 3\n").encode())})
    assert "a face index is not an integer" in assert_problem(r, 422)["detail"]


def test_an_ascii_ply_whose_count_runs_past_the_body_is_cut_short(client):
    r = client.post("/shapes", files={"file": ("lie.ply", (PLY_HEAD + "255 0 1 3\n").encode())})
    assert "the file is cut short" in assert_problem(r, 422)["detail"]


@pytest.mark.parametrize(
    "counts, count_type, fmt, face",
    [
        ([3, -7], "char", "b", 1),
        ([-1, 3], "char", "b", 0),
        ([3, 2**31 - 1], "int", "i", 1),
        ([10**9], "int", "i", 0),
        ([3, 2], "uchar", "B", 1),
    ],
)
def test_a_binary_ply_face_with_a_lying_corner_count_is_refused(client, counts, count_type, fmt, face):
    r = client.post("/shapes", files={"file": ("lie.ply", binary_ply(counts, count_type, fmt))})
    assert f"face {face} has a corner count of {counts[face]}" in assert_problem(r, 422)["detail"]
    assert client.get("/shapes").json()["shapes"] == []


def test_polygons_of_several_sizes_are_still_read(client):
    body = PLY_HEAD.replace("element face 2", "element face 3") + "4 0 1 3 2\n3 1 2 3\n"
    rec = client.post("/shapes", files={"file": ("ok.ply", body.encode())}).json()
    assert rec["n_elements"] == 4  # a triangle, a quad's two, a triangle


def test_the_embedding_of_one_shape_has_two_coordinates(client):
    x, e = ellipse(20)
    a = upload_arrays(client, x, e)["id"]
    job = client.post("/matrices", json={"shapes": [a], "metric": {"lengthscale": 0.3}}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    emb = client.get(f"/jobs/{job}/embedding").json()
    assert emb["coordinates"] == [[0.0, 0.0]] and emb["stress"] == 0.0
    png = client.get(f"/jobs/{job}/embedding.png")
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")


def test_an_unexpected_error_is_a_500_problem_on_a_connection_that_stays_open(tmp_path):
    app = create_app(Settings(data_dir=tmp_path))

    @app.get("/boom", include_in_schema=False)
    def boom():
        raise ZeroDivisionError("a bug")

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="critical"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/boom")
        r = conn.getresponse()
        body = json.loads(r.read())
        assert r.status == 500 and r.getheader("content-type") == "application/problem+json"
        assert body["type"] == "/problems/internal-error" and len(body["request_id"]) == 16
        conn.request("GET", "/health")  # the same connection
        r = conn.getresponse()
        assert r.status == 200 and json.loads(r.read())["status"] == "ok"
        conn.close()
    finally:
        server.should_exit = True
        thread.join(30)


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        yield c


@pytest.mark.parametrize(
    "metric, detail",
    [
        ({"lengthscale": 1e-150}, "more than double precision can square (2e+140): use a larger lengthscale"),
        ({"lengthscale": 1e-150, "precision": "single"}, "more than double precision can square"),
        ({"lengthscale": 1e-20, "precision": "single"}, "single precision can square (2e+17): use precision double or"),
    ],
)
def test_a_matrix_no_precision_can_compute_is_refused_at_once(client, metric, detail):
    """As /distances answers (once accepted, to fail later with advice to use 'auto' to a
    request that was auto)."""
    x, e = ellipse(20)
    ids = [upload_arrays(client, x, e)["id"], upload_arrays(client, 2 * x, e)["id"]]
    r = client.post("/matrices", json={"shapes": ids, "metric": metric})
    assert detail in assert_problem(r, 422)["detail"]
    assert client.get("/jobs").json()["jobs"] == []
    d = client.post("/distances", json={"source": ids[0], "target": ids[1], "metric": metric})
    assert detail in assert_problem(d, 422)["detail"]  # the same advice (the size from other points)


def test_an_auto_matrix_whose_single_pass_cannot_square_runs_in_double(client):
    x, e = ellipse(20)
    ids = [upload_arrays(client, x, e)["id"], upload_arrays(client, 2 * x, e)["id"]]
    metric = {"lengthscale": 1e-20}
    job = client.post("/matrices", json={"shapes": ids, "metric": metric}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    d = client.post("/distances", json={"source": ids[0], "target": ids[1], "metric": metric}).json()
    assert client.get(f"/jobs/{job}/result").json()["squared_distances"][0][1] == d["squared_distance"]


OFF_BODY = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n"


@pytest.mark.parametrize(
    "text, detail",
    [
        ("OFF\n999999 1 0\n" + OFF_BODY + "3 0 1 2\n", "the body holds 5 vertices: the file is cut short"),
        ("OFF\n4 2 0\n" + OFF_BODY + "3 0 1 2\n", "the body holds 4 and 1: the file is cut short"),
        ("OFF\n4 1 0\n" + OFF_BODY + "3 0 0.5 2\n", "face 0 has the vertex index '0.5'"),
        ("OFF\n4 1 0\n" + OFF_BODY + "3 0 1.5 2\n", "face 0 has the vertex index '1.5'"),
        ("OFF\n4 1 0\n" + OFF_BODY + "3 0 nan 2\n", "face 0 has the vertex index 'nan'"),
        ("OFF\n4 1 0\n" + OFF_BODY + "3 0 -1 2\n", "face 0 has the vertex index '-1'"),
        ("OFF\n4 1 0\n" + OFF_BODY + "-1 0 1 2\n", "face 0 has a corner count of '-1'"),
        ("OFF\n4 1 0\n" + OFF_BODY + "7 0 1 2\n", "face 0 announces 7 corners and lists 3"),
        ("OFF\n4 1 0\n" + OFF_BODY + "3 0 1 2\n3 0 1 3\n", "more records than the header's 4 vertices and 1 faces"),
        ("OFF\n4.5 1 0\n" + OFF_BODY + "3 0 1 2\n", "the vertex count '4.5' is not a whole number"),
        ("OFF\n4 1 0\n0 0 0\n1 0 x\n0 1 0\n0 0 1\n3 0 1 2\n", "vertex 1's coordinates '1 0 x' are not all numbers"),
        ("OFF BINARY\n", "binary OFF is not read"),
    ],
)
def test_an_off_file_that_lies_is_refused(client, text, detail):
    r = client.post("/shapes", files={"file": ("lie.off", text.encode())})
    assert detail in assert_problem(r, 422)["detail"]
    assert client.get("/shapes").json()["shapes"] == []


def test_off_variants_and_their_extra_columns_are_read(client):
    coff = "COFF 4 2 0\n0 0 0 255 0 0 255\n1 0 0 255 0 0 255\n0 1 0 0 0 0 255\n0 0 1 0 0 0 255\n"
    coff += "# faces, one with a colour\n3 0 1 2\n4 0 1 3 2 1.0 0.0 0.0\n"
    rec = client.post("/shapes", files={"file": ("c.off", coff.encode())}).json()
    assert rec["n_vertices"] == 4 and rec["n_elements"] == 3
