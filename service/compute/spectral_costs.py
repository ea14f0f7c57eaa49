"""The cost model that chooses between the exact sums and the spectral path (``auto``): the
seconds a matrix or one distance is estimated to cost each way, from rates measured on a
2-core CPU (docs/performance.md, "Spectral matrices")."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .spectral import Grid

# seconds a kernel evaluation of the exact sums, in single and in double
EXACT_S = {"single": 0.3e-9, "double": 0.7e-9}
EXACT_S_PER_PAIR = 3e-5  # and what the exact path spends a pair of shapes around its sums
TRANSFORM_S_PER_POINT = 1.5e-6  # a type-1 transform's spreading, per element and feature
TRANSFORM_S_PER_MODE = 3e-8  # and its FFT, per mode of the cube and feature
PRODUCT_S = 0.5e-9  # the Gram product, per multiply-add
MARGIN = 2.0  # auto takes the spectral path only where it costs less than exact / MARGIN


def costs(
    sizes: Sequence[int],
    column_sizes: Sequence[int] | None,
    features: int,
    grid: Grid,
    precision: str,
    to_transform: Sequence[int] | None = None,
) -> tuple[float, float]:
    """(exact, spectral) seconds a matrix is estimated to cost: the exact sums' kernel
    evaluations (the cross sums and the self-terms) at ``EXACT_S``, against the transforms
    of the shapes (of every one, or of the elements ``to_transform`` lists: 0 for a shape
    whose spectrum is kept) and the product."""
    rows = np.asarray(sizes, float)
    cols = rows if column_sizes is None else np.asarray(column_sizes, float)
    square = column_sizes is None
    cross = float(np.outer(rows, cols).sum()) * (0.5 if square else 1.0)
    selfs = float((rows * rows).sum()) + (0.0 if square else float((cols * cols).sum()))
    exact = (cross + selfs) * EXACT_S["double" if precision == "double" else "single"]
    exact += len(rows) * len(cols) * (0.5 if square else 1.0) * EXACT_S_PER_PAIR
    every = (rows if square else np.concatenate([rows, cols])) if to_transform is None else np.asarray(to_transform)
    cube = float(grid.modes**grid.dim)
    transforms = float(every.sum()) * features * TRANSFORM_S_PER_POINT
    transforms += int(np.count_nonzero(every)) * features * cube * TRANSFORM_S_PER_MODE
    product = len(rows) * len(cols) * features * grid.size * PRODUCT_S * (0.5 if square else 1.0)
    return exact, transforms + product


GRADIENT_EXACT = 1.35  # what a side's gradient adds to the exact sums, a share of d^2's cost


def pair_costs(
    sizes: tuple[int, int],
    features: int,
    grid: Grid,
    precision: str,
    sides: tuple[bool, bool],
    to_transform: tuple[int, int],
    self_known: tuple[bool, bool],
) -> tuple[float, float]:
    """(exact, spectral) seconds one distance is estimated to cost: ``costs`` of the 1 x 1
    matrix (the self-terms ``self_known`` left out of the exact sums, the elements
    ``to_transform`` transformed), each gradient side asked for (``sides``) adding
    GRADIENT_EXACT of the exact sums, or one type-2 transform of the field and its
    gradient a feature."""
    n_s, n_t = sizes
    exact = n_s * n_t + (0 if self_known[0] else n_s * n_s) + (0 if self_known[1] else n_t * n_t)
    exact_s = exact * EXACT_S["double" if precision == "double" else "single"] + EXACT_S_PER_PAIR
    exact_s *= 1.0 + GRADIENT_EXACT * sum(sides)
    spectral_s = costs([n_s], [n_t], features, grid, precision, list(to_transform))[1]
    cube = float(grid.modes**grid.dim)
    for side, n in zip(sides, sizes):
        if side:
            spectral_s += features * (1 + grid.dim) * (n * TRANSFORM_S_PER_POINT + cube * TRANSFORM_S_PER_MODE)
    return exact_s, spectral_s
