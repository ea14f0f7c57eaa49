"""Registration through the API, next to Deformetrica 4.3's published figures, and how the
time per iteration grows with vertices and control points.

1. Deformetrica's skull tutorial (Registration1: australopithecus -> sapiens; deformation
   kernel width 40, data kernel width 30, noise std 0.01, 20 time points, control points
   every 40, optimised) with the currents and the unoriented varifold data terms, through
   POST /registrations on the real app (in process, a fresh store, warmed by one registration): 100
   iterations, and
   until L-BFGS stops (the default tolerance 1e-4, and 1e-5). Wall time from the POST
   to the result, the time the history says J first reached Deformetrica's J, D, p'Kp, J.
2. A hippocampus pair (the template onto a subject, surfaces) with its figures; in process
   (``floor``), where its evaluation's time goes: each kernel timed alone, and their time
   over the evaluations of 100 iterations.
3. Time per evaluation of J and its gradient, split into the deformation (shooting and
   reverse pass, numpy) and the data term (the kernels), against the number of vertices
   (icospheres) and of control points (the grid's spacing).
4. The control points' path in one work-group against a launch a stage (the wide path).
5. Sixteen registrations from one template evaluated in turn and as one batch
   (BatchObjective), against one alone.
6. Deformetrica's Registration2 (six curves a skull, one deformation, an object its noise)
   through POST /registrations, 100 iterations, next to Deformetrica 4.3's figures.

    python bench/registration.py                  # needs CURRENTS_TEST_DATA for 1 and 2
    python bench/registration.py --skip-data      # 3 only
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
from service.compute.host_threads import one_blas_thread  # noqa: E402
from service.compute.registration import BatchObjective, Deformation, Objective  # noqa: E402
from service.domain.metrics import MetricSpec  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402

# Deformetrica 4.3 on this kind of machine, one thread (the figures)
DEFORMETRICA = {
    "currents": {"100": {"s": 1.40, "D": 99.2, "J": 1.014e6}, "converged": {"s": 4.5, "J": 4.07e5, "iterations": 318}},
    "varifold": {"100": {"s": 1.45, "D": 380.9, "J": 3.84e6}, "converged": {"s": 7.0, "J": 1.68e6}},
}
METRICS = {"currents": {"metric": "currents"}, "varifold": {"metric": "varifold", "orientation": "unoriented"}}


def print_head(head: str) -> None:
    """A table's column heads and the rule under them."""
    print(head)
    print("-" * len(head))


def run_job(client, body):
    t0 = time.perf_counter()
    job = client.post("/registrations", json=body).json()["job_id"]
    # one request waiting for the end (GET /jobs/{id}?wait=): no polls sharing the job's GIL
    while client.get(f"/jobs/{job}", params={"wait": 60}).json()["status"] in ("queued", "running"):
        pass
    res = client.get(f"/jobs/{job}/result").json()
    return res, time.perf_counter() - t0


def first_reaching(history, J):
    for h in history:
        if h["J"] <= J:
            return h["elapsed_s"], h["iteration"]
    return None, None


