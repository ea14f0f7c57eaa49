"""Real shape collections: repeated ids, planar against 3D shapes, readers that keep the
file's vertices, names as labels, geometry out, jobs listed, partial results, the CLI."""

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from service.app import create_app
from service.domain.shapes import ShapeError
from service.formats.readers import read_shape
from service.settings import Settings

import reference as ref
from factories import cylinder_piece, deform, ellipse, helix, icosphere, open_square, write_vtk
from helpers import assert_problem, upload_arrays, wait


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "store"))) as c:
        yield c


def upload_file(client, path, name=None):
    data = {"name": name} if name else {}
    with open(path, "rb") as fh:
        r = client.post("/shapes", files={"file": (os.path.basename(path), fh)}, data=data)
    assert r.status_code in (200, 201), r.text
    return r.json()


def matrix(client, rows, columns=None, metric=None, **params):
    body = {"shapes": rows, "metric": metric or {"lengthscale": 0.3}}
    if columns is not None:
        body["columns"] = columns
    job = client.post("/matrices", json=body)
    assert job.status_code == 202, job.text
    job_id = job.json()["job_id"]
    assert wait(client, job_id)["status"] == "succeeded"
    return job_id, client.get(f"/jobs/{job_id}/result", params=params)


# ------------------------------------------------------------------ 1. repeated ids


def test_a_repeated_id_gives_equal_rows_bit_for_bit(client):
    x, e = ellipse(40)
    a, b, c = (upload_arrays(client, deform(x, 0.2, seed=k), e)["id"] for k in range(3))
    _, unique = matrix(client, [a, b, c])
    rows = [a, b, a, c, b]
    job_id, repeated = matrix(client, rows)
    res = repeated.json()
    assert res["rows"] == rows and res["columns"] == rows
    idx = [0, 1, 0, 2, 1]
    expanded = np.array(unique.json()["squared_distances"])[np.ix_(idx, idx)]
    d2 = np.array(res["squared_distances"])
    assert np.array_equal(d2, expanded)  # bit for bit
    assert d2[0, 2] == 0 and np.array_equal(d2[0], d2[2]) and np.array_equal(d2[1], d2[4])
    assert client.get(f"/jobs/{job_id}").json()["progress"]["total_pairs"] == 3  # each distinct pair once
    # rectangular, repeats on both sides
    _, rect_unique = matrix(client, [b], [a, c])
    _, rect = matrix(client, [b, b], [a, c, a, b])
    want = np.array(rect_unique.json()["squared_distances"])[np.ix_([0, 0], [0, 1, 0])]
    got = np.array(rect.json()["squared_distances"])
    assert np.array_equal(got[:, :3], want) and np.all(got[:, 3] == 0)


def test_a_file_identical_to_another_in_a_collection(client, collection):
    """Collections ship files with the same bytes (Deformetrica's two lattices; a template
    copied from a subject): one shape, both names, equal rows."""
    first, second = collection.identical
    others = collection.skulls[:2] if read_shape(first).kind == "curve" else collection.hippocampi[:2]
    ids = [upload_file(client, p)["id"] for p in [first, *others]]
    again = upload_file(client, second)
    assert again["id"] == ids[0] and again["names"] == [first.name, second.name]
    _, res = matrix(client, ids + [again["id"]], metric={"lengthscale": 20.0})
    d2 = np.array(res.json()["squared_distances"])
    assert d2[0, -1] == 0 and np.array_equal(d2[0], d2[-1]) and d2[0, 1] > 0
    assert res.json()["row_labels"][-1] == res.json()["row_labels"][0] == f"{first.name} | {second.name}"


# ------------------------------------------------------------------ 2. planar against 3D


SPECS_3D = [
    {"lengthscale": 0.5},
    {"lengthscale": 0.5, "metric": "varifold"},
    {"lengthscale": 0.5, "metric": "varifold", "orientation": "unoriented"},
    {"lengthscale": 0.5, "metric": "normal_cycles"},
    {"lengthscale": 0.5, "metric": "normal_cycles", "quadrature": "gauss2"},
]


