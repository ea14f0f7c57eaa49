"""The engine: squared distances and their gradients between two shapes.

    d^2(S, T) = <S, S> - 2 <S, T> + <T, T>
    d d^2 / d S = 2 G(S, S) - 2 G(S, T)

with G(X, Y) the element gradient of the pair sum over X's elements (the pairings and
point kernels are symmetric, so d<S,S>/dS is twice the one-sided gradient). The two are
combined on the elements and taken to the vertices in one chain rule (``Plan.vertex_gradient``),
so a self-term keeps, and a cache holds, its gradient on its elements.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import numpy as np

from ..domain.errors import MetricError, OutOfRange
from ..domain.metrics import (
    AUTO_TOLERANCE,
    EPS64,
    GRADIENTS,
    BoundMetric,
    MetricSpec,
    Plan,
    SelfTerm,
    bind,
    bind_one,
    needs_double,
    squared_bound,
    squared_from,
)
from ..domain.shapes import Shape
from . import truncation
from .device import Device, default_device
from .distance_result import DistanceResult as DistanceResult
from .packing import Packed
from .spectral import SpectrumCache
from .spectral_distance import spectral_distance, spectral_if_it_pays

Pair = tuple[int, int]  # (a, b): <S_a, S_b>, indices into a call's shapes
T = TypeVar("T")


def gradient_sides(gradient: str) -> tuple[bool, bool]:
    """Whether ``gradient`` (one of GRADIENTS) asks for the source's and the target's."""
    return gradient in ("source", "both"), gradient == "both"


def _device(device: Device | None) -> Device:
    return device if device is not None else default_device()


@dataclasses.dataclass
class PairSums:
    """Sums <S_a, S_b> by pair (a, b): values, bounds (rounding and what was left out), the
    part of the bounds that is what was left out, gradients with respect to S_a's elements,
    one (m_k, p + a) array per metric term (the vertices': ``Plan.vertex_gradient``), and
    bounds on the norms of what was left out of the vertex gradient's rows (n_a,) (absent:
    nothing), and the budgets they were truncated with (absent: summed whole)."""

    values: dict[Pair, float] = dataclasses.field(default_factory=dict)
    bounds: dict[Pair, float] = dataclasses.field(default_factory=dict)
    skipped: dict[Pair, float] = dataclasses.field(default_factory=dict)
    grads: dict[Pair, list[np.ndarray]] = dataclasses.field(default_factory=dict)
    grad_bounds: dict[Pair, np.ndarray] = dataclasses.field(default_factory=dict)
    budgets: dict[Pair, float] = dataclasses.field(default_factory=dict)

    def update(self, other: PairSums, pairs: Iterable[Pair] | None = None) -> None:
        """Take ``other``'s sums of ``pairs`` (all of its pairs by default) instead of these."""
        for p in other.values if pairs is None else pairs:
            for f in dataclasses.fields(self):
                _take(getattr(self, f.name), getattr(other, f.name), p)

    def add(self, more: PairSums, pairs: Iterable[Pair]) -> None:
        """Add ``more``, the sums of what smaller budgets add to these ``pairs``' sums
        (``kept_budgets``): values and gradients add up; the bounds are the rounding of both
        and what the smaller budgets left out."""
        for p in pairs:
            self.values[p] += more.values[p]
            self.bounds[p] = self.bounds[p] - self.skipped[p] + more.bounds[p]
            self.skipped[p] = more.skipped[p]
            if p in more.grads:
                self.grads[p] = [g + h for g, h in zip(self.grads[p], more.grads[p])]
            _take(self.grad_bounds, more.grad_bounds, p)
            _take(self.budgets, more.budgets, p)


def _take(mine: dict[Pair, Any], theirs: dict[Pair, Any], key: Pair) -> None:
    mine.pop(key, None)
    if key in theirs:
        mine[key] = theirs[key]


