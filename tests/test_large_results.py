"""Small requests, large results: a matrix is admitted by its entries as well as its pairs
(repeated ids make a 200 KB request a 6,000 x 6,000 result), and a result is written as it
is sent, a few rows at a time, never whole in memory."""

import csv
import io
import json
import tracemalloc

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.domain.results import LabelledMatrix
from service.settings import Settings

from factories import deform, ellipse
from helpers import assert_problem, upload_arrays, wait


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_matrix_cells=250_000))) as c:
        yield c


def two(client):
    x, e = ellipse(20)
    return upload_arrays(client, x, e, "one")["id"], upload_arrays(client, deform(x, 0.2), e, "two")["id"]


def test_a_matrix_over_the_entry_limit_is_refused_at_once(client):
    a, b = two(client)
    ids = [a, b] * 3000  # 6,000 rows of two shapes: three pairs to compute, 36 million entries
    problem = assert_problem(client.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}), 413)
    assert "a 6000 x 6000 matrix has 36,000,000 entries, more than the limit of 250,000" in problem["detail"]
    assert problem["estimate_cells"] == 36_000_000 and client.get("/jobs").json()["jobs"] == []
    r = client.post("/matrices", json={"shapes": [a] * 100, "columns": ids, "metric": {"lengthscale": 0.3}})
    assert_problem(r, 413)


def test_a_large_result_streams_the_same_answer_in_every_format(client):
    a, b = two(client)
    ids = [a, b] * 250  # 500 x 500: at the limit
    job = client.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    small = client.post("/matrices", json={"shapes": [a, b], "metric": {"lengthscale": 0.3}}).json()["job_id"]
    wait(client, small)
    ref = np.array(client.get(f"/jobs/{small}/result").json()["squared_distances"])
    expect = np.tile(ref, (250, 250))
    res = client.get(f"/jobs/{job}/result")
    assert res.headers["content-type"] == "application/json"
    body = res.json()
    assert np.array_equal(body["squared_distances"], expect) and body["row_labels"][:3] == ["one", "two", "one"]
    assert np.allclose(body["distances"], np.sqrt(np.maximum(expect, 0))) and body["partial"] is False
    npz = np.load(io.BytesIO(client.get(f"/jobs/{job}/result", params={"format": "npz"}).content))
    assert np.array_equal(npz["squared_distances"], expect) and list(npz["rows"]) == ids
    npy = np.load(io.BytesIO(client.get(f"/jobs/{job}/result", params={"format": "npy"}).content))
    assert np.array_equal(npy, expect)
    rows = list(csv.reader(io.StringIO(client.get(f"/jobs/{job}/result", params={"format": "csv"}).text)))
    assert len(rows) == 501 and [float(v) for v in rows[2][1:]] == expect[1].tolist()


def test_streaming_a_result_holds_a_few_rows_of_its_text():
    n = 600
    d2 = np.random.default_rng(0).uniform(0, 10, size=(n, n))
    ids, labels = [f"{k:032x}" for k in range(n)], [f"shape {k}" for k in range(n)]
    m = LabelledMatrix(d2, d2 * 1e-12, ids, ids, labels, labels, {"metric": "currents"})
    for fmt in ("json", "csv", "npz"):
        tracemalloc.start()
        try:
            size = largest = 0
            for part in m.stream(fmt):
                size += len(part)
                largest = max(largest, len(part))
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert size > 2**22 and largest < 2**20 and peak < 8 * 2**20, (fmt, size, largest, peak)
    text = b"".join(m.stream("json"))
    assert json.loads(text)["squared_distances"][7] == d2[7].tolist()


def test_csv_labels_that_a_spreadsheet_would_run_are_quoted():
    m = LabelledMatrix(
        np.zeros((2, 2)), np.zeros((2, 2)), ["a", "b"], ["a", "b"], ["=HYPERLINK(1)", "@sum"], ["+1", "-x | fine"], {}
    )
    rows = list(csv.reader(io.StringIO(m.encode("csv").decode())))
    assert rows[0] == ["label", "'+1", "'-x | fine"] and [r[0] for r in rows[1:]] == ["'=HYPERLINK(1)", "'@sum"]
