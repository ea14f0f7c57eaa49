"""Distance-matrix speed: batched tiles next to pair-by-pair engine calls, in one process.

Sets: the starmen curves and the hippocampi of $CURRENTS_TEST_DATA (default: the few shipped in tests/data)
and a synthetic set of 200 tori of 2,000 faces. For each: wall time of the batched matrix,
pairs/s, ns per kernel evaluation (every pair term counted, self-terms included), the same
matrix pair by pair through ``engine.squared_distance`` (self-terms computed once and
reused), and the time of one large pair with the same number of kernel evaluations (the
aim: the batched matrix within 2x of it).

    python bench/matrix.py
    python bench/matrix.py --sets starmen --pairwise-max 2000
    python bench/matrix.py --dask local            # starts a scheduler and 2 single-core workers
    python bench/matrix.py --dask tcp://host:8786  # an existing cluster

With --dask: the same tiles in-process and on the cluster, the speed-up, and the time per
tile spent outside the kernel (scheduling, transfer, result handling).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# a folder of real shapes (starmen/, hippocampi/ inside), as the tests take it
SHARED = Path(os.environ.get("CURRENTS_TEST_DATA") or ROOT / "tests" / "data")

import results_file  # noqa: E402

from service.compute import engine  # noqa: E402
from service.compute import matrix as jobs  # noqa: E402
from service.compute.device import default_device  # noqa: E402
from service.domain.metrics import MetricSpec, bind_matrix, plan  # noqa: E402
from service.domain.shapes import from_arrays  # noqa: E402
from service.formats.readers import read_shape  # noqa: E402


def torus(n_major=50, n_minor=20, seed=0):
    """A randomly deformed torus of 2 n_major n_minor faces."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(
        np.linspace(0, 2 * np.pi, n_major, endpoint=False),
        np.linspace(0, 2 * np.pi, n_minor, endpoint=False),
        indexing="ij",
    )
    R, r = 1.0 + 0.1 * rng.standard_normal(), 0.35 + 0.05 * rng.standard_normal()
    x = np.stack([(R + r * np.cos(v)) * np.cos(u), (R + r * np.cos(v)) * np.sin(u), r * np.sin(v)], -1).reshape(-1, 3)
    x = x + 0.05 * np.sin(x @ rng.standard_normal((3, 3)))
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return from_arrays(x, faces=faces)


def load_set(name):
    if name == "starmen":
        files = sorted((SHARED / "starmen").glob("*.vtk"))
        return ([read_shape(p) for p in files], {"lengthscale": 0.3}) if files else (None, None)
    if name == "hippocampi":
        files = sorted((SHARED / "hippocampi").glob("*.vtk"))
        return ([read_shape(p) for p in files], {"lengthscale": 5.0}) if files else (None, None)
    if name == "tori":
        return [torus(seed=k) for k in range(200)], {"lengthscale": 0.2}
    raise SystemExit(f"unknown set {name}")


def evaluations(shapes, spec):
    sizes = np.array(
        [
            [t.elements.points.shape[0] for t in plan(MetricSpec.parse(spec).with_precision("single"), s).terms]
            for s in shapes
        ],
        float,
    )
    total = sizes.sum(axis=0)
    cross = ((total**2 - (sizes**2).sum(axis=0)) / 2).sum()
    return cross + (sizes**2).sum(), len(shapes) * (len(shapes) - 1) // 2


def one_large_pair(shapes, spec, evals, device):
    """Seconds for one pair of the same kind with `evals` kernel evaluations (value only)."""
    n = int(math.sqrt(evals))
    p = plan(MetricSpec.parse(spec).with_precision("single"), shapes[0]).terms[0]
    rng = np.random.default_rng(0)
    # elements spread like the set's: points resampled from its shapes, attributes likewise
    pool = np.concatenate(
        [plan(MetricSpec.parse(spec).with_precision("single"), s).terms[0].elements.fields for s in shapes[:20]], axis=1
    )
    src = pool[:, rng.integers(0, pool.shape[1], n)]
    tgt = pool[:, rng.integers(0, pool.shape[1], n)]
    kern = device.kernel(p.kernel)

    def once():
        device.pair_sums(kern, device.pack([src, tgt], kern), np.array([[0, 1]]))

    once()
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        once()
        best = min(best, time.perf_counter() - t0)
    return best, n