def pair_sums(
    dev: Device,
    plans: list[Plan],
    pairs: list[Pair],
    gradients: Iterable[Pair] = (),
    budgets: dict[Pair, float] | None = None,
    packs: dict[int, Packed] | None = None,
    kept_budgets: dict[Pair, float] | None = None,
) -> PairSums:
    """The one way a sum is computed: for every pair (a, b) of ``plans`` (one per shape, one
    metric, one precision), <S_a, S_b> = sum over the terms of scale * E(S_a, S_b), each
    term's sets packed once and its pairs run as one batch, with a bound on its rounding;
    for the pairs listed in ``gradients`` also its gradient on S_a's elements (``PairSums``).
    ``budgets`` {pair: float} (a metric's tolerance, see truncation.py): how much each sum
    may leave out (0: whole); the bound then includes what was left out, and a gradient's
    rows get bounds on what was left out of them. ``kept_budgets`` {pair: float}: the
    budgets of earlier sums of these pairs, whose pairs of elements are left out (what the
    smaller budgets add to them, for ``PairSums.add``). ``packs`` {term: Packed}: the terms'
    packed sets, kept there for the next call on the same plans.
    """
    pairs = list(dict.fromkeys(pairs))
    wanted = set(gradients)
    graded = np.array([p in wanted for p in pairs], bool)
    per_term: dict[tuple[int, int], list[float]] = {p: [] for p in pairs}
    per_bound: dict[tuple[int, int], list[float]] = {p: [] for p in pairs}
    per_skip: dict[tuple[int, int], list[float]] = {p: [] for p in pairs}
    out = PairSums()

    def shares(by_pair: dict[Pair, float] | None) -> list[np.ndarray] | None:  # each term's share of each pair's budget
        if by_pair is None or not pairs:
            return None
        return truncation.term_budgets(plans[0], np.array([by_pair[p] for p in pairs]))

    cuts, kept = shares(budgets), shares(kept_budgets)
    for k, first in enumerate(plans[0].terms):
        kernel = dev.kernel(first.kernel)
        packed = None if packs is None else packs.get(k)
        if packed is None:
            elements = [p.terms[k].elements for p in plans]
            packed = dev.pack([e.fields for e in elements], kernel, [e.memo for e in elements])
            if packs is not None:
                packs[k] = packed
        if not pairs:
            continue
        # one launch for the pairs with gradients and those without (the same bits as apart)
        cut = None if cuts is None else cuts[k]
        sums = dev.pair_sums(
            kernel, packed, np.array(pairs), graded, budgets=cut, kept_budgets=None if kept is None else kept[k]
        )
        for n, p in enumerate(pairs):
            per_term[p].append(float(sums.values[n]))
            per_bound[p].append(float(sums.bounds[n]))
            per_skip[p].append(float(sums.skipped[n]))
            if graded[n] and sums.grads is not None and sums.grad_bounds is not None:
                term = plans[p[0]].terms[k]
                g, gb = sums.grads[n], sums.grad_bounds[n]
                assert g is not None and gb is not None  # a graded pair's
                out.grads.setdefault(p, []).append(g)  # term k's
                if cut is not None and gb.any():
                    bv = abs(term.scale) * term.elements.vertex_gradient_bound(gb)
                    out.grad_bounds[p] = bv if p not in out.grad_bounds else out.grad_bounds[p] + bv
    total = plans[0].total
    out.values = {p: total(v) for p, v in per_term.items()}
    out.bounds = {p: total(b) + 2.0 * EPS64 * abs(out.values[p]) for p, b in per_bound.items()}
    out.skipped = {p: total(b) for p, b in per_skip.items()}
    if budgets is not None:
        out.budgets = {p: budgets[p] for p in pairs}
    return out


def _canonical(a: int, b: int, ids: list[str]) -> tuple[int, int]:
    """The orientation in which <S_a, S_b> is computed wherever it is needed: the shape of
    the smaller content id as the source, so that /distances, matrices and every other
    path sum it in the same order; for two shapes of the same geometry, <S_a, S_a> (a
    self-term is summed over half its block pairs: d^2 is then 0 to the bit)."""
    if ids[a] == ids[b]:
        return (a, a)
    return (a, b) if ids[a] < ids[b] else (b, a)