def skulls(client, data: Path, max_iterations: int, rows: list):
    f = data / "deformetrica"
    ids = []
    for name in ("Registration1__skull_australopithecus.vtk", "Registration1__skull_sapiens.vtk"):
        ids.append(client.post("/shapes", files={"file": (name, (f / name).read_bytes())}).json()["id"])
    # a warm server: its first registration imports the optimiser (about 0.5 s, once a process),
    # and the first of a metric builds its kernels (a second or so on a new kernel cache)
    for metric in METRICS.values():
        run_job(
            client,
            {
                "source": ids[0],
                "target": ids[1],
                "metric": {**metric, "lengthscale": 30 / math.sqrt(2), "precision": "double"},
                "deformation": {"lengthscale": 40 / math.sqrt(2), "spacing": 40.0, "time_points": 20},
                "max_iterations": 1,
            },
        )
    print("\nskull tutorial (double precision data term), Deformetrica 4.3 beside")
    head = (
        f"{'data term':>9} {'run':>9} {'iters':>6} {'wall s':>7} {'D0':>9} {'D':>8} {'pKp':>9} {'J':>10} "
        f"{'Def. J':>9} {'Def. s':>7} {'ours to Def. J':>15}"
    )
    print_head(head)
    for name, metric in METRICS.items():
        for run, iters, tol in (
            ("100", 100, 0.0),
            ("converged", max_iterations, 1e-4),
            ("tol 1e-5", max_iterations, 1e-5),
        ):
            body = {
                "source": ids[0],
                "target": ids[1],
                "noise_std": 0.01,
                "max_iterations": iters,
                "tolerance": tol,
                "metric": {**metric, "lengthscale": 30 / math.sqrt(2), "precision": "double"},
                "deformation": {"lengthscale": 40 / math.sqrt(2), "spacing": 40.0, "time_points": 20},
            }
            res, wall = run_job(client, body)
            ref = DEFORMETRICA[name]["100" if run == "100" else "converged"]
            at, it = first_reaching(res["history"], ref["J"])
            row = {
                "data_term": name,
                "run": run,
                "iterations": res["iterations"],
                "wall_s": wall,
                "in_job_s": res["elapsed_s"],
                "D0": res["history"][0]["data_term"],
                "D": res["data_term"],
                "regularity": res["regularity"],
                "J": res["J"],
                "control_points": len(res["control_points"]),
                "deformetrica": ref,
                "reached_deformetrica_J_s": at,
                "reached_at_iteration": it,
                "converged": res["converged"],
                "message": res["message"],
            }
            rows.append(row)
            reach = f"{at:.2f} s (it {it})" if at is not None else "not reached"
            print(
                f"{name:>9} {run:>9} {res['iterations']:>6} {wall:>7.2f} {row['D0']:>9.1f} {res['data_term']:>8.2f} "
                f"{res['regularity']:>9.4g} {res['J']:>10.4g} {ref['J']:>9.4g} {ref['s']:>7.2f} {reach:>15}",
                flush=True,
            )


# Deformetrica 4.3's Registration2 (float32, one thread, measured here): 100 iterations
REGISTRATION2 = {"s": 1.57, "D_weighted0": 1.612e9, "D_weighted": 8.647e6, "regularity": 3.126e4, "J": 8.678e6}


def skull_objects(client, data: Path, rows: list):
    """Registration2: the six curves of the australopithecus skull onto the sapiens', one
    deformation, noise 0.005, 0.002, 0.005, 0.002, 0.005, 0.005, the rest as Registration1."""
    f = data / "deformetrica"
    ids = {}
    for who in ("australopithecus", "sapiens"):
        names = [f"Registration2__skull_{who}_curve_{k}.vtk" for k in range(1, 7)]
        ids[who] = [client.post("/shapes", files={"file": (n, (f / n).read_bytes())}).json()["id"] for n in names]
    noise = [0.005, 0.002, 0.005, 0.002, 0.005, 0.005]
    body = {
        "source": ids["australopithecus"],
        "target": ids["sapiens"],
        "noise_std": noise,
        "max_iterations": 100,
        "tolerance": 0.0,
        "metric": {"lengthscale": 30 / math.sqrt(2), "precision": "double"},
        "deformation": {"lengthscale": 40 / math.sqrt(2), "spacing": 40.0, "time_points": 20},
    }
    run_job(client, {**body, "max_iterations": 1})  # warm, when run without the skulls before it
    res, wall = run_job(client, body)
    weighted = sum(d / s**2 for d, s in zip(res["data_terms"], noise))
    row = {
        "case": "registration2",
        "iterations": res["iterations"],
        "wall_s": wall,
        "D_weighted": weighted,
        "regularity": res["regularity"],
        "J": res["J"],
        "J0": res["history"][0]["J"],
        "control_points": len(res["control_points"]),
        "deformetrica": REGISTRATION2,
    }
    rows.append(row)
    print(
        f"\nRegistration2 (six curves a skull, one deformation): {res['iterations']} iterations in {wall:.2f} s "
        f"(Deformetrica 4.3: {REGISTRATION2['s']} s); J0 {row['J0']:.4g}; weighted D {weighted:.4g} "
        f"(Def. {REGISTRATION2['D_weighted']:.4g}), p'Kp {res['regularity']:.4g} "
        f"(Def. {REGISTRATION2['regularity']:.4g}), "
        f"J {res['J']:.4g} (Def. {REGISTRATION2['J']:.4g})",
        flush=True,
    )


