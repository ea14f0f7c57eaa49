"""The routers' dependencies, one ``Annotated`` type per resource, declared once."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from ..domain.errors import InvalidRequest, NotFound
from ..domain.shapes import Shape
from .context import AppContext
from .security import Caller


async def get_context(request: Request) -> AppContext:
    return request.app.state.ctx


Context = Annotated[AppContext, Depends(get_context)]


async def get_caller(request: Request) -> Caller:
    """Who asks (api.security.Guard set it): whose resources it makes, and may see."""
    return request.scope.get("state", {}).get("caller") or Caller(owner="", sees=None)


CallerDep = Annotated[Caller, Depends(get_caller)]


def visible_shape(ctx: AppContext, caller: Caller, shape_id: str) -> Shape:
    """A stored shape the caller may use (404 otherwise: another owner's is unknown here)."""
    if caller.sees is not None and not ctx.store.owns(shape_id, caller.sees):
        raise NotFound("shape", shape_id)
    return ctx.shapes.get(shape_id)


def stored_shape(shape_id: str, ctx: Context, caller: CallerDep) -> Shape:
    """The stored shape named by the path's ``shape_id`` (404 when unknown)."""
    return visible_shape(ctx, caller, shape_id)


def shape_record(shape_id: str, ctx: Context, caller: CallerDep) -> dict:
    rec = ctx.store.get_record(shape_id, caller.sees)
    if rec is None:
        raise NotFound("shape", shape_id)
    return rec


def stored_job(job_id: str, ctx: Context, caller: CallerDep) -> dict:
    """The job named by the path's ``job_id`` (404 when unknown, or another owner's)."""
    job = ctx.store.get_job(job_id, caller.sees)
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
