"""A distance through a warm server next to the kernel it runs, in one run.

Starts `currents serve` on 127.0.0.1 (a fresh data directory), uploads the bench pair of
bench/pair.py (two 20k-face icospheres), asks POST /distances once (the self-terms are
computed and cached) and then N more times (only the cross term is left to compute), and
times, beside it in this process, the same cross term as bare pair sums
(`Device.pair_sums` on the packed sets, what the server's engine calls). Prints the ratio
of the warm request's wall time (client side, one kept connection) and its `elapsed_ms`
(server side) to the kernel's: the pair sums alone on sets already packed, and packed from
scratch too; and to the pair sums alone after the same pause as the request's (a call after
0.5 s idle runs cold on this kind of machine: the PoCL threads and the cores wake up, caches
refill; 0.2 ms of engine code takes ~0.7 ms then). Writes JSON.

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

from service.compute.device import default_device  # noqa: E402
from service.domain.metrics import MetricSpec, plan  # noqa: E402


def serve(data_dir: str, port: int):
    env = dict(os.environ, CURRENTS_DATA_DIR=data_dir)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--port", str(port), "--log-level", "warning"],
        env=env,
    )
    import httpx

    for _ in range(300):
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not come up")


def cross_term_seconds(S, T, lengthscale, repeats, pause: float = 0.5):
    """Best times of the cross term's pair sums (single precision) in this process: packed
    from scratch and summed, summed alone on sets already on the device, and summed alone
    ``pause`` seconds after that (cold, as the server's request after its pause)."""
    dev = default_device()
    spec = MetricSpec.parse({"lengthscale": lengthscale, "precision": "single"})
    a, b = plan(spec, S).terms[0], plan(spec, T).terms[0]
    kern = dev.kernel(a.kernel)
    best, alone = float("inf"), float("inf")
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        packed = dev.pack([a.elements.fields, b.elements.fields], kern)
        t1 = time.perf_counter()
        dev.pair_sums(kern, packed, np.array([[0, 1]]))
        t2 = time.perf_counter()
        dev.pair_sums(kern, packed, np.array([[0, 1]]))
        best, alone = min(best, t2 - t0), min(alone, t2 - t1, time.perf_counter() - t2)
    time.sleep(pause)
    t0 = time.perf_counter()
    dev.pair_sums(kern, packed, np.array([[0, 1]]))
    return best, alone, time.perf_counter() - t0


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
            req = {
                "source": ids[0],
                "target": ids[1],
                "gradient": "none",
                "metric": {"lengthscale": args.lengthscale, "precision": "single"},
            }
            first = httpx.post(url + "/distances", json=req, timeout=300).json()
            walls, servers = [], []
            with httpx.Client(base_url=url, timeout=300) as client:  # one connection, as a client keeps
                for _ in range(args.repeats):
                    # the kernel alone, then the request, in turn; a pause between them, since PoCL's
                    # threads in this process keep spinning a moment after a launch and would take
                    # the cores from the server
                    kernel, alone, cold = cross_term_seconds(S, T, args.lengthscale, 1)
                    time.sleep(0.5)
                    t0 = time.perf_counter()
                    r = client.post("/distances", json=req).json()
                    walls.append((time.perf_counter() - t0, kernel, alone, cold))
                    servers.append(r["elapsed_ms"] / 1e3)
                    assert r["squared_distance"] == first["squared_distance"]
                    time.sleep(0.5)
        finally:
            proc.terminate()
            proc.wait(20)
    wall, kernel, alone, cold = (min(run[i] for run in walls) for i in range(4))
    server = min(servers)
    print(
        f"{args.faces} faces, l = {args.lengthscale}: cross-term pair sums {1e3 * alone:.1f} ms on packed sets, "
        f"{1e3 * kernel:.1f} ms packed from scratch; warm /distances {1e3 * wall:.1f} ms at the client "
        f"({wall / alone:.3f}x / {wall / kernel:.3f}x), {1e3 * server:.1f} ms in the engine "
        f"({server / alone:.3f}x / {server / kernel:.3f}x); the first request (self-terms too) "
        f"{first['elapsed_ms']:.1f} ms; the pair sums alone after the request's pause {1e3 * cold:.1f} ms: "
        f"the request {wall / cold:.3f}x at the client, {server / cold:.3f}x in the engine"
    )
    results_file.write(
        "warm-http",
        {
            "faces": args.faces,
            "lengthscale": args.lengthscale,
            "kernel_s": kernel,
            "sums_alone_s": alone,
            "sums_alone_paused_s": cold,
            "wall_s": wall,
            "engine_s": server,
            "runs": [{"wall_s": w, "kernel_s": k, "sums_alone_s": a, "sums_alone_paused_s": c} for w, k, a, c in walls],
            "first_ms": first["elapsed_ms"],
        },
        args.json,
        default_device(),
    )


if __name__ == "__main__":
    main()
