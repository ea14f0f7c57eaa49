"""Two tenants over shared geometry: the same content uploaded by two owners is stored once,
but every name, label, title and time a caller sees is its own (an adversarial review found
the first uploader's name in the second's geometry, matrices, pictures and registrations)."""

import io
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.interfaces import plots
from service.settings import Settings

import helpers
from factories import deform, ellipse
from helpers import assert_problem, endless_registration

A, B, ADMIN = "key-of-alice", "key-of-bob", "key-of-the-admin"
SECRET = "B-secret"


def auth(key):
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture()
def app(tmp_path):
    settings = Settings(data_dir=tmp_path / "store", api_keys=f"{A},{B}", admin_keys=ADMIN)
    with TestClient(create_app(settings)) as c:
        yield c


def curve(seed):
    x, e = ellipse(24)
    return {"vertices": deform(x, 0.2, seed=seed).tolist(), "edges": e.tolist()}


def wait(app, job_id, key):
    return helpers.wait(app, job_id, headers=auth(key))


def shared(app):
    """Bob uploads two curves with secret names; Alice then uploads the first under her own
    name and the second with none, and a third curve of her own. Her ids: (x, y, z)."""
    bx = app.post("/shapes", json={**curve(1), "name": SECRET}, headers=auth(B)).json()
    by = app.post("/shapes", json={**curve(2), "name": SECRET + "-2"}, headers=auth(B)).json()
    time.sleep(0.01)  # the upload times differ
    ax = app.post("/shapes", json={**curve(1), "name": "A-name"}, headers=auth(A))
    ay = app.post("/shapes", json=curve(2), headers=auth(A))
    az = app.post("/shapes", json={**curve(3), "name": "A-three"}, headers=auth(A)).json()
    assert ax.status_code == ay.status_code == 201 and ax.json()["id"] == bx["id"] and ay.json()["id"] == by["id"]
    return bx, by, ax.json(), ay.json(), az


def test_a_record_holds_the_callers_names_and_upload_time(app):
    bx, by, ax, ay, _ = shared(app)
    assert ax["name"] == "A-name" and ax["names"] == ["A-name"]
    assert ay["name"] is None and ay["names"] == []  # not Bob's name for it
    assert ax["created_at"] > bx["created_at"] and ay["created_at"] > by["created_at"]
    listed = {s["id"]: s for s in app.get("/shapes", headers=auth(A)).json()["shapes"]}
    assert listed[ax["id"]] == ax and listed[ay["id"]] == ay
    assert app.get(f"/shapes/{bx['id']}", headers=auth(B)).json()["created_at"] == bx["created_at"]
    assert SECRET not in app.get("/shapes", headers=auth(A)).text


def test_geometry_downloads_carry_the_callers_name(app):
    bx, _, ax, ay, _ = shared(app)
    for fmt in ("json", "vtk"):
        for sid in (ax["id"], ay["id"]):
            r = app.get(f"/shapes/{sid}/geometry", params={"format": fmt}, headers=auth(A))
            assert r.status_code == 200 and SECRET not in r.text
    assert app.get(f"/shapes/{ax['id']}/geometry", headers=auth(A)).json()["name"] == "A-name"
    assert app.get(f"/shapes/{ay['id']}/geometry", headers=auth(A)).json()["name"] is None
    assert app.get(f"/shapes/{bx['id']}/geometry", headers=auth(B)).json()["name"] == SECRET
    vtk = app.get(f"/shapes/{ax['id']}/geometry", params={"format": "vtk"}, headers=auth(A)).text
    assert vtk.splitlines()[1] == "A-name"
    # Bob lets go of his copy: Alice's is still hers, named by her alone
    assert app.delete(f"/shapes/{bx['id']}", headers=auth(B)).status_code == 204
    assert app.get(f"/shapes/{ax['id']}/geometry", headers=auth(A)).json()["name"] == "A-name"
    assert_problem(app.get(f"/shapes/{bx['id']}", headers=auth(B)), 404)


def test_matrix_results_and_pictures_carry_the_owners_labels(app):
    _, _, ax, ay, az = shared(app)
    ids = [ax["id"], ay["id"], az["id"]]
    job = app.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.5}}, headers=auth(A)).json()
    assert wait(app, job["job_id"], A)["status"] == "succeeded"
    base = f"/jobs/{job['job_id']}"
    res = app.get(f"{base}/result", headers=auth(A)).json()
    mine = ["A-name", ay["id"], "A-three"]
    assert res["row_labels"] == res["column_labels"] == mine
    for fmt in ("csv", "npz"):
        body = app.get(f"{base}/result", params={"format": fmt}, headers=auth(A)).content
        assert SECRET.encode() not in body
    npz = np.load(io.BytesIO(app.get(f"{base}/result", params={"format": "npz"}, headers=auth(A)).content))
    assert list(npz["row_labels"]) == mine
    assert app.get(f"{base}/embedding", headers=auth(A)).json()["labels"] == mine
    # the pictures: the same bytes as drawn with Alice's labels alone
    d2 = np.array(res["squared_distances"])
    assert app.get(f"{base}/heatmap.png", headers=auth(A)).content == plots.heatmap(d2, mine, mine)
    assert app.get(f"{base}/embedding.png", headers=auth(A)).content == plots.embedding(d2, mine)[0]
    # an administrator reading the job sees the labels of the job's owner
    assert app.get(f"{base}/result", headers=auth(ADMIN)).json()["row_labels"] == mine


