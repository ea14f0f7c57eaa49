"""One distance between two stored shapes, with the store's cached self-terms: what
``POST /distances`` and a distance job both run."""

from __future__ import annotations

from ..compute import engine
from ..compute.device import Device
from ..domain.metrics import MetricSpec, check_compatible, plan, self_term_key
from ..domain.shapes import Shape
from ..store.database import Store


def evaluations(source: Shape, target: Shape, spec: MetricSpec) -> int:
    """Kernel evaluations a distance costs at most (every sum of every term, each scale):
    the admission limit's measure."""
    dim = check_compatible(source, target)
    spec = spec.for_kind(source.kind).with_precision(spec.precisions[0])
    ps, pt = plan(spec, source.embedded(dim)), plan(spec, target.embedded(dim))
    scales = len(spec.lengthscale)
    return (
        sum((a.elements.points.shape[0] + b.elements.points.shape[0]) ** 2 for a, b in zip(ps.terms, pt.terms)) * scales
    )


def cached_distance(
    store: Store,
    device: Device,
    source_id: str,
    source: Shape,
    target_id: str,
    target: Shape,
    spec: MetricSpec,
    gradient: str,
) -> engine.DistanceResult:
    """d^2 and its gradients, from and into the store's cache of self-terms."""
    dim = check_compatible(source, target)
    spec = spec.for_kind(source.kind)
    ids = [source_id, target_id]
    keys = {p: [self_term_key(spec.with_precision(p), s.dim, dim) for s in (source, target)] for p in spec.precisions}
    known = {p: store.get_self_terms(ids, keys[p], engine.gradient_sides(gradient)) for p in spec.precisions}
    result = engine.squared_distance(
        source, target, spec, gradient=gradient, device=device, self_terms={p: tuple(k) for p, k in known.items()}
    )
    for p, used in result.self_terms_by_precision.items():
        store.keep_self_terms(ids, keys[p], known[p], used)
    return result
