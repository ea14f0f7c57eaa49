"""/atlases: the deterministic atlas of stored subjects (a template and one deformation a
subject, estimated together) as a job."""

from __future__ import annotations

from fastapi import APIRouter

from ..domain.deformation import Deformation, check_length, check_noise_std, per_object
from ..domain.errors import InvalidRequest, MetricError
from ..domain.metrics import BoundMetric, MetricSpec, bind_objects
from ..domain.shapes import Shape
from ..jobs.distances import evaluations
from ..jobs.kinds import AtlasJob
from .deps import CallerDep, Context, visible_shape
from .models import AtlasRequest, JobAccepted, job_accepted
from .registrations import admit

router = APIRouter(tags=["atlases"])


def _bind(specs: list[MetricSpec], template: list[Shape], subjects: list[list[Shape]]) -> list[BoundMetric]:
    """Object k's metric bound to the template's object k and every subject's: one binding
    (kind and dimension) for all subjects, or 422 naming the first that differs."""
    first = bind_objects(specs, template, subjects[0])
    for i, subject in enumerate(subjects[1:], start=1):
        other = bind_objects(specs, template, subject)
        if [b.to_dict() for b in other] != [b.to_dict() for b in first]:
            raise InvalidRequest(
                f"subject {i}'s objects are not of the kinds and dimension of subject 0's: an atlas moves one "
                "template onto subjects alike",
                code="bad-atlas",
            )
    return first


@router.post("/atlases", operation_id="create_atlas_job", status_code=202, response_model=JobAccepted)
def create_atlas_job(req: AtlasRequest, ctx: Context, caller: CallerDep):
    """Estimate the deterministic atlas of the subjects as a job: minimise
    ``J = sum_i [sum_k D_k(phi_i(T_k), S_ik) / sigma_k^2 + p_i' K(q, q) p_i]`` over the
    template (unless frozen), the common control points (unless frozen) and every subject's
    momenta, all subjects' registrations evaluated in one batch. The job's status reports
    the iteration and J, D and the regularity; the result (``/jobs/{id}/result``) holds the
    template, control points, momenta, each subject's data term and deformed template, the
    orientation report, the history and the statistics (the momenta's principal modes, also
    at ``/jobs/{id}/modes``)."""
    several = isinstance(req.subjects[0], list)  # the model takes ids or lists, not both
    subject_ids = [list(s) if isinstance(s, list) else [s] for s in req.subjects]
    n_objects = len(subject_ids[0])
    medoid = req.template == "medoid"
    template_ids = None if medoid else (req.template if isinstance(req.template, list) else [req.template])
    if template_ids is not None and len(template_ids) != n_objects:
        raise InvalidRequest(
            f"the template has {len(template_ids)} objects and subject 0 {n_objects}: one an object",
            code="bad-atlas",
        )
    for i, s in enumerate(subject_ids):
        if len(s) != n_objects:
            raise InvalidRequest(f"subject {i} has {len(s)} objects and subject 0 {n_objects}", code="bad-atlas")
    if medoid and len(subject_ids) < 2:
        raise InvalidRequest('template "medoid" needs at least two subjects: give a template id', code="bad-atlas")
    specs = [MetricSpec.parse(m) for m in per_object(req.metric, n_objects, "metrics")]
    noise = [check_noise_std(v) for v in per_object(req.noise_std, n_objects, "noise_std values")]
    if any(s.method == "spectral" for s in specs):
        raise MetricError(
            "method",
            "method spectral applies to matrices, distances and queries so far: an atlas's data terms are exact",
        )
    subjects = [[visible_shape(ctx, caller, i) for i in s] for s in subject_ids]
    if template_ids is None:  # the largest subject stands in for the template in what is admitted
        template = max(subjects, key=lambda s: sum(o.n_vertices for o in s))
    else:
        template = [visible_shape(ctx, caller, i) for i in template_ids]
    bound = _bind(specs, template, subjects)
    fields = req.deformation.model_dump()
    if req.freeze_control_points is not None:
        fields["freeze_control_points"] = req.freeze_control_points
    deformation = Deformation.parse(fields)
    if req.sobolev_lengthscale is not None:
        check_length(req.sobolev_lengthscale, "sobolev_lengthscale", "bad-atlas")
    medoid_cost = 0
    if medoid:
        pair = max(sum(evaluations(a, b, m) for a, b, m in zip(s, s, bound)) for s in subjects)
        medoid_cost = len(subjects) * (len(subjects) - 1) // 2 * pair
    admit(ctx, template, subjects, bound, deformation, req.max_iterations, medoid_cost, what="atlas")
    ctx.check_jobs(caller.owner)
    ctx.check_quota()
    job = AtlasJob(
        subject_ids,
        template_ids,
        bound,
        deformation,
        noise,
        req.max_iterations,
        req.tolerance,
        req.freeze_template,
        req.template_gradient,
        req.sobolev_lengthscale,
        req.orient_template,
        req.store_result,
        several,
    )
    return job_accepted(ctx.jobs.submit(job, owner=caller.owner))
