"""Point sets as measures (kind ``points``, metric ``measure``): read from PLY (a ``weight``
property), OFF, OBJ, VTK, JSON and CSV; their squared distance (the kernel MMD) against the
float64 reference in 2D and 3D, single and double, within the stated bound; gradients
against central differences; the spectral matrix against the exact one; through HTTP
(uploads, distances, matrices, queries, downloads that read back to the same shape); what
cannot be compared with them refused by name; a registration of one point set onto another."""

import json
import struct

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute import engine
from service.domain.errors import MetricError, ShapeError
from service.domain.shapes import from_points
from service.formats.readers import read_shape
from service.settings import Settings

import reference as ref
from helpers import assert_problem, downgrade_store, wait


def _cloud(n=60, dim=3, seed=0, shift=0.0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, dim)) + shift, rng.uniform(0.2, 2.0, n)


def _ply_binary(x, w):
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(x)}\nproperty float x\nproperty float y\nproperty float z\nproperty double weight\n"
        "end_header\n"
    ).encode()
    return head + b"".join(struct.pack("<fffd", *row[:3], wi) for row, wi in zip(x, w))


# ------------------------------------------------------------------ files


def test_every_format_of_vertices_alone_reads_as_a_point_set():
    rows, masses = [[0.0, 0.0, 1.0], [1.0, 0.5, 0.0], [0.25, 1.0, 0.0]], [1.0, 2.5, 0.5]
    x, w = np.array(rows), np.array(masses)
    ascii_ply = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\n"
        "property double weight\nend_header\n"
        + "".join(f"{a!r} {b!r} {c!r} {d!r}\n" for (a, b, c), d in zip(rows, masses))
    ).encode()
    files = {
        "ply": ascii_ply,
        "off": ("OFF\n3 0 0\n" + "".join(" ".join(map(repr, r)) + "\n" for r in rows)).encode(),
        "obj": "".join("v " + " ".join(map(repr, r)) + "\n" for r in rows).encode(),
        "vtk": (
            "# vtk DataFile Version 4.2\npoints\nASCII\nDATASET POLYDATA\nPOINTS 3 double\n"
            + "".join(" ".join(map(repr, r)) + "\n" for r in rows)
            + "VERTICES 3 6\n1 0\n1 1\n1 2\n"
        ).encode(),
        "json": json.dumps({"points": rows, "weights": masses}).encode(),
        "csv": ("x,y,z,w\n" + "".join(",".join(map(repr, [*r, wi])) + "\n" for r, wi in zip(rows, masses))).encode(),
    }
    for fmt, data in files.items():
        s = read_shape(data, fmt)
        assert s.kind == "points" and s.n_vertices == s.n_elements == 3, fmt
        np.testing.assert_array_equal(s.vertices, x, err_msg=fmt)
        weighted = fmt in ("ply", "json", "csv")
        np.testing.assert_array_equal(s.weights, w if weighted else np.ones(3), err_msg=fmt)
    binary = read_shape(_ply_binary(x, w), "ply")
    np.testing.assert_array_equal(binary.weights, w)
    np.testing.assert_array_equal(binary.vertices, x.astype(np.float32))


def test_csv_columns_by_header_or_by_count():
    flat = read_shape(b"# a planar set\nx; y; weight\n0; 0; 1\n\n1; 0; 3\n", "csv")
    assert (flat.dim, flat.input_dim) == (2, 2) and flat.weights.tolist() == [1.0, 3.0]
    reordered = read_shape(b"w,z,y,x\n2,1,0,0\n1,0,1,0\n", "csv")
    np.testing.assert_array_equal(reordered.vertices, [[0, 0, 1], [0, 1, 0]])
    assert reordered.weights.tolist() == [2.0, 1.0]
    assert read_shape(b"0,0\n1,1\n", "csv").dim == 2
    assert read_shape(b"0,0,1\n1,1,0\n", "csv").weights.tolist() == [1.0, 1.0]  # three columns: x, y, z
    assert read_shape(b"0,0,1,4\n1,1,0,5\n", "csv").weights.tolist() == [4.0, 5.0]


