"""/queries: the stored shapes nearest to one, under a metric, computed as one row of a
matrix (the exact sums or the spectral path, as the metric's method and the cost model
choose), admitted by cost like a distance."""

from __future__ import annotations

import dataclasses
import math

from fastapi import APIRouter, Request
from fastapi.responses import Response

from ..compute.matrix import check_method, choose_method, solve_matrix
from ..compute.pair_kernel import range_precision
from ..domain.errors import InvalidRequest, NotFound, TooLarge
from ..domain.metrics import MetricSpec, bind_matrix
from ..domain.results import label
from .deps import CallerDep, Context, visible_shape
from .distances import _on_device
from .matrices import _check_ids
from .models import QueryRequest, QueryResponse

router = APIRouter(tags=["queries"])


@router.post("/queries", operation_id="query_nearest", response_model=QueryResponse)
async def query_nearest(req: QueryRequest, request: Request, ctx: Context, caller: CallerDep):
    """The ``k`` stored shapes nearest to ``shape`` under the metric, ascending, the shape
    itself left out; ``among`` "all": every shape of its kind the caller sees. Exact sums
    over ``CURRENTS_MAX_PAIR_EVALUATIONS`` kernel evaluations in all answer 413 (a matrix
    job with ``columns`` computes them)."""
    spec = MetricSpec.parse(req.metric)
    query = visible_shape(ctx, caller, req.shape)
    among = ctx.store.shape_ids(caller.sees) if req.among == "all" else list(dict.fromkeys(req.among))
    among = [sid for sid in among if sid != req.shape]
    if not among:
        raise InvalidRequest("there is no other shape to compare with", code="empty-query")
    records = _check_ids(ctx, among, "among", caller.sees)
    if req.among == "all":  # every shape of the query's kind (a list of ids of another kind: 422)
        records = [r for r in records if r["kind"] == query.kind]
        among = [r["id"] for r in records]
        if not among:
            raise InvalidRequest(f"no other {query.kind} is stored to compare with", code="empty-query")
    bound = bind_matrix(spec, [(query.kind, query.dim)] + [(r["kind"], r["dim"]) for r in records])
    # outlines: a shape is read only where its coefficients are not kept or the sums are exact
    outlines = ctx.store.outlines(among, ctx.shapes.get)
    gone = [sid for sid in among if sid not in outlines]
    if gone:  # deleted since it was checked
        raise NotFound("shape", gone[0])
    shapes = [outlines[sid] for sid in among]
    spec = range_precision([query, *shapes], bound.spec)
    bound = dataclasses.replace(bound, spec=spec)
    check_method([query, *shapes], bound)
    if choose_method([query], shapes, bound, ctx.spectra) == "exact":
        cost = sum(query.n_elements * s.n_elements for s in shapes)
        limit = ctx.settings.max_pair_evaluations
        if cost > limit:
            raise TooLarge(
                f"these {len(shapes)} distances need about {cost:.3g} kernel evaluations, more than the limit of "
                f"{limit:.3g} (CURRENTS_MAX_PAIR_EVALUATIONS): compute them as a matrix job (POST /matrices "
                "with columns)"
            )

    def compute():
        answer = solve_matrix([query], shapes, bound, ctx.device, cache=ctx.spectra)
        names = ctx.store.names(among, caller.owner)
        order = sorted(range(len(among)), key=lambda j: (answer.squared_distances[0, j], among[j]))[: req.k]
        estimates = answer.error_estimates
        body = QueryResponse(
            shape=req.shape,
            metric=spec.to_dict(),
            method=answer.method,
            results=[
                {
                    "id": among[j],
                    "name": label(names[among[j]], among[j]),
                    "squared_distance": float(answer.squared_distances[0, j]),
                    "error_bound": float(answer.error_bounds[0, j]),
                    "error_estimate": None if estimates is None else float(estimates[0, j]),
                }
                for j in order
                if math.isfinite(answer.squared_distances[0, j])
            ],
        )
        return Response(body.model_dump_json(), media_type="application/json")

    return await _on_device(ctx, request, compute)
