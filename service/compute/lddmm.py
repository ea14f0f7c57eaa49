"""LDDMM on control points: geodesic shooting, the flow of a shape's vertices, and the
exact reverse pass through both.

The deformation is the flow of the velocity field v(x) = sum_j K(x, q_j) p_j, where the
control points q (n, d) and momenta p (n, d) follow Hamilton's equations for
H(q, p) = 1/2 sum_ij K(q_i, q_j) p_i . p_j with the Gaussian K(x, y) = exp(-|x - y|^2 / (2 l^2)):

    dq_i/dt = sum_j K_ij p_j
    dp_i/dt = (1 / l^2) sum_j K_ij (p_i . p_j) (q_i - q_j)

over t in [0, 1], discretised in ``time_points - 1`` steps of the explicit midpoint rule
(RK2); the vertices move with the same stages, so the whole scheme is second order and the
reverse pass below is the exact derivative of what the forward pass computed (not of the
continuous equations). All arrays are float64; ``c`` is 1 / l^2 throughout.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    pass


def gaussian(x: np.ndarray, y: np.ndarray, c: float) -> np.ndarray:
    """K(x_i, y_j) (n, m) for points x (n, d) and y (m, d), the squared distances summed
    coordinate by coordinate (no cancellation of |x|^2 + |y|^2 - 2 x.y)."""
    r2 = np.zeros((len(x), len(y)))
    for f in range(x.shape[1]):
        r2 += (x[:, f, None] - y[None, :, f]) ** 2
    return np.asarray(np.exp(-0.5 * c * r2))


def _weighted_diff(w: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """sum_j w_ij (x_i - y_j): (n, d) for weights w (n, m), without forming the differences."""
    return np.asarray(x * w.sum(axis=1)[:, None] - w @ y)


def velocity(x: np.ndarray, q: np.ndarray, p: np.ndarray, c: float, k: np.ndarray | None = None) -> np.ndarray:
    """v(x) = sum_j K(x, q_j) p_j: (n, d) at the points x (n, d); ``k`` K(x, q) if known."""
    return np.asarray((gaussian(x, q, c) if k is None else k) @ p)


def hamiltonian_rates(
    q: np.ndarray, p: np.ndarray, c: float, k: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(dq/dt, dp/dt), each (n, d), at the state (q, p); ``k`` K(q, q) if known."""
    k = gaussian(q, q, c) if k is None else k
    return k @ p, c * _weighted_diff(k * (p @ p.T), q, q)


def regularity(q: np.ndarray, p: np.ndarray, c: float) -> float:
    """p' K(q, q) p = 2 H(q, p)."""
    return float(np.einsum("ij,ij->", gaussian(q, q, c), p @ p.T))


