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
        "method",
        "error_estimate",
        "elapsed_ms",
    }
    assert (answer["method"], answer["error_estimate"]) == ("exact", None)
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


def test_matrix_command_plots_without_an_output_file_and_labels_by_name(tmp_path):
    """--plot alone was refused (-o was required); CSV labels were full paths."""
    x, e = ellipse(24)
    (tmp_path / "b").mkdir()
    paths = [write_vtk(tmp_path / "a.vtk", x, e), write_vtk(tmp_path / "b" / "b.vtk", deform(x, 0.2, seed=1), e)]
    paths.append(write_vtk(tmp_path / "a2.vtk", deform(x, 0.1, seed=2), e))
    out = run("matrix", *paths, "--lengthscale", "0.3", "--plot", tmp_path / "h.png")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "h.png").read_bytes()[:4] == b"\x89PNG"
    rows = out.stdout.strip().splitlines()  # the CSV on stdout
    assert [r.split(",")[0] for r in rows[1:]] == ["a.vtk", "b.vtk", "a2.vtk"]
    assert np.loadtxt(rows[1:], delimiter=",", usecols=(1, 2, 3)).shape == (3, 3)
    out = run("matrix", *paths, "--lengthscale", "0.3", "-o", tmp_path / "m.csv")
    assert (tmp_path / "m.csv").read_text().splitlines()[1].startswith("a.vtk,")


def test_same_named_files_keep_their_paths_as_labels(tmp_path):
    x, e = ellipse(20)
    (tmp_path / "one").mkdir(), (tmp_path / "two").mkdir()
    paths = [write_vtk(tmp_path / d / "s.vtk", deform(x, 0.1, seed=k), e) for k, d in enumerate(("one", "two"))]
    out = run("matrix", *paths, "--lengthscale", "0.3")
    assert [r.split(",")[0] for r in out.stdout.strip().splitlines()[1:]] == [str(p) for p in paths]


def test_distance_on_a_terminal_prints_a_summary_and_json_when_asked(tmp_path):
    """A terminal got kilobytes of gradient JSON; pipes and --json keep the whole answer."""
    import os
    import pty

    x, e = ellipse(200)
    a, b = write_vtk(tmp_path / "a.vtk", x, e), write_vtk(tmp_path / "b.vtk", deform(x, 0.2, seed=1), e)

    def on_a_terminal(*extra):
        leader, follower = pty.openpty()
        cmd = [sys.executable, "-m", "service", "distance", str(a), str(b), "--lengthscale", "0.3", *extra]
        proc = subprocess.Popen(cmd, stdout=follower, stderr=subprocess.DEVNULL)
        os.close(follower)
        chunks = []  # read while it writes: a terminal holds only a few KB
        while True:
            try:
                chunk = os.read(leader, 65536)
            except OSError:  # the writer is gone: everything was read
                break
            if not chunk:
                break
            chunks.append(chunk)
        os.close(leader)
        assert proc.wait(60) == 0
        return b"".join(chunks).decode()

    summary = on_a_terminal()
    assert "squared distance" in summary and len(summary) < 1000
    whole = json.loads(on_a_terminal("--json"))
    piped = json.loads(run("distance", a, b, "--lengthscale", "0.3").stdout)
    rows, cols = np.shape(whole["source_gradient"])  # VTK files hold a z column
    assert rows == 200 and f"source gradient  {rows} x {cols}" in summary
    assert whole["squared_distance"] == piped["squared_distance"]
    assert f"{piped['squared_distance']:.10g}" in summary


def test_without_a_lengthscale_the_cli_uses_and_prints_the_suggested_one(tmp_path):
    x, e = ellipse(40)
    y = deform(4.0 * x, 0.3, seed=2)
    a, b = write_vtk(tmp_path / "a.vtk", 4.0 * x, e), write_vtk(tmp_path / "b.vtk", y, e)
    out = run("distance", a, b)
    assert out.returncode == 0, out.stderr
    diameter = float(np.mean([np.linalg.norm(np.ptp(v, axis=0)) for v in (4.0 * x, y)]))  # the median of two
    assert "--lengthscale not given" in out.stderr and f"{diameter:.4g}" in out.stderr
    answer = json.loads(out.stdout)
    assert answer["metric"]["lengthscale"] == pytest.approx(0.1 * diameter, rel=1e-2)
    given = json.loads(run("distance", a, b, "--lengthscale", str(answer["metric"]["lengthscale"])).stdout)
    assert given["squared_distance"] == answer["squared_distance"]
