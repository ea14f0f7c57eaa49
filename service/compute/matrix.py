"""Distance matrices: which pairs a matrix needs, tiles of them, and their computation.

A matrix over shapes S_1..S_n (or rows x columns) needs the self-terms <S_i,S_i> and the
cross terms <S_a,S_b> of the distinct pairs of distinct shapes. Pairs are grouped into tiles
of about ``tile_evaluations`` kernel evaluations; a tile is one launch per metric term over
all its pairs, with every shape's elements uploaded once per matrix. Where tiles run is a
``TileBackend``'s business (this process, or a Dask cluster).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Protocol

import numpy as np

from ..domain.metrics import MetricSpec, SelfTerm, check_matrix_compatible, plan, self_term_key, squared_from
from ..domain.shapes import Shape
from ..settings import TILE_EVALUATIONS as DEFAULT_TILE_EVALUATIONS
from .opencl import Device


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
    """One matrix: its shapes' plans, its tiles and, on a device, their sums.

    shapes : the layout's distinct shapes, in the order of ``layout.ids``; all are compared
    in one dimension (planar shapes at z = 0 when some shape is 3D).
    device : may be None to plan and assemble without computing (partial results).
    """

    def __init__(
        self,
        shapes: list[Shape],
        layout: MatrixLayout,
        spec: MetricSpec,
        device: Device | None,
        tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
    ):
        if not shapes:
            raise ValueError("a matrix needs at least one shape")
        self.dim, spec = check_matrix_compatible([(s.kind, s.dim) for s in shapes], spec)
        self.self_term_keys = [self_term_key(spec, s.dim, self.dim) for s in shapes]
        self.layout, self.spec, self.device = layout, spec, device
        self.plans = [plan(spec, s.embedded(self.dim)) for s in shapes]
        n_terms = len(self.plans[0].terms)
        # fields[k][i]: term k of shape i, the arrays a worker packs
        self.fields = [[p.terms[k].elements.fields for p in self.plans] for k in range(n_terms)]
        self.kernel_specs = [t.kernel for t in self.plans[0].terms]
        sizes = np.array([[f.shape[1] for f in term] for term in self.fields], np.int64).T
        self.pairs = layout.pairs()
        self.tiles = plan_tiles(self.pairs, sizes, tile_evaluations)
        self._packed = None

    def total(self, per_term: list[np.ndarray]) -> np.ndarray:
        """The metric's value from its terms' sums (the expression every path uses)."""
        return self.plans[0].total(per_term)

    def cross_terms(self, pairs: np.ndarray) -> np.ndarray:
        """<S_a, S_b> for every row (a, b) of ``pairs``, one launch per term."""
        if self._packed is None:  # uploaded on first use, once for the whole matrix
            kernels = [self.device.kernel(s) for s in self.kernel_specs]
            self._packed = [(k, self.device.pack(f, k)) for k, f in zip(kernels, self.fields)]
        return self.total([self.device.pair_sums(k, p, pairs)[0] for k, p in self._packed])

    def self_terms(self, known: list[SelfTerm | None]) -> list[SelfTerm]:
        """<S_i, S_i> for every shape: the known ones kept, the rest in one batch (the same
        bits as any other path's, so a cached value is never replaced by another)."""
        missing = [k for k, t in enumerate(known) if t is None]
        out = list(known)
        if missing:
            idx = np.array(missing)
            for k, v in zip(missing, self.cross_terms(np.stack([idx, idx], 1))):
                out[k] = SelfTerm(float(v))
        return out

    def run_tile(self, t: int) -> np.ndarray:
        """Cross terms <S_a, S_b> of tile t's pairs, (k,) float64."""
        return self.cross_terms(self.tiles[t])

    def assemble(self, energies: np.ndarray, tile_values: dict[int, np.ndarray]) -> np.ndarray:
        """The (r, c) squared distances from self-energies and the tiles' cross terms.

        Rows and columns of a repeated shape are equal; the entries of pairs whose tile or
        self-terms are missing are NaN (a partial result), those of a shape with itself 0.
        """
        n = len(energies)
        cross = np.full((n, n), np.nan)
        for t, pairs in enumerate(self.tiles):
            if t in tile_values:
                cross[pairs[:, 0], pairs[:, 1]] = tile_values[t]
                cross[pairs[:, 1], pairs[:, 0]] = tile_values[t]
        r, c = self.layout.rows, self.layout.cols
        # symmetric to the bit: E_a + E_b == E_b + E_a and the cross term is stored once
        d2 = squared_from(energies[r][:, None], energies[c][None, :], cross[np.ix_(r, c)])
        d2[r[:, None] == c[None, :]] = 0.0
        return d2


class TileBackend(Protocol):
    """Where a matrix's tiles run. ``run`` yields (tile, cross terms) as tiles finish, and
    may yield (None, None) as a heartbeat so that the caller can look for a cancel."""

    def run(self, todo: list[int]) -> Iterator[tuple[int | None, np.ndarray | None]]: ...

    def close(self) -> None: ...


class InProcessTiles:
    """Tiles on this process's device, one after the other (the default backend)."""

    def __init__(self, comp: MatrixComputation):
        self.comp = comp

    def run(self, todo: list[int]):
        for t in todo:
            yield t, self.comp.run_tile(t)

    def close(self) -> None:
        pass


def compute_matrix(
    shapes: list[Shape],
    columns: list[Shape] | None,
    metric,
    device: Device,
    progress: Callable[[int, int], None] | None = None,
    tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
) -> np.ndarray:
    """Squared distances between ``shapes`` (square) or ``shapes`` x ``columns``, in-process.

    Shapes of equal geometry (the same content hash) are computed once and give equal
    rows. ``progress(done_pairs, total_pairs)`` is called after every tile.
    """
    spec = MetricSpec.parse(metric)
    ids = [s.content_hash() for s in shapes]
    col_ids = None if columns is None else [s.content_hash() for s in columns]
    by_id = {sid: s for sid, s in zip(ids + (col_ids or []), list(shapes) + list(columns or []))}
    layout = MatrixLayout.build(ids, col_ids)
    comp = MatrixComputation([by_id[sid] for sid in layout.ids], layout, spec, device, tile_evaluations)
    energies = np.array([t.energy for t in comp.self_terms([None] * len(layout.ids))])
    values, done = {}, 0
    total = len(comp.pairs)
    for t, tile_values in InProcessTiles(comp).run(list(range(len(comp.tiles)))):
        values[t] = tile_values
        done += len(comp.tiles[t])
        if progress:
            progress(done, total)
    return comp.assemble(energies, values)