def _prepare(
    source: Shape, target: Shape, metric: dict[str, Any] | MetricSpec | BoundMetric, source_first: bool = False
) -> tuple[BoundMetric, list[str], tuple[Shape, Shape]]:
    """(the metric bound to the pair, their content ids, the pair in its dimension): a
    ``BoundMetric`` is taken as it is, anything else is bound (checked) here. A source-first
    sum's ids are ``_first_ids``'."""
    bound = bind(metric, source, target)
    ids = _first_ids(source, target) if source_first else [source.content_hash(), target.content_hash()]
    return bound, ids, (source.embedded(bound.dim), target.embedded(bound.dim))


def _in_precisions(bound: BoundMetric, run: Callable[[BoundMetric], tuple[T, Any]]) -> tuple[BoundMetric, T]:
    """``run(bound in one precision)`` in the first of ``bound.precisions`` that holds the
    numbers and, for auto, whose result ``good`` says is accurate enough; (bound, result)."""
    last = len(bound.precisions) - 1
    for n, precision in enumerate(bound.precisions):
        concrete = bound.with_precision(precision)
        try:
            result, good = run(concrete)
        except OutOfRange:
            if n == last:
                raise
            continue
        if good or n == last:
            return concrete, result
    raise AssertionError("unreachable")


def inner_product(
    source: Shape,
    target: Shape,
    metric: dict[str, Any] | MetricSpec | BoundMetric,
    device: Device | None = None,
    gradient: bool = False,
) -> tuple[float, np.ndarray | None]:
    """<S, T> under ``metric`` and, with ``gradient``, d<S,T>/d(source vertices)
    (n, input_dim)."""
    bound, ids, (s, t) = _prepare(source, target, metric)
    pair = _canonical(0, 1, ids)

    def run(concrete: BoundMetric) -> tuple[tuple[float, np.ndarray | None], bool]:
        graded = [(0, 1)] if gradient else []
        plans = [concrete.plan(s), concrete.plan(t)]
        sums = pair_sums(_device(device), plans, [pair, *graded], graded)
        value = sums.values[pair]
        grad = plans[0].vertex_gradient(sums.grads[(0, 1)]) if gradient else None
        return (value, grad), sums.bounds[pair] <= AUTO_TOLERANCE * abs(value)

    _, (value, grad) = _in_precisions(bound, run)
    return value, (s.full_gradient(grad) if grad is not None else None)


def self_term(
    shape: Shape,
    metric: dict[str, Any] | MetricSpec | BoundMetric,
    device: Device | None = None,
    gradient: bool = False,
) -> SelfTerm:
    """<S, S> and, with ``gradient``, d<S,S>/dx = 2 x the one-sided pair-sum gradient, in
    the shape's own dimension (a ``BoundMetric``'s, the shape embedded in it), with its
    rounding bound."""
    bound = metric if isinstance(metric, BoundMetric) else bind_one(metric, shape)
    spec = bound.spec

    def run(concrete: BoundMetric) -> tuple[SelfTerm, bool]:
        plans, graded = [concrete.plan(shape)], [(0, 0)] if gradient else []
        if concrete.spec.tolerance > 0:
            sums = _truncated(_device(device), concrete.spec, plans, [(0, 0)], graded, None, {})
        else:
            sums = pair_sums(_device(device), plans, [(0, 0)], graded)
        term = _self_term(sums, (0, 0))
        if gradient and term.element_gradients is not None:
            term = dataclasses.replace(term, gradient=plans[0].vertex_gradient(term.element_gradients))
        return term, term.bound <= (AUTO_TOLERANCE + spec.tolerance / 2) * abs(term.energy)

    return _in_precisions(bound, run)[1]


