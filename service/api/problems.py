"""problem+json errors (RFC 9457): one exception type, and the map from the engine's
exceptions to HTTP statuses, in one place."""
from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..metric_schema import metric_error
from ..metrics import IncompatibleShapes, MetricError
from ..opencl import NoDeviceError
from ..shapes import ShapeError

MEDIA_TYPE = "application/problem+json"

# ShapeError codes that are not 422
_SHAPE_STATUS = {"unknown_format": 415}


class Problem(Exception):
    """An error answered as problem+json."""

    def __init__(self, status: int, title: str, detail: str, code: str | None = None, **extra):
        super().__init__(detail)
        self.status, self.title, self.detail = status, title, detail
        self.code = code or title.lower().replace(" ", "-")
        self.extra = extra


def problem_response(status: int, title: str, detail: str, code: str, **extra) -> JSONResponse:
    body = {"type": f"/problems/{code}", "title": title, "status": status, "detail": detail, **extra}
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE)


def not_found(what: str, ident: str) -> Problem:
    return Problem(404, "Not found", f"no {what} with id {ident!r}", code="not-found")


def install(app: FastAPI) -> None:
    """Register the handlers that turn exceptions into problem+json answers."""

    @app.exception_handler(Problem)
    async def _problem(_: Request, exc: Problem):
        return problem_response(exc.status, exc.title, exc.detail, exc.code, **exc.extra)

    @app.exception_handler(ShapeError)
    async def _shape(_: Request, exc: ShapeError):
        status = _SHAPE_STATUS.get(exc.code, 422)
        title = "Unsupported format" if status == 415 else "Invalid shape"
        return problem_response(status, title, str(exc), exc.code.replace("_", "-"))

    @app.exception_handler(MetricError)
    async def _metric(_: Request, exc: MetricError):
        return problem_response(422, "Invalid metric", str(exc), "invalid-metric", field=exc.field)

    @app.exception_handler(IncompatibleShapes)
    async def _incompatible(_: Request, exc: IncompatibleShapes):
        return problem_response(422, "Incompatible shapes", str(exc), "incompatible-shapes")

    @app.exception_handler(NoDeviceError)
    async def _no_device(_: Request, exc: NoDeviceError):
        return problem_response(503, "No OpenCL device", str(exc), "no-device")

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        # the metric object: the same sentences as from the CLI and the Python API
        in_metric = [dict(e, loc=tuple(e["loc"][2:])) for e in exc.errors()
                     if tuple(e.get("loc", ()))[:2] == ("body", "metric") and not
                     (len(e["loc"]) == 2 and e["type"] == "missing")]
        if in_metric:
            body = exc.body if isinstance(exc.body, dict) else {}
            err = metric_error(in_metric, body.get("metric"))
            return problem_response(422, "Invalid metric", str(err), "invalid-metric", field=err.field)
        parts = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        return problem_response(422, "Invalid request", "; ".join(parts), "invalid-request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        titles = {404: "Not found", 405: "Method not allowed", 413: "Payload too large"}
        return problem_response(exc.status_code, titles.get(exc.status_code, "Error"), str(exc.detail),
                                f"http-{exc.status_code}")