def test_gradient_pictures_and_registrations_carry_the_callers_name(app):
    bx, by, ax, ay, _ = shared(app)
    req = {"source": ax["id"], "target": ay["id"], "metric": {"lengthscale": 0.5}}
    png = app.post("/distances/gradient.png", json=req, headers=auth(A))
    d = app.post("/distances", json={**req, "gradient": "source"}, headers=auth(A)).json()
    x = np.array(curve(1)["vertices"])
    target = (np.array(curve(2)["vertices"]), np.array(curve(2)["edges"]))
    expected = plots.gradient(
        x,
        np.array(curve(1)["edges"]),
        np.array(d["source_gradient"]),
        title="|d d^2 / d x| of A-name",
        target=target,
        views=3,
    )
    assert png.status_code == 200 and png.content == expected
    body = {**req, "deformation": {"lengthscale": 1.0}, "max_iterations": 2, "store_result": True}
    job = app.post("/registrations", json=body, headers=auth(A)).json()["job_id"]
    assert wait(app, job, A)["status"] == "succeeded"
    out = app.get(f"/jobs/{job}/result", headers=auth(A)).json()
    assert app.get(f"/shapes/{out['shape_id']}", headers=auth(A)).json()["name"] == "A-name-registered"
    assert_problem(app.get(f"/shapes/{out['shape_id']}", headers=auth(B)), 404)


def test_a_store_of_the_earlier_layout_keeps_its_names_and_times(tmp_path):
    """A store written before owners had their own times: the names move to the labels, each
    hold gets the shape's time, and the content row names nobody."""
    import sqlite3

    from service.store.database import Store

    store = Store(tmp_path)
    conn = sqlite3.connect(tmp_path / "currents.sqlite3")
    x = curve(5)
    from service.domain import geometry
    from service.domain.shapes import from_arrays

    shape = from_arrays(np.array(x["vertices"]), edges=np.array(x["edges"]), name="old-name")
    rec, _ = store.add_shape(shape, geometry.all_representations(shape), "")
    store.close()
    with conn:
        conn.execute("UPDATE shapes SET name = 'old-name', created_at = '2020-01-01T00:00:00.000+00:00'")
        conn.execute("DELETE FROM shape_labels")
        conn.execute("UPDATE shape_owners SET created_at = NULL")
        conn.execute("PRAGMA user_version = 0")  # as every store written before versions were kept
    conn.close()
    store = Store(tmp_path)
    got = store.get_record(rec["id"], "")
    assert got["names"] == ["old-name"] and got["created_at"] == "2020-01-01T00:00:00.000+00:00"
    assert store.load_shape(rec["id"]).name is None
    store.close()


def test_one_key_cannot_fill_the_job_queue(tmp_path):
    settings = Settings(data_dir=tmp_path / "store", api_keys=f"{A},{B}", max_jobs_per_owner=3)
    with TestClient(create_app(settings)) as c:
        a = c.post("/shapes", json=curve(1), headers=auth(A)).json()["id"]
        b = c.post("/shapes", json=curve(2), headers=auth(A)).json()["id"]
        body = endless_registration(a, b)
        jobs = [c.post("/registrations", json=body, headers=auth(A)).json()["job_id"] for _ in range(3)]
        r = c.post("/registrations", json=body, headers=auth(A))
        problem = assert_problem(r, 429)
        assert "(CURRENTS_MAX_JOBS_PER_OWNER = 3)" in problem["detail"] and r.headers["retry-after"] == "10"
        m = c.post("/matrices", json={"shapes": [a, b], "metric": {"lengthscale": 0.3}}, headers=auth(A))
        assert_problem(m, 429)
        # another key is not held back by it
        ba = c.post("/shapes", json=curve(1), headers=auth(B)).json()["id"]
        assert (
            c.post("/matrices", json={"shapes": [ba], "metric": {"lengthscale": 0.3}}, headers=auth(B)).status_code
            == 202
        )
        for job in jobs:  # cancelled: room again
            c.delete(f"/jobs/{job}", headers=auth(A))
        assert (
            c.post("/matrices", json={"shapes": [a, b], "metric": {"lengthscale": 0.3}}, headers=auth(A)).status_code
            == 202
        )
