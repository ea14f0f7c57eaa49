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

from .metrics import MetricSpec, check_compatible, plan
from .opencl import Device, default_device
from .shapes import Shape

GRADIENTS = ("none", "source", "both")


@dataclasses.dataclass
class SelfTerm:
    """<S, S> under one metric and, when computed, its vertex gradient d<S,S>/dx (n, dim).

    Both depend on the shape and the metric only, so callers may cache them.
    """

    energy: float
    gradient: np.ndarray | None = None

    def covers(self, need_gradient: bool) -> bool:
        return not need_gradient or self.gradient is not None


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
    cross_term: float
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


def _pair(dev: Device, ps, pt, gradient: bool):
    """sum over the plans' terms of scale * pair sum; with ``gradient`` the source's vertex
    gradient (n, dim) of that sum."""
    value, grad = 0.0, None
    for a, b in zip(ps.terms, pt.terms):
        v, g = dev.pairsum(a.kernel, a.elements.fields, b.elements.fields, gradient)
        value += a.scale * v
        if gradient:
            gv = a.scale * a.elements.vertex_gradient(g)
            grad = gv if grad is None else grad + gv
    return value, grad


def inner_product(source: Shape, target: Shape, metric, device: Device | None = None,
                  gradient: bool = False):
    """<S, T> under ``metric`` and, with ``gradient``, d<S,T>/d(source vertices) (n, dim)."""
    dim = check_compatible(source, target)
    spec = MetricSpec.parse(metric).for_kind(source.kind)
    source, target = source.embedded(dim), target.embedded(dim)
    value, grad = _pair(_device(device), plan(spec, source), plan(spec, target), gradient)
    return value, (source.full_gradient(grad) if gradient else None)


def self_term(shape: Shape, metric, device: Device | None = None, gradient: bool = False) -> SelfTerm:
    """<S, S> and, with ``gradient``, d<S,S>/dx = 2 x the one-sided pair-sum gradient."""
    p = plan(MetricSpec.parse(metric).for_kind(shape.kind), shape)
    value, grad = _pair(_device(device), p, p, gradient)
    return SelfTerm(value, 2.0 * grad if gradient else None)


def self_energy(shape: Shape, metric, device: Device | None = None) -> float:
    """<S, S> under ``metric``."""
    return self_term(shape, metric, device).energy


def squared_distance(source: Shape, target: Shape, metric, gradient: str = "source",
                     device: Device | None = None,
                     self_terms: tuple[SelfTerm | None, SelfTerm | None] = (None, None)) -> DistanceResult:
    """d^2(S, T) and its gradients.

    Parameters
    ----------
    metric : dict | MetricSpec
        The metric object of api.md (``lengthscale`` required).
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
    dim = check_compatible(source, target)
    spec = MetricSpec.parse(metric).for_kind(source.kind)
    source, target = source.embedded(dim), target.embedded(dim)
    dev = _device(device)
    ps, pt = plan(spec, source), plan(spec, target)
    want_s, want_t = gradient in ("source", "both"), gradient == "both"

    computed = 0
    ss, tt = self_terms
    if ss is None or not ss.covers(want_s):
        ss, computed = self_term(source, spec, dev, want_s), computed + 1
    if tt is None or not tt.covers(want_t):
        tt, computed = self_term(target, spec, dev, want_t), computed + 1

    cross, g_st = _pair(dev, ps, pt, want_s)
    g_s = g_t = None
    if want_s:
        g_s = source.full_gradient(ss.gradient - 2.0 * g_st)
    if want_t:
        _, g_ts = _pair(dev, pt, ps, True)
        g_t = target.full_gradient(tt.gradient - 2.0 * g_ts)
    d2 = ss.energy - 2.0 * cross + tt.energy
    return DistanceResult(spec, d2, g_s, g_t, 1000.0 * (time.perf_counter() - t0), (ss, tt), cross, computed)
