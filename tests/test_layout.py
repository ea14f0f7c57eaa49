"""The package's rooms and layers: each module lives in the room of its concern, imports
only the rooms below its own, and no module imports one that imports it back; and a metric
is bound to its shapes once per request, never checked again below."""

import ast
from pathlib import Path

import numpy as np

from factories import deform, ellipse
from helpers import upload_arrays, wait

ROOT = Path(__file__).resolve().parents[1]

# the rooms, lowest first: a module may import its own room and those of a lower number
ROOMS = {
    "service.domain": 0,  # shapes, metrics, deformations, errors: numbers and rules
    "service.settings": 0,  # the CURRENTS_ environment, read once
    "service.interfaces.plots": 0,  # pictures of arrays: imports nothing of the service
    "service.formats": 1,  # files <-> shapes
    "service.compute": 1,  # OpenCL: the device, its one primitive, the engine, matrices
    "service.store": 2,  # SQLite: shapes, self-terms, jobs
    "service.jobs": 3,  # what outlives a request: job kinds, the runner, its backends
    "service.api": 4,  # HTTP: routes, models, problems, the protocol's limits
    "service.app": 5,  # the application put together
    "service.interfaces": 6,  # the CLI, the HTTP client, the Python API, the PyTorch bridge
    "service.__main__": 6,
    "service": 6,  # the package's Python API
}
# what a room must never import (geometry never knows FastAPI, the device never knows HTTP or SQL)
FORBIDDEN = {0: ("fastapi", "sqlite3", "pyopencl", "uvicorn"), 1: ("fastapi", "sqlite3", "uvicorn"), 2: ("fastapi",)}
FORBIDDEN[3] = ("fastapi",)


def _module_imports() -> tuple[dict[str, set[str]], dict[str, Path]]:
    """Every import (module level or inside functions) between the package's modules."""
    graph, files = {}, {}
    paths = sorted((ROOT / "service").rglob("*.py"))
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__") for p in paths}
    for path in paths:
        rel = path.relative_to(ROOT).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        package = name if rel.name == "__init__" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                if mod.startswith("service"):
                    named = {f"{mod}.{a.name}" for a in node.names}
                    # ``from package import module``: the module, not the package's __init__
                    deps.update(named & modules if named <= modules else {mod} | (named & modules))
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("service"))
        graph[name] = deps
        files[name] = path
    return {m: {d for d in deps if d in modules and d != m} for m, deps in graph.items()}, files


def _room(module: str) -> int:
    """The number of the most specific room holding ``module``."""
    best = max((r for r in ROOMS if module == r or module.startswith(r + ".")), key=len)
    return ROOMS[best]


def _third_party(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_every_module_lives_in_a_room_and_the_top_holds_only_the_entry_points():
    graph, _ = _module_imports()
    loose = sorted(
        m
        for m in graph
        if m.count(".") == 1 and m not in ROOMS and not any(m.startswith(r + ".") for r in ROOMS if r != "service")
    )
    assert loose == []
    top = sorted(p.name for p in (ROOT / "service").glob("*.py"))
    assert top == ["__init__.py", "__main__.py", "app.py", "settings.py"]


def test_no_import_cycle_among_the_modules():
    graph, _ = _module_imports()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in graph.get(m, ()):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack + [m, d]))
            if state.get(d) is None:
                visit(d, stack + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_rooms_import_downwards_only():
    graph, files = _module_imports()
    # the package itself is imported for its __version__ alone (app's /health)
    upward = [(m, d) for m, deps in graph.items() for d in deps if d != "service" and _room(d) > _room(m)]
    assert upward == []
    for m, path in files.items():
        banned = set(FORBIDDEN.get(_room(m), ())) & _third_party(path)
        assert not banned, (m, banned)


def _counting(monkeypatch, *names):
    """Count the calls of service.domain.metrics' checks ``names`` (they look each other up
    by name, so every path through them is counted)."""
    from service.domain import metrics

    calls = dict.fromkeys(names, 0)
    for name in names:
        real = getattr(metrics, name)

        def counted(*a, _real=real, _name=name, **k):
            calls[_name] += 1
            return _real(*a, **k)

        monkeypatch.setattr(metrics, name, counted)
    return calls


def test_a_distance_request_checks_its_metric_once(client, monkeypatch):
    """/distances binds the metric to its pair where it validates the request; the cost
    estimate, the cache keys, the engine and its plans take the binding as it is."""
    x, e = ellipse(30)
    a, b = upload_arrays(client, x, e)["id"], upload_arrays(client, deform(x, 0.2), e)["id"]
    body = {"source": a, "target": b, "metric": {"metric": "normal_cycles", "lengthscale": 0.4}, "gradient": "both"}
    calls = _counting(monkeypatch, "check_compatible", "applicable", "check_matrix_compatible")
    r = client.post("/distances", json=body)
    assert r.status_code == 200 and np.isfinite(r.json()["squared_distance"])
    assert calls == {"check_compatible": 1, "applicable": 1, "check_matrix_compatible": 0}


def test_a_registration_checks_its_metric_at_the_request_and_not_at_each_evaluation(client, monkeypatch):
    x, e = ellipse(24)
    a, b = upload_arrays(client, x, e)["id"], upload_arrays(client, deform(x, 0.2), e)["id"]
    calls = _counting(monkeypatch, "check_compatible", "applicable")
    body = {
        "source": a,
        "target": b,
        "metric": {"lengthscale": 0.4},
        "deformation": {"lengthscale": 0.5},
        "max_iterations": 5,
    }
    job = client.post("/registrations", json=body).json()["job_id"]
    done = wait(client, job)
    assert done["status"] == "succeeded"
    evaluations = client.get(f"/jobs/{job}/result").json()["evaluations"]
    assert evaluations >= 5
    # once at the request, once where the runner reads the job back from the store
    assert calls == {"check_compatible": 1, "applicable": 2}


def test_a_matrix_binds_its_metric_at_the_request(client, monkeypatch):
    x, e = ellipse(20)
    ids = [upload_arrays(client, deform(x, 0.1 * k, seed=k), e)["id"] for k in range(4)]
    calls = _counting(monkeypatch, "check_compatible", "check_matrix_compatible", "applicable")
    job = client.post("/matrices", json={"shapes": ids, "metric": {"lengthscale": 0.4}}).json()["job_id"]
    assert wait(client, job)["status"] == "succeeded"
    # the request's binding, then the record read back once by the runner: none per pair or tile
    assert calls["check_matrix_compatible"] == 1 and calls["check_compatible"] == 0
    assert calls["applicable"] == 2


def test_the_job_kinds_the_api_names_are_the_runners():
    from typing import get_args

    from service.jobs.kinds import KINDS, JobKind

    assert set(get_args(JobKind)) == set(KINDS)