def self_energy(shape: Shape, metric: dict[str, Any] | MetricSpec | BoundMetric, device: Device | None = None) -> float:
    """<S,S> under ``metric``."""
    return self_term(shape, metric, device).energy


def _distance_pairs(
    ids: list[str],
    want: tuple[bool, bool],
    known: tuple[SelfTerm | None, SelfTerm | None],
    source_first: bool = False,
) -> tuple[Pair, list[Pair], list[Pair], int]:
    """The sums a distance between shapes 0 and 1 needs: (the cross pair whose value d^2
    takes, every pair to sum, those summed with a gradient, how many self-terms are summed
    because ``known`` lacks them or their gradient). The cross pair is in its canonical
    orientation, or with ``source_first`` (0, 1), the sum shape 0's gradient needs."""
    if source_first:
        cross = (0, 0) if ids[0] == ids[1] else (0, 1)
    else:
        cross = _canonical(0, 1, ids)
    pairs: list[Pair] = [cross]
    graded: list[Pair] = []
    computed = 0
    for side in (0, 1):
        given = known[side]
        if given is None or not given.covers(want[side]):
            pairs.append((side, side))
            computed += 1
            if want[side]:
                graded.append((side, side))
    for side in (0, 1):
        if want[side]:
            pair = _cross_gradient(side, cross)
            pairs.append(pair)
            graded.append(pair)
    return cross, pairs, graded, computed


def _distance_in(
    metric: BoundMetric,
    shapes: tuple[Shape, Shape],
    ids: list[str],
    want: tuple[bool, bool],
    known: tuple[SelfTerm | None, SelfTerm | None],
    dev: Device,
    source_first: bool = False,
) -> tuple[float, float, tuple[SelfTerm, SelfTerm], list[np.ndarray | None], list[float | None], int]:
    """d^2 in one concrete precision: (d^2, bound, self-terms, gradients, their bounds,
    computed), its cross pair as ``_distance_pairs`` chooses it. Under a tolerance a
    gradient is kept only if its bound is at most tolerance x its largest row; otherwise
    what budgets cut by a quarter of the ratio it missed by add to its sums is summed and
    added (a pass over the shell of pairs between the two thresholds), and should that not
    do, its sums run whole."""
    spec = metric.spec
    plans = [metric.plan(s) for s in shapes]
    cross, pairs, graded, computed = _distance_pairs(ids, want, known, source_first)
    if spec.tolerance <= 0:
        return (*_assemble(shapes, plans, want, known, pair_sums(dev, plans, pairs, graded), cross), computed)
    packs: dict[int, Packed] = {}  # the sets packed once for every pass
    sums = _truncated(dev, spec, plans, pairs, graded, known, packs)
    for attempt in range(3):
        result = _assemble(shapes, plans, want, known, sums, cross)
        _, _, terms, out, bounds = result
        # (a side without a gradient is never over: its row and its bound count as 0)
        rows = [0.0 if g is None else float(np.sqrt((g * g).sum(axis=1)).max(initial=0.0)) for g in out]
        out_bounds = [0.0 if b is None else b for b in bounds]
        over = [s for s in (0, 1) if want[s] and out_bounds[s] > spec.tolerance * rows[s]]
        if not over or attempt == 2:
            return (*result, computed)
        missed = min(spec.tolerance * rows[s] / out_bounds[s] for s in over)
        # the sums of the sides over: a self-term from the cache (not exact) is summed here now
        redo = [(s, s) for s in over if (s, s) in sums.values or terms[s].gradient_bound > 0]
        redo = list(dict.fromkeys(redo + [_cross_gradient(s, cross) for s in over]))
        cached = [p for p in redo if p not in sums.values]
        computed += len(cached)
        known = (None if (0, 0) in cached else known[0], None if (1, 1) in cached else known[1])
        if attempt == 0:
            budgets = dict(sums.budgets)
            for p in cached:  # the budget a pass here gives a self-term: (t / 2) its lower bound
                budgets[p] = 0.5 * spec.tolerance * truncation.lower(terms[p[0]].energy, terms[p[0]].bound)
            tight = {p: 0.25 * missed * budgets.get(p, 0.0) for p in redo}
            shell = [p for p in redo if p in sums.grad_bounds]  # those that skipped something
            whole = [p for p in redo if p in cached]
            if shell:
                sums.add(pair_sums(dev, plans, shell, shell, tight, packs, kept_budgets=sums.budgets), shell)
            if whole:
                sums.update(pair_sums(dev, plans, whole, whole, tight, packs))
        else:  # summed whole: no bound left to state
            sums.update(pair_sums(dev, plans, redo, redo, packs=packs))
    raise AssertionError("unreachable: the third attempt returns")


