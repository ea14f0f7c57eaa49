"""problem+json errors (RFC 9457): the one table from the service's exceptions to HTTP
statuses (as TiTiler keeps it), and the handlers that answer with it."""

from __future__ import annotations

import json
import logging
import sqlite3
import uuid
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from ..domain.errors import (
    Busy,
    Conflict,
    CurrentsError,
    IncompatibleShapes,
    InvalidRequest,
    MetricError,
    NoDeviceError,
    NotFound,
    OutOfRange,
    ShapeError,
    ShapeGone,
    StoreBusy,
    StoreFull,
    TooLarge,
    TooManyJobs,
    UnknownFormat,
)
from ..domain.metric_schema import metric_error

MEDIA_TYPE = "application/problem+json"
log = logging.getLogger("service.api")


class InvalidBody(CurrentsError):
    """A body that cannot be parsed at all (not JSON)."""

    code, title = "invalid-json", "Invalid JSON"


class UnsupportedMediaType(CurrentsError):
    code, title = "unsupported-media-type", "Unsupported media type"


# the one table from exceptions to HTTP statuses; the most specific class in an
# exception's MRO wins, and its ``title`` names the problem
STATUS = {
    InvalidBody: 400,
    NotFound: 404,
    Conflict: 409,
    ShapeGone: 409,
    UnknownFormat: 415,
    UnsupportedMediaType: 415,
    ShapeError: 422,
    MetricError: 422,
    IncompatibleShapes: 422,
    InvalidRequest: 422,
    OutOfRange: 422,
    TooLarge: 413,
    TooManyJobs: 429,
    Busy: 503,
    StoreBusy: 503,
    StoreFull: 507,
    NoDeviceError: 503,
    CurrentsError: 500,
}
HTTP_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    404: "Not found",
    405: "Method not allowed",
    413: "Payload too large",
}


def status_of(exc: CurrentsError) -> tuple[int, str]:
    status = next(STATUS[cls] for cls in type(exc).__mro__ if cls in STATUS)
    return status, exc.title


def problem(status: int, title: str, detail: str, code: str, **extra) -> dict:
    """The problem+json body: the one writer of its fields."""
    return {"type": f"/problems/{code}", "title": title, "status": status, "detail": detail, **extra}


def problem_response(status: int, title: str, detail: str, code: str, **extra) -> JSONResponse:
    return JSONResponse(problem(status, title, detail, code, **extra), status_code=status, media_type=MEDIA_TYPE)


async def send_problem(send, status: int, title: str, detail: str, code: str, headers=(), close: bool = False):
    """A problem answered from a pure ASGI middleware (before any route runs); ``close``:
    with ``Connection: close``, as after a body that was not read to its end."""
    body = json.dumps(problem(status, title, detail, code)).encode()
    head = [(b"content-type", MEDIA_TYPE.encode()), (b"content-length", str(len(body)).encode()), *headers]
    if close:
        head.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": head})
    await send({"type": "http.response.body", "body": body})


