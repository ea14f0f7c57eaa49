"""The sets' Morton order (compute/layout.spatial_order) against a coordinate-at-a-time
reference: bit b of coordinate f of each point's cell at bit dim * b + f, points sorted by
that code, ties in their order; and the blocks' frames (compute/layout.block_frames) against
a block-at-a-time reference."""

import numpy as np
import pytest

from service.compute import layout


def reference_order(points):
    dim, n = points.shape
    if n < 2:
        return np.arange(n)
    bits = {1: 63, 2: 31, 3: 21}[dim]
    lo = points.min(axis=1)
    span = float((points.max(axis=1) - lo).max()) or 1.0
    top = float(2**bits - 1)
    codes = []
    for i in range(n):
        code = 0
        for f in range(dim):
            cell = int(np.floor((points[f, i] - lo[f]) / span * top).clip(0, top))
            for b in range(bits + 1):  # in 1D the top cell is 2^63 (top rounds up as a float)
                code |= ((cell >> b) & 1) << (dim * b + f)
        codes.append(code)
    return np.array(sorted(range(n), key=lambda i: codes[i]))  # sorted() is stable


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("n", [0, 1, 2, 7, 16, 300])
@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e8])
def test_the_morton_order_is_the_reference(dim, n, scale):
    rng = np.random.default_rng(dim * 1000 + n)
    points = rng.normal(size=(dim, n)) * scale
    points[:, : n // 3] = points[:, :1]  # ties keep their order
    if n > 4:
        points[0, 3] = points[0, 4]  # one coordinate equal, the others not
    assert np.array_equal(layout.spatial_order(points), reference_order(points))


def test_a_flat_set_sorts_along_its_long_side():
    """The cube around the box, not the box: a thin axis gets the bits of its extent only."""
    x = np.linspace(0, 10, 50)
    points = np.vstack([x[::-1], 1e-9 * np.sin(x)])
    assert np.array_equal(layout.spatial_order(points), reference_order(points))
    assert np.array_equal(layout.spatial_order(points), np.arange(50)[::-1])


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("n", [1, 5, 16, 17, 300])
@pytest.mark.parametrize("vw", [4, 8, 16])
def test_the_blocks_frames_are_the_reference(dim, n, vw):
    """Each block of vw consecutive points: the centre of its box, its radius (the largest
    distance from that centre) and its points relative to it, to the bit."""
    points = np.random.default_rng(dim * 100 + n + vw).normal(size=(dim, n)) * 1e3
    centres, radii, relative = layout.block_frames(points, vw)
    assert centres.shape == (-(-n // vw), dim) and radii.shape == (-(-n // vw),) and relative.shape == (dim, n)
    for b in range(len(centres)):
        cell = points[:, b * vw : (b + 1) * vw]
        centre = 0.5 * (cell.min(axis=1) + cell.max(axis=1))
        assert np.array_equal(centres[b], centre)
        assert radii[b] == max(float(np.sqrt(((cell[:, j] - centre) ** 2).sum())) for j in range(cell.shape[1]))
        assert np.array_equal(relative[:, b * vw : (b + 1) * vw], cell - centre[:, None])
