"""/health: liveness and the OpenCL device the service computes on."""

from __future__ import annotations

import functools
import platform
from importlib import metadata

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from .deps import Context
from .models import Health

router = APIRouter(tags=["service"])


@functools.cache  # a lookup reads the installed packages' metadata
def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


@router.get(
    "/health",
    operation_id="health",
    response_model=Health,
    responses={503: {"model": Health, "description": "the job runner is dead"}},
)
async def health(ctx: Context):
    """Liveness: answers on the event loop, whatever the device is doing (no device call)."""
    info = ctx.device.info
    alive = ctx.jobs.alive()
    body = {
        "status": "ok" if alive else "unhealthy",
        "jobs": {"runner": "running" if alive else "dead", "queued": ctx.jobs.queued()},
        "queue": {"waiting": ctx.queue.waiting, "limit": ctx.queue.limit, "dropped": ctx.counters["dropped"]},
        "kernels": {"warm_up": "off" if ctx.warmup is None else ctx.warmup.state},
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
    return body if alive else JSONResponse(body, status_code=503)
