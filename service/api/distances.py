"""/distances: the squared distance between two stored shapes, with gradients."""

from __future__ import annotations

from fastapi import APIRouter

from ..compute import engine
from ..domain.metrics import MetricSpec, check_compatible, self_term_key
from .deps import Context
from .models import DistanceRequest, DistanceResponse

router = APIRouter(tags=["distances"])


@router.post("/distances", operation_id="compute_distance", response_model=DistanceResponse)
def compute_distance(req: DistanceRequest, ctx: Context):
    """d^2 under the metric, from the shapes' stored representations and cached self-terms;
    only what is missing runs on the device. A plain `def`: FastAPI runs it in its thread
    pool, so the event loop never waits for the kernels."""
    source, target = ctx.shapes.get(req.source), ctx.shapes.get(req.target)
    dim = check_compatible(source, target)
    spec = MetricSpec.parse(req.metric).for_kind(source.kind)
    ids = [req.source, req.target]
    keys = {p: [self_term_key(spec.with_precision(p), s.dim, dim) for s in (source, target)] for p in spec.precisions}
    known = {p: ctx.store.get_self_terms(ids, keys[p]) for p in spec.precisions}
    result = engine.squared_distance(source, target, spec, gradient=req.gradient, device=ctx.device,
                                     self_terms={p: tuple(k) for p, k in known.items()})  # fmt: skip
    for p, used in result.self_terms_by_precision.items():
        ctx.store.keep_self_terms(ids, keys[p], known[p], used)
    ctx.counters["self_terms_computed"] += result.computed_self_terms
    ctx.counters["distances"] += 1
    return result.to_dict(source=req.source, target=req.target)
