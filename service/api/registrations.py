"""/registrations: deform a stored shape onto another (LDDMM on control points) as a job."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

from ..compute.lddmm import footprint  # (compute.registration imports scipy: not at start-up)
from ..domain.deformation import Deformation, check_noise_std
from ..domain.errors import TooLarge
from ..domain.metric_schema import Metric
from ..domain.metrics import BoundMetric, MetricSpec, bind
from ..jobs.distances import evaluations
from ..jobs.kinds import RegistrationJob
from .deps import CallerDep, Context, visible_shape
from .models import METRIC_DOC, METRIC_EXAMPLE, JobAccepted, job_accepted

router = APIRouter(tags=["registrations"])


class DeformationModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    lengthscale: float = Field(
        ...,
        gt=0,
        description="l_V of K(x, y) = exp(-|x - y|^2 / (2 l_V^2)) (Deformetrica's kernel width is sqrt(2) l_V)",
    )
    control_points: Literal["grid"] | list[list[float]] = Field(
        "grid", description='"grid": a regular grid over the source\'s bounding box; or the points (n, d)'
    )
    spacing: float | None = Field(None, gt=0, description="of the grid; default sqrt(2) l_V")
    time_points: int = Field(20, ge=2, le=1000, description="of the shooting over [0, 1] (midpoint rule)")
    freeze_control_points: bool = Field(False, description="optimise the momenta only")


REGISTRATION_EXAMPLE: dict[str, Any] = {
    "source": "SOURCE_ID",
    "target": "TARGET_ID",
    "metric": {"metric": "currents", "lengthscale": 21.2},
    "deformation": {"lengthscale": 28.3},
    "noise_std": 0.01,
    "max_iterations": 100,
}


class RegistrationRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [REGISTRATION_EXAMPLE]})
    source: str = Field(description="id of the stored shape to deform")
    target: str = Field(description="id of a stored shape of the same kind")
    metric: Metric = Field(..., description=METRIC_DOC + "; its d^2 is the data term D", examples=[METRIC_EXAMPLE])
    deformation: DeformationModel
    noise_std: float = Field(1.0, gt=0, description="sigma of J = D / sigma^2 + p0' K(q0, q0) p0")
    max_iterations: int = Field(100, ge=1, le=100_000, description="of L-BFGS")
    tolerance: float = Field(
        1e-4,
        ge=0,
        lt=1,
        description="stop when J decreases by less than this, relatively "
        "(Deformetrica's default convergence tolerance)",
    )
    store_result: bool = Field(False, description="store the deformed source as a shape (its id in the result)")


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
