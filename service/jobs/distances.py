"""One distance between two stored shapes, with the store's cached self-terms: what
``POST /distances`` and a distance job both run, under a metric bound to the pair once
(``metrics.bind``) where the request was validated."""

from __future__ import annotations

from ..compute import engine
from ..compute.device import Device
from ..domain.metrics import BoundMetric
from ..domain.shapes import Shape
from ..store.database import Store


def evaluations(source: Shape, target: Shape, bound: BoundMetric) -> int:
    """Kernel evaluations a distance costs at most (every sum of every term, each scale):
    the admission limit's measure."""
    first = bound.with_precision(bound.precisions[0])
    ps, pt = first.plan(source.embedded(bound.dim)), first.plan(target.embedded(bound.dim))
    scales = len(bound.spec.lengthscale)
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
    bound: BoundMetric,
    gradient: str,
) -> engine.DistanceResult:
    """d^2 and its gradients, from and into the store's cache of self-terms."""
    ids = [source_id, target_id]
    keys = {p: [bound.with_precision(p).self_term_key(s.dim) for s in (source, target)] for p in bound.precisions}
    known = {p: store.get_self_terms(ids, keys[p], engine.gradient_sides(gradient)) for p in bound.precisions}
    result = engine.squared_distance(
        source, target, bound, gradient=gradient, device=device, self_terms={p: tuple(k) for p, k in known.items()}
    )
    for p, used in result.self_terms_by_precision.items():
        store.keep_self_terms(ids, keys[p], known[p], used)
    return result
