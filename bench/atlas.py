"""The deterministic atlas through POST /atlases, next to Deformetrica 4.3's figures, and how
an iteration's time grows with the number of subjects.

1. Deformetrica's skull atlas (its example atlas/landmark/2d/skulls: deformation and data
   kernel widths 20, noise 1, 11 time points, control points every 20 frozen, the Sobolev
   template gradient, L-BFGS tolerance 1e-4), the template re-oriented like its subjects
   (orient_template), currents, on the three skulls of CURRENTS_TEST_DATA: to convergence.
   Deformetrica's own figures (five skulls, one thread) beside, for scale.
2. Its brain-structures atlas (examples/atlas/landmark/3d/brain_structures: amygdala and
   hippocampus templates, currents of width 15, noise 10 and 6, deformation width 7,
   control points frozen), on the two subjects of CURRENTS_TEST_DATA (each of two objects).
3. The hippocampi of CURRENTS_TEST_DATA (73 subjects, the longitudinal study's template),
   deformation width 10, data width 5, noise 0.5, 11 time points: to convergence, with the
   modes' explained variance; and the time per iteration (median of the first iterations)
   against the number of subjects (8, 16, 32, 73), in process and (--dask) on two local
   Dask workers of one core each.

Deformetrica's kernel width w is sqrt(2) times the service's lengthscale.

    python bench/atlas.py                      # needs CURRENTS_TEST_DATA
    python bench/atlas.py --subjects 8 16      # only those cohort sizes in the scaling table
    python bench/atlas.py --deformetrica /path/to/venv/bin/python   # Deformetrica 4.3 on the same skulls
    python bench/atlas.py --optimiser --skip-cohort --json bench/results/atlas-optimiser-DATE.json
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import results_file  # noqa: E402

from service.compute.device import default_device  # noqa: E402

# Deformetrica 4.3, one thread, measured on its example's five skulls / four subjects (the issue's)
DEFORMETRICA = {
    "skulls": {"subjects": 5, "iterations": 50, "J": 12665.0, "attachment": 3718.0, "regularity": 8947.0, "s": 11.0},
    "brain": {"subjects": 4, "iterations": 28, "J": 37.6, "s": 8.3},
}
W = 1 / math.sqrt(2)  # a Deformetrica kernel width to the service's lengthscale


def run_job(client, body):
    t0 = time.perf_counter()
    r = client.post("/atlases", json=body)
    assert r.status_code == 202, r.text
    job = r.json()["job_id"]
    # one request waiting for the end (GET /jobs/{id}?wait=): no polls sharing the job's GIL
    while client.get(f"/jobs/{job}", params={"wait": 60}).json()["status"] in ("queued", "running"):
        pass
    status = client.get(f"/jobs/{job}").json()
    assert status["status"] == "succeeded", status
    return client.get(f"/jobs/{job}/result").json(), time.perf_counter() - t0


def upload(client, path: Path) -> str:
    return client.post("/shapes", files={"file": (path.name, path.read_bytes())}).json()["id"]


def report(case, res, wall, rows, extra=None):
    row = {
        "case": case,
        "subjects": len(res["subjects"]),
        "iterations": res["iterations"],
        "wall_s": wall,
        "in_job_s": res["elapsed_s"],
        "J0": res["history"][0]["J"],
        "J": res["J"],
        "weighted_data_term": res["weighted_data_term"],
        "regularity": res["regularity"],
        "converged": res["converged"],
        "message": res["message"],
        "orientation": res["orientation"],
        "explained_variance": res["statistics"]["explained_variance"][:5],
        # J and the job's clock at every iteration: when a run passed another's J
        "history": [[h["iteration"], h["elapsed_s"], h["J"]] for h in res["history"]],
        **(extra or {}),
    }
    rows.append(row)
    ev = ", ".join(f"{v:.3f}" for v in row["explained_variance"][:3])
    print(
        f"  {case}: {row['subjects']} subjects, {row['iterations']} iterations in {wall:.2f} s "
        f"({1000 * wall / max(row['iterations'], 1):.0f} ms each); J {row['J0']:.6g} -> {row['J']:.6g} "
        f"(attachment {row['weighted_data_term']:.6g}, regularity {row['regularity']:.6g}); "
        f"{res['message']}; modes {ev}",
        flush=True,
    )
    return row


# run by --deformetrica's Python (a venv of its own: Deformetrica 4.3 installed with --no-deps
# beside torch, numpy<2, scikit-learn, matplotlib, nibabel, pillow, psutil, vtk, pykeops
# 1.4.1 (--no-deps --no-build-isolation: its setup imports numpy), PyQt5 and setuptools<70):
# the same atlas from the same files, its log on stdout
DEFORMETRICA_RUN = """
import json, sys, time
import deformetrica as dfca
spec = json.loads(sys.argv[1])
d = dfca.Deformetrica(output_dir=spec["out"], verbosity="INFO")
objects = {k: {"deformable_object_type": o["type"], "kernel_type": "torch", "kernel_width": o["width"],
               "noise_std": o["noise"], "filename": o["template"], "attachment_type": "current"}
           for k, o in spec["objects"].items()}
