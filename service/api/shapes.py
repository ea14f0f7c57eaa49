"""/shapes: upload (multipart file or JSON arrays), list, get, geometry, delete."""

from __future__ import annotations

import dataclasses
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from ..domain import geometry
from ..domain.errors import InvalidRequest, NotFound
from ..domain.shapes import check_name, suggested_lengthscales
from ..formats import jsontext, writers
from ..formats.json_arrays import read_json
from ..formats.readers import FORMATS, check_size, format_from_name, normalise_format, read_shape
from ..formats.writers import CurveCells, GeometryFormat
from .deps import CallerDep, Context, ShapeRecordDep, StoredShape, page_cursor
from .models import LengthscaleSuggestion, PointArrays, ShapeArrays, ShapeList, ShapeRecord
from .problems import InvalidBody, UnsupportedMediaType

router = APIRouter(tags=["shapes"])

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": f"a shape file: {', '.join(FORMATS)}",
                        },
                        "format": {
                            "type": "string",
                            "enum": list(FORMATS),
                            "description": "overrides the format given by the file name",
                        },
                        "name": {"type": "string"},
                    },
                }
            },
            "application/json": {
                "schema": {"oneOf": [ShapeArrays.model_json_schema(), PointArrays.model_json_schema()]}
            },
        },
    }
}


def _text_field(form, field: str) -> str | None:
    values = form.getlist(field)
    if len(values) > 1:
        raise InvalidRequest(f"multipart uploads take one '{field}' field; got {len(values)}")
    if values and not isinstance(values[0], str):
        raise InvalidRequest(f"the '{field}' field is text, not a file")
    return values[0] if values else None


def _json_body(body: bytes):
    try:
        with jsontext.collector_paused():  # off the event loop, a part at a time
            return jsontext.loads(body)
    except RecursionError:
        raise InvalidBody("the body is not valid JSON: nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidBody(f"the body is not valid JSON: {exc}") from None


async def _parse_upload(request: Request, max_elements: int):
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        body = await request.body()
        return lambda: check_size(read_json(_json_body(body), None, max_elements), max_elements)  # off the loop
    if ctype == "multipart/form-data":
        form = await request.form()
        uploads = form.getlist("file")
        if len(uploads) != 1 or isinstance(uploads[0], str):
            raise InvalidRequest(
                "multipart uploads need exactly one 'file' field holding the shape file"
                + (f"; got {len(uploads)}" if len(uploads) > 1 else "")
            )
        upload = uploads[0]
        fmt = _text_field(form, "format") or None
        name = check_name(_text_field(form, "name") or upload.filename or "upload")
        fmt = normalise_format(fmt) if fmt else format_from_name(upload.filename or "")
        data = await upload.read()
        return lambda: read_shape(data, fmt, name, max_elements)
    raise UnsupportedMediaType(
        f"send multipart/form-data with a 'file' field, or application/json; got {ctype or 'nothing'!r}"
    )


def _ingest(parse):
    """Read the shape and compute what the store keeps of it (off the event loop)."""
    shape = parse()
    return shape, geometry.all_representations(shape)


@router.post(
    "/shapes",
    operation_id="upload_shape",
    status_code=201,
    response_model=ShapeRecord,
    openapi_extra=UPLOAD_BODY,
    responses={200: {"model": ShapeRecord, "description": "already stored"}},
)
async def upload_shape(request: Request, response: Response, ctx: Context, caller: CallerDep):
    """Upload a shape; the id comes from its content, so a re-upload answers 200 with the same id."""
    ctx.check_quota()
    parse = await _parse_upload(request, ctx.settings.max_elements)
    shape, reps = await run_in_threadpool(_ingest, parse)
    rec, created = await run_in_threadpool(ctx.store.add_shape, shape, reps, caller.owner)
    response.status_code = 201 if created else 200
    response.headers["Location"] = f"/shapes/{rec['id']}"
    return rec


@router.get("/shapes", operation_id="list_shapes", response_model=ShapeList)
def list_shapes(
    ctx: Context, caller: CallerDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100, cursor: str | None = None
):
    """Stored shapes in upload order, a page at a time."""
    after = page_cursor(cursor, 0)
    records, nxt = ctx.store.list_records(limit=limit, cursor=after, owner=caller.sees)
    return {"shapes": records, "next_cursor": None if nxt is None else str(nxt)}


@router.get("/lengthscales", operation_id="suggest_lengthscales", response_model=LengthscaleSuggestion)
def suggest_lengthscales(
    ctx: Context,
    caller: CallerDep,
    shapes: Annotated[list[str] | None, Query(description="ids (default: every shape the caller sees)")] = None,
):
    """Lengthscales for these shapes: the metric's a tenth of their median diameter, the
    deformation's a fifth (docs/metrics.md, "Choosing a lengthscale")."""
    if shapes:
        records = []
        for sid in shapes:
            rec = ctx.store.get_record(sid, caller.sees)
            if rec is None:
                raise NotFound("shape", sid)
            records.append(rec)
    else:
        records = ctx.store.list_records(limit=10**9, owner=caller.sees)[0]
    return {**suggested_lengthscales([r["diameter"] for r in records]), "shapes": len(records)}


@router.get("/shapes/{shape_id}", operation_id="get_shape", response_model=ShapeRecord)
def get_shape(rec: ShapeRecordDep):
    return rec


@router.get(
    "/shapes/{shape_id}/geometry",
    operation_id="get_shape_geometry",
    responses={
        200: {
            "content": {"application/json": {}, "application/octet-stream": {}},
            "description": "json: {vertices, faces | edges, name}, or {points, weights, name} (the body POST "
            "/shapes takes); vtk: legacy ASCII POLYDATA (surfaces, curves); ply: ASCII PLY (surfaces, point sets); "
            "csv: x,y[,z],w a point (point sets)",
        }
    },
)
def get_shape_geometry(
    shape_id: str,
    shape: StoredShape,
    ctx: Context,
    caller: CallerDep,
    format: Annotated[GeometryFormat, Query()] = "json",
    curve_cells: Annotated[
        CurveCells,
        Query(description="VTK cells of a curve's edges: LINES, or 2-point POLYGONS"),
    ] = "lines",
):
    """The stored vertices (as many columns as uploaded) and faces or edges (a point set:
    its points and weights), in upload order: the rows gradients index, so a moved shape can
    be uploaded again."""
    if (shape.kind, format) in writers.NO_OUTPUT:
        raise InvalidRequest(writers.NO_OUTPUT[(shape.kind, format)], code="unsupported-output")
    # the caller's own name for it: stored geometry is shared by the owners who uploaded it
    named = dataclasses.replace(shape, name=ctx.store.label(shape_id, caller.sees), _cache=shape._cache)
    # written as it is sent: a large mesh's text is never whole, the event loop runs between parts
    parts, media = writers.stream(named, format, curve_cells)
    return StreamingResponse(
        parts, media_type=media, headers={"Content-Disposition": f'attachment; filename="{shape_id}.{format}"'}
    )


@router.delete("/shapes/{shape_id}", operation_id="delete_shape", status_code=204)
def delete_shape(shape_id: str, ctx: Context, caller: CallerDep):
    """Remove the shape and everything cached for it (for one owner of several: that
    owner's hold on it)."""
    if not ctx.store.delete_shape(shape_id, caller.sees):
        raise NotFound("shape", shape_id)
    if not ctx.store.exists(shape_id):
        ctx.shapes.forget(shape_id)
        ctx.spectra.forget(shape_id)
    return Response(status_code=204)
