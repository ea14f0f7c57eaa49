"""A pair kernel as the device builds it: its codes and defines, its coefficients, and
the rounding-error model of its sums (unit roundoffs, exp's error, the range a precision
can square), with no device in sight."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from ..domain.errors import OutOfRange
from ..domain.metrics import KernelSpec, MetricSpec
from ..domain.shapes import Outline, Shape
from .formulas import PAIRINGS, POINT_KERNELS, ExpError, Pairing

EPS = {False: 2.0**-24, True: 2.0**-53}  # unit roundoff of float32, float64
# normalised coordinates (in units of the smallest lengthscale) a precision can square:
# beyond it a point is farther than any kernel reaches, and is refused or computed in double
MAX_RADIUS = {False: 1e17, True: 1e140}
MAX_SHIFT = {False: 1e18, True: 1e150}
# exp's relative error in units of roundoff: OpenCL's 3 ulp for the builtin (an ulp is up
# to twice the unit roundoff); for the polynomials (EXP_IMPL 2, the default) at most 3.73
# measured in single over 3.3e8 arguments, 3.03 in double over 2e7 (its degree-10
# polynomial; tests/test_exp.py checks 4 over every binade in both), 5 stated
EXP_ROUNDING = {0: 6, 1: 6, 2: 5}
SMALLEST_NORMAL = 2.0**-126  # float32 products below it are flushed (-cl-denorms-are-zero)


def range_precision(shapes: Iterable[Shape | Outline], spec: MetricSpec) -> MetricSpec:
    """``spec`` in a precision that can square the coordinates of all of ``shapes`` (their
    half extent in units of the smallest lengthscale, as a launch packs them): itself when
    it can; for ``auto`` whose single pass cannot, double alone; ``OutOfRange`` when its own
    precision cannot (single), or double cannot either, saying what would."""
    unit = power_of_two(min(spec.lengthscale))
    radius = max((0.5 * float((s.box[1] - s.box[0]).max()) / unit for s in shapes), default=0.0)
    if radius <= MAX_RADIUS[False] or (spec.precision == "double" and radius <= MAX_RADIUS[True]):
        return spec
    if spec.precision == "auto" and radius <= MAX_RADIUS[True]:
        return spec.with_precision("double")
    raise out_of_range(radius, spec.precision != "single")


def out_of_range(radius: float, double: bool) -> OutOfRange:
    """The error for coordinates ``radius`` lengthscales from their centre, more than the
    precision asked for (``double``) can square; its advice is what would hold them."""

    double = double or radius > MAX_RADIUS[True]  # single asked, but double could not either
    return OutOfRange(
        f"the shapes are {2 * radius:.3g} lengthscales across, more than "
        f"{'double' if double else 'single'} precision can square ({2 * MAX_RADIUS[double]:g}): "
        + ("use a larger lengthscale" if double else "use precision double or auto, or a larger lengthscale")
    )


def power_of_two(x: float) -> float:
    """The power of two nearest to x > 0: scaling by it is exact."""
    return math.ldexp(1.0, round(math.log2(x)))


@dataclasses.dataclass(frozen=True)
class PairKernel:
    """A ``KernelSpec`` as a device runs it: with its vector width (sources per work-item,
    the lanes of one vector: 4, 8 or 16) and its exp (0 builtin, 1 native_exp, 2 a
    polynomial, float only; see pairsum.h).

    Points are normalised by ``unit``, a power of two near the smallest lengthscale, so the
    kernel's coefficients are of order one and r2 neither overflows nor underflows; the
    attributes of each set by powers of two per group (``groups``) that bring them near 1.
    """

    spec: KernelSpec
    vw: int
    exp_impl: int = 2
    with_bound: int = 1  # 0 only to price the bound's accumulation (bench/pair.py): no bound then

    @property
    def dtype(self) -> type[np.floating[Any]]:
        return np.float64 if self.spec.double else np.float32

    @property
    def fields(self) -> int:
        return self.spec.pdim + self.spec.adim

    # (cached: a frozen instance is read on every call of a distance)
    @functools.cached_property
    def unit(self) -> float:
        return power_of_two(min(self.spec.lengthscales))

    @functools.cached_property
    def coefs(self) -> np.ndarray:
        """Per-scale coefficients in normalised units: 1/(2 l^2) (gaussian), 1/l^2 (cauchy)."""
        rel = np.array([self.unit / l for l in self.spec.lengthscales])
        return np.asarray(rel * rel * POINT_KERNELS[self.spec.point_kernel].coefficient)

    @functools.cached_property
    def pairing(self) -> Pairing:
        """The pairing's row of facts (``formulas.PAIRINGS``)."""
        return PAIRINGS[self.spec.pairing]

    @property
    def groups(self) -> list[slice]:
        """Attribute groups scaled apart (``formulas.Pairing.groups``)."""
        return self.pairing.groups(self.spec.adim)

    def magnitude(self, attrs: np.ndarray) -> np.ndarray:
        """(n,) from (adim, n) normalised attributes: m_i with |pair(a_i, b_j)| <= m_i m_j,
        and the pairing's rounding at most pairing_rounding() eps m_i m_j."""
        return self.pairing.magnitude(attrs)

    @property
    def parts(self) -> list[tuple[slice, int | None]]:
        """Attribute parts whose gradients are bounded apart, each with its group in
        ``groups`` (``formulas.Pairing.parts``)."""
        return self.pairing.parts(self.spec.adim)

    def part_coefficients(self, attrs: np.ndarray) -> np.ndarray:
        """(len(parts), n) from (adim, n) normalised attributes: c_i with
        |d pair(a_i, b_j) / d a_i[part]| <= c_i m_j for every b_j."""
        return self.pairing.coefficients(attrs, self.spec.param)

    @property
    def exp_rounding(self) -> float:
        """Units of roundoff in one exp, relative to its value."""
        return EXP_ROUNDING[self.exp_impl]

    @property
    def exp_argument(self) -> float:
        """Units of roundoff exp adds to its argument, relative to it (the polynomial's
        x log2 e: the constant and the product)."""
        return 2.0 if self.exp_impl == 2 else 0.0

    def pairing_rounding(self) -> float:
        """Units of roundoff in one pairing, relative to m_i m_j (the casts included)."""
        return self.pairing.rounding(self.spec.adim, self.spec.param, ExpError(self.exp_rounding, self.exp_argument))

    @functools.cached_property
    def layout_key(self) -> tuple[Any, ...]:
        """What a set's layout (``set_layout``) depends on."""
        s = self.spec
        return (s.pdim, s.adim, s.pairing, s.param, s.double, self.vw, self.unit)

    def defines(self, with_grad: bool) -> dict[str, int]:
        s = self.spec
        return {
            "REAL_DOUBLE": int(s.double),
            "PDIM": s.pdim,
            "ADIM": s.adim,
            "POINT_KERNEL": POINT_KERNELS[s.point_kernel].code,
            "NSCALES": len(s.lengthscales),
            "PAIRING": self.pairing.code,
            "WITH_GRAD": int(with_grad),
            "VW": self.vw,
            "EXP_IMPL": self.exp_impl,
            "WITH_BOUND": self.with_bound,
        }
