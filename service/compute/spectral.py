"""Spectral currents: a shape as the Fourier coefficients of its current, so that inner
products between shapes are weighted dot products and a database's Gram matrix one matrix
product (docs/metrics.md, "Spectral inner products").

For a Gaussian point kernel (one lengthscale or several, summed) and a pairing that is a
finite sum of products, pair(a, b) = phi(a) . phi(b) (``FEATURES``),

    <S, T> = sum_ij k(p_i - q_j) phi(a_i) . phi(b_j)
           ~ sum_k w_k Re(A_k . conj(B_k)),   A_k = sum_i phi(a_i) exp(i w_k . p_i),

over the frequencies w_k = 2 pi k / L of a period L longer than the shapes' extent plus the
kernel's reach, with w_k = (1 / L^d) sum_s (2 pi l_s^2)^(d/2) exp(-l_s^2 |w_k|^2 / 2) the
periodised kernel's Fourier weights. The A_k are one type-1 non-uniform FFT a feature
(finufft). Three errors, each bounded or estimated per pair (``Grid``, ``pair_error``):

- periodisation (the images of the kernel one period away): rigorous, a Gaussian tail;
- truncation (the modes outside the ball |w| <= Omega left out): rigorous, the weights of
  the modes left out, summed;
- the NUFFT's own error: finufft documents the relative l2 error of its output as about its
  tolerance; an estimate, not a bound.

Modes come in conjugate pairs for real features, so only a half-space of the ball is kept
(with twice the weight); a shape's coefficients are then one real vector v (``Spectrum``)
with <S, T> ~ v_S . v_T.

A shape's coefficients depend on the grid only through its key (``Grid.key``: the period,
on a ladder of powers of 2^(1/8), the modes and the tolerances), not on the other shapes:
the phases are taken from the coordinates' origin (integer frequencies make them periodic,
so the transform runs about the shape's own centre and a phase factor brings it back), and
the period is the ladder's next step above what the set needs. So a shape's coefficients
are computed once and serve every set whose extent the same step covers
(``SpectrumCache``); a set that outgrows it moves to the next step, with new coefficients.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import math
import os
import threading
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from ..domain.metrics import BoundMetric, Plan
from ..domain.shapes import Outline, Shape

EPS64 = 2.0**-53


def _dot(a: np.ndarray) -> np.ndarray:
    return a


def _varifold_unoriented(a: np.ndarray) -> np.ndarray:
    """w u (x) u of (u, w): (u . u')^2 w w' = sum_ab (w u_a u_b)(w' u'_a u'_b), the upper
    triangle kept with the off-diagonal entries times sqrt(2)."""
    u, w = a[:, :-1], a[:, -1]
    d = u.shape[1]
    cols = []
    for i in range(d):
        for j in range(i, d):
            cols.append((1.0 if i == j else math.sqrt(2.0)) * w * u[:, i] * u[:, j])
    return np.stack(cols, axis=1)


def _dotdot(a: np.ndarray) -> np.ndarray:
    """a1 (x) a2 of (a1, a2): <a1, b1> <a2, b2> = (a1 (x) a2) . (b1 (x) b2)."""
    h = a.shape[1] // 2
    return np.asarray((a[:, :h, None] * a[:, None, h:]).reshape(len(a), h * h))


def _dot_vjp(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    return g


def _varifold_unoriented_vjp(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    """g (m, F) . d phi / d(u, w) of ``_varifold_unoriented``: (m, d + 1)."""
    u, w = a[:, :-1], a[:, -1]
    d = u.shape[1]
    gu, gw = np.zeros_like(u), np.zeros_like(w)
    f = 0
    for i in range(d):
        for j in range(i, d):
            s = (1.0 if i == j else math.sqrt(2.0)) * g[:, f]
            gw += s * u[:, i] * u[:, j]
            gu[:, i] += s * w * u[:, j]
            gu[:, j] += s * w * u[:, i]
            f += 1
    return np.concatenate([gu, gw[:, None]], axis=1)


def _dotdot_vjp(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    """g (m, h h) . d phi / d(a1, a2) of ``_dotdot``: (m, 2 h)."""
    h = a.shape[1] // 2
    G = g.reshape(len(a), h, h)
    return np.concatenate([np.einsum("mab,mb->ma", G, a[:, h:]), np.einsum("mab,ma->mb", G, a[:, :h])], axis=1)


# pair(a, b) = phi(a) . phi(b): the pairings a spectral representation applies to, each
# feature map beside its vector-Jacobian product (a gradient on phi -> one on a)
FEATURES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "dot": _dot,
    "varifold_unoriented": _varifold_unoriented,
    "dotdot": _dotdot,
}
FEATURE_VJPS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "dot": _dot_vjp,
    "varifold_unoriented": _varifold_unoriented_vjp,
    "dotdot": _dotdot_vjp,
}


def why_not(metric: BoundMetric) -> str | None:
    """Why ``metric`` has no spectral representation (None: it has one)."""
    return metric.spec.spectral_refusal


@dataclasses.dataclass(frozen=True)
class Grid:
    """The frequencies of a set of shapes compared under one Gaussian kernel.

    dim : 2 or 3
    step : the period's step on the ladder: L = 2^(step / LADDER)
    period : L
    modes : N, odd: integer frequencies -(N - 1) / 2 .. (N - 1) / 2 an axis
    kept : (K,) flat indices (in the (N,) * dim cube, C order) of the modes kept
    weights : (K,) w_k of the kept modes, twice for those whose conjugate is left out
    truncation : sum of w_k over every mode left out of the ball (both halves)
    periodisation : sum over the lengthscales of (1 + tau_s)^dim - 1, the images' share,
        for shapes within ``extent`` of each other
    tolerance : the NUFFT's
    lengthscales, tail : the kernel's scales and the tolerance its tails were cut at
    extent : the largest side of the set's box
    """

    dim: int
    step: int
    period: float
    modes: int
    kept: np.ndarray
    weights: np.ndarray
    truncation: float
    periodisation: float
    tolerance: float
    lengthscales: tuple[float, ...]
    tail: float
    extent: float

    @property
    def size(self) -> int:
        """Numbers in one feature's part of a ``Spectrum`` vector (real and imaginary parts)."""
        return 2 * len(self.kept)

    @property
    def key(self) -> str:
        """What a shape's coefficients on this grid depend on besides the shape and the
        metric's terms (the same for any set of shapes this grid serves)."""
        scales = ",".join(repr(v) for v in self.lengthscales)
        return (
            f"spectrum-{SPECTRUM_VERSION}|{self.dim}d|L=2^({self.step}/{LADDER})|N={self.modes}"
            f"|l={scales}|tail={self.tail!r}|nufft={self.tolerance!r}"
        )


# what the coefficients' layout and arithmetic are: stored coefficients of another are dropped
SPECTRUM_VERSION = 1
LADDER = 8  # steps of the period's ladder an octave: a period at most 2^(1/8) longer than needed


def period_step(extent: float, lengthscales: Sequence[float], tolerance: float) -> tuple[int, float]:
    """(step, period): the ladder's shortest period longer than ``extent`` plus the reach where
    the widest scale falls below ``tolerance``."""
    r = math.sqrt(2.0 * math.log(1.0 / tolerance))
    needed = max(extent + r * max(lengthscales), 1e-300) * (1.0 + 1e-9)
    step = math.ceil(LADDER * math.log2(needed))
    while 2.0 ** (step / LADDER) < needed:  # log2's rounding
        step += 1
    return step, 2.0 ** (step / LADDER)


def _tail_1d(sigma: float, period: float, start: int) -> float:
    """sum_{|k| >= start} sqrt(2 pi) sigma / L exp(-sigma^2 (2 pi k / L)^2 / 2), summed
    term by term from the largest (no cancellation)."""
    total, k = 0.0, start
    step = 2.0 * math.pi / period
    while True:
        term = math.sqrt(2.0 * math.pi) * sigma / period * math.exp(-0.5 * (sigma * step * k) ** 2)
        total += 2.0 * term
        if term < 1e-300 or term < 1e-18 * total:
            return total
        k += 1


def _all_1d(sigma: float, period: float) -> float:
    return _tail_1d(sigma, period, 1) + math.sqrt(2.0 * math.pi) * sigma / period


MAX_CUBE = 2**22  # modes of a grid's cube (its FFT's, and the grid's own arrays): beyond, no spectral path
MAX_VECTORS_BYTES = 2 * 2**30  # the shapes' vectors of one spectral matrix, held at once
# kept modes / the cube's: the half of the ball inscribed in it (pi / 8 in 2D, pi / 12 in 3D)
KEPT_SHARE = {2: math.pi / 8, 3: math.pi / 12}


def modes_for(extent: float, lengthscales: Sequence[float], tolerance: float = 1e-10) -> int:
    """Integer frequencies an axis of the grid ``make_grid`` makes for shapes ``extent``
    across (odd), without making it."""
    r = math.sqrt(2.0 * math.log(1.0 / tolerance))
    period = period_step(extent, lengthscales, tolerance)[1]
    turns = r / min(lengthscales) * period / (2.0 * math.pi)
    return 2 * int(math.ceil(turns)) + 1 if turns < 2**40 else 2**41 + 1


def set_box(shapes: Sequence[Shape | Outline], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (dim,) the box of the shapes' boxes, each in ``dim`` coordinates (a planar
    shape's at z = 0, as it is compared)."""
    boxes = np.zeros((len(shapes), 2, dim))
    for i, s in enumerate(shapes):
        boxes[i, :, : s.box.shape[1]] = s.box
    return boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)


def fits(
    shapes: Sequence[Shape | Outline], metric: BoundMetric, tolerance: float = 1e-10, features: int = 9
) -> str | None:
    """None where a spectral matrix of ``shapes`` fits: its grid's cube within MAX_CUBE
    modes and the shapes' vectors (``features`` a shape at most) within MAX_VECTORS_BYTES;
    else what does not, in a sentence."""
    lo, hi = set_box(shapes, metric.dim)
    ls = metric.spec.lengthscale
    n = modes_for(float(np.max(hi - lo)), ls if isinstance(ls, tuple) else (ls,), tolerance)
    cube = float(n) ** metric.dim
    if cube > MAX_CUBE:
        return f"a grid of {n}^{metric.dim} modes, more than {MAX_CUBE:,}"
    vectors = len(shapes) * 2 * KEPT_SHARE[metric.dim] * cube * features * 8
    if vectors > MAX_VECTORS_BYTES:
        return f"{vectors / 2**30:.1f} GiB of coefficients, more than {MAX_VECTORS_BYTES / 2**30:g} GiB"
    return None


@functools.lru_cache(maxsize=8)
def _modes(
    dim: int, period: float, n: int, ls: tuple[float, ...], omega: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """(kept, weights, truncation) of ``make_grid``'s grid: what depends on the grid's key
    alone, made once for the grids in use (a pass over the whole cube)."""
    half = n // 2
    k = np.arange(-half, half + 1, dtype=float)
    axes = np.meshgrid(*([k] * dim), indexing="ij")
    k2 = np.add.reduce([a * a for a in axes]).reshape(-1)  # whole numbers: exact in any order
    w2 = (2.0 * math.pi / period) ** 2 * k2
    ghat = np.zeros_like(w2)
    for s in ls:
        ghat += (2.0 * math.pi * s * s) ** (dim / 2.0) * np.exp(-0.5 * s * s * w2)
    ghat /= period**dim
    # the half-space: the first nonzero integer coordinate (last axis first) positive
    flat = np.stack([a.reshape(-1) for a in axes], axis=1)
    first = np.zeros(len(flat))
    for axis in range(dim - 1, -1, -1):
        first = np.where(first == 0, flat[:, axis], first)
    ball = k2 * (2.0 * math.pi / period) ** 2 <= omega * omega
    kept = np.nonzero(ball & (first >= 0))[0]
    weights = np.where(first[kept] > 0, 2.0 * ghat[kept], ghat[kept])
    # what is left out: the cube's modes outside the ball, and those outside the cube
    outside_cube = 0.0
    for s in ls:
        total_1d, tail_1d = _all_1d(s, period), _tail_1d(s, period, half + 1)
        outside_cube += dim * tail_1d * total_1d ** (dim - 1)
    truncation = float(ghat[~ball].sum()) + outside_cube
    kept.setflags(write=False)
    weights.setflags(write=False)
    return kept, weights, truncation


def make_grid(
    lo: np.ndarray,
    hi: np.ndarray,
    lengthscales: Sequence[float],
    tolerance: float = 1e-10,
    nufft_tolerance: float = 1e-12,
    step: int | None = None,
) -> Grid:
    """The grid for shapes inside the box [lo, hi] (dim,) under the Gaussian kernel of
    ``lengthscales``: the period the ladder's step above the extent plus the reach where the
    widest scale falls below ``tolerance`` (``period_step``), the ball where the narrowest's
    weights do; or the period of ladder's ``step``, where that is longer."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dim = len(lo)
    extent = float(np.max(hi - lo))
    ls = [float(v) for v in lengthscales]
    r = math.sqrt(2.0 * math.log(1.0 / tolerance))
    needed = period_step(extent, ls, tolerance)
    step, period = needed if step is None or step <= needed[0] else (step, 2.0 ** (step / LADDER))
    omega = r / min(ls)
    turns = omega * period / (2.0 * math.pi)
    n = 2 * int(math.ceil(turns)) + 1 if turns < 2**40 else 2**41 + 1
    if float(n) ** dim > MAX_CUBE:
        raise ValueError(f"a grid of {n}^{dim} modes: more than {MAX_CUBE}")
    kept, weights, truncation = _modes(dim, period, n, tuple(ls), omega)
    periodisation = 0.0
    for s in ls:
        tau, m = 0.0, 1
        while True:
            gap = m * period - extent
            term = math.exp(-0.5 * (gap / s) ** 2)
            tau += 2.0 * term
            if term < 1e-300 or term < 1e-18 * tau:
                break
            m += 1
        periodisation += math.expm1(dim * math.log1p(tau))
    return Grid(
        dim, step, period, n, kept, weights, truncation, periodisation, nufft_tolerance, tuple(ls), tolerance, extent
    )


@dataclasses.dataclass(frozen=True)
class Spectrum:
    """A shape's spectral representation on one grid: ``vector`` (size,) with
    <S, T> ~ v_S . v_T, ``energy`` v . v, ``mass`` sum_i |phi(a_i)| over every term (scaled:
    the bounds' factor), and the NUFFT error estimate's factors ``norm`` |A| and ``weighted``
    |w A| (over the kept modes, every term)."""

    vector: np.ndarray
    mass: float
    norm: float
    weighted: float
    energy: float


class SpectrumCache(Protocol):
    """Spectra kept between calls, by the shape's content hash, the metric's terms
    (``terms_key``) and the grid (``Grid.key``)."""

    def get(self, hashes: Sequence[str], terms: str, grid: str) -> dict[str, Spectrum]:
        """The kept spectra of those of ``hashes`` that have one."""
        ...

    def keep(self, content_hash: str, terms: str, grid: Grid, spectrum: Spectrum) -> None: ...

    def which(self, hashes: Sequence[str], terms: str, grid: str) -> set[str]:
        """Those of ``hashes`` that have a kept spectrum (none is read)."""
        ...

    def steps(self, hashes: Sequence[str], terms: str) -> dict[int, int]:
        """How many of ``hashes`` have a kept spectrum on each period's step (``Grid.step``)."""
        ...


def terms_key(bound: BoundMetric, shape_dim: int) -> str:
    """What a ``shape_dim`` shape's spectrum under ``bound`` depends on besides the shape
    and the grid: its terms (``BoundMetric.self_term_key`` in double precision)."""
    return bound.with_precision("double").self_term_key(shape_dim)


def keys_of(shapes: Sequence[Shape | Outline], bound: BoundMetric) -> list[tuple[str, str]]:
    """(content hash, ``terms_key``) of each shape: ``spectra``'s keys (a key a dimension,
    made once)."""
    terms = {dim: terms_key(bound, dim) for dim in {s.dim for s in shapes}}
    return [(s.content_hash(), terms[s.dim]) for s in shapes]


def kept_by(cache: SpectrumCache | None, keys: Sequence[tuple[str, str]], grid: Grid) -> set[str]:
    """The hashes of ``keys`` (``keys_of``) whose spectrum on ``grid`` ``cache`` keeps (none
    without a cache), none read."""
    found: set[str] = set()
    if cache is not None:
        for terms in dict.fromkeys(k for _, k in keys):
            found |= cache.which([h for h, k in keys if k == terms], terms, grid.key)
    return found


def _phases(frequency: np.ndarray, grid: Grid, origin: np.ndarray) -> np.ndarray:
    """(K,) exp(i k . origin 2 pi / L) of the kept modes ``frequency`` (K, dim): what turns
    coefficients about ``origin`` into coefficients about 0. ``origin`` is folded into one
    period first (fmod is exact; integer k make the phase periodic), so its size costs no
    digits."""
    folded = np.fmod(np.asarray(origin, float), grid.period)
    return np.asarray(np.exp(1j * (2.0 * math.pi / grid.period) * (frequency @ folded)))


def _origin(points: np.ndarray) -> np.ndarray:
    """(dim,) the centre of the points' box, where a transform runs (its phases within one turn)."""
    return np.asarray(0.5 * (points.min(axis=0) + points.max(axis=0)))


class Transforms:
    """The type-1 NUFFTs of one grid, one finufft plan a feature count, made once and reused
    for every shape (a plan's set-up, FFTW's included, is most of a small shape's cost), each
    on one thread (the same bits every run). Not for several threads at once."""

    def __init__(self, grid: Grid):
        self.grid = grid
        self._plans: dict[int, object] = {}
        self._frequency = frequencies(grid)

    def __call__(self, points: np.ndarray, strengths: np.ndarray) -> np.ndarray:
        """A_k (F, K) of the kept modes: sum_i strengths[f, i] exp(i k . x_i 2 pi / L), x the
        points (m, dim) about the coordinates' origin."""
        import finufft

        grid = self.grid
        features = len(strengths)
        plan = self._plans.get(features)
        if plan is None:
            plan = self._plans[features] = finufft.Plan(
                1, (grid.modes,) * grid.dim, n_trans=features, eps=grid.tolerance, isign=1, nthreads=1
            )
        origin = _origin(points)
        x = (2.0 * math.pi / grid.period) * (points - origin)
        plan.setpts(*(np.ascontiguousarray(x[:, axis]) for axis in range(grid.dim)))  # type: ignore[attr-defined]
        c = np.ascontiguousarray(strengths, dtype=np.complex128)
        out = plan.execute(c if features > 1 else c[0])  # type: ignore[attr-defined]
        kept = np.asarray(out).reshape(features, -1)[:, grid.kept]
        return np.asarray(kept * _phases(self._frequency, grid, origin))


def spectrum(plan: Plan, grid: Grid, transforms: Transforms | None = None) -> Spectrum:
    """The ``Spectrum`` of a shape's ``plan`` (every term spectral: ``why_not`` is None) on
    ``grid``; the terms' vectors scaled by the square roots of their scales, one after the
    other. ``transforms``: the grid's, kept for the next shape."""
    transforms = transforms or Transforms(grid)
    parts, mass, norm2, weighted2 = [], 0.0, 0.0, 0.0
    root = np.sqrt(grid.weights)
    for term in plan.terms:
        if term.scale <= 0:
            raise ValueError("a spectral term needs a positive scale")
        phi = FEATURES[term.kernel.pairing](term.elements.attrs)
        scale = math.sqrt(term.scale)
        if len(phi) == 0:
            parts.append(np.zeros(phi.shape[1] * grid.size))
            continue
        a = transforms(term.elements.points, phi.T)
        mass += scale * float(np.sqrt((phi * phi).sum(axis=1)).sum())
        norm2 += term.scale * float((np.abs(a) ** 2).sum())
        weighted2 += term.scale * float((np.abs(a * grid.weights) ** 2).sum())
        ra = scale * a * root
        parts.append(np.concatenate([ra.real, ra.imag], axis=1).reshape(-1))
    vector = np.concatenate(parts)
    return Spectrum(vector, mass, math.sqrt(norm2), math.sqrt(weighted2), float(vector @ vector))


def spectra(
    plan_of: Callable[[int], Plan],
    keys: Sequence[tuple[str, str]],
    grid: Grid,
    cache: SpectrumCache | None = None,
    check: Callable[[], None] | None = None,
    transformed: Callable[[int, int], None] | None = None,
) -> list[Spectrum]:
    """The ``spectrum`` of shape i's plan (``plan_of(i)``) for each of ``keys`` (content hash,
    ``terms_key``), a key seen before computed once; with ``cache``, those it keeps on this
    grid read from it and the others computed and kept. Shapes are transformed side by side,
    one a core (each transform on one thread: finufft's threads sum in an order that changes
    from run to run, and a kept spectrum must not depend on when it was computed).
    ``check()`` before each transform, ``transformed(done, total)`` after each, over the
    distinct keys."""
    found: dict[tuple[str, str], Spectrum] = {}
    if cache is not None:
        for terms in dict.fromkeys(k for _, k in keys):
            hashes = list(dict.fromkeys(h for h, k in keys if k == terms))
            found.update(((h, terms), v) for h, v in cache.get(hashes, terms, grid.key).items())
    distinct, done = len(set(keys)), len(found)
    first: dict[tuple[str, str], int] = {}
    for i, key in enumerate(keys):
        if key not in found:
            first.setdefault(key, i)
    missing = [(i, key) for key, i in first.items()]
    if not missing:
        return [found[k] for k in keys]
    local = threading.local()

    def run(plan: Plan) -> Spectrum:
        if not hasattr(local, "transforms"):
            local.transforms = Transforms(grid)
        return spectrum(plan, grid, local.transforms)

    workers = max(1, min(len(os.sched_getaffinity(0)), len(missing)))
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        pending: collections.deque[tuple[tuple[str, str], concurrent.futures.Future[Spectrum]]] = collections.deque()
        for at, (i, key) in enumerate(missing):
            if check is not None:
                check()
            # the plan here, in the caller's thread: reading a shape may open a store
            # connection, which is the thread's for good
            pending.append((key, pool.submit(run, plan_of(i))))
            while pending and (len(pending) > 2 * workers or at == len(missing) - 1):
                ready, future = pending.popleft()
                found[ready] = future.result()
                if cache is not None:
                    cache.keep(ready[0], ready[1], grid, found[ready])
                done += 1
                if transformed is not None:
                    transformed(done, distinct)
    return [found[k] for k in keys]


def frequencies(grid: Grid) -> np.ndarray:
    """(K, dim) the integer frequencies of the kept modes (axis a of the cube: coordinate a,
    as the transforms lay them out)."""
    half = grid.modes // 2
    indices = np.stack(np.unravel_index(grid.kept, (grid.modes,) * grid.dim), axis=1)
    return np.asarray(np.asarray(indices, dtype=float) - half)


def field_gradients(plan: Plan, grid: Grid, other: np.ndarray) -> list[np.ndarray]:
    """d(v . other) / d(each term's element fields), (m_k, p + a) arrays, each divided by its
    term's scale (the element gradients of the terms' own sums, which ``Plan.vertex_gradient``
    scales), with v the ``spectrum`` vector of ``plan`` on ``grid`` and ``other`` a vector of
    the same layout (another shape's, or a difference of two). For feature f of a term,
    v . other / scale is sum_k sqrt(w_k / scale) Re(A_fk conj(o_fk)), so its derivatives at
    an element's point x are the field F_f(x) = Re sum_k c_fk e^{i k x} (c = sqrt(w / scale)
    conj(o)) and its gradient, one type-2 transform each (the derivative's coefficients
    i k c); the point's gradient sums phi_f grad F_f, the attribute's is phi's VJP of F."""
    import finufft

    freq = frequencies(grid)
    root = np.sqrt(grid.weights)
    K, dim, cube = len(grid.kept), grid.dim, (grid.modes,) * grid.dim
    step = 2.0 * math.pi / grid.period
    out, at = [], 0
    for term in plan.terms:
        attrs, points = term.elements.attrs, term.elements.points
        phi = FEATURES[term.kernel.pairing](attrs)
        F = phi.shape[1]
        block = other[at : at + 2 * F * K].reshape(F, 2, K)
        at += 2 * F * K
        if len(points) == 0:
            out.append(np.zeros((0, points.shape[1] + attrs.shape[1])))
            continue
        transform = finufft.Plan(2, cube, n_trans=1 + dim, eps=grid.tolerance, isign=1)
        origin = _origin(points)
        x = step * (points - origin)
        transform.setpts(*(np.ascontiguousarray(x[:, a]) for a in range(dim)))
        phase = _phases(freq, grid, origin)
        values = np.empty((F, len(points)))
        slopes = np.zeros((len(points), dim))
        for f in range(F):
            c = root * phase * (block[f, 0] - 1j * block[f, 1]) / math.sqrt(term.scale)
            coefficients = np.zeros((1 + dim, grid.modes**dim), np.complex128)
            coefficients[0, grid.kept] = c
            for a in range(dim):
                coefficients[1 + a, grid.kept] = c * (1j * freq[:, a])
            out_f = transform.execute(coefficients.reshape(1 + dim, *cube))
            fields = np.asarray(out_f).reshape(1 + dim, len(points)).real
            values[f] = fields[0]
            slopes += phi[:, f, None] * (step * fields[1:].T)
        ga = FEATURE_VJPS[term.kernel.pairing](attrs, values.T)
        out.append(np.concatenate([slopes, ga], axis=1))
    return out


def pair_error(grid: Grid, s: Spectrum, t: Spectrum) -> tuple[float, float]:
    """(bound, estimate) on |v_S . v_T - <S, T>|: the periodisation's and the truncation's
    rigorous bound with the dot product's rounding, and the NUFFT's estimate."""
    bound = (grid.periodisation + grid.truncation) * s.mass * t.mass
    bound += 2.0 * len(s.vector) * EPS64 * float(np.linalg.norm(s.vector) * np.linalg.norm(t.vector))
    estimate = grid.tolerance * (s.norm * t.weighted + s.weighted * t.norm)
    return bound, estimate


STRETCH = LADDER  # steps above what a set needs at which a grid its shapes' spectra are on is still used


def grid_for(
    shapes: Sequence[Shape | Outline],
    metric: BoundMetric,
    tolerance: float = 1e-10,
    cache: SpectrumCache | None = None,
    keys: Sequence[tuple[str, str]] | None = None,
    features: int = 9,
) -> Grid:
    """The grid of a set of shapes (compared in the metric's dimension) under ``metric``: the
    ladder's step the set needs, or, with ``cache`` and the shapes' ``keys`` (content hash,
    ``terms_key``), the step most of them have kept spectra on, where it is at most
    ``STRETCH`` steps longer and its grid fits (``MAX_CUBE``, and ``MAX_VECTORS_BYTES`` at
    ``features`` a shape): a longer period only lowers the periodisation's error, and the
    ball of modes is the lengthscale's, so a database's grid serves every smaller set of it
    instead of each set transforming its shapes again."""
    lo, hi = set_box(shapes, metric.dim)
    ls = metric.spec.lengthscale
    scales = ls if isinstance(ls, tuple) else (ls,)
    step = None
    if cache is not None and keys:
        needed = period_step(float(np.max(hi - lo)), scales, tolerance)[0]
        counts: dict[int, int] = {}
        for terms in dict.fromkeys(k for _, k in keys):
            for at, count in cache.steps([h for h, k in keys if k == terms], terms).items():
                counts[at] = counts.get(at, 0) + count
        r = math.sqrt(2.0 * math.log(1.0 / tolerance))

        def fits_at(at: int) -> bool:
            n = 2 * math.ceil(r / min(scales) * 2.0 ** (at / LADDER) / (2.0 * math.pi)) + 1
            cube = float(n) ** len(lo)
            return cube <= MAX_CUBE and len(keys) * 2 * KEPT_SHARE[len(lo)] * cube * features * 8 <= MAX_VECTORS_BYTES

        usable = [at for at in counts if needed <= at <= needed + STRETCH and fits_at(at)]
        if usable:
            step = max(usable, key=lambda at: (counts[at], -at))
    return make_grid(lo, hi, scales, tolerance, step=step)


FEW_ROWS = 4  # rows of a product computed column by column instead of as one matrix product


def squared_distances(
    spectra: Sequence[Spectrum], grid: Grid, block: int = 256, columns: Sequence[Spectrum] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d^2, bound, estimate) (N, N) of every pair (or (N, M) against ``columns``):
    d^2 = n_i + n_j - 2 G_ij with G = V W' (blocked: ``block`` rows of V at once), each
    entry's bound the three inner products' (``pair_error``) and its estimate likewise;
    a square matrix's diagonal 0."""
    cols = spectra if columns is None else columns
    norms_v = np.array([s.energy for s in spectra])
    norms_w = norms_v if columns is None else np.array([s.energy for s in cols])
    length = len(spectra[0].vector) if spectra else 0
    if columns is not None and len(spectra) <= FEW_ROWS:
        # a query's row or two: one pass over each column's vector, none stacked (a copy
        # of a database's coefficients)
        G = np.array([[float(v.vector @ w.vector) for w in cols] for v in spectra]).reshape(len(spectra), len(cols))
    else:
        V = np.stack([s.vector for s in spectra])
        W = V if columns is None else np.stack([s.vector for s in cols])
        G = np.empty((len(V), len(W)))
        for i in range(0, len(V), block):
            G[i : i + block] = V[i : i + block] @ W.T
    d2 = (norms_v[:, None] + norms_w[None, :]) - 2.0 * G

    def parts(group: Sequence[Spectrum], norms: np.ndarray) -> tuple[np.ndarray, ...]:
        mass = np.array([s.mass for s in group])
        vlen = np.sqrt(norms)
        return (
            mass,
            (grid.periodisation + grid.truncation) * mass,
            2.0 * length * EPS64 * vlen,
            vlen,
            np.array([s.norm for s in group]),
            np.array([s.weighted for s in group]),
        )

    ma, pa, ra, la, na, wa = parts(spectra, norms_v)
    mb, pb, rb, lb, nb, wb = parts(cols, norms_w)
    # <S,S> + <T,T> - 2 <S,T>: each inner product's bound, summed
    bound = (
        (pa * ma)[:, None]
        + (pb * mb)[None, :]
        + 2.0 * pa[:, None] * mb[None, :]
        + (ra * la)[:, None]
        + (rb * lb)[None, :]
        + 2.0 * ra[:, None] * lb[None, :]
        + 4.0 * EPS64 * (norms_v[:, None] + norms_w[None, :])
    )
    est = grid.tolerance * (
        2.0 * (na * wa)[:, None]
        + 2.0 * (nb * wb)[None, :]
        + 2.0 * (na[:, None] * wb[None, :] + wa[:, None] * nb[None, :])
    )
    if columns is None:
        np.fill_diagonal(d2, 0.0)
        np.fill_diagonal(bound, 0.0)
        np.fill_diagonal(est, 0.0)
    return d2, bound, est


def features_of(plan: Plan) -> int:
    """Features of a plan's terms, summed (the transforms a shape takes)."""
    return sum(FEATURES[t.kernel.pairing](np.zeros((1, t.elements.adim))).shape[1] for t in plan.terms)
