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
    while client.get(f"/jobs/{job}").json()["status"] in ("queued", "running"):
        time.sleep(0.01)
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


def skulls(client, data: Path, rows: list):
    f = data / "deformetrica"
    template = upload(client, f / "AtlasConstruction1__skull_template.vtk")
    subjects = [
        upload(client, f / f"Registration1__skull_{n}.vtk") for n in ("australopithecus", "neandertalis", "sapiens")
    ]
    ref = DEFORMETRICA["skulls"]
    print(
        f"\nskull atlas (three skulls; Deformetrica on its five: J {ref['J']:.6g}, {ref['iterations']} iterations, "
        f"{ref['s']} s)"
    )
    body = {
        "subjects": subjects,
        "template": template,
        "metric": {"metric": "currents", "lengthscale": 20 * W, "precision": "double"},
        "deformation": {"lengthscale": 20 * W, "spacing": 20.0, "time_points": 11},
        "freeze_control_points": True,
        "noise_std": 1.0,
        "tolerance": 1e-4,
        "max_iterations": 500,
        "orient_template": True,
    }
    res, wall = run_job(client, body)
    report("skulls", res, wall, rows, {"deformetrica": ref, "control_points": len(res["control_points"])})
    plain, wall = run_job(client, {**body, "template_gradient": "plain"})
    report("skulls, plain template gradient", plain, wall, rows)
    kept, wall = run_job(client, {**body, "orient_template": False, "max_iterations": 50})
    report("skulls, template not re-oriented (50 iterations)", kept, wall, rows)


def brain(client, data: Path, rows: list):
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
    res, wall = run_job(client, body)
    report("brain structures", res, wall, rows, {"deformetrica": ref, "control_points": len(res["control_points"])})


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
        skulls(client, Path(args.data), rows)
        brain(client, Path(args.data), rows)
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
