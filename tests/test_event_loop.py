"""Work that once stalled the event loop, with a real ``currents serve``: a large JSON upload
(parsed a part at a time, off the loop), an OBJ and a GLB over the element limit (counted
before anything is built), large geometry downloads (streamed). ``/health`` answers
meanwhile, and the server's peak memory stays far below what building them took."""

import json
import threading
import time

import httpx
import numpy as np
import pytest

from factories import glb_placing, icosphere
from helpers import Server, free_port

pytestmark = pytest.mark.slow


def health_while(url: str, work) -> tuple[list, float]:
    """Run ``work()`` on a thread while polling /health: (its result, slowest /health s)."""
    out, slowest = [], 0.0
    thread = threading.Thread(target=lambda: out.append(work()))
    thread.start()
    with httpx.Client(timeout=30) as client:
        while thread.is_alive():
            t0 = time.monotonic()
            assert client.get(url + "/health").status_code == 200
            slowest = max(slowest, time.monotonic() - t0)
            time.sleep(0.02)
    thread.join()
    return out, slowest


def peak_rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def test_large_uploads_and_downloads_leave_the_event_loop_free(tmp_path):
    port = free_port()
    with Server(tmp_path, port, CURRENTS_MAX_ELEMENTS="400000") as server:
        url = server.url
        # 60 MB of JSON: 1.3 million vertices, over the limit only once parsed
        v = np.random.default_rng(0).uniform(-1, 1, size=(1_300_000, 3)).round(9)
        body = json.dumps({"vertices": v.tolist(), "faces": [[0, 1, 2]]}).encode()
        assert len(body) > 40 * 2**20
        (r,), slowest = health_while(
            url,
            lambda: httpx.post(
                url + "/shapes", content=body, timeout=120, headers={"content-type": "application/json"}
            ),
        )
        assert r.status_code == 413 and "1300000 vertices" in r.json()["detail"]
        assert slowest < 1.0, slowest
        # an OBJ of 500,000 faces on three vertices: counted before it is parsed
        obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 500_000
        (r,), slowest = health_while(
            url, lambda: httpx.post(url + "/shapes", files={"file": ("a.obj", obj)}, timeout=120)
        )
        assert r.status_code == 413 and "500000 face lines" in r.json()["detail"] and slowest < 1.0
        # GLBs placing one triangle 500,000 or 100,000 times, and 2^20 times from 21 nodes:
        # counted from their JSON before trimesh builds a scene
        for data, detail in (
            (glb_placing(500_000), "the GLB's scene description (its JSON chunk) is 24.6 MiB, more than 8"),
            (glb_placing(100_000), "the GLB scene has 100000 nodes, more than 65536"),
            (glb_placing(0, depth=20), "places 1048576 meshes with 1048576 faces in all"),
        ):
            (r,), slowest = health_while(
                url, lambda: httpx.post(url + "/shapes", files={"file": ("a.glb", data)}, timeout=120)
            )
            assert r.status_code == 413 and detail in r.json()["detail"], r.text
            assert slowest < 1.0
        # downloads of a 328k-face mesh, four at once, streamed
        x, f = icosphere(7)
        sid = httpx.post(url + "/shapes", json={"vertices": x.tolist(), "faces": f.tolist()}, timeout=120).json()["id"]

        def downloads():
            threads = [
                threading.Thread(target=lambda: httpx.get(f"{url}/shapes/{sid}/geometry", timeout=120))
                for _ in range(4)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            # the bytes only: parsing 20 MB of JSON here would hold this process's GIL and
            # delay the /health poller beside it, a stall of the test's, not the server's
            return httpx.get(f"{url}/shapes/{sid}/geometry", timeout=120).content

        (raw,), slowest = health_while(url, downloads)
        geo = json.loads(raw)
        assert np.array_equal(geo["faces"], f) and np.array_equal(geo["vertices"], x) and slowest < 1.0
        peak = peak_rss_mb(server.proc.pid)
    print(f"server peak RSS {peak:.0f} MiB")
    assert peak < 2500
