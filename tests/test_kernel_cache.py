"""Built kernels kept beside the store and built before they are asked for: a restarted
server finds in ``<data_dir>/kernel-cache`` what it built, and a server whose store holds
shapes builds their default metric's kernels at start-up without being asked."""

import os
import time

import httpx
import numpy as np
import pytest

from service.settings import Settings

from factories import deform, ellipse, icosphere
from helpers import Server, free_port

pytestmark = pytest.mark.slow  # starts servers


def _programs(cache):
    """The programs PoCL keeps in ``cache`` (one folder with a program.bc each)."""
    return {p.parent for p in cache.rglob("program.bc")}


def _upload(url, x, e):
    body = {"vertices": x.tolist(), ("faces" if e.shape[1] == 3 else "edges"): e.tolist()}
    r = httpx.post(url + "/shapes", json=body, timeout=30)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def test_the_kernel_cache_setting(tmp_path, monkeypatch):
    monkeypatch.delenv("POCL_CACHE_DIR", raising=False)
    s = Settings(data_dir=tmp_path)
    assert s.kernel_cache_dir(beside_store=True) == tmp_path / "kernel-cache"
    assert s.kernel_cache_dir() is None  # the CLI and the Python API keep PoCL's default
    monkeypatch.setenv("POCL_CACHE_DIR", str(tmp_path / "pocl"))
    assert s.kernel_cache_dir(beside_store=True) == tmp_path / "pocl"
    assert Settings(data_dir=tmp_path, kernel_cache=str(tmp_path / "k")).kernel_cache_dir() == tmp_path / "k"
    assert Settings(data_dir=tmp_path, kernel_cache="off").kernel_cache_dir(beside_store=True) is None
    # a data directory where nothing can be made: PoCL's own cache, and the store says why
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("POCL_CACHE_DIR", "/kept")
    Settings(data_dir=tmp_path, kernel_cache=str(tmp_path / "a-file" / "cache")).apply_pocl_environment(True)
    assert os.environ["POCL_CACHE_DIR"] == "/kept"


def test_a_restarted_server_builds_nothing_it_built_before(tmp_path):
    data = tmp_path / "store"
    cache = data / "kernel-cache"
    x, e = ellipse(40)
    body = {"metric": {"metric": "varifold", "lengthscale": 0.3}, "gradient": "both"}
    env = {"POCL_CACHE_DIR": "", "CURRENTS_WARM_KERNELS": "false"}
    with Server(data, free_port(), **env) as s:
        a, b = _upload(s.url, x, e), _upload(s.url, deform(x, 0.2, seed=1), e)
        first = httpx.post(s.url + "/distances", json={"source": a, "target": b, **body}, timeout=60).json()
    built = _programs(cache)
    assert built, "the server kept no program in its data directory"
    with Server(data, free_port(), **env) as s:
        again = httpx.post(s.url + "/distances", json={"source": a, "target": b, **body}, timeout=60).json()
    assert again["squared_distance"] == first["squared_distance"]
    assert _programs(cache) == built  # loaded from the cache, not built again


def test_a_server_builds_its_shapes_default_kernels_at_start_up(tmp_path):
    data = tmp_path / "store"
    cache = data / "kernel-cache"
    x, e = ellipse(30)
    ball, faces = icosphere(1)
    with Server(data, free_port(), POCL_CACHE_DIR="", CURRENTS_WARM_KERNELS="false") as s:
        _upload(s.url, x, e)  # a 2D curve and a 3D surface in the store; nothing computed
        _upload(s.url, ball, faces)
    assert not _programs(cache)
    with Server(data, free_port(), POCL_CACHE_DIR="") as s:
        health = httpx.get(s.url + "/health", timeout=5)
        assert health.status_code == 200  # not held by the builds
        assert health.json()["kernels"]["warm_up"] in ("building", "done")
        deadline = time.monotonic() + 300
        while httpx.get(s.url + "/health", timeout=5).json()["kernels"]["warm_up"] == "building":
            assert time.monotonic() < deadline, "the start-up's builds did not end"
            time.sleep(0.5)
        assert httpx.get(s.url + "/health", timeout=5).json()["kernels"]["warm_up"] == "done"
        warmed = _programs(cache)
        # each kind: single and double, with and without the gradient; each dimension: the
        # shooting's program and x_backward's for 1, 2, 4, 8 and 16 vectors a work-item
        assert len(warmed) >= 8 + 2 * 6
        for v, cells in ((x, e), (ball, faces)):
            a, b = _upload(s.url, v, cells), _upload(s.url, np.asarray(deform(v, 0.2, seed=2)), cells)
            r = httpx.post(s.url + "/distances", json={"source": a, "target": b, "metric": {"lengthscale": 0.4}})
            assert r.status_code == 200 and np.isfinite(r.json()["squared_distance"])
            body = {"source": a, "target": b, "metric": {"lengthscale": 0.4}, "deformation": {"lengthscale": 0.6}}
            job = httpx.post(s.url + "/registrations", json={**body, "max_iterations": 3}, timeout=30)
            assert job.status_code == 202, job.text
            done = httpx.get(s.url + f"/jobs/{job.json()['job_id']}", params={"wait": 60}, timeout=90).json()
            assert done["status"] == "succeeded", done
    assert _programs(cache) == warmed  # the default requests' and registrations' programs were among them


def test_health_says_the_warm_up_is_off_when_it_is(tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(Settings(data_dir=tmp_path, warm_kernels=False))) as c:
        assert c.get("/health").json()["kernels"] == {"warm_up": "off"}
