"""A fixed set of requests whose answers were recorded before a refactor (``record``) and are
compared, bit for bit, after it (tests/test_fixed_answers.py): distances with gradients
under every metric family and precision, a matrix, a registration, and the same through the
HTTP app and its store. Run from the repository root:

    python tests/answers/fixed_requests.py tests/answers/recorded.json    # record (before a move)
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "data"
HIPPO = [DATA / "hippocampi" / f"sub-0{k}.vtk" for k in (1, 3)]
SKULL = [DATA / "skulls" / f"skull_{n}.vtk" for n in ("alpha", "beta")]
STARMEN = sorted((DATA / "starmen").glob("*.vtk")) + [DATA / "skulls" / "skull_gamma.vtk"]
METRICS = [
    {"metric": "currents", "lengthscale": 5.0},
    {"metric": "currents", "lengthscale": [5.0, 2.0], "precision": "double"},
    {"metric": "varifold", "lengthscale": 5.0},
    {"metric": "varifold", "orientation": "unoriented", "lengthscale": 5.0, "precision": "single"},
    {"metric": "normal_cycles", "lengthscale": 5.0},
    {"metric": "currents", "kernel": "cauchy", "lengthscale": 5.0},
]


def _digest(a) -> str | None:
    return None if a is None else hashlib.sha256(np.ascontiguousarray(a, np.float64).tobytes()).hexdigest()


def _hex(x: float) -> str:
    return float(x).hex()


def answers() -> dict:
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.compute import engine
    from service.compute.device import default_device
    from service.compute.matrix import compute_matrix
    from service.compute.registration import register
    from service.formats.readers import read_shape
    from service.settings import Settings

    dev = default_device()
    out: dict = {"distances": {}, "matrix": {}, "registration": {}, "http": {}}
    for files, scale in ((HIPPO, 1.0), (SKULL, 6.0)):
        s, t = (read_shape(f) for f in files)
        for m in METRICS:
            m = dict(m, lengthscale=np.multiply(m["lengthscale"], scale).tolist())
            r = engine.squared_distance(s, t, m, gradient="both", device=dev)
            key = f"{files[0].stem}-{files[1].stem} {json.dumps(m, sort_keys=True)}"
            out["distances"][key] = [
                _hex(r.squared_distance),
                _hex(r.error_bound),
                _digest(r.source_gradient),
                _digest(r.target_gradient),
            ]
    shapes = [read_shape(f) for f in STARMEN]
    d2, bounds = compute_matrix(shapes, None, {"lengthscale": 20.0}, dev, with_bounds=True)
    out["matrix"] = {"squared_distances": _digest(d2), "error_bounds": _digest(bounds), "d01": _hex(d2[0, 1])}
    s, t = (read_shape(f) for f in SKULL)
    reg = register(s, t, {"lengthscale": 30.0}, {"lengthscale": 40.0}, 0.5, 4, 1e-4, dev)
    out["registration"] = {
        "J": _hex(reg.J),
        "iterations": reg.iterations,
        "momenta": _digest(reg.momenta),
        "deformed": _digest(reg.deformed_vertices),
    }
    with (
        tempfile.TemporaryDirectory() as d,
        TestClient(create_app(Settings(data_dir=d, allowed_hosts="testserver"))) as c,
    ):
        ids = [c.post("/shapes", files={"file": (f.name, f.read_bytes())}).json()["id"] for f in HIPPO]
        for m in METRICS[:3]:
            r = c.post("/distances", json={"source": ids[0], "target": ids[1], "metric": m, "gradient": "both"})
            body = r.json()
            out["http"][json.dumps(m, sort_keys=True)] = [
                _hex(body["squared_distance"]),
                _digest(body["source_gradient"]),
                _digest(body["target_gradient"]),
            ]
    return out


if __name__ == "__main__":
    Path(sys.argv[1]).write_text(json.dumps(answers(), indent=1, sort_keys=True) + "\n")
