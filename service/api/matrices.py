"""/matrices and /jobs: distance-matrix jobs with progress, cancel and results."""
from __future__ import annotations

import io
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from ..metrics import MetricSpec, plan
from .context import AppContext, get_context
from .models import METRIC_DOC
from .problems import Problem, not_found

router = APIRouter(tags=["matrices"])
Ctx = Annotated[AppContext, Depends(get_context)]


class MatrixRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    shapes: list[str] | None = Field(None, description="rows (default: every stored shape, if all are of one kind and dim)")
    columns: list[str] | None = Field(None, description="columns of a rectangular matrix (default: square)")
    metric: dict[str, Any] = Field(..., description=METRIC_DOC)


class JobLinks(BaseModel):
    self: str
    result: str


class JobAccepted(BaseModel):
    job_id: str
    status: str
    links: JobLinks


class Progress(BaseModel):
    done_pairs: int
    total_pairs: int
    fraction: float


class JobStatus(BaseModel):
    job_id: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    progress: Progress
    error: str | None
    metric: dict[str, Any]
    created_at: str
    updated_at: str


class MatrixResult(BaseModel):
    rows: list[str]
    columns: list[str]
    squared_distances: list[list[float]]
    distances: list[list[float]]
    metric: dict[str, Any]


def _check_ids(ctx: AppContext, ids: list[str], what: str) -> list[dict]:
    if not ids:
        raise Problem(422, "Invalid request", f"{what} is empty: a matrix needs at least one shape", code="empty-matrix")
    seen = set()
    records = []
    for sid in ids:
        if sid in seen:
            raise Problem(422, "Invalid request", f"shape {sid!r} appears twice in {what}", code="duplicate-shape")
        seen.add(sid)
        rec = ctx.store.get_record(sid)
        if rec is None:
            raise not_found("shape", sid)
        records.append(rec)
    return records


def _status(job: dict) -> dict:
    total = job["total_pairs"]
    return {
        "job_id": job["id"], "status": job["status"], "error": job["error"],
        "progress": {"done_pairs": job["done_pairs"], "total_pairs": total,
                     "fraction": 1.0 if total == 0 else job["done_pairs"] / total},
        "metric": MetricSpec.from_key(job["metric_key"]).to_dict(),
        "created_at": job["created_at"], "updated_at": job["updated_at"],
    }


@router.post("/matrices", operation_id="create_matrix_job", status_code=202, response_model=JobAccepted)
def create_matrix_job(req: MatrixRequest, ctx: Ctx):
    """Start a distance-matrix job; answers at once, the work runs in the background."""
    spec = MetricSpec.parse(req.metric)
    rows = req.shapes
    if rows is None:
        kinds = ctx.store.kinds()
        if len(kinds) > 1:
            listed = ", ".join(f"{k} {d}D" for k, d in sorted(kinds))
            raise Problem(422, "Invalid request", f"the store holds shapes of several kinds ({listed}): "
                          "list the shapes of the matrix", code="mixed-shapes")
        rows = ctx.store.shape_ids()
    records = _check_ids(ctx, rows, "shapes")
    if req.columns is not None:
        records += _check_ids(ctx, req.columns, "columns")
    first = records[0]
    for rec in records[1:]:
        if (rec["kind"], rec["dim"]) != (first["kind"], first["dim"]):
            raise Problem(422, "Incompatible shapes",
                          f"shape {rec['id']} is a {rec['dim']}D {rec['kind']}, shape {first['id']} a "
                          f"{first['dim']}D {first['kind']}: a matrix compares shapes of one kind and dimension",
                          code="incompatible-shapes")
    plan(spec, ctx.shapes.get(first["id"]))  # a metric that does not apply to these shapes: 422 now
    job_id = ctx.jobs.submit(rows, req.columns, spec)
    links = {"self": f"/jobs/{job_id}", "result": f"/jobs/{job_id}/result"}
    return JSONResponse({"job_id": job_id, "status": "queued", "links": links}, status_code=202,
                        headers={"Location": links["self"]})


def _job(ctx: AppContext, job_id: str) -> dict:
    job = ctx.store.get_job(job_id)
    if job is None:
        raise not_found("job", job_id)
    return job


@router.get("/jobs/{job_id}", operation_id="get_job", response_model=JobStatus)
def get_job(job_id: str, ctx: Ctx):
    return _status(_job(ctx, job_id))


@router.delete("/jobs/{job_id}", operation_id="cancel_job", response_model=JobStatus)
def cancel_job(job_id: str, ctx: Ctx):
    """Cancel a queued or running job (the runner stops at its next tile, within a second or so)."""
    job = _job(ctx, job_id)
    if not ctx.jobs.cancel(job_id):
        raise Problem(409, "Conflict", f"job {job_id} has already ended ({job['status']})", code="job-ended")
    return _status(_job(ctx, job_id))


@router.get("/jobs/{job_id}/result", operation_id="get_job_result", response_model=MatrixResult,
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "JSON, or with format=npy the squared distances as a .npy file"}})
def get_job_result(job_id: str, ctx: Ctx, format: Annotated[Literal["json", "npy"], Query()] = "json"):
    job = _job(ctx, job_id)
    if job["status"] != "succeeded":
        raise Problem(409, "Conflict", f"job {job_id} is {job['status']}: the result exists once it has succeeded",
                      code="job-not-finished", status_of_job=job["status"])
    d2 = ctx.store.job_result(job_id)
    if format == "npy":
        buf = io.BytesIO()
        np.save(buf, d2, allow_pickle=False)
        return Response(buf.getvalue(), media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{job_id}.npy"'})
    rows = job["rows"]
    return {"rows": rows, "columns": rows if job["columns"] is None else job["columns"],
            "squared_distances": d2.tolist(), "distances": np.sqrt(np.maximum(d2, 0.0)).tolist(),
            "metric": MetricSpec.from_key(job["metric_key"]).to_dict()}
