"""/matrices: distance-matrix jobs (their status, results and pictures are at /jobs: ``api.jobs``)."""

from __future__ import annotations

import dataclasses

from fastapi import APIRouter

from ..compute.matrix import check_method
from ..compute.pair_kernel import range_precision
from ..domain.errors import InvalidRequest, NotFound, TooLarge
from ..domain.metrics import MetricSpec, bind_matrix
from ..jobs.kinds import MatrixJob
from .context import AppContext
from .deps import CallerDep, Context
from .models import JobAccepted, MatrixRequest, job_accepted

router = APIRouter(tags=["matrices"])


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
    bound = bind_matrix(spec, [(r["kind"], r["dim"]) for r in records])
    # numbers no precision holds: 422 now, as /distances answers (auto with coordinates single
    # cannot square runs in double)
    outlines = ctx.store.outlines([r["id"] for r in records], ctx.shapes.get)
    gone = [r["id"] for r in records if r["id"] not in outlines]
    if gone:  # deleted since it was checked
        raise NotFound("shape", gone[0])
    described = [outlines[r["id"]] for r in records]
    spec = range_precision(described, bound.spec)
    check_method(described, bound)
    job = MatrixJob(rows, req.columns, dataclasses.replace(bound, spec=spec), ctx.jobs.tile_evaluations)
    return job_accepted(ctx.jobs.submit(job, owner=caller.owner))
