"""Two checkouts of the project side by side: the engine's distances of each, in turn.

A change's gain is smaller than this machine's drift over a few minutes, so the two
versions run alternately, each in a fresh process of its own checkout (``git worktree add
/tmp/before <commit>``), ``--rounds`` times; the minimum over every call of every round is
kept per case and the ratio printed. Cases: the bench pair of bench/pair.py (an icosphere
and a deformed copy) in single precision both ways round (the source with the smaller
content id sums the cross term once, the other needs it once more for its gradient) and
in double, without and with the source gradient. Writes JSON.

    python bench/checkouts.py /tmp/before . --faces 1280 --calls 150 --rounds 3
    python bench/checkouts.py /tmp/before . --faces 20480 --calls 3 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import results_file  # noqa: E402

CASES = [
    ("single", False, "none"),
    ("single", False, "source"),
    ("single", True, "none"),
    ("single", True, "source"),
    ("double", False, "none"),
    ("double", False, "source"),
]


def measure(faces: int, calls: int) -> dict:
    """In this process (this checkout's package): case -> best ms of ``calls`` calls."""
    import pair

    from service.compute import engine
    from service.compute.device import default_device

    dev = default_device()
    S, T = pair.icosphere_pair(faces)
    smaller_first = engine._canonical(0, 1, [S.content_hash(), T.content_hash()]) == (0, 1)
    out = {}
    for precision, swapped, gradient in CASES:
        a, b = (T, S) if swapped else (S, T)
        spec = {"lengthscale": 0.2, "precision": precision}
        for _ in range(3):
            engine.squared_distance(a, b, spec, gradient=gradient, device=dev)
        best = float("inf")
        for _ in range(calls):
            t0 = time.perf_counter()
            engine.squared_distance(a, b, spec, gradient=gradient, device=dev)
            best = min(best, time.perf_counter() - t0)
        lucky = smaller_first != swapped
        name = f"{precision}, {'smaller id' if lucky else 'larger id'} as source, gradient {gradient}"
        out[name] = 1e3 * best
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", type=Path, help="the checkout to compare against")
    ap.add_argument("after", type=Path, help="the checkout with the change")
    ap.add_argument("--faces", type=int, default=1280)
    ap.add_argument("--calls", type=int, default=150, help="calls per case and round (the minimum is kept)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:  # run by the parent for one checkout: its package and bench pair first
        sys.path[:0] = [str(args.child / "bench"), str(args.child)]
        print(json.dumps(measure(args.faces, args.calls)))
        return
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    runs = {k: [] for k in trees}
    for _ in range(args.rounds):
        for label, tree in trees.items():
            cmd = [
                sys.executable,
                __file__,
                str(args.before),
                str(args.after),
                "--faces",
                str(args.faces),
                "--calls",
                str(args.calls),
                "--child",
                str(tree),
            ]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=tree)
            runs[label].append(json.loads(done.stdout.strip().splitlines()[-1]))
    best = {k: {case: min(r[case] for r in rs) for case in rs[0]} for k, rs in runs.items()}
    print(f"{args.faces} faces, best of {args.rounds} rounds x {args.calls} calls, before: {trees['before']}")
    for case, before in best["before"].items():
        after = best["after"][case]
        print(f"  {case:<52} before {before:9.3f} ms  after {after:9.3f} ms  after / before {after / before:.3f}")
    results_file.write(
        "checkouts",
        {
            "faces": args.faces,
            "calls": args.calls,
            "rounds": args.rounds,
            "trees": {k: str(v) for k, v in trees.items()},
            "best_ms": best,
            "runs": runs,
        },
        args.json,
    )


if __name__ == "__main__":
    main()
