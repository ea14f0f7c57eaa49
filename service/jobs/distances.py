"""One distance between two stored shapes, with the store's cached self-terms: what
``POST /distances`` and a distance job both run, under a metric bound to the pair once
(``metrics.bind``) where the request was validated."""

from __future__ import annotations

import collections
import threading

from ..compute import engine
from ..compute.device import Device
from ..compute.spectral import SpectrumCache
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


class RecentDistances:
    """The last few answers, by (source id, target id, bound metric, gradient): the page asks
    for a distance and then for its gradient's picture, which is the same computation. Ids
    are content hashes, so an answer is the same whoever asks (visibility is checked before).
    Answers with more than ``max_values`` gradient numbers are not kept."""

    def __init__(self, size: int = 8, max_values: int = 2_000_000):
        self.size, self.max_values = size, max_values
        self._items: collections.OrderedDict[tuple, engine.DistanceResult] = collections.OrderedDict()
        self._lock = threading.Lock()

    def source_gradient(self, source_id: str, target_id: str, bound: BoundMetric) -> engine.DistanceResult | None:
        """A kept answer of the pair with the source's gradient, if any."""
        with self._lock:
            for gradient in ("source", "both"):
                hit = self._items.get((source_id, target_id, bound, gradient))
                if hit is not None:
                    return hit
            return None

    def keep(self, key: tuple, result: engine.DistanceResult) -> None:
        grads = (result.source_gradient, result.target_gradient)
        if sum(0 if g is None else g.size for g in grads) > self.max_values:
            return
        with self._lock:
            self._items[key] = result
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)


def cached_distance(
    store: Store,
    device: Device,
    source_id: str,
    source: Shape,
    target_id: str,
    target: Shape,
    bound: BoundMetric,
    gradient: str,
    recent: RecentDistances | None = None,
    spectra: SpectrumCache | None = None,
) -> engine.DistanceResult:
    """d^2 and its gradients, from and into the store's cache of self-terms; kept in
    ``recent`` when given (which it does not read: a request computes its answer); the
    spectral path's coefficients from and into ``spectra``. Under method auto, the spectral
    path where the cost model finds it cheaper (``engine.spectral_where_it_pays``)."""
    ids = [source_id, target_id]
    keys = {p: [bound.with_precision(p).self_term_key(s.dim) for s in (source, target)] for p in bound.precisions}
    known = {p: store.get_self_terms(ids, keys[p], engine.gradient_sides(gradient)) for p in bound.precisions}
    first = known[bound.precisions[0]]
    by_spectra = engine.spectral_where_it_pays(
        source, target, bound, gradient, spectra, (first[0] is not None, first[1] is not None)
    )
    if by_spectra is not None:
        if recent is not None:
            recent.keep((source_id, target_id, bound, gradient), by_spectra)
        return by_spectra
    result = engine.squared_distance(
        source,
        target,
        bound,
        gradient=gradient,
        device=device,
        self_terms={p: tuple(k) for p, k in known.items()},
        spectra=spectra,
    )
    for p, used in result.self_terms_by_precision.items():
        store.keep_self_terms(ids, keys[p], known[p], used)
    if recent is not None:
        recent.keep((source_id, target_id, bound, gradient), result)
    return result
