"""Concurrent clients against a real server: every answer must be right.

Starts `currents serve` on a free loopback port with a fresh data directory, uploads shapes
(the hippocampi of $CURRENTS_TEST_DATA when set, else icospheres), records the answer of
each distinct request once, then lets N client threads issue random requests from that set
for the given time and checks every answer against the recorded one, bit for bit.
Prints requests/s and latency percentiles, writes JSON.

    python bench/clients.py --clients 8 --seconds 60
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import results_file

ROOT = Path(__file__).resolve().parents[1]
# a folder of real shapes (hippocampi/ inside), as the tests take it
DATA = Path(os.environ["CURRENTS_TEST_DATA"]) if os.environ.get("CURRENTS_TEST_DATA") else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def shapes_to_upload(n: int):
    if DATA is not None and (DATA / "hippocampi").is_dir():
        files = sorted((DATA / "hippocampi").glob("sub-*.vtk"))[:n]
        return [(p.name, p.read_bytes()) for p in files], f"hippocampi ({DATA})", [3.0, 6.0]
    import trimesh

    out = []
    for k in range(n):
        s = trimesh.creation.icosphere(subdivisions=3)
        x = s.vertices + 0.05 * np.sin((k + 1) * s.vertices[:, [1, 2, 0]])
        out.append((f"ico{k}.ply", trimesh.Trimesh(x, s.faces, process=False).export(file_type="ply")))
    return out, "icospheres of 1280 faces", [0.2, 0.4]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--shapes", type=int, default=6)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    data_dir = tempfile.mkdtemp(prefix="currents-bench-")
    env = dict(os.environ, CURRENTS_DATA_DIR=data_dir)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env
    )
    try:
        for _ in range(300):
            try:
                if httpx.get(url + "/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        files, what, lengthscales = shapes_to_upload(args.shapes)
        ids = [httpx.post(url + "/shapes", files={"file": f}, timeout=60).json()["id"] for f in files]
        requests = []
        for i in range(len(ids)):
            for j in range(len(ids)):
                if i != j:
                    for ls in lengthscales:
                        for metric in ("currents", "varifold"):
                            requests.append(
                                {
                                    "source": ids[i],
                                    "target": ids[j],
                                    "gradient": "source",
                                    "metric": {"metric": metric, "lengthscale": ls},
                                }
                            )
        expected = {}
        t0 = time.perf_counter()
        for body in requests:
            r = httpx.post(url + "/distances", json=body, timeout=120).json()
            expected[json.dumps(body, sort_keys=True)] = (r["squared_distance"], r["source_gradient"])
        warm_s = time.perf_counter() - t0

        latencies, wrong, errors = [], [], []
        lock = threading.Lock()
        stop = time.perf_counter() + args.seconds

        def client(seed):
            rng = random.Random(seed)
            with httpx.Client(base_url=url, timeout=120) as c:
                while time.perf_counter() < stop:
                    body = rng.choice(requests)
                    t = time.perf_counter()
                    r = c.post("/distances", json=body)
                    dt_ = time.perf_counter() - t
                    with lock:
                        if r.status_code != 200:
                            errors.append(r.status_code)
                            continue
                        latencies.append(dt_)
                        got = r.json()
                        if (got["squared_distance"], got["source_gradient"]) != expected[
                            json.dumps(body, sort_keys=True)
                        ]:
                            wrong.append(body)

        threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        health = httpx.get(url + "/health").json()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)

    lat = np.array(latencies) * 1000
    row = {
        "bench": "clients",
        "when": dt.datetime.now().isoformat(timespec="seconds"),
        "shapes": what,
        "clients": args.clients,
        "seconds": wall,
        "distinct_requests": len(requests),
        "first_pass_s": warm_s,
        "requests": len(latencies),
        "wrong": len(wrong),
        "errors": len(errors),
        "requests_per_s": len(latencies) / wall,
        "p50_ms": float(np.percentile(lat, 50)),
        "p90_ms": float(np.percentile(lat, 90)),
        "p99_ms": float(np.percentile(lat, 99)),
        "device": health["device"],
    }
    print(f"shapes: {what}; {len(requests)} distinct requests (d^2 + source gradient), first pass {warm_s:.1f} s")
    print(
        f"{'clients':>8} {'requests':>9} {'wrong':>6} {'errors':>7} {'req/s':>8} "
        f"{'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8}"
    )
    print(
        f"{args.clients:>8} {row['requests']:>9} {row['wrong']:>6} {row['errors']:>7} {row['requests_per_s']:>8.1f} "
        f"{row['p50_ms']:>8.1f} {row['p90_ms']:>8.1f} {row['p99_ms']:>8.1f}"
    )
    print(f"wrong answers: {len(wrong)}")
    results_file.write("clients", row, args.json)
    return 1 if wrong or errors else 0


if __name__ == "__main__":
    sys.exit(main())
