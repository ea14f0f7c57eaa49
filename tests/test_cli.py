"""The `currents distance` command, run as a real process on real files."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from service.compute import engine

from factories import deform, ellipse, icosphere, shape, write_vtk

pytestmark = pytest.mark.slow  # starts processes


def run(*args):
    return subprocess.run([sys.executable, "-m", "service", *map(str, args)], capture_output=True, text=True)


def test_distance_between_two_files_prints_the_api_answer(tmp_path, device):
    x, f = icosphere(2)
    y = deform(x, 0.1, seed=1)
    a, b = tmp_path / "a.ply", tmp_path / "b.obj"
    a.write_bytes(trimesh.Trimesh(x, f, process=False).export(file_type="ply"))
    b.write_text(trimesh.Trimesh(y, f, process=False).export(file_type="obj"))
    out = run("distance", a, b, "--lengthscale", "0.4", "--precision", "double", "--gradient", "both")
    assert out.returncode == 0, out.stderr
    answer = json.loads(out.stdout)
    assert set(answer) == {
        "source",
        "target",
        "metric",
        "squared_distance",
        "distance",
        "source_gradient",
        "target_gradient",
        "error_bound",
        "source_gradient_error_bound",
        "target_gradient_error_bound",
        "precision_used",
        "elapsed_ms",
    }
    assert answer["source_gradient_error_bound"] == answer["target_gradient_error_bound"] == 0.0  # nothing skipped
    assert answer["source"] == str(a) and answer["target"] == str(b)
    assert answer["metric"] == {"metric": "currents", "kernel": "gaussian", "lengthscale": 0.4, "precision": "double"}
    want = engine.squared_distance(
        shape(x, f),
        shape(np.asarray(y, np.float32).astype(float), f),
        {"lengthscale": 0.4, "precision": "double"},
        gradient="both",
        device=device,
    )
    # the OBJ text holds y to the digits trimesh writes
    assert abs(answer["squared_distance"] - want.squared_distance) <= 1e-6 * sum(want.self_energies)
    assert abs(answer["distance"] - answer["squared_distance"] ** 0.5) < 1e-15
    assert np.shape(answer["source_gradient"]) == (len(x), 3)
    assert np.shape(answer["target_gradient"]) == (len(x), 3)


def test_multiscale_varifold_on_vtk_curves(tmp_path):
    x, e = ellipse(30)
    a = write_vtk(tmp_path / "a.vtk", x, e.tolist())
    b = write_vtk(tmp_path / "b.vtk", deform(x, 0.1, seed=2), e.tolist(), binary=True)
    out = run(
        "distance",
        a,
        b,
        "--metric",
        "varifold",
        "--orientation",
        "unoriented",
        "--lengthscale",
        "0.5",
        "0.25",
        "--gradient",
        "none",
    )
    assert out.returncode == 0, out.stderr
    answer = json.loads(out.stdout)
    assert answer["metric"]["lengthscale"] == [0.5, 0.25] and answer["source_gradient"] is None
    assert answer["squared_distance"] > 0


def test_errors_name_the_file_and_the_problem(tmp_path):
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n")
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"vertices": [[0, 0, 1], [1, 0, 1], [0, 1, 1]], "faces": [[0, 1, 2]]}))
    out = run("distance", bad, good, "--lengthscale", "1")
    assert out.returncode == 2
    assert out.stderr.strip() == f"currents distance: {bad}: vertex 2 has a non-finite coordinate (NaN or infinity)"
    out = run("distance", good, good, "--lengthscale", "1", "--metric", "currents", "--orientation", "oriented")
    assert out.returncode == 2
    assert out.stderr.strip() == "currents distance: orientation applies to metric 'varifold' only"


def test_matrix_command_writes_npy_and_json(tmp_path, device):
    x, e = ellipse(30)
    paths = [write_vtk(tmp_path / f"c{k}.vtk", deform(x, 0.2, seed=k), e.tolist()) for k in range(4)]
    out = run("matrix", *paths, "--lengthscale", "0.3", "-o", tmp_path / "m.npy")
    assert out.returncode == 0, out.stderr
    d2 = np.load(tmp_path / "m.npy")
    assert d2.shape == (4, 4) and np.all(np.diag(d2) == 0) and np.array_equal(d2, d2.T)
    want = engine.squared_distance(
        shape(deform(x, 0.2, seed=0), e),
        shape(deform(x, 0.2, seed=3), e),
        {"lengthscale": 0.3},
        gradient="none",
        device=device,
    )
    assert abs(d2[0, 3] - want.squared_distance) <= 1e-5 * sum(want.self_energies)
    out = run("matrix", *paths, "--lengthscale", "0.3", "--metric", "normal_cycles", "-o", tmp_path / "m.json")
    assert out.returncode == 0, out.stderr
    body = json.loads((tmp_path / "m.json").read_text())
    assert body["rows"] == [str(p) for p in paths] and np.shape(body["squared_distances"]) == (4, 4)
    assert body["metric"]["metric"] == "normal_cycles"
    bad = run("matrix", paths[0], "--lengthscale", "0.3", "-o", tmp_path / "m.xlsx")
    assert bad.returncode == 2 and "-o must name a .json, .npy, .npz, .csv file" in bad.stderr