@pytest.mark.slow  # finite differences of the python reference
@pytest.mark.parametrize("spec", SPECS_3D, ids=lambda s: "-".join(str(v) for v in s.values()))
@pytest.mark.parametrize("precision", ["single", "double"])
def test_planar_square_against_a_cylinder_piece_is_a_3d_comparison(client, spec, precision):
    sq3, sqf = open_square(5, size=1.5, z=0.0)
    cyl, cf = cylinder_piece(8, 5)
    spec = dict(spec, precision=precision)
    want, scale = ref.squared_distance(dict(spec, precision="double"), (sq3, sqf), (cyl, cf))
    bound = (1e-5 if precision == "single" else 1e-11) * scale
    flat = upload_arrays(client, sq3[:, :2], sqf)  # 2 columns
    zero = upload_arrays(client, sq3, sqf)  # a zero z column
    assert flat["dim"] == zero["dim"] == 2 and (flat["input_dim"], zero["input_dim"]) == (2, 3)
    cid = upload_arrays(client, cyl, cf)["id"]
    key = ("square against cylinder", repr(sorted((k, v) for k, v in spec.items() if k != "precision")))
    fd = ref.once(
        key, lambda: ref.fd_gradient(dict(spec, precision="double"), (sq3, sqf), (cyl, cf))
    )  # both precisions'
    for rec, cols in ((flat, 2), (zero, 3)):
        r = client.post("/distances", json={"source": rec["id"], "target": cid, "metric": spec, "gradient": "both"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert abs(body["squared_distance"] - want) <= bound
        g = np.array(body["source_gradient"])
        assert g.shape == (len(sq3), cols) and np.array(body["target_gradient"]).shape == (len(cyl), 3)
        tol = 1e-4 if precision == "single" else 1e-6
        assert np.abs(g - fd[:, :cols]).max() <= tol * np.abs(fd).max()
        back = client.post("/distances", json={"source": cid, "target": rec["id"], "metric": spec}).json()
        assert abs(back["squared_distance"] - want) <= bound
    if precision == "single" and spec.get("metric", "currents") == "currents":
        # the z gradient of a flat square next to a cylinder does not vanish (tilting a face
        # gives its normal a part along the cylinder's)
        assert np.abs(fd[:, 2]).max() > 1e-3 * np.abs(fd).max()


def test_planar_curve_against_a_3d_curve_and_its_cache_is_apart(client):
    x, e = ellipse(30)
    hx, he = helix(30)
    pid = upload_arrays(client, x, e)["id"]
    hid = upload_arrays(client, hx, he)["id"]
    x3 = np.concatenate([x, np.zeros((len(x), 1))], 1)
    for spec in (
        {"lengthscale": 0.7, "precision": "double"},
        {"lengthscale": 0.7, "metric": "normal_cycles", "normalization": "exact", "precision": "double"},
    ):
        want, scale = ref.squared_distance(spec, (x3, e), (hx, he))
        got = client.post("/distances", json={"source": pid, "target": hid, "metric": spec}).json()
        assert abs(got["squared_distance"] - want) <= 1e-11 * scale
        assert np.array(got["source_gradient"]).shape == (30, 2)
    # two planar curves are still compared in 2D: the exact constant is 4 there, pi^2 in 3D
    qid = upload_arrays(client, deform(x, 0.1), e)["id"]
    spec = {"lengthscale": 0.7, "metric": "normal_cycles", "normalization": "exact", "precision": "double"}
    want, scale = ref.squared_distance(spec, (x, e), (deform(x, 0.1), e))
    got = client.post("/distances", json={"source": pid, "target": qid, "metric": spec}).json()
    assert abs(got["squared_distance"] - want) <= 1e-11 * scale
    # a matrix mixing them, under a metric that does not depend on the dimension, is in 3D
    spec = {"lengthscale": 0.7, "precision": "double"}
    _, res = matrix(client, [pid, hid, qid], metric=spec)
    d2 = np.array(res.json()["squared_distances"])
    want, scale = ref.squared_distance(spec, (x3, e), (hx, he))
    assert abs(d2[0, 1] - want) <= 1e-11 * scale


# ------------------------------------------------------------------ 3. readers keep the file's vertices


def obj_with_uv_and_negative_indices(x, faces):
    """An OBJ as exporters write it: vt/vn lines between the v lines, faces v/vt/vn with
    negative (relative) indices, a group, a material and a comment."""
    lines = ["# written by the tests", "mtllib none.mtl", "o part"]
    for k, p in enumerate(x):
        lines.append("v %.17g %.17g %.17g" % tuple(p))
        lines.append(f"vt {k / len(x):.3f} 0.5")
        if k % 2 == 0:
            lines.append("vn 0 0 1")
    lines += ["g faces", "usemtl skin", "s 1"]
    n = len(x)
    for f in faces:
        lines.append("f " + " ".join(f"{int(i) - n}/{int(i) + 1}/1" for i in f))
    return ("\n".join(lines) + "\n").encode()


def test_obj_negative_indices_and_uv_keep_the_v_lines(client, tmp_path, device):
    x, f = icosphere(1)
    x = deform(x, 0.1, seed=3)
    data = obj_with_uv_and_negative_indices(x, f)
    s = read_shape(data, "obj")
    np.testing.assert_array_equal(s.vertices, x)
    np.testing.assert_array_equal(s.faces, f)
    path = tmp_path / "uv.obj"
    path.write_bytes(data)
    rec = upload_file(client, path)
    assert rec["n_vertices"] == len(x) and rec["n_elements"] == len(f)
    # gradient rows are the file's v lines: finite differences on them agree
    y, g = icosphere(1)
    tid = upload_arrays(client, 1.1 * y, g)["id"]
    spec = {"lengthscale": 0.6, "precision": "double"}
    body = client.post("/distances", json={"source": rec["id"], "target": tid, "metric": spec}).json()
    fd = ref.fd_gradient(spec, (x, f), (1.1 * y, g))
    np.testing.assert_allclose(np.array(body["source_gradient"]), fd, atol=1e-6 * np.abs(fd).max())


def test_obj_polylines_are_curves_and_quads_fan():
    obj = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nl 1 2 3 -1\n"
    s = read_shape(obj, "obj")
    assert s.kind == "curve" and s.input_dim == 3 and s.dim == 2
    np.testing.assert_array_equal(s.edges, [[0, 1], [1, 2], [2, 3]])
    quad = b"v 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\nf -4 -3 -2 -1\n"
    np.testing.assert_array_equal(read_shape(quad, "obj").faces, [[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize(
    "data,code,message",
    [
        (
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -8\n",
            "index-out-of-range",
            "OBJ line 4: vertex -8 does not exist (3 vertices so far)",
        ),
        (
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
            "index-out-of-range",
            "OBJ line 4: vertex index 0 (OBJ indices start at 1)",
        ),
        (b"v 0 0 0\nv 1 0\n", "unreadable", "OBJ line 2: a vertex needs 3 coordinates, found 2"),
        (b"v 0 0 0\nv 1 0 x\n", "unreadable", "OBJ line 2: vertex coordinates '1 0 x' are not all numbers"),
        (b"v 0 0 0\nv 1 0 0\nf 1 2\n", "unreadable", "OBJ line 3: a face needs 3 or more vertices, found 2"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 a 3\n", "unreadable", "OBJ line 4: 'a' is not a vertex reference"),
        (b"hello world\n", "unreadable", "OBJ line 1: unknown statement 'hello'"),
        (b"# only a comment\nvt 0 0\n", "empty", "the OBJ file has no vertices ('v' lines)"),
    ],
)
def test_obj_rejections_name_the_line(data, code, message):
    with pytest.raises(ShapeError) as err:
        read_shape(data, "obj")
    assert err.value.code == code and str(err.value) == message


def test_ply_glb_off_with_texture_coordinates_keep_the_vertex_records(tmp_path):
    x, f = icosphere(1)
    uv = np.stack([np.linspace(0, 1, len(x)), np.linspace(1, 0, len(x))], 1)
    mesh = trimesh.Trimesh(x, f, process=False, visual=trimesh.visual.TextureVisuals(uv=uv))
    for fmt in ("ply", "off"):
        data = mesh.export(file_type=fmt)
        s = read_shape(data if isinstance(data, bytes) else data.encode(), fmt)
        np.testing.assert_allclose(s.vertices, x, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(s.faces, f)
    # a PLY whose faces carry their own texture coordinates (as some scanners write)
    ply = (
        b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        b"element face 2\nproperty list uchar int vertex_indices\nproperty list uchar float texcoord\n"
        b"end_header\n0 0 1\n1 0 1\n1 1 1\n0 1 1\n3 0 1 2 6 0 0 1 0 1 1\n3 0 2 3 6 0 0 1 1 0 1\n"
    )
    s = read_shape(ply, "ply")
    assert s.n_vertices == 4 and s.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_reader_failures_say_what_is_wrong_with_the_file():
    bad = (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n"
    )
    with pytest.raises(ShapeError) as err:
        read_shape(bad, "ply")
    msg = str(err.value)
    assert msg == (
        "could not read the PLY data: the header announces 3 vertices and 1 faces, the body holds 2 "
        "and 0: the file is cut short"
    ), msg
    with pytest.raises(ShapeError) as err:
        read_shape(b"glTF\x02\x00\x00\x00garbage", "glb")
    assert "not a complete binary glTF" in str(err.value)


# ------------------------------------------------------------------ 4. names are labels


def test_names_are_labels_in_every_result_format(client, tmp_path):
    x, e = ellipse(30)
    paths = [write_vtk(tmp_path / f"sub-{k:02d}.vtk", deform(x, 0.2, seed=k), e.tolist()) for k in range(3)]
    recs = [upload_file(client, p) for p in paths]
    assert [r["names"] for r in recs] == [[f"sub-{k:02d}.vtk"] for k in range(3)]
    assert recs[0]["name"] == "sub-00.vtk"
    same = upload_file(client, paths[1], name="control-7")
    assert same["id"] == recs[1]["id"] and same["names"] == ["sub-01.vtk", "control-7"]
    upload_file(client, paths[1], name="control-7")  # a label is kept once
    assert client.get(f"/shapes/{same['id']}").json()["names"] == ["sub-01.vtk", "control-7"]
    listed = {r["id"]: r["names"] for r in client.get("/shapes").json()["shapes"]}
    assert listed[same["id"]] == ["sub-01.vtk", "control-7"]

    ids = [r["id"] for r in recs]
    job_id, res = matrix(client, ids)
    body = res.json()
    labels = ["sub-00.vtk", "sub-01.vtk | control-7", "sub-02.vtk"]
    assert body["row_labels"] == labels and body["column_labels"] == labels and body["partial"] is False
    d2 = np.array(body["squared_distances"])
    npz = np.load(
        io.BytesIO(client.get(f"/jobs/{job_id}/result", params={"format": "npz"}).content), allow_pickle=False
    )
    assert np.array_equal(npz["squared_distances"], d2)
    assert npz["rows"].tolist() == ids and npz["row_labels"].tolist() == labels
    assert npz["column_labels"].tolist() == labels and npz["columns"].tolist() == ids
    r = client.get(f"/jobs/{job_id}/result", params={"format": "csv"})
    assert r.headers["content-type"].startswith("text/csv")
    table = list(csv.reader(io.StringIO(r.text)))
    assert table[0] == ["label", *labels]
    assert [row[0] for row in table[1:]] == labels
    assert np.array_equal(np.array([[float(v) for v in row[1:]] for row in table[1:]]), d2)
    assert np.array_equal(
        np.load(io.BytesIO(client.get(f"/jobs/{job_id}/result", params={"format": "npy"}).content)), d2
    )


def test_a_json_upload_without_a_name_has_no_label(client):
    rec = upload_arrays(client, *ellipse(12))
    assert rec["name"] is None and rec["names"] == []
    job_id, res = matrix(client, [rec["id"]])
    assert res.json()["row_labels"] == [rec["id"]]


# ------------------------------------------------------------------ 5. geometry out


def _curve_and_surface(client):
    x, e = ellipse(25)
    curve = upload_arrays(client, deform(x, 0.1), e, name="outline")
    y, f = icosphere(1)
    surface = upload_arrays(client, deform(y, 0.1), f, name="ball")
    planar3 = upload_arrays(client, *open_square(4, z=0.0), name="flat")
    return curve, surface, planar3


@pytest.mark.parametrize("fmt", ["json", "vtk", "ply"])
def test_geometry_round_trips_through_every_format(client, fmt):
    for rec in _curve_and_surface(client):
        if fmt == "ply" and rec["kind"] == "curve":
            assert_problem(
                client.get(f"/shapes/{rec['id']}/geometry", params={"format": fmt}),
                422,
                "PLY output holds surfaces and point sets: ask for format=json or vtk for a curve",
            )
            continue
        stored = client.app.state.ctx.shapes.get(rec["id"])
        r = client.get(f"/shapes/{rec['id']}/geometry", params={"format": fmt})
        assert r.status_code == 200
        if fmt == "json":
            body = r.json()
            assert np.shape(body["vertices"]) == (rec["n_vertices"], rec["input_dim"])
            again = client.post("/shapes", json=body)
            assert again.status_code == 200 and again.json()["id"] == rec["id"]  # the very same shape
            continue
        back = read_shape(r.content, fmt)
        assert back.kind == rec["kind"] and back.dim == rec["dim"]
        np.testing.assert_array_equal(back.vertices, stored.vertices)  # to the last bit
        np.testing.assert_array_equal(back.elements, stored.elements)
        files = {"file": (f"moved.{fmt}", r.content)}
        up = client.post("/shapes", files=files)
        assert up.status_code in (200, 201) and up.json()["n_vertices"] == rec["n_vertices"]


def test_vtk_curves_as_two_point_polygons_as_deformetrica_writes_them(client):
    curve, _, _ = _curve_and_surface(client)
    r = client.get(f"/shapes/{curve['id']}/geometry", params={"format": "vtk", "curve_cells": "polygons"})
    text = r.content.decode()
    assert text.startswith("# vtk DataFile Version 4.2\noutline\nASCII\nDATASET POLYDATA\n")
    assert f"POLYGONS {curve['n_elements']} {3 * curve['n_elements']}" in text and "LINES" not in text
    back = read_shape(r.content, "vtk")
    assert back.kind == "curve" and back.n_elements == curve["n_elements"]


def test_a_gradient_step_on_the_geometry_uploads_as_a_moved_shape(client):
    x, e = ellipse(30)
    src = upload_arrays(client, deform(x, 0.2), e)
    tgt = upload_arrays(client, x, e)
    spec = {"lengthscale": 0.5, "precision": "double"}
    d = client.post("/distances", json={"source": src["id"], "target": tgt["id"], "metric": spec}).json()
    geo = client.get(f"/shapes/{src['id']}/geometry").json()
    moved = np.array(geo["vertices"]) - 0.01 * np.array(d["source_gradient"])
    new = client.post("/shapes", json={"vertices": moved.tolist(), "edges": geo["edges"]}).json()
    d2 = client.post("/distances", json={"source": new["id"], "target": tgt["id"], "metric": spec}).json()
    assert d2["squared_distance"] < d["squared_distance"]


def test_geometry_of_an_unknown_shape_is_404(client):
    assert_problem(client.get("/shapes/nope/geometry"), 404, "no shape with id 'nope'")
    rec = upload_arrays(client, *ellipse(10))
    assert_problem(client.get(f"/shapes/{rec['id']}/geometry", params={"format": "stl"}), 422)


# ------------------------------------------------------------------ 6. jobs you can find


def test_jobs_are_listed_newest_first_paginated_and_filtered(client):
    ids = [upload_arrays(client, deform(ellipse(20)[0], 0.2, seed=k), ellipse(20)[1])["id"] for k in range(3)]
    made = [matrix(client, ids[: k + 2])[0] for k in range(2)]
    running = client.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
    wait(client, running)
    made.append(running)
    listed = client.get("/jobs").json()
    assert [j["job_id"] for j in listed["jobs"]] == made[::-1] and listed["next_cursor"] is None
    page = client.get("/jobs", params={"limit": 2}).json()
    assert [j["job_id"] for j in page["jobs"]] == made[::-1][:2]
    rest = client.get("/jobs", params={"limit": 2, "cursor": page["next_cursor"]}).json()
    assert [j["job_id"] for j in rest["jobs"]] == made[:1] and rest["next_cursor"] is None
    assert client.get("/jobs", params={"status": "succeeded"}).json()["jobs"][0]["job_id"] == made[-1]
    assert client.get("/jobs", params={"status": "cancelled"}).json()["jobs"] == []
    assert_problem(client.get("/jobs", params={"status": "done"}), 422)
    assert_problem(client.get("/jobs", params={"cursor": "x"}), 422, "cursor 'x' is not one this service gave")
    first = listed["jobs"][-1]
    assert first["n_rows"] == first["n_columns"] == 2 and first["eta_s"] is None


@pytest.mark.slow  # polls a running job for seconds
def test_eta_and_partial_results_of_a_cancelled_job(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path, tile_evaluations=1000))) as c:  # a pair a tile
        x, f = icosphere(2)
        ids = [upload_arrays(c, deform(x, 0.2, seed=60 + k), f)["id"] for k in range(40)]
        job_id = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        etas = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            job = c.get(f"/jobs/{job_id}").json()
            if job["status"] == "running" and job["eta_s"] is not None:
                etas.append(job["eta_s"])
            if job["progress"]["done_pairs"] > 60 and len(etas) >= 3:
                break
            time.sleep(0.02)
        assert len(etas) >= 3 and all(e > 0 for e in etas)
        assert c.delete(f"/jobs/{job_id}").json()["status"] == "cancelled"
        time.sleep(0.5)
        done = c.get(f"/jobs/{job_id}").json()["progress"]["done_pairs"]
        assert 0 < done < 780
        part = c.get(f"/jobs/{job_id}/result", params={"partial": "true"}).json()
        assert part["partial"] is True
        d2 = np.array([[np.nan if v is None else v for v in row] for row in part["squared_distances"]])
        filled = np.isfinite(d2) & ~np.eye(40, dtype=bool)
        assert filled.sum() == 2 * done and np.all(np.diag(d2) == 0)
        assert np.array_equal(np.isnan(d2), np.isnan(d2).T)
        npy = np.load(io.BytesIO(c.get(f"/jobs/{job_id}/result", params={"partial": "true", "format": "npy"}).content))
        assert np.array_equal(np.isnan(npy), np.isnan(d2)) and np.array_equal(npy[filled], d2[filled])
        npz = np.load(io.BytesIO(c.get(f"/jobs/{job_id}/result", params={"partial": "true", "format": "npz"}).content))
        assert np.array_equal(np.isnan(npz["squared_distances"]), np.isnan(d2))
        # the finished pairs are the final answer's
        full = c.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.3}}).json()["job_id"]
        wait(c, full)
        want = np.array(c.get(f"/jobs/{full}/result").json()["squared_distances"])
        assert np.array_equal(want[filled], d2[filled])
        assert c.get(f"/jobs/{full}/result", params={"partial": "true"}).json()["partial"] is False


# ------------------------------------------------------------------ 7. the CLI on long work


def run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "service", *map(str, args)], capture_output=True, text=True, **kw)