def _assemble(
    shapes: tuple[Shape, Shape],
    plans: list[Plan],
    want: tuple[bool, bool],
    known: tuple[SelfTerm | None, SelfTerm | None],
    sums: PairSums,
    cross: Pair,
) -> tuple[float, float, tuple[SelfTerm, SelfTerm], list[np.ndarray | None], list[float | None]]:
    """(d^2, bound, self-terms, gradients, their bounds) from a distance's sums and the
    self-terms ``known`` that are not among them."""
    terms = (_summed_or_known(sums, known, 0), _summed_or_known(sums, known, 1))
    out: list[np.ndarray | None] = [None, None]
    out_bounds: list[float | None] = [None, None]
    for side in (0, 1):
        if want[side]:
            pair = _cross_gradient(side, cross)
            own = terms[side].element_gradients
            assert own is not None  # a side with a gradient has its self-term's (``covers``)
            # 2 G(S, S) - 2 G(S, T) on each term's elements, then one chain rule to the vertices
            on_elements = [g - 2.0 * h for g, h in zip(own, sums.grads[pair])]
            out[side] = shapes[side].full_gradient(plans[side].vertex_gradient(on_elements))
            out_bounds[side] = terms[side].gradient_bound + 2.0 * _largest(sums.grad_bounds.get(pair))
    ss, tt, st = terms[0].energy, terms[1].energy, sums.values[cross]
    d2 = squared_from(ss, tt, st)
    bound = squared_bound(ss, tt, st, terms[0].bound, terms[1].bound, sums.bounds[cross])
    return d2, bound, terms, out, out_bounds


def _summed_or_known(sums: PairSums, known: tuple[SelfTerm | None, SelfTerm | None], side: int) -> SelfTerm:
    """Side ``side``'s self-term: from this call's sums, else the one the caller knew."""
    if (side, side) in sums.values:
        return _self_term(sums, (side, side))
    return _known(known, side)


def _known(known: tuple[SelfTerm | None, SelfTerm | None], side: int) -> SelfTerm:
    term = known[side]
    if term is None:
        raise AssertionError("a self-term neither known nor summed")
    return term


def _cross_gradient(side: int, cross: tuple[int, int]) -> tuple[int, int]:
    """The pair whose gradient is d<S, T>/dS for S = shapes[side]: (side, other), or for two
    shapes of one geometry (``cross`` a self pair) (side, side), the same sum, so that
    2 G(S, S) - 2 G(S, T) is 0 to the bit."""
    return (side, side) if cross[0] == cross[1] else (side, 1 - side)


def _largest(row_bounds: np.ndarray | None) -> float:
    """The largest of a gradient's row bounds (None: nothing was left out)."""
    return 0.0 if row_bounds is None else float(row_bounds.max(initial=0.0))


def _self_term(sums: PairSums, pair: Pair) -> SelfTerm:
    """<S,S> from the sums of ``pair`` = (s, s): its gradient is twice the one-sided one."""
    g = sums.grads.get(pair)
    return SelfTerm(
        sums.values[pair],
        None,
        sums.bounds[pair],
        2.0 * _largest(sums.grad_bounds.get(pair)),
        None if g is None else tuple(2.0 * x for x in g),
    )


