"""/jobs: every kind of job's status, list, cancel and delete, resume, result (a matrix's
labelled, in four formats; a distance's or registration's answer) and a matrix's pictures."""

from __future__ import annotations

import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, StreamingResponse

from ..domain.errors import Conflict, InvalidRequest, NotFound
from ..domain.metrics import MetricSpec
from ..domain.results import MEDIA_TYPES, LabelledMatrix, ResultFormat, label
from ..jobs.kinds import RegistrationJob, job_of
from .context import AppContext
from .deps import CallerDep, Context, StoredJob, page_cursor
from .models import (
    AtlasModes,
    AtlasResult,
    DistanceResponse,
    Embedding,
    JobList,
    JobStatus,
    JobStatusName,
    MatrixResult,
    MatrixSummary,
    RegistrationResult,
)

router = APIRouter(tags=["jobs"])
ITERATING = ("registration", "atlas")  # kinds whose progress counts an optimiser's iterations
ANSWERED = ("distance", "registration", "atlas")  # kinds whose result is one JSON answer
MAX_WAIT_S = 60.0  # the longest GET /jobs/{id}?wait= holds a request open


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
        "registration": job["progress"] if job["kind"] in ITERATING else None,
        "status": job["status"],
        "error": job["error"],
        "progress": {
            **(
                {"iteration": done, "max_iterations": total}
                if job["kind"] in ITERATING
                else {"done_pairs": done, "total_pairs": total}
            ),
            "fraction": 1.0 if total == 0 or job["status"] == "succeeded" else done / total,
        },
        "eta_s": eta,
        "metric": MetricSpec.from_key(job["metric_key"]).to_dict(),
        "n_rows": len(job["rows"]),
        "n_columns": len(job["rows"] if job["columns"] is None else job["columns"]),
        "created_at": job["created_at"],
        "updated_at": job["updated_at"],
    }


@router.get("/jobs", operation_id="list_jobs", response_model=JobList)
def list_jobs(
    ctx: Context,
    caller: CallerDep,
    status: Annotated[JobStatusName | None, Query()] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    cursor: str | None = None,
):
    """Jobs, newest first, a page at a time; optionally only those of one status."""
    before = page_cursor(cursor, None)
    jobs, nxt = ctx.store.list_jobs(limit=limit, cursor=before, status=status, owner=caller.sees)
    return {"jobs": [_status(j) for j in jobs], "next_cursor": None if nxt is None else str(nxt)}


@router.get("/jobs/{job_id}", operation_id="get_job", response_model=JobStatus)
async def get_job(
    job: StoredJob,
    ctx: Context,
    caller: CallerDep,
    wait: Annotated[
        float,
        Query(
            ge=0,
            le=MAX_WAIT_S,
            description="seconds to wait for the job to end before answering (at most 60): the status is "
            "given as soon as the job ends, or as it stands when the time is up; 0 (the default) answers at once",
        ),
    ] = 0.0,
):
    if wait > 0:
        # a wait holds no thread: it awaits a future of this event loop, set when a job ends

        async def read() -> dict:
            again = await run_in_threadpool(ctx.store.get_job, job["id"], caller.sees)
            if again is None:  # deleted meanwhile
                raise NotFound("job", job["id"])
            return again

        job = await ctx.jobs.endings.until_ended(job, read, wait)
    return _status(job)


@router.delete(
    "/jobs/{job_id}",
    operation_id="cancel_job",
    response_model=JobStatus,
    responses={204: {"description": "an ended job, deleted with its result"}},
)
def cancel_job(
    job: StoredJob,
    ctx: Context,
    cancel_only: Annotated[
        bool, Query(description="true: cancel a queued or running job, and leave an ended one as it is (200)")
    ] = False,
):
    """Cancel a queued or running job (the runner stops at its next tile, within a second or
    so; a registration at its next time step) and answer its status; delete an ended job
    (succeeded, failed or cancelled) with its result and answer 204, unless ``cancel_only``
    (then its status, unchanged: a client that cancels cannot delete a job that ended
    meanwhile)."""
    if job["status"] not in ("queued", "running") or not ctx.jobs.cancel(job["id"]):
        if cancel_only:
            return _status(_current(ctx, job["id"]))
        if not ctx.store.delete_job(job["id"]):
            raise Conflict(f"job {job['id']} changed while it was being deleted: try again", code="job-busy")
        return Response(status_code=204)
    return _status(_current(ctx, job["id"]))


@router.post("/jobs/{job_id}/resume", operation_id="resume_job", response_model=JobStatus)
def resume_job(job: StoredJob, ctx: Context):
    """Put a failed or cancelled job back in the queue; it goes on from its finished tiles."""
    if not ctx.jobs.resume(job["id"]):
        raise Conflict(
            f"job {job['id']} is {job['status']}: only a failed or cancelled job can be resumed",
            code="job-not-resumable",
        )
    return _status(_current(ctx, job["id"]))