@pytest.mark.slow
def test_cli_matrix_labels_repeats_and_plain_progress_lines(tmp_path, device):
    x, e = ellipse(30)
    paths = [write_vtk(tmp_path / f"c{k}.vtk", deform(x, 0.2, seed=k), e.tolist()) for k in range(3)]
    copy = tmp_path / "copy-of-c0.vtk"
    copy.write_bytes(paths[0].read_bytes())
    files = [*paths, copy]
    for fmt in ("npz", "csv", "json"):
        out = run("matrix", *files, "--lengthscale", "0.3", "-o", tmp_path / f"m.{fmt}")
        assert out.returncode == 0, out.stderr
        assert "pair" in out.stderr and "3/3" in out.stderr  # tqdm's lines with counts, not a terminal
        assert "\r" not in out.stderr
    npz = np.load(tmp_path / "m.npz")
    d2 = npz["squared_distances"]
    assert d2[0, 3] == 0 and np.array_equal(d2[0], d2[3])
    # labelled by file name, as the pictures are (the paths stay the rows' ids)
    names = [p.name for p in files]
    assert npz["row_labels"].tolist() == names and npz["rows"].tolist() == [str(p) for p in files]
    table = list(csv.reader(open(tmp_path / "m.csv")))
    assert table[0] == ["label", *names] and [r[0] for r in table[1:]] == names
    body = json.loads((tmp_path / "m.json").read_text())
    assert body["row_labels"] == names and body["rows"] == [str(p) for p in files]
    assert np.array_equal(np.array(body["squared_distances"]), d2)