def _truncated(
    dev: Device,
    spec: MetricSpec,
    plans: list[Plan],
    pairs: list[Pair],
    graded: list[Pair],
    known: tuple[SelfTerm | None, SelfTerm | None] | None,
    packs: dict[int, Packed],
) -> PairSums:
    """pair_sums of a distance under spec.tolerance: the self-terms it computes first, with
    verified budgets, then the cross terms with budgets from the self-terms' lower bounds
    (truncation.py). ``packs`` as for pair_sums."""
    sums = PairSums()
    selfs = [p for p in pairs if p[0] == p[1]]
    if selfs:

        def run(
            budgets: np.ndarray, idx: np.ndarray
        ) -> tuple[list[float], list[float], None]:  # a pass over some self-terms: the latest pass of a pair is kept
            chosen = [selfs[i] for i in idx]
            part = pair_sums(dev, plans, chosen, [p for p in chosen if p in graded], dict(zip(chosen, budgets)), packs)
            sums.update(part)
            return [part.values[p] for p in chosen], [part.bounds[p] for p in chosen], None

        truncation.verified_self_sums(run, [truncation.diagonal(plans[p[0]], dev) for p in selfs], spec.tolerance)
    rest = [p for p in pairs if p[0] != p[1]]
    if rest:
        given = (None, None) if known is None else known
        low = [
            truncation.lower(sums.values[(s, s)], sums.bounds[(s, s)])
            if (s, s) in sums.values
            else truncation.lower(_known(given, s).energy, _known(given, s).bound)
            for s in (0, 1)
        ]
        budget = truncation.cross_budget(spec.tolerance, low[0], low[1])
        sums.update(pair_sums(dev, plans, rest, [p for p in rest if p in graded], {p: budget for p in rest}, packs))
    return sums


def squared_distance(
    source: Shape,
    target: Shape,
    metric: dict[str, Any] | MetricSpec | BoundMetric,
    gradient: str = "source",
    device: Device | None = None,
    self_terms: Any = (None, None),
    spectra: SpectrumCache | None = None,
    source_first: bool = False,
) -> DistanceResult:
    """d^2(S, T) and its gradients, as a 1 x 1 batch of the matrices' primitive, with a
    bound on its rounding error.

    Parameters
    ----------
    metric : dict | MetricSpec | BoundMetric
        The metric object (``lengthscale`` required), checked against the pair here unless
        it is already bound to it (``metrics.bind``: the service binds once, at the
        request). With ``precision: "auto"`` (the default) d^2 is computed in single
        precision and again in double when the single bound exceeds 1e-5 (<S,S> + <T,T>)
        (or the numbers do not fit float32).
    gradient : "none" | "source" | "both"
    self_terms : known <S,S> and <T,T> (from a cache): a pair for the spec's one precision,
        or {precision: pair} (under ``metrics.self_term_key`` of that precision); missing
        ones, or ones without the gradient a side needs, are computed and returned in the
        result. A planar shape against a 3D one is compared in 3D at z = 0.
    spectra : the spectral path's coefficients kept between calls (method spectral), read
        and kept there.
    source_first : <S, T> summed with S as the pair's source, the sum S's gradient needs,
        rather than in the canonical orientation (``_canonical``) every other path sums it
        in: with a source gradient, one sum of the cross term instead of two wherever T's
        id sorts first; the same value within the error bound, not those paths' bits (a
        registration's data term, whose source moves at every evaluation). Under precision
        auto such a d^2 must also be within 1e-5 of itself in single precision
        (``metrics.needs_double``), or it is computed in double.

    Returns
    -------
    DistanceResult
    """
    t0 = time.perf_counter()
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {', '.join(GRADIENTS)}; got {gradient!r}")
    bound, ids, shapes = _prepare(source, target, metric, source_first)
    spec = bound.spec
    want = gradient_sides(gradient)
    if spec.method == "spectral":
        originals = ((source.content_hash(), source.dim), (target.content_hash(), target.dim))
        return spectral_distance(bound, shapes, want, t0, originals, spectra)
    dev = _device(device)
    if not isinstance(self_terms, dict):
        self_terms = {p: tuple(self_terms) for p in spec.precisions}
    used: dict[str, tuple[SelfTerm, SelfTerm]] = {}
    computed = 0

    def run(
        concrete: BoundMetric,
    ) -> tuple[tuple[float, float, list[np.ndarray | None], list[float | None]], Any]:
        nonlocal computed
        d2, error, terms, grads, grad_bounds, n = _distance_in(
            concrete, shapes, ids, want, self_terms.get(concrete.spec.precision, (None, None)), dev, source_first
        )
        used[concrete.spec.precision] = terms
        computed += n
        return (d2, error, grads, grad_bounds), not needs_double(
            terms[0].energy, terms[1].energy, error, spec.tolerance, d2 if source_first else None
        )

    concrete, (d2, error, grads, grad_bounds) = _in_precisions(bound, run)
    elapsed = 1000.0 * (time.perf_counter() - t0)
    return DistanceResult(
        spec,
        d2,
        grads[0],
        grads[1],
        elapsed,
        used[concrete.spec.precision],
        computed,
        error_bound=error,
        gradient_error_bounds=(grad_bounds[0], grad_bounds[1]),
        precision_used=concrete.spec.precision,
        self_terms_by_precision=used,
    )