def hippocampi(client, data: Path, rows: list):
    f = data / "hippocampi"
    names = ("ForInitialization_Template_FromRegression_Smooth.vtk", "sub-ADNI002S0729_ses-M00.vtk")
    ids = [client.post("/shapes", files={"file": (n, (f / n).read_bytes())}).json()["id"] for n in names]
    print(
        "\nhippocampus: template (642 vertices) onto sub-ADNI002S0729_ses-M00 (475 vertices); "
        "deformation width 10, data width 5, noise 0.5"
    )
    for name, metric in METRICS.items():
        for precision in ("single", "double"):
            body = {
                "source": ids[0],
                "target": ids[1],
                "noise_std": 0.5,
                "max_iterations": 100,
                "tolerance": 0.0,
                "metric": {**metric, "lengthscale": 5 / math.sqrt(2), "precision": precision},
                "deformation": {"lengthscale": 10 / math.sqrt(2)},
            }
            run_job(client, {**body, "max_iterations": 1})  # its kernels built before the clock starts
            res, wall = run_job(client, body)
            row = {
                "case": "hippocampus",
                "data_term": name,
                "precision": precision,
                "iterations": res["iterations"],
                "wall_s": wall,
                "D0": res["history"][0]["data_term"],
                "D": res["data_term"],
                "regularity": res["regularity"],
                "J": res["J"],
                "control_points": len(res["control_points"]),
            }
            rows.append(row)
            print(
                f"  {name:>9} {precision:>6}: {res['iterations']} iterations in {wall:.2f} s "
                f"({1000 * wall / max(res['iterations'], 1):.1f} ms each), {row['control_points']} control points, "
                f"D {row['D0']:.1f} -> {row['D']:.2f}, p'Kp {row['regularity']:.4g}, J {row['J']:.4g}",
                flush=True,
            )


def hippocampus_floor(data: Path, rows: list, repeats: int):
    """The hippocampus pair's evaluation, in process: 100 iterations of ``register`` (their
    evaluations), then each kernel of an evaluation timed alone (the queue emptied before
    and after it) against the evaluation's own time; the kernels' time over those
    evaluations is what 100 iterations cannot go below on this device."""
    from service.compute import registration as reg
    from service.compute.device import Device
    from service.formats.readers import read_shape

    f = data / "hippocampi"
    S = read_shape(f / "ForInitialization_Template_FromRegression_Smooth.vtk")
    T = read_shape(f / "sub-ADNI002S0729_ses-M00.vtk")
    dev = default_device()
    print("\nhippocampus pair in process: where an evaluation's time goes (each kernel timed alone, medians)")
    head = (
        f"{'precision':>9} {'100 its s':>9} {'evals':>5} {'eval ms':>8} {'kernels ms':>10}  "
        f"{'kernels x evals s':>17}  kernels"
    )
    print_head(head)
    for precision in ("single", "double"):
        metric = {"lengthscale": 5 / math.sqrt(2), "precision": precision}
        deformation = {"lengthscale": 10 / math.sqrt(2)}
        reg.register(S, T, metric, deformation, 0.5, max_iterations=2, tolerance=0.0, device=dev)  # built, warm
        t = time.perf_counter()
        res = reg.register(S, T, metric, deformation, 0.5, max_iterations=100, tolerance=0.0, device=dev)
        wall = time.perf_counter() - t
        obj = Objective(S, T, MetricSpec.parse(metric), Deformation.parse(deformation), 0.5, dev)
        q, p = np.asarray(res.control_points), np.asarray(res.momenta)  # where its last iteration was
        for _ in range(5):
            obj.value_and_grad(q, p)
        plain = []
        for _ in range(max(repeats, 30)):
            t = time.perf_counter()
            obj.value_and_grad(q, p)
            plain.append(time.perf_counter() - t)
        times: dict[str, list[float]] = {}
        shooting_run, pair_run = obj.shooting._run, Device._run

        def alone(name, fn, *a):
            dev.queue.finish()
            t = time.perf_counter()
            out = fn(*a)
            dev.queue.finish()
            times.setdefault(name, []).append(time.perf_counter() - t)
            return out

        obj.shooting._run = lambda name, *a: alone(name, shooting_run, name, *a)
        Device._run = lambda self, *a: alone("pairsum", pair_run, self, *a)
        try:
            for _ in range(max(repeats, 30)):
                obj.value_and_grad(q, p)
        finally:
            Device._run = pair_run
            obj.shooting._run = shooting_run
        each = {k: 1000 * float(np.median(v)) for k, v in times.items()}
        kernels, ev = sum(each.values()), 1000 * float(np.median(plain))
        rows.append(
            {
                "case": "hippocampus-kernels",
                "precision": precision,
                "iterations": res.iterations,
                "evaluations": res.evaluations,
                "wall_s": wall,
                "evaluation_ms": ev,
                "kernels_ms": kernels,
                "kernel_ms": each,
                "kernels_floor_s": kernels * res.evaluations / 1000,
            }
        )
        print(
            f"{precision:>9} {wall:>9.2f} {res.evaluations:>5} {ev:>8.2f} {kernels:>10.2f}  "
            f"{kernels * res.evaluations / 1000:>17.2f}  " + ", ".join(f"{k} {v:.2f}" for k, v in each.items()),
            flush=True,
        )


