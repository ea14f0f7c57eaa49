"""How element sets are laid out for the pair-sum kernel: spatial order and blocks.

The kernel takes the elements of a set VW at a time (a block: the lanes of one vector) and
moves each source block into each target block's frame (``kernels/pairsum.cl``). Blocks of
nearby elements keep both the float32 differences and the error bound at the scale of the
blocks, so each set is sorted along a Morton (Z-order) curve before it is cut into blocks.
"""

from __future__ import annotations

import math

import numpy as np

_BITS = {1: 63, 2: 31, 3: 21}  # bits per coordinate in a 63-bit code


# bit spreading by masks (bit b of a coordinate to bit dim * b): (shift, mask) steps
_SPREAD_STEPS = {
    2: [(16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF), (4, 0x0F0F0F0F0F0F0F0F),
        (2, 0x3333333333333333), (1, 0x5555555555555555)],
    3: [(32, 0x001F00000000FFFF), (16, 0x001F0000FF0000FF), (8, 0x100F00F00F00F00F),
        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)],
}  # fmt: skip


def _spread(v: np.ndarray, dim: int) -> np.ndarray:
    """(n,) uint64 with bit b of v (< 2^_BITS[dim]) moved to bit dim * b."""
    for shift, mask in _SPREAD_STEPS.get(dim, []):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def spatial_order(points: np.ndarray) -> np.ndarray:
    """(n,) int permutation sorting points (dim, n) float along a Morton curve over their
    bounding box (stable, so equal codes keep their order)."""
    dim, n = points.shape
    if n < 2:
        return np.arange(n)
    lo, hi = points.min(axis=1), points.max(axis=1)
    span = np.where(hi > lo, hi - lo, 1.0)
    top = float(2 ** _BITS[dim] - 1)
    code = np.zeros(n, np.uint64)
    for f in range(dim):
        q = np.floor((points[f] - lo[f]) / span[f] * top).clip(0, top).astype(np.uint64)
        code |= _spread(q, dim) << np.uint64(f)
    return np.argsort(code, kind="stable")


def block_frames(points: np.ndarray, vw: int) -> tuple[np.ndarray, np.ndarray]:
    """Per block of ``vw`` consecutive points (dim, n): the centre of its bounding box
    (n_blocks, dim) and its radius (n_blocks,), the largest distance of a point from it."""
    dim, n = points.shape
    nb = -(-n // vw)
    padded = np.empty((dim, nb * vw))
    padded[:, :n] = points
    padded[:, n:] = points[:, -1:] if n else 0.0  # repeat the last point: no effect on boxes
    cells = padded.reshape(dim, nb, vw)
    centres = 0.5 * (cells.min(axis=2) + cells.max(axis=2))  # (dim, nb)
    radii = np.sqrt(((cells - centres[:, :, None]) ** 2).sum(axis=0)).max(axis=1)
    return centres.T, radii


CELL_BLOCKS = 8  # target blocks per cell of the truncated work lists


def truncated_units(table, first_a, nb_a, first_b, nb_b, shift, vw, c_min, n_scales, budget, pair):
    """Work-list units for one pair of packed sets whose far block pairs may be skipped.

    ``table`` (5, n) is the packed sets' block table (centres, radii, sums of magnitudes),
    set a's blocks are first_a .. first_a + nb_a - 1 (likewise b's), ``shift`` (3,) moves a's
    frame into b's. Target blocks are grouped into cells of CELL_BLOCKS consecutive blocks
    (neighbours along the Morton curve); a source block skips a cell whose least distance
    d gives n_scales e^(-c_min d^2) m_i m_j no larger than budget spread over every pair,
    e^-L = budget / (n_scales sum_i m_i sum_j m_j) (k <= n_scales e^(-c_min r^2) for any
    mixture of gaussians, c_min the least coefficient).

    Returns (units (u, 4) int32: block, column range, pair; skipped: a bound on
    sum_ij m_i m_j k_ij over the skipped pairs, <= budget).
    """
    if nb_a == 0 or nb_b == 0:
        return np.zeros((0, 4), np.int32), 0.0
    blocks_a = first_a + np.arange(nb_a)
    ca = table[:3, blocks_a].T + shift
    ra, ma = table[3, blocks_a], table[4, blocks_a]
    starts_b = np.arange(0, nb_b, CELL_BLOCKS)  # cell c: blocks starts_b[c] .. ends_b[c] - 1 of b
    ends_b = np.minimum(starts_b + CELL_BLOCKS, nb_b)
    tb = table[:, first_b : first_b + nb_b]
    lo = np.minimum.reduceat(tb[:3] - tb[3], starts_b, axis=1).T
    hi = np.maximum.reduceat(tb[:3] + tb[3], starts_b, axis=1).T
    cc, rc = 0.5 * (lo + hi), 0.5 * np.sqrt(((hi - lo) ** 2).sum(axis=1))
    mc = np.add.reduceat(tb[4], starts_b)
    every = n_scales * ma.sum() * mc.sum()
    if every <= 0:
        return np.zeros((0, 4), np.int32), 0.0
    L = math.inf if budget <= 0 else (math.log(every / budget) if budget < every else 0.0)
    out, skipped = [], 0.0
    step = max(1, 4_000_000 // len(starts_b))
    for i0 in range(0, nb_a, step):
        d = np.sqrt(((ca[i0 : i0 + step, None, :] - cc[None, :, :]) ** 2).sum(axis=2))
        x = c_min * np.maximum(d - ra[i0 : i0 + step, None] - rc[None, :], 0.0) ** 2
        near = x < L
        skipped += float(ma[i0 : i0 + step] @ ((n_scales * np.exp(-x) * ~near) @ mc))
        # runs of near cells along each row: (row, first cell, end cell)
        edge = np.diff(np.pad(near.astype(np.int8), ((0, 0), (1, 1))), axis=1)
        rows, starts = np.nonzero(edge == 1)
        _, ends = np.nonzero(edge == -1)
        if len(rows):
            u = np.empty((len(rows), 4), np.int64)
            u[:, 0] = blocks_a[i0 + rows]
            u[:, 1] = (first_b + starts_b[starts]) * vw
            u[:, 2] = (first_b + ends_b[ends - 1]) * vw
            u[:, 3] = pair
            out.append(u)
    units = np.concatenate(out).astype(np.int32) if out else np.zeros((0, 4), np.int32)
    return units, skipped
