"""Access control: API keys (Bearer), shapes and jobs that belong to the key that made them,
administrators, allowed Host headers, no change from a cross-site page, CORS off by default."""

import hashlib

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from factories import deform, ellipse
from helpers import PROBLEM, assert_problem

A, B, ADMIN = "key-of-alice", "key-of-bob", "key-of-the-admin"


@pytest.fixture()
def app(tmp_path):
    keys = tmp_path / "keys.txt"
    keys.write_text(f"# digests of the users' keys\n{hashlib.sha256(B.encode()).hexdigest()}\n")
    settings = Settings(data_dir=tmp_path / "store", api_keys=A, api_keys_file=keys, admin_keys=ADMIN)
    with TestClient(create_app(settings)) as c:
        yield c


def auth(key):
    return {"Authorization": f"Bearer {key}"}


def curve(seed=0):
    x, e = ellipse(20)
    return {"vertices": deform(x, 0.2, seed=seed).tolist(), "edges": e.tolist()}


def test_without_a_key_only_health_and_the_docs_answer(app):
    for method, path in (("get", "/shapes"), ("post", "/shapes"), ("get", "/jobs"), ("post", "/distances")):
        r = getattr(app, method)(path)
        body = assert_problem(r, 401, "this service needs an API key: send Authorization: Bearer <key>")
        assert r.headers["www-authenticate"].startswith("Bearer") and body["type"] == "/problems/unauthorized"
    assert_problem(app.get("/shapes", headers=auth("not-a-key")), 401)
    assert app.get("/health").status_code == 200
    assert app.get("/docs").status_code == 200 and app.get("/openapi.json").status_code == 200


def test_keys_isolate_two_users_shapes_and_jobs(app):
    a1 = app.post("/shapes", json={**curve(1), "name": "alice-1"}, headers=auth(A)).json()
    a2 = app.post("/shapes", json=curve(2), headers=auth(A)).json()["id"]
    assert app.get("/shapes", headers=auth(B)).json()["shapes"] == []
    assert_problem(app.get(f"/shapes/{a1['id']}", headers=auth(B)), 404, f"no shape with id {a1['id']!r}")
    assert_problem(app.get(f"/shapes/{a1['id']}/geometry", headers=auth(B)), 404)
    assert_problem(app.delete(f"/shapes/{a1['id']}", headers=auth(B)), 404)
    metric = {"lengthscale": 0.5}
    assert_problem(
        app.post("/distances", json={"source": a1["id"], "target": a2, "metric": metric}, headers=auth(B)), 404
    )
    assert_problem(app.post("/matrices", json={"shapes": [a1["id"], a2], "metric": metric}, headers=auth(B)), 404)
    # the same geometry under Bob's key: his shape too, computed once, his own labels
    b1 = app.post("/shapes", json={**curve(1), "name": "bob-1"}, headers=auth(B))
    assert b1.status_code == 201 and b1.json()["id"] == a1["id"] and b1.json()["names"] == ["bob-1"]
    assert app.get(f"/shapes/{a1['id']}", headers=auth(A)).json()["names"] == ["alice-1"]
    job = app.post("/matrices", json={"shapes": [a1["id"], a2], "metric": metric}, headers=auth(A)).json()
    jid = job["job_id"]
    assert wait_for(app, jid, A)["status"] == "succeeded"
    for method, path in (
        ("get", f"/jobs/{jid}"),
        ("get", f"/jobs/{jid}/result"),
        ("delete", f"/jobs/{jid}"),
        ("post", f"/jobs/{jid}/resume"),
    ):
        assert_problem(getattr(app, method)(path, headers=auth(B)), 404, f"no job with id {jid!r}")
    assert app.get("/jobs", headers=auth(B)).json()["jobs"] == []
    assert [j["job_id"] for j in app.get("/jobs", headers=auth(A)).json()["jobs"]] == [jid]
    # Alice lets go of the shape: Bob keeps his
    assert app.delete(f"/shapes/{a1['id']}", headers=auth(A)).status_code == 204
    assert_problem(app.get(f"/shapes/{a1['id']}", headers=auth(A)), 404)
    assert app.get(f"/shapes/{a1['id']}", headers=auth(B)).status_code == 200
    # the administrator sees everyone's
    ids = {s["id"] for s in app.get("/shapes", headers=auth(ADMIN)).json()["shapes"]}
    assert ids == {a1["id"], a2}
    assert app.get(f"/jobs/{jid}", headers=auth(ADMIN)).status_code == 200


def wait_for(app, job_id, key):
    import time

    for _ in range(500):
        job = app.get(f"/jobs/{job_id}", headers=auth(key)).json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.02)
    raise AssertionError(job)


def test_host_headers_that_are_not_ours_are_refused(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        r = c.get("/shapes", headers={"host": "evil.example:8000"})
        assert_problem(
            r, 400, "the Host header 'evil.example:8000' is not one this service answers to (CURRENTS_ALLOWED_HOSTS)"
        )
        assert c.get("/shapes", headers={"host": "127.0.0.1:8000"}).status_code == 200
        assert c.get("/shapes", headers={"host": "localhost"}).status_code == 200


def test_a_cross_site_form_changes_nothing(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        off = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
        r = c.post("/shapes", files={"file": ("a.off", off)}, headers={"origin": "http://evil.example"})
        assert_problem(r, 403, "a request from another site's page may not change anything here")
        r = c.post("/shapes", files={"file": ("a.off", off)}, headers={"sec-fetch-site": "cross-site"})
        assert_problem(r, 403)
        assert c.get("/shapes").json()["shapes"] == []
        same = c.post("/shapes", files={"file": ("a.off", off)}, headers={"origin": "http://testserver"})
        assert same.status_code == 201
        assert c.post("/shapes", files={"file": ("a.off", off)}).status_code == 200  # curl: no Origin


def test_cors_is_off_unless_configured(tmp_path):
    pre = {"origin": "http://lab.example", "access-control-request-method": "POST"}
    with TestClient(create_app(Settings(data_dir=tmp_path / "a"))) as c:
        assert "access-control-allow-origin" not in c.options("/distances", headers=pre).headers
    with TestClient(create_app(Settings(data_dir=tmp_path / "b", cors_origins="http://lab.example"))) as c:
        assert c.options("/distances", headers=pre).headers["access-control-allow-origin"] == "http://lab.example"
    assert PROBLEM


def test_the_openapi_document_names_the_key_and_its_401(app):
    doc = app.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["apiKey"]["scheme"] == "bearer"
    for path, ops in doc["paths"].items():
        for op in ops.values():
            if path == "/health":
                assert "security" not in op and "401" not in op["responses"]
            else:
                assert op["security"] == [{"apiKey": []}, {}] and "401" in op["responses"], (path, op["operationId"])
