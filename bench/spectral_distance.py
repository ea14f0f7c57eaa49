"""One distance by the spectral path against the exact sums, in one process: deformed
icospheres (a pair at each size), the metric's lengthscale a fraction of their diameter,
each way timed with and without the source's gradient (the best of ``--repeats``, after a
warm-up call that builds the kernels and plans), and the spectral answer's deviation from
the exact double-precision one (d^2 relative to <S,S> + <T,T>, the gradient relative to its
largest row) beside its stated bound and estimate. The exact sums run in the service's
default precision (auto) and in double; nothing is cached between calls (the self-terms
are summed each time, as for a pair seen once).

    python bench/spectral_distance.py                         # 1,280 to 20,480 faces at 5% and 10%
    python bench/spectral_distance.py --subdivisions 6 --fractions 0.05
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import results_file  # noqa: E402
from timing import best  # noqa: E402

from service.compute import engine  # noqa: E402
from service.compute.device import default_device  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402


def pair(subdivisions: int):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    x, f = np.asarray(s.vertices), np.asarray(s.faces)
    rng = np.random.default_rng(subdivisions)
    y = x * (1 + 0.1 * np.sin(3 * x[:, [1, 2, 0]])) + 0.05 * rng.normal(size=3)
    return from_arrays(x, faces=f), from_arrays(y, faces=f)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subdivisions", type=int, nargs="+", default=[3, 4, 5], help="3: 1,280 faces; 5: 20,480")
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.05, 0.1], help="lengthscale / diameter")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    dev = default_device()
    head = (
        f"{'faces':>7} {'l/D':>5} {'grad':>6} {'exact auto s':>12} {'exact double s':>14} {'spectral s':>10} "
        f"{'auto/spec':>9} {'|d2 err|/(SS+TT)':>16} {'bound':>9} {'estimate':>9} {'grad err':>9}"
    )
    print(head)
    print("-" * len(head))
    rows = []
    for sub in args.subdivisions:
        S, T = pair(sub)
        diameter = S.diameter
        for fraction in args.fractions:
            metric = {"lengthscale": fraction * diameter}
            for gradient in ("none", "source"):

                def run(extra, gradient=gradient):
                    return engine.squared_distance(S, T, {**metric, **extra}, gradient=gradient, device=dev)

                t_auto, _ = best(lambda: run({}), args.repeats)
                t_double, exact = best(lambda: run({"precision": "double"}), args.repeats)
                t_spec, spec = best(lambda: run({"method": "spectral"}), args.repeats)
                scale = sum(exact.self_energies)
                err = abs(spec.squared_distance - exact.squared_distance) / scale
                gerr = None
                if gradient == "source":
                    g = exact.source_gradient
                    gerr = float(np.abs(spec.source_gradient - g).max() / np.abs(g).max())
                row = {
                    "faces": S.n_elements,
                    "fraction": fraction,
                    "gradient": gradient,
                    "exact_auto_s": t_auto,
                    "exact_double_s": t_double,
                    "spectral_s": t_spec,
                    "d2_error_relative": err,
                    "bound_relative": spec.error_bound / scale,
                    "estimate_relative": spec.error_estimate / scale,
                    "gradient_error_relative": gerr,
                }
                rows.append(row)
                print(
                    f"{S.n_elements:>7} {fraction:>5.2f} {gradient:>6} {t_auto:>12.3f} {t_double:>14.3f} "
                    f"{t_spec:>10.3f} {t_auto / t_spec:>9.2f} {err:>16.1e} {row['bound_relative']:>9.1e} "
                    f"{row['estimate_relative']:>9.1e} {'' if gerr is None else f'{gerr:.1e}':>9}",
                    flush=True,
                )
    results_file.write("spectral-distance", {"rows": rows}, args.json, dev)
    return 0


if __name__ == "__main__":
    sys.exit(main())
