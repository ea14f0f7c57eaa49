"""Large meshes with a tolerance: truncated sums next to exact ones, in one process.

Two icospheres of the given subdivision (the second smoothly deformed), currents, single
precision, lengthscales as fractions of the diameter (2). For each: d^2 with the tolerance
(and with the source gradient), the stated bounds (the gradient's relative to its largest
row), and, where --exact-max allows, the exact d^2 for the speed-up and the measured
difference (with --gradient-error also the exact gradient's). Prints a table and writes JSON.

    python bench/huge.py                                  # subdivision 6, l = 0.5% .. 50%
    python bench/huge.py --subdivisions 7 --fractions 0.01 --exact-max 0
    python bench/huge.py --subdivisions 7 --fractions 0.01 --exact-max 327680 --precision double
    python bench/huge.py --precision double --gradient-error    # the gradients' bound against their error
    python bench/huge.py --matrix 20 --subdivisions 7 --fractions 0.01    # a 20 x 20 matrix job's sums
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import results_file  # noqa: E402

from service.compute import engine  # noqa: E402
from service.compute.device import default_device  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402


def spheres(subdivisions: int):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    x = np.asarray(s.vertices)
    return from_arrays(x, faces=s.faces), from_arrays(x + 0.05 * np.sin(3.0 * x[:, [1, 2, 0]]), faces=s.faces)


def deformed_spheres(subdivisions: int, n: int):
    """n icospheres, each smoothly deformed its own way."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    x = np.asarray(s.vertices)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        w, phase = rng.normal(size=(3, 3)), rng.uniform(0, 2 * np.pi, 3)
        out.append(from_arrays(x + 0.05 * np.sin(3.0 * x @ w + phase), faces=s.faces))
    return out