def dask_comparison(name, shapes, spec, dev, address, tile_evaluations, repeats):
    from distributed import Client

    from service.jobs import cluster

    layout = jobs.MatrixLayout.build([str(k) for k in range(len(shapes))], None)
    bound = bind_matrix(MetricSpec.parse(spec).with_precision("single"), [(s.kind, s.dim) for s in shapes])
    comp = jobs.MatrixComputation(shapes, layout, bound, dev, tile_evaluations)
    todo = list(range(len(comp.tiles)))
    t_local = t_dask = math.inf
    device_s = 0.0
    with Client(address, timeout=60, set_as_default=False) as client:
        n_workers = len(client.scheduler_info()["workers"])
        for _ in range(repeats):
            t0 = time.perf_counter()
            local = {t: comp.run_tile(t) for t in todo}
            t_local = min(t_local, time.perf_counter() - t0)
            backend = cluster.DaskTiles(client, comp)
            t0 = time.perf_counter()
            remote = {t: v for t, v in backend.run(todo) if t is not None}
            elapsed = time.perf_counter() - t0
            backend.close()
            if elapsed < t_dask:
                t_dask, device_s = elapsed, backend.device_seconds
    same = all(np.array_equal(local[t], remote[t]) for t in todo)
    overhead_ms = 1e3 * (n_workers * t_dask - device_s) / len(todo)
    return {
        "set": name,
        "tiles": len(todo),
        "tile_evaluations": tile_evaluations,
        "workers": n_workers,
        "in_process_s": t_local,
        "dask_s": t_dask,
        "speedup": t_local / t_dask,
        "device_s_on_workers": device_s,
        "overhead_ms_per_tile": overhead_ms,
        "bit_for_bit": same,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="+", default=["starmen", "hippocampi", "tori"])
    ap.add_argument("--pairwise-max", type=int, default=20000, help="most pairs timed one by one (then extrapolated)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--dask", default=None, help="scheduler address, or 'local' to start 2 single-core workers")
    ap.add_argument("--tile-evaluations", type=int, default=20_000_000, help="tile size for the --dask comparison")
    args = ap.parse_args(argv)
    if args.dask != "local":
        return run(args)
    from service.jobs.cluster import LocalProcesses

    with LocalProcesses(workers=2, threads=1) as cluster:
        args.dask = cluster.address
        print(f"started a scheduler and 2 single-core workers at {args.dask}")
        return run(args)


def run(args):
    dev = default_device()
    print(f"device: {dev.info.platform} / {dev.info.name}")
    header = (
        f"{'set':<11} {'shapes':>6} {'pairs':>7} {'evals':>9} {'batched s':>10} {'pairs/s':>9} {'ns/eval':>8} "
        f"{'pairwise s':>11} {'speed-up':>9} {'1 pair s':>9} {'vs 1 pair':>9}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for name in args.sets:
        shapes, spec = load_set(name)
        if spec is not None:
            spec = {**spec, "method": "exact"}  # the exact sums' speed (bench/spectral.py: the other path)
        if shapes is None:
            print(f"{name:<11} skipped: {SHARED / name} is absent")
            continue
        evals, pairs = evaluations(shapes, spec)
        jobs.compute_matrix(shapes[:3], None, spec, dev)  # build the programs
        t_batch = math.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            d2 = jobs.compute_matrix(shapes, None, spec, dev)
            t_batch = min(t_batch, time.perf_counter() - t0)

        # pair by pair through the engine, self-terms computed once and reused
        t0 = time.perf_counter()
        terms = [engine.self_term(s, spec, dev) for s in shapes]
        done, worst = 0, 0.0
        n = len(shapes)
        for i in range(n):
            for j in range(i + 1, n):
                if done >= args.pairwise_max:
                    break
                r = engine.squared_distance(
                    shapes[i], shapes[j], spec, gradient="none", device=dev, self_terms=(terms[i], terms[j])
                )
                worst = max(worst, abs(r.squared_distance - d2[i, j]) / (terms[i].energy + terms[j].energy))
                done += 1
        t_pairwise = (time.perf_counter() - t0) * pairs / max(done, 1)
        t_large, n_large = one_large_pair(shapes, spec, evals, dev)
        row = {
            "set": name,
            "shapes": n,
            "pairs": pairs,
            "evaluations": evals,
            "batched_s": t_batch,
            "pairs_per_s": pairs / t_batch,
            "ns_per_eval": 1e9 * t_batch / evals,
            "pairwise_s": t_pairwise,
            "pairwise_pairs_timed": done,
            "speedup_over_pairwise": t_pairwise / t_batch,
            "one_large_pair_s": t_large,
            "one_large_pair_n": n_large,
            "ratio_to_one_large_pair": t_batch / t_large,
            "max_relative_difference_to_pairwise": worst,
            "metric": MetricSpec.parse(spec).to_dict(),
        }
        rows.append(row)
        print(
            f"{name:<11} {n:>6} {pairs:>7} {evals:>9.3g} {t_batch:>10.3f} {row['pairs_per_s']:>9.0f} "
            f"{row['ns_per_eval']:>8.3f} {t_pairwise:>11.2f} {row['speedup_over_pairwise']:>8.1f}x "
            f"{t_large:>9.3f} {row['ratio_to_one_large_pair']:>8.2f}x",
            flush=True,
        )
        print(
            f"{'':<11} batched vs pairwise: max |diff| / (<S,S> + <T,T>) = {worst:.2e}"
            + ("" if done == pairs else f" (pairwise timed on {done} pairs, extrapolated)")
        )
        if args.dask:
            d = dask_comparison(name, shapes, spec, dev, args.dask, args.tile_evaluations, args.repeats)
            row["dask"] = d
            print(
                f"{'':<11} dask, {d['workers']} workers, {d['tiles']} tiles of {d['tile_evaluations']:.0e} evals: "
                f"in-process {d['in_process_s']:.3f} s, cluster {d['dask_s']:.3f} s, speed-up {d['speedup']:.2f}x, "
                f"{d['overhead_ms_per_tile']:.1f} ms per tile outside the kernel, bit for bit: {d['bit_for_bit']}",
                flush=True,
            )
    results_file.write("matrix", {"rows": rows}, args.json, dev)


if __name__ == "__main__":
    main()