# the problems each operation may answer with (in openapi.json, with the Problem schema)
OPERATION_PROBLEMS = {
    "upload_shape": (400, 413, 415, 422, 500, 503, 507),
    "list_shapes": (422, 500),
    "suggest_lengthscales": (404, 422, 500),
    "get_shape": (404, 500),
    "get_shape_geometry": (404, 422, 500),
    "delete_shape": (404, 500, 503, 507),
    "compute_distance": (400, 404, 413, 422, 429, 500, 503, 507),
    "create_matrix_job": (400, 404, 413, 422, 429, 500, 503, 507),
    "query_nearest": (400, 404, 413, 422, 429, 500, 503),
    "create_registration_job": (400, 404, 413, 422, 429, 500, 503, 507),
    "create_atlas_job": (400, 404, 413, 422, 429, 500, 503, 507),
    "list_jobs": (422, 500),
    "get_job": (404, 500),
    "cancel_job": (404, 409, 500, 503, 507),
    "resume_job": (404, 409, 500),
    "get_job_result": (404, 409, 422, 500),
    "get_job_heatmap": (404, 409, 500),
    "picture_distance_gradient": (400, 404, 413, 422, 500, 503),
    "get_job_embedding": (404, 409, 500),
    "get_job_embedding_png": (404, 409, 422, 500),
    "get_job_modes": (404, 409, 500),
    "get_job_overlay_png": (404, 409, 500),
    "get_job_atlas_png": (404, 409, 422, 500),
    "get_job_summary": (404, 409, 422, 500),
}
PROBLEM_SCHEMA = {
    "title": "Problem",
    "type": "object",
    "description": "RFC 9457 problem details",
    "required": ["type", "title", "status", "detail"],
    "properties": {
        "type": {"type": "string", "description": "/problems/<code>"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string", "description": "what is wrong, and where"},
        "field": {"type": "string", "description": "the metric field at fault (invalid-metric)"},
        "request_id": {"type": "string", "description": "the failed request's id in the log (500)"},
    },
}


BEARER = {
    "type": "http",
    "scheme": "bearer",
    "description": "an API key of CURRENTS_API_KEYS (or of the digests of CURRENTS_API_KEYS_FILE): needed when the "
    "service has keys, and then every operation but /health and the API pages answers 401 without one",
}


def document_problems(schema: dict, public: tuple[str, ...] = ()) -> dict:
    """Add every operation's problem responses, and the API key it may need (all but the
    ``public`` paths' operations), to an OpenAPI document (in place)."""
    schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = PROBLEM_SCHEMA
    schema["components"]["securitySchemes"] = {"apiKey": BEARER}
    for route, path in schema["paths"].items():
        keyless = any(route == p or route.startswith(p + "/") for p in public)
        for op in path.values():
            responses = op.setdefault("responses", {})
            statuses = set(OPERATION_PROBLEMS.get(op.get("operationId"), ())) | ({422} if "422" in responses else set())
            if not keyless:  # a key when the service has keys; none when it has not
                op["security"] = [{"apiKey": []}, {}]
                statuses.add(401)
            for code in sorted(statuses):
                responses[str(code)] = {
                    "description": HTTP_TITLES.get(code) or _TITLES.get(code, "Error"),
                    "content": {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
                }
    for op_id, status, param, pointer, targets in LINKS:
        op = next(o for p in schema["paths"].values() for o in p.values() if o.get("operationId") == op_id)
        op["responses"][status]["links"] = {
            t: {"operationId": t, "parameters": {param: f"$response.body#/{pointer}"}} for t in targets
        }
    schema["components"]["schemas"].pop("HTTPValidationError", None)
    schema["components"]["schemas"].pop("ValidationError", None)
    return schema


# OpenAPI links: what a created resource's id leads to (clients and stateful tests follow them)
LINKS = [
    ("upload_shape", "201", "shape_id", "id", ("get_shape", "get_shape_geometry", "delete_shape")),
    ("create_matrix_job", "202", "job_id", "job_id", ("get_job", "get_job_result", "cancel_job", "resume_job")),
    ("create_registration_job", "202", "job_id", "job_id", ("get_job", "get_job_result", "cancel_job")),
    ("create_atlas_job", "202", "job_id", "job_id", ("get_job", "get_job_result", "get_job_modes", "cancel_job")),
]
_TITLES = {
    409: "Conflict",
    415: "Unsupported media type",
    422: "Invalid request",
    429: "Too many requests",
    500: "Internal error",
    503: "Service unavailable",
    507: "Insufficient storage",
}


def _methods(routes, scope) -> set[str]:
    """The methods of the routes (included routers' too) whose path matches ``scope``'s."""
    found: set[str] = set()
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            found |= _methods(inner.routes, scope)
        elif getattr(route, "methods", None) and route.matches(scope)[0] != Match.NONE:
            found |= route.methods
    return found


def _given_branch(errors: list[Any], body: dict[str, Any]) -> list[Any]:
    """Errors of a field that takes one value or a list of them (``str | list[str]``) from the
    branch the request chose: the list's when it sent a list, the value's otherwise, with the
    branch's name left out of each location."""
    out = []
    for e in errors:
        loc = tuple(e.get("loc", ()))
        if len(loc) >= 3 and loc[0] == "body" and isinstance(loc[2], str) and _is_branch(loc[2]):
            sent_list = isinstance(body.get(str(loc[1])), list)
            if loc[2].startswith("list[") != sent_list:
                continue
            e = dict(e, loc=loc[:2] + loc[3:])
        out.append(e)
    return out or errors


def _is_branch(part: str) -> bool:
    """Whether a location part names a union's branch (pydantic's type labels)."""
    return part in ("str", "int", "float", "bool", "constrained-float", "constrained-int") or part.startswith(
        ("list[", "tagged-union[", "function-", "constrained-")
    )


def install(app: FastAPI) -> None:
    """Register the handlers that turn exceptions into problem+json answers."""

    @app.exception_handler(CurrentsError)
    async def _currents(_: Request, exc: CurrentsError):
        status, title = status_of(exc)
        extra = dict(exc.extra)
        retry_after = extra.pop("retry_after", None)
        response = problem_response(status, title, str(exc), exc.code, **extra)
        if retry_after is not None:
            response.headers["Retry-After"] = str(retry_after)
        return response

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        body = exc.body if isinstance(exc.body, dict) else {}
        errors = _given_branch(list(exc.errors()), body)
        # the metric object (or one of a list): the same sentences as from the CLI and the Python API
        in_metric = [
            e
            for e in errors
            if tuple(e.get("loc", ()))[:2] == ("body", "metric") and not (len(e["loc"]) == 2 and e["type"] == "missing")
        ]
        if in_metric:
            given, where = body.get("metric"), ""
            first = in_metric[0]["loc"]
            if isinstance(given, list) and len(first) > 2 and isinstance(first[2], int):
                k = first[2]  # the first metric of the list that is wrong, alone
                in_metric = [e for e in in_metric if len(e["loc"]) > 2 and e["loc"][2] == k]
                in_metric = [dict(e, loc=tuple(e["loc"][3:])) for e in in_metric]
                given, where = given[k], f"metric {k}: "
            else:
                in_metric = [dict(e, loc=tuple(e["loc"][2:])) for e in in_metric]
            err = metric_error(in_metric, given)
            return problem_response(422, "Invalid metric", where + str(err), err.code, **err.extra)
        parts = []
        for err in errors:
            loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        return problem_response(422, "Invalid request", "; ".join(parts), "invalid-request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        response = problem_response(
            exc.status_code, HTTP_TITLES.get(exc.status_code, "Error"), str(exc.detail), f"http-{exc.status_code}"
        )
        response.headers.update(exc.headers or {})
        if exc.status_code == 405:  # every method some route of this path takes
            allowed = _methods(request.app.routes, request.scope)
            response.headers["Allow"] = ", ".join(sorted(allowed))
        return response

    @app.exception_handler(RecursionError)
    async def _deep(_: Request, exc: RecursionError):
        return problem_response(400, "Invalid JSON", "the body is not valid JSON: nested too deeply", "invalid-json")

    @app.exception_handler(sqlite3.OperationalError)
    async def _store(request: Request, exc: sqlite3.OperationalError):
        text = str(exc)
        if "locked" in text or "busy" in text:
            detail = "the store is busy (locked by another writer for longer than its timeout): nothing was written"
            response = problem_response(503, "Service unavailable", detail + "; try again", "store-busy")
            response.headers["Retry-After"] = "5"
            return response
        if "full" in text or "disk I/O" in text:
            return problem_response(
                507, "Insufficient storage", "the store's disk is full: nothing was written", "store-full"
            )
        return await _unexpected(request, exc)


def unexpected_response(request: Request, exc: BaseException) -> JSONResponse:
    """The 500 problem of an unexpected error, logged with the id the answer names."""
    request_id = uuid.uuid4().hex[:16]
    log.error("request %s (%s %s) failed", request_id, request.method, request.url.path, exc_info=exc)
    return problem_response(
        500,
        "Internal error",
        f"an unexpected error; it is in the service's log as request {request_id}",
        "internal-error",
        request_id=request_id,
    )


async def _unexpected(request: Request, exc: Exception):
    return unexpected_response(request, exc)


class CatchAll:
    """Pure ASGI middleware: an unexpected error is answered as a 500 problem here, and the
    connection stays open (Starlette's last-resort handler answers, then raises again, and
    uvicorn closes a connection whose app raised)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def tracking_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            if started:  # half an answer is out: only closing the connection tells the client
                raise
            await unexpected_response(Request(scope), exc)(scope, receive, send)
