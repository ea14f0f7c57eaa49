"""Shared fixtures: the real OpenCL device, and the shape collections the tests run on.

Every test that takes ``collection`` runs on the shapes shipped in ``tests/data`` (made by
``tests/data/make.py``) and, when ``CURRENTS_TEST_DATA`` names a folder of real shapes
(starmen/, hippocampi/, deformetrica/, trimesh/ as laid out there), on those too. Tests
marked ``real_data`` need that folder; without it they are deselected, not skipped, so a
clone alone runs the whole suite with zero skips.
"""

import dataclasses
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

# Starlette's TestClient sends "Host: testserver", a name the service does not answer to by
# default; the suite's apps allow it (tests/test_hosts.py checks the default without it)
os.environ.setdefault("CURRENTS_ALLOWED_HOSTS", "127.0.0.1,localhost,[::1],testserver")
# the servers the suite starts share PoCL's usual kernel cache instead of one in each new data
# directory (tests/test_kernel_cache.py starts servers without it)
os.environ.setdefault("POCL_CACHE_DIR", str(Path.home() / ".cache" / "pocl" / "kcache"))

SHIPPED = Path(__file__).resolve().parent / "data"


def real_data_dir() -> Path | None:
    value = os.environ.get("CURRENTS_TEST_DATA")
    if not value:
        return None
    path = Path(value).expanduser().resolve()
    return path if path.is_dir() else None


@dataclasses.dataclass(frozen=True)
class Collection:
    """Files of one source ("shipped" or "real"), by what the tests do with them."""

    source: str
    skulls: list  # whole 2D outlines (curves), the first one the reference
    skull_pieces: list  # pairs of corresponding open pieces of two outlines
    hippocampi: list  # closed 3D surfaces of one study
    starmen: list  # closed 2D curves of one family
    meshes: list  # surfaces in PLY, OBJ, STL, OFF (and GLB)
    identical: tuple  # two files with the same bytes (a template equal to a subject)


def shipped() -> Collection:
    d = SHIPPED
    return Collection(
        "shipped",
        skulls=[d / "skulls" / f"skull_{n}.vtk" for n in ("alpha", "beta", "gamma")],
        skull_pieces=[
            (d / "skulls" / f"skull_alpha_piece_{k}.vtk", d / "skulls" / f"skull_beta_piece_{k}.vtk") for k in (1, 4)
        ],
        hippocampi=sorted((d / "hippocampi").glob("sub-*.vtk")),
        starmen=sorted((d / "starmen").glob("*.vtk")),
        meshes=sorted((d / "meshes").iterdir()),
        identical=(d / "hippocampi" / "sub-02.vtk", d / "hippocampi" / "template.vtk"),
    )


def real(d: Path) -> Collection:
    f = d / "deformetrica"
    return Collection(
        "real",
        skulls=[f / f"Registration1__skull_{n}.vtk" for n in ("sapiens", "australopithecus", "neandertalis")],
        skull_pieces=[
            (f / f"Registration2__skull_sapiens_curve_{k}.vtk", f / f"Registration2__skull_neandertalis_curve_{k}.vtk")
            for k in (1, 4)
        ],
        hippocampi=sorted((d / "hippocampi").glob("sub-*.vtk")),
        starmen=sorted((d / "starmen").glob("*.vtk")),
        meshes=sorted((d / "trimesh").iterdir()),
        identical=(f / "Registration1__lattice.vtk", f / "Registration2__lattice.vtk"),
    )


def collections() -> list[Collection]:
    d = real_data_dir()
    return [shipped()] + ([real(d)] if d is not None else [])


def pytest_configure(config):
    config.addinivalue_line("markers", "real_data: needs the real shapes of CURRENTS_TEST_DATA")
    config.addinivalue_line("markers", "slow: starts processes or runs long (make test-fast leaves them out)")
    config.addinivalue_line("markers", "torch: needs PyTorch (make test-torch installs it and runs them)")


def pytest_generate_tests(metafunc):
    if "collection" in metafunc.fixturenames:
        metafunc.parametrize("collection", collections(), ids=lambda c: c.source)


def _has_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def pytest_ignore_collect(collection_path, config):
    # without PyTorch the bridge's tests are not collected (make test-torch runs them)
    if collection_path.name == "test_torch.py" and not _has_torch():
        return True
    return None


def pytest_collection_modifyitems(config, items):
    if real_data_dir() is not None:
        return
    deselected = [item for item in items if item.get_closest_marker("real_data")]
    if deselected:
        config.hook.pytest_deselected(items=deselected)
        items[:] = [item for item in items if not item.get_closest_marker("real_data")]


def _is_real(item) -> bool:
    if item.get_closest_marker("real_data"):
        return True
    spec = getattr(item, "callspec", None)
    return spec is not None and getattr(spec.params.get("collection"), "source", None) == "real"


_REAL_RESULTS: dict[str, str] = {}


def pytest_runtest_logreport(report):
    if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
        if report.nodeid in _REAL_IDS:
            _REAL_RESULTS[report.nodeid] = report.outcome


_REAL_IDS: set[str] = set()


def pytest_collection_finish(session):
    _REAL_IDS.update(item.nodeid for item in session.items if _is_real(item))


def pytest_terminal_summary(terminalreporter):
    d = real_data_dir()
    if d is None:
        terminalreporter.write_line("real-data tests: none (CURRENTS_TEST_DATA is not set to a folder)")
        return
    passed = sum(1 for v in _REAL_RESULTS.values() if v == "passed")
    terminalreporter.write_line(f"real-data tests: {len(_REAL_RESULTS)} ran on {d}, {passed} passed")


@pytest.fixture(scope="session")
def device():
    """The real OpenCL device the engine uses (PoCL's CPU device by default)."""
    from service.compute.device import default_device

    return default_device()


@pytest.fixture(scope="session")
def real_dir():
    """The folder of real shapes (tests using it are marked ``real_data``)."""
    d = real_data_dir()
    assert d is not None, "marked real_data: deselected when CURRENTS_TEST_DATA is not set"
    return d


@pytest.fixture()
def client(tmp_path):
    """The real app over a fresh store in tmp_path (files with other settings define their own)."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    with TestClient(create_app(Settings(data_dir=tmp_path))) as c:
        yield c
