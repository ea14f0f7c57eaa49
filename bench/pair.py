"""Pair-kernel speed: our OpenCL kernels next to blocked numpy float64, in one process.

Currents d^2 between an icosphere and a smoothly deformed copy; "pairs" counts all three
terms (3 F^2; a self-term summed over half its block pairs counts as what it stands for);
with --normal-cycles also the normal cycles of the same surfaces, per edge
pair (3 E^2, E = 1.5 F edges; gauss2 evaluates 4 node pairs per edge pair). Prints a table
(ms and ns per pair, min over repeats) and writes JSON. "S to T" and "T to S": the two
orientations; the one whose source has the smaller content id sums the cross term once,
the other needs it once more for its gradient, and which one that is differs from size to
size, so the summary also compares each size's orientations like with like.

    python bench/pair.py                 # 1k, 5k, 20k, 80k faces
    python bench/pair.py --sizes 1280 5120 --repeats 5 --numpy-max 5120
    python bench/pair.py --sizes 1280 20480 --small-repeats 100   # many calls where each is short
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import results_file  # noqa: E402
from timing import seconds  # noqa: E402

from service.compute import engine  # noqa: E402
from service.compute.device import default_device  # noqa: E402
from service.domain import geometry
from service.domain.shapes import from_arrays  # noqa: E402

try:  # the precision auto and its error bound exist from the version that states bounds on
    from service.domain.metric_schema import PRECISIONS

    AUTO = "auto" in PRECISIONS
except ImportError:
    AUTO = False
SUBDIVISIONS = {80: 1, 320: 2, 1280: 3, 5120: 4, 20480: 5, 81920: 6}


def icosphere_pair(faces: int):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=SUBDIVISIONS[faces])
    x = np.asarray(s.vertices)
    y = x + 0.05 * np.sin(3.0 * x[:, [1, 2, 0]])
    return from_arrays(x, faces=s.faces), from_arrays(y, faces=s.faces)


# ------------------------------------------------------------ blocked numpy float64


def _numpy_term(P, A, Q, B, c, grad, rows_a_block=256, cols_a_block=1024, threads=2):
    """sum_ij exp(-c |p_i - q_j|^2) <a_i, b_j> and the gradient in (p_i, a_i), in tiles of
    ``rows_a_block`` x ``cols_a_block`` that stay in L2 and are worked on in place (the
    exponent built into the product's buffer, ``np.exp(K, out=K)``), the squared norms once;
    numpy releases the GIL inside its loops, so row blocks run on ``threads`` threads."""
    pp, qq = (P * P).sum(1), (Q * Q).sum(1)

    def rows(i):
        p, a, pi = P[i : i + rows_a_block], A[i : i + rows_a_block], pp[i : i + rows_a_block]
        value, gp, ga = 0.0, np.zeros_like(p), np.zeros_like(a)
        K = np.empty((len(p), cols_a_block))
        W = np.empty((len(p), cols_a_block))
        for j in range(0, len(Q), cols_a_block):
            q, b, qj = Q[j : j + cols_a_block], B[j : j + cols_a_block], qq[j : j + cols_a_block]
            k, w = K[:, : len(q)], W[:, : len(q)]
            np.matmul(p, q.T, out=k)
            k *= 2.0 * c
            k -= c * pi[:, None]
            k -= c * qj[None, :]
            np.minimum(k, 0.0, out=k)  # -c r^2, rounding kept from going positive
            np.exp(k, out=k)
            np.matmul(a, b.T, out=w)
            w *= k
            value += w.sum()
            if grad:
                ga += k @ b
                gp += -2.0 * c * (w.sum(1)[:, None] * p - w @ q)
        return value, gp, ga

    with ThreadPoolExecutor(threads) as pool:
        parts = list(pool.map(rows, range(0, len(P), rows_a_block)))
    value = sum(v for v, _, _ in parts)
    if not grad:
        return value, None
    return value, np.concatenate([np.concatenate([gp, ga], 1) for _, gp, ga in parts])


def variant_distance(dev, S, T, lengthscale, precision, grad, **variant):
    """The engine's pair sums (as ``engine.squared_distance`` lays them out) with a kernel
    variant (vw, exp_impl) swapped in."""
    from service.domain.metrics import MetricSpec, plan

    spec = MetricSpec.parse({"lengthscale": lengthscale, "precision": precision})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kern = dev.kernel(a.kernel, **variant)
    packed = dev.pack([a.elements.fields, b.elements.fields], kern)
    # the cross term oriented as the engine does (smaller id as the source), and once more
    # the other way for a source gradient when it is the other way; one launch
    cross = engine._canonical(0, 1, [S.content_hash(), T.content_hash()])
    pairs = [cross, (0, 0), (1, 1)] + ([(0, 1)] if grad and cross != (0, 1) else [])
    graded = np.array([grad and p in ((0, 0), (0, 1)) for p in pairs])
    sums = dev.pair_sums(kern, packed, np.array(pairs), graded)
    values = dict(zip(pairs, sums.values))
    g = None
    if grad:
        grads = dict(zip(pairs, sums.grads))
        g = a.elements.vertex_gradient(2 * grads[(0, 0)] - 2 * grads[(0, 1)])
    return values[(0, 0)] + values[(1, 1)] - 2 * values[cross], g


def exp_throughput(dev, double: bool = False, vw: int = 8, exp_impl: int = 0, iters: int = 2000) -> float:
    """Measured exps per second of bench/roofline.cl (exp + FMA only): the roofline the pair
    kernels are compared with."""
    import pyopencl as cl

    dtype = np.float64 if double else np.float32
    knl = dev.build(
        Path(__file__).resolve().parent / "roofline.cl",
        "exp_fma",
        {"REAL_DOUBLE": int(double), "VW": vw, "EXP_IMPL": exp_impl},
        denormals_to_zero=not double,
    )
    n = 64 * 64 * dev.info.compute_units
    out = cl.Buffer(dev.context, cl.mem_flags.WRITE_ONLY, 8 * n)
    best = float("inf")
    with dev.lock:
        for _ in range(4):
            t0 = time.perf_counter()
            knl(dev.queue, (n,), (8,), np.int32(iters), dtype(1e-5), out)
            dev.queue.finish()
            best = min(best, time.perf_counter() - t0)
    return n * iters * 4 * vw / best


def keops_distance(S, T, lengthscale, grad):
    """KeOps (pykeops) float32 LazyTensor reduction, when installed."""
    import torch
    from pykeops.torch import LazyTensor

    es, et = geometry.currents(S), geometry.currents(T)
    xs = torch.tensor(es.points, dtype=torch.float32, requires_grad=grad)
    ns = torch.tensor(es.attrs, dtype=torch.float32, requires_grad=grad)
    xt = torch.tensor(et.points, dtype=torch.float32)
    nt = torch.tensor(et.attrs, dtype=torch.float32)
    c = 1.0 / (2 * lengthscale**2)

    def term(x, n, y, m):
        K = (-c * LazyTensor(x[:, None, :]).sqdist(LazyTensor(y[None, :, :]))).exp()
        return (K * (LazyTensor(n[:, None, :]) | LazyTensor(m[None, :, :]))).sum(1).sum()

    d2 = term(xs, ns, xs, ns) - 2 * term(xs, ns, xt, nt) + term(xt, nt, xt, nt)
    if grad:
        d2.backward()
    return float(d2.detach()), None


def torch_distance(S, T, lengthscale, grad, block=2048):
    """torch float32 on the CPU, blocked like the numpy one (exp argument clamped: some
    exps slow down 10-40x on arguments below -87), gradient by hand; when installed."""
    import torch

    es, et = geometry.currents(S), geometry.currents(T)
    P, A = torch.tensor(es.points, dtype=torch.float32), torch.tensor(es.attrs, dtype=torch.float32)
    Q, B = torch.tensor(et.points, dtype=torch.float32), torch.tensor(et.attrs, dtype=torch.float32)
    c = 1.0 / (2 * lengthscale**2)

    def term(P, A, Q, B, want):
        value = torch.zeros((), dtype=torch.float64)
        gp, ga = torch.zeros_like(P), torch.zeros_like(A)
        for i in range(0, len(P), block):
            p, a = P[i : i + block], A[i : i + block]
            for j in range(0, len(Q), block):
                q, b = Q[j : j + block], B[j : j + block]
                K = torch.exp(torch.clamp(-c * torch.cdist(p, q) ** 2, min=-80.0))
                W = K * (a @ b.T)
                value += W.sum(dtype=torch.float64)
                if want:
                    ga[i : i + block] += K @ b
                    gp[i : i + block] += -2.0 * c * (W.sum(1, keepdim=True) * p - W @ q)
        return float(value), (torch.cat([gp, ga], 1).double().numpy() if want else None)

    ss, gss = term(P, A, P, A, grad)
    st, gst = term(P, A, Q, B, grad)
    tt, _ = term(Q, B, Q, B, False)
    return ss - 2 * st + tt, (es.vertex_gradient(2 * gss - 2 * gst) if grad else None)


def available(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def numpy_distance(S, T, lengthscale, grad):
    es, et = geometry.currents(S), geometry.currents(T)
    c = 1.0 / (2 * lengthscale**2)
    ss, gss = _numpy_term(es.points, es.attrs, es.points, es.attrs, c, grad)
    st, gst = _numpy_term(es.points, es.attrs, et.points, et.attrs, c, grad)
    tt, _ = _numpy_term(et.points, et.attrs, et.points, et.attrs, c, False)
    d2 = ss - 2 * st + tt
    return d2, (es.vertex_gradient(2 * gss - 2 * gst) if grad else None)


# ------------------------------------------------------------ the run


def bound_cost(dev, S, T, lengthscale, runs: int) -> dict:
    """Paired runs, alternating: the pair sums with their error bound, then without (the
    accumulation compiled out), ``runs`` times; the median and quartiles of the ratios of
    neighbouring runs, which a slow drift of the machine's speed does not move."""
    out = {}
    for grad in (False, True):
        ratios = []
        for k in range(runs):
            order = (1, 0) if k % 2 else (0, 1)  # which goes first alternates too
            t = {}
            for with_bound in order:
                t0 = time.perf_counter()
                variant_distance(dev, S, T, lengthscale, "single", grad, with_bound=with_bound)
                t[with_bound] = time.perf_counter() - t0
            ratios.append(t[1] / t[0])
        q1, med, q3 = np.percentile(ratios, [25, 50, 75])
        out["grad" if grad else "d2"] = {"median": float(med), "q1": float(q1), "q3": float(q3), "runs": runs}
    return out


def calibration() -> float:
    """ms for a fixed numpy workload: compare runs only when this agrees."""
    x = np.random.default_rng(0).standard_normal((1000, 1000))
    t0 = time.perf_counter()
    for _ in range(5):
        np.exp(-x * x).sum()
    return 1000 * (time.perf_counter() - t0)


def _oriented(rows: list[dict], faces: int, smaller_first: bool) -> dict | None:
    """The single-precision row of ``faces`` whose source has the smaller content id (or not)."""
    return next((r for r in rows if r["faces"] == faces and r.get("source_has_smaller_id") is smaller_first), None)


def summary(rows: list[dict]) -> None:
    """The ratios that compare runs on a noisy machine: each size's ns per pair against the
    largest size's, both orientations, and double against single (d2 / + gradient)."""
    by = {(r["faces"], r["method"]): r for r in rows}
    sizes = sorted({r["faces"] for r in rows})
    if not sizes or (sizes[-1], "opencl single") not in by:
        return
    top = by[(sizes[-1], "opencl single")]
    for F in sizes:
        parts = []
        for name in ("opencl single", "opencl single, T to S"):
            r = by.get((F, name))
            if r is not None and F != sizes[-1]:
                d2, grad = r["d2_ns_per_pair"] / top["d2_ns_per_pair"], r["grad_ns_per_pair"] / top["grad_ns_per_pair"]
                parts.append(f"{name[7:]} {d2:.2f}x / {grad:.2f}x the {sizes[-1]}-face single rate")
        # like with like: the orientation that sums the cross term once (the source of the
        # smaller content id), and the other, whichever of S to T and T to S each size's is
        for once in (True, False):
            mine, theirs = (_oriented(rows, size, once) for size in (F, sizes[-1]))
            if mine is not None and theirs is not None and F != sizes[-1]:
                d2 = mine["d2_ns_per_pair"] / theirs["d2_ns_per_pair"]
                grad = mine["grad_ns_per_pair"] / theirs["grad_ns_per_pair"]
                which = "smaller" if once else "larger"
                parts.append(f"source of the {which} id {d2:.2f}x / {grad:.2f}x its rate at {sizes[-1]}")
        single, double = by.get((F, "opencl single")), by.get((F, "opencl double"))
        if single and double:
            parts.append(
                f"double {double['d2_ns_per_pair'] / single['d2_ns_per_pair']:.2f}x / "
                f"{double['grad_ns_per_pair'] / single['grad_ns_per_pair']:.2f}x single"
            )
        if parts:
            print(f"{F:>7} per pair, d2 / +grad: " + "; ".join(parts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1280, 5120, 20480, 81920], choices=sorted(SUBDIVISIONS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--small-repeats",
        type=int,
        default=None,
        help="repeats at 1,280 faces and below (default: --repeats): a call of a millisecond needs "
        "hundreds for its minimum, and in the same run the summary compares it with 20k faces",
    )
    ap.add_argument(
        "--bound-cost",
        type=int,
        default=0,
        metavar="RUNS",
        help="only price the error bound: RUNS paired runs with and without it per size (median ratio)",
    )
    ap.add_argument(
        "--rounds", type=int, default=1, help="rounds over all methods of a size (minimum kept): alternation for noise"
    )
    ap.add_argument("--numpy-max", type=int, default=81920, help="largest size also run in numpy")
    ap.add_argument("--lengthscale", type=float, default=0.2)
    ap.add_argument("--json", type=Path, default=None, help="where to write the results")
    ap.add_argument(
        "--variants",
        nargs="*",
        default=[],
        help="kernel variants next to the default, e.g. vw=16,exp_impl=2 (single precision)",
    )
    ap.add_argument(
        "--normal-cycles",
        action="store_true",
        help="also normal cycles of the surfaces (ns per edge pair, both quadratures)",
    )
    ap.add_argument(
        "--peers-max", type=int, default=20480, help="largest size also run in pykeops and torch (each when installed)"
    )
    args = ap.parse_args(argv)

    dev = default_device()
    print(f"device: {dev.info.platform} / {dev.info.name} ({dev.info.compute_units} compute units)")
    print(f"calibration (numpy exp, 5M): {calibration():.1f} ms")
    from service.domain.metrics import MetricSpec, plan

    default_kernel = dev.kernel(
        plan(MetricSpec.parse({"lengthscale": 1.0, "precision": "single"}), icosphere_pair(80)[0]).terms[0].kernel
    )
    exp_rate = exp_throughput(dev, vw=default_kernel.vw, exp_impl=default_kernel.exp_impl)
    print(
        f"exp roofline (bench/roofline.cl, the default kernel's exp, float): {exp_rate / 1e9:.2f} G exp/s "
        f"= {1e9 / exp_rate:.3f} ns per pair at best"
    )
    if args.bound_cost:
        rows = []
        for F in args.sizes:
            S, T = icosphere_pair(F)
            for grad in (False, True):  # build both kernels first
                for wb in (0, 1):
                    variant_distance(dev, S, T, args.lengthscale, "single", grad, with_bound=wb)
            cost = bound_cost(dev, S, T, args.lengthscale, args.bound_cost)
            rows.append({"faces": F, **cost})
            for what, c in cost.items():
                print(
                    f"{F:>7} l={args.lengthscale:g} {what:<5} with / without the bound: median {c['median']:.3f}x "
                    f"(quartiles {c['q1']:.3f}-{c['q3']:.3f}, {c['runs']} paired runs)",
                    flush=True,
                )
        results_file.write("bound-cost", {"lengthscale": args.lengthscale, "rows": rows}, args.json, dev)
        return
    variants = []
    for text in args.variants:
        kv = dict(item.split("=") for item in text.split(","))
        variants.append((f"variant {text}", {k: int(v) for k, v in kv.items()}))
    rows = []
    header = f"{'faces':>7} {'method':<30} {'d2 ms':>10} {'d2 ns/pair':>11} {'+grad ms':>10} {'+grad ns/pair':>14}"
    print(header)
    print("-" * len(header))
    for F in args.sizes:
        S, T = icosphere_pair(F)
        smaller_first = engine._canonical(0, 1, [S.content_hash(), T.content_hash()]) == (0, 1)
        pairs = 3.0 * F * F
        methods = [(f"opencl {p}", p, None) for p in ("single", "double")]
        # the same pair the other way round: the source gradient of the shape with the larger
        # content id needs the cross term once more (one of the two directions pays it)
        methods.append(("opencl single, T to S", "single", "swapped"))
        if AUTO:  # the default precision: single, redone in double where its bound is too loose
            methods.append(("opencl auto", "auto", None))
            # the pair sums alone (no engine around them), and what the error bound costs: the
            # same kernel with its accumulation compiled out
            methods.append(("opencl single, pair sums", "single", {}))
            methods.append(("opencl single, no bound", "single", {"with_bound": 0}))
        if args.normal_cycles:
            methods += [
                (f"opencl {p} normal cycles {q}", p, {"quadrature": q})
                for p in ("single", "double")
                for q in ("midpoint", "gauss2")
            ]
        methods += [(name, "single", v) for name, v in variants]
        if F <= args.numpy_max:
            methods.append(("numpy float64 blocked", None, None))
        if F <= args.peers_max and available("pykeops") and available("torch"):
            methods.append(("keops float32", "keops", None))
        if F <= args.peers_max and available("torch"):
            methods.append(("torch float32 blocked", "torch", None))
        best = {}
        for _ in range(args.rounds):
            for name, precision, variant in methods:
                rep = args.repeats if precision in ("single", "double") or F <= 5120 else 1
                if F <= 1280 and args.small_repeats is not None:
                    rep = args.small_repeats
                if variant is not None and "quadrature" in variant:
                    spec = {
                        "metric": "normal_cycles",
                        "lengthscale": args.lengthscale,
                        "precision": precision,
                        **variant,
                    }
                    t_d2 = seconds(lambda: engine.squared_distance(S, T, spec, gradient="none", device=dev), rep)
                    t_gr = seconds(lambda: engine.squared_distance(S, T, spec, gradient="source", device=dev), rep)
                elif variant == "swapped":
                    spec = {"lengthscale": args.lengthscale, "precision": precision}
                    t_d2 = seconds(lambda: engine.squared_distance(T, S, spec, gradient="none", device=dev), rep)
                    t_gr = seconds(lambda: engine.squared_distance(T, S, spec, gradient="source", device=dev), rep)
                elif variant is not None:
                    t_d2 = seconds(
                        lambda: variant_distance(dev, S, T, args.lengthscale, precision, False, **variant), rep
                    )
                    t_gr = seconds(
                        lambda: variant_distance(dev, S, T, args.lengthscale, precision, True, **variant), rep
                    )
                elif precision in ("keops", "torch"):
                    fn = keops_distance if precision == "keops" else torch_distance
                    t_d2 = seconds(lambda: fn(S, T, args.lengthscale, False), rep)
                    t_gr = seconds(lambda: fn(S, T, args.lengthscale, True), rep)
                elif precision:
                    spec = {"lengthscale": args.lengthscale, "precision": precision}
                    used = engine.squared_distance(S, T, spec, gradient="none", device=dev).precision_used
                    if precision == "auto":
                        print(f"{'':>7} auto answered in {used}")
                    t_d2 = seconds(lambda: engine.squared_distance(S, T, spec, gradient="none", device=dev), rep)
                    t_gr = seconds(lambda: engine.squared_distance(S, T, spec, gradient="source", device=dev), rep)
                else:
                    t_d2 = seconds(lambda: numpy_distance(S, T, args.lengthscale, False), rep)
                    t_gr = seconds(lambda: numpy_distance(S, T, args.lengthscale, True), rep)
                n_pairs = pairs
                if variant is not None and "quadrature" in variant:  # per edge pair (x4 nodes with gauss2)
                    n_pairs = 3.0 * (1.5 * F) ** 2
                row = {
                    "faces": F,
                    "method": name,
                    "pairs": n_pairs,
                    "d2_ms": 1e3 * t_d2,
                    "d2_ns_per_pair": 1e9 * t_d2 / n_pairs,
                    "grad_ms": 1e3 * t_gr,
                    "grad_ns_per_pair": 1e9 * t_gr / n_pairs,
                    "d2_fraction_of_exp_roofline": (n_pairs / exp_rate) / t_d2,
                }
                if name in ("opencl single", "opencl single, T to S"):
                    # which way round sums the cross term once: the source of the smaller content id
                    row["source_has_smaller_id"] = smaller_first != (variant == "swapped")
                if name not in best or row["d2_ms"] + row["grad_ms"] < best[name]["d2_ms"] + best[name]["grad_ms"]:
                    best[name] = row
                print(
                    f"{F:>7} {name:<30} {row['d2_ms']:>10.1f} {row['d2_ns_per_pair']:>11.3f} "
                    f"{row['grad_ms']:>10.1f} {row['grad_ns_per_pair']:>14.3f}",
                    flush=True,
                )
        rows += best.values()
        by = {r["method"]: r for r in rows if r["faces"] == F}
        ours = by["opencl single"]
        print(f"{'':>7} opencl single d2 at {100 * ours['d2_fraction_of_exp_roofline']:.0f}% of the exp roofline")
        if "opencl single, no bound" in by:
            bare = by["opencl single, no bound"]
            for name in ("opencl single, pair sums", "opencl single", "opencl auto"):
                print(
                    f"{'':>7} {name} over the pair sums without the bound: d2 "
                    f"{by[name]['d2_ms'] / bare['d2_ms']:.3f}x, +grad {by[name]['grad_ms'] / bare['grad_ms']:.3f}x"
                )
        for other in ("numpy float64 blocked", "keops float32", "torch float32 blocked"):
            if other in by:
                for p in ("single", "double"):
                    r = by[f"opencl {p}"]
                    print(
                        f"{'':>7} speed-up of {p} over {other}: d2 {by[other]['d2_ms'] / r['d2_ms']:.1f}x, "
                        f"+grad {by[other]['grad_ms'] / r['grad_ms']:.1f}x"
                    )

    summary(rows)
    default = {"vw": default_kernel.vw, "exp_impl": default_kernel.exp_impl}
    results_file.write(
        "pair",
        {"lengthscale": args.lengthscale, "exp_per_s": exp_rate, "default_kernel": default, "rows": rows},
        args.json,
        dev,
    )


if __name__ == "__main__":
    main()
