"""How element sets are laid out for the pair-sum kernel: spatial order and blocks.

The kernel takes the elements of a set VW at a time (a block: the lanes of one vector) and
moves each source block into each target block's frame (``kernels/pairsum.cl``). Blocks of
nearby elements keep both the float32 differences and the error bound at the scale of the
blocks, so each set is sorted along a Morton (Z-order) curve before it is cut into blocks.
"""

from __future__ import annotations

import numpy as np

_BITS = {1: 63, 2: 31, 3: 21}  # bits per coordinate in a 63-bit code
_SHIFTS = {d: np.arange(d, dtype=np.uint64)[:, None] for d in _BITS}  # coordinate f's bits at f, f + d, ...


# bit spreading by masks (bit b of a coordinate to bit dim * b): (shift, mask) steps
_SPREAD_STEPS = {
    2: [
        (16, 0x0000FFFF0000FFFF),
        (8, 0x00FF00FF00FF00FF),
        (4, 0x0F0F0F0F0F0F0F0F),
        (2, 0x3333333333333333),
        (1, 0x5555555555555555),
    ],
    3: [
        (32, 0x001F00000000FFFF),
        (16, 0x001F0000FF0000FF),
        (8, 0x100F00F00F00F00F),
        (4, 0x10C30C30C30C30C3),
        (2, 0x1249249249249249),
    ],
}


_SPREAD_UINT = {d: [(np.uint64(s), np.uint64(m)) for s, m in steps] for d, steps in _SPREAD_STEPS.items()}


def _spread(v: np.ndarray, dim: int) -> np.ndarray:
    """uint64 array (any shape) with bit b of each number (< 2^_BITS[dim]) moved to bit dim * b."""
    for shift, mask in _SPREAD_UINT.get(dim, []):
        v = (v | (v << shift)) & mask
    return v


def spatial_order(points: np.ndarray) -> np.ndarray:
    """(n,) int permutation sorting points (dim, n) float along a Morton curve over the cube
    around their bounding box (stable, so equal codes keep their order). A cube, not the box
    itself: the box's own proportions would give a thin axis as many bits as a long one, and
    the blocks of an elongated or flat shape would straddle it from end to end."""
    dim, n = points.shape
    if n < 2:
        return np.arange(n)
    lo, hi = points.min(axis=1), points.max(axis=1)
    span = float((hi - lo).max())
    span = span if span > 0 else 1.0
    top = float(2 ** _BITS[dim] - 1)
    # every coordinate at once (the same numbers as one at a time): a set's layout is made
    # at each evaluation of a registration, and its small arrays make the calls the cost
    q = np.floor((points - lo[:, None]) / span * top).clip(0, top).astype(np.uint64)
    code = np.bitwise_or.reduce(_spread(q, dim) << _SHIFTS[dim], axis=0)
    return np.argsort(code, kind="stable")


def block_frames(points: np.ndarray, vw: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per block of ``vw`` consecutive points (dim, n): the centre of its bounding box
    (n_blocks, dim) and its radius (n_blocks,), the largest distance of a point from it;
    and each point relative to its block's centre (dim, n)."""
    dim, n = points.shape
    nb = -(-n // vw)
    padded = np.empty((dim, nb * vw))
    padded[:, :n] = points
    padded[:, n:] = points[:, -1:] if n else 0.0  # repeat the last point: no effect on boxes
    cells = padded.reshape(dim, nb, vw)
    # the blocks' lanes as the first axis (vw, dim, nb): their min, max and the largest
    # distance are then whole-array steps, where numpy reduces a short last axis row by row
    lanes = np.ascontiguousarray(cells.transpose(2, 0, 1))
    centres = 0.5 * (lanes.min(axis=0) + lanes.max(axis=0))  # (dim, nb)
    relative = cells - centres[:, :, None]
    # the square root of the largest square: the same number as the largest root (sqrt is
    # correctly rounded, so monotonic)
    radii = np.sqrt(((lanes - centres) ** 2).sum(axis=1).max(axis=0))
    return centres.T, radii, relative.reshape(dim, nb * vw)[:, :n]
