"""Spectral matrices against exact ones, in one process: for each set, the exact batched
matrix (compute_matrix: the device's pair sums, tiles, self-terms) and the spectral one
(compute/spectral.py: a grid for the set, every shape's coefficients by finufft, one
blocked matrix product), their wall times, and the largest deviation of a spectral entry
from the exact one relative to <S,S> + <T,T>, beside the largest stated bound and estimate
(relative likewise), and what method auto chose and its time (``solve_matrix``: the
choice, then that path). The exact matrix runs in the service's default precision (auto:
single, double where single cannot bound an entry) unless ``--exact-precision`` says
otherwise; the spectral one is double.

Sets: deformed icospheres (generated; ``--surfaces N --subdivisions S``), at a lengthscale of
``--fraction`` of their common bounding box's diagonal, and the hippocampi and starmen of
$CURRENTS_TEST_DATA (default: the few shipped in tests/data) at their own.

    python bench/spectral.py                                  # 200 spheres of 5,120 faces at 5%
    python bench/spectral.py --surfaces 50 --subdivisions 3   # a quicker run
    python bench/spectral.py --sets hippocampi starmen
    python bench/spectral.py --sets spheres --exact-precision double
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = Path(os.environ.get("CURRENTS_TEST_DATA") or ROOT / "tests" / "data")

import results_file  # noqa: E402

from service.compute import spectral  # noqa: E402
from service.compute.device import default_device  # noqa: E402
from service.compute.matrix import compute_matrix, solve_matrix  # noqa: E402
from service.domain.metrics import bind_matrix  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402
from service.formats.readers import read_shape  # noqa: E402


def spheres(count: int, subdivisions: int):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    x, f = np.asarray(s.vertices), np.asarray(s.faces)
    out = []
    for k in range(count):
        rng = np.random.default_rng(k)
        W = rng.standard_normal((3, 3))
        y = x * (1 + 0.1 * rng.standard_normal(3)) + 0.08 * np.sin(x @ W + rng.uniform(0, 6.3, 3))
        out.append(from_arrays(y, faces=f, name=f"sphere-{k}"))
    return out


def diagonal(shapes) -> float:
    lo = np.min([s.vertices.min(axis=0) for s in shapes], axis=0)
    hi = np.max([s.vertices.max(axis=0) for s in shapes], axis=0)
    return float(np.linalg.norm(hi - lo))


def compare(name: str, shapes, metric: dict, rows: list, dev, tolerance: float, precision: str) -> None:
    bound = bind_matrix({**metric, "precision": "double"}, [(s.kind, s.dim) for s in shapes])
    shapes = [s.embedded(bound.dim) for s in shapes]
    t = time.perf_counter()
    exact_metric = bind_matrix({**metric, "precision": precision, "method": "exact"}, [(s.kind, s.dim) for s in shapes])
    exact, exact_bounds = compute_matrix(shapes, None, exact_metric, dev, with_bounds=True)
    exact_s = time.perf_counter() - t
    t = time.perf_counter()
    grid = spectral.grid_for(shapes, bound, tolerance)
    keys = [(s.content_hash(), spectral.terms_key(bound, s.dim)) for s in shapes]
    spectra = spectral.spectra(lambda i: bound.plan(shapes[i]), keys, grid)
    transforms_s = time.perf_counter() - t
    t = time.perf_counter()
    d2, b, e = spectral.squared_distances(spectra, grid)
    product_s = time.perf_counter() - t
    t = time.perf_counter()
    auto = solve_matrix(
        shapes, None, bind_matrix({**metric, "precision": precision}, [(s.kind, s.dim) for s in shapes]), dev
    )
    auto_s = time.perf_counter() - t
    energies = np.array([s.energy for s in spectra])
    scale = energies[:, None] + energies[None, :]
    off = ~np.eye(len(shapes), dtype=bool)
    deviation = float((np.abs(d2 - exact) / scale)[off].max())
    row = {
        "set": name,
        "exact_precision": precision,
        "shapes": len(shapes),
        "elements": int(np.mean([s.n_elements for s in shapes])),
        "metric": metric,
        "modes": grid.modes,
        "kept_modes": len(grid.kept),
        "vector_doubles": len(spectra[0].vector),
        "bytes_per_shape": 8 * len(spectra[0].vector),
        "exact_s": exact_s,
        "transforms_s": transforms_s,
        "product_s": product_s,
        "spectral_s": transforms_s + product_s,
        "speedup": exact_s / (transforms_s + product_s),
        "auto_method": auto.method,
        "auto_s": auto_s,
        "auto_vs_exact": auto_s / exact_s,
        "max_deviation": deviation,
        "max_bound": float((b / scale)[off].max()),
        "max_estimate": float((e / scale)[off].max()),
        "max_exact_bound": float((exact_bounds / scale)[off].max()),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    rows.append(row)
    print(
        f"{name:<22} {len(shapes):>6} {row['elements']:>8} {grid.modes:>5} {8 * len(spectra[0].vector) / 2**20:>8.2f} "
        f"{exact_s:>9.2f} {transforms_s:>9.2f} {product_s:>8.2f} {row['speedup']:>8.1f} {deviation:>9.1e} "
        f"{row['max_bound']:>9.1e} {row['max_estimate']:>9.1e} {auto.method:>8} {auto_s:>7.2f}",
        flush=True,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surfaces", type=int, default=200)
    ap.add_argument("--subdivisions", type=int, default=4, help="of the icospheres (4: 5,120 faces)")
    ap.add_argument("--fraction", type=float, default=0.05, help="lengthscale / the set's diagonal")
    ap.add_argument("--tolerance", type=float, default=1e-10, help="of the grid's kernel tails")
    ap.add_argument("--sets", nargs="*", default=["spheres", "hippocampi", "starmen"])
    ap.add_argument(
        "--exact-precision",
        default="auto",
        choices=["auto", "single", "double"],
        help="of the exact matrix (auto: the service's default; the spectral one is double)",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    dev = default_device()
    head = (
        f"{'set':<22} {'shapes':>6} {'elements':>8} {'modes':>5} {'MiB/shape':>8} {'exact s':>9} {'transf. s':>9} "
        f"{'product s':>8} {'speed-up':>8} {'deviation':>9} {'bound':>9} {'estimate':>9} {'auto':>8} {'auto s':>7}"
    )
    print(
        f"(exact: {args.exact_precision} precision; deviation, bound, estimate: the largest over the pairs, "
        "relative to <S,S> + <T,T>)"
    )
    print(head)
    print("-" * len(head))
    rows: list = []
    for name in args.sets:
        if name == "spheres":
            shapes = spheres(args.surfaces, args.subdivisions)
            label = f"spheres at {100 * args.fraction:g}%"
        else:
            folder = SHARED / name
            shapes = [read_shape(p) for p in sorted(folder.glob("*.vtk"))]
            if len(shapes) < 2:
                print(f"{name}: fewer than two shapes in {folder}")
                continue
            label = f"{name} at {100 * args.fraction:g}%"
        metric = {"metric": "currents", "lengthscale": args.fraction * diagonal(shapes)}
        compare(label, shapes, metric, rows, dev, args.tolerance, args.exact_precision)
    results_file.write("spectral", {"rows": rows, "tolerance": args.tolerance}, args.json, dev)


if __name__ == "__main__":
    main()
