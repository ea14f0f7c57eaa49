"""The Python client against a real uvicorn process (uploads of every kind, distance,
matrix with progress, errors, keys), and the in-process API on trimesh meshes and arrays."""

import time

import numpy as np
import pytest
import trimesh

import service
from service.interfaces.client import Client, ServiceError

from factories import deform, ellipse, icosphere, write_vtk
from helpers import Server, free_port


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("store"), free_port()) as s:
        yield s


@pytest.mark.slow
def test_the_client_uploads_computes_and_labels(server, tmp_path, capsys):
    x, f = icosphere(2)
    y = deform(x, 0.2, seed=3)
    e = ellipse(20)
    path = write_vtk(tmp_path / "ring.vtk", *e)
    with Client(server.url) as c:
        a = c.upload(trimesh.Trimesh(x, f, process=False), name="ball")["id"]
        b = c.upload((y, f), name="blob")["id"]
        ring = c.upload(path)
        assert ring["kind"] == "curve" and ring["names"] == ["ring.vtk"]
        z = np.concatenate([e[0], np.zeros((len(e[0]), 1))], 1)  # VTK holds a z column
        assert c.upload((z, e[1]))["id"] == ring["id"]  # the same geometry, as arrays
        assert {s["id"] for s in c.shapes()} == {a, b, ring["id"]}
        d = c.distance(a, b, {"lengthscale": 0.4, "precision": "double"}, gradient="both")
        want = service.distance((x, f), (y, f), {"lengthscale": 0.4, "precision": "double"}, gradient="both")
        assert d.squared_distance == want.squared_distance and d.error_bound == want.error_bound
        assert isinstance(d.source_gradient, np.ndarray) and d.source_gradient.shape == (len(x), 3)
        assert np.array_equal(d.target_gradient, want.target_gradient)
        m = c.matrix([a, b, a], {"lengthscale": 0.4}, progress=True)
        assert m.squared_distances.shape == (3, 3) and m.squared_distances[0, 2] == 0
        assert m.row_labels == ["ball", "blob", "ball"] and m.rows == [a, b, a]
        assert m.squared_distances[0, 1] == c.distance(a, b, {"lengthscale": 0.4}).squared_distance
        assert "pair" in capsys.readouterr().err  # tqdm's progress
        png = c.heatmap(m.job_id, tmp_path / "h.png")
        assert png[:4] == b"\x89PNG" and (tmp_path / "h.png").read_bytes() == png
        coords, stress, labels = c.embedding(m.job_id, tmp_path / "e.png")
        assert coords.shape == (3, 2) and stress >= 0 and labels == m.row_labels
        frame = m.to_pandas()
        assert list(frame.index) == m.row_labels and frame.shape == (3, 3) and frame.iloc[0, 2] == 0
        v, g = c.geometry(b)
        assert np.array_equal(v, y) and np.array_equal(g, f)
        assert m.method == "exact" and m.error_estimates is None
        spectral = c.matrix([a, b], {"lengthscale": 0.4, "method": "spectral"}, progress=False)
        assert spectral.method == "spectral" and spectral.error_estimates.shape == (2, 2)
        near = c.nearest(a, {"lengthscale": 0.4, "method": "exact"}, k=5)
        assert [n["id"] for n in near["results"]] == [b] and near["results"][0]["name"] == "blob"
        assert near["results"][0]["squared_distance"] == m.squared_distances[0, 1]
        # auto, now that both spectra are kept: the cost model may take the spectral path
        near = c.nearest(a, {"lengthscale": 0.4}, k=5)
        hit = near["results"][0]
        slack = hit["error_bound"] + (hit["error_estimate"] or 0) + m.error_bounds[0, 1]
        assert abs(hit["squared_distance"] - m.squared_distances[0, 1]) <= slack
        with pytest.raises(ServiceError) as err:
            c.distance(a, ring["id"], {"lengthscale": 0.4})
        assert (err.value.status, err.value.code) == (422, "incompatible-shapes")
        with pytest.raises(ServiceError) as err:
            c.distance(a, b, {"lengthscale": -1})
        assert err.value.code == "invalid-metric" and err.value.problem["field"] == "lengthscale"
        c.delete(ring["id"])
        with pytest.raises(ServiceError) as err:
            c.delete(ring["id"])
        assert err.value.status == 404