dataset = {"dataset_filenames": [{k: f for k, f in s.items()} for s in spec["subjects"]],
           "subject_ids": [str(i) for i in range(len(spec["subjects"]))]}
dataset["dataset_filenames"] = [[s] for s in dataset["dataset_filenames"]]
t = time.perf_counter()
try:
    d.estimate_deterministic_atlas(objects, dataset, model_options=spec["model"], estimator_options=spec["estimator"])
except AttributeError as exc:  # 4.3 decodes scipy's message, a str in today's scipy: after the estimate
    print("after the estimate:", exc)
print("WALL", time.perf_counter() - t)
"""


def deformetrica(python: str, objects: dict, subjects: list[dict], model: dict, method: str) -> dict:
    """Deformetrica 4.3's deterministic atlas in its own Python, one thread: its iterations,
    last J (minus its log-likelihood) and its parts, and the wall time of the estimate."""
    import json
    import re
    import subprocess

    with tempfile.TemporaryDirectory() as out:
        spec = {
            "out": out,
            "objects": objects,
            "subjects": subjects,
            "model": model,
            "estimator": {
                "optimization_method_type": method,
                "max_iterations": 500,
                "convergence_tolerance": 1e-4,
                "use_sobolev_gradient": True,
            },
        }
        env = dict(os.environ, OMP_NUM_THREADS="1", QT_QPA_PLATFORM="offscreen")
        run = subprocess.run(
            [python, "-c", DEFORMETRICA_RUN, json.dumps(spec)], capture_output=True, text=True, env=env, timeout=1800
        )
    log = run.stdout + run.stderr
    found = re.findall(r"Log-likelihood = (\S+)\s+\[ attachment = (\S+) ; regularity = (\S+) \]", log)
    iterations = re.findall(r"Iteration: (\d+)", log)
    wall = re.findall(r"WALL (\S+)", log)
    if not found or not wall:
        raise RuntimeError(f"Deformetrica did not run: {log[-2000:]}")
    J, attachment, regularity = (-float(v) for v in found[-1])
    return {
        "method": method,
        "iterations": int(iterations[-1]) if iterations else 0,
        "J": J,
        "attachment": attachment,
        "regularity": regularity,
        "s": float(wall[-1]),
    }


def beside_deformetrica(python: str, objects: dict, files: list[dict], model: dict, res: dict, row: dict, what: str):
    """Deformetrica's L-BFGS and gradient ascent on the same atlas, each into ``row`` with
    when ours (``res``) first reached its J."""
    for method in ("ScipyLBFGS", "GradientAscent"):
        theirs = deformetrica(python, objects, files, model, method)
        at, it = first_reaching(res["history"], theirs["J"])
        row.setdefault("deformetrica_here", []).append({**theirs, "ours_reached_it_s": at, "at_iteration": it})
        reach = f"{at:.2f} s (iteration {it})" if at is not None else "never"
        print(
            f"  Deformetrica 4.3 ({method}, one thread, {what}): {theirs['iterations']} iterations in "
            f"{theirs['s']:.2f} s, J {theirs['J']:.6g} (attachment {theirs['attachment']:.6g}, regularity "
            f"{theirs['regularity']:.6g}); ours reached that J in {reach}",
            flush=True,
        )


def as_lines(path: Path, out: Path, flip: bool = False) -> str:
    """A curve or surface file as legacy VTK (a curve's edges as LINES, which Deformetrica's
    reader takes), flipped with ``flip``: the path written."""
    from service.compute.atlas import flipped
    from service.formats import writers
    from service.formats.readers import read_shape

    shape = read_shape(str(path))
    target = out / (("flipped-" if flip else "") + path.name)
    target.write_bytes(writers.write(flipped(shape) if flip else shape, "vtk")[0])
    return str(target)


def first_reaching(history: list[dict], J: float):
    for h in history:
        if h["J"] <= J:
            return h["elapsed_s"], h["iteration"]
    return None, None


BODY_SKULLS = {
    "metric": {"metric": "currents", "lengthscale": 20 * W, "precision": "double"},
    "deformation": {"lengthscale": 20 * W, "spacing": 20.0, "time_points": 11},
    "freeze_control_points": True,
    "noise_std": 1.0,
    "tolerance": 1e-4,
    "max_iterations": 500,
    "orient_template": True,
}


def skulls(client, data: Path, rows: list, python: str | None = None):
    f = data / "deformetrica"
    template = upload(client, f / "AtlasConstruction1__skull_template.vtk")
    subjects = [
        upload(client, f / f"Registration1__skull_{n}.vtk") for n in ("australopithecus", "neandertalis", "sapiens")
    ]
    ref = DEFORMETRICA["skulls"]
    # a warm server: its first atlas builds the kernels and imports the optimiser, once a process
    run_job(client, {**BODY_SKULLS, "subjects": subjects, "template": template, "max_iterations": 1})
    print(
        f"\nskull atlas (three skulls; Deformetrica on its five: J {ref['J']:.6g}, {ref['iterations']} iterations, "
        f"{ref['s']} s)"
    )
    body = {**BODY_SKULLS, "subjects": subjects, "template": template}
    res, wall = run_job(client, body)
    row = report("skulls", res, wall, rows, {"deformetrica": ref, "control_points": len(res["control_points"])})
    if python:
        with tempfile.TemporaryDirectory() as d:
            names = ("australopithecus", "neandertalis", "sapiens")
            files = [{"skull": as_lines(f / f"Registration1__skull_{n}.vtk", Path(d))} for n in names]
            objects = {
                "skull": {
                    "type": "polyline",
                    "width": 20.0,
                    "noise": 1.0,
                    "template": as_lines(f / "AtlasConstruction1__skull_template.vtk", Path(d), flip=True),
                }
            }
            model = {
                "deformation_kernel_type": "torch",
                "deformation_kernel_width": 20.0,
                "number_of_time_points": 11,
                "freeze_control_points": True,
                "initial_cp_spacing": 20.0,
                "dimension": 2,
            }
            beside_deformetrica(python, objects, files, model, res, row, "the same three skulls")
    plain, wall = run_job(client, {**body, "template_gradient": "plain"})
    report("skulls, plain template gradient", plain, wall, rows)
    kept, wall = run_job(client, {**body, "orient_template": False, "max_iterations": 50})
    report("skulls, template not re-oriented (50 iterations)", kept, wall, rows)


def brain(client, data: Path, rows: list, python: str | None = None):
    f = data / "deformetrica"
    template = [
        upload(client, f / "AtlasConstruction2__amyg_prototype_template.vtk"),
        upload(client, f / "AtlasConstruction2__hippo_prototype_template.vtk"),
    ]
    subjects = [
        [
            upload(client, f / f"AtlasConstruction2__amygdala{i}.vtk"),
            upload(client, f / f"AtlasConstruction2__hippo{i}.vtk"),
        ]
        for i in (1, 2)
    ]
    ref = DEFORMETRICA["brain"]
    print(f"\nbrain structures (two subjects; Deformetrica on its four: J {ref['J']}, {ref['s']} s)")
    body = {
        "subjects": subjects,
        "template": template,
        "metric": {"metric": "currents", "lengthscale": 15 * W, "precision": "double"},
        "deformation": {"lengthscale": 7 * W, "time_points": 11},
        "freeze_control_points": True,
        "noise_std": [10.0, 6.0],
        "tolerance": 1e-4,
        "max_iterations": 500,
        "orient_template": True,
    }
    # warm: its surfaces' kernels in double are not the skulls' (the first atlas of a new
    # kernel cache builds them, several seconds)
    run_job(client, {**body, "max_iterations": 1})
    res, wall = run_job(client, body)
    row = report(
        "brain structures", res, wall, rows, {"deformetrica": ref, "control_points": len(res["control_points"])}
    )
    if python:
        with tempfile.TemporaryDirectory() as d:
            out = Path(d)
            flip = {o["object"]: bool(o.get("flipped")) for o in res["orientation"]}
            objects = {
                name: {
                    "type": "SurfaceMesh",
                    "width": 15.0,
                    "noise": noise,
                    "template": as_lines(f / f"AtlasConstruction2__{stem}_prototype_template.vtk", out, flip[k]),
                }
                for k, (name, stem, noise) in enumerate((("amygdala", "amyg", 10.0), ("hippo", "hippo", 6.0)))
            }
            files = [
                {
                    "amygdala": as_lines(f / f"AtlasConstruction2__amygdala{i}.vtk", out),
                    "hippo": as_lines(f / f"AtlasConstruction2__hippo{i}.vtk", out),
                }
                for i in (1, 2)
            ]
            model = {
                "deformation_kernel_type": "torch",
                "deformation_kernel_width": 7.0,
                "number_of_time_points": 11,
                "freeze_control_points": True,
                "dimension": 3,
            }
            beside_deformetrica(python, objects, files, model, res, row, "the same two subjects")


def per_iteration(client, body, subjects, sizes, rows, where):
    for n in sizes:
        n = min(n, len(subjects))
        res, wall = run_job(client, {**body, "subjects": subjects[:n], "max_iterations": 10, "tolerance": 0})
        steps = np.diff([h["elapsed_s"] for h in res["history"]])
        row = {
            "case": "hippocampi per iteration",
            "where": where,
            "subjects": n,
            "iteration_ms": 1000 * float(np.median(steps)),
            "per_subject_ms": 1000 * float(np.median(steps)) / n,
            "control_points": len(res["control_points"]),
        }
        rows.append(row)
        print(
            f"  {where:>16} {n:>3} subjects: {row['iteration_ms']:.0f} ms an iteration "
            f"({row['per_subject_ms']:.1f} ms a subject), {row['control_points']} control points",
            flush=True,
        )


def hippocampus_body(client, data: Path):
    f = data / "hippocampi"
    template = upload(client, f / "ForInitialization_Template_FromRegression_Smooth.vtk")
    subjects = [upload(client, p) for p in sorted(f.glob("sub-*.vtk"))]
    body = {
        "template": template,
        "metric": {"metric": "currents", "lengthscale": 5 * W},
        "deformation": {"lengthscale": 10 * W, "time_points": 11},
        "freeze_control_points": True,
        "noise_std": 0.5,
    }
    return body, subjects


def hippocampi(client, data: Path, rows: list, sizes: list[int], iterations: int):
    body, subjects = hippocampus_body(client, data)
    print(f"\nhippocampi: time per iteration against the number of subjects (of {len(subjects)})")
    per_iteration(client, body, subjects, sizes, rows, "in process")
    print(f"\nhippocampi: the whole cohort to convergence (at most {iterations} iterations)")
    res, wall = run_job(client, {**body, "subjects": subjects, "max_iterations": iterations, "tolerance": 1e-4})
    report("hippocampi", res, wall, rows)


def optimiser(data: Path, rows: list, device):
    """The template's scale and the momenta's variables, through build_atlas: J after 100
    iterations (60 for 32 subjects) on the first hippocampi."""
    from service.compute.atlas import build_atlas
    from service.formats.readers import read_shape

    f = data / "hippocampi"
    template = read_shape(str(f / "ForInitialization_Template_FromRegression_Smooth.vtk"))
    subjects = [read_shape(str(p)) for p in sorted(f.glob("sub-*.vtk"))]
    metric = {"metric": "currents", "lengthscale": 5 * W}
    print("\nthe optimiser: J after k iterations, hippocampi")
    runs = [(16, 100, "momenta", s) for s in ("1", "N^-1/2", "1/N", "1/(4N)")]
    runs += [(8, 100, "momenta", s) for s in ("1", "1/N")] + [(32, 60, "momenta", s) for s in ("1", "1/N")]
    runs += [(8, 100, v, "1/N") for v in ("whitened", "smoothed")]
    for n, iterations, variables, scale in runs:
        value = {"1": 1.0, "N^-1/2": n**-0.5, "1/N": 1.0 / n, "1/(4N)": 0.25 / n}[scale]
        deformation = {"lengthscale": 10 * W, "time_points": 11, "freeze_control_points": True}
        t0 = time.perf_counter()
        res = build_atlas(
            template,
            subjects[:n],
            metric,
            {**deformation, "momenta_variables": variables},
            0.5,
            device,
            max_iterations=iterations,
            tolerance=0.0,
            template_scale=value,
        )
        row = {
            "case": "optimiser",
            "subjects": n,
            "iterations": res.iterations,
            "momenta_variables": variables,
            "template_scale": scale,
            "J": res.J,
            "s": time.perf_counter() - t0,
        }
        rows.append(row)
        print(f"  {n:>3} subjects, {variables:>8}, template scale {scale:>7}: J {res.J:.4g} after {res.iterations}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=os.environ.get("CURRENTS_TEST_DATA"))
    ap.add_argument("--subjects", type=int, nargs="*", default=[8, 16, 32, 73])
    ap.add_argument("--skip-cohort", action="store_true", help="skulls and brain structures only")
    ap.add_argument("--cohort-iterations", type=int, default=1000, help="at most, for the whole cohort's atlas")
    ap.add_argument("--dask", action="store_true", help="the per-iteration table on 2 local Dask workers too")
    ap.add_argument("--optimiser", action="store_true", help="the template's scale and the momenta's variables")
    ap.add_argument(
        "--deformetrica", metavar="PYTHON", help="a Python with Deformetrica 4.3: its skull atlas beside ours"
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.data is None:
        ap.error("the real shapes are needed: set CURRENTS_TEST_DATA or pass --data")
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    rows: list = []
    with (
        tempfile.TemporaryDirectory() as d,
        TestClient(create_app(Settings(data_dir=Path(d), allowed_hosts="testserver"))) as client,
    ):
        skulls(client, Path(args.data), rows, args.deformetrica)
        brain(client, Path(args.data), rows, args.deformetrica)
        if not args.skip_cohort:
            hippocampi(client, Path(args.data), rows, args.subjects, args.cohort_iterations)
    if args.optimiser:
        optimiser(Path(args.data), rows, default_device())
    if args.dask:
        from service.jobs.cluster import LocalProcesses

        with (
            LocalProcesses(workers=2, threads=1) as cluster,
            tempfile.TemporaryDirectory() as d,
            TestClient(
                create_app(Settings(data_dir=Path(d), allowed_hosts="testserver", dask_scheduler=cluster.address))
            ) as client,
        ):
            body, subjects = hippocampus_body(client, Path(args.data))
            print("\nhippocampi on 2 Dask workers (one core each)")
            per_iteration(client, body, subjects, args.subjects, rows, "2 Dask workers")
    results_file.write("atlas", {"rows": rows}, args.json, default_device())


if __name__ == "__main__":
    main()