def _current(ctx: AppContext, job_id: str) -> dict[str, Any]:
    """The job as the store holds it now (NotFound: deleted meanwhile)."""
    job = ctx.store.get_job(job_id)
    if job is None:
        raise NotFound("job", job_id)
    return job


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


PNG: dict[int | str, dict[str, Any]] = {200: {"content": {"image/png": {}}, "description": "a PNG picture"}}


@router.get("/jobs/{job_id}/heatmap.png", operation_id="get_job_heatmap", responses=PNG, response_class=Response)
def get_job_heatmap(job: StoredJob, ctx: Context):
    """The matrix as a heatmap, a square one's rows reordered by hierarchical clustering."""
    from ..interfaces import plots

    m = _finished_matrix(job, ctx)
    png = plots.heatmap(m.squared_distances, m.row_labels, m.column_labels)
    return Response(png, media_type="image/png")


@router.get("/jobs/{job_id}/embedding", operation_id="get_job_embedding", response_model=Embedding)
def get_job_embedding(job: StoredJob, ctx: Context):
    """A 2D embedding of a square matrix's shapes (classical MDS), with its stress."""
    from ..interfaces import plots

    m = _finished_matrix(job, ctx, square=True)
    x, stress = plots.mds(m.squared_distances)
    return {"labels": m.row_labels, "coordinates": x.tolist(), "stress": stress}


@router.get(
    "/jobs/{job_id}/embedding.png", operation_id="get_job_embedding_png", responses=PNG, response_class=Response
)
def get_job_embedding_png(
    job: StoredJob,
    ctx: Context,
    groups: Annotated[
        list[str] | None,
        Query(description="a label a row, in the rows' order, to colour the points by (repeat the parameter)"),
    ] = None,
):
    """The embedding's picture: labels never overlap (those that find no place are numbered
    and named in a key), points coloured by ``groups`` where given."""
    from ..interfaces import plots

    m = _finished_matrix(job, ctx, square=True)
    if groups is not None and len(groups) != len(m.row_labels):
        raise InvalidRequest(
            f"{len(groups)} groups for {len(m.row_labels)} rows: give one a row, in their order", code="bad-groups"
        )
    return Response(plots.embedding(m.squared_distances, m.row_labels, groups=groups)[0], media_type="image/png")


def labelled_result(ctx: AppContext, job: dict, partial: bool) -> LabelledMatrix:
    rows = job["rows"]
    cols = rows if job["columns"] is None else job["columns"]
    kept = ctx.store.job_result(job["id"]) if job["status"] == "succeeded" else None
    estimates = None
    if kept is not None:
        (d2, bounds, estimates), partial = kept, False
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
        "exact" if estimates is None else "spectral",
        estimates,
    )


@router.get(
    "/jobs/{job_id}/result",
    operation_id="get_job_result",
    # one model a job kind: a matrix's, a distance's (POST /distances's answer), a registration's
    response_model=MatrixResult | DistanceResponse | RegistrationResult | AtlasResult,
    responses={
        200: {
            "content": {"application/octet-stream": {}, "text/csv": {}},
            "description": "a matrix as JSON (a distance, registration or atlas job: its answer as JSON, see "
            "POST /distances, POST /registrations and POST /atlases); "
            "with format=npy the squared distances as a .npy file; "
            "npz: squared_distances, rows, columns, row_labels, column_labels; "
            "csv: a header row and a label column",
        }
    },
)
def get_job_result(
    job: StoredJob,
    ctx: Context,
    format: Annotated[ResultFormat, Query()] = "json",
    partial: Annotated[
        bool,
        Query(description="what a running, cancelled or failed job has finished: missing pairs null (NaN in arrays)"),
    ] = False,
):
    job_id = job["id"]
    if job["kind"] in ANSWERED:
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


@router.get("/jobs/{job_id}/modes", operation_id="get_job_modes", response_model=AtlasModes)
def get_job_modes(job: StoredJob, ctx: Context):
    """A succeeded atlas's statistics: the principal modes of its momenta in the
    deformation's metric (explained variance, scores, each mode's momenta and meshes)."""
    return JSONResponse(_finished_atlas(job, ctx)["statistics"])


