"""The server's peak memory and /health under hostile requests: one fresh `currents serve` a
case (its peak resident memory is the process's VmHWM), the request's status and time, and
the slowest /health answer while it ran. Run it on two checkouts to compare them.

    python bench/hostile.py                      # every case
    python bench/hostile.py --cases obj glb      # some of them

Cases: registration (4,000 given control points), grid (a spacing of 1e-5 on a shape of size
2), matrix (a 6,000 x 6,000 matrix of two shapes' ids, and its JSON result), json (a 60 MB
upload of 1.3M vertices over an element limit of 400,000), obj (60 MB: 7.5M faces on three
vertices), glb (a triangle placed a million times).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import results_file
import serve

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from factories import ellipse, glb_placing  # noqa: E402 (the tests' shapes and files)


def case_requests(name: str, url: str):
    """(setup(), request()) of a case: setup uploads what it needs."""
    state = {}

    def two():
        x, e = ellipse(40, b=0.5)
        for k, scale in enumerate((1.0, 1.1)):
            r = httpx.post(url + "/shapes", json={"vertices": (scale * x).tolist(), "edges": e.tolist()}, timeout=60)
            state[k] = r.json()["id"]

    def registration(deformation: dict):
        """Accepted, it runs for its first iteration (or 60 s): its memory is the job's."""
        r = httpx.post(
            url + "/registrations",
            timeout=600,
            json={
                "source": state[0],
                "target": state[1],
                "metric": {"lengthscale": 0.3},
                "max_iterations": 2,
                "deformation": deformation,
            },
        )
        if r.status_code == 202:
            job, deadline = r.json()["job_id"], time.monotonic() + 60
            while time.monotonic() < deadline:
                status = httpx.get(f"{url}/jobs/{job}", timeout=60).json()
                if status["status"] not in ("queued", "running") or (status["registration"] or {}).get("iteration"):
                    break
                time.sleep(0.5)
            httpx.delete(f"{url}/jobs/{job}", timeout=60)
        return r

    if name == "registration":
        points = np.random.default_rng(0).uniform(-1, 1, size=(4000, 2)).tolist()
        return two, lambda: registration({"lengthscale": 0.5, "control_points": points})
    if name == "grid":
        return two, lambda: registration({"lengthscale": 1.0, "spacing": 1e-5})
    if name == "matrix":

        def matrix():
            r = httpx.post(
                url + "/matrices",
                timeout=600,
                json={"shapes": [state[0], state[1]] * 3000, "metric": {"lengthscale": 0.3}},
            )
            if r.status_code != 202:
                return r
            job = r.json()["job_id"]
            while httpx.get(f"{url}/jobs/{job}", timeout=60).json()["status"] in ("queued", "running"):
                time.sleep(0.5)
            return httpx.get(f"{url}/jobs/{job}/result", timeout=600)

        return two, matrix
    if name == "json":
        v = np.random.default_rng(0).uniform(-1, 1, size=(1_300_000, 3)).round(9)
        body = json.dumps({"vertices": v.tolist(), "faces": [[0, 1, 2]]}).encode()
        return (lambda: None), lambda: httpx.post(
            url + "/shapes", content=body, timeout=600, headers={"content-type": "application/json"}
        )
    if name == "obj":
        obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 7_500_000
        return (lambda: None), lambda: httpx.post(url + "/shapes", files={"file": ("a.obj", obj)}, timeout=600)
    if name == "glb":
        data = glb_placing(1_000_000)
        return (lambda: None), lambda: httpx.post(url + "/shapes", files={"file": ("a.glb", data)}, timeout=600)
    raise SystemExit(f"unknown case {name}")


CASES = ("registration", "grid", "matrix", "json", "obj", "glb")
ENV = {"json": {"CURRENTS_MAX_ELEMENTS": "400000"}}


def run_case(name: str) -> dict:
    proc, url = serve.start(ENV.get(name, {}), log_level="critical")
    try:
        setup, request = case_requests(name, url)
        setup()
        base = peak_mb(proc.pid)
        out, slowest = [], [0.0]

        def work():
            t0 = time.perf_counter()
            try:
                r = request()
                out.append((r.status_code, len(r.content), time.perf_counter() - t0))
            except httpx.HTTPError as exc:
                out.append((type(exc).__name__, 0, time.perf_counter() - t0))

        thread = threading.Thread(target=work)
        thread.start()
        with httpx.Client(base_url=url, timeout=120) as c:
            while thread.is_alive():
                t0 = time.perf_counter()
                try:
                    c.get("/health")
                except httpx.HTTPError:
                    pass
                slowest[0] = max(slowest[0], time.perf_counter() - t0)
                time.sleep(0.1)
        thread.join()
        status, size, seconds = out[0]
        return {
            "case": name,
            "status": status,
            "answer_bytes": size,
            "seconds": round(seconds, 2),
            "peak_rss_mb": round(peak_mb(proc.pid)),
            "rss_before_mb": round(base),
            "slowest_health_s": round(slowest[0], 2),
        }
    finally:
        serve.stop(proc)


def peak_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    print(f"{'case':<13} {'status':>7} {'seconds':>8} {'peak MiB':>9} {'before':>7} {'/health max s':>14}")
    for name in args.cases:
        row = run_case(name)
        rows.append(row)
        print(
            f"{name:<13} {row['status']!s:>7} {row['seconds']:>8.2f} {row['peak_rss_mb']:>9} "
            f"{row['rss_before_mb']:>7} {row['slowest_health_s']:>14.2f}",
            flush=True,
        )
    results_file.write(
        "hostile",
        {"bench": "hostile", "when": dt.datetime.now().isoformat(timespec="seconds"), "rows": rows},
        args.json,
    )


if __name__ == "__main__":
    main()