def spectral_where_it_pays(
    source: Shape,
    target: Shape,
    bound: BoundMetric,
    gradient: str,
    spectra: SpectrumCache | None,
    self_known: tuple[bool, bool],
) -> DistanceResult | None:
    """The service's distance under method auto: the spectral path's answer where it pays and
    holds what auto promises (``spectral_distance.spectral_if_it_pays``), None where
    ``squared_distance``'s exact sums are to run. ``squared_distance`` itself sums auto
    exactly (registrations' data terms depend on it giving the batch's bits)."""
    t0 = time.perf_counter()
    if bound.spec.method != "auto":
        return None
    shapes = (source.embedded(bound.dim), target.embedded(bound.dim))
    originals = ((source.content_hash(), source.dim), (target.content_hash(), target.dim))
    return spectral_if_it_pays(bound, shapes, gradient_sides(gradient), t0, originals, spectra, self_known)


def source_distances(
    pairs: Sequence[tuple[Shape, Shape]],
    metric: BoundMetric,
    device: Device | None = None,
    target_terms: Sequence[dict[str, SelfTerm] | None] | None = None,
    start: Sequence[str | None] | None = None,
) -> list[DistanceResult]:
    """``squared_distance(S_b, T_b, metric, "source", source_first=True)`` for every pair b,
    with the same bits, their sums in one launch a term: the data terms of a batch of
    registrations.
    ``metric`` is bound to every pair (one kind, one dimension); ``target_terms[b]``:
    {precision: <T_b, T_b>} known (a result's ``self_terms_by_precision`` gives the ones it
    summed). A truncated metric (a tolerance) sums each pair on its own, as do the pairs of a
    batch whose numbers do not fit a precision that precision auto tried first.
    ``start[b]``: the precision of ``metric.precisions`` pair b begins in (None: the first),
    skipping the tries before it (an optimiser's evaluation starts where its last ended)."""
    dev = _device(device)
    if metric.spec.method == "spectral":
        raise MetricError("method", "method spectral applies to matrices, distances and queries so far")
    known = [{} if t is None else t for t in (target_terms or [None] * len(pairs))]
    if metric.spec.tolerance > 0:
        return [
            squared_distance(
                s, t, metric, "source", dev, {p: (None, k.get(p)) for p in metric.precisions}, source_first=True
            )
            for (s, t), k in zip(pairs, known)
        ]
    t0 = time.perf_counter()
    shapes = [(s.embedded(metric.dim), t.embedded(metric.dim)) for s, t in pairs]
    ids = [_first_ids(s, t) for s, t in pairs]
    results: list[DistanceResult | None] = [None] * len(pairs)
    order = metric.precisions
    first = [0 if p is None or p not in order else order.index(p) for p in (start or [None] * len(pairs))]
    pending: list[int] = []
    last = len(order) - 1
    for n, precision in enumerate(order):
        pending += [b for b in range(len(pairs)) if first[b] == n]  # those that begin here join
        if not pending:
            continue
        concrete = metric.with_precision(precision)
        items = [(shapes[b], ids[b], (None, known[b].get(precision))) for b in pending]
        try:
            outs = _source_distances_in(concrete, items, dev)
        except OutOfRange:
            if n == last:
                raise
            for b in pending:
                s, t = pairs[b]
                given = {p: (None, known[b].get(p)) for p in metric.precisions}
                results[b] = squared_distance(s, t, metric, "source", dev, given, source_first=True)
            pending = []
            continue
        still = []
        for b, (d2, error, terms, grads, grad_bounds, computed) in zip(pending, outs):
            if n == last or not needs_double(terms[0].energy, terms[1].energy, error, metric.spec.tolerance, d2):
                results[b] = DistanceResult(
                    metric.spec,
                    d2,
                    grads[0],
                    None,
                    1000.0 * (time.perf_counter() - t0),
                    terms,
                    computed,
                    error_bound=error,
                    gradient_error_bounds=(grad_bounds[0], None),
                    precision_used=precision,
                    self_terms_by_precision={precision: terms},
                )
            else:
                still.append(b)
        pending = still
    out = [r for r in results if r is not None]
    assert len(out) == len(pairs)  # every pair ends in some precision
    return out