def regularity_grad(q: np.ndarray, p: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """d(p' K p)/dq and d(p' K p)/dp, each (n, d)."""
    k = gaussian(q, q, c)
    return -2.0 * c * _weighted_diff(k * (p @ p.T), q, q), 2.0 * (k @ p)


def _rates_vjp(
    q: np.ndarray, p: np.ndarray, c: float, a: np.ndarray, b: np.ndarray, k: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Cotangents of (q, p) from those (a, b) of (dq/dt, dp/dt) = hamiltonian_rates(q, p),
    k = K(q, q)."""
    # dq/dt_i = sum_j K_ij p_j, paired with a_i
    s = a @ p.T  # a_i . p_j
    gq = -c * _weighted_diff(k * (s + s.T), q, q)
    gp = k @ a
    # dp/dt_i = c sum_j K_ij (p_i . p_j) (q_i - q_j), paired with b_i
    bd = (b * q).sum(axis=1)[:, None] - b @ q.T  # b_i . (q_i - q_j)
    gp += c * (k * (bd + bd.T)) @ p
    kpp = k * (p @ p.T)
    gq += c * (b * kpp.sum(axis=1)[:, None] - kpp @ b)
    e = kpp * bd
    gq -= c * c * _weighted_diff(e + e.T, q, q)
    return gq, gp


def _velocity_vjp(
    x: np.ndarray, q: np.ndarray, p: np.ndarray, c: float, e: np.ndarray, k: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cotangents of (x, q, p) from that e (n_x, d) of velocity(x, q, p), k = K(x, q)."""
    w = k * (e @ p.T)  # K_mj e_m . p_j
    return -c * _weighted_diff(w, x, q), -c * _weighted_diff(w.T, q, x), k.T @ e


KEEP_KERNELS = 1 << 24  # kernel entries a shooting keeps for its reverse pass (128 MiB)


@dataclasses.dataclass
class Trajectory:
    """A shooting's states: q, p, x at every time point (T, n, d) and at every midpoint
    (T - 1, n, d), the step h, the kernels K(q, q), K(x, q) of every stage (the first
    stage of step k at 2 k, its midpoint at 2 k + 1) when they were small enough to keep."""

    q: np.ndarray
    p: np.ndarray
    x: np.ndarray
    q_mid: np.ndarray
    p_mid: np.ndarray
    x_mid: np.ndarray
    h: float
    kernels: list[tuple[np.ndarray, np.ndarray]] | None

    @property
    def final(self) -> np.ndarray:
        return np.asarray(self.x[-1])


def shoot(
    q0: np.ndarray,
    p0: np.ndarray,
    x0: np.ndarray,
    lengthscale: float,
    time_points: int,
    check: Callable[[], None] | None = None,
) -> Trajectory:
    """Shoot (q0, p0) (n, d) over [0, 1] in ``time_points - 1`` midpoint steps, carrying the
    points x0 (m, d) along: the numpy reference of ``shooting.DeviceShooting``. ``check()``
    is called before every step (it raises to stop)."""
    if time_points < 2:
        raise ValueError("time_points must be at least 2")
    c = 1.0 / lengthscale**2
    h = 1.0 / (time_points - 1)
    steps = time_points - 1
    n, m = len(q0), len(x0)
    keep = 2 * steps * (n * n + m * n) <= KEEP_KERNELS
    kernels: list[tuple[np.ndarray, np.ndarray]] | None = [] if keep else None
    qs, ps, xs = (np.empty((time_points, *a.shape)) for a in (q0, p0, x0))
    qm, pm, xm = (np.empty((steps, *a.shape)) for a in (q0, p0, x0))
    qs[0], ps[0], xs[0] = q0, p0, x0

    def rates(q: np.ndarray, p: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        kq = gaussian(q, q, c)
        kx = gaussian(x, q, c)
        if kernels is not None:
            kernels.append((kq, kx))
        vx = velocity(x, q, p, c, kx)
        return (*hamiltonian_rates(q, p, c, kq), vx)

    for k in range(steps):
        if check is not None:
            check()
        q, p, x = qs[k], ps[k], xs[k]
        dq, dp, vx = rates(q, p, x)
        qm[k], pm[k], xm[k] = q + 0.5 * h * dq, p + 0.5 * h * dp, x + 0.5 * h * vx
        dq, dp, vx = rates(qm[k], pm[k], xm[k])
        qs[k + 1], ps[k + 1], xs[k + 1] = q + h * dq, p + h * dp, x + h * vx
    return Trajectory(qs, ps, xs, qm, pm, xm, h, kernels)


def pullback(
    traj: Trajectory, gx: np.ndarray, lengthscale: float, check: Callable[[], None] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The gradient of a function of the final points with respect to (q0, p0), from its
    gradient ``gx`` (m, d) with respect to the final points: the reverse pass of ``shoot``
    (``check()`` before every step, as there)."""
    gq, gp, _ = pullback_all(traj, gx, lengthscale, check)
    return gq, gp


def pullback_all(
    traj: Trajectory, gx: np.ndarray, lengthscale: float, check: Callable[[], None] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pullback``'s (d/dq0, d/dp0) (n, d) and the gradient with respect to the points at
    t = 0 (m, d) (an atlas's template)."""
    c = 1.0 / lengthscale**2
    h = traj.h
    gq, gp, gx = np.zeros_like(traj.q[0]), np.zeros_like(traj.p[0]), np.array(gx, float)

    def stage(
        q: np.ndarray, p: np.ndarray, x: np.ndarray, i: int, wq: np.ndarray, wp: np.ndarray, wx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        kq, kx = traj.kernels[i] if traj.kernels is not None else (gaussian(q, q, c), gaussian(x, q, c))
        aq, ap = _rates_vjp(q, p, c, wq, wp, kq)
        bx, bq, bp = _velocity_vjp(x, q, p, c, wx, kx)
        return aq + bq, ap + bp, bx

    for k in range(len(traj.q_mid) - 1, -1, -1):
        if check is not None:
            check()
        # second stage: (q, p, x)_{k+1} = (q, p, x)_k + h rates(mid)
        sq, sp, sx = stage(traj.q_mid[k], traj.p_mid[k], traj.x_mid[k], 2 * k + 1, h * gq, h * gp, h * gx)
        mq, mp, mx = sq, sp, sx  # cotangents of the midpoint
        # first stage: mid = state_k + h/2 rates(state_k)
        sq, sp, sx = stage(traj.q[k], traj.p[k], traj.x[k], 2 * k, 0.5 * h * mq, 0.5 * h * mp, 0.5 * h * mx)
        gq, gp, gx = gq + mq + sq, gp + mp + sp, gx + mx + sx
    return gq, gp, gx


@dataclasses.dataclass(frozen=True)
class Footprint:
    """What a registration will take, estimated from its sizes before it runs: the peak of
    the arrays it holds at once (bytes) and the kernel evaluations of its iterations."""

    bytes: int
    evaluations: float


# (rows, dim) float64 arrays of the vertices and control points the host holds at once in an
# evaluation (the data term's sets and gradients): a bound measured with tracemalloc
# (tests/test_registration_limits.py)
HOST_ARRAYS = 24
# (n, n) float64 arrays the host holds at once for the regularity p'Kp and its gradient
SQUARE_ARRAYS = 5
# evaluations of J and its gradient per L-BFGS iteration (line searches), on average and more
EVALUATIONS_PER_ITERATION = 1.5


def footprint(
    n_points: int, n_vertices: int, dim: int, time_points: int, max_iterations: int, data_evaluations: float = 0.0
) -> Footprint:
    """The ``Footprint`` of a registration of ``n_points`` control points flowing a source of
    ``n_vertices`` (m) in ``dim`` D over ``time_points``, for ``max_iterations``, as the device
    runs it (``shooting.DeviceShooting``: its buffers, ``device_bytes``, and what the host
    holds besides); its data term costs ``data_evaluations`` kernel evaluations (d^2 with a
    gradient)."""
    n, m, steps = int(n_points), int(n_vertices), int(time_points) - 1
    per_evaluation = 2 * steps * 4 * (n * n + n * m) + 2 * data_evaluations  # forward and reverse stages
    return Footprint(
        device_bytes(n, m, dim, time_points) + HOST_ARRAYS * 8 * (n + m) * dim + SQUARE_ARRAYS * 8 * n * n,
        max_iterations * EVALUATIONS_PER_ITERATION * per_evaluation,
    )


# rows a vector in lddmm.cl (its LW): two AVX-512 registers of doubles, two independent
# chains through exp's polynomial
LANES = 16


def padded(rows: int) -> int:
    """Rows the device's arrays hold for ``rows`` control points or vertices: a multiple of
    LANES (lddmm.cl's loops take LANES rows a vector)."""
    return -(-int(rows) // LANES) * LANES


# x_backward's vectors of LANES vertices a work-item: about the square root of a
# registration's vectors (as many vectors a work-item as work-items; a power of two), at
# most MOST_VECTORS, and more (up to 64) while the control points' sums they write would
# pass MAX_SUMS_BYTES; an odd count of five or more work-items then one more (or else one
# fewer) where the shares stay within those limits, since an even count leaves no core of an
# even number waiting on the last (three gained nothing alone and lost in a batch, whose
# cores are busy anyway and which pays for every work-item's sums: docs/performance.md);
# then as few vectors as still give that many work-items, so that they
# take equal shares and no core waits on the others over a short last one. Only the sizes
# choose it, not the device or the batch: the sums' order, and so the bits, are a
# registration's own on any number of cores, alone or in a batch (docs/performance.md).
MOST_VECTORS, MAX_SUMS_BYTES = 16, 64 << 20


def stage_sums(items: int, n: int, dim: int) -> int:
    """Doubles of x_backward's sums at one stage of a registration: (work-items, padded n,
    1 + 2 dim), lddmm.cl's SUMS numbers a control point."""
    return items * n * (1 + 2 * dim)


def _sums_bytes(items: int, n: int, dim: int, stages: int) -> int:
    """x_backward's sums over every stage of a registration, in bytes."""
    return 8 * stages * stage_sums(items, n, dim)


def reverse_items(n: int, m: int, dim: int, time_points: int) -> tuple[int, int]:
    """(vertex vectors a work-item, work-items) of lddmm.cl's x_backward for a registration
    of n control points and m vertices."""
    vectors, n_, stages = padded(m) // LANES, padded(n), 2 * (time_points - 1)
    xv = min(MOST_VECTORS, 2 ** math.floor(math.log2(vectors) / 2 + 0.5))
    while xv < 64 and _sums_bytes(-(-vectors // xv), n_, dim, stages) > MAX_SUMS_BYTES:
        xv *= 2
    items = -(-vectors // xv)
    if items % 2 and items >= 5:
        for even in (items + 1, items - 1):
            share = -(-vectors // even)  # vectors a work-item, all but the last
            fits = share <= max(xv, MOST_VECTORS) and _sums_bytes(even, n_, dim, stages) <= MAX_SUMS_BYTES
            if fits and -(-vectors // share) == even:  # every one of them has vectors
                items = even
                break
    return -(-vectors // items), items


def vector_bound(vectors: int) -> int:
    """lddmm.cl's XV, the vectors a work-item its arrays hold: the power of two from
    ``vectors`` up (a few builds of x_backward serve every size)."""
    return 1 << max(0, int(vectors) - 1).bit_length()


def device_bytes(n: int, m: int, dim: int, time_points: int, batch: int = 1) -> int:
    """What ``shooting.DeviceShooting`` allocates for ``batch`` registrations of these sizes:
    q, p and x at every time point and midpoint, x_backward's sums at every stage, a few
    (n, dim) and (m, dim) arrays, their rows ``padded``, and two ints a registration (its
    reverse pass's work-items)."""
    steps, n_, m_ = time_points - 1, padded(n), padded(m)
    arrays = 8 * dim * ((2 * steps + 1) * (2 * n_ + m_) + 6 * n_ + 3 * m_)
    items = reverse_items(n, m, dim, time_points)[1]
    return batch * (arrays + _sums_bytes(items, n_, dim, 2 * steps) + 8)
