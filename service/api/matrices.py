"""/matrices and /jobs: distance-matrix jobs with progress, ETA, cancel and labelled results."""

from __future__ import annotations

import time
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from ..compute.opencl import range_precision
from ..domain.errors import Conflict, InvalidRequest, NotFound, TooLarge
from ..domain.metric_schema import Metric
from ..domain.metrics import MetricSpec, check_matrix_compatible
from ..domain.results import MEDIA_TYPES, RESULT_FORMATS, LabelledMatrix, label
from .context import AppContext
from .deps import CallerDep, Context, StoredJob, page_cursor
from .models import METRIC_DOC, METRIC_EXAMPLE, DistanceResponse, JobAccepted, RegistrationResult, job_accepted

router = APIRouter(tags=["matrices"])
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


class MatrixRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"metric": METRIC_EXAMPLE}]})
    shapes: list[str] | None = Field(
        None,
        description="rows, in order; an id may repeat (its rows are then equal). "
        "Default: every stored shape, if all are of one kind",
    )
    columns: list[str] | None = Field(None, description="columns of a rectangular matrix (default: square)")
    metric: Metric = Field(..., description=METRIC_DOC, examples=[METRIC_EXAMPLE])


class Progress(BaseModel):
    done_pairs: int = Field(description="pairs done; of a registration, its iterations")
    total_pairs: int = Field(
        description="distinct pairs of distinct shapes the matrix needs; of a registration, its max_iterations"
    )
    fraction: float


class RegistrationProgress(BaseModel):
    iteration: int
    J: float
    data_term: float
    regularity: float
    elapsed_s: float


class JobStatus(BaseModel):
    job_id: str
    kind: Literal["matrix", "distance", "registration"]
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    progress: Progress
    registration: RegistrationProgress | None = Field(
        None, description="a registration's latest iteration (null before its first and for other jobs)"
    )
    eta_s: float | None = Field(description="seconds left at the rate measured since the job started running")
    error: str | None
    metric: dict[str, Any]
    n_rows: int
    n_columns: int
    created_at: str
    updated_at: str


class JobList(BaseModel):
    jobs: list[JobStatus]
    next_cursor: str | None = Field(None, description="pass as `cursor` for the next page; null on the last")


class MatrixResult(BaseModel):
    rows: list[str]
    columns: list[str]
    row_labels: list[str] = Field(description="each row's shape names joined by ' | ' (its id if it has none)")
    column_labels: list[str]
    squared_distances: list[list[float | None]] = Field(description="null only in a partial result")
    error_bounds: list[list[float | None]] = Field(
        description="bounds on |squared_distance - exact| from float rounding (null where unknown)"
    )
    distances: list[list[float | None]]
    metric: dict[str, Any]
    partial: bool


def _check_ids(ctx: AppContext, ids: list[str], what: str, sees: str | None) -> list[dict]:
    if not ids:
        raise InvalidRequest(f"{what} is empty: a matrix needs at least one shape", code="empty-matrix")
    records = {}
    for sid in ids:
        if sid not in records:
            rec = ctx.store.get_record(sid, sees)
            if rec is None:
                raise NotFound("shape", sid)
            records[sid] = rec
    return list(records.values())


def _status(job: dict) -> dict:
    total, done = job["total_pairs"], job["done_pairs"]
    eta = None
    if job["status"] == "running" and job["run_started_at"] is not None:
        since = done - (job["run_start_pairs"] or 0)
        if since > 0:
            eta = max(0.0, (time.time() - job["run_started_at"]) / since * (total - done))
    return {
        "job_id": job["id"],
        "kind": job["kind"],
        "registration": job["progress"] if job["kind"] == "registration" else None,
        "status": job["status"],
        "error": job["error"],
        "progress": {"done_pairs": done, "total_pairs": total, "fraction": 1.0 if total == 0 else done / total},
        "eta_s": eta,
        "metric": MetricSpec.from_key(job["metric_key"]).to_dict(),
        "n_rows": len(job["rows"]),
        "n_columns": len(job["rows"] if job["columns"] is None else job["columns"]),
        "created_at": job["created_at"],
        "updated_at": job["updated_at"],
    }


