"""Distance matrices: which pairs a matrix needs, tiles of them, and their computation.

A matrix over shapes S_1..S_n (or rows x columns) needs the self-terms <S_i,S_i> and the
cross terms <S_a,S_b> of the distinct pairs of distinct shapes. Pairs are grouped into tiles
of about ``tile_evaluations`` kernel evaluations; a tile is one launch per metric term over
all its pairs, with every shape's elements uploaded once per matrix. Where tiles run is a
``jobs.backends.TileBackend``'s business (this process, or a Dask cluster).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ..domain.errors import InvalidRequest
from ..domain.metrics import (
    AUTO_TOLERANCE,
    EPS64,
    BoundMetric,
    MetricSpec,
    SelfTerm,
    bind_matrix,
    needs_double,
    squared_bound,
    squared_from,
)
from ..domain.shapes import Outline, Shape
from ..settings import TILE_EVALUATIONS as DEFAULT_TILE_EVALUATIONS
from . import truncation
from .device import Device
from .packing import Packed
from .pair_kernel import PairKernel

if TYPE_CHECKING:
    from .spectral import SpectrumCache


@dataclasses.dataclass(frozen=True)
class MatrixLayout:
    """Which shapes a matrix is over, as indices into one combined list of distinct ids.

    ids : the distinct ids, in order of first appearance (rows' before columns')
    rows, cols : (r,), (c,) int indices into ``ids``, in the order asked for, repeats
        included (two files can hold the same geometry, hence the same id); cols is rows
        for a square matrix (``square`` True).
    """

    ids: tuple[str, ...]
    rows: np.ndarray
    cols: np.ndarray
    square: bool

    @classmethod
    def build(cls, row_ids: list[str], col_ids: list[str] | None) -> MatrixLayout:
        combined: list[str] = []
        where: dict[str, int] = {}

        def index(ids: list[str]) -> np.ndarray:
            for sid in ids:
                if sid not in where:
                    where[sid] = len(combined)
                    combined.append(sid)
            return np.array([where[s] for s in ids], np.int64)

        rows = index(row_ids)
        cols = rows if col_ids is None else index(col_ids)
        return cls(tuple(combined), rows, cols, col_ids is None)

    def pairs(self) -> np.ndarray:
        """(k, 2) indices of the distinct cross terms needed, each pair of distinct shapes
        once, sorted, the shape of the smaller id first (the orientation every path
        computes <S_a, S_b> in)."""
        if self.square:
            u = np.unique(self.rows)
            i, j = np.triu_indices(len(u), k=1)
            a, b = u[i], u[j]
        else:
            a, b = (m.ravel() for m in np.meshgrid(self.rows, self.cols, indexing="ij"))
            keep = a != b  # the same shape on both sides: d^2 = 0, no work
            a, b = a[keep], b[keep]
        if len(a) == 0:
            return np.zeros((0, 2), np.int64)
        n = len(self.ids)
        rank = np.empty(n, np.int64)
        rank[sorted(range(n), key=self.ids.__getitem__)] = np.arange(n)
        swap = rank[a] > rank[b]
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        key = np.unique(a * n + b)  # distinct pairs, sorted
        return np.stack([key // n, key % n], 1)

    def total_pairs(self) -> int:
        return len(self.pairs())


def plan_tiles(pairs: np.ndarray, sizes: np.ndarray, budget: int) -> list[np.ndarray]:
    """Split ``pairs`` (k, 2) into consecutive tiles of about ``budget`` evaluations;
    ``sizes`` (n,) or (n, terms) element counts.

    Deterministic in (pairs, sizes, budget): a resumed job finds the same tiles.
    """
    if len(pairs) == 0:
        return []
    sizes = sizes.reshape(len(sizes), -1)
    cost = (sizes[pairs[:, 0]] * sizes[pairs[:, 1]]).sum(axis=1)
    tile_of = np.floor_divide(np.cumsum(cost) - cost, max(int(budget), 1))
    cuts = np.flatnonzero(np.diff(tile_of)) + 1
    return np.split(pairs, cuts)


class MatrixComputation:
    """One phase of a matrix in one precision: its shapes' plans, its pairs in tiles and, on
    a device, their sums with their rounding bounds.

    shapes : the layout's distinct shapes, in the order of ``layout.ids``; all are compared
    in one dimension (planar shapes at z = 0 when some shape is 3D).
    metric : bound to the matrix's shapes (``metrics.bind_matrix``), in a concrete precision
        (``MatrixRun`` sequences auto's two).
    device : may be None to plan and assemble without computing (partial results).
    pairs : the pairs of this phase (default: every pair the layout needs).
    """

    def __init__(
        self,
        shapes: list[Shape],
        layout: MatrixLayout,
        metric: BoundMetric,
        device: Device | None,
        tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
        pairs: np.ndarray | None = None,
    ):
        if not shapes:
            raise ValueError("a matrix needs at least one shape")
        self.metric, self.dim = metric, metric.dim
        self.self_term_keys = [metric.self_term_key(s.dim) for s in shapes]
        self.layout, self.spec, self.device = layout, metric.spec, device
        self.plans = [metric.plan(s.embedded(self.dim)) for s in shapes]
        n_terms = len(self.plans[0].terms)
        # fields[k][i]: term k of shape i, the arrays a worker packs
        self.fields = [[p.terms[k].elements.fields for p in self.plans] for k in range(n_terms)]
        self.kernel_specs = [t.kernel for t in self.plans[0].terms]
        sizes = np.array([[f.shape[1] for f in term] for term in self.fields], np.int64).T
        self.pairs = layout.pairs() if pairs is None else pairs
        self.tiles = plan_tiles(self.pairs, sizes, tile_evaluations)
        self._packed: list[tuple[PairKernel, Packed]] | None = None
        # lower bounds of the self-terms, known once self_terms has run: the budgets of a
        # tolerance's cross terms (truncation.py)
        self._lower = np.full(len(shapes), np.nan)

    def total(self, per_term: list[np.ndarray]) -> np.ndarray:
        """A tile's (2, k) values and bounds from its terms' (2, k) sums and bounds (the
        expression every path uses)."""
        values = self.plans[0].total([t[0] for t in per_term])
        bounds = self.plans[0].total([t[1] for t in per_term]) + 2.0 * EPS64 * np.abs(values)
        return np.stack([values, bounds])

    def cross_terms(self, pairs: np.ndarray, budgets: list[np.ndarray] | None = None) -> np.ndarray:
        """(2, k): <S_a, S_b> and its rounding bound for every row (a, b) of ``pairs``, one
        launch per term; with ``budgets`` (per term, see term_budgets) truncated."""
        device = self._device()
        if self._packed is None:  # uploaded on first use, once for the whole matrix
            kernels = [device.kernel(s) for s in self.kernel_specs]
            self._packed = [(k, device.pack(f, k)) for k, f in zip(kernels, self.fields)]
        return self.total(
            [
                np.stack(device.pair_sums(k, p, pairs, budgets=None if budgets is None else budgets[n])[:2])
                for n, (k, p) in enumerate(self._packed)
            ]
        )

    def _device(self) -> Device:
        if self.device is None:
            raise RuntimeError("this phase was planned without a device: it assembles, it does not compute")
        return self.device

    def term_budgets(self, pairs: np.ndarray) -> list[np.ndarray] | None:
        """Per metric term, the truncation budgets of cross terms ``pairs`` under the spec's
        tolerance (None: exact), from the self-terms' lower bounds."""
        if self.spec.tolerance <= 0:
            return None
        low = self._lower[pairs[:, 0]], self._lower[pairs[:, 1]]
        if np.isnan(low[0]).any() or np.isnan(low[1]).any():
            raise RuntimeError("a tolerance's cross terms need their self-terms first")
        return truncation.term_budgets(self.plans[0], np.asarray(truncation.cross_budget(self.spec.tolerance, *low)))

    def self_terms(self, known: list[SelfTerm | None], needed: np.ndarray | None = None) -> list[SelfTerm | None]:
        """<S_i, S_i> for every shape (or the ``needed`` ones): the known ones kept, the rest
        in one batch (the same bits as any other path's, so a cached value is never
        replaced by another)."""
        wanted = range(len(known)) if needed is None else needed
        missing = [k for k in wanted if known[k] is None]
        out = list(known)
        if missing:
            idx = np.array(missing)
            if self.spec.tolerance > 0:

                def run(budgets: np.ndarray, sub: np.ndarray) -> tuple[np.ndarray, np.ndarray, None]:
                    chosen = idx[sub]
                    v, b = self.cross_terms(
                        np.stack([chosen, chosen], 1), truncation.term_budgets(self.plans[0], budgets)
                    )
                    return v, b, None

                diagonals = [truncation.diagonal(self.plans[k], self._device()) for k in missing]
                values, bounds, _ = truncation.verified_self_sums(run, diagonals, self.spec.tolerance)
            else:
                values, bounds = self.cross_terms(np.stack([idx, idx], 1))
            for k, v, b in zip(missing, values, bounds):
                out[k] = SelfTerm(float(v), None, float(b))
        for k, term in enumerate(out):
            if term is not None:
                self._lower[k] = truncation.lower(term.energy, term.bound)
        return out

    def run_tile(self, t: int) -> np.ndarray:
        """(2, k): cross terms <S_a, S_b> of tile t's pairs and their bounds."""
        return self.cross_terms(self.tiles[t], self.term_budgets(self.tiles[t]))

    def cross(self, tile_values: dict[int, np.ndarray], first_tile: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(n, n) cross terms and their bounds from this phase's tiles (stored from
        ``first_tile`` on), NaN where a tile is missing."""
        n = len(self.layout.ids)
        cross, bound = np.full((n, n), np.nan), np.full((n, n), np.nan)
        for t, pairs in enumerate(self.tiles):
            values = tile_values.get(first_tile + t)
            if values is not None:
                for m, v in ((cross, values[0]), (bound, values[1])):
                    m[pairs[:, 0], pairs[:, 1]] = v
                    m[pairs[:, 1], pairs[:, 0]] = v
        return cross, bound


def _energies(terms: Sequence[SelfTerm | None]) -> tuple[np.ndarray, np.ndarray]:
    e = np.array([np.nan if t is None else t.energy for t in terms])
    b = np.array([np.nan if t is None else t.bound for t in terms])
    return e, b


class MatrixRun:
    """A matrix in its phases: every pair in the first precision of the metric (single for
    auto), then, for auto, the pairs whose single-precision bound misses the accuracy auto
    promises, again in double. Deterministic: a pair's precision depends on its own sums."""

    def __init__(
        self,
        shapes: list[Shape],
        layout: MatrixLayout,
        metric: BoundMetric,
        device: Device | None,
        tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
    ):
        self.shapes, self.layout, self.metric, self.device = shapes, layout, metric, device
        self.spec = metric.spec
        self.tile_evaluations = tile_evaluations
        self.first = MatrixComputation(
            shapes, layout, metric.with_precision(metric.precisions[0]), device, tile_evaluations
        )
        self.second: MatrixComputation | None = None

    @property
    def auto(self) -> bool:
        return len(self.spec.precisions) > 1

    def second_phase(
        self, terms: Sequence[SelfTerm | None], tile_values: dict[int, np.ndarray]
    ) -> MatrixComputation | None:
        """The double-precision phase over the pairs the first one could not bound well
        enough (None when there are none or the metric is not auto)."""
        if not self.auto:
            return None
        pairs = self.first.pairs
        if len(pairs):
            e, b = _energies(terms)
            cross, bound = self.first.cross(tile_values)
            a, c = pairs[:, 0], pairs[:, 1]
            st, bst = cross[a, c], bound[a, c]
            d2_bound = squared_bound(e[a], e[c], st, b[a], b[c], bst)
            pairs = pairs[needs_double(e[a], e[c], d2_bound, self.spec.tolerance)]
        if not len(pairs):
            return None
        self.second = MatrixComputation(
            self.shapes,
            self.layout,
            self.metric.with_precision("double"),
            self.device,
            self.tile_evaluations,
            pairs=pairs,
        )
        return self.second

    def needed_in_second(self) -> np.ndarray:
        return np.unique(self.second.pairs) if self.second is not None else np.zeros(0, np.int64)

    def assemble(
        self,
        terms: list[SelfTerm | None],
        tile_values: dict[int, np.ndarray],
        terms2: list[SelfTerm | None] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(r, c) squared distances and their bounds from the self-terms and tiles of both
        phases. Rows and columns of a repeated shape are equal; a shape with itself is 0;
        pairs whose tiles or self-terms are missing are NaN (a partial result)."""
        e, b = _energies(terms)
        cross, bound = self.first.cross(tile_values)
        r, c = self.layout.rows, self.layout.cols
        rr, cc = np.ix_(r, c)
        # symmetric to the bit: E_a + E_b == E_b + E_a and the cross term is stored once
        d2 = squared_from(e[r][:, None], e[c][None, :], cross[rr, cc])
        bounds = squared_bound(e[r][:, None], e[c][None, :], cross[rr, cc], b[r][:, None], b[c][None, :], bound[rr, cc])
        if self.second is not None and terms2 is not None:
            e2, b2 = _energies(terms2)
            cross2, bound2 = self.second.cross(tile_values, len(self.first.tiles))
            redo = ~np.isnan(cross2[rr, cc])
            d2_2 = squared_from(e2[r][:, None], e2[c][None, :], cross2[rr, cc])
            bounds_2 = squared_bound(
                e2[r][:, None], e2[c][None, :], cross2[rr, cc], b2[r][:, None], b2[c][None, :], bound2[rr, cc]
            )
            d2, bounds = np.where(redo, d2_2, d2), np.where(redo, bounds_2, bounds)
        same = r[:, None] == c[None, :]
        d2[same], bounds[same] = 0.0, 0.0
        return d2, bounds


@dataclasses.dataclass
class MatrixAnswer:
    """A matrix in-process: squared distances and their bounds (r, c), the ``method`` that
    computed them, and a spectral matrix's NUFFT ``error_estimates`` (None: exact)."""

    squared_distances: np.ndarray
    error_bounds: np.ndarray
    method: str
    error_estimates: np.ndarray | None = None


def solve_matrix(
    shapes: Sequence[Shape | Outline],
    columns: Sequence[Shape | Outline] | None,
    metric: dict[str, Any] | MetricSpec | BoundMetric,
    device: Device,
    progress: Callable[[int, int], None] | None = None,
    tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
    cache: SpectrumCache | None = None,
) -> MatrixAnswer:
    """Squared distances between ``shapes`` (square) or ``shapes`` x ``columns``, in-process,
    by the method ``choose_method`` picks (auto keeps the spectral path only where its
    bounds hold what precision auto promises).

    Shapes of equal geometry (the same content hash) are computed once and give equal
    rows. ``progress(done_pairs, total_pairs)`` is called after every tile. ``cache``: the
    spectra kept between calls (``spectral_matrix``).
    """
    if not shapes:
        raise ValueError("a matrix needs at least one shape")
    kinds = [(s.kind, s.dim) for s in [*shapes, *(columns or [])]]
    bound = metric if isinstance(metric, BoundMetric) else bind_matrix(metric, kinds)
    check_method([*shapes, *(columns or [])], bound)
    if choose_method(shapes, columns, bound, cache) == "spectral":
        # progress in the exact path's units: the pairs, a share of them a shape transformed
        pairs = len(shapes) * (len(shapes) - 1) // 2 if columns is None else len(shapes) * len(columns)
        if progress:
            progress(0, pairs)

        def transformed(done: int, total: int) -> None:
            if progress:
                progress(pairs * done // total, pairs)

        by_spectra = spectral_matrix(shapes, columns, bound, transformed=transformed, cache=cache)
        if bound.spec.method == "spectral" or by_spectra.holds(AUTO_TOLERANCE):
            return MatrixAnswer(
                by_spectra.squared_distances, by_spectra.error_bounds, "spectral", by_spectra.error_estimates
            )
    shapes = [s.load() for s in shapes]
    columns = None if columns is None else [s.load() for s in columns]
    ids = [s.content_hash() for s in shapes]
    col_ids = None if columns is None else [s.content_hash() for s in columns]
    by_id = {sid: s for sid, s in zip(ids + (col_ids or []), list(shapes) + list(columns or []))}
    layout = MatrixLayout.build(ids, col_ids)
    run = MatrixRun([by_id[sid] for sid in layout.ids], layout, bound, device, tile_evaluations)
    terms = run.first.self_terms([None] * len(layout.ids))
    values, done = {}, 0
    total = len(run.first.pairs)
    for t in range(len(run.first.tiles)):
        values[t] = run.first.run_tile(t)
        done += len(run.first.tiles[t])
        if progress:
            progress(done, total)
    terms2 = None
    second = run.second_phase(terms, values)
    if second is not None:
        terms2 = second.self_terms([None] * len(layout.ids), run.needed_in_second())
        offset = len(run.first.tiles)
        for t in range(len(second.tiles)):
            values[offset + t] = second.run_tile(t)
    d2, bounds = run.assemble(terms, values, terms2)
    return MatrixAnswer(d2, bounds, "exact")


def compute_matrix(
    shapes: list[Shape],
    columns: list[Shape] | None,
    metric: dict[str, Any] | MetricSpec | BoundMetric,
    device: Device,
    progress: Callable[[int, int], None] | None = None,
    tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
    with_bounds: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """``solve_matrix``'s squared distances (and their error bounds, with ``with_bounds``;
    a spectral matrix's leave its NUFFT estimate out)."""
    answer = solve_matrix(shapes, columns, metric, device, progress, tile_evaluations)
    return (answer.squared_distances, answer.error_bounds) if with_bounds else answer.squared_distances


@dataclasses.dataclass
class SpectralMatrix:
    """A matrix by the spectral path: squared distances, their rigorous bounds and the
    NUFFT's error estimates (r, c)."""

    squared_distances: np.ndarray
    error_bounds: np.ndarray
    error_estimates: np.ndarray
    scale: np.ndarray  # (r, c) <S,S> + <T,T> of every entry, by the same path

    def holds(self, tolerance: float) -> bool:
        """Whether every entry's bound and estimate are within ``tolerance`` (<S,S> + <T,T>):
        what precision auto promises, which an auto matrix keeps the spectral path for."""
        return bool(np.all(self.error_bounds + self.error_estimates <= tolerance * self.scale))


def choose_method(
    shapes: Sequence[Shape | Outline],
    columns: Sequence[Shape | Outline] | None,
    bound: BoundMetric,
    cache: SpectrumCache | None = None,
) -> str:
    """ "exact" or "spectral" for a matrix under ``bound``: as its method asks, and for auto
    the spectral path where it applies and the cost model (``spectral_costs.costs``: the shapes
    whose spectra ``cache`` keeps cost no transform) finds it ``spectral_costs.MARGIN`` times
    cheaper. Method spectral where it does not apply is refused when the metric is parsed
    (``metric_schema``). Reads one shape (``load``) for its metric terms' features."""
    from . import spectral, spectral_costs

    method = bound.spec.method
    if method != "auto":
        return method
    if bound.spec.spectral_refusal is not None:
        return "exact"
    originals = [*shapes, *(columns or [])]
    features = _features(originals[0], bound)
    if spectral.fits(originals, bound, features=features) is not None:
        return "exact"
    keys = spectral.keys_of(originals, bound)
    grid = spectral.grid_for(originals, bound, cache=cache, keys=keys, features=features)
    kept = spectral.kept_by(cache, keys, grid)
    sizes = [s.n_elements for s in shapes]
    column_sizes = None if columns is None else [s.n_elements for s in columns]
    to_transform = [0 if s.content_hash() in kept else s.n_elements for s in originals]
    exact, by_spectra = spectral_costs.costs(sizes, column_sizes, features, grid, bound.spec.precision, to_transform)
    return "spectral" if by_spectra * spectral_costs.MARGIN < exact else "exact"


def _features(shape: Shape | Outline, bound: BoundMetric) -> int:
    """Features of the metric's terms on shapes of ``shape``'s kind (``spectral.features_of``)."""
    from . import spectral

    return spectral.features_of(bound.with_precision("double").plan(shape.load().embedded(bound.dim)))


def spectral_matrix(
    shapes: Sequence[Shape | Outline],
    columns: Sequence[Shape | Outline] | None,
    bound: BoundMetric,
    check: Callable[[], None] | None = None,
    transformed: Callable[[int, int], None] | None = None,
    cache: SpectrumCache | None = None,
) -> SpectralMatrix:
    """The matrix of ``shapes`` (square) or ``shapes`` x ``columns`` by the spectral path:
    one grid for all, each shape's coefficients once (read from ``cache`` where it keeps
    them, kept there otherwise; ``check()`` before each transform, and only then the shape
    read: ``load``), one blocked product (``transformed(done, total)`` after each shape's
    coefficients). Shapes of one geometry give equal rows, as exact matrices do."""
    from . import spectral

    originals = [*shapes, *(columns or [])]
    concrete = bound.with_precision("double")
    keys = spectral.keys_of(originals, bound)
    features = _features(originals[0], bound)
    grid = spectral.grid_for(originals, bound, cache=cache, keys=keys, features=features)
    found = spectral.spectra(
        lambda i: concrete.plan(originals[i].load().embedded(bound.dim)),
        keys,
        grid,
        cache=cache,
        check=check,
        transformed=transformed,
    )
    row_spectra = found[: len(shapes)]
    col_spectra = None if columns is None else found[len(shapes) :]
    d2, b, e = spectral.squared_distances(row_spectra, grid, columns=col_spectra)
    energy_rows = np.array([v.energy for v in row_spectra])
    energy_cols = energy_rows if col_spectra is None else np.array([v.energy for v in col_spectra])
    scale = energy_rows[:, None] + energy_cols[None, :]
    if columns is None:  # one geometry twice: d^2 is 0, as the exact path gives it
        ids = [s.content_hash() for s in shapes]
        same = np.array([[a == c for c in ids] for a in ids])
        d2[same], b[same], e[same] = 0.0, 0.0, 0.0
    return SpectralMatrix(d2, b, e, scale)


def check_method(shapes: Sequence[Shape | Outline], bound: BoundMetric) -> None:
    """Refuse (InvalidRequest) method spectral where its grid or its coefficients would not
    fit (``spectral.fits``): before a job is accepted."""
    from . import spectral

    if bound.spec.method != "spectral":
        return
    why = spectral.fits(shapes, bound, features=_features(shapes[0], bound))
    if why is not None:
        raise InvalidRequest(
            f"method spectral: these shapes at this lengthscale need {why}: use a larger lengthscale, "
            "fewer shapes, or method exact or auto",
            code="bad-metric",
        )
