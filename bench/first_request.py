"""The first request of a metric: what a new user waits for. Three servers, each timed from
the client (the POST to the answer) on two shipped hippocampi with the default metric:

1. cold: a fresh data directory and kernel cache (nothing built), warm-up off;
2. restarted: the same data directory, so PoCL's cache beside the store holds what 1 built;
3. warmed: the store of 1 with a new, empty kernel cache, warm-up on: the first request
   sent once the start-up builds have ended (their time is printed too).

Each row beside the second request of the same server (the kernels built, only the sums).

    python bench/first_request.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.results_file import RESULTS, write  # noqa: E402
from bench.serve import start, stop  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "hippocampi"
METRIC = {"lengthscale": 3.0}


def _programs(cache: Path) -> int:
    return len({p.parent for p in cache.rglob("program.bc")})


def _two_requests(url: str, ids: list[str]) -> tuple[float, float]:
    body = {"source": ids[0], "target": ids[1], "metric": METRIC, "gradient": "source"}
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        r = httpx.post(url + "/distances", json=body, timeout=120)
        times.append(time.perf_counter() - t0)
        assert r.status_code == 200, r.text
    return times[0], times[1]


def main() -> None:
    data = Path(tempfile.mkdtemp(prefix="currents-first-"))
    rows = []
    # 1. cold
    proc, url = start({"CURRENTS_WARM_KERNELS": "false", "POCL_CACHE_DIR": ""}, data_dir=str(data))
    try:
        ids = []
        for name in ("sub-01.vtk", "sub-02.vtk"):
            with open(DATA / name, "rb") as fh:
                ids.append(httpx.post(url + "/shapes", files={"file": (name, fh.read())}).json()["id"])
        first, second = _two_requests(url, ids)
        rows.append({"case": "cold (nothing built)", "first_s": first, "second_s": second})
    finally:
        stop(proc)
    # 2. restarted on the same data directory
    proc, url = start({"CURRENTS_WARM_KERNELS": "false", "POCL_CACHE_DIR": ""}, data_dir=str(data))
    try:
        first, second = _two_requests(url, ids)
        rows.append({"case": "restarted (the kernel cache beside the store)", "first_s": first, "second_s": second})
    finally:
        stop(proc)
    # 3. a new kernel cache, warmed at start-up
    cache = Path(tempfile.mkdtemp(prefix="currents-first-cache-"))
    t0 = time.perf_counter()
    proc, url = start({"CURRENTS_KERNEL_CACHE": str(cache)}, data_dir=str(data))
    try:
        up = time.perf_counter() - t0
        last, stable_since = -1, time.perf_counter()
        while time.perf_counter() - stable_since < 2.0 and time.perf_counter() - t0 < 120:
            n = _programs(cache)
            if n != last:
                last, stable_since = n, time.perf_counter()
            time.sleep(0.1)
        warmed = stable_since - t0
        first, second = _two_requests(url, ids)
        rows.append(
            {
                "case": "warmed at start-up (a new kernel cache)",
                "first_s": first,
                "second_s": second,
                "health_s": up,
                "warm_up_s": warmed,
                "programs": last,
            }
        )
    finally:
        stop(proc)
    print(f"{'case':48s} {'first':>9s} {'second':>9s}")
    for r in rows:
        print(f"{r['case']:48s} {r['first_s'] * 1e3:7.0f}ms {r['second_s'] * 1e3:7.0f}ms")
    print(
        f"warm-up: /health after {rows[2]['health_s']:.2f} s, {rows[2]['programs']} programs built by "
        f"{rows[2]['warm_up_s']:.1f} s"
    )
    date = time.strftime("%Y%m%d")
    write("first_request", {"rows": rows, "metric": METRIC}, path=RESULTS / f"first-request-{date}.json")


if __name__ == "__main__":
    main()
