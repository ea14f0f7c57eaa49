"""The wheel carries the OpenCL sources (service/kernels/*.cl) that the host code loads."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # starts processes


ROOT = Path(__file__).resolve().parents[1]


def test_wheel_ships_the_kernels(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    wheel = next(tmp_path.glob("currents_service-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for source in sorted(p.name for p in (ROOT / "kernels").iterdir()):
        assert f"service/kernels/{source}" in names
    assert "service/compute/device.py" in names and "service/api/app.py" not in names
    # installed from the wheel, the host code finds them inside the package
    site = tmp_path / "site"
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(site), str(wheel)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    code = "from service.compute.device import kernel_dir; print(kernel_dir())"
    found = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
    )
    assert found.returncode == 0, found.stderr[-2000:]
    assert Path(found.stdout.strip()) == site / "service" / "kernels"
