"""/registrations: deform a stored shape onto another (LDDMM on control points) as a job."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter

from ..compute.lddmm import footprint  # (compute.registration imports scipy: not at start-up)
from ..domain.deformation import Deformation, check_noise_std, per_object
from ..domain.errors import InvalidRequest, MetricError, TooLarge
from ..domain.metrics import BoundMetric, MetricSpec, bind_objects
from ..domain.shapes import Shape
from ..jobs.distances import evaluations
from ..jobs.kinds import RegistrationJob
from .context import AppContext
from .deps import CallerDep, Context, visible_shape
from .models import JobAccepted, RegistrationRequest, job_accepted

router = APIRouter(tags=["registrations"])


def admit(
    ctx: AppContext,
    sources: list[Shape],
    target_sets: list[list[Shape]],
    bound: list[BoundMetric],
    deformation: Deformation,
    max_iterations: int,
    extra_evaluations: int = 0,
    what: str = "registration",
) -> None:
    """422 for control points that cannot be (too many, of another dimension), 413 for
    registrations of ``sources`` onto each of ``target_sets`` (a registration: one set; an
    atlas: a set a subject, run as one batch) whose estimated memory or work (with
    ``extra_evaluations``) is over the settings' limits: counted from the sizes (every
    object's), before any grid or kernel is built."""
    dim = bound[0].dim
    vertices = np.concatenate([s.embedded(dim).vertices for s in sources])
    n = deformation.count_points(vertices)
    if deformation.control_points != "grid":
        deformation.initial_points(vertices)  # given points of another dimension: 422 now
    n_vertices = len(vertices)
    estimates = [
        footprint(
            n,
            n_vertices,
            dim,
            deformation.time_points,
            max_iterations,
            sum(evaluations(s, t, b) for s, t, b in zip(sources, targets, bound)),
        )
        for targets in target_sets
    ]
    mb, limit_mb = sum(e.bytes for e in estimates) / 2**20, ctx.settings.max_registration_mb
    if mb > limit_mb:
        raise TooLarge(
            f"this {what} ({n} control points, {n_vertices} vertices, {deformation.time_points} time points"
            f"{'' if len(target_sets) == 1 else f', {len(target_sets)} subjects'}) needs about {mb:,.0f} MiB, "
            f"more than the limit of {limit_mb:g} MiB (CURRENTS_MAX_REGISTRATION_MB): raise the spacing or give "
            "fewer control points",
            estimate_mb=round(mb, 1),
        )
    work = sum(e.evaluations for e in estimates) + extra_evaluations
    limit = ctx.settings.max_registration_evaluations
    if work > limit:
        raise TooLarge(
            f"this {what} needs about {work:.3g} kernel evaluations in "
            f"{max_iterations} iterations, more than the limit of {limit:.3g} "
            "(CURRENTS_MAX_REGISTRATION_EVALUATIONS): fewer iterations, time points or control points",
            estimate_evaluations=work,
        )


@router.post("/registrations", operation_id="create_registration_job", status_code=202, response_model=JobAccepted)
def create_registration_job(req: RegistrationRequest, ctx: Context, caller: CallerDep):
    """Register the source onto the target as a job: LDDMM on control points, the data term
    any metric of the service, J minimised by L-BFGS with its exact gradient. The job's
    status reports the iteration and J, D and the regularity; the result is at
    ``/jobs/{id}/result``: J, data_term, regularity, control_points, momenta,
    deformed_vertices (the flowed source in upload order), history (J, data_term and
    regularity per iteration), iterations, evaluations, converged, message, elapsed_s, and
    with store_result the deformed shape's shape_id. Several objects (``source`` and
    ``target`` lists of equal length): one deformation moves them all, and
    ``deformed_vertices``, ``shape_id`` and ``data_terms`` have one entry an object."""
    several = isinstance(req.source, list) or isinstance(req.target, list)
    source_ids = req.source if isinstance(req.source, list) else [req.source]
    target_ids = req.target if isinstance(req.target, list) else [req.target]
    if len(source_ids) != len(target_ids):
        raise InvalidRequest(
            f"{len(source_ids)} sources and {len(target_ids)} targets: a registration moves object k onto "
            "object k, so give as many of each",
            code="bad-registration",
        )
    n = len(source_ids)
    specs = [MetricSpec.parse(m) for m in per_object(req.metric, n, "metrics")]
    noise = [float(v) for v in per_object(req.noise_std, n, "noise_std values")]
    sources = [visible_shape(ctx, caller, i) for i in source_ids]
    targets = [visible_shape(ctx, caller, i) for i in target_ids]
    bound = bind_objects(specs, sources, targets)  # checked here, once, as the deformation below
    if any(b.spec.method == "spectral" for b in bound):
        raise MetricError(
            "method",
            "method spectral applies to matrices, distances and queries so far: a registration's data term is exact",
        )
    deformation = Deformation.parse(req.deformation.model_dump())
    for sigma in noise:
        check_noise_std(sigma)
    admit(ctx, sources, [targets], bound, deformation, req.max_iterations)
    ctx.check_jobs(caller.owner)
    ctx.check_quota()  # its result (and the stored deformed shapes) is kept
    job = RegistrationJob(
        source_ids,
        target_ids,
        bound,
        deformation,
        noise,
        req.max_iterations,
        req.tolerance,
        req.store_result,
        several,
    )
    return job_accepted(ctx.jobs.submit(job, owner=caller.owner))
