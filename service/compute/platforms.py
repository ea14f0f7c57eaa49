"""Which OpenCL device to compute on, what it is, and where the kernels' sources are."""

from __future__ import annotations

import dataclasses
import functools
import os
import re
from pathlib import Path
from typing import Any

from ..domain.errors import NoDeviceError


@functools.cache
def kernel_dir() -> Path:
    """Folder holding ``pairsum.cl``: ``service/kernels`` in a wheel, ``kernels/`` in a checkout
    (found once: resolving paths is a measurable share of a small pair's time, docs/performance.md)."""
    here = Path(__file__).resolve().parents[1]
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "pairsum.cl").is_file():
            return candidate
    raise FileNotFoundError(f"pairsum.cl not found in {here / 'kernels'} or {here.parent / 'kernels'}")


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    platform: str
    name: str
    version: str
    compute_units: int


def find_device(platform_hint: str | None, device_hint: str | None) -> tuple[Any, Any]:
    """(platform, device) to compute on: the hints' match, else PoCL's CPU device first;
    ``NoDeviceError`` saying where it looked when there is none with float64."""
    import pyopencl as cl

    looked_for = (
        "looked for the PoCL CPU device from the 'pocl-binary-distribution' package "
        "(pip install 'pyopencl[pocl]') and any platform registered with the OpenCL ICD "
        f"loader (OCL_ICD_VENDORS={os.environ.get('OCL_ICD_VENDORS', 'unset')})"
    )
    try:
        platforms = cl.get_platforms()
    except (cl.Error, RuntimeError) as exc:
        raise NoDeviceError(f"No OpenCL platform found: {looked_for}; the loader said: {exc}") from exc
    candidates = []
    for platform in platforms:
        if platform_hint and platform_hint.lower() not in platform.name.lower():
            continue
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        for device in devices:
            if device_hint and device_hint.lower() not in device.name.lower():
                continue
            if "cl_khr_fp64" not in device.extensions:
                continue  # float64 accumulation is part of every precision
            candidates.append((platform, device))
    if not candidates:
        hint = ""
        if platform_hint or device_hint:
            hint = f" matching platform={platform_hint!r} device={device_hint!r}"
        raise NoDeviceError(f"No OpenCL device with float64 support{hint} found: {looked_for}.")

    # default: PoCL's CPU device first (the newest PoCL when several are installed: a newer
    # LLVM targets the CPU better, e.g. Debian's 3.1 emits AVX-512 where PyPI's 3.0 stops at
    # AVX2, measured faster: docs/performance.md), then any CPU, then the rest
    def rank(pd: tuple[Any, Any]) -> tuple[bool, bool, tuple[int, int]]:
        platform, device = pd
        found = re.search(r"PoCL (\d+)\.(\d+)", platform.version)
        version = (int(found.group(1)), int(found.group(2))) if found else (0, 0)
        return (
            "portable computing language" not in platform.name.lower(),
            not (device.type & cl.device_type.CPU),
            (-version[0], -version[1]),
        )

    return sorted(candidates, key=rank)[0]
