"""The HTTP API through TestClient: every endpoint and every error."""

import json

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute import engine
from service.domain import geometry
from service.formats.readers import read_shape
from service.settings import Settings

from factories import deform, disk2d, ellipse, helix, icosphere, shape, write_vtk
from helpers import assert_problem, upload_arrays


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("store")))
    with TestClient(app) as c:
        yield c


def ctx(client):
    return client.app.state.ctx


# ------------------------------------------------------------------ shapes


def test_json_upload_and_reupload_give_the_same_id(client):
    x, f = icosphere(1)
    r = client.post("/shapes", json={"vertices": x.tolist(), "faces": f.tolist(), "name": "ico"})
    assert r.status_code == 201
    rec = r.json()
    assert rec["kind"] == "surface" and rec["dim"] == 3 and rec["n_vertices"] == len(x)
    assert rec["n_elements"] == len(f) and rec["dropped_elements"] == 0 and rec["name"] == "ico"
    assert r.headers["location"] == f"/shapes/{rec['id']}"
    again = client.post("/shapes", json={"vertices": x.tolist(), "faces": f.tolist(), "name": "other"})
    assert again.status_code == 200 and again.json()["id"] == rec["id"]
    # the same geometry under another name: one shape, both labels, the first name first
    assert again.json() == dict(rec, names=["ico", "other"])
    assert client.get(f"/shapes/{rec['id']}").json() == again.json()


UPLOAD_FORMATS = ["ply", "obj", "stl", "off", "glb", "vtk", "json"]


@pytest.mark.parametrize("fmt", UPLOAD_FORMATS)
def test_multipart_upload_in_every_format(client, fmt, tmp_path):
    x, f = icosphere(1)
    # a geometry of its own per format (hash(fmt) changes with each process: two could collide)
    x = deform(x, 0.05, seed=UPLOAD_FORMATS.index(fmt))
    if fmt == "vtk":
        data = write_vtk(tmp_path / "s.vtk", x, f.tolist(), binary=True).read_bytes()
    elif fmt == "json":
        data = json.dumps({"vertices": x.tolist(), "faces": f.tolist()}).encode()
    else:
        data = trimesh.Trimesh(x, f, process=False).export(file_type=fmt)
        data = data.encode() if isinstance(data, str) else data
    r = client.post("/shapes", files={"file": (f"mesh.{fmt}", data)})
    assert r.status_code == 201, r.text
    rec = r.json()
    assert (rec["kind"], rec["dim"], rec["n_elements"], rec["name"]) == ("surface", 3, len(f), f"mesh.{fmt}")
    assert rec["n_vertices"] == read_shape(data, fmt).n_vertices
    # the format field overrides the file name; the name field the label
    r = client.post("/shapes", files={"file": ("upload.bin", data)}, data={"format": fmt, "name": "n"})
    assert r.status_code == 200 and r.json()["id"] == rec["id"]


def test_curves_upload_as_2d(client, tmp_path):
    x, e = ellipse(20)
    data = write_vtk(tmp_path / "c.vtk", x, e.tolist()).read_bytes()
    rec = client.post("/shapes", files={"file": ("c.vtk", data)}).json()
    assert (rec["kind"], rec["dim"], rec["n_vertices"], rec["n_elements"]) == ("curve", 2, 20, 20)


