"""Concurrent clients against a real server: every answer must be right.

Starts `currents serve` on a free loopback port with a fresh data directory, uploads shapes
(the hippocampi of $CURRENTS_TEST_DATA when set, else icospheres), records the answer of
each distinct request once, then lets N client threads issue random requests from that set
for the given time and checks every answer against the recorded one, bit for bit.
Prints requests/s and latency percentiles, writes JSON.

    python bench/clients.py --clients 8 --seconds 60
    python bench/clients.py --clients 16 --seconds 180 --mixed   # uploads, distances, matrices, deletes

With --mixed each client also uploads new shapes (and deletes its own), runs small matrix
jobs over the fixed shapes (their entries must equal the recorded distances to the bit) and
lists shapes; the server's resident memory is sampled to see that it stays flat.

Under load (``--slow 500 --registration 2500``): meanwhile 500 connections from 50 loopback
addresses send their headers a byte a second and come back as soon as they are closed (the
load of tests/test_slow_clients.py), and a registration of 2,500 control points runs; /health
is timed every quarter second.

    python bench/clients.py --clients 8 --seconds 60 --mixed --slow 500 --registration 2500
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import random
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import results_file
import serve

ROOT = Path(__file__).resolve().parents[1]
# a folder of real shapes (hippocampi/ inside), as the tests take it
DATA = Path(os.environ["CURRENTS_TEST_DATA"]) if os.environ.get("CURRENTS_TEST_DATA") else None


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
    ap.add_argument("--mixed", action="store_true", help="uploads, matrices, deletes and lists beside distances")
    ap.add_argument("--slow", type=int, default=0, help="slow connections (slowloris) kept up meanwhile")
    ap.add_argument("--registration", type=int, default=0, help="control points of a registration run meanwhile")
    args = ap.parse_args(argv)

    proc, url = serve.start()
    port = int(url.rsplit(":", 1)[1])
    try:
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

        counts = {"distance": 0, "upload": 0, "delete": 0, "matrix": 0, "list": 0}
        rss = []

        def sample_rss():
            while time.perf_counter() < stop:
                for line in open(f"/proc/{proc.pid}/status"):
                    if line.startswith("VmRSS"):
                        rss.append((time.perf_counter(), int(line.split()[1]) / 1024))
                time.sleep(2.0)

        def other(c, rng, mine):
            """One request of the mixed load; False when its answer is wrong."""
            roll = rng.random()
            if roll < 0.4:
                import trimesh

                s = trimesh.creation.icosphere(subdivisions=2)
                x = s.vertices + 0.05 * np.sin(rng.uniform(1, 9) * s.vertices[:, [1, 2, 0]])
                r = c.post("/shapes", json={"vertices": x.tolist(), "faces": s.faces.tolist()})
                kind = "upload"
                ok = r.status_code in (200, 201) and r.json()["n_elements"] == len(s.faces)
                if ok:
                    mine.append(r.json()["id"])
            elif roll < 0.6 and mine:
                r = c.delete(f"/shapes/{mine.pop()}")
                kind, ok = "delete", r.status_code in (204, 404)
            elif roll < 0.8:
                picked = rng.sample(range(len(ids)), 3)
                ls, metric = rng.choice(lengthscales), rng.choice(("currents", "varifold"))
                job = c.post(
                    "/matrices",
                    json={"shapes": [ids[k] for k in picked], "metric": {"metric": metric, "lengthscale": ls}},
                )
                kind, ok = "matrix", job.status_code == 202
                while ok:
                    status = c.get(f"/jobs/{job.json()['job_id']}").json()["status"]
                    if status in ("succeeded", "failed", "cancelled"):
                        break
                    time.sleep(0.02)
                if ok:
                    r = c.get(f"/jobs/{job.json()['job_id']}/result")
                    d2 = r.json()["squared_distances"]
                    for a in range(3):
                        for b in range(3):
                            if a != b:
                                key = {
                                    "source": ids[picked[a]],
                                    "target": ids[picked[b]],
                                    "gradient": "source",
                                    "metric": {"metric": metric, "lengthscale": ls},
                                }
                                ok = ok and d2[a][b] == expected[json.dumps(key, sort_keys=True)][0]
            else:
                r = c.get("/shapes", params={"limit": 50})
                kind, ok = "list", r.status_code == 200
            return kind, r.status_code, ok

        def client(seed):
            rng = random.Random(seed)
            mine = []
            with httpx.Client(base_url=url, timeout=120) as c:
                while time.perf_counter() < stop:
                    if args.mixed and rng.random() < 0.4:
                        t = time.perf_counter()
                        kind, status, ok = other(c, rng, mine)
                        with lock:
                            counts[kind] += 1
                            latencies.append(time.perf_counter() - t)
                            if status >= 500:
                                errors.append(status)
                            elif not ok:
                                wrong.append(kind)
                        continue
                    body = rng.choice(requests)
                    t = time.perf_counter()
                    r = c.post("/distances", json=body)
                    dt_ = time.perf_counter() - t
                    with lock:
                        if r.status_code != 200:
                            errors.append(r.status_code)
                            continue
                        latencies.append(dt_)
                        counts["distance"] += 1
                        got = r.json()
                        if (got["squared_distance"], got["source_gradient"]) != expected[
                            json.dumps(body, sort_keys=True)
                        ]:
                            wrong.append(body)

        health_ms = []

        def time_health():
            with httpx.Client(base_url=url, timeout=30) as c:
                while time.perf_counter() < stop:
                    t = time.perf_counter()
                    ok = c.get("/health").status_code == 200
                    with lock:
                        health_ms.append((time.perf_counter() - t) * 1000 if ok else float("inf"))
                    time.sleep(0.25)

        registration = None
        if args.registration:
            points = np.random.default_rng(0).uniform(-1.2, 1.2, size=(args.registration, 3)).tolist()
            body = {
                "source": ids[0],
                "target": ids[1],
                "metric": {"lengthscale": lengthscales[0]},
                "tolerance": 0,
                "deformation": {"lengthscale": 0.5, "control_points": points},
                "max_iterations": 1000,
            }
            r = httpx.post(url + "/registrations", json=body, timeout=120)
            assert r.status_code == 202, r.text
            registration = r.json()["job_id"]
        threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
        threads += [threading.Thread(target=sample_rss), threading.Thread(target=time_health)]
        load = contextlib.nullcontext()
        if args.slow:
            sys.path.insert(0, str(ROOT / "tests"))
            from test_slow_clients import SlowLoad  # the load the tests put on the server

            load = SlowLoad(port, n=args.slow, limit_s=args.seconds + 60)
        t0 = time.perf_counter()
        with load:
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        wall = time.perf_counter() - t0
        health = httpx.get(url + "/health").json()
        reg_status = None
        if registration is not None:
            reg_status = httpx.get(f"{url}/jobs/{registration}").json()
            httpx.delete(f"{url}/jobs/{registration}")
    finally:
        serve.stop(proc)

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
        "mixed": args.mixed,
        "by_kind": counts,
        "rss_mb": [round(m, 1) for _, m in rss],
        "device": health["device"],
        "slow_connections": args.slow,
        "slow_connects": getattr(load, "connects", 0),
        "registration_points": args.registration,
        "registration": None
        if reg_status is None
        else {"status": reg_status["status"], "iterations": reg_status["progress"]["done_pairs"]},
        "health_ms": {
            "n": len(health_ms),
            "p50": float(np.percentile(health_ms, 50)),
            "p99": float(np.percentile(health_ms, 99)),
            "max": float(max(health_ms)),
        },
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
    print(f"wrong answers: {len(wrong)}; by kind: {counts}")
    h = row["health_ms"]
    print(f"/health: {h['n']} looks, p50 {h['p50']:.1f} ms, p99 {h['p99']:.1f} ms, slowest {h['max']:.1f} ms")
    if args.slow:
        print(f"slow connections: {args.slow} kept up, {row['slow_connects']} connects in all")
    if row["registration"]:
        print(f"registration of {args.registration} control points: {row['registration']}")
    if rss:
        warm = [m for t, m in rss if t >= rss[0][0] + 0.2 * args.seconds]
        print(
            f"server RSS: {rss[0][1]:.0f} MiB at the start, {min(warm or [0]):.0f}-{max(warm or [0]):.0f} MiB "
            f"after the first fifth, {rss[-1][1]:.0f} MiB at the end"
        )
    results_file.write("clients", row, args.json)
    return 1 if wrong or errors else 0


if __name__ == "__main__":
    sys.exit(main())
