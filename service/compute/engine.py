"""The engine: squared distances and their gradients between two shapes.

    d^2(S, T) = <S, S> - 2 <S, T> + <T, T>
    d d^2 / d S = 2 G(S, S) - 2 G(S, T)

with G(X, Y) the element gradient of the pair sum over X's elements (the pairings and
point kernels are symmetric, so d<S,S>/dS is twice the one-sided gradient).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ..domain.metrics import MetricSpec, Plan, SelfTerm, check_compatible, plan, squared_from
from ..domain.shapes import Shape
from .opencl import Device, default_device

GRADIENTS = ("none", "source", "both")


@dataclasses.dataclass
class DistanceResult:
    """squared_distance, distance = sqrt(max(d^2, 0)); gradients (n, input_dim) or None.

    self_terms are the <S,S> and <T,T> used; computed_self_terms how many of them ran
    on the device for this call (0 when both came from the caller).
    """

    metric: MetricSpec
    squared_distance: float
    source_gradient: np.ndarray | None
    target_gradient: np.ndarray | None
    elapsed_ms: float
    self_terms: tuple[SelfTerm, SelfTerm]
    computed_self_terms: int = 0

    @property
    def self_energies(self) -> tuple[float, float]:
        return self.self_terms[0].energy, self.self_terms[1].energy

    @property
    def distance(self) -> float:
        return math.sqrt(max(self.squared_distance, 0.0))

    def to_dict(self, source=None, target=None) -> dict:
        """The JSON answer of ``POST /distances`` (api.md)."""
        grad = lambda g: None if g is None else g.tolist()  # noqa: E731
        return {
            "source": source,
            "target": target,
            "metric": self.metric.to_dict(),
            "squared_distance": self.squared_distance,
            "distance": self.distance,
            "source_gradient": grad(self.source_gradient),
            "target_gradient": grad(self.target_gradient),
            "elapsed_ms": self.elapsed_ms,
        }


def _device(device: Device | None) -> Device:
    return device if device is not None else default_device()


def pair_sums(dev: Device, plans: list[Plan], pairs: list[tuple[int, int]], gradients=()):
    """The one way a sum is computed: for every pair (a, b) of ``plans`` (one per shape, one
    metric), <S_a, S_b> = sum over the terms of scale * E(S_a, S_b), each term's sets
    packed once and its pairs run as one batch; for the pairs listed in ``gradients`` also
    d<S_a, S_b>/d(S_a's vertices) (n_a, dim).

    Returns (values {pair: float}, gradients {pair: (n_a, dim) float64}).
    """
    pairs = list(dict.fromkeys(pairs))
    graded = [p for p in pairs if p in set(gradients)]
    plain = [p for p in pairs if p not in set(gradients)]
    per_term: dict[tuple[int, int], list[float]] = {p: [] for p in pairs}
    grads: dict[tuple[int, int], np.ndarray] = {}
    for k, first in enumerate(plans[0].terms):
        kernel = dev.kernel(first.kernel)
        packed = dev.pack([p.terms[k].elements.fields for p in plans], kernel)
        if plain:
            values, _ = dev.pair_sums(kernel, packed, np.array(plain))
            for p, v in zip(plain, values):
                per_term[p].append(float(v))
        if graded:
            values, field_grads = dev.pair_sums(kernel, packed, np.array(graded), with_grad=True)
            for p, v, g in zip(graded, values, field_grads):
                per_term[p].append(float(v))
                term = plans[p[0]].terms[k]
                gv = term.scale * term.elements.vertex_gradient(g)
                grads[p] = gv if p not in grads else grads[p] + gv
    return {p: plans[0].total(v) for p, v in per_term.items()}, grads


def _canonical(a: int, b: int, ids: list[str]) -> tuple[int, int]:
    """The orientation in which <S_a, S_b> is computed wherever it is needed: the shape of
    the smaller content id as the source, so that /distances, matrices and every other
    path sum it in the same order."""
    return (a, b) if ids[a] <= ids[b] else (b, a)


def _prepare(source: Shape, target: Shape, metric):
    dim = check_compatible(source, target)
    spec = MetricSpec.parse(metric).for_kind(source.kind)
    ids = [source.content_hash(), target.content_hash()]
    source, target = source.embedded(dim), target.embedded(dim)
    return spec, [plan(spec, source), plan(spec, target)], ids, (source, target)


def inner_product(source: Shape, target: Shape, metric, device: Device | None = None, gradient: bool = False):
    """<S, T> under ``metric`` and, with ``gradient``, d<S,T>/d(source vertices)
    (n, input_dim)."""
    spec, plans, ids, (s, _) = _prepare(source, target, metric)
    pair = _canonical(0, 1, ids)
    values, grads = pair_sums(
        _device(device), plans, [pair, (0, 1)] if gradient else [pair], [(0, 1)] if gradient else ()
    )
    return values[pair], (s.full_gradient(grads[(0, 1)]) if gradient else None)


def self_term(shape: Shape, metric, device: Device | None = None, gradient: bool = False) -> SelfTerm:
    """<S, S> and, with ``gradient``, d<S,S>/dx = 2 x the one-sided pair-sum gradient, in
    the shape's own dimension."""
    p = plan(MetricSpec.parse(metric).for_kind(shape.kind), shape)
    values, grads = pair_sums(_device(device), [p], [(0, 0)], [(0, 0)] if gradient else ())
    return SelfTerm(values[(0, 0)], 2.0 * grads[(0, 0)] if gradient else None)


def self_energy(shape: Shape, metric, device: Device | None = None) -> float:
    """<S,S> under ``metric``."""
    return self_term(shape, metric, device).energy


def squared_distance(
    source: Shape,
    target: Shape,
    metric,
    gradient: str = "source",
    device: Device | None = None,
    self_terms: tuple[SelfTerm | None, SelfTerm | None] = (None, None),
) -> DistanceResult:
    """d^2(S, T) and its gradients, as a 1 x 1 batch of the matrices' primitive.

    Parameters
    ----------
    metric : dict | MetricSpec
        The metric object (``lengthscale`` required).
    gradient : "none" | "source" | "both"
    self_terms : known <S,S> and <T,T> (from a cache, under ``metrics.self_term_key``);
        missing ones, or ones without the gradient a side needs, are computed and returned
        in the result. A planar shape against a 3D one is compared in 3D at z = 0.

    Returns
    -------
    DistanceResult
    """
    t0 = time.perf_counter()
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {', '.join(GRADIENTS)}; got {gradient!r}")
    spec, plans, ids, (source, target) = _prepare(source, target, metric)
    want = (gradient in ("source", "both"), gradient == "both")
    known = list(self_terms)
    cross = _canonical(0, 1, ids)
    pairs, graded = [cross], []
    computed = 0
    for side in (0, 1):
        if known[side] is None or not known[side].covers(want[side]):
            pairs.append((side, side))
            computed += 1
            if want[side]:
                graded.append((side, side))
    if want[0]:
        pairs.append((0, 1))
        graded.append((0, 1))
    if want[1]:
        pairs.append((1, 0))
        graded.append((1, 0))
    values, grads = pair_sums(_device(device), plans, pairs, graded)
    terms = []
    for side in (0, 1):
        if (side, side) in values:
            g = grads.get((side, side))
            terms.append(SelfTerm(values[(side, side)], None if g is None else 2.0 * g))
        else:
            terms.append(known[side])
    shapes = (source, target)
    out = [None, None]
    for side, pair in ((0, (0, 1)), (1, (1, 0))):
        if want[side]:
            out[side] = shapes[side].full_gradient(terms[side].gradient - 2.0 * grads[pair])
    d2 = squared_from(terms[0].energy, terms[1].energy, values[cross])
    return DistanceResult(spec, d2, out[0], out[1], 1000.0 * (time.perf_counter() - t0), tuple(terms), computed)
