"""What a lengthscale does: the relative squared distance d^2 / (<S,S> + <T,T>) of shipped
pairs against the lengthscale in units of the pair's diameter (the rule's 0.1 marked), and
one source's gradient at three lengthscales. Writes bench/results/lengthscale-<date>.json
and a picture, docs/metrics.md's "Choosing a lengthscale".

    python bench/lengthscale.py [--out PNG]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.results_file import RESULTS, write  # noqa: E402
from service.compute import engine  # noqa: E402
from service.compute.device import default_device  # noqa: E402
from service.domain.shapes import suggested_lengthscales  # noqa: E402
from service.formats.readers import read_shape  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
PAIRS = {
    "skulls (curves)": (DATA / "skulls" / "skull_alpha.vtk", DATA / "skulls" / "skull_beta.vtk"),
    "hippocampi (surfaces)": (DATA / "hippocampi" / "sub-01.vtk", DATA / "hippocampi" / "sub-02.vtk"),
}
FRACTIONS = np.geomspace(0.01, 2.0, 25)
SHOWN = (0.02, 0.1, 0.5)  # the gradient's pictures


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=None, help="the picture (default: bench/results/lengthscale-DATE.png)")
    args = ap.parse_args()
    device = default_device()
    rows, curves = [], {}
    for label, (a, b) in PAIRS.items():
        s, t = read_shape(a), read_shape(b)
        diameter = suggested_lengthscales([s.diameter, t.diameter])["median_diameter"]
        rel = []
        for f in FRACTIONS:
            r = engine.squared_distance(s, t, {"lengthscale": f * diameter, "precision": "double"}, "none", device)
            rel.append(r.squared_distance / sum(r.self_energies))
            rows.append({"pair": label, "fraction": float(f), "relative_d2": rel[-1]})
        curves[label] = (s, t, diameter, np.array(rel))
        print(
            f"{label}: diameter {diameter:.4g}; relative d^2 at 0.02 / 0.1 / 0.5 of it: "
            + " / ".join(f"{np.interp(np.log(x), np.log(FRACTIONS), rel):.3f}" for x in SHOWN)
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 4))
    ax = fig.add_subplot(1, 4, 1)
    for label, (_, _, _, rel) in curves.items():
        ax.semilogx(FRACTIONS, rel, label=label)
    ax.axvline(0.1, color="0.5", ls="--", lw=1)
    ax.set_xlabel("L / D (D: the median diameter)")
    ax.set_ylabel("d² / (<S,S> + <T,T>)")
    ax.set_title("coarser to the right")
    ax.legend(fontsize=7)
    s, t, diameter, _ = curves["skulls (curves)"]
    for k, f in enumerate(SHOWN):
        r = engine.squared_distance(s, t, {"lengthscale": f * diameter, "precision": "double"}, "source", device)
        g = np.linalg.norm(r.source_gradient, axis=1)
        ax = fig.add_subplot(1, 4, k + 2)
        ax.plot(*t.vertices[:, :2].T, color="0.8", lw=0.8)
        sc = ax.scatter(*s.vertices[:, :2].T, c=g / g.max(), s=4, cmap="viridis")
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"|gradient| at L = {f:g} D", fontsize=9)
    fig.colorbar(sc, ax=fig.axes[1:], shrink=0.6, label="relative to its largest")
    date = __import__("datetime").date.today().strftime("%Y%m%d")
    out = args.out or RESULTS / f"lengthscale-{date}.png"
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(f"wrote {out}")
    write("lengthscale", {"rows": rows, "picture": out.name}, path=RESULTS / f"lengthscale-{date}.json", device=device)


if __name__ == "__main__":
    main()
