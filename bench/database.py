"""A shape database through HTTP, end to end on a real `currents serve`: N generated surfaces
(deformed icospheres) uploaded as binary PLY, their whole distance matrix as one job
(method auto, which takes the spectral path at this size), then nearest-neighbour queries
of a new surface among all of them (its transform included, then again with its spectrum
kept) and of a stored one; beside it, the exact matrix's time extrapolated from an exact
matrix job over a few of the same shapes (its pairs and self-terms counted, after one that
builds the exact kernels). Reports the
server's peak memory, the bytes a shape's coefficients take and the store's size.

    python bench/database.py                          # 1,000 surfaces of 20,480 faces at 5%
    python bench/database.py --surfaces 100 --subdivisions 4
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import results_file  # noqa: E402
import serve  # noqa: E402


def sphere(k: int, subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface k: an icosphere, stretched and smoothly deformed (as ``bench/spectral.py``'s)."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    x, f = np.asarray(s.vertices), np.asarray(s.faces)
    rng = np.random.default_rng(k)
    W = rng.standard_normal((3, 3))
    return x * (1 + 0.1 * rng.standard_normal(3)) + 0.08 * np.sin(x @ W + rng.uniform(0, 6.3, 3)), f


def ply(x: np.ndarray, f: np.ndarray) -> bytes:
    """Binary little-endian PLY: double vertices, triangles as uchar-counted int lists."""
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(x)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    faces = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"], faces["i"] = 3, f
    return head + np.ascontiguousarray(x, "<f8").tobytes() + faces.tobytes()


def peak_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_job(http: httpx.Client, body: dict) -> tuple[dict, float]:
    t = time.perf_counter()
    r = http.post("/matrices", json=body)
    r.raise_for_status()
    job_id = r.json()["job_id"]
    while True:
        job = http.get(f"/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.05)
    elapsed = time.perf_counter() - t
    if job["status"] != "succeeded":
        raise RuntimeError(f"job {job_id} {job['status']}: {job.get('error')}")
    return http.get(f"/jobs/{job_id}/result").json(), elapsed


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surfaces", type=int, default=1000)
    ap.add_argument("--subdivisions", type=int, default=5, help="of the icospheres (5: 20,480 faces)")
    ap.add_argument("--fraction", type=float, default=0.05, help="lengthscale / the set's diagonal")
    ap.add_argument("--exact-shapes", type=int, default=8, help="shapes of the exact matrix extrapolated from")
    ap.add_argument("--queries", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    shapes = [sphere(k, args.subdivisions) for k in range(args.surfaces + 1)]
    lo = np.min([x.min(axis=0) for x, _ in shapes], axis=0)
    hi = np.max([x.max(axis=0) for x, _ in shapes], axis=0)
    lengthscale = args.fraction * float(np.linalg.norm(hi - lo))
    metric = {"lengthscale": lengthscale}
    faces = len(shapes[0][1])
    print(f"{args.surfaces} surfaces of {faces} faces, lengthscale {lengthscale:.4g}", flush=True)
    row: dict = {"surfaces": args.surfaces, "faces": faces, "lengthscale": lengthscale, "fraction": args.fraction}
    data_dir = tempfile.mkdtemp(prefix="currents-database-")
    with serve.server(data_dir=data_dir) as (proc, url), httpx.Client(base_url=url, timeout=600) as http:
        t = time.perf_counter()
        ids = []
        for k, (x, f) in enumerate(shapes[:-1]):
            r = http.post("/shapes", files={"file": (f"s{k}.ply", ply(x, f))}, data={"name": f"s{k}"})
            r.raise_for_status()
            ids.append(r.json()["id"])
        row["upload_s"] = time.perf_counter() - t
        print(f"uploaded in {row['upload_s']:.1f} s", flush=True)

        result, row["matrix_s"] = run_job(http, {"shapes": ids, "metric": metric})
        d2 = np.array(result["squared_distances"])
        row["matrix_method"] = result["method"]
        row["matrix_finite"] = bool(np.all(np.isfinite(d2)))
        scale = np.array(result["squared_distances"])  # relative size of the stated errors
        bounds = np.array(result["error_bounds"]) + np.array(result.get("error_estimates") or 0.0)
        off = ~np.eye(len(ids), dtype=bool)
        row["max_relative_error_stated"] = float((bounds[off] / np.maximum(scale[off], 1e-300)).max())
        row["peak_rss_after_matrix_mb"] = peak_mb(proc.pid)
        print(f"matrix ({result['method']}) in {row['matrix_s']:.1f} s, peak {row['peak_rss_after_matrix_mb']:.0f} MiB")

        x, f = shapes[-1]
        t = time.perf_counter()
        r = http.post("/shapes", files={"file": ("new.ply", ply(x, f))}, data={"name": "new"})
        r.raise_for_status()
        new = r.json()["id"]
        row["new_upload_s"] = time.perf_counter() - t
        query = {"shape": new, "among": "all", "metric": metric, "k": 10}
        times = []
        for _ in range(args.queries):
            t = time.perf_counter()
            r = http.post("/queries", json=query)
            r.raise_for_status()
            times.append(time.perf_counter() - t)
        answer = r.json()
        row["query_new_first_s"], row["query_new_again_s"] = times[0], float(np.median(times[1:]))
        row["query_method"] = answer["method"]
        stored = dict(query, shape=ids[0])
        times = []
        for _ in range(args.queries):
            t = time.perf_counter()
            http.post("/queries", json=stored).raise_for_status()
            times.append(time.perf_counter() - t)
        row["query_stored_s"] = float(np.median(times))
        row["peak_rss_mb"] = peak_mb(proc.pid)
        print(
            f"query of a new surface: {row['query_new_first_s']:.3f} s first (its transform), "
            f"{row['query_new_again_s']:.3f} s again; of a stored one {row['query_stored_s']:.3f} s",
            flush=True,
        )

        exact = {**metric, "method": "exact"}
        run_job(http, {"shapes": ids[:2], "metric": exact})  # the exact kernels' build, not timed
        few = ids[2 : 2 + args.exact_shapes]
        _, exact_s = run_job(http, {"shapes": few, "metric": exact})
        m = len(few)
        per_sum = exact_s / (m * (m - 1) / 2 + m)  # a pair's cross sum costs what a self-term does
        n = len(ids)
        row["exact_small_s"], row["exact_small_shapes"] = exact_s, m
        row["exact_extrapolated_s"] = per_sum * (n * (n - 1) / 2 + n)
        row["speedup"] = row["exact_extrapolated_s"] / row["matrix_s"]
    print(
        f"exact matrix extrapolated from {m} shapes ({exact_s:.1f} s): {row['exact_extrapolated_s'] / 3600:.1f} h, "
        f"{row['speedup']:.0f}x the spectral matrix",
        flush=True,
    )
    with sqlite3.connect(Path(data_dir) / "currents.sqlite3") as db:
        sizes = [n for (n,) in db.execute("SELECT length(vector) FROM spectra")]
    row["spectrum_bytes_per_shape"] = float(np.mean(sizes))
    row["store_mb"] = sum(p.stat().st_size for p in Path(data_dir).rglob("*") if p.is_file()) / 2**20
    shutil.rmtree(data_dir, ignore_errors=True)
    print(
        f"peak memory of the server {row['peak_rss_mb']:.0f} MiB; a shape's coefficients "
        f"{row['spectrum_bytes_per_shape'] / 2**20:.2f} MiB; the store {row['store_mb']:.0f} MiB"
    )
    results_file.write("database", {"rows": [row]}, args.json, None)


if __name__ == "__main__":
    main()
