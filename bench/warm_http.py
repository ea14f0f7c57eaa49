"""A distance through a warm server next to the kernel it runs, in one run.

Starts `currents serve` on 127.0.0.1 (a fresh data directory), uploads the bench pair of
bench/pair.py (two 20k-face icospheres), asks POST /distances once (the self-terms are
computed and cached) and then N more times (only the cross term is left to compute), and
times, beside it in this process, the same cross term as bare pair sums
(`Device.pair_sums` on the packed sets, what the server's engine calls). Prints the ratio
of the warm request's wall time (client side) and its `elapsed_ms` (server side) to the
kernel's, and writes JSON.

    python bench/warm_http.py --faces 20480 --repeats 5
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pair  # noqa: E402
import results_file  # noqa: E402

from service.compute.opencl import default_device  # noqa: E402
from service.domain.metrics import MetricSpec, plan  # noqa: E402


def serve(data_dir: str, port: int):
    env = dict(os.environ, CURRENTS_DATA_DIR=data_dir)
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--log-level",
                             "warning"], env=env)  # fmt: skip
    import httpx

    for _ in range(300):
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not come up")


def cross_term_seconds(S, T, lengthscale, repeats):
    """Best time of the bare cross-term pair sums (single precision) in this process."""
    dev = default_device()
    spec = MetricSpec.parse({"lengthscale": lengthscale, "precision": "single"})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kern = dev.kernel(a.kernel)
    best = float("inf")
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        packed = dev.pack([a.elements.fields, b.elements.fields], kern)
        dev.pair_sums(kern, packed, np.array([[0, 1]]))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    import httpx

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--faces", type=int, default=20480, choices=sorted(pair.SUBDIVISIONS))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--lengthscale", type=float, default=0.2)
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    S, T = pair.icosphere_pair(args.faces)
    with tempfile.TemporaryDirectory() as d:
        proc = serve(d, args.port)
        try:
            url = f"http://127.0.0.1:{args.port}"
            ids = []
            for s in (S, T):
                body = {"vertices": np.asarray(s.vertices).tolist(), "faces": np.asarray(s.elements).tolist()}
                ids.append(httpx.post(url + "/shapes", json=body, timeout=120).json()["id"])
            req = {"source": ids[0], "target": ids[1], "gradient": "none",
                   "metric": {"lengthscale": args.lengthscale, "precision": "single"}}  # fmt: skip
            first = httpx.post(url + "/distances", json=req, timeout=300).json()
            walls, servers = [], []
            for _ in range(args.repeats):
                # the kernel alone, then the request, in turn; a pause between them, since PoCL's
                # threads in this process keep spinning a moment after a launch and would take
                # the cores from the server
                kernel = cross_term_seconds(S, T, args.lengthscale, 1)
                time.sleep(0.5)
                t0 = time.perf_counter()
                r = httpx.post(url + "/distances", json=req, timeout=300).json()
                walls.append((time.perf_counter() - t0, kernel))
                servers.append(r["elapsed_ms"] / 1e3)
                assert r["squared_distance"] == first["squared_distance"]
                time.sleep(0.5)
        finally:
            proc.terminate()
            proc.wait(20)
    wall = min(w for w, _ in walls)
    kernel = min(k for _, k in walls)
    server = min(servers)
    print(f"{args.faces} faces, l = {args.lengthscale}: cross-term pair sums {1e3 * kernel:.1f} ms; warm /distances "
          f"{1e3 * wall:.1f} ms at the client ({wall / kernel:.3f}x), {1e3 * server:.1f} ms in the engine "
          f"({server / kernel:.3f}x); the first request (self-terms too) {first['elapsed_ms']:.1f} ms")  # fmt: skip
    results_file.write("warm-http", {"faces": args.faces, "lengthscale": args.lengthscale,
                                     "kernel_s": kernel, "wall_s": wall, "engine_s": server,
                                     "runs": [{"wall_s": w, "kernel_s": k} for w, k in walls],
                                     "first_ms": first["elapsed_ms"]}, args.json, default_device())  # fmt: skip


if __name__ == "__main__":
    main()
