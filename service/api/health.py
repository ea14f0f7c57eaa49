"""/health: liveness and the OpenCL device the service computes on."""

from __future__ import annotations

import platform
from importlib import metadata

from fastapi import APIRouter

from .deps import Context
from .models import Health

router = APIRouter(tags=["service"])


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


@router.get("/health", operation_id="health", response_model=Health)
def health(ctx: Context):
    info = ctx.device.info
    return {
        "status": "ok",
        "device": {
            "platform": info.platform,
            "name": info.name,
            "version": info.version,
            "compute_units": info.compute_units,
        },
        "versions": {
            "currents-service": _version("currents-service"),
            "python": platform.python_version(),
            "numpy": _version("numpy"),
            "pyopencl": _version("pyopencl"),
            "pocl-binary-distribution": _version("pocl-binary-distribution"),
        },
    }