@pytest.mark.parametrize(
    "data, fmt, code, words",
    [
        (b"x,y\n0,0\n1,0,2\n", "csv", "unreadable", "line 3 has 3 fields where the first point has 2"),
        (b"x,y\n0,zero\n", "csv", "unreadable", "line 2"),
        (b"x,q\n0,0\n", "csv", "unreadable", "unknown column 'q'"),
        (b"x,x\n0,0\n", "csv", "unreadable", "name x and y"),
        (b"0\n1\n", "csv", "unreadable", "2 to 4 numbers"),
        (b"x,y\n", "csv", "empty", "a header and no points"),
        (b"0,0,0,-1\n", "csv", "bad-weights", "weight 0 is -1.0"),
        (b"0,0,0,nan\n", "csv", "bad-weights", "finite"),
        (b"0,0,0,0\n1,1,1,0\n", "csv", "no-elements", "all 2 points have weight 0"),
        (b'{"points": [[0, 0], [1, 1]], "weights": [1]}', "json", "bad-weights", "2 points need 2 weights"),
        (b'{"points": [[0, 0]], "weights": [true]}', "json", "bad-weights", "a list of numbers"),
        (b'{"points": [[0, 0]], "faces": [[0, 0, 0]]}', "json", "bad-array", "unknown JSON fields of a point set"),
        (b'{"points": [[0, "a"]]}', "json", "bad-array", "points must hold numbers"),
    ],
)
def test_point_files_that_lie_are_refused_by_name(data, fmt, code, words):
    with pytest.raises(ShapeError) as err:
        read_shape(data, fmt)
    assert err.value.code == code and words in str(err.value), str(err.value)


def test_zero_weights_are_dropped_and_counted():
    s = from_points([[0, 0], [1, 0], [2, 0]], [1.0, 0.0, 2.0])
    assert s.n_vertices == 2 and s.dropped == 1 and s.weights.tolist() == [1.0, 2.0]


def test_the_weights_are_part_of_the_shapes_identity():
    x, w = _cloud(10)
    assert from_points(x, w).content_hash() != from_points(x, 2 * w).content_hash()
    assert from_points(x, w).content_hash() == from_points(x.copy(), w.copy()).content_hash()


# ------------------------------------------------------------------ the kernel MMD


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("precision", ["single", "double", "auto"])
@pytest.mark.parametrize(
    "metric",
    [
        {"metric": "measure", "lengthscale": 0.6},
        {"metric": "measure", "lengthscale": 0.6, "kernel": "cauchy"},
        {"metric": "measure", "lengthscale": [0.3, 1.2]},
    ],
    ids=["gaussian", "cauchy", "multiscale"],
)
def test_the_squared_distance_is_the_reference_within_its_bound(dim, precision, metric):
    (x, wx), (y, wy) = _cloud(70, dim, seed=1), _cloud(55, dim, seed=2, shift=0.3)
    r = engine.squared_distance(from_points(x, wx), from_points(y, wy), {**metric, "precision": precision})
    exact, scale = ref.squared_distance(metric, (x, wx), (y, wy))
    assert abs(r.squared_distance - exact) <= r.error_bound
    if precision != "single":  # auto redoes in double what single cannot bound to 1e-5 (<S,S> + <T,T>)
        assert r.error_bound <= (1e-5 if precision == "auto" else 1e-12) * scale
    assert np.isfinite(r.squared_distance) and r.squared_distance > 0


@pytest.mark.parametrize("dim", [2, 3])
def test_the_gradients_are_central_differences(dim):
    metric = {"metric": "measure", "lengthscale": 0.7, "precision": "double"}
    (x, wx), (y, wy) = _cloud(12, dim, seed=3), _cloud(9, dim, seed=4, shift=0.4)
    r = engine.squared_distance(from_points(x, wx), from_points(y, wy), metric, gradient="both")
    for got, which in ((r.source_gradient, "source"), (r.target_gradient, "target")):
        fd = ref.fd_gradient(metric, (x, wx), (y, wy), which=which)
        np.testing.assert_allclose(got, fd, atol=1e-7 * np.abs(fd).max())