def scaling(rows: list, repeats: int):
    import trimesh

    dev = default_device()
    print(
        "\ntime per evaluation of J and its gradient (currents, single, 20 time points), median of",
        repeats,
        "\n(deform: the shooting and its reverse; numpy: the reference, kernels: lddmm.cl, the one registrations run)",
    )
    print(
        "(M terms: Gaussian kernel terms an evaluation, the deformation's 2 S (2 n^2 + 2 m n) over S steps, the "
        "data term's F^2 + F F_target;\n ns/term: the kernels' time over those terms; floor: the terms at the "
        "lowest ns/term of this run's table)"
    )
    head = (
        f"{'vertices':>8} {'faces':>7} {'ctrl pts':>8} {'numpy ms':>9} {'kernels ms':>10} {'data ms':>9} "
        f"{'total ms':>9} {'M terms':>8} {'ns/term':>8} {'data M':>7} {'ns/term':>8}"
    )
    print_head(head)
    for sub, spacing in ((2, 0.6), (3, 0.6), (4, 0.6), (5, 0.6), (5, 1.2), (4, 1.2), (4, 0.4), (4, 0.3), (4, 0.2)):
        s = trimesh.creation.icosphere(subdivisions=sub)
        x = np.asarray(s.vertices)
        S = from_arrays(x, faces=s.faces)
        T = from_arrays(x + 0.05 * np.sin(3 * x[:, [1, 2, 0]]), faces=s.faces)
        obj = Objective(
            S,
            T,
            MetricSpec.parse({"lengthscale": 0.2, "precision": "single"}),
            Deformation.parse({"lengthscale": 0.3, "spacing": spacing}),
            0.1,
            dev,
        )
        p = 0.01 * np.random.default_rng(0).normal(size=obj.q0.shape)
        data_ms = []
        inner = obj.data

        def timed_data(v, g=True):
            t = time.perf_counter()
            out = inner(v, g)
            data_ms.append(1000 * (time.perf_counter() - t))
            return out

        obj.data = timed_data
        deform = {}
        kernels = obj.shooting
        for way, shooting in (("numpy", None), ("kernels", kernels)):
            obj.shooting = shooting
            obj.value_and_grad(obj.q0, p)  # warm
            data_ms.clear()
            total = []
            for _ in range(repeats):
                t = time.perf_counter()
                obj.value_and_grad(obj.q0, p)
                total.append(1000 * (time.perf_counter() - t))
            deform[way] = float(np.median(total)) - float(np.median(data_ms))
        dat = float(np.median(data_ms))
        tot = deform["kernels"] + dat
        n, m, steps = len(obj.q0), S.n_vertices, obj.deformation.time_points - 1
        terms = 2 * steps * (2 * n * n + 2 * m * n)  # each stage's K(q, q) and K(x, q), forward and back
        data_terms = S.n_elements * (S.n_elements + T.n_elements)  # <S, S> and <S, T>; <T, T> is kept
        row = {
            "vertices": S.n_vertices,
            "faces": S.n_elements,
            "control_points": len(obj.q0),
            "deformation_numpy_ms": deform["numpy"],
            "deformation_kernels_ms": deform["kernels"],
            "data_ms": dat,
            "total_ms": tot,
            "deformation_terms": terms,
            "deformation_ns_per_term": 1e6 * deform["kernels"] / terms,
            "data_terms": data_terms,
            "data_ns_per_term": 1e6 * dat / data_terms,
        }
        rows.append(row)
        print(
            f"{S.n_vertices:>8} {S.n_elements:>7} {len(obj.q0):>8} {deform['numpy']:>9.1f} "
            f"{deform['kernels']:>10.1f} {dat:>9.1f} {tot:>9.1f} {terms / 1e6:>8.2f} "
            f"{row['deformation_ns_per_term']:>8.3f} "
            f"{data_terms / 1e6:>7.1f} {row['data_ns_per_term']:>8.3f}",
            flush=True,
        )
    table = [r for r in rows if "deformation_terms" in r]
    best = min(r["deformation_ns_per_term"] for r in table), min(r["data_ns_per_term"] for r in table)
    print("\nthe floor: each row's terms at this run's lowest ns/term (deformation, data)")
    for r in table:
        r["floor_ms"] = 1e-6 * (r["deformation_terms"] * best[0] + r["data_terms"] * best[1])
        floor, total = r["floor_ms"], r["total_ms"]
        print(f"{r['vertices']:>8} x {r['control_points']:>5}: {floor:8.2f} ms (measured {total:.2f} ms)")


