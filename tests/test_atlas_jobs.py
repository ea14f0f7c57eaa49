"""POST /atlases over HTTP: the job's progress and result, its modes, the template stored,
the medoid template, several objects, cancel and resume, another tenant's shapes refused and
every bad request refused before a job exists; /jobs/{id}/summary on a matrix job against a
direct numpy computation."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.compute import statistics
from service.settings import Settings

from factories import deform, ellipse
from helpers import assert_problem, upload_arrays, wait

METRIC = {"metric": "currents", "lengthscale": 0.3}
DEFORMATION = {"lengthscale": 0.6, "spacing": 0.6, "time_points": 6}


@pytest.fixture()
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "store", allowed_hosts="testserver"))) as c:
        yield c


def cohort(client, n=4):
    """A template ellipse and n subjects deformed from it: (template id, subject ids)."""
    x, e = ellipse(30)
    template = upload_arrays(client, x, e, name="template.vtk")["id"]
    subjects = [upload_arrays(client, deform(x, 0.08, seed=s), e, name=f"s{s}")["id"] for s in range(n)]
    return template, subjects


def test_an_atlas_job_runs_and_answers(client):
    template, subjects = cohort(client)
    body = {
        "subjects": subjects,
        "template": template,
        "metric": METRIC,
        "deformation": DEFORMATION,
        "noise_std": 0.05,
        "max_iterations": 30,
        "store_result": True,
    }
    r = client.post("/atlases", json=body)
    assert r.status_code == 202, r.text
    job = r.json()["job_id"]
    status = wait(client, job)
    assert status["status"] == "succeeded" and status["kind"] == "atlas"
    assert status["progress"]["max_iterations"] == 30 and status["registration"]["J"] > 0
    res = client.get(f"/jobs/{job}/result").json()
    assert res["subject_ids"] == subjects and res["template_ids"] == template
    assert len(res["subjects"]) == 4 and np.shape(res["momenta"])[0] == 4
    assert res["J"] < res["history"][0]["J"]
    assert np.isclose(res["J"], res["weighted_data_term"] + res["regularity"])
    assert np.isclose(res["weighted_data_term"], res["data_term"] / 0.05**2)
    assert res["orientation"] == [{"object": 0, "orientation": "with", "subjects_against": 0}]
    assert np.shape(res["template_vertices"]) == (30, 2)
    stored = client.get(f"/shapes/{res['template_shape_id']}").json()
    assert stored["name"] == "template-atlas" and stored["n_vertices"] == 30
    geometry = client.get(f"/shapes/{res['template_shape_id']}/geometry?format=json").json()
    assert np.allclose(geometry["vertices"], res["template_vertices"])
    modes = client.get(f"/jobs/{job}/modes").json()
    assert modes == res["statistics"]
    assert abs(sum(modes["explained_variance"]) - 1) < 1e-9 and len(modes["scores"]) == 4
    assert np.allclose(np.sum(modes["scores"], axis=0), 0, atol=1e-6)
    assert len(modes["modes"][0]["meshes"]) == 4
    assert res["template_elements"] == client.get(f"/shapes/{template}/geometry?format=json").json()["edges"]
    png = client.get(f"/jobs/{job}/atlas.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    import io

    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png.content)).convert("L"))
    assert image.shape[1] >= 800 and (image < 128).mean() > 0.005  # lines and bars drawn, not a blank page
    grouped = client.get(f"/jobs/{job}/atlas.png", params={"groups": ["a", "a", "b", "b"]})
    assert grouped.status_code == 200 and grouped.content != png.content
    assert_problem(client.get(f"/jobs/{job}/atlas.png", params={"groups": ["a"]}), 422)


def test_the_medoid_template_and_several_objects(client):
    x, e = ellipse(24)
    inner = 0.5 * x
    subjects = [
        [
            upload_arrays(client, deform(x, 0.05, seed=s), e)["id"],
            upload_arrays(client, deform(inner, 0.03, s), e)["id"],
        ]
        for s in range(3)
    ]
    body = {
        "subjects": subjects,
        "template": "medoid",
        "metric": [METRIC, {"metric": "varifold", "orientation": "unoriented", "lengthscale": 0.2}],
        "deformation": DEFORMATION,
        "noise_std": [0.1, 0.05],
        "max_iterations": 10,
        "freeze_control_points": True,
    }
    job = client.post("/atlases", json=body).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    res = client.get(f"/jobs/{job}/result").json()
    assert res["template_ids"] in subjects and res["subject_ids"] == subjects
    assert len(res["template_vertices"]) == 2 and len(res["subjects"][0]["data_terms"]) == 2
    assert res["deformation"]["freeze_control_points"] is True
    assert len(res["orientation"]) == 2 and res["orientation"][1]["orientation"] == "not-compared"


def test_an_atlas_is_cancelled_and_resumed(client):
    template, subjects = cohort(client, 3)
    body = {
        "subjects": subjects,
        "template": template,
        "metric": {"metric": "currents", "lengthscale": 0.05},
        "deformation": {"lengthscale": 0.1, "time_points": 6},
        "noise_std": 0.001,
        "max_iterations": 100000,
        "tolerance": 0,
    }
    job = client.post("/atlases", json=body).json()["job_id"]
    deadline = time.monotonic() + 60
    while (client.get(f"/jobs/{job}").json()["registration"] or {}).get("iteration", 0) < 3:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert client.delete(f"/jobs/{job}").json()["status"] == "cancelled"
    done = wait(client, job)["progress"]["iteration"]
    assert client.post(f"/jobs/{job}/resume").json()["status"] in (
        "queued",
        "running",
    )  # the runner may take it at once
    deadline = time.monotonic() + 60
    while client.get(f"/jobs/{job}").json()["progress"]["iteration"] <= done + 2:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    history_start = client.get(f"/jobs/{job}").json()["registration"]["iteration"]
    assert history_start > done  # counted on from the checkpoint, not from 0
    client.delete(f"/jobs/{job}")
    assert wait(client, job)["status"] == "cancelled"


@pytest.mark.parametrize(
    "change, status, detail",
    [
        ({"subjects": []}, 422, "subjects"),
        ({"template": "medoid", "subjects": ["S0"]}, 422, 'template "medoid" needs at least two subjects'),
        ({"subjects": [["S0", "S1"], ["S2", "S3"]]}, 422, "the template has 1 objects and subject 0 2"),
        ({"subjects": [["S0"], "S1"]}, 422, "subjects.0: Input should be a valid string"),
        ({"noise_std": [0.1, 0.2]}, 422, "2 noise_std values for 1 objects"),
        ({"metric": {"metric": "currents", "lengthscale": 0.3, "method": "spectral"}}, 422, "method"),
        ({"template_gradient": "smooth"}, 422, "template_gradient"),
        ({"sobolev_lengthscale": 1e-300}, 422, "sobolev_lengthscale 1e-300 is outside"),
        ({"noise_std": 1e-300}, 422, "noise_std"),
        ({"subjects": ["S0", "missing"]}, 404, "missing"),
        ({"max_iterations": 100000, "deformation": {"lengthscale": 0.6, "spacing": 0.001}}, 422, "control points"),
    ],
)
def test_bad_atlases_are_refused_before_a_job_exists(client, change, status, detail):
    template, subjects = cohort(client, 4)
    body = {"subjects": subjects[:2], "template": template, "metric": METRIC, "deformation": DEFORMATION}
    ids = {f"S{i}": s for i, s in enumerate(subjects)}

    def fill(v):
        if isinstance(v, list):
            return [fill(i) for i in v]
        return ids.get(v, v) if isinstance(v, str) else v

    body.update({k: fill(v) for k, v in change.items()})
    r = client.post("/atlases", json=body)
    assert r.status_code in (status, 413), r.text
    assert detail in r.json()["detail"]
    assert client.get("/jobs").json()["jobs"] == []


def test_a_caller_cannot_put_another_callers_shapes_into_its_atlas(tmp_path):
    settings = Settings(data_dir=tmp_path / "store", api_keys="alice,bob", allowed_hosts="testserver")
    with TestClient(create_app(settings)) as c:
        x, e = ellipse(20)
        bob = c.post(
            "/shapes", json={"vertices": x.tolist(), "edges": e.tolist()}, headers={"Authorization": "Bearer bob"}
        ).json()["id"]
        alice = c.post(
            "/shapes",
            json={"vertices": deform(x, 0.1, 1).tolist(), "edges": e.tolist()},
            headers={"Authorization": "Bearer alice"},
        ).json()["id"]
        body = {"subjects": [alice, bob], "template": alice, "metric": METRIC, "deformation": DEFORMATION}
        r = c.post("/atlases", json=body, headers={"Authorization": "Bearer alice"})
        assert_problem(r, 404)
        assert bob in r.json()["detail"]
        assert c.get("/jobs", headers={"Authorization": "Bearer alice"}).json()["jobs"] == []


def test_a_matrix_summary_is_the_numpy_medoid_and_kernel_pca(client):
    _, subjects = cohort(client, 6)
    job = client.post("/matrices", json={"shapes": subjects, "metric": METRIC}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    d2 = np.asarray(client.get(f"/jobs/{job}/result").json()["squared_distances"])
    summary = client.get(f"/jobs/{job}/summary?nearest=2").json()
    assert summary["medoid"]["id"] == subjects[int(np.argmin(d2.sum(axis=1)))]
    n = len(d2)
    c = np.eye(n) - 1.0 / n
    w = np.sort(np.linalg.eigvalsh(-0.5 * c @ d2 @ c))[::-1]
    w = w[w > 1e-12 * w[0]][: n - 1]
    assert np.allclose(summary["eigenvalues"], w, rtol=1e-9)
    assert np.allclose(summary["explained_variance"], w / w.sum(), rtol=1e-9)
    assert np.allclose(np.sum(summary["scores"], axis=0), 0, atol=1e-9 * np.abs(d2).max())
    for i, row in enumerate(summary["nearest"]):
        want = [subjects[j] for j in statistics.nearest(d2, 2)[i]]
        assert [r["id"] for r in row] == want
    assert_problem(client.get(f"/jobs/{job}/modes"), 409)
    assert_problem(client.get(f"/jobs/{job}/summary?nearest=-1"), 422)


def test_the_client_runs_an_atlas_and_reads_its_modes_and_a_summary(tmp_path):
    from service.interfaces.client import Client

    from helpers import Server, free_port

    with Server(tmp_path, free_port()) as server:
        c = Client(server.url)
        x, e = ellipse(24)
        records = [c.upload((deform(x, 0.08, seed=s), e), name=f"s{s}") for s in range(3)]
        result = c.atlas(
            records, METRIC, DEFORMATION, template="medoid", noise_std=0.05, max_iterations=5, progress=False
        )
        assert result["template_vertices"].shape == (24, 2) and result["momenta"].shape[0] == 3
        modes = c.modes(result["job_id"])
        png = c.atlas_picture(result["job_id"], tmp_path / "atlas.png", groups=["x", "y", "x"])
        assert png[:4] == b"\x89PNG" and (tmp_path / "atlas.png").read_bytes() == png
        assert modes["scores"].shape[0] == 3
        matrix = c.matrix([r["id"] for r in records], METRIC, progress=False)
        summary = c.summary(matrix.job_id, nearest=1)
        assert summary["medoid"]["id"] in [r["id"] for r in records] and len(summary["nearest"][0]) == 1


def test_the_cli_builds_an_atlas_of_files(tmp_path):
    import json
    import subprocess
    import sys

    x, e = ellipse(24)
    files = []
    for s in range(3):
        path = tmp_path / f"s{s}.json"
        path.write_text(json.dumps({"vertices": deform(x, 0.08, seed=s).tolist(), "edges": e.tolist()}))
        files.append(str(path))
    out, png, full = tmp_path / "template.vtk", tmp_path / "atlas.png", tmp_path / "atlas.json"
    cmd = [sys.executable, "-m", "service", "atlas", *files, "--lengthscale", "0.3", "--deformation-lengthscale"]
    cmd += ["0.6", "--noise-std", "0.05", "--max-iterations", "5", "-o", str(out), "--plot", str(png)]
    cmd += ["--json", str(full)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["template"] in files and summary["iterations"] <= 5 and summary["output"] == str(out)
    assert out.read_bytes().startswith(b"# vtk DataFile") and png.read_bytes()[:4] == b"\x89PNG"
    assert json.loads(full.read_text())["subject_files"] == files
    bad = subprocess.run(
        [*cmd[:4], files[0], "--lengthscale", "0.3", "--deformation-lengthscale", "0.6"],
        text=True,
        capture_output=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "medoid" in bad.stderr


def test_an_atlas_works_on_whitened_momenta_unless_told_otherwise(client):
    """An atlas's deformation without momenta_variables is whitened (a registration's:
    momenta), through the API and build_atlas alike; one that names them is obeyed."""
    from service.compute.atlas import build_atlas
    from service.compute.device import default_device
    from service.domain.shapes import from_arrays

    template, subjects = cohort(client, 3)
    body = {"subjects": subjects, "template": template, "metric": METRIC, "max_iterations": 3}
    answers = {}
    for variables in (None, "momenta", "whitened"):
        deformation = DEFORMATION if variables is None else {**DEFORMATION, "momenta_variables": variables}
        job = client.post("/atlases", json={**body, "deformation": deformation}).json()["job_id"]
        assert wait(client, job)["status"] == "succeeded"
        answers[variables] = client.get(f"/jobs/{job}/result").json()
    assert answers[None]["deformation"]["momenta_variables"] == "whitened"
    assert answers["momenta"]["deformation"]["momenta_variables"] == "momenta"
    Js = {k: [h["J"] for h in a["history"]] for k, a in answers.items()}
    assert Js[None] == Js["whitened"] and Js[None] != Js["momenta"]
    x, e = ellipse(30)
    direct = build_atlas(
        from_arrays(x, edges=e),
        [from_arrays(deform(x, 0.08, seed=s), edges=e) for s in range(3)],
        METRIC,
        DEFORMATION,
        1.0,
        default_device(),
        max_iterations=3,
    )
    assert [h["J"] for h in direct.history] == Js[None]
