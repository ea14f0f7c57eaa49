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
class DistanceResult:
    """squared_distance, distance = sqrt(max(d^2, 0)); gradients (n, input_dim) or None."""

    metric: MetricSpec
    squared_distance: float
    source_gradient: np.ndarray | None
    target_gradient: np.ndarray | None
    elapsed_ms: float
    self_energies: tuple[float, float]
    cross_term: float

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


def inner_product(source: Shape, target: Shape, metric, device: Device | None = None,
                  gradient: bool = False):
    """<S, T> under ``metric`` and, with ``gradient``, d<S,T>/d(source vertices) (n, dim)."""
    spec = MetricSpec.parse(metric)
    check_compatible(source, target)
    ps, pt = plan(spec, source), plan(spec, target)
    value, g = _device(device).pairsum(ps.kernel, ps.elements.fields, pt.elements.fields, gradient)
    if not gradient:
        return ps.scale * value, None
    return ps.scale * value, ps.scale * ps.elements.vertex_gradient(g)


def self_energy(shape: Shape, metric, device: Device | None = None) -> float:
    """<S, S> under ``metric``."""
    return inner_product(shape, shape, metric, device)[0]


def squared_distance(source: Shape, target: Shape, metric, gradient: str = "source",
                     device: Device | None = None,
                     self_energies: tuple[float | None, float | None] = (None, None)) -> DistanceResult:
    """d^2(S, T) and its gradients.

    Parameters
    ----------
    metric : dict | MetricSpec
        The metric object of api.md (``lengthscale`` required).
    gradient : "none" | "source" | "both"
    self_energies : known <S,S> and <T,T> (from a cache); None entries are computed.
        Ignored for a side whose gradient is wanted: its self-term is computed anyway.

    Returns
    -------
    DistanceResult
    """
    t0 = time.perf_counter()
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {', '.join(GRADIENTS)}; got {gradient!r}")
    spec = MetricSpec.parse(metric)
    check_compatible(source, target)
    dev = _device(device)
    ps, pt = plan(spec, source), plan(spec, target)
    fs, ft = ps.elements.fields, pt.elements.fields
    kern, c = ps.kernel, ps.scale
    want_s, want_t = gradient in ("source", "both"), gradient == "both"

    e_ss, e_tt = self_energies
    g_s = g_t = None
    cross, g_st = dev.pairsum(kern, fs, ft, want_s)
    if want_s:
        e_ss_raw, g_ss = dev.pairsum(kern, fs, fs, True)
        e_ss = c * e_ss_raw
        g_s = source.full_gradient(c * ps.elements.vertex_gradient(2.0 * g_ss - 2.0 * g_st))
    elif e_ss is None:
        e_ss = c * dev.pairsum(kern, fs, fs)[0]
    if want_t:
        e_tt_raw, g_tt = dev.pairsum(kern, ft, ft, True)
        e_tt = c * e_tt_raw
        _, g_ts = dev.pairsum(kern, ft, fs, True)
        g_t = target.full_gradient(c * pt.elements.vertex_gradient(2.0 * g_tt - 2.0 * g_ts))
    elif e_tt is None:
        e_tt = c * dev.pairsum(kern, ft, ft)[0]
    cross *= c
    d2 = e_ss - 2.0 * cross + e_tt
    return DistanceResult(spec, d2, g_s, g_t, 1000.0 * (time.perf_counter() - t0), (e_ss, e_tt), cross)
