"""One distance and its gradients by the spectral path (the metric's method spectral):
both shapes' Fourier coefficients on one grid (``spectral``)."""

from __future__ import annotations

import time

import numpy as np

from ..domain.errors import MetricError
from ..domain.metrics import AUTO_TOLERANCE, BoundMetric, Plan, SelfTerm
from ..domain.shapes import Shape
from . import spectral, spectral_costs
from .distance_result import DistanceResult


def _prepared(
    bound: BoundMetric,
    shapes: tuple[Shape, Shape],
    originals: tuple[tuple[str, int], tuple[str, int]] | None,
    cache: spectral.SpectrumCache | None,
) -> tuple[BoundMetric, list[Plan], list[tuple[str, str]], spectral.Grid]:
    """(the metric in double, both plans, the spectra's keys, the grid) of a pair; MetricError
    where its grid does not fit."""
    concrete = bound.with_precision("double")
    plans = [concrete.plan(s) for s in shapes]
    features = max(spectral.features_of(p) for p in plans)
    why = spectral.fits(list(shapes), concrete, features=features)
    if why is not None:
        raise MetricError("method", f"method spectral does not fit this pair: {why}; use method exact")
    originals = originals or ((shapes[0].content_hash(), shapes[0].dim), (shapes[1].content_hash(), shapes[1].dim))
    keys = [(h, spectral.terms_key(bound, dim)) for h, dim in originals]
    return concrete, plans, keys, spectral.grid_for(list(shapes), concrete, cache=cache, keys=keys, features=features)


def spectral_distance(
    bound: BoundMetric,
    shapes: tuple[Shape, Shape],
    want: tuple[bool, bool],
    t0: float,
    originals: tuple[tuple[str, int], tuple[str, int]] | None = None,
    cache: spectral.SpectrumCache | None = None,
) -> DistanceResult:
    """``engine.squared_distance`` by the spectral path (the metric's method spectral): both shapes'
    coefficients on one grid, d^2 from their dot products, the bound and the NUFFT's
    estimate as a matrix entry's (``spectral.squared_distances``), and each gradient asked
    for as the field of the difference of the two spectra at the side's elements
    (``spectral.field_gradients``: d(<S,S> - 2 <S,T>)/dS = 2 d<S, S - T>/dS), taken to the
    vertices by the exact chain rule. The self-terms are the grid's. With ``cache``, the
    shapes' spectra are read from it or kept there, under ``originals`` (each shape's content
    hash and dimension as uploaded; default: the compared shapes')."""
    return _answer(bound, shapes, want, t0, _prepared(bound, shapes, originals, cache), cache)


def _answer(
    bound: BoundMetric,
    shapes: tuple[Shape, Shape],
    want: tuple[bool, bool],
    t0: float,
    prepared: tuple[BoundMetric, list[Plan], list[tuple[str, str]], spectral.Grid],
    cache: spectral.SpectrumCache | None,
) -> DistanceResult:
    """``spectral_distance`` of a ``_prepared`` pair."""
    concrete, plans, keys, grid = prepared
    spectra = spectral.spectra(lambda i: plans[i], keys, grid, cache=cache)
    d2, bounds, estimates = spectral.squared_distances(spectra[:1], grid, columns=spectra[1:])
    ss, tt = (s.energy for s in spectra)
    difference = spectra[0].vector - spectra[1].vector
    grads: list[np.ndarray | None] = [None, None]
    for side, (shape, plan_, sign) in enumerate(zip(shapes, plans, (1.0, -1.0))):
        if want[side]:
            fields = spectral.field_gradients(plan_, grid, sign * difference)
            grads[side] = shape.full_gradient(plan_.vertex_gradient([2.0 * g for g in fields]))
    terms = (
        SelfTerm(ss, bound=spectral.pair_error(grid, spectra[0], spectra[0])[0]),
        SelfTerm(tt, bound=spectral.pair_error(grid, spectra[1], spectra[1])[0]),
    )
    return DistanceResult(
        concrete.spec.with_precision(bound.spec.precision),
        float(d2[0, 0]),
        grads[0],
        grads[1],
        1000.0 * (time.perf_counter() - t0),
        terms,
        2,
        error_bound=float(bounds[0, 0]),
        precision_used="double",
        method="spectral",
        error_estimate=float(estimates[0, 0]),
    )


def spectral_if_it_pays(
    bound: BoundMetric,
    shapes: tuple[Shape, Shape],
    want: tuple[bool, bool],
    t0: float,
    originals: tuple[tuple[str, int], tuple[str, int]],
    cache: spectral.SpectrumCache | None,
    self_known: tuple[bool, bool],
) -> DistanceResult | None:
    """For precision auto's method auto: the spectral distance where the cost model
    (``spectral_costs.pair_costs``: kept coefficients and kept self-terms are free) finds it
    ``spectral_costs.MARGIN`` times cheaper than the exact sums and its bound and estimate hold
    what auto promises (AUTO_TOLERANCE of <S,S> + <T,T>); None where the exact sums are to
    run."""
    if bound.spec.spectral_refusal is not None or bound.spec.tolerance > 0:
        return None
    try:
        prepared = _prepared(bound, shapes, originals, cache)
    except MetricError:  # no grid fits the pair
        return None
    _, plans, keys, grid = prepared
    kept = spectral.kept_by(cache, keys, grid)
    sizes = (shapes[0].n_elements, shapes[1].n_elements)
    to_transform = (0 if originals[0][0] in kept else sizes[0], 0 if originals[1][0] in kept else sizes[1])
    features = max(spectral.features_of(p) for p in plans)
    exact, by_spectra = spectral_costs.pair_costs(
        sizes, features, grid, bound.spec.precision, want, to_transform, self_known
    )
    if by_spectra * spectral_costs.MARGIN >= exact:
        return None
    result = _answer(bound, shapes, want, t0, prepared, cache)
    scale = sum(result.self_energies)
    if result.error_bound + (result.error_estimate or 0.0) > AUTO_TOLERANCE * scale:
        return None
    return result