def test_the_spectral_matrix_is_the_reference_within_its_bound_and_estimate():
    from service.compute.matrix import spectral_matrix
    from service.domain.metrics import bind_matrix

    clouds = [_cloud(80, 3, seed=s, shift=0.05 * s) for s in range(5)]
    metric = {"metric": "measure", "lengthscale": 0.5}
    bound = bind_matrix({**metric, "precision": "double", "method": "spectral"}, [("points", 3)] * 5)
    m = spectral_matrix([from_points(*c) for c in clouds], None, bound)
    for i in range(5):
        for j in range(5):
            want = 0.0 if i == j else ref.squared_distance(metric, clouds[i], clouds[j])[0]
            assert abs(m.squared_distances[i, j] - want) <= m.error_bounds[i, j] + m.error_estimates[i, j]
    assert m.holds(1e-5)


# ------------------------------------------------------------------ through HTTP


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "store", allowed_hosts="testserver"))) as c:
        yield c


def _upload_points(client, x, w, name):
    r = client.post("/shapes", json={"points": x.tolist(), "weights": w.tolist(), "name": name})
    assert r.status_code == 201, r.text
    return r.json()


def test_point_sets_over_http_distances_matrices_queries_and_downloads(client, tmp_path):
    (x, wx), (y, wy), (z, wz) = _cloud(40, 3, seed=5), _cloud(30, 3, seed=6, shift=0.2), _cloud(35, 3, seed=7)
    a = _upload_points(client, x, wx, "a")
    assert (a["kind"], a["n_vertices"], a["n_elements"], a["dim"]) == ("points", 40, 40, 3)
    csv = "x,y,z,w\n" + "".join(",".join(map(repr, [*r, wi])) + "\n" for r, wi in zip(y.tolist(), wy.tolist()))
    b = client.post("/shapes", files={"file": ("b.csv", csv.encode())}).json()
    c = client.post("/shapes", files={"file": ("c.ply", _ply_binary(z, wz))}).json()
    assert b["kind"] == c["kind"] == "points"
    metric = {"metric": "measure", "lengthscale": 0.6, "precision": "double"}
    d = client.post("/distances", json={"source": a["id"], "target": b["id"], "metric": metric}).json()
    exact = ref.squared_distance(metric, (x, wx), (y, wy))[0]
    assert abs(d["squared_distance"] - exact) <= d["error_bound"] and len(d["source_gradient"]) == 40
    job = client.post("/matrices", json={"shapes": [a["id"], b["id"], c["id"]], "metric": metric}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    m = client.get(f"/jobs/{job}/result").json()
    assert m["squared_distances"][0][1] == pytest.approx(d["squared_distance"], rel=1e-12)
    assert m["row_labels"] == ["a", "b.csv", "c.ply"]
    q = client.post("/queries", json={"shape": a["id"], "metric": metric, "k": 2}).json()
    assert [r["id"] for r in q["results"]] == sorted([b["id"], c["id"]], key=lambda i: _d2(client, a["id"], i, metric))
    # a download reads back to the same shape (its id), weights and all
    for fmt in ("json", "ply", "csv"):
        body = client.get(f"/shapes/{a['id']}/geometry?format={fmt}")
        assert body.status_code == 200
        again = client.post("/shapes", files={"file": (f"again.{fmt}", body.content)}).json()
        assert again["id"] == a["id"], fmt
    assert_problem(client.get(f"/shapes/{a['id']}/geometry?format=vtk"), 422, startswith="VTK output holds surfaces")
    surface = client.post("/shapes", json={"vertices": np.eye(3).tolist(), "faces": [[0, 1, 2]]}).json()["id"]
    assert_problem(client.get(f"/shapes/{surface}/geometry?format=csv"), 422, startswith="CSV output holds point sets")


def _d2(client, s, t, metric):
    return client.post("/distances", json={"source": s, "target": t, "metric": metric, "gradient": "none"}).json()[
        "squared_distance"
    ]


def test_what_cannot_compare_with_point_sets_is_refused_by_name(client):
    from helpers import upload_arrays

    (x, wx) = _cloud(10, 2, seed=8)
    p = _upload_points(client, x, wx, "p")["id"]
    t = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    ring = np.stack([np.arange(10), (np.arange(10) + 1) % 10], 1)
    curve = upload_arrays(client, np.stack([np.cos(t), np.sin(t)], 1), ring)
    measure, currents = {"metric": "measure", "lengthscale": 1}, {"lengthscale": 1}
    cases = [
        (p, curve["id"], measure, "cannot compare a point set with a curve"),
        (p, p, currents, "compare them as measures (metric 'measure')"),
        (curve["id"], curve["id"], measure, "metric 'measure' compares point sets"),
    ]
    for source, target, metric, words in cases:
        body = {"source": source, "target": target, "metric": metric}
        detail = assert_problem(client.post("/distances", json=body), 422)["detail"]
        assert words in detail, detail
    r = client.post("/matrices", json={"shapes": [p, curve["id"]], "metric": {"metric": "measure", "lengthscale": 1}})
    assert "cannot compare a point set with a curve" in assert_problem(r, 422)["detail"]
    with pytest.raises(MetricError, match="measure"):
        engine.squared_distance(from_points(x, wx), from_points(x, wx), {"metric": "varifold", "lengthscale": 1.0})


def test_a_point_set_is_kept_with_its_weights_across_restarts(tmp_path):
    from service.domain import geometry
    from service.store.database import Store

    x, w = _cloud(25, 3, seed=9)
    shape = from_points(x, w)
    store = Store(tmp_path)
    sid = store.add_shape(shape, geometry.all_representations(shape))[0]["id"]
    store.close()
    store = Store(tmp_path)
    back = store.load_shape(sid)
    assert back.kind == "points" and back.content_hash() == shape.content_hash()
    np.testing.assert_array_equal(back.weights, w)
    store.close()


def test_a_store_of_version_4_gains_the_weights_column(tmp_path):

    from service.domain import geometry
    from service.domain.shapes import from_arrays
    from service.store.database import Store

    store = Store(tmp_path)
    tri = from_arrays(np.eye(3), faces=np.array([[0, 1, 2]]))
    sid = store.add_shape(tri, geometry.all_representations(tri))[0]["id"]
    store.close()
    downgrade_store(tmp_path, "ALTER TABLE shapes DROP COLUMN weights", 4)
    store = Store(tmp_path)
    assert store.load_shape(sid).weights is None
    points = from_points(np.eye(3), [1.0, 2.0, 3.0])
    pid = store.add_shape(points, geometry.all_representations(points))[0]["id"]
    assert store.load_shape(pid).weights.tolist() == [1.0, 2.0, 3.0]
    store.close()


def test_a_point_set_registers_onto_another():
    import service

    rng = np.random.default_rng(10)
    x = rng.normal(size=(60, 2))
    y = 1.25 * x + np.array([0.3, -0.2])
    metric = {"metric": "measure", "lengthscale": 0.5}
    r = service.register(from_points(x), from_points(y), metric, {"lengthscale": 1.5}, noise_std=0.1, max_iterations=40)
    before = ref.squared_distance(metric, (x, np.ones(60)), (y, np.ones(60)))[0]
    after = ref.squared_distance(metric, (r.deformed_vertices, np.ones(60)), (y, np.ones(60)))[0]
    assert after < 0.05 * before and r.J < r.history[0]["J"]
    assert np.isfinite(r.deformed_vertices).all()


def test_an_atlas_of_point_sets_keeps_the_weights_of_its_template(client):
    rng = np.random.default_rng(11)
    base = rng.normal(size=(30, 2))
    weights = rng.uniform(0.5, 1.5, 30)
    ids = [_upload_points(client, base * (1 + 0.1 * k) + 0.05 * k, weights, f"s{k}")["id"] for k in range(3)]
    body = {
        "subjects": ids,
        "template": ids[0],
        "metric": {"metric": "measure", "lengthscale": 0.5},
        "deformation": {"lengthscale": 1.0},
        "noise_std": 0.1,
        "max_iterations": 10,
        "store_result": True,
    }
    job = client.post("/atlases", json=body).json()["job_id"]
    assert wait(client, job, timeout=120)["status"] == "succeeded"
    answer = client.get(f"/jobs/{job}/result").json()
    assert answer["J"] < answer["history"][0]["J"]
    template = client.get(f"/shapes/{answer['template_shape_id']}/geometry").json()
    np.testing.assert_array_equal(template["weights"], weights)
    np.testing.assert_array_equal(template["points"], answer["template_vertices"])
    assert client.get(f"/jobs/{job}/atlas.png").status_code == 200  # the picture draws point sets too


@pytest.mark.parametrize("dim", [2, 3])
def test_the_pictures_draw_point_sets(client, dim, tmp_path):
    from PIL import Image

    (x, wx), (y, wy) = _cloud(40, dim, seed=12), _cloud(40, dim, seed=13, shift=0.3)
    a, b = _upload_points(client, x, wx, "a")["id"], _upload_points(client, y, wy, "b")["id"]
    body = {"source": a, "target": b, "metric": {"metric": "measure", "lengthscale": 0.6}}
    png = client.post("/distances/gradient.png", json=body)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    (tmp_path / "g.png").write_bytes(png.content)
    pixels = np.asarray(Image.open(tmp_path / "g.png").convert("RGB")).astype(int)
    assert (np.abs(pixels - 255).sum(axis=2) > 60).mean() > 0.01  # the points, not an empty frame
    reg = {**body, "deformation": {"lengthscale": 1.0}, "noise_std": 0.1, "max_iterations": 5}
    job = client.post("/registrations", json=reg).json()["job_id"]
    assert wait(client, job, timeout=120)["status"] == "succeeded"
    assert client.get(f"/jobs/{job}/overlay.png").status_code == 200


def test_a_tolerance_skips_far_points_within_its_budget():
    rng = np.random.default_rng(14)
    x = 10 * rng.normal(size=(20000, 3))  # spread out against the lengthscale: most pairs are far
    w = rng.uniform(0.2, 2.0, len(x))
    S, T = from_points(x, w), from_points(x + 0.05 * rng.normal(size=x.shape), w)
    metric = {"metric": "measure", "lengthscale": 0.3, "precision": "double"}
    exact = engine.squared_distance(S, T, metric, gradient="none")
    cut = engine.squared_distance(S, T, {**metric, "tolerance": 1e-6}, gradient="none")
    assert cut.error_bound > exact.error_bound  # pairs were skipped, and counted in the bound
    assert abs(cut.squared_distance - exact.squared_distance) <= cut.error_bound
    assert cut.error_bound <= 1e-6 * sum(exact.self_energies) + exact.error_bound


def test_a_point_set_crosses_to_dask_workers_with_its_weights():
    from service.jobs.cluster import _shape, _tuple

    shape = from_points(*_cloud(12, 2, seed=16))
    back = _shape(_tuple(shape))
    assert back.kind == "points" and back.content_hash() == shape.content_hash()
    np.testing.assert_array_equal(back.weights, shape.weights)


def test_a_spectral_distance_of_point_sets_and_its_gradients():
    (x, wx), (y, wy) = _cloud(80, 3, seed=17), _cloud(60, 3, seed=18, shift=0.2)
    S, T = from_points(x, wx), from_points(y, wy)
    metric = {"metric": "measure", "lengthscale": 0.5}
    spectral = engine.squared_distance(S, T, {**metric, "method": "spectral"}, gradient="both")
    exact = engine.squared_distance(S, T, {**metric, "precision": "double"}, gradient="both")
    want = ref.squared_distance(metric, (x, wx), (y, wy))[0]
    assert abs(spectral.squared_distance - want) <= spectral.error_bound + spectral.error_estimate
    for got, expected in (
        (spectral.source_gradient, exact.source_gradient),
        (spectral.target_gradient, exact.target_gradient),
    ):
        assert np.abs(got - expected).max() <= 1e-7 * np.abs(expected).max()


def test_the_cli_writes_point_sets_as_they_can_be_and_refuses_vtk_before_it_starts(tmp_path):
    import subprocess
    import sys

    paths = []
    for k in range(2):
        x, w = _cloud(30, 2, seed=20 + k)
        p = tmp_path / f"p{k}.csv"
        p.write_text("x,y,w\n" + "".join(f"{a!r},{b!r},{c!r}\n" for (a, b), c in zip(x.tolist(), w.tolist())))
        paths.append(p)
    cmd = [sys.executable, "-m", "service", "register", *map(str, paths), "--deformation-lengthscale", "1"]
    cmd += ["--noise-std", "0.1", "--max-iterations", "3"]
    refused = subprocess.run([*cmd, "-o", str(tmp_path / "out.vtk")], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "VTK output holds surfaces and curves" in refused.stderr and "iteration" not in refused.stderr
    done = subprocess.run([*cmd, "-o", str(tmp_path / "out.csv")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    back = read_shape(tmp_path / "out.csv")
    assert back.kind == "points" and back.n_vertices == 30
    np.testing.assert_array_equal(back.weights, read_shape(paths[0]).weights)