def wide_path(rows: list, repeats: int):
    """The control points' path in one work-group against a launch a stage over every core
    (lddmm.cl's wide path; the service takes it from shooting.WIDE_ROWS padded control
    points): the deformation's shooting and reverse pass alone, random states."""
    from service.compute.shooting import WIDE_ROWS, DeviceShooting

    dev = default_device()
    rng = np.random.default_rng(0)
    print(f"\nthe control points' path: one work-group or a launch a stage (wide from {WIDE_ROWS}), min of", repeats)
    head = f"{'vertices':>8} {'ctrl pts':>8} {'one group ms':>12} {'wide ms':>8} {'one / wide':>10}"
    print_head(head)
    for m, n in ((162, 64), (2562, 125), (2562, 216), (2562, 343), (2562, 1331)):
        x, q0, gx = rng.normal(size=(m, 3)), rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        p0 = 0.01 * rng.normal(size=(n, 3))
        ways = {w: DeviceShooting(dev, 0.3, 3, 20, n, m, wide=w) for w in (False, True)}
        took: dict[bool, list[float]] = {w: [] for w in ways}
        for _ in range(repeats):
            for w, shooting in ways.items():
                t = time.perf_counter()
                shooting.shoot(q0, p0, x)
                shooting.pullback(gx)
                took[w].append(1000 * (time.perf_counter() - t))
        one, wide = min(took[False]), min(took[True])
        rows.append({"case": "wide path", "vertices": m, "control_points": n, "one_group_ms": one, "wide_ms": wide})
        print(f"{m:>8} {n:>8} {one:>12.1f} {wide:>8.1f} {one / wide:>10.2f}", flush=True)


