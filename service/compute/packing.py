"""Element sets as a launch reads them: each set's layout (its own centre and scale, its
points in spatial order, in blocks) and the packed buffers of several sets on a device."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .layout import block_frames, spatial_order
from .pair_kernel import PairKernel, power_of_two


@dataclasses.dataclass
class Packed:
    """Element sets resident on the device: set k occupies columns offsets[k] .. + counts[k],
    its elements in the spatial order orders[k] (indices into the set as given), its points
    at (p - origins[k]) / unit within radii[k] of 0 and stored relative to the centre of
    their block (``blocks``: (5, stride / vw + vw) float64 rows of the blocks' centres (3),
    radii and sums of stored magnitudes), its attribute group g divided by scales[k, g]
    (powers of two); ``norms`` (1 + len(parts), stride) float64 holds each stored element's
    magnitude and part coefficients (``PairKernel.part_coefficients``), for gradient bounds."""

    buffer: object
    blocks: object
    orders: list[np.ndarray]
    block_table: np.ndarray
    stride: int
    offsets: np.ndarray
    counts: np.ndarray
    origins: np.ndarray
    radii: np.ndarray
    scales: np.ndarray
    unit: float
    vw: int
    norms: np.ndarray
    launches: dict[Any, Any] = dataclasses.field(default_factory=dict)  # (kernel, pairs) -> Launch, see pair_sums
    inverses: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)  # k -> inverse_order(k)
    gathers: dict[tuple[int, int], np.ndarray] = dataclasses.field(
        default_factory=dict
    )  # (k, fields) -> gradient_gather(k, fields)

    def blocks_of(self, k: Any) -> Any:
        """Blocks of set(s) k: int for an int, an array for an array."""
        out = -(-self.counts[k] // self.vw)
        return int(out) if np.ndim(out) == 0 else out

    def gradient_gather(self, k: int, fields: int) -> np.ndarray:
        """(counts[k], fields) int64: where each element's gradient field lies in the flat
        (blocks of k, fields, vw) array the kernel's units give, in the set's own order (one
        gather instead of a transpose and a take), made on first use."""
        idx = self.gathers.get((k, fields))
        if idx is None:
            p = self.inverse_order(k)[:, None]
            idx = self.gathers[k, fields] = ((p // self.vw) * fields + np.arange(fields)) * self.vw + p % self.vw
        return idx

    def inverse_order(self, k: int) -> np.ndarray:
        """(counts[k],) int64: where each of set k's elements lies in its packed order
        (``orders[k]`` inverted), made on first use."""
        inv = self.inverses.get(k)
        if inv is None:
            inv = np.empty(self.counts[k], np.int64)
            inv[self.orders[k]] = np.arange(self.counts[k])
            self.inverses[k] = inv
        return inv


LAYOUTS_KEPT = 2  # layouts a set keeps in its memo (one per lengthscale's unit, precision, pairing)


@dataclasses.dataclass(frozen=True)
class SetLayout:
    """One element set as ``Device.pack`` lays it out: its points relative to the centre of
    its bounding box (``origin``), in units of ``kernel.unit``, within ``radius`` of 0,
    sorted by ``order`` and cut into blocks of ``vw``, stored relative to their block's
    centre; attribute group g divided by ``scales[g]``; ``host`` (fields + 1, n) the stored
    numbers and magnitudes in the kernel's precision, ``norms`` (1 + parts, n) float64,
    ``blocks`` (5, n_blocks) the blocks' centres (3), radii and sums of magnitudes."""

    n: int
    origin: np.ndarray
    radius: float
    order: np.ndarray
    host: np.ndarray
    norms: np.ndarray
    blocks: np.ndarray
    scales: np.ndarray


def set_layout(a: np.ndarray, kernel: PairKernel) -> SetLayout:
    """The layout of one element set (fields, n) float64, in float64 before the cast: the
    float32 numbers then stay exact at the scale of a block whatever the shape's size or
    position, and no set depends on the others packed with it. Attributes are brought
    near 1 by powers of two (exact)."""
    pdim, fields, vw, n = kernel.spec.pdim, kernel.fields, kernel.vw, a.shape[1]
    groups = kernel.groups
    scales = np.ones(len(groups))
    if not n:
        return SetLayout(
            0,
            np.zeros(pdim),
            0.0,
            np.zeros(0, np.int64),
            np.zeros((fields + 1, 0), kernel.dtype),
            np.zeros((1 + len(kernel.parts), 0)),
            np.zeros((5, 0)),
            scales,
        )
    origin = 0.5 * (a[:pdim].min(axis=1) + a[:pdim].max(axis=1))
    points = (a[:pdim] - origin[:, None]) / kernel.unit
    radius = float(np.abs(points).max())
    order = spatial_order(points)
    centres, block_radii, relative = block_frames(points.take(order, axis=1), vw)
    attrs = a[pdim:].take(order, axis=1).astype(np.float64, copy=False)
    for g, sl in enumerate(groups):
        top = float(np.abs(attrs[sl]).max())
        if top > 0:
            scales[g] = power_of_two(top)
            attrs[sl] /= scales[g]
    host = np.empty((fields + 1, n), kernel.dtype)
    host[:pdim] = relative
    host[pdim:fields] = attrs
    norms = np.empty((1 + len(kernel.parts), n))
    norms[0] = kernel.magnitude(attrs)
    host[fields] = norms[0]
    norms[1:] = kernel.part_coefficients(attrs)
    stored = np.zeros(len(centres) * vw)
    stored[:n] = host[fields]
    blocks = np.zeros((5, len(centres)))
    blocks[:pdim] = centres.T
    blocks[3] = block_radii
    blocks[4] = stored.reshape(-1, vw).sum(axis=1)
    for kept in (order, host, norms, blocks, scales):
        kept.flags.writeable = False  # shared by every later pack of the set
    return SetLayout(n, origin, radius, order, host, norms, blocks, scales)


def _kept_layout(a: np.ndarray, kernel: PairKernel, memo: dict[Any, SetLayout] | None) -> SetLayout:
    if memo is None:
        return set_layout(a, kernel)
    key = kernel.layout_key
    lay = memo.pop(key, None)
    if lay is None:
        lay = set_layout(a, kernel)
    memo[key] = lay  # the latest last
    while len(memo) > LAYOUTS_KEPT:
        memo.pop(next(iter(memo)))
    return lay