@pytest.mark.slow
def test_cli_matrix_ctrl_c_exits_130_with_one_line(tmp_path):
    x, f = icosphere(5)  # 20,480 faces: about a second a pair in double
    paths = [tmp_path / f"s{k}.ply" for k in range(6)]
    for k, p in enumerate(paths):
        p.write_bytes(trimesh.Trimesh(deform(x, 0.1, seed=k), f, process=False).export(file_type="ply"))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service",
            "matrix",
            *map(str, paths),
            "--lengthscale",
            "0.05",
            "--precision",
            "double",
            "--method",
            "exact",  # the pair sums, a second a pair (auto would take the seconds-long spectral path)
            "-o",
            str(tmp_path / "m.npy"),
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    first = proc.stderr.readline()  # the progress bar's first line: the work has started
    assert "0/15" in first, first
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "currents matrix: interrupted"
    assert "Traceback" not in err and not (tmp_path / "m.npy").exists()


@pytest.mark.slow
def test_cli_distance_planar_against_3d_and_an_obj_with_uv(tmp_path):
    x, e = ellipse(30)
    hx, he = helix(30)
    planar = write_vtk(tmp_path / "outline.vtk", x, e.tolist())  # z = 0 in the file
    curve3 = write_vtk(tmp_path / "helix.vtk", hx, he.tolist())
    out = run("distance", planar, curve3, "--lengthscale", "0.7", "--precision", "double")
    assert out.returncode == 0, out.stderr
    body = json.loads(out.stdout)
    x3 = np.concatenate([x, np.zeros((len(x), 1))], 1)
    want, scale = ref.squared_distance({"lengthscale": 0.7}, (x3, e), (hx, he))
    assert abs(body["squared_distance"] - want) <= 1e-11 * scale
    assert np.shape(body["source_gradient"]) == (30, 3)  # the file's three columns
    y, f = icosphere(1)
    obj = tmp_path / "uv.obj"
    obj.write_bytes(obj_with_uv_and_negative_indices(y, f))
    ply = tmp_path / "ball.ply"
    ply.write_bytes(trimesh.Trimesh(1.2 * y, f, process=False).export(file_type="ply"))
    out = run("distance", obj, ply, "--lengthscale", "0.6", "--precision", "double")
    assert out.returncode == 0, out.stderr
    fd = ref.fd_gradient({"lengthscale": 0.6}, (y, f), (1.2 * y, f))
    np.testing.assert_allclose(np.array(json.loads(out.stdout)["source_gradient"]), fd, atol=1e-6 * np.abs(fd).max())