@pytest.mark.parametrize(
    "kwargs,status,detail",
    [
        (
            dict(
                content=b'{"vertices": [[0, 0, 0], [1, 0, 0], [NaN, 1, 0]], "faces": [[0, 1, 2]]}',
                headers={"content-type": "application/json"},
            ),
            422,
            None,
        ),
        (
            dict(json={"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 5]]}),
            422,
            "face 0 refers to vertex 5, but there are only 3 vertices (indices start at 0)",
        ),
        (
            dict(json={"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, -1, 2]]}),
            422,
            "face 0 has a negative vertex index -1",
        ),
        (
            dict(json={"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]], "edges": [[0, 1]]}),
            422,
            "the shape has both faces and edges: give a surface (faces) or a curve (edges), not both",
        ),
        (dict(json={"vertices": [], "faces": []}), 422, "vertices must be an (n, 2) or (n, 3) array, got shape (0,)"),
        (dict(json={"vertices": [[0, 0, 0]]}), 422, "the shape has no faces and no edges"),
        (
            dict(json={"vertices": [[0, 0, 0, 1]] * 3, "faces": [[0, 1, 2]]}),
            422,
            "vertices must be an (n, 2) or (n, 3) array, got shape (3, 4)",
        ),
        (
            dict(files={"file": ("a.xyz", b"1 2 3")}),
            415,
            "unknown format 'xyz': expected one of ply, obj, stl, off, glb, vtk, json, csv",
        ),
        (
            dict(files={"file": ("a.vtk", b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\n")}),
            422,
            "VTK: the file has no POINTS section",
        ),
        (dict(files={"file": ("a.off", b"")}), 422, "the file is empty"),
        (
            dict(files={"other": ("a.off", b"OFF")}),
            422,
            "multipart uploads need exactly one 'file' field holding the shape file",
        ),
        (dict(content=b"{nope", headers={"content-type": "application/json"}), 400, None),
        (
            dict(content=b"x", headers={"content-type": "text/plain"}),
            415,
            "send multipart/form-data with a 'file' field, or application/json; got 'text/plain'",
        ),
    ],
)
def test_bad_uploads_are_4xx_problems_and_store_nothing(client, kwargs, status, detail):
    before = ctx(client).store.list_records(limit=1000)[0]
    body = assert_problem(client.post("/shapes", **kwargs), status, detail)
    if detail is None and status == 422:
        assert body["detail"] == "vertex 2 has a non-finite coordinate (NaN or infinity)"
    assert ctx(client).store.list_records(limit=1000)[0] == before


def test_a_failure_while_writing_leaves_nothing_behind(client, monkeypatch):
    import service.store.shapes as store_module

    calls = {"n": 0}
    real = store_module._blob

    def failing(a):
        calls["n"] += 1
        if calls["n"] == 4:  # after the shape row was inserted, inside the transaction
            raise OSError("disk full")
        return real(a)

    monkeypatch.setattr(store_module, "_blob", failing)
    x, f = helix(12)
    with pytest.raises(OSError):
        s = shape(x, f)
        ctx(client).store.add_shape(s, geometry.all_representations(s))
    monkeypatch.setattr(store_module, "_blob", real)
    sid = store_module.shape_id(shape(x, f))
    assert ctx(client).store.get_record(sid) is None
    conn = ctx(client).store._conn()
    assert conn.execute("SELECT COUNT(*) FROM representations WHERE shape_id = ?", (sid,)).fetchone()[0] == 0


def test_list_paginates_in_upload_order(client):
    ids = [upload_arrays(client, deform(helix(10)[0], 0.1, seed=100 + k), helix(10)[1])["id"] for k in range(5)]
    seen, cursor = [], None
    while True:
        params = {"limit": 2} | ({"cursor": cursor} if cursor else {})
        page = client.get("/shapes", params=params).json()
        assert len(page["shapes"]) <= 2
        seen += [s["id"] for s in page["shapes"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen[-5:] == ids and len(seen) == len(set(seen))
    assert_problem(client.get("/shapes", params={"cursor": "abc"}), 422, "cursor 'abc' is not one this service gave")
    assert_problem(client.get("/shapes", params={"limit": 0}), 422)


def test_unknown_shape_and_route_are_404_problems(client):
    assert_problem(client.get("/shapes/nope"), 404, "no shape with id 'nope'")
    assert_problem(client.delete("/shapes/nope"), 404, "no shape with id 'nope'")
    assert_problem(client.get("/nothing-here"), 404)


# ------------------------------------------------------------------ distances


def _two_surfaces(client, seed=20):
    x, f = icosphere(2)
    a = upload_arrays(client, x, f)
    b = upload_arrays(client, deform(x, 0.15, seed=seed), f)
    return (x, f), (deform(x, 0.15, seed=seed), f), a["id"], b["id"]


def test_distance_equals_the_engine_to_the_last_bit(client, device):
    S, T, a, b = _two_surfaces(client, seed=21)
    for spec, gradient in (
        ({"lengthscale": 0.4}, "source"),
        ({"metric": "varifold", "lengthscale": [0.5, 0.2]}, "both"),
        ({"lengthscale": 0.3, "kernel": "cauchy", "precision": "double"}, "none"),
    ):
        r = client.post("/distances", json={"source": a, "target": b, "metric": spec, "gradient": gradient})
        assert r.status_code == 200, r.text
        got = r.json()
        want = engine.squared_distance(shape(*S), shape(*T), spec, gradient=gradient, device=device)
        assert got["squared_distance"] == want.squared_distance and got["distance"] == want.distance
        assert got["metric"] == want.metric.to_dict() and got["source"] == a and got["target"] == b
        if gradient == "none":
            assert got["source_gradient"] is None and got["target_gradient"] is None
        else:
            assert np.array_equal(np.array(got["source_gradient"]), want.source_gradient)
            assert np.shape(got["source_gradient"]) == (len(S[0]), 3)
        if gradient == "both":
            assert np.array_equal(np.array(got["target_gradient"]), want.target_gradient)


def test_gradient_rows_follow_the_uploaded_vertices(client, tmp_path, device):
    x, f = icosphere(1)
    xs = np.concatenate([[[9.0, 9.0, 9.0]], x[::-1]])  # an unused vertex first, order reversed
    fs = (len(x) - 1 - f) + 1
    a = client.post(
        "/shapes", files={"file": ("a.ply", trimesh.Trimesh(xs, fs, process=False).export(file_type="ply"))}
    ).json()
    b = upload_arrays(client, deform(x, 0.1, seed=22), f)
    got = client.post("/distances", json={"source": a["id"], "target": b["id"], "metric": {"lengthscale": 0.5}}).json()
    g = np.array(got["source_gradient"])
    assert g.shape == (len(xs), 3) and np.all(g[0] == 0)
    plain = engine.squared_distance(shape(x, f), shape(deform(x, 0.1, seed=22), f), {"lengthscale": 0.5}, device=device)
    np.testing.assert_allclose(g[1:][::-1], plain.source_gradient, atol=1e-4 * np.abs(plain.source_gradient).max())


def test_second_identical_request_does_no_self_energy_work(client):
    _, _, a, b = _two_surfaces(client, seed=23)
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.35}, "gradient": "source"}
    first = client.post("/distances", json=body).json()
    computed = ctx(client).counters["self_terms_computed"]
    launches = ctx(client).device.launches
    second = client.post("/distances", json=body).json()
    assert ctx(client).counters["self_terms_computed"] == computed
    # the cross term only (twice, value and gradient, when the target's id is the smaller,
    # the orientation every path sums it in)
    assert ctx(client).device.launches - launches == (2 if b < a else 1)
    assert second["precision_used"] == "single"
    assert second["squared_distance"] == first["squared_distance"]
    assert second["source_gradient"] == first["source_gradient"]
    assert ctx(client).store.count_self_terms(a) >= 1


@pytest.mark.parametrize(
    "body,status,detail",
    [
        ({"source": "A", "target": "nope", "metric": {"lengthscale": 1}}, 404, "no shape with id 'nope'"),
        (
            {"source": "A", "target": "A", "metric": {}},
            422,
            "lengthscale is required (a number or a list of numbers, > 0)",
        ),
        (
            {"source": "A", "target": "A", "metric": {"lengthscale": -2}},
            422,
            "lengthscale must be a positive number; got -2",
        ),
        (
            {"source": "A", "target": "A", "metric": {"lengthscale": 1, "metric": "l2"}},
            422,
            "metric must be one of currents, normal_cycles, varifold, measure; got 'l2'",
        ),
        (
            {"source": "P", "target": "P", "metric": {"lengthscale": 1, "metric": "normal_cycles"}},
            422,
            "normal cycles of planar (2D) surfaces are not defined: use their boundary curve, or currents/varifold",
        ),
        ({"source": "A", "target": "C", "metric": {"lengthscale": 1}}, 422, "cannot compare a surface with a curve"),
        ({"source": "A", "target": "A", "metric": {"lengthscale": 1}, "gradient": "all"}, 422, None),
        ({"source": "A", "metric": {"lengthscale": 1}}, 422, "target: Field required"),
        ({"source": "A", "target": "A", "metric": {"lengthscale": 1}, "extra": 1}, 422, None),
    ],
)
def test_bad_distance_requests(client, body, status, detail):
    ids = {
        "A": upload_arrays(client, *icosphere(1))["id"],
        "C": upload_arrays(client, *ellipse(10))["id"],
        "D": upload_arrays(client, *helix(10))["id"],
        "P": upload_arrays(client, *disk2d(8))["id"],
    }
    body = {k: ids.get(v, v) if k in ("source", "target") else v for k, v in body.items()}
    problem = assert_problem(client.post("/distances", json=body), status, detail)
    if "metric" in body and body.get("gradient") is None and status == 422 and "lengthscale" in (detail or ""):
        assert problem["field"] == "lengthscale"


def test_delete_removes_the_shape_and_its_cache(client):
    S, T, a, b = _two_surfaces(client, seed=24)
    assert client.post("/distances", json={"source": a, "target": b, "metric": {"lengthscale": 0.5}}).status_code == 200
    store = ctx(client).store
    assert store.count_self_terms(a) >= 1
    assert client.delete(f"/shapes/{a}").status_code == 204
    assert store.count_self_terms(a) == 0 and store.get_record(a) is None
    conn = store._conn()
    assert conn.execute("SELECT COUNT(*) FROM representations WHERE shape_id = ?", (a,)).fetchone()[0] == 0
    assert_problem(client.post("/distances", json={"source": a, "target": b, "metric": {"lengthscale": 0.5}}), 404)
    assert_problem(client.get(f"/shapes/{a}"), 404)


def test_answers_survive_a_restart(tmp_path):
    x, f = icosphere(2)
    settings = Settings(data_dir=tmp_path)
    body = None
    with TestClient(create_app(settings)) as c:
        a = upload_arrays(c, x, f)["id"]
        b = upload_arrays(c, deform(x, 0.1, seed=25), f)["id"]
        body = {"source": a, "target": b, "metric": {"lengthscale": 0.4}, "gradient": "both"}
        first = c.post("/distances", json=body).json()
    with TestClient(create_app(settings)) as c:
        assert [s["id"] for s in c.get("/shapes").json()["shapes"]] == [a, b]
        again = c.post("/distances", json=body).json()
        assert c.app.state.ctx.counters["self_terms_computed"] == 0  # the cache survived too
    first.pop("elapsed_ms"), again.pop("elapsed_ms")
    assert again == first


def test_upload_limit_is_413_before_the_body_is_read(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, max_upload_mb=0.001))) as c:
        x, f = icosphere(2)
        big = json.dumps({"vertices": x.tolist(), "faces": f.tolist()}).encode()
        assert_problem(
            c.post("/shapes", content=big, headers={"content-type": "application/json"}),
            413,
            "the request body is larger than the limit of 0.001 MiB (CURRENTS_MAX_UPLOAD_MB)",
        )

        def chunks():  # no Content-Length: counted while it streams
            for k in range(0, len(big), 256):
                yield big[k : k + 256]

        assert_problem(c.post("/shapes", content=chunks(), headers={"content-type": "application/json"}), 413)
        assert c.get("/shapes").json()["shapes"] == []


# ------------------------------------------------------------------ service


def test_health_names_the_device(client):
    h = client.get("/health").json()
    assert h["status"] == "ok"
    assert "portable computing language" in h["device"]["platform"].lower()
    assert h["device"]["compute_units"] >= 1 and h["versions"]["pyopencl"]


def test_openapi_json_is_up_to_date():
    """Regenerate with `currents openapi -o openapi.json` after changing the API."""
    from pathlib import Path

    committed = json.loads((Path(__file__).resolve().parents[1] / "openapi.json").read_text())
    assert committed == create_app().openapi()
    ops = [op["operationId"] for path in committed["paths"].values() for op in path.values()]
    assert sorted(ops) == [
        "cancel_job",
        "compute_distance",
        "create_atlas_job",
        "create_matrix_job",
        "create_registration_job",
        "delete_shape",
        "get_job",
        "get_job_atlas_png",
        "get_job_embedding",
        "get_job_embedding_png",
        "get_job_heatmap",
        "get_job_modes",
        "get_job_overlay_png",
        "get_job_result",
        "get_job_summary",
        "get_shape",
        "get_shape_geometry",
        "health",
        "list_jobs",
        "list_shapes",
        "picture_distance_gradient",
        "query_nearest",
        "resume_job",
        "suggest_lengthscales",
        "upload_shape",
    ]


def test_the_page_s_numbers_then_picture_compute_the_distance_once(client, monkeypatch):
    """The page posts /distances, then /distances/gradient.png with the same body: the
    picture draws the numbers' answer instead of computing it again."""
    x, e = ellipse(40)
    a = upload_arrays(client, x, e)["id"]
    b = upload_arrays(client, deform(x, 0.3, seed=11), e)["id"]
    calls = []
    real = engine.squared_distance

    def counted(*args, **kwargs):
        calls.append(kwargs.get("gradient"))
        return real(*args, **kwargs)

    monkeypatch.setattr(engine, "squared_distance", counted)
    body = {"source": a, "target": b, "metric": {"lengthscale": 0.35}, "gradient": "source"}
    assert client.post("/distances", json=body).status_code == 200
    png = client.post("/distances/gradient.png", json=body)
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    assert calls == ["source"]
    other = {**body, "metric": {"lengthscale": 0.5}}  # another metric is another answer
    assert client.post("/distances/gradient.png", json=other).status_code == 200
    assert calls == ["source", "source"]


def test_every_shape_states_its_diameter_and_lengthscales_are_suggested_from_them(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        x, e = ellipse(50)
        small = upload_arrays(c, 0.5 * x, e, name="small")
        big = upload_arrays(c, 3.0 * x, e, name="big")
        mid = upload_arrays(c, x + [5.0, 0.0], e, name="mid")
        for rec, scale in ((small, 0.5), (big, 3.0), (mid, 1.0)):
            want = float(np.linalg.norm(np.ptp(scale * x, axis=0)))
            assert rec["diameter"] == pytest.approx(want, rel=1e-12)
            assert c.get(f"/shapes/{rec['id']}").json()["diameter"] == rec["diameter"]
        every = c.get("/lengthscales").json()
        assert every["shapes"] == 3 and every["median_diameter"] == mid["diameter"]  # one odd shape set nothing
        assert every["lengthscale"] == pytest.approx(0.1 * mid["diameter"])
        assert every["deformation_lengthscale"] == pytest.approx(0.2 * mid["diameter"])
        two = c.get("/lengthscales", params={"shapes": [small["id"], big["id"]]}).json()
        assert two["median_diameter"] == pytest.approx((small["diameter"] + big["diameter"]) / 2)
        assert c.get("/lengthscales", params={"shapes": ["nope"]}).status_code == 404