@router.post("/matrices", operation_id="create_matrix_job", status_code=202, response_model=JobAccepted)
def create_matrix_job(req: MatrixRequest, ctx: Context, caller: CallerDep):
    """Start a distance-matrix job; answers at once, the work runs in the background."""
    spec = MetricSpec.parse(req.metric)
    rows = req.shapes
    if rows is None:
        kinds = {kind for kind, _ in ctx.store.kinds(caller.sees)}
        if len(kinds) > 1:
            raise InvalidRequest(
                "the store holds both surfaces and curves: list the shapes of the matrix", code="mixed-shapes"
            )
        rows = ctx.store.shape_ids(caller.sees)
    n_cols = len(rows if req.columns is None else req.columns)
    cells, limit = len(rows) * n_cols, ctx.settings.max_matrix_cells
    if cells > limit:
        raise TooLarge(
            f"a {len(rows)} x {n_cols} matrix has {cells:,} entries, more than the limit of {limit:,} "
            "(CURRENTS_MAX_MATRIX_CELLS): ask for blocks of rows or columns",
            estimate_cells=cells,
        )
    # the result (distances and bounds, float64) and its tiles while it runs
    ctx.check_jobs(caller.owner)
    ctx.check_quota(2 * 16 * cells / 2**20, "this matrix")
    records = _check_ids(ctx, rows, "shapes", caller.sees)
    if req.columns is not None:
        records += _check_ids(ctx, req.columns, "columns", caller.sees)
    # shapes that cannot be compared, or a metric that does not apply to them: 422 now,
    # not a failed job later
    _, spec = check_matrix_compatible([(r["kind"], r["dim"]) for r in records], spec)
    # numbers no precision holds: 422 now, as /distances answers (auto with coordinates single
    # cannot square runs in double)
    spec = range_precision([ctx.shapes.get(r["id"]) for r in records], spec)
    job_id = ctx.jobs.submit(rows, req.columns, spec, owner=caller.owner)
    return job_accepted(job_id)


@router.get("/jobs", operation_id="list_jobs", response_model=JobList)
def list_jobs(
    ctx: Context,
    caller: CallerDep,
    status: Annotated[Literal[JOB_STATUSES] | None, Query()] = None,  # type: ignore[valid-type]
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    cursor: str | None = None,
):
    """Jobs, newest first, a page at a time; optionally only those of one status."""
    before = page_cursor(cursor, None)
    jobs, nxt = ctx.store.list_jobs(limit=limit, cursor=before, status=status, owner=caller.sees)
    return {"jobs": [_status(j) for j in jobs], "next_cursor": None if nxt is None else str(nxt)}


@router.get("/jobs/{job_id}", operation_id="get_job", response_model=JobStatus)
def get_job(job: StoredJob):
    return _status(job)


@router.delete(
    "/jobs/{job_id}",
    operation_id="cancel_job",
    response_model=JobStatus,
    responses={204: {"description": "an ended job, deleted with its result"}},
)
def cancel_job(job: StoredJob, ctx: Context):
    """Cancel a queued or running job (the runner stops at its next tile, within a second or
    so; a registration at its next time step) and answer its status; delete an ended job
    (succeeded, failed or cancelled) with its result and answer 204."""
    if job["status"] not in ("queued", "running") or not ctx.jobs.cancel(job["id"]):
        if not ctx.store.delete_job(job["id"]):
            raise Conflict(f"job {job['id']} changed while it was being deleted: try again", code="job-busy")
        return Response(status_code=204)
    return _status(ctx.store.get_job(job["id"]))


@router.post("/jobs/{job_id}/resume", operation_id="resume_job", response_model=JobStatus)
def resume_job(job: StoredJob, ctx: Context):
    """Put a failed or cancelled job back in the queue; it goes on from its finished tiles."""
    if not ctx.jobs.resume(job["id"]):
        raise Conflict(
            f"job {job['id']} is {job['status']}: only a failed or cancelled job can be resumed",
            code="job-not-resumable",
        )
    return _status(ctx.store.get_job(job["id"]))


def _finished_matrix(job: dict, ctx: AppContext, square: bool = False) -> LabelledMatrix:
    """A succeeded matrix job's result (409 otherwise, or when ``square`` and it is not)."""
    if job["kind"] != "matrix" or job["status"] != "succeeded":
        raise Conflict(
            f"job {job['id']} is a {job['kind']} job, {job['status']}: pictures are of succeeded matrix jobs",
            code="job-not-finished",
        )
    if square and job["columns"] is not None:
        raise Conflict("an embedding is of a square matrix (shapes x shapes)", code="not-square")
    return labelled_result(ctx, job, False)