@router.get("/jobs/{job_id}/atlas.png", operation_id="get_job_atlas_png", responses=PNG, response_class=Response)
def get_job_atlas_png(
    job: StoredJob,
    ctx: Context,
    groups: Annotated[
        list[str] | None,
        Query(
            description="a label a subject, in the subjects' order, to colour their scores by (repeat the parameter)"
        ),
    ] = None,
):
    """A succeeded atlas on one page: its modes' explained variance, the subjects' scores
    (coloured by ``groups`` where given), the template over each subject's deformed
    template, the first mode at -2 and +2 sd."""
    from ..interfaces import plots

    answer = _finished_atlas(job, ctx)
    if groups is not None and len(groups) != len(answer["subjects"]):
        raise InvalidRequest(
            f"{len(groups)} groups for {len(answer['subjects'])} subjects: give one a subject, in their order",
            code="bad-groups",
        )
    several = isinstance(answer["subject_ids"][0], list)

    def objects(v: Any) -> list[Any]:
        return v if several else [v]

    names = ctx.store.names([s[0] if several else s for s in answer["subject_ids"]], job.get("owner", ""))
    labels = [label(names[s[0] if several else s], s[0] if several else s) for s in answer["subject_ids"]]
    png = plots.atlas(
        [np.asarray(v, float) for v in objects(answer["template_vertices"])],
        [np.asarray(c, int) for c in objects(answer["template_elements"])],
        [[np.asarray(v, float) for v in objects(s["deformed_vertices"])] for s in answer["subjects"]],
        answer["statistics"],
        labels,
        groups,
    )
    return Response(png, media_type="image/png")


@router.get("/jobs/{job_id}/overlay.png", operation_id="get_job_overlay_png", responses=PNG, response_class=Response)
def get_job_overlay_png(job: StoredJob, ctx: Context):
    """A succeeded registration at a glance: each object's source (grey), target (orange)
    and deformed source (blue); 3D shapes in three views."""
    from ..interfaces import plots

    answer = _finished_answer(job, ctx, "registration")
    registration = job_of(job)
    assert isinstance(registration, RegistrationJob)
    sources = [ctx.shapes.get(s) for s in registration.sources]
    targets = [ctx.shapes.get(t) for t in registration.targets]
    moved = answer["deformed_vertices"] if registration.several else [answer["deformed_vertices"]]
    names = ctx.store.names(registration.sources + registration.targets, job.get("owner", ""))
    first = [
        label(names[registration.sources[0]], registration.sources[0]),
        label(names[registration.targets[0]], registration.targets[0]),
    ]
    png = plots.overlay(
        [s.vertices for s in sources],
        [t.vertices for t in targets],
        [np.asarray(v, float) for v in moved],
        [s.elements for s in sources],
        [t.elements for t in targets],
        title=f"{first[0]} onto {first[1]}: J {answer['J']:.4g} after {answer['iterations']} iterations",
    )
    return Response(png, media_type="image/png")


def _finished_atlas(job: dict, ctx: AppContext) -> dict[str, Any]:
    """A succeeded atlas job's answer (409 otherwise)."""
    return _finished_answer(job, ctx, "atlas")


def _finished_answer(job: dict, ctx: AppContext, kind: str) -> dict[str, Any]:
    """A succeeded ``kind`` job's answer (409 for another kind or a job not succeeded)."""
    if job["kind"] != kind or job["status"] != "succeeded":
        raise Conflict(
            f"job {job['id']} is a {job['kind']} job, {job['status']}: this is of succeeded {kind} jobs",
            code="job-not-finished",
        )
    answer = ctx.store.job_answer(job["id"])
    if answer is None:
        raise NotFound("job", job["id"])  # deleted since it was read
    return answer


@router.get("/jobs/{job_id}/summary", operation_id="get_job_summary", response_model=MatrixSummary)
def get_job_summary(
    job: StoredJob, ctx: Context, nearest: Annotated[int, Query(ge=0, le=1000, description="neighbours a shape")] = 3
):
    """A square matrix's population statistics without deformations: the medoid, kernel PCA
    of the shapes' currents (the centred Gram matrix -1/2 C D C of the squared distances)
    and each shape's nearest others."""
    from ..compute import statistics

    m = _finished_matrix(job, ctx, square=True)
    d2 = m.squared_distances
    comp = statistics.components(statistics.gram_from_distances(d2))
    names = ctx.store.names(m.rows, job.get("owner", ""))
    refs = [{"id": s, "name": label(names[s], s)} for s in m.rows]
    return {
        "medoid": refs[statistics.medoid(d2)],
        "sums_of_squared_distances": d2.sum(axis=1).tolist(),
        "explained_variance": comp.explained_variance.tolist(),
        "eigenvalues": comp.eigenvalues.tolist(),
        "scores": comp.scores.tolist(),
        "nearest": [[refs[j] for j in row] for row in statistics.nearest(d2, nearest)],
        "labels": m.row_labels,
    }