@pytest.mark.slow
def test_the_client_registers_and_follows_the_iterations(server, capsys):
    x, e = ellipse(30)
    y = deform(x, 0.15, seed=4)
    metric, deformation = {"lengthscale": 0.3, "precision": "double"}, {"lengthscale": 0.5}
    with Client(server.url) as c:
        a, b = c.upload((x, e), name="ring")["id"], c.upload((y, e))["id"]
        r = c.register(a, b, metric, deformation, noise_std=0.05, max_iterations=15, store_result=True)
        assert "iteration" in capsys.readouterr().err  # tqdm's progress
        assert isinstance(r["deformed_vertices"], np.ndarray) and r["deformed_vertices"].shape == (30, 2)
        assert r["J"] < r["history"][0]["J"] and len(r["history"]) == r["iterations"] + 1
        v, _ = c.geometry(r["shape_id"])
        np.testing.assert_allclose(v, r["deformed_vertices"], rtol=1e-12)
        local = service.register((x, e), (y, e), metric, deformation, noise_std=0.05, max_iterations=15)
        assert local.J == pytest.approx(r["J"], rel=1e-9)
        with pytest.raises(ServiceError) as err:
            c.register(a, b, metric, {"lengthscale": -1})
        assert err.value.status == 422


@pytest.mark.slow
def test_the_client_sends_its_key(tmp_path, monkeypatch):
    with Server(tmp_path / "store", free_port(), CURRENTS_API_KEYS="s3cret") as s:
        with Client(s.url) as anonymous, pytest.raises(ServiceError) as err:
            anonymous.shapes()
        assert err.value.status == 401
        monkeypatch.setenv("CURRENTS_API_KEY", "s3cret")
        with Client(s.url) as c:
            assert c.shapes() == []


def test_the_in_process_api_takes_meshes_arrays_and_paths(tmp_path, device):
    x, f = icosphere(1)
    y = deform(x, 0.2, seed=4)
    mesh = trimesh.Trimesh(y, f, process=False)
    path = tmp_path / "y.ply"
    path.write_bytes(mesh.export(file_type="ply"))
    spec = {"lengthscale": 0.5, "precision": "double"}
    r = service.distance((x, f), mesh, spec)
    assert r.source_gradient.shape == (len(x), 3)
    assert service.distance((x, f), path, spec).squared_distance == pytest.approx(r.squared_distance, rel=1e-6)
    d2 = service.matrix([(x, f), mesh, (x, f)], spec)
    assert d2.shape == (3, 3) and d2[0, 1] == r.squared_distance and d2[0, 2] == 0
    d2, bounds = service.matrix([(x, f), mesh], spec, with_bounds=True)
    assert bounds.shape == (2, 2) and np.all(bounds >= 0)


def test_the_client_is_at_the_top_of_the_package():
    import service

    assert service.Client is Client and service.ServiceError is ServiceError


def test_the_client_registers_several_objects_given_as_records(server):
    x, e = ellipse(24)
    small = 0.4 * x + [1.6, 0.0]
    metric, deformation = {"lengthscale": 0.3, "precision": "double"}, {"lengthscale": 0.6}
    with Client(server.url) as c:
        sources = [c.upload((x, e)), c.upload((small, e))]  # records, as upload returns them
        targets = [c.upload((deform(x, 0.1, seed=1), e)), c.upload((deform(small, 0.05, seed=2), e))]
        r = c.register(sources, targets, metric, deformation, [0.1, 0.05], 8, store_result=True, progress=False)
        assert [v.shape for v in r["deformed_vertices"]] == [(24, 2), (24, 2)]
        assert len(r["shape_id"]) == 2 and len(r["data_terms"]) == 2
        for sid, v in zip(r["shape_id"], r["deformed_vertices"]):
            np.testing.assert_allclose(c.geometry(sid)[0], v, rtol=1e-12)


def test_every_client_method_takes_ids_records_paths_and_arrays(server, tmp_path):
    """Records as ``upload`` returns them, paths and arrays are shapes wherever ids are
    (matrix took only ids: records gave one 'valid string' error each)."""
    x, e = ellipse(24)
    y = deform(x, 0.1, seed=5)
    path = write_vtk(tmp_path / "other.vtk", y, e)
    metric = {"lengthscale": 0.4, "precision": "double"}
    with Client(server.url) as c:
        a, b = c.upload((x, e), name="first"), c.upload(path)
        m = c.matrix([a, b, str(path)], metric, progress=False)
        assert m.rows == [a["id"], b["id"], b["id"]]
        by_id = c.matrix([a["id"], b["id"]], metric, columns=[b["id"]], progress=False)
        by_record = c.matrix([a, path], metric, columns=[b], progress=False)
        assert np.array_equal(by_id.squared_distances, by_record.squared_distances)
        d = c.distance((x, e), path, metric)
        assert d.squared_distance == c.distance(a["id"], b["id"], metric).squared_distance
        assert [n["id"] for n in c.nearest(a, metric, among=[b, path])["results"]] == [b["id"]]
        with pytest.raises(TypeError, match="a shape is an id"):
            c.distance(3.5, a, metric)