PNG = {200: {"content": {"image/png": {}}, "description": "a PNG picture"}}


@router.get("/jobs/{job_id}/heatmap.png", operation_id="get_job_heatmap", responses=PNG, response_class=Response)
def get_job_heatmap(job: StoredJob, ctx: Context):
    """The matrix as a heatmap, a square one's rows reordered by hierarchical clustering."""
    from .. import plots

    m = _finished_matrix(job, ctx)
    png = plots.heatmap(m.squared_distances, m.row_labels, m.column_labels)
    return Response(png, media_type="image/png")


class Embedding(BaseModel):
    labels: list[str]
    coordinates: list[list[float]] = Field(description="(n, 2) classical MDS of the distances")
    stress: float = Field(description="sqrt(sum (d_ij - |x_i - x_j|)^2 / sum d_ij^2)")


@router.get("/jobs/{job_id}/embedding", operation_id="get_job_embedding", response_model=Embedding)
def get_job_embedding(job: StoredJob, ctx: Context):
    """A 2D embedding of a square matrix's shapes (classical MDS), with its stress."""
    from .. import plots

    m = _finished_matrix(job, ctx, square=True)
    x, stress = plots.mds(m.squared_distances)
    return {"labels": m.row_labels, "coordinates": x.tolist(), "stress": stress}


@router.get(
    "/jobs/{job_id}/embedding.png", operation_id="get_job_embedding_png", responses=PNG, response_class=Response
)
def get_job_embedding_png(job: StoredJob, ctx: Context):
    from .. import plots

    m = _finished_matrix(job, ctx, square=True)
    return Response(plots.embedding(m.squared_distances, m.row_labels)[0], media_type="image/png")


def labelled_result(ctx: AppContext, job: dict, partial: bool) -> LabelledMatrix:
    rows = job["rows"]
    cols = rows if job["columns"] is None else job["columns"]
    if job["status"] == "succeeded":
        (d2, bounds), partial = ctx.store.job_result(job["id"]), False
    else:
        d2, bounds = ctx.jobs.partial_matrix(job)
    # the labels of the job's owner: other owners of the same geometry have their own
    names = ctx.store.names(list(dict.fromkeys(rows + cols)), job.get("owner", ""))
    return LabelledMatrix(
        d2,
        bounds,
        rows,
        cols,
        [label(names[s], s) for s in rows],
        [label(names[s], s) for s in cols],
        MetricSpec.from_key(job["metric_key"]).to_dict(),
        partial,
    )


@router.get(
    "/jobs/{job_id}/result",
    operation_id="get_job_result",
    # one model a job kind: a matrix's, a distance's (POST /distances's answer), a registration's
    response_model=MatrixResult | DistanceResponse | RegistrationResult,
    responses={
        200: {
            "content": {"application/octet-stream": {}, "text/csv": {}},
            "description": "a matrix as JSON (a distance or registration job: its answer as JSON, see "
            "POST /distances and POST /registrations); with format=npy the squared distances as a .npy file; "
            "npz: squared_distances, rows, columns, row_labels, column_labels; "
            "csv: a header row and a label column",
        }
    },
)
def get_job_result(
    job: StoredJob,
    ctx: Context,
    format: Annotated[Literal[RESULT_FORMATS], Query()] = "json",  # type: ignore[valid-type]
    partial: Annotated[
        bool,
        Query(description="what a running, cancelled or failed job has finished: missing pairs null (NaN in arrays)"),
    ] = False,
):
    job_id = job["id"]
    if job["kind"] in ("distance", "registration"):
        if job["status"] != "succeeded":
            raise Conflict(
                f"job {job_id} is {job['status']}: the answer exists once it has succeeded",
                code="job-not-finished",
                status_of_job=job["status"],
            )
        return JSONResponse(ctx.store.job_answer(job_id))
    if job["status"] != "succeeded" and not partial:
        raise Conflict(
            f"job {job_id} is {job['status']}: the result exists once it has succeeded "
            "(or ask for what it finished with partial=true)",
            code="job-not-finished",
            status_of_job=job["status"],
        )
    result = labelled_result(ctx, job, partial)
    # written as it is sent, a few rows at a time: a large matrix's text is never whole in
    # memory, and the event loop runs between the chunks
    headers = {} if format == "json" else {"Content-Disposition": f'attachment; filename="{job_id}.{format}"'}
    return StreamingResponse(result.stream(format), media_type=MEDIA_TYPES[format], headers=headers)
