"""Which variables L-BFGS-B converges fastest in, on several registrations
(``deformation.momenta_variables``): the momenta themselves ("momenta", the default), or
p0 = K(q0, q0)^a z for a = -1/2 ("whitened": the regularity p0'Kp0 becomes |z|^2) and
a = +1/2 ("smoothed": steps along the kernel-smoothed gradient K g, Deformetrica's Sobolev
gradient). J after 25, 50, 100 and 300 iterations (no
tolerance), and the wall time of the 300.

Pairs: Deformetrica's three Registration1 skulls in each direction onto each other with the
tutorial's parameters (deformation kernel width 40, data kernel width 30, noise 0.01, 20
time points, control points every 40, currents), and the hippocampus template onto three
subjects (deformation width 10, data width 5, noise 0.5, currents, single precision).

    python bench/optimiser.py                 # needs CURRENTS_TEST_DATA
    python bench/optimiser.py --iterations 100 --variables momenta whitened
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import results_file  # noqa: E402

from service.compute.device import default_device  # noqa: E402
from service.compute.registration import register  # noqa: E402
from service.domain.deformation import MOMENTA_VARIABLES  # noqa: E402
from service.formats.readers import read_shape  # noqa: E402

SKULL = {
    "metric": {"lengthscale": 30 / math.sqrt(2), "precision": "double"},
    "deformation": {"lengthscale": 40 / math.sqrt(2), "spacing": 40.0, "time_points": 20},
    "noise_std": 0.01,
}
HIPPO = {
    "metric": {"lengthscale": 5 / math.sqrt(2), "precision": "single"},
    "deformation": {"lengthscale": 10 / math.sqrt(2)},
    "noise_std": 0.5,
}
MARKS = (25, 50, 100, 300)


def cases(data: Path):
    f = data / "deformetrica"
    skulls = {n: f / f"Registration1__skull_{n}.vtk" for n in ("australopithecus", "neandertalis", "sapiens")}
    for a, b in (
        ("australopithecus", "sapiens"),
        ("neandertalis", "sapiens"),
        ("australopithecus", "neandertalis"),
        ("sapiens", "australopithecus"),
    ):
        yield f"skull {a[:6]} -> {b[:6]}", skulls[a], skulls[b], SKULL
    h = data / "hippocampi"
    template = h / "ForInitialization_Template_FromRegression_Smooth.vtk"
    subjects = sorted(p for p in h.glob("sub-*.vtk"))
    for s in (subjects[0], subjects[len(subjects) // 2], subjects[-1]):
        yield f"hippo -> {s.stem[4:18]}", template, s, HIPPO


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=os.environ.get("CURRENTS_TEST_DATA"))
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--variables", nargs="+", default=list(MOMENTA_VARIABLES), choices=list(MOMENTA_VARIABLES))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.data is None:
        ap.error("the real shapes are needed: set CURRENTS_TEST_DATA or pass --data")
    dev = default_device()
    marks = [m for m in MARKS if m <= args.iterations]
    head = (
        f"{'pair':<26} {'variables':>9} " + " ".join(f"{'J@' + str(m):>11}" for m in marks) + f" {'iters':>6} {'s':>7}"
    )
    print(head)
    print("-" * len(head))
    rows = []
    for name, src, dst, params in cases(Path(args.data)):
        S, T = read_shape(src), read_shape(dst)
        for a in args.variables:
            t = time.perf_counter()
            run = {**params, "deformation": {**params["deformation"], "momenta_variables": a}}
            res = register(S, T, tolerance=0.0, max_iterations=args.iterations, device=dev, **run)
            wall = time.perf_counter() - t
            at = {m: res.history[min(m, len(res.history) - 1)]["J"] for m in marks}
            rows.append(
                {
                    "pair": name,
                    "momenta_variables": a,
                    "power": MOMENTA_VARIABLES[a],
                    "J_at": at,
                    "iterations": res.iterations,
                    "s": wall,
                    "J": res.J,
                }
            )
            print(
                f"{name:<26} {a:>9} "
                + " ".join(f"{at[m]:>11.5g}" for m in marks)
                + f" {res.iterations:>6} {wall:>7.2f}",
                flush=True,
            )
    results_file.write("optimiser", {"rows": rows, "iterations": args.iterations}, args.json, dev)


if __name__ == "__main__":
    main()
