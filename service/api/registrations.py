"""/registrations: deform a stored shape onto another (LDDMM on control points) as a job."""

from __future__ import annotations

from fastapi import APIRouter

from ..compute.lddmm import footprint  # (compute.registration imports scipy: not at start-up)
from ..domain.deformation import Deformation, check_noise_std
from ..domain.errors import TooLarge
from ..domain.metrics import BoundMetric, MetricSpec, bind
from ..jobs.distances import evaluations
from ..jobs.kinds import RegistrationJob
from .deps import CallerDep, Context, visible_shape
from .models import JobAccepted, RegistrationRequest, job_accepted

router = APIRouter(tags=["registrations"])


def _admit(ctx, source, target, bound: BoundMetric, deformation: Deformation, max_iterations: int) -> None:
    """422 for control points that cannot be (too many, of another dimension), 413 for a
    registration whose estimated memory or work is over the settings' limits: counted from
    the sizes, before any grid or kernel is built."""
    dim = bound.dim
    vertices = source.embedded(dim).vertices
    n = deformation.count_points(vertices)
    if deformation.control_points != "grid":
        deformation.initial_points(vertices)  # given points of another dimension: 422 now
    est = footprint(
        n, source.n_vertices, dim, deformation.time_points, max_iterations, evaluations(source, target, bound)
    )
    mb, limit_mb = est.bytes / 2**20, ctx.settings.max_registration_mb
    if mb > limit_mb:
        raise TooLarge(
            f"this registration ({n} control points, {source.n_vertices} vertices, "
            f"{deformation.time_points} time points) needs about {mb:,.0f} MiB, more than the limit of "
            f"{limit_mb:g} MiB (CURRENTS_MAX_REGISTRATION_MB): raise the spacing or give fewer "
            "control points",
            estimate_mb=round(mb, 1),
        )
    limit = ctx.settings.max_registration_evaluations
    if est.evaluations > limit:
        raise TooLarge(
            f"this registration needs about {est.evaluations:.3g} kernel evaluations in "
            f"{max_iterations} iterations, more than the limit of {limit:.3g} "
            "(CURRENTS_MAX_REGISTRATION_EVALUATIONS): fewer iterations, time points or control points",
            estimate_evaluations=est.evaluations,
        )


@router.post("/registrations", operation_id="create_registration_job", status_code=202, response_model=JobAccepted)
def create_registration_job(req: RegistrationRequest, ctx: Context, caller: CallerDep):
    """Register the source onto the target as a job: LDDMM on control points, the data term
    any metric of the service, J minimised by L-BFGS with its exact gradient. The job's
    status reports the iteration and J, D and the regularity; the result is at
    ``/jobs/{id}/result``: J, data_term, regularity, control_points, momenta,
    deformed_vertices (the flowed source in upload order), history (J, data_term and
    regularity per iteration), iterations, evaluations, converged, message, elapsed_s, and
    with store_result the deformed shape's shape_id."""
    spec = MetricSpec.parse(req.metric)
    source, target = visible_shape(ctx, caller, req.source), visible_shape(ctx, caller, req.target)
    bound = bind(spec, source, target)  # checked here, once, as the deformation below
    deformation = Deformation.parse(req.deformation.model_dump())
    check_noise_std(req.noise_std)
    _admit(ctx, source, target, bound, deformation, req.max_iterations)
    ctx.check_jobs(caller.owner)
    ctx.check_quota()  # its result (and a stored deformed shape) is kept
    job = RegistrationJob(
        req.source,
        req.target,
        bound,
        deformation,
        req.noise_std,
        req.max_iterations,
        req.tolerance,
        req.store_result,
    )
    return job_accepted(ctx.jobs.submit(job, owner=caller.owner))
