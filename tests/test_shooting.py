"""The shooting and its reverse pass on the device (kernels/lddmm.cl) against the numpy
reference (compute/lddmm.py), in double precision: the final vertices and the gradients
with respect to (q0, p0) to 1e-12 of their largest row, in 2D and 3D, from random states,
with counts that are not multiples of the kernels' vector width (the device pads them); the
control points' path in one work-group and a stage a launch (the wide path) give the same
bits."""

import numpy as np
import pytest

from service.compute import lddmm
from service.compute.shooting import DeviceShooting


@pytest.mark.parametrize("wide", [False, True], ids=["one-work-group", "a-launch-a-stage"])
@pytest.mark.parametrize("dim, n, m, time_points", [(2, 9, 31, 2), (2, 16, 70, 6), (3, 27, 100, 11), (3, 70, 45, 4)])
def test_the_device_shooting_is_the_numpy_one(device, dim, n, m, time_points, wide):
    rng = np.random.default_rng(dim * 1000 + n)
    q0, p0 = rng.normal(size=(n, dim)), 0.4 * rng.normal(size=(n, dim))
    x0, gx = rng.normal(size=(m, dim)), rng.normal(size=(m, dim))
    lengthscale = 0.7
    traj = lddmm.shoot(q0, p0, x0, lengthscale, time_points)
    gq, gp = lddmm.pullback(traj, gx, lengthscale)
    shooting = DeviceShooting(device, lengthscale, dim, time_points, n, m, wide=wide)
    for _ in range(2):  # the buffers are reused: a second evaluation gives the same
        final = shooting.shoot(q0, p0, x0)
        dq, dp = shooting.pullback(gx)
        for got, want in ((final, traj.final), (dq, gq), (dp, gp)):
            largest = np.sqrt((want**2).sum(axis=1)).max()
            assert np.abs(got - want).max() <= 1e-12 * largest


@pytest.mark.parametrize("dim, n, m, batch", [(2, 9, 31, 1), (3, 27, 100, 3)])
def test_the_device_gradient_at_the_start_is_the_numpy_one(device, dim, n, m, batch):
    """An atlas's template gradient: the vertices' cotangent at t = 0, for every registration
    of a batch, against lddmm.pullback_all to 1e-12 of its largest row."""
    rng = np.random.default_rng(7 + dim)
    items = [
        (rng.normal(size=(n, dim)), 0.4 * rng.normal(size=(n, dim)), rng.normal(size=(m - b, dim)))
        for b in range(batch)
    ]
    gxs = [rng.normal(size=x.shape) for _, _, x in items]
    shooting = DeviceShooting(device, 0.7, dim, 5, n, m, batch=batch)
    with pytest.raises(RuntimeError, match="need a pullback first"):
        shooting.initial_vertex_gradients()
    shooting.shoot_batch(*zip(*items))
    shooting.pullback_batch(gxs)
    for (q0, p0, x0), gx, got in zip(items, gxs, shooting.initial_vertex_gradients()):
        want = lddmm.pullback_all(lddmm.shoot(q0, p0, x0, 0.7, 5), gx, 0.7)[2]
        assert got.shape == x0.shape
        assert np.abs(got - want).max() <= 1e-12 * np.sqrt((want**2).sum(axis=1)).max()


def test_a_pullback_needs_a_shooting(device):
    shooting = DeviceShooting(device, 1.0, 2, 3, 4, 5)
    with pytest.raises(RuntimeError, match="needs a shooting first"):
        shooting.pullback(np.zeros((5, 2)))


def test_the_footprint_counts_the_device_buffers(device):
    from service.compute.lddmm import device_bytes

    for dim, n, m, t in [(2, 9, 31, 2), (3, 70, 45, 11)]:
        shooting = DeviceShooting(device, 1.0, dim, t, n, m)
        assert sum(b.size for b in shooting.buffers.values()) == device_bytes(n, m, dim, t)
        batch = DeviceShooting(device, 1.0, dim, t, n, m, batch=3)
        assert sum(b.size for b in batch.buffers.values()) == device_bytes(n, m, dim, t, batch=3)


def test_a_batch_shoots_each_registration_as_it_would_alone(device):
    """Registrations of different sizes side by side in one launch a pass: each one's final
    vertices and gradients are those of its own shooting, to the bit (the padding adds exact
    zeros, and each takes the reverse pass's work-items it takes alone), and match numpy's."""
    rng = np.random.default_rng(7)
    sizes = [(9, 31), (20, 17), (3, 50), (40, 700)]  # the last: several vectors of vertices a work-item back
    items = [
        (rng.normal(size=(n, 3)), 0.4 * rng.normal(size=(n, 3)), rng.normal(size=(m, 3)), rng.normal(size=(m, 3)))
        for n, m in sizes
    ]
    most = max(n for n, _ in sizes), max(m for _, m in sizes)
    batch = DeviceShooting(device, 0.8, 3, 7, *most, batch=len(sizes), sizes=sizes)
    assert len({r[0] for r in batch.reverse}) > 1  # the registrations' reverse passes differ
    finals = batch.shoot_batch([i[0] for i in items], [i[1] for i in items], [i[2] for i in items])
    grads = batch.pullback_batch([i[3] for i in items])
    for (q0, p0, x0, gx), final, (dq, dp), (n, m) in zip(items, finals, grads, sizes):
        alone = DeviceShooting(device, 0.8, 3, 7, n, m)
        assert np.array_equal(alone.shoot(q0, p0, x0), final)
        assert all(np.array_equal(a, b) for a, b in zip(alone.pullback(gx), (dq, dp)))
        traj = lddmm.shoot(q0, p0, x0, 0.8, 7)
        for got, want in zip((final, dq, dp), (traj.final, *lddmm.pullback(traj, gx, 0.8))):
            assert got.shape == want.shape
            assert np.abs(got - want).max() <= 1e-12 * np.sqrt((want**2).sum(axis=1)).max()