def batched(rows: list, repeats: int, sizes=(16,)):
    """One template (an icosphere) onto B different targets, one deformation: B registrations
    evaluated apart (B x one Objective) and together (one BatchObjective: one launch a pass
    for all the shootings, one a term for all the data terms)."""
    import trimesh

    dev = default_device()
    print(
        "\nbatched: B registrations from one template (currents, single, 20 time points), median of",
        repeats,
        "evaluations of J and its gradient\n(one: a single registration; apart: B in turn; batch: all B at once)",
    )
    head = (
        f"{'vertices':>8} {'ctrl pts':>8} {'B':>3} {'one ms':>8} {'apart ms':>9} {'batch ms':>9} "
        f"{'batch/one':>9} {'apart/batch':>11}"
    )
    print_head(head)
    for sub, spacing in ((2, 0.6), (3, 0.6)):
        s = trimesh.creation.icosphere(subdivisions=sub)
        x = np.asarray(s.vertices)
        S = from_arrays(x, faces=s.faces)
        metric = MetricSpec.parse({"lengthscale": 0.2, "precision": "single"})
        deformation = Deformation.parse({"lengthscale": 0.3, "spacing": spacing})
        for B in sizes:
            targets = [from_arrays(x + 0.05 * np.sin((3 + 0.1 * b) * x[:, [1, 2, 0]]), faces=s.faces) for b in range(B)]
            apart = [Objective(S, T, metric, deformation, 0.1, dev) for T in targets]
            batch = BatchObjective([(S, T, metric, 0.1) for T in targets], deformation, dev)
            rng = np.random.default_rng(0)
            ps = [0.01 * rng.normal(size=apart[0].q0.shape) for _ in range(B)]
            qs = [o.q0 for o in apart]
            batch.value_and_grad(qs, ps)  # warm: the targets' self-terms
            for o, p in zip(apart, ps):
                o.value_and_grad(o.q0, p)
            one, each, together = [], [], []
            for _ in range(repeats):
                t = time.perf_counter()
                apart[0].value_and_grad(qs[0], ps[0])
                one.append(1000 * (time.perf_counter() - t))
                t = time.perf_counter()
                for o, q, p in zip(apart, qs, ps):
                    o.value_and_grad(q, p)
                each.append(1000 * (time.perf_counter() - t))
                t = time.perf_counter()
                batch.value_and_grad(qs, ps)
                together.append(1000 * (time.perf_counter() - t))
            o1, ea, to = (float(np.median(v)) for v in (one, each, together))
            rows.append(
                {
                    "case": "batched",
                    "vertices": S.n_vertices,
                    "control_points": len(qs[0]),
                    "batch": B,
                    "one_ms": o1,
                    "apart_ms": ea,
                    "batch_ms": to,
                }
            )
            print(
                f"{S.n_vertices:>8} {len(qs[0]):>8} {B:>3} {o1:>8.1f} {ea:>9.1f} {to:>9.1f} {to / o1:>9.2f} "
                f"{ea / to:>11.2f}",
                flush=True,
            )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=os.environ.get("CURRENTS_TEST_DATA"))
    ap.add_argument("--skip-data", action="store_true", help="only the scaling table")
    ap.add_argument("--max-iterations", type=int, default=5000, help="of the runs to convergence")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    parts = ("skulls", "objects", "hippocampi", "floor", "scaling", "wide", "batched")
    ap.add_argument("--only", nargs="+", choices=parts, default=parts, help="the parts of the bench to run")
    args = ap.parse_args(argv)
    rows: list = []
    only = set(args.only) - ({"skulls", "objects", "hippocampi", "floor"} if args.skip_data else set())
    if only & {"skulls", "objects", "hippocampi", "floor"} and args.data is None:
        ap.error("the real shapes are needed: set CURRENTS_TEST_DATA or pass --data (or --skip-data)")
    if only & {"skulls", "objects", "hippocampi"}:
        from fastapi.testclient import TestClient

        from service.app import create_app
        from service.settings import Settings

        with (
            tempfile.TemporaryDirectory() as d,
            TestClient(create_app(Settings(data_dir=Path(d), allowed_hosts="testserver"))) as client,
        ):
            if "skulls" in only:
                skulls(client, Path(args.data), args.max_iterations, rows)
            if "objects" in only:
                skull_objects(client, Path(args.data), rows)
            if "hippocampi" in only:
                hippocampi(client, Path(args.data), rows)
    # the evaluations as a registration runs them: BLAS on one thread (an L-BFGS run's limit)
    with one_blas_thread():
        if "floor" in only:
            hippocampus_floor(Path(args.data), rows, args.repeats)
        if "scaling" in only:
            scaling(rows, args.repeats)
        if "wide" in only:
            wide_path(rows, args.repeats)
        if "batched" in only:
            batched(rows, args.repeats)
    results_file.write("registration", {"rows": rows}, args.json, default_device())


if __name__ == "__main__":
    main()
