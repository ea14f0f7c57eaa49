"""The routers' dependencies, one ``Annotated`` type per resource, declared once."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from ..domain.errors import InvalidRequest, NotFound
from ..domain.shapes import Shape
from .context import AppContext


def get_context(request: Request) -> AppContext:
    return request.app.state.ctx


Context = Annotated[AppContext, Depends(get_context)]


def stored_shape(shape_id: str, ctx: Context) -> Shape:
    """The stored shape named by the path's ``shape_id`` (404 when unknown)."""
    return ctx.shapes.get(shape_id)


def shape_record(shape_id: str, ctx: Context) -> dict:
    rec = ctx.store.get_record(shape_id)
    if rec is None:
        raise NotFound("shape", shape_id)
    return rec


def stored_job(job_id: str, ctx: Context) -> dict:
    """The job named by the path's ``job_id`` (404 when unknown)."""
    job = ctx.store.get_job(job_id)
    if job is None:
        raise NotFound("job", job_id)
    return job


def page_cursor(cursor: str | None, default):
    """A page cursor this service gave: a row number."""
    if not cursor:
        return default
    try:
        value = int(cursor)
    except ValueError:
        value = -1
    if not 0 <= value < 2**63:
        raise InvalidRequest(f"cursor {cursor[:40]!r} is not one this service gave", code="invalid-cursor")
    return value


StoredShape = Annotated[Shape, Depends(stored_shape)]
ShapeRecordDep = Annotated[dict, Depends(shape_record)]
StoredJob = Annotated[dict, Depends(stored_job)]