@pytest.mark.parametrize("vectors", [1, 2, 3, 16, 64])
def test_any_vertex_vectors_a_work_item_give_numpys_gradients(device, vectors):
    """The reverse pass's vertices a work-item (lddmm.cl's XV): each choice, a last work-item
    with fewer vectors than the others included, against numpy to 1e-12 of the largest row."""
    rng = np.random.default_rng(vectors)
    dim, n, m, time_points = 3, 21, 16 * 37 + 5, 6
    q0, p0 = rng.normal(size=(n, dim)), 0.4 * rng.normal(size=(n, dim))
    x0, gx = rng.normal(size=(m, dim)), rng.normal(size=(m, dim))
    traj = lddmm.shoot(q0, p0, x0, 0.9, time_points)
    want = (*lddmm.pullback(traj, gx, 0.9), lddmm.pullback_all(traj, gx, 0.9)[2])
    shooting = DeviceShooting(device, 0.9, dim, time_points, n, m, vectors=vectors)
    assert shooting.items == -(-38 // vectors)
    shooting.shoot(q0, p0, x0)
    got = (*shooting.pullback(gx), shooting.initial_vertex_gradients()[0])
    for g, w in zip(got, want):
        assert np.abs(g - w).max() <= 1e-12 * np.sqrt((w**2).sum(axis=1)).max()


def test_the_reverse_pass_spreads_its_work_items_and_bounds_their_sums():
    """lddmm.reverse_items, from the sizes alone: about the square root of the vectors of
    vertices a work-item, at most MOST_VECTORS, more where the sums would pass MAX_SUMS_BYTES,
    an even number of work-items from five on where the shares allow one, then shared out
    evenly over that many work-items (no short last one)."""
    from service.compute.lddmm import MAX_SUMS_BYTES, padded, reverse_items, vector_bound
    from service.jobs.warmup import WARM_VECTORS

    assert reverse_items(64, 16, 3, 20) == (1, 1)
    assert reverse_items(64, 80, 3, 20) == (2, 3)  # 5 vectors: 2, 2, 1 (three: left odd)
    assert reverse_items(64, 162, 3, 20) == (4, 3)  # 11: 4, 4, 3 (three: left odd)
    assert reverse_items(48, 642, 3, 20) == (7, 6)  # 41: 8 a work-item would leave 1 to the last
    assert reverse_items(1331, 2562, 3, 20) == (14, 12)  # 161 (not 11 of 15)
    assert reverse_items(64, 10242, 3, 20) == (16, 41)  # 641: at most 16, so 41 (42 would leave one none)
    xv, items = reverse_items(1331, 10242, 3, 20)  # 16 vectors a work-item: 116 MB of sums
    assert (xv, items) == (30, 22) and 8 * 38 * items * 1344 * 7 <= MAX_SUMS_BYTES
    bounds, odd = set(), 0
    for m in range(1, 3000, 7):
        xv, items = reverse_items(64, m, 3, 20)
        vectors = padded(m) // 16
        assert (items - 1) * xv < vectors <= items * xv  # every work-item has vectors
        assert vectors - (items - 1) * xv >= xv - items + 1  # the last at most items - 1 short
        odd += items % 2 == 1 and items >= 5
        bounds.add(vector_bound(xv))
    assert odd <= 20  # of 429 sizes: only where neither neighbouring even count fits
    assert bounds == set(WARM_VECTORS) == {1, 2, 4, 8, 16}  # the x_backward builds a server's start-up warms
    assert [vector_bound(v) for v in (1, 2, 3, 4, 5, 7, 8, 9, 15, 16, 31)] == [1, 2, 4, 4, 8, 8, 8, 16, 16, 16, 32]


def test_a_batch_refuses_arrays_it_cannot_hold(device):
    batch = DeviceShooting(device, 1.0, 2, 3, 4, 5, batch=2)
    z = np.zeros
    with pytest.raises(ValueError, match="1 control point arrays for a batch of 2"):
        batch.shoot_batch([z((4, 2))], [z((4, 2))], [z((5, 2))])
    with pytest.raises(ValueError, match="6 vertex rows; this shooting holds 5"):
        batch.shoot_batch([z((4, 2))] * 2, [z((4, 2))] * 2, [z((5, 2)), z((6, 2))])


@pytest.mark.parametrize("dim", [2, 3])
def test_the_wide_path_gives_the_one_work_groups_bits(device, dim):
    rng = np.random.default_rng(dim)
    n, m = 37, 23
    q0, p0 = [rng.normal(size=(n, dim)) for _ in range(2)], [0.3 * rng.normal(size=(n, dim)) for _ in range(2)]
    x0, gx = [rng.normal(size=(m, dim)) for _ in range(2)], [rng.normal(size=(m, dim)) for _ in range(2)]
    answers = []
    for wide in (False, True):
        shooting = DeviceShooting(device, 0.9, dim, 5, n, m, batch=2, wide=wide)
        answers.append((shooting.shoot_batch(q0, p0, x0), shooting.pullback_batch(gx)))
    (f1, g1), (f2, g2) = answers
    assert all(np.array_equal(a, b) for a, b in zip(f1, f2))
    assert all(np.array_equal(a, b) for (a, c), (b, d) in zip(g1, g2) for a, b in ((a, b), (c, d)))
