"""The FastAPI application: ``create_app(settings)``.

The lifespan creates the OpenCL context and queue (programs are built on first use, or
before by ``jobs.warmup``, and kept for the context's life; PoCL keeps them on disk too) and
opens the store; both are released at shutdown.
"""

from __future__ import annotations

import contextlib

from fastapi import FastAPI

from . import __version__
from .api import atlases, distances, docs, health, jobs, matrices, problems, queries, registrations, shapes, web
from .api.context import AppContext, ShapeCache
from .api.device_queue import DeviceQueue
from .api.limits import BodyLimit
from .api.security import PUBLIC, Guard, Keys
from .compute.device import Device
from .jobs.runner import JobRunner
from .jobs.spectra import StoredSpectra
from .jobs.warmup import Warmup
from .settings import Settings
from .store.database import Store


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; ``BadKeys`` at once (not at the first request) when the keys are unusable."""
    settings = settings or Settings()
    keys = Keys(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.apply_pocl_environment(beside_store=True)
        device = Device(settings.opencl_platform, settings.opencl_device)
        store = Store(settings.data_dir, exclusive=True, timeout=settings.store_timeout)
        cache = ShapeCache(store)
        spectra = StoredSpectra(store, int(settings.spectra_memory_mb * 2**20))
        jobs = JobRunner(
            store,
            device,
            cache.get,
            settings.tile_evaluations,
            settings.dask_scheduler,
            settings.job_workers,
            spectra=spectra,
        )
        app.state.ctx = AppContext(
            settings=settings,
            store=store,
            device=device,
            shapes=cache,
            jobs=jobs,
            spectra=spectra,
            queue=DeviceQueue(settings.max_queued),
        )
        jobs.resume_unfinished()
        warmup = app.state.ctx.warmup = Warmup(device, store.kinds()) if settings.warm_kernels else None
        try:
            yield
        finally:
            if warmup is not None:
                warmup.close()
            app.state.ctx.queue.close()
            jobs.shutdown()
            store.close()
            device.release()

    app = FastAPI(
        title="currents-service",
        version=__version__,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        description="Kernel shape distances (currents, normal cycles, varifolds) on OpenCL.",
    )
    problems.install(app)
    default_openapi = app.openapi

    def openapi():
        if app.openapi_schema is None:
            app.openapi_schema = problems.document_problems(default_openapi(), PUBLIC)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend the schema
    docs.install(app)
    web.install(app)
    app.add_middleware(BodyLimit, max_mb=settings.max_upload_mb, timeout=settings.body_timeout)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["*"], allow_headers=["*"])
    app.add_middleware(problems.CatchAll)  # outside BodyLimit, whose 413 is an exception inside it
    app.add_middleware(Guard, settings=settings, keys=keys)  # outermost: before the body is read
    for module in (shapes, distances, matrices, queries, registrations, atlases, jobs, health):
        app.include_router(module.router)
    return app