def matrix_run(args, dev):
    """A matrix over --matrix deformed spheres with the tolerance, against its exact cost
    extrapolated from one pair summed exactly (its cross term and both self-terms)."""
    from service.compute.matrix import compute_matrix

    sub, frac = args.subdivisions[0], args.fractions[0]
    shapes = deformed_spheres(sub, args.matrix)
    spec = {"lengthscale": 2.0 * frac, "precision": args.precision}
    n_pairs = args.matrix * (args.matrix - 1) // 2
    print(f"matrix: {args.matrix} spheres of {shapes[0].n_elements} faces, l/diam {frac}, {n_pairs} pairs")
    (d2, bounds), t_cut = timed(
        lambda: compute_matrix(shapes, None, {**spec, "tolerance": args.tolerance}, dev, with_bounds=True)
    )
    one, t_one = timed(lambda: engine.squared_distance(shapes[0], shapes[1], spec, gradient="none", device=dev))
    ss, tt = one.self_energies
    # exact: each pair's cross term costs a third of a pair with both self-terms, each shape's self-term once
    exact = t_one / 3 * (n_pairs + args.matrix)
    diff = abs(d2[0, 1] - one.squared_distance) / (ss + tt)
    print(
        f"  truncated matrix {t_cut:.1f} s; exact extrapolated {exact:.0f} s ({exact / t_cut:.1f}x), from one "
        f"pair in {t_one:.1f} s; entry (0, 1) vs exact: |diff|/(SS+TT) {diff:.2e}, bound/(SS+TT) "
        f"{bounds[0, 1] / (ss + tt):.2e}"
    )
    return {
        "matrix": args.matrix,
        "faces": shapes[0].n_elements,
        "fraction": frac,
        "truncated_s": t_cut,
        "exact_pair_s": t_one,
        "exact_extrapolated_s": exact,
        "entry_diff": diff,
        "entry_bound": float(bounds[0, 1] / (ss + tt)),
        "max_bound": float(np.nanmax(bounds)),
    }


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subdivisions", type=int, nargs="+", default=[6])
    ap.add_argument(
        "--fractions",
        type=float,
        nargs="+",
        default=[0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5],
        help="lengthscales as fractions of the diameter",
    )
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument(
        "--precision",
        choices=["single", "double"],
        default="single",
        help="double: the bound is then the skipped part's, rounding being negligible",
    )
    ap.add_argument("--exact-max", type=int, default=81920, help="largest face count also summed exactly")
    ap.add_argument(
        "--gradient-error",
        action="store_true",
        help="where summed exactly, also the exact gradient: the largest row error against its bound",
    )
    ap.add_argument(
        "--matrix",
        type=int,
        default=0,
        help="a matrix over this many spheres instead (the first subdivision and fraction)",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    dev = default_device()
    if args.matrix:
        row = matrix_run(args, dev)
        results_file.write(
            "huge-matrix", {"tolerance": args.tolerance, "precision": args.precision, "rows": [row]}, args.json, dev
        )
        return
    print(f"device: {dev.info.platform} / {dev.info.name}; tolerance {args.tolerance:g}, {args.precision} precision")
    header = (
        f"{'faces':>8} {'l/diam':>7} {'exact s':>8} {'trunc s':>8} {'+grad s':>8} {'speed-up':>8} "
        f"{'|diff|/(SS+TT)':>15} {'bound/(SS+TT)':>14} {'grad bound/max row':>19}"
        + (f" {'grad err/max row':>17}" if args.gradient_error else "")
    )
    print(header)
    print("-" * len(header))
    rows = []
    for sub in args.subdivisions:
        S, T = spheres(sub)
        faces = S.n_elements
        for frac in args.fractions:
            spec = {"lengthscale": 2.0 * frac, "precision": args.precision}
            cut_spec = {**spec, "tolerance": args.tolerance}
            engine.squared_distance(S, T, cut_spec, gradient="none", device=dev)  # builds, warms
            cut, t_cut = timed(lambda: engine.squared_distance(S, T, cut_spec, gradient="none", device=dev))
            graded, t_grad = timed(lambda: engine.squared_distance(S, T, cut_spec, gradient="source", device=dev))
            ss, tt = cut.self_energies
            top_row = float(np.sqrt((graded.source_gradient**2).sum(axis=1)).max())
            row = {
                "faces": faces,
                "fraction": frac,
                "truncated_s": t_cut,
                "truncated_grad_s": t_grad,
                "d2": cut.squared_distance,
                "bound": cut.error_bound,
                "scale": ss + tt,
                "gradient_bound": graded.gradient_error_bounds[0],
                "largest_gradient_row": top_row,
            }
            if faces <= args.exact_max:
                exact, t_exact = timed(lambda: engine.squared_distance(S, T, spec, gradient="none", device=dev))
                row.update(exact_s=t_exact, exact_d2=exact.squared_distance, exact_bound=exact.error_bound)
                if args.gradient_error:
                    whole = engine.squared_distance(S, T, spec, gradient="source", device=dev).source_gradient
                    row["gradient_error"] = float(np.sqrt(((graded.source_gradient - whole) ** 2).sum(axis=1)).max())
            rows.append(row)
            ex = row.get("exact_s")
            diff = abs(row["d2"] - row["exact_d2"]) / row["scale"] if ex else float("nan")
            print(
                f"{faces:>8} {frac:>7.3f} {ex if ex else float('nan'):>8.2f} {t_cut:>8.2f} {t_grad:>8.2f} "
                f"{(ex / t_cut) if ex else float('nan'):>8.2f} {diff:>15.2e} {row['bound'] / row['scale']:>14.2e} "
                f"{row['gradient_bound'] / top_row:>19.2e}"
                + (f" {row['gradient_error'] / top_row:>17.2e}" if "gradient_error" in row else ""),
                flush=True,
            )
    results_file.write("huge", {"tolerance": args.tolerance, "precision": args.precision, "rows": rows}, args.json, dev)


if __name__ == "__main__":
    main()