def _first_ids(source: Shape, target: Shape) -> list[str]:
    """The ids of a source-first sum, of which ``_distance_pairs`` asks only whether they are
    equal: the target's content id twice where the source has its content, else the target's
    and one that is no content id (a moved source is not hashed at every evaluation)."""
    tid = target.content_hash()
    return [tid, tid] if source.same_content(target) else ["(a source of other content)", tid]


def _source_distances_in(
    metric: BoundMetric,
    items: Sequence[tuple[tuple[Shape, Shape], list[str], tuple[SelfTerm | None, SelfTerm | None]]],
    dev: Device,
) -> list[tuple[float, float, tuple[SelfTerm, SelfTerm], list[np.ndarray | None], list[float | None], int]]:
    """``_distance_in`` for many (shapes, ids, known) with the source's gradient: pair b's
    shapes are the call's b and B + b, every pair's sums in one ``pair_sums``."""
    count = len(items)
    plans = [metric.plan(shapes[0]) for shapes, _, _ in items] + [metric.plan(shapes[1]) for shapes, _, _ in items]
    want = (True, False)
    every: list[Pair] = []
    graded: list[Pair] = []
    local: list[tuple[Pair, list[tuple[Pair, Pair]], int]] = []
    for b, (_, item_ids, given) in enumerate(items):
        index = (b, count + b)
        cross, mine, mine_graded, computed = _distance_pairs(item_ids, want, given, source_first=True)
        mapping = [(p, (index[p[0]], index[p[1]])) for p in dict.fromkeys(mine)]
        every += [g for _, g in mapping]
        graded += [(index[p[0]], index[p[1]]) for p in mine_graded]
        local.append((cross, mapping, computed))
    sums = pair_sums(dev, plans, every, graded)
    out = []
    for b, ((shapes, _, given), (cross, mapping, computed)) in enumerate(zip(items, local)):
        mine_sums = PairSums()
        for f in dataclasses.fields(PairSums):
            theirs, ours = getattr(sums, f.name), getattr(mine_sums, f.name)
            for p, g in mapping:
                if g in theirs:
                    ours[p] = theirs[g]
        out.append((*_assemble(shapes, [plans[b], plans[count + b]], want, given, mine_sums, cross), computed))
    return out
