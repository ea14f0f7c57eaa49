"""/distances: the squared distance between two stored shapes, with gradients, admitted by
cost and by the length of the device's queue; as a job when it is large."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from ..domain.errors import TooLarge
from ..domain.metrics import MetricSpec, bind
from ..jobs.distances import cached_distance, evaluations
from ..jobs.kinds import DistanceJob
from .deps import CallerDep, Context, visible_shape
from .device_queue import ClientGone
from .models import DistanceRequest, DistanceResponse, JobAccepted, job_accepted

router = APIRouter(tags=["distances"])


@router.post(
    "/distances",
    operation_id="compute_distance",
    response_model=DistanceResponse,
    responses={202: {"model": JobAccepted, "description": "with async=true: the distance runs as a job"}},
)
async def compute_distance(
    req: DistanceRequest,
    request: Request,
    ctx: Context,
    caller: CallerDep,
    as_job: Annotated[
        bool, Query(alias="async", description="run as a job (202), for distances over the limit")
    ] = False,
):
    """d^2 under the metric, from the shapes' stored representations and cached self-terms;
    only what is missing runs on the device. Over ``CURRENTS_MAX_PAIR_EVALUATIONS`` kernel
    evaluations it answers 413 unless ``async=true``, which makes it a job with the answer
    at ``/jobs/{id}/result``."""
    spec = MetricSpec.parse(req.metric)
    source, target = visible_shape(ctx, caller, req.source), visible_shape(ctx, caller, req.target)
    bound = bind(spec, source, target)  # checked here, once: nothing below checks it again
    cost = evaluations(source, target, bound)
    if as_job:
        ctx.check_jobs(caller.owner)
        ctx.check_quota()  # a job's answer is kept
        job = DistanceJob(req.source, req.target, bound, req.gradient, cost)
        return job_accepted(ctx.jobs.submit(job, owner=caller.owner))
    _admit(ctx, cost)

    def compute():
        result = cached_distance(
            ctx.store, ctx.device, req.source, source, req.target, target, bound, req.gradient, ctx.recent, ctx.spectra
        )
        ctx.counters["self_terms_computed"] += result.computed_self_terms
        ctx.counters["distances"] += 1
        # serialised here, off the event loop, as FastAPI would (the model's serialiser) but
        # without validating what the engine built: checking a gradient's rows number by
        # number costs more than the JSON itself
        body = DistanceResponse.model_construct(**result.to_dict(source=req.source, target=req.target))
        return Response(body.model_dump_json(), media_type="application/json")

    return await _on_device(ctx, request, compute)


def _admit(ctx: Context, cost: int) -> None:
    """413 for a distance over the cost limit (CURRENTS_MAX_PAIR_EVALUATIONS)."""
    limit = ctx.settings.max_pair_evaluations
    if cost > limit:
        raise TooLarge(
            f"this distance needs about {cost:.3g} kernel evaluations, more than the limit of {limit:.3g} "
            "(CURRENTS_MAX_PAIR_EVALUATIONS): run it as a job with POST /distances?async=true"
        )


async def _on_device(ctx: Context, request: Request, fn):
    """``fn()`` through the device's queue; an empty 499 when the client left meanwhile."""
    try:
        return await ctx.queue.run(request, fn)
    except ClientGone:
        ctx.counters["dropped"] += 1
        return Response(status_code=499)  # nobody reads it


@router.post(
    "/distances/gradient.png",
    operation_id="picture_distance_gradient",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "the source coloured by its gradient's norm"}},
)
async def picture_distance_gradient(req: DistanceRequest, request: Request, ctx: Context, caller: CallerDep):
    """The source shape coloured by the norm of its d^2 gradient per vertex (PNG)."""
    from ..interfaces import plots

    spec = MetricSpec.parse(req.metric)
    source, target = visible_shape(ctx, caller, req.source), visible_shape(ctx, caller, req.target)
    bound = bind(spec, source, target)
    _admit(ctx, evaluations(source, target, bound))

    def draw():
        # the page asks for the numbers first: their answer, when kept, is this one's
        r = ctx.recent.source_gradient(req.source, req.target, bound) or cached_distance(
            ctx.store, ctx.device, req.source, source, req.target, target, bound, "source", spectra=ctx.spectra
        )
        name = ctx.store.label(req.source, caller.sees) or req.source  # the caller's own name for it
        png = plots.gradient(
            source.vertices,
            source.elements,
            r.source_gradient[:, : source.dim],
            title=f"|d d^2 / d x| of {name}",
            target=(target.vertices, target.elements),
            views=3,
        )
        return Response(png, media_type="image/png")

    return await _on_device(ctx, request, draw)
