"""The shooting and its reverse pass on the device (kernels/lddmm.cl) against the numpy
reference (compute/lddmm.py), in double precision: the final vertices and the gradients
with respect to (q0, p0) to 1e-12 of their largest row, in 2D and 3D, from random states,
with counts that are not multiples of the kernels' vector width (the device pads them)."""

import numpy as np
import pytest

from service.compute import lddmm
from service.compute.shooting import DeviceShooting


@pytest.mark.parametrize("dim, n, m, time_points", [(2, 9, 31, 2), (2, 16, 70, 6), (3, 27, 100, 11), (3, 70, 45, 4)])
def test_the_device_shooting_is_the_numpy_one(device, dim, n, m, time_points):
    rng = np.random.default_rng(dim * 1000 + n)
    q0, p0 = rng.normal(size=(n, dim)), 0.4 * rng.normal(size=(n, dim))
    x0, gx = rng.normal(size=(m, dim)), rng.normal(size=(m, dim))
    lengthscale = 0.7
    traj = lddmm.shoot(q0, p0, x0, lengthscale, time_points)
    gq, gp = lddmm.pullback(traj, gx, lengthscale)
    shooting = DeviceShooting(device, lengthscale, dim, time_points, n, m)
    for _ in range(2):  # the buffers are reused: a second evaluation gives the same
        final = shooting.shoot(q0, p0, x0)
        dq, dp = shooting.pullback(gx)
        for got, want in ((final, traj.final), (dq, gq), (dp, gp)):
            largest = np.sqrt((want**2).sum(axis=1)).max()
            assert np.abs(got - want).max() <= 1e-12 * largest


def test_a_pullback_needs_a_shooting(device):
    shooting = DeviceShooting(device, 1.0, 2, 3, 4, 5)
    with pytest.raises(RuntimeError, match="needs a shooting first"):
        shooting.pullback(np.zeros((5, 2)))


def test_the_footprint_counts_the_device_buffers(device):
    from service.compute.lddmm import device_bytes

    for dim, n, m, t in [(2, 9, 31, 2), (3, 70, 45, 11)]:
        shooting = DeviceShooting(device, 1.0, dim, t, n, m)
        assert sum(b.size for b in shooting.buffers.values()) == device_bytes(n, m, dim, t)
