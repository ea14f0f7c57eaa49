"""The first request of a metric, and the first registration: what a new user waits for.
Three servers, each timed from the client (the POST to the answer) on two shipped
hippocampi with the default metric, then a registration of one onto the other (10
iterations):

1. cold: a fresh data directory and kernel cache (nothing built), warm-up off;
2. restarted: the same data directory, so PoCL's cache beside the store holds what 1 built;
3. warmed: the store of 1 with a new, empty kernel cache, warm-up on: the first request
   sent once the start-up builds have ended (``/health``'s ``kernels.warm_up``; their time
   is printed too).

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
REGISTRATION = {"metric": METRIC, "deformation": {"lengthscale": 5.0}, "noise_std": 1.0, "max_iterations": 10}


def _programs(cache: Path) -> int:
    return len({p.parent for p in cache.rglob("program.bc")})


def _warmed(url: str, cache: Path, t0: float) -> float:
    """Seconds from t0 to the end of the start-up's builds: /health's kernels.warm_up, or
    on a server from before it said so, the kernel cache unchanged for two seconds."""
    last, stable_since = -1, time.perf_counter()
    while time.perf_counter() - t0 < 300:
        state = httpx.get(url + "/health", timeout=10).json().get("kernels", {}).get("warm_up")
        if state is not None and state != "building":
            return time.perf_counter() - t0
        if state is None:
            n = _programs(cache)
            if n != last:
                last, stable_since = n, time.perf_counter()
            elif time.perf_counter() - stable_since >= 2.0:
                return stable_since - t0
        time.sleep(0.1)
    raise SystemExit("the start-up's builds did not end in 300 s")


def _two_requests(url: str, ids: list[str]) -> tuple[float, float]:
    body = {"source": ids[0], "target": ids[1], "metric": METRIC, "gradient": "source"}
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        r = httpx.post(url + "/distances", json=body, timeout=120)
        times.append(time.perf_counter() - t0)
        assert r.status_code == 200, r.text
    return times[0], times[1]


def _two_registrations(url: str, ids: list[str]) -> tuple[float, float]:
    body = {"source": ids[0], "target": ids[1], **REGISTRATION, "tolerance": 0.0}
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        job = httpx.post(url + "/registrations", json=body, timeout=60).json()["job_id"]
        status = "queued"
        while status in ("queued", "running"):
            status = httpx.get(url + f"/jobs/{job}", params={"wait": 60}, timeout=90).json()["status"]
        times.append(time.perf_counter() - t0)
        r = httpx.get(url + f"/jobs/{job}/result", timeout=60)
        assert r.status_code == 200, r.text
    return times[0], times[1]


def _both(url: str, ids: list[str]) -> dict[str, float]:
    first, second = _two_requests(url, ids)
    reg_first, reg_second = _two_registrations(url, ids)
    return {
        "first_s": first,
        "second_s": second,
        "registration_first_s": reg_first,
        "registration_second_s": reg_second,
    }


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
        rows.append({"case": "cold (nothing built)", **_both(url, ids)})
    finally:
        stop(proc)
    # 2. restarted on the same data directory
    proc, url = start({"CURRENTS_WARM_KERNELS": "false", "POCL_CACHE_DIR": ""}, data_dir=str(data))
    try:
        rows.append({"case": "restarted (the kernel cache beside the store)", **_both(url, ids)})
    finally:
        stop(proc)
    # 3. a new kernel cache, warmed at start-up
    cache = Path(tempfile.mkdtemp(prefix="currents-first-cache-"))
    t0 = time.perf_counter()
    proc, url = start({"CURRENTS_KERNEL_CACHE": str(cache)}, data_dir=str(data))
    try:
        up = time.perf_counter() - t0
        warmed = _warmed(url, cache, t0)
        rows.append(
            {
                "case": "warmed at start-up (a new kernel cache)",
                **_both(url, ids),
                "health_s": up,
                "warm_up_s": warmed,
                "programs": _programs(cache),
            }
        )
    finally:
        stop(proc)
    print(f"{'case':48s} {'first':>9s} {'second':>9s} {'registration':>13s} {'again':>9s}")
    for r in rows:
        print(
            f"{r['case']:48s} {r['first_s'] * 1e3:7.0f}ms {r['second_s'] * 1e3:7.0f}ms "
            f"{r['registration_first_s'] * 1e3:11.0f}ms {r['registration_second_s'] * 1e3:7.0f}ms"
        )
    print(
        f"warm-up: /health after {rows[2]['health_s']:.2f} s, {rows[2]['programs']} programs built by "
        f"{rows[2]['warm_up_s']:.1f} s"
    )
    date = time.strftime("%Y%m%d")
    write(
        "first_request",
        {"rows": rows, "metric": METRIC, "registration": REGISTRATION},
        path=RESULTS / f"first-request-{date}.json",
    )


if __name__ == "__main__":
    main()
