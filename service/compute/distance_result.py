"""What one distance answers: d^2, its gradients, the self-terms it used and the bounds and
estimates on its error, as the engine (exact sums) and the spectral path give it."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..domain.metrics import MetricSpec, SelfTerm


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
    error_bound: float = 0.0  # |squared_distance - exact| <= error_bound (float rounding)
    # per gradient (or None): every row's |gradient - exact| <= it, beyond float rounding
    gradient_error_bounds: tuple[float | None, float | None] = (None, None)
    precision_used: str = "single"
    self_terms_by_precision: dict[str, tuple[SelfTerm, SelfTerm]] = dataclasses.field(default_factory=dict)
    method: str = "exact"  # or "spectral": from Fourier coefficients (spectral.py)
    error_estimate: float | None = None  # spectral: the NUFFT's estimated error of squared_distance

    @property
    def self_energies(self) -> tuple[float, float]:
        return self.self_terms[0].energy, self.self_terms[1].energy

    @property
    def distance(self) -> float:
        return math.sqrt(max(self.squared_distance, 0.0))

    def to_dict(self, source: str | None = None, target: str | None = None) -> dict[str, Any]:
        """The JSON answer of ``POST /distances`` (api.md)."""

        def grad(g: np.ndarray | None) -> list[Any] | None:
            return None if g is None else list(g.tolist())

        return {
            "source": source,
            "target": target,
            "metric": self.metric.to_dict(),
            "squared_distance": self.squared_distance,
            "distance": self.distance,
            "source_gradient": grad(self.source_gradient),
            "target_gradient": grad(self.target_gradient),
            "error_bound": self.error_bound,
            "source_gradient_error_bound": self.gradient_error_bounds[0],
            "target_gradient_error_bound": self.gradient_error_bounds[1],
            "precision_used": self.precision_used,
            "method": self.method,
            "error_estimate": self.error_estimate,
            "elapsed_ms": self.elapsed_ms,
        }
