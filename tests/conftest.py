import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def device():
    """The real OpenCL device the engine uses (PoCL's CPU device by default)."""
    from service.opencl import default_device

    return default_device()


@pytest.fixture(scope="session")
def shared_data():
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real shapes not available: {SHARED_DATA} is absent (see DEVELOPERS.md)")
    return SHARED_DATA