def test_the_client_answers_a_registration_as_a_typed_result(server):
    x, e = ellipse(24)
    metric, deformation = {"lengthscale": 0.3, "precision": "double"}, {"lengthscale": 0.5}
    with Client(server.url) as c:
        r = c.register((x, e), (deform(x, 0.1, seed=6), e), metric, deformation, 0.05, 6, progress=False)
        assert isinstance(r, service.interfaces.client.Registration)
        assert r.control_points.shape == r.momenta.shape and r.momenta.shape[1] == 2
        assert r.deformed_vertices.shape == (24, 2) and r.iterations == len(r.history) - 1
        assert r.J == r["J"] == r.raw["J"] and r["evaluations"] == r.raw["evaluations"]
        assert r.J == pytest.approx(r.data_term / 0.05**2 + r.regularity, rel=1e-12)
        assert c.overlay(r.job_id)[:4] == b"\x89PNG"


def test_the_client_and_the_in_process_api_take_point_sets_as_arrays(server, device):
    """A point set as ``(points, weights)`` (the weights one-dimensional) or points alone."""
    rng = np.random.default_rng(3)
    x, w = rng.normal(size=(30, 3)), rng.uniform(0.5, 2.0, 30)
    y = x + 0.1
    metric = {"metric": "measure", "lengthscale": 0.5, "precision": "double"}
    with Client(server.url) as c:
        a, b = c.upload((x, w), name="weighted"), c.upload(y)
        assert (a["kind"], b["kind"]) == ("points", "points")
        points, weights = c.geometry(a["id"])
        np.testing.assert_array_equal(points, x)
        np.testing.assert_array_equal(weights, w)
        remote = c.distance(a, b, metric)
    local = service.distance((x, w), y, metric)
    assert remote.squared_distance == pytest.approx(local.squared_distance, rel=1e-12)
    np.testing.assert_allclose(remote.source_gradient, local.source_gradient, rtol=1e-10, atol=1e-12)


def test_the_client_lists_cancels_resumes_and_deletes_jobs(server, monkeypatch):
    import service.interfaces.client as client_module

    from helpers import endless_registration

    x, e = ellipse(40)
    with Client(server.url) as c:
        a, b = c.upload((x, e)), c.upload((deform(x, 0.2, seed=9), e))
        job = c.http.post("/registrations", json=endless_registration(a["id"], b["id"])).json()["job_id"]
        assert job in [j["job_id"] for j in c.jobs()] and c.job(job)["kind"] == "registration"
        assert c.cancel(job)["status"] in ("running", "cancelled", "queued")
        for _ in range(200):
            if c.job(job)["status"] == "cancelled":
                break
            time.sleep(0.05)
        assert c.job(job)["status"] == "cancelled" and job in [j["job_id"] for j in c.jobs("cancelled")]
        assert c.cancel(job)["status"] == "cancelled"  # an ended job is left as it is, not deleted
        assert c.resume(job)["status"] in ("queued", "running")
        c.delete_job(job)  # running again: cancelled, then deleted
        with pytest.raises(ServiceError) as err:
            c.job(job)
        assert err.value.status == 404

        # a caller that gives up while following (Ctrl-C) cancels the job it followed
        def interrupted(seconds):
            raise KeyboardInterrupt

        monkeypatch.setattr(client_module.time, "sleep", interrupted)
        metric = {"lengthscale": 0.05}
        with pytest.raises(KeyboardInterrupt):
            c.register(
                a, b, metric, {"lengthscale": 0.1}, noise_std=0.001, max_iterations=100000, tolerance=0, progress=False
            )
        monkeypatch.undo()
        newest = c.jobs()[0]
        for _ in range(200):
            if c.job(newest["job_id"])["status"] == "cancelled":
                break
            time.sleep(0.05)
        assert newest["kind"] == "registration" and c.job(newest["job_id"])["status"] == "cancelled"
